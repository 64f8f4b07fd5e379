"""``calibrate()``: run the schedule of LM stages over the Gaussian proxy (the library call).

The schedule (pyramid levels, rounds, stages, and which terms and blocks each stage has) is
data, built by :func:`lsq_calib.schedule.build_schedule`; this module prepares what the stages
read (keyframes chosen by motion, level images, edge features), builds each stage's residual
terms, runs the stages, and assembles the result: the extrinsic, its covariance with the geometry
and appearance marginalised, the geometric-support check, typed findings
(:mod:`lsq_calib.findings`) and the verdict (:mod:`lsq_calib.verdict`).

Every stage draws its random samples from its own generator, seeded from ``(seed, level, round,
stage)``, so a stage's samples do not depend on what earlier stages drew. A stage that takes the
extrinsic beyond the start's stated uncertainty is undone (the basin guard).
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, cast

import cv2
import numpy as np

from .camera import Camera
from .config import CalibrationConfig
from .covariance import EigenReport, block_covariance, eigen_report
from .datasets.base import Sequence, SweepModel
from .deskew import deskewed_sequence
from .errors import ConfigError, DegenerateError
from .features import (
    DepthMaps,
    contour_window_px,
    distance_field,
    edge_distance_px,
    edge_support,
    lidar_edge_points,
    points_in_view,
    select_observations,
    structure_edges,
)
from .findings import Finding, FindingKind
from .geometry import rotation_angle_deg, se3_inverse, se3_log, transform_points
from .keyframes import Excitation, select_keyframes
from .metrics import CalibrationError, calibration_error
from .observability import GeometricSupport, extrinsic_information, geometric_support
from .proxy import GaussianProxy, build_proxy, moving_scan_points
from .render import RenderConfig
from .residuals import (
    EXTRINSIC,
    VSM_BETA,
    VSM_TAU,
    DenseDepthResidual,
    EdgeAlignmentResidual,
    EdgeFrame,
    ExposureGaugeResidual,
    FrameSamples,
    PhotoConsistencyResidual,
    PhotometricResidual,
    SharedVisibility,
    SparseDepthResidual,
    TangentColumns,
    fitted_colors,
    proxy_from_values,
    proxy_values,
)
from .sampling import dense_inverse_depth_image, gradient_pixel_samples, lidar_inverse_depth_samples, sample_image
from .schedule import (
    DENSE_DEPTH,
    EDGE_ALIGNMENT,
    MIN_DIAGONAL,
    PHOTOMETRIC,
    SPARSE_DEPTH,
    Level,
    Stage,
    build_schedule,
)
from .search import coarse_rotation_search
from .solver import ParameterBlock, SolveResult, SolverOptions, Term, solve
from .verdict import (
    BASIN_DEG,
    BASIN_M,
    DEFAULT_START_UNCERTAINTY,
    StartUncertainty,
    Status,
    Verdict,
    beyond_basin,
    beyond_start,
    edges_worse,
    judge,
    still_moving,
    terms_disagree,
)

__all__ = ["CalibrationConfig", "CalibrationResult", "StageRecord", "calibrate"]

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str], None]

#: pixel samples per frame of the rendered photometric term (``experimental.rendered_photometric``)
RENDERED_PHOTOMETRIC_PIXELS = 3000
#: image tile of the sandwich groups of rendered terms, pixels
RENDERED_TILE_PX = 32
#: weight of the exposure gauge (holds one frame's exposure at gain 1, bias 0)
EXPOSURE_GAUGE_WEIGHT = 1e3
#: edge term: expected point-to-edge distance noise and the distance field's clip (its capture
#: range), px of the level (at the truth on the KITTI sample and the synthetic default, a 40 px
#: clip gave one convex basin over +-3 deg on every axis; 10 px keeps far edges from pulling)
SIGMA_EDGE_PX, EDGE_MAX_PX = 2.0, 10.0
#: keyframe motion: a turn of 1 deg counts as a move of this many metres (a 0.1 m move and a
#: 1 deg turn shift the image of a point 5.7 m away alike)
KEYFRAME_M_PER_DEG = 0.1
#: fewest Gaussians photo-consistency needs, and fewest LiDAR depth samples over the frames
MIN_OBSERVED_GAUSSIANS, MIN_DEPTH_SAMPLES = 50, 100


@dataclass(frozen=True)
class StageRecord:
    """One LM stage as it ran (``term_costs``: final cost of each residual term by name)."""

    stage: str
    level: float
    round: int
    status: int
    message: str
    n_iterations: int
    initial_cost: float
    final_cost: float
    cost_history: tuple[float, ...]
    delta_rotation_deg: float
    delta_translation_m: float
    wall_time_s: float
    term_costs: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` returns.

    Attributes
    ----------
    T_cam_lidar, T_lidar_cam : (4, 4) estimated extrinsic and its inverse.
    covariance : (6, 6) covariance of the left perturbation ``xi = [rho (m), phi (rad)]`` of
        ``T_cam_lidar`` (``T_true ~= exp(xi) @ T_cam_lidar``): translation first, expressed in
        the camera frame. Appearance and geometry are marginalised.
    std_translation_m, std_rotation_deg : (3,) per-axis standard deviations (camera x, y, z).
    eigen : eigen-decomposition of the covariance with poorly constrained directions (``None``, and
        the covariance NaN, when the information cannot determine it).
    geometric_support : directions the scene geometry and motion leave unobserved, which the
        covariance cannot show (:mod:`lsq_calib.observability`; ``None`` when not checked).
    covariance_method : how the covariance was corrected for correlated pixels.
    stages : every LM stage in order, with status and cost history.
    converged : the last level ended by the extrinsic tolerance (not by its round cap).
    active_terms : residual terms that were used.
    T_cam_lidar_init : the start.
    pose_source : where the LiDAR poses came from.
    error, error_init : errors against the ground truth (when the dataset has one).
    findings : what the user must know about this result, typed, with their figures.
    verdict : ``calibrated``, ``poorly_constrained`` or ``failed``, with its reasons
        (:mod:`lsq_calib.verdict`); ``status`` is its status.
    decisions : what the run decided from the data (keyframes and their excitation, contour
        window, edge term, pyramid scales), apart from what ``config`` asked for.
    timings_s : wall time per phase, s: ``proxy``, ``data`` (keyframes, images, edges),
        ``optimisation`` (split into ``geometry``, the geometry stages' LM, and ``image_stages``,
        the rest, which holds ``grid_start``, the rotation grid search, when it ran),
        ``covariance``, ``verdict`` (its cross-check), ``total``.
    n_gaussians : size of the proxy.
    config : the configuration passed in.
    proxy : the final proxy (geometry and appearance).
    """

    T_cam_lidar: np.ndarray
    T_lidar_cam: np.ndarray
    covariance: np.ndarray
    std_translation_m: np.ndarray
    std_rotation_deg: np.ndarray
    eigen: EigenReport | None
    geometric_support: GeometricSupport | None
    covariance_method: str
    stages: tuple[StageRecord, ...]
    converged: bool
    active_terms: tuple[str, ...]
    T_cam_lidar_init: np.ndarray
    pose_source: str
    error: CalibrationError | None
    error_init: CalibrationError | None
    findings: tuple[Finding, ...]
    verdict: Verdict
    decisions: dict[str, Any]
    timings_s: dict[str, float]
    n_gaussians: int
    config: CalibrationConfig
    proxy: GaussianProxy = field(repr=False)

    @property
    def warnings(self) -> tuple[str, ...]:
        """The findings' messages, in order."""
        return tuple(f.message for f in self.findings)

    @property
    def status(self) -> str:
        """``"calibrated"``, ``"poorly_constrained"`` or ``"failed"``."""
        return self.verdict.status.value


# ------------------------------------------------------------------------------ frame data
def _gray(image_rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def _level_image(gray: np.ndarray, width: int, height: int) -> np.ndarray:
    """Image at a pyramid level: area-averaged, then lightly smoothed (a wider basin)."""
    img = cv2.resize(gray, (width, height), interpolation=cv2.INTER_AREA) if gray.shape != (height, width) else gray
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def _extrinsic_delta(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(degrees, metres) between two extrinsics: the paper's E_r and E_t of one against the other."""
    d = calibration_error(T_b, T_a)
    return d.rotation_deg, d.translation_m


@dataclass(frozen=True)
class FrameData:
    """What the residuals read, at full resolution.

    Attributes
    ----------
    camera : the dataset camera.
    T_world_lidar : (N, 4, 4) LiDAR poses.
    frames : (F,) indices of the frames that contribute residuals.
    grays : frame -> (H, W) float32 grey image in [0, 1].
    scans : frame -> (M, 3+) scan in the LiDAR frame, less its points on moving objects (the
        sparse depth targets).
    map_world : (G, 3) the accumulated static map (the proxy's centres), m.
    edges : frame -> (edge points (P, 3+) LiDAR frame, (H, W) bool image edges), for the edge
        term and for the verdict's edge distance.
    edge_term : whether the edge term is used (asked for, and enough structures in view).
    excitation : the motion the keyframes span (:func:`lsq_calib.keyframes.select_keyframes`).
    moving : frame -> (K, 3) that scan's points on moving objects, LiDAR frame (empty unless
        ``map.remove_moving_objects``); they occlude photo-consistency views.
    """

    camera: Camera
    T_world_lidar: np.ndarray
    frames: np.ndarray
    grays: dict[int, np.ndarray]
    scans: dict[int, np.ndarray]
    map_world: np.ndarray
    edges: dict[int, tuple[np.ndarray, np.ndarray]]
    edge_term: bool
    excitation: Excitation
    moving: dict[int, np.ndarray] = field(default_factory=dict)


class LevelData:
    """The frame data at one pyramid level: scaled camera, level images, depth targets."""

    def __init__(self, data: FrameData, level: Level) -> None:
        self.data = data
        self.level = level
        self.scale = float(level.scale)
        self.camera = data.camera.scaled(level.scale)
        self.T_world_lidar = data.T_world_lidar
        self.frames = data.frames
        self.images = {t: _level_image(g, self.camera.width, self.camera.height) for t, g in data.grays.items()}

    def depth_samples(self, R_cam_lidar: np.ndarray, max_samples: int, dense: bool, rng: np.random.Generator
                      ) -> tuple[list[FrameSamples], list[FrameSamples]]:
        """Sparse (each frame's scan) and dense (the map) inverse-depth samples of the virtual
        cameras ``[R_cam_lidar | 0]`` (their targets depend on the rotation only)."""
        sparse, out_dense = [], []
        for t in self.frames:
            px, inv = lidar_inverse_depth_samples(self.camera, R_cam_lidar, self.data.scans[t])
            if len(px) > max_samples:
                keep = rng.choice(len(px), max_samples, replace=False)
                px, inv = px[keep], inv[keep]
            sparse.append(FrameSamples(int(t), px, inv))
        for t in self.frames if dense else ():
            T_virtual = np.eye(4)
            T_virtual[:3, :3] = R_cam_lidar
            inv_img = dense_inverse_depth_image(self.camera, T_virtual @ se3_inverse(self.T_world_lidar[t]),
                                                self.data.map_world)
            v, u = np.nonzero(inv_img > 0)
            if len(u) > max_samples:
                keep = rng.choice(len(u), max_samples, replace=False)
                u, v = u[keep], v[keep]
            out_dense.append(FrameSamples(int(t), np.c_[u, v].astype(float), inv_img[v, u]))
        return sparse, out_dense

    def photometric_samples(self, rng: np.random.Generator) -> list[FrameSamples]:
        """Pixel samples (weighted by image gradient) and their intensities, per frame."""
        out = []
        for t in self.frames:
            px = gradient_pixel_samples(self.images[t], RENDERED_PHOTOMETRIC_PIXELS, rng)
            out.append(FrameSamples(int(t), px, sample_image(self.images[t], px).reshape(len(px), -1)))
        return out


# ------------------------------------------------------------------------------ terms
def depth_terms(level: LevelData, proxy: GaussianProxy, T_cam_lidar: np.ndarray, config: CalibrationConfig,
                with_dense: bool, rng: np.random.Generator) -> list[Term]:
    """Sparse [+ dense] inverse-depth terms at the current rotation."""
    cfg, robust = config.depth, config.robust
    sparse, dense = level.depth_samples(T_cam_lidar[:3, :3], cfg.samples_per_frame, with_dense, rng)
    if sum(len(s.pixels) for s in sparse) < MIN_DEPTH_SAMPLES:
        raise DegenerateError(f"fewer than {MIN_DEPTH_SAMPLES} LiDAR points project into the images: "
                              "check the initial extrinsic")
    w = 1.0 / cfg.sigma_inv_depth
    render_config = RenderConfig()
    visibility = SharedVisibility()  # both terms render the same frames from the same poses
    terms = [Term(SparseDepthResidual(proxy, level.camera, level.T_world_lidar, sparse, render_config, visibility),
                  weight=w, loss=robust.loss, f_scale=robust.f_scale, name=SPARSE_DEPTH)]
    if with_dense and dense:
        block = DenseDepthResidual(proxy, level.camera, level.T_world_lidar, dense, beta=VSM_BETA, tau=VSM_TAU,
                                   use_soft_mask=cfg.soft_mask, render_config=render_config, visibility=visibility)
        # the block's weights are sqrt(M W / sum(M W)); times sqrt(#samples) keeps the term's
        # scale comparable with the sparse term's (a mean over pixels, as in the paper)
        n_dense = sum(len(s.pixels) for s in dense)

        def dense_weight(v: Mapping[str, np.ndarray], b: DenseDepthResidual = block) -> np.ndarray:
            return w * np.sqrt(n_dense) * b.weights(v)

        terms.append(Term(block, weight=dense_weight, loss=robust.loss, f_scale=robust.f_scale, name=DENSE_DEPTH))
    return terms


def level_terms(level: LevelData, proxy: GaussianProxy, config: CalibrationConfig, T_cam_lidar: np.ndarray,
                rng: np.random.Generator) -> dict[str, Term]:
    """Terms whose samples are fixed for a level: edge alignment and the rendered photometric term.

    The edge term works on the full-resolution camera and edges at every level, its clip, blur and
    sigma widened by ``1 / scale`` (so in pixels of the level they are the configured ones), with
    the LiDAR edge points in the camera's view under the level's starting extrinsic.
    """
    img, robust = config.image, config.robust
    terms: dict[str, Term] = {}
    widen = 1.0 / level.scale
    max_px = EDGE_MAX_PX * widen
    frames = []
    for t, (points, image_edges) in ((int(t), level.data.edges[int(t)]) for t in level.frames
                                     if level.data.edge_term and int(t) in level.data.edges):
        points = points_in_view(level.data.camera, T_cam_lidar, points, margin=0.0)
        if len(points):
            frames.append(EdgeFrame(t, points, distance_field(image_edges, max_px, smooth_sigma=widen),
                                    level.T_world_lidar[t]))
    if frames:
        edge_block = EdgeAlignmentResidual(level.data.camera, frames, max_px, group_cell_m=config.covariance.cell_m)
        # the loss threshold in units of the whitened residual, from the one in pixels of the level
        f_scale = np.sqrt(img.weight_edge) * img.edge_loss_px / SIGMA_EDGE_PX
        # image.edge_loss at the finest level; the coarser ones find the basin with robust.loss
        # (a redescending loss there lets go of the far points: the traffic scene's start lost it)
        finest = level.scale >= max(config.schedule.pyramid_scales)
        terms[EDGE_ALIGNMENT] = Term(edge_block, weight=np.sqrt(img.weight_edge) / (SIGMA_EDGE_PX * widen),
                                     loss=img.edge_loss if finest else robust.loss, f_scale=f_scale,
                                     name=EDGE_ALIGNMENT)
    if config.experimental.rendered_photometric:
        photo_block = PhotometricResidual(proxy, level.camera, level.T_world_lidar, level.photometric_samples(rng),
                                          RenderConfig())
        terms[PHOTOMETRIC] = Term(photo_block, weight=1.0 / img.sigma_intensity, loss=robust.loss,
                                  f_scale=robust.f_scale, name=PHOTOMETRIC)
    return terms


def photo_consistency_terms(level: LevelData, proxy: GaussianProxy, blocks: dict[str, ParameterBlock],
                            config: CalibrationConfig, contour_window: int, priority: np.ndarray,
                            rng: np.random.Generator, depth_maps: DepthMaps | None = None
                            ) -> tuple[list[Term], dict[str, ParameterBlock]]:
    """Photo-consistency and the exposure gauge under the current extrinsic and geometry, and the
    blocks to start from (the observed colours at their least-squares values). ``depth_maps``
    keeps the visibility renders from one call to the next."""
    img = config.image
    values = {k: b.value for k, b in blocks.items()}
    current = proxy_from_values(proxy, values)
    T_lidar_world = se3_inverse(level.T_world_lidar)
    frames = [int(t) for t in level.frames]
    obs = select_observations(current, level.camera, {t: values[EXTRINSIC] @ T_lidar_world[t] for t in frames},
                              {t: level.images[t] for t in frames}, img.gaussians, rng, min_views=img.min_views,
                              depth_margin=VSM_TAU, priority=priority,
                              edge_window_px=contour_window, occluders_world={
                                  t: transform_points(level.T_world_lidar[t], p) for t, p in level.data.moving.items()},
                              depth_maps=depth_maps)
    if obs.n_gaussians < MIN_OBSERVED_GAUSSIANS:
        raise DegenerateError(f"only {obs.n_gaussians} Gaussians are seen in {img.min_views} frames "
                              "with image texture: too little overlap between the LiDAR map and the images")
    block = PhotoConsistencyResidual(proxy, level.camera, level.T_world_lidar, obs, level.images,
                                     group_cell_m=config.covariance.cell_m)
    blocks = {**blocks, "colors": ParameterBlock("colors", fitted_colors(block, values))}
    log.debug("photo-consistency: %d observations of %d Gaussians", len(obs), obs.n_gaussians)
    robust = config.robust
    return [Term(block, weight=1.0 / img.sigma_intensity, loss=robust.loss, f_scale=robust.f_scale, name=PHOTOMETRIC),
            Term(ExposureGaugeResidual(proxy, frames[0]), weight=EXPOSURE_GAUGE_WEIGHT, name="exposure_gauge")], blocks


# ------------------------------------------------------------------------------ the executor
@dataclass
class RunState:
    """What the executor carries from stage to stage."""

    blocks: dict[str, ParameterBlock]
    records: list[StageRecord] = field(default_factory=list)
    rotation_at_run: dict[str, np.ndarray] = field(default_factory=dict)
    last_image_result: SolveResult | None = None
    last_image_terms: list[Term] = field(default_factory=list)
    converged: bool = False
    #: the extrinsic before and after the current level's last round
    last_round: tuple[np.ndarray, np.ndarray] | None = None
    undone: list[Finding] = field(default_factory=list)
    depth_maps: DepthMaps = field(default_factory=DepthMaps)

    @property
    def T_cam_lidar(self) -> np.ndarray:
        return self.blocks[EXTRINSIC].value


@dataclass(frozen=True)
class StageContext:
    """What every stage of one run reads."""

    config: CalibrationConfig
    proxy: GaussianProxy
    priority: np.ndarray
    contour_window: int
    T_cam_lidar_gt: np.ndarray | None
    T_cam_lidar_init: np.ndarray
    start: StartUncertainty


def stage_rng(seed: int, level: int, rnd: int, stage: int) -> np.random.Generator:
    """The random generator of one stage run, seeded from its place in the schedule."""
    return np.random.default_rng([seed, level + 1, rnd + 1, stage + 1])


def _stage_terms(stage: Stage, level: LevelData, fixed: dict[str, Term], state: RunState, ctx: StageContext,
                 rnd: int, rng: np.random.Generator) -> tuple[list[Term], list[Term]]:
    """(all terms, image terms) of a stage run; may refit the colours in ``state.blocks``."""
    depth: list[Term] = []
    if SPARSE_DEPTH in stage.terms:
        warmup = (stage.name not in state.rotation_at_run) if stage.warmup == "first_run" else rnd == 0
        depth = depth_terms(level, ctx.proxy, state.T_cam_lidar, ctx.config, DENSE_DEPTH in stage.terms and not warmup,
                            rng)
    image: list[Term] = []
    if PHOTOMETRIC in stage.terms and not ctx.config.experimental.rendered_photometric:
        image, state.blocks = photo_consistency_terms(level, ctx.proxy, state.blocks, ctx.config, ctx.contour_window,
                                                      ctx.priority, rng, state.depth_maps)
    image += [fixed[name] for name in (EDGE_ALIGNMENT, PHOTOMETRIC) if name in stage.terms and name in fixed]
    return depth + image, image


def run_stage(stage: Stage, index: int, level: LevelData, fixed: dict[str, Term], state: RunState,
              ctx: StageContext, rnd: int, say: ProgressCallback) -> bool:
    """Run one stage, or skip it by its refit rule; returns whether it ran."""
    R_now = state.T_cam_lidar[:3, :3]
    if stage.refit_deg is not None and stage.name in state.rotation_at_run:
        if rotation_angle_deg(R_now @ state.rotation_at_run[stage.name].T) <= stage.refit_deg:
            return False
    say(f"{stage.name} (scale {level.scale:g}, round {rnd + 1})")
    rng = stage_rng(ctx.config.seed, level.level.index, rnd, index)
    terms, image_terms = _stage_terms(stage, level, fixed, state, ctx, rnd, rng)
    state.rotation_at_run[stage.name] = R_now
    if not terms:
        return False
    T_before = state.T_cam_lidar
    blocks_before, last_image_before = state.blocks, (state.last_image_result, state.last_image_terms)
    if stage.rotation_only:
        terms = [replace(term, block=TangentColumns(term.block, EXTRINSIC, slice(3, 6))) for term in terms]
        rotating = {**state.blocks, EXTRINSIC: ParameterBlock.se3_rotation(EXTRINSIC, T_before)}
        res = solve(terms, rotating, list(stage.blocks), stage.options)
        state.blocks = {**state.blocks, EXTRINSIC: ParameterBlock.se3(EXTRINSIC, res.values[EXTRINSIC])}
    else:
        res = solve(terms, state.blocks, list(stage.blocks), stage.options)
        state.blocks = dict(res.blocks)
        if EXTRINSIC in stage.blocks and image_terms:
            state.last_image_result, state.last_image_terms = res, image_terms
    state.records.append(_record(stage.name, level.scale, rnd, res, T_before, state.T_cam_lidar))
    if EXTRINSIC in stage.blocks:
        _undo_if_walked_off(stage, level, rnd, state, ctx, blocks_before, last_image_before)
    if EXTRINSIC in stage.blocks and ctx.T_cam_lidar_gt is not None:
        err = calibration_error(state.T_cam_lidar, ctx.T_cam_lidar_gt)
        log.info("error against the ground truth: E_r %.4f deg, E_t %.4f m", err.rotation_deg, err.translation_m)
    return True


def _undo_if_walked_off(stage: Stage, level: LevelData, rnd: int, state: RunState, ctx: StageContext,
                        blocks_before: dict[str, ParameterBlock],
                        last_image_before: tuple[SolveResult | None, list[Term]]) -> None:
    """Undo a stage that took the extrinsic beyond the start's stated uncertainty (a correct
    answer lies within it), and record that: the basin guard of every stage."""
    moved_deg, moved_m = _extrinsic_delta(ctx.T_cam_lidar_init, state.T_cam_lidar)
    if not beyond_start(moved_deg, moved_m, ctx.start, rotation_only=stage.rotation_only):
        return
    finest = level.scale == max(ctx.config.schedule.pyramid_scales)
    kind = FindingKind.WALKED_OFF if finest else FindingKind.STAGE_UNDONE
    message = (f"the {stage.name} stage (scale {level.scale:g}, round {rnd + 1}) took the extrinsic "
               f"{moved_deg:.2f} deg / {moved_m:.3f} m from the start, beyond its stated uncertainty of "
               f"{ctx.start.rotation_deg:g} deg / {ctx.start.translation_m:g} m: undone"
               + ("; at the finest level the image terms pull the extrinsic off" if finest else ""))
    log.warning("%s", message)
    state.undone.append(Finding(kind, message, {"stage": stage.name, "level": level.scale, "round": rnd,
                                                "moved_deg": moved_deg, "moved_m": moved_m,
                                                "start_rotation_deg": ctx.start.rotation_deg,
                                                "start_translation_m": ctx.start.translation_m}))
    state.blocks = blocks_before
    state.last_image_result, state.last_image_terms = last_image_before


def run_schedule(schedule: tuple[Level, ...], data: FrameData, state: RunState, ctx: StageContext,
                 say: ProgressCallback) -> RunState:
    """Run every level's stages, round after round, until its tolerance or its round cap."""
    for level_spec in schedule:
        level = LevelData(data, level_spec)
        state.converged, state.last_round = False, None
        fixed = level_terms(level, ctx.proxy, ctx.config, state.T_cam_lidar,
                            stage_rng(ctx.config.seed, level_spec.index, -1, -1))
        for rnd in range(level_spec.max_rounds):
            T_round = state.T_cam_lidar
            for index, stage in enumerate(level_spec.stages):
                run_stage(stage, index, level, fixed, state, ctx, rnd, say)
            if level_spec.tol_rotation_deg is None or level_spec.tol_translation_m is None:
                break  # an edges-only level has no tolerance: it hands over to the next level
            state.last_round = (T_round, state.T_cam_lidar)
            dr, dt = _extrinsic_delta(T_round, state.T_cam_lidar)
            if dr < level_spec.tol_rotation_deg and dt < level_spec.tol_translation_m:
                state.converged = True
                break
    return state


def _record(stage: str, level: float, rnd: int, res: SolveResult, T_before: np.ndarray, T_after: np.ndarray
            ) -> StageRecord:
    dr, dt = _extrinsic_delta(T_before, T_after)
    log.info("%s (scale %.2f, round %d): cost %.4g -> %.4g in %d it (%s); extrinsic moved %.4f deg, %.4f m",
             stage, level, rnd, res.initial_cost, res.cost, res.n_iterations, res.message, dr, dt)
    return StageRecord(stage, level, rnd, res.status, res.message, res.n_iterations, res.initial_cost, res.cost,
                       tuple(res.cost_history), dr, dt, res.wall_time_s,
                       {name: float(c) for name, c in res.term_costs.items()})


# ------------------------------------------------------------------------------ calibrate()
def check_frame_count(n_frames: int, config: CalibrationConfig, name: str) -> None:
    """:class:`ConfigError` when ``n_frames`` cannot give photo-consistency its views: every
    observed Gaussian must be seen in ``image.min_views`` frames."""
    need = config.image.min_views
    if n_frames < need:
        raise ConfigError(f"{name}: {n_frames} frame{'s' if n_frames != 1 else ''}, but photo-consistency needs each "
                          f"Gaussian seen in image.min_views = {need} frames: give at least {need} frames")


def _inputs(sequence: Sequence, T_cam_lidar_init: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(T_init, T_world_lidar) of a run, or :class:`ConfigError`."""
    if sequence.T_world_lidar is None:
        raise ConfigError(f"{sequence.name} has no LiDAR poses: estimate them first (lsq_calib.odometry)")
    if T_cam_lidar_init is None:
        T_cam_lidar_init = sequence.T_cam_lidar_init
    if T_cam_lidar_init is None:
        raise ConfigError("no initial extrinsic: pass T_cam_lidar_init (e.g. lsq_calib.metrics.axis_aligned_extrinsic())")
    return np.asarray(T_cam_lidar_init, dtype=float), np.asarray(sequence.T_world_lidar, dtype=float)


def load_frame_data(sequence: Sequence, T_world_lidar: np.ndarray, proxy: GaussianProxy,
                    config: CalibrationConfig, moving: list[np.ndarray] | None = None) -> FrameData:
    """Keyframes chosen by motion, their grey images, scans and edge features at full resolution;
    ``moving``: per scan of the sequence, (M_t,) bool points on moving objects."""
    s = config.schedule
    excitation = select_keyframes(T_world_lidar, s.max_frames, s.keyframe_min_motion_m,
                                  s.keyframe_min_motion_m / KEYFRAME_M_PER_DEG)
    frames = np.asarray(excitation.frames, dtype=int)
    log.info("keyframes: %d of %d frames (%s), path %.1f m, rotation range %.1f deg", len(frames), len(sequence),
             excitation.selection, excitation.path_length_m, excitation.rotation_range_deg)
    grays = {int(i): _gray(sequence.image(int(i))) for i in frames}
    scans = {int(i): sequence.scan(int(i)) for i in frames}
    # the scans' depth edges and the images' edges (dense texture removed if asked), at full resolution
    edges = {t: (lidar_edge_points(scans[t]), structure_edges(grays[t], config.image.texture_max_density))
             for t in scans}
    on_moving: dict[int, np.ndarray] = {}
    if moving is not None:  # the depth targets are the static scene's: the proxy holds no moving object
        on_moving = {t: scans[t][moving[t], :3] for t in scans}
        scans = {t: scans[t][~moving[t]] for t in scans}
    return FrameData(sequence.camera, T_world_lidar, frames, grays, scans, proxy.means, edges,
                     config.image.edges_on, excitation, on_moving)


def decide_edge_term(data: FrameData, T_init: np.ndarray, config: CalibrationConfig) -> tuple[FrameData, Finding | None, dict]:
    """Switch the edge term off when its edges in view lie in fewer than ``image.edge_min_cells``
    world cells: the points of one structure are one correlated group, and a term fed by a
    couple of poles pulled the extrinsic 0.9 deg in one round while claiming millimetres."""
    if not data.edge_term:
        return data, None, {"edge_term": False}
    cell_m, min_cells = config.covariance.cell_m, config.image.edge_min_cells
    n_points, n_cells = edge_support(data.camera, T_init, data.T_world_lidar,
                                     {t: pts for t, (pts, _) in data.edges.items()}, cell_m)
    log.info("edge term: %d LiDAR depth-edge points in view, in %d world cells of %g m", n_points, n_cells, cell_m)
    decision = {"edge_term": n_cells >= min_cells, "edge_points": n_points, "edge_cells": n_cells}
    if n_cells >= min_cells:
        return data, None, decision
    finding = Finding(FindingKind.EDGE_TERM_OFF,
                      f"edge term off: the LiDAR depth edges in view lie in only {n_cells} world cells of {cell_m:g} m "
                      f"(image.edge_min_cells={min_cells}): too few structures to constrain the extrinsic: "
                      "photo-consistency alone, edge-only levels skipped",
                      {"cells": n_cells, "min_cells": min_cells, "points": n_points})
    log.warning("%s", finding.message)
    return replace(data, edge_term=False), finding, decision


def calibrate(
    sequence: Sequence,
    config: CalibrationConfig = CalibrationConfig(),
    T_cam_lidar_init: np.ndarray | None = None,
    progress: ProgressCallback | None = None,
    start_uncertainty: StartUncertainty | None = None,
) -> CalibrationResult:
    """Estimate ``T_cam_lidar`` of a sequence, with its 6x6 covariance, findings and verdict.

    Parameters
    ----------
    sequence : frames with LiDAR poses (``sequence.T_world_lidar``; run
        :func:`lsq_calib.odometry.estimate_lidar_poses` first for data without poses) and an
        undistorted camera.
    config : :class:`~lsq_calib.config.CalibrationConfig`.
    T_cam_lidar_init : (4, 4) initial extrinsic; default the dataset's own initial guess.
    progress : called with a short text before each stage (for progress bars).
    start_uncertainty : how far ``T_cam_lidar_init`` may be from the truth (default
        :data:`lsq_calib.verdict.DEFAULT_START_UNCERTAINTY`); a stage that takes the extrinsic
        beyond it is undone, and at the finest level that fails the result.

    An answer that lies farther from the start than one LM basin, and is not already
    ``failed``, is checked by ``schedule.far_move_starts - 1`` more runs from draws around the
    start (:func:`lsq_calib.multistart.consensus`): it is ``failed`` when they disagree.

    Raises
    ------
    ConfigError : no poses, no initial extrinsic, a distorted camera.
    DegenerateError : too few LiDAR or image samples to constrain the problem.
    DivergedError : the optimisation produced non-finite values.
    """
    t_start = time.perf_counter()
    given = sequence
    timings: dict[str, float] = {}
    T_init, T_world_lidar = _inputs(sequence, T_cam_lidar_init)
    check_frame_count(len(sequence), config, sequence.name)
    say = progress or (lambda text: None)
    deskew = config.map.deskew and sequence.sweep is not None
    if deskew:
        log.info("scans de-skewed from the LiDAR motion (%s)", sequence.sweep)
        sequence = deskewed_sequence(sequence, T_world_lidar, cast(SweepModel, sequence.sweep))

    say("building the Gaussian proxy")
    t = time.perf_counter()
    proxy_config = config.proxy_config()
    moving = None
    if config.map.remove_moving_objects and len(sequence) > 1:
        moving = moving_scan_points(sequence, [sequence.scan(i) for i in range(len(sequence))], T_world_lidar,
                                    proxy_config)
    proxy = build_proxy(sequence, T_world_lidar, T_init, proxy_config, moving=moving)
    window, thickness = contour_window_px(proxy.means, proxy_config.neighbours)
    log.info("map surfaces %.1f mm thick (median): contour views dropped (%d px window)", 1e3 * thickness, window)
    timings["proxy"] = time.perf_counter() - t

    t = time.perf_counter()
    data, edge_finding, decisions = decide_edge_term(load_frame_data(sequence, T_world_lidar, proxy, config, moving),
                                                     T_init, config)
    schedule = build_schedule(config, edge_term=data.edge_term)
    decisions.update(deskewed=deskew, moving_points=None if moving is None else int(sum(int(m.sum()) for m in moving)),
                     contour_window_px=window, map_thickness_m=thickness,
                     pyramid_scales=[level.scale for level in schedule], frames=[int(f) for f in data.frames],
                     excitation=data.excitation.as_dict())
    timings["data"] = time.perf_counter() - t

    t = time.perf_counter()
    blocks = {name: ParameterBlock(name, v) for name, v in proxy_values(proxy).items()}
    start = start_uncertainty or DEFAULT_START_UNCERTAINTY
    T_first = T_init
    if config.schedule.coarse_search_step_deg > 0 and data.edge_term:
        say("coarse rotation search")
        t_search = time.perf_counter()
        search = coarse_rotation_search(data.camera, T_init, data.edges, start, config.schedule.coarse_search_step_deg)
        timings["grid_start"] = time.perf_counter() - t_search
        T_first = search.T_cam_lidar
        decisions.update(coarse_search_turned_deg=search.turned_deg, coarse_search_score=[search.score_start,
                                                                                          search.score_best])
        if sequence.T_cam_lidar_gt is not None:
            err = calibration_error(T_first, sequence.T_cam_lidar_gt)
            log.info("error against the ground truth: E_r %.4f deg, E_t %.4f m", err.rotation_deg, err.translation_m)
    blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, T_first)
    # one uniform key per Gaussian for the weighted draws of observations: the selection then
    # changes between rounds only where visibility or image gradients change
    priority = np.random.default_rng(config.seed).uniform(1e-12, 1.0, size=len(proxy.means))
    ctx = StageContext(config, proxy, priority, window, sequence.T_cam_lidar_gt, T_init, start)
    state = run_schedule(schedule, data, RunState(blocks), ctx, say)
    log.info("visibility depth maps: %d rendered, %d reused", state.depth_maps.renders, state.depth_maps.reuses)
    timings["optimisation"] = time.perf_counter() - t
    # the optimisation's split: LM in the geometry stages, everything else (image stages, their
    # terms' set-up and renders) in the image stages
    timings["geometry"] = sum(r.wall_time_s for r in state.records if r.stage == "geometry")
    timings["image_stages"] = timings["optimisation"] - timings["geometry"]

    t = time.perf_counter()
    uncertainty = _uncertainty(state, config)
    timings["covariance"] = time.perf_counter() - t
    findings = ([edge_finding] if edge_finding else []) + state.undone + uncertainty.findings
    if not state.converged and state.records:
        findings += _unsettled(state, schedule[-1].max_rounds, config, uncertainty.covariance)
    t = time.perf_counter()
    verdict = _verdict(data, T_init, state.T_cam_lidar, start, findings, schedule, config, uncertainty.covariance)
    timings["verdict"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    log.info("verdict: %s%s", verdict.status.value, "".join(f"; {r}" for r in verdict.reasons))
    result = _result(sequence, config, state, proxy, uncertainty, T_init, tuple(findings), verdict, decisions, timings)
    return _far_move_consensus(result, given, config, progress, start)


def _far_move_consensus(result: CalibrationResult, sequence: Sequence, config: CalibrationConfig,
                        progress: ProgressCallback | None, start: StartUncertainty) -> CalibrationResult:
    """``result``, or, when its answer lies beyond one LM basin from its start
    (:func:`~lsq_calib.verdict.beyond_basin`) and nothing failed it already, ``result`` judged
    with ``schedule.far_move_starts - 1`` more runs from draws around the start
    (:func:`lsq_calib.multistart.drawn_runs`). The answer stays
    ``result``'s; its verdict becomes the consensus's (``failed`` when the runs disagree) and its
    ``timings_s`` gain ``far_move_starts`` (the extra runs, s), included in ``total``."""
    n_starts = config.schedule.far_move_starts
    checks = result.verdict.checks
    if (n_starts <= 1 or result.verdict.status is Status.FAILED
            or not beyond_basin(checks["moved_deg"], checks["moved_m"])):
        return result
    from .multistart import consensus, drawn_runs  # they build on calibrate()

    log.warning("the answer lies %.2f deg / %.3f m from the start, beyond one basin (%g deg / %g m and the "
                "estimate's slack): %d more starts to check that it is the right minimum", checks["moved_deg"],
                checks["moved_m"], BASIN_DEG, BASIN_M, n_starts - 1)
    t = time.perf_counter()
    runs = [result] + drawn_runs(sequence, config, result.T_cam_lidar_init, n_starts, start, progress, "check start")
    extra = time.perf_counter() - t
    best = consensus(runs, answer=0)  # the check changes the verdict, not the answer
    timings = {**best.timings_s, "far_move_starts": extra, "total": result.timings_s["total"] + extra}
    return replace(best, timings_s=timings)


def edge_cross_check(data: FrameData, level: Level, T_cam_lidar: np.ndarray, config: CalibrationConfig
                     ) -> tuple[float, float, np.ndarray, str] | None:
    """(deg, m, xi (6,), solver message) that the edge term alone, all six degrees of freedom
    free, moves ``T_cam_lidar`` at ``level`` (``xi``: the move as a left perturbation, [rho (m),
    phi (rad)]); ``None`` without the edge term.

    Edge alignment and photo-consistency observe the extrinsic through different physics (one
    frame's depth edges against its image edges; the texture's agreement across views); at a
    right answer the edge term's own minimum lies within the answer's error (on the KITTI
    sample 0.07-0.12 deg / 0.7-1.2 cm from every converged start, all at one point).
    """
    if not data.edge_term:
        return None
    terms = level_terms(LevelData(data, level), None, replace(config, experimental=replace(  # type: ignore[arg-type]
        config.experimental, rendered_photometric=False)), T_cam_lidar, np.random.default_rng(0))
    if EDGE_ALIGNMENT not in terms:
        return None
    res = solve([terms[EDGE_ALIGNMENT]], {EXTRINSIC: ParameterBlock.se3(EXTRINSIC, T_cam_lidar)}, [EXTRINSIC],
                SolverOptions(max_iterations=config.schedule.image_iterations, min_diagonal=MIN_DIAGONAL))
    T_edge = res.values[EXTRINSIC]
    moved_deg, moved_m = _extrinsic_delta(T_cam_lidar, T_edge)
    return moved_deg, moved_m, se3_log(T_edge @ se3_inverse(T_cam_lidar)), res.message


def _verdict(data: FrameData, T_init: np.ndarray, T_final: np.ndarray, start: StartUncertainty,
             findings: list[Finding], schedule: tuple[Level, ...], config: CalibrationConfig,
             covariance: np.ndarray) -> Verdict:
    """The verdict from the findings, the edge distance at the start and the end, and the edge
    term's own minimum near the answer (appends its own findings to ``findings``)."""
    cross = edge_cross_check(data, schedule[-1], T_final, config) if schedule else None
    if cross is not None:
        moved_deg, moved_m, xi, message = cross
        sigmas = _mahalanobis(xi, covariance)
        log.info("edge term alone moves the answer %.3f deg / %.3f m, %.1f sigma (%s)", moved_deg, moved_m, sigmas,
                 message)
        disagree = terms_disagree(moved_deg, moved_m, sigmas, message)
        if disagree is not None:
            findings.append(disagree)
    edge_init = edge_distance_px(data.camera, T_init, data.edges)
    edge_final = edge_distance_px(data.camera, T_final, data.edges)
    worse = edges_worse(edge_init, edge_final)
    if worse is not None:
        findings.append(worse)
    moved_deg, moved_m = _extrinsic_delta(T_init, T_final)
    checks = {"edge_init_px": edge_init, "edge_final_px": edge_final, "moved_deg": moved_deg, "moved_m": moved_m,
              "start_rotation_deg": start.rotation_deg, "start_translation_m": start.translation_m,
              "path_length_m": data.excitation.path_length_m, "rotation_range_deg": data.excitation.rotation_range_deg}
    if cross is not None:
        checks.update(edge_alone_moved_deg=cross[0], edge_alone_moved_m=cross[1],
                      edge_alone_moved_sigmas=_mahalanobis(cross[2], covariance))
    return judge(findings, checks)


def _mahalanobis(xi: np.ndarray, covariance: np.ndarray) -> float:
    """``sqrt(xi^T C^-1 xi)`` (inf when the covariance is undetermined)."""
    if not np.all(np.isfinite(covariance)):
        return float("inf")
    return float(np.sqrt(max(float(xi @ np.linalg.solve(covariance, xi)), 0.0)))


# ------------------------------------------------------------------------------ uncertainty
@dataclass(frozen=True)
class Uncertainty:
    """The covariance step's outputs."""

    covariance: np.ndarray
    method: str
    eigen: EigenReport | None
    std: np.ndarray
    support: GeometricSupport | None
    findings: list[Finding]


def _uncertainty(state: RunState, config: CalibrationConfig) -> Uncertainty:
    """Covariance of the extrinsic at the last image stage (geometry fixed), its eigen report
    and the geometric-support check."""
    result, terms = state.last_image_result, state.last_image_terms
    if result is None:
        reason = ("every image stage was undone" if state.undone
                  else "no stage fitted the extrinsic to image terms: the schedule has no full level")
        return Uncertainty(np.full((6, 6), np.nan), "none", None, np.full(6, np.nan), None,
                           [Finding(FindingKind.NO_COVARIANCE, f"no covariance: {reason}", {"reason": reason})])
    if result.information is None or result.information.H is None or result.information.jacobian is None:
        # matrix-free solves keep no information matrix (and without final_linearisation none
        # at all): linearise the image terms once more, geometry fixed, for the covariance of
        # the extrinsic given the geometry
        result = solve(terms, state.blocks, [EXTRINSIC, "colors", "exposure"],
                       SolverOptions(max_iterations=0, keep_jacobian=True))
    try:
        method = cast(Literal["plain", "sandwich"], config.covariance.method)  # checked by CovarianceConfig
        cov = block_covariance(result, EXTRINSIC, method=method, variance="mad",
                               group_ids=_covariance_groups(terms, result), linear_solver="auto")
    except DegenerateError as exc:
        # e.g. fewer image samples than observed colours: the extrinsic's marginal is undefined
        finding = Finding(FindingKind.NO_COVARIANCE, f"no covariance: {exc}", {"reason": str(exc)})
        return Uncertainty(np.full((6, 6), np.nan), "none", None, np.full(6, np.nan), None, [finding])
    report = eigen_report(cov.cov)
    findings = [Finding(FindingKind.POORLY_CONSTRAINED, text, {"directions": list(report.poorly_constrained),
                                                               "std": report.std.tolist()})
                for text in report.warnings]
    support = _geometric_support(terms, result, cov.cov, config)
    if support is not None:
        findings += [Finding(FindingKind.UNOBSERVED_DIRECTION, text,
                             {"direction": support.directions[:, j].tolist(), "fraction": float(support.fractions[j]),
                              "displacement": support.displacements[:, j].tolist()})
                     for j, text in zip(support.unobserved, support.warnings)]
    return Uncertainty(cov.cov, cov.method, report, report.std, support, findings)


def _geometric_support(terms: list[Term], result: SolveResult, covariance: np.ndarray,
                       config: CalibrationConfig) -> GeometricSupport | None:
    """The geometric share of the extrinsic information, or ``None`` (check off, no photo-consistency)."""
    min_fraction = config.covariance.min_geometric_fraction
    if min_fraction <= 0:
        return None
    information = extrinsic_information(terms, result)
    if information is None:
        return None
    try:
        support = geometric_support(*information, covariance, min_fraction)
    except DegenerateError as exc:
        log.info("no geometric-support check: %s", exc)
        return None
    log.info("geometric share of the extrinsic information per direction (smallest first): %s",
             " ".join(f"{f:.2g}" for f in support.fractions))
    for line in support.warnings:
        log.warning("%s", line)
    return support


class _GroupedBlock(Protocol):
    """A residual block that labels its rows with independent groups (every block of the image terms)."""

    def sample_groups(self, tile_px: int) -> np.ndarray: ...


def _covariance_groups(terms: list[Term], result: SolveResult) -> np.ndarray:
    """Independent groups of the residual rows for the sandwich, each term's own
    ``sample_groups``: world cells for photo-consistency and edge alignment, (frame, image tile)
    for the rendered terms."""
    groups = np.zeros(result.residuals.size, dtype=np.int64)
    offset = 0
    for term in terms:
        ids = cast(_GroupedBlock, term.block).sample_groups(RENDERED_TILE_PX)
        groups[result.term_slices[term.name]] = ids + offset
        offset += int(ids.max()) + 1 if len(ids) else 0
    return groups


def _unsettled(state: RunState, rounds: int, config: CalibrationConfig, covariance: np.ndarray) -> list[Finding]:
    """The findings of a run whose last level ended by its round cap (``rounds``): NOT_CONVERGED,
    and STILL_MOVING when its last round moved the extrinsic beyond the answer's own covariance
    (:func:`lsq_calib.verdict.still_moving`)."""
    s = config.schedule
    if state.last_round is None:  # the last level is edges-only: its last stage's move
        moved_deg, moved_m = state.records[-1].delta_rotation_deg, state.records[-1].delta_translation_m
        sigmas = float("nan")
    else:
        T_before, T_after = state.last_round
        moved_deg, moved_m = _extrinsic_delta(T_before, T_after)
        sigmas = _mahalanobis(se3_log(T_after @ se3_inverse(T_before)), covariance)
    findings = [Finding(FindingKind.NOT_CONVERGED,
                        f"the extrinsic still moved {moved_deg:.3f} deg / {100 * moved_m:.1f} cm in the last round "
                        f"(schedule.max_rounds={s.max_rounds}, tolerance {s.tol_rotation_deg:g} deg / "
                        f"{100 * s.tol_translation_m:g} cm): not converged; a large last move means the run may have "
                        "walked off (try another start)",
                        {"last_round_deg": moved_deg, "last_round_m": moved_m, "last_round_sigmas": sigmas,
                         "tol_rotation_deg": s.tol_rotation_deg, "tol_translation_m": s.tol_translation_m})]
    log.info("not converged: the last round moved the extrinsic %.4f deg / %.4f m, %.2f sigma", moved_deg, moved_m,
             sigmas)
    moving = still_moving(moved_deg, moved_m, sigmas, rounds)
    if moving is not None:
        log.warning("%s", moving.message)
        findings.append(moving)
    return findings


def _result(sequence: Sequence, config: CalibrationConfig, state: RunState, proxy: GaussianProxy,
            uncertainty: Uncertainty, T_init: np.ndarray, findings: tuple[Finding, ...], verdict: Verdict,
            decisions: dict[str, Any],
            timings: dict[str, float]) -> CalibrationResult:
    T_est = state.T_cam_lidar
    gt = sequence.T_cam_lidar_gt
    active = tuple(name for name in config.active_terms if name != EDGE_ALIGNMENT or decisions["edge_term"])
    final_proxy = proxy_from_values(proxy, {k: b.value for k, b in state.blocks.items() if k != EXTRINSIC})
    return CalibrationResult(
        T_cam_lidar=T_est,
        T_lidar_cam=se3_inverse(T_est),
        covariance=uncertainty.covariance,
        std_translation_m=uncertainty.std[:3],
        std_rotation_deg=uncertainty.std[3:],
        eigen=uncertainty.eigen,
        geometric_support=uncertainty.support,
        covariance_method=uncertainty.method,
        stages=tuple(state.records),
        converged=state.converged,
        active_terms=active,
        T_cam_lidar_init=T_init,
        pose_source=sequence.pose_source,
        error=None if gt is None else calibration_error(T_est, gt),
        error_init=None if gt is None else calibration_error(T_init, gt),
        findings=findings,
        verdict=verdict,
        decisions=decisions,
        timings_s=timings,
        n_gaussians=len(proxy.means),
        config=config,
        proxy=final_proxy,
    )
