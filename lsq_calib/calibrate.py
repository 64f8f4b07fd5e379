"""``calibrate()``: block-coordinate Levenberg-Marquardt over the Gaussian proxy (the library call).

Status (measured, README "Calibration results"): on the synthetic default scene 2 deg / 0.2 m
starts end at 0.12-0.15 deg and 1.3-1.7 cm (the issue's target is 0.1 deg / 2 cm; the rotation
error is a roll about the optical axis that both image terms share). On the real KITTI sample
starts end at 0.06-0.19 deg / 0.9-1.6 cm in 203-304 s alone (before the image terms were made
continuous at the image border one start in five ran off 0.38 m along the optical axis; that
start now converges). The covariance is over-confident on full runs (the true error is
several sigma): it does not include the model and convergence errors.

The image term is photo-consistency at the Gaussian centres
(:mod:`lsq_calib.residuals.photo_consistency`): every observed Gaussian has one colour that all
frames seeing it must agree on. The paper's rendered-pixel photometric term stays available
(``photometric="rendered"``); at CPU-affordable sample counts its colours absorb the
misalignment and it does not converge.

Schedule (DESIGN.md section 5; the paper's gradient decoupling as block-coordinate descent)::

    build the proxy from the accumulated scans under T_cam_lidar_init
    for each pyramid level (coarse to fine):
        coarser than edges_only_below_scale: T_cam_lidar <- LM on edge alignment alone; next level
        for each round:
            geometry   <- LM on sparse [+ dense] inverse depth        (extrinsic, appearance fixed)
            appearance, T_cam_lidar <- LM on photometric [+ reprojection], Schur on T_cam_lidar
                                                                       (geometry fixed)
            stop when the extrinsic update is below tolerance
    covariance of T_cam_lidar at the last appearance + extrinsic solution

The first geometry fit is the warm-up (sparse depth only); dense depth joins from the second on.
The geometry is refitted only when the rotation moved by ``geometry_refit_deg`` since the last
fit (the depth residuals see only the rotation). With ``gradient_decoupling=False`` the two stages are replaced by one joint LM
over every block and every residual (the paper's "Base").
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import cv2
import numpy as np

from .camera import Camera
from .covariance import EigenReport, block_covariance, eigen_report
from .datasets.base import Sequence
from .errors import ConfigError, DegenerateError
from .geometry import rotation_angle_deg, se3_inverse, transform_points
from .metrics import CalibrationError, calibration_error
from .mapping import surface_thickness
from .observability import MIN_GEOMETRIC_FRACTION, GeometricSupport, extrinsic_information, geometric_support
from .proxy import GaussianProxy, ProxyConfig, build_proxy
from .render import RenderConfig
from .residuals import (
    APPEARANCE_BLOCKS,
    EXTRINSIC,
    GEOMETRY_BLOCKS,
    DenseDepthResidual,
    FrameSamples,
    PhotometricResidual,
    ReprojectionResidual,
    ExposureGaugeResidual,
    PhotoConsistencyResidual,
    VSM_BETA,
    VSM_TAU,
    SparseDepthResidual,
    TangentColumns,
    proxy_from_values,
    proxy_values,
)
from .residuals.base import world_cell_groups
from .residuals.edge_alignment import (
    EdgeAlignmentResidual,
    EdgeFrame,
    canny_edges,
    distance_field,
    lidar_edge_points,
    points_in_view,
)
from .residuals.photo_consistency import fitted_colors, select_observations
from .sampling import (
    dense_inverse_depth_image,
    gradient_pixel_samples,
    lidar_inverse_depth_samples,
    sample_image,
)
from .solver import ParameterBlock, SolveResult, SolverOptions, Term, solve

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str], None]


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of :func:`calibrate` (defaults live here only).

    Attributes
    ----------
    pyramid_scales : image scales of the coarse-to-fine levels, relative to the dataset camera.
    max_rounds : geometry / appearance+extrinsic alternations per level.
    tol_rotation_deg, tol_translation_m : a round whose extrinsic update is below both ends the level
        (at the finest level; divided by the scale at coarser ones).
    geometry_iterations, appearance_iterations, joint_iterations : LM iterations per stage.
    max_frames : frames that contribute residuals (evenly spread; all when the sequence is shorter).
    photometric : ``"consistency"`` (default: the image at each observed Gaussian's projected centre
        against its colour, :mod:`lsq_calib.residuals.photo_consistency`, observations re-selected
        each round) or ``"rendered"`` (the rendered proxy colour at pixel samples,
        :class:`~lsq_calib.residuals.PhotometricResidual`; on the synthetic default its colours
        absorb the misalignment and it does not converge, kept for comparison).
    consistency_gaussians, consistency_min_views, consistency_min_gradient : Gaussians drawn per
        round (weighted by image gradient), frames each must be seen in, and the gradient
        (intensity per pixel) below which a Gaussian carries no signal.
    consistency_edge_window_px : views whose rendered depth varies by more than the soft mask's
        margin over this window (pixels of the level) are dropped: occluding contours, where the
        image mixes foreground and background differently in each frame and where a Gaussian a
        little off the true silhouette reads the wrong side. ``None`` (default): decided from the
        map, :attr:`contour_window_auto_px` when its median local thickness
        (:func:`lsq_calib.mapping.surface_thickness`) exceeds :attr:`sharp_map_thickness_m`, else
        :attr:`contour_window_sharp_px`; 0 keeps every view. Measured from 2 deg / 0.2 m (with the
        edge term, weight 100): on the real KITTI sample (map 1.5 cm thick) contours kept walked to
        1.6 deg, dropped over 5 px gave 0.13-0.19 deg; harness start #2 ended at 0.13 deg with 5 px
        and 0.31 deg with 3 px. On the noise-free synthetic default (map < 1 mm thick), started at
        the truth at full resolution without the edge term, photo-consistency ended 0.140 deg off in
        roll with the contours kept and 0.053 deg with a 3 px window; from 2 deg (seeds 0, 1, with
        edges) kept 0.098 / 0.101 deg, 3 px 0.059 / 0.056 deg, 5 px 0.038 deg (seed 0) with sigmas
        2-5x larger (ty 25 mm).
    contour_window_auto_px, contour_window_sharp_px, sharp_map_thickness_m : the automatic rule
        above (px of the level, px of the level, m).
    consistency_max_depth_ratio : a Gaussian's view is used only when its depth is at most this
        times the Gaussian's depth in its nearest view (0, the default: every view). Far views read
        a texture edge blurred over a footprint that grows with depth (with depth squared along
        the road), so at the truth they disagree with near views. Photo-consistency alone from the
        truth (full resolution, 10 frames, one round): straight open road 6.4 cm off with every
        view, 3.0 cm at 1.5 (2.0: 7.9 cm; 1.25 kept too few views and ran off); synthetic default
        1.8 -> 0.9 cm. Full schedule at 1.5 from 2 deg / 0.2 m: KITTI sample #1, #2, axis-aligned
        0.052, 0.089, 0.116 deg / 2.7, 2.3, 2.3 cm (every view: 0.167, 0.128, 0.138 deg /
        3.3, 3.2, 2.9 cm); synthetic seeds 0-9 0.052-0.065 deg / 1.2-1.5 cm (every view:
        0.052-0.066 deg / 1.0-1.2 cm). Off by default because the parallax it removes is what
        fixes the translation: the sigmas grew 2-3x (synthetic full runs 11-19 mm), and on the
        20 short covariance runs (10 frames, 1.6 m apart) sigma_z reached 6-9 cm, the street
        scene was flagged poorly constrained and sigma was 7-24x the RMS error.
    photometric_pixels, depth_pixels, reprojection_pixels : samples per frame and level.
    reprojection_offsets : frame offsets ``s`` of the reprojection pairs ``(t, t+s)``.
    sigma_intensity : expected photometric noise, intensity units (images in [0, 1]).
    sigma_inv_depth : expected inverse-depth noise, 1/m.
    weight_reprojection, weight_sparse_depth, weight_dense_depth : the paper's lambdas.
    loss, f_scale : robust loss of every term (IRLS) and its threshold in sigmas.
    vsm_beta, vsm_tau : sharpness (1/m) and relative depth margin of the volumetric soft mask.
    gradient_decoupling, dense_depth, soft_mask, reprojection : ablation switches. The
        reprojection term is off by default: it renders depth with Jacobians at every pair's
        samples in every LM evaluation (several times the photometric term's cost), and its
        benefit in this schedule is not measured yet; before the photo-consistency term it
        alone took 2 deg / 0.2 m to 0.8 deg / 0.12 m on the synthetic default.
    min_diagonal : floor of the Marquardt damping diagonal, in whitened units (1/sigma^2 per unit of
        the parameter): Gaussians that a few samples barely see got logit and colour steps of 1e5
        with the solver's default floor (1e-6) and every geometry step was rejected.
    geometry_initial_lambda : initial LM damping of the geometry stage (the splat geometry is
        strongly non-linear: at 1e-3 the first steps moved means by tens of metres).
    appearance_prefit_iterations : LM iterations on colours and exposures alone (extrinsic fixed) at
        the start of each level. Off by default: with it, the following appearance + extrinsic
        stage did not move the extrinsic at all (0.0002 deg from a 2 deg start), which shows the
        photometric term with free colours has a stationary point at the start.
    appearance_solver : ``"schur"`` (Schur complement on the extrinsic; the appearance block of the
        consistency term is diagonal plus the exposures, an arrow matrix solved exactly) or
        ``"cgnr"`` (matrix-free CG over extrinsic + appearance; 4x faster than Schur with the
        rendered photometric term, whose colours are coupled).
    edge_alignment : the LiDAR depth edges of each frame's own scan against the image's Canny
        edges (:mod:`lsq_calib.residuals.edge_alignment`), in the appearance + extrinsic stages.
        Photo-consistency alone barely sees a roll about the direction of travel (the rig moves
        along its optical axis); on the real KITTI sample runs without it walked 0.7-4 deg in roll.
    edge_min_cells : the edge term is used only when the LiDAR depth edges in view (selected
        frames, initial extrinsic) fall in at least this many world cells of
        ``covariance_cell_m``; otherwise it is switched off, with the edge-only coarse levels
        (see ``edges_only_below_scale``), and the result says so. The points
        of one structure are one correlated group, and a term fed by a couple of poles (the
        straight open road: 145 edge points in 2 cells, against 93 cells on the synthetic
        street) pulled the extrinsic 0.9 deg in one round at weight 100 while its sandwich
        covariance, with two groups, claimed millimetres.
    sigma_edge_px : expected point-to-edge distance noise, pixels of the level.
    edge_max_px : the distance field's clip, pixels of the level (its capture range). The edges
        are always those of the full-resolution image; at a coarser level the clip, the field's
        blur and sigma are widened by ``1 / scale`` (measured at the truth with a 40 px clip and
        4 px blur at full resolution: one convex basin over +-3 deg on every axis, minimum at the
        truth on the KITTI sample and the synthetic default).
    weight_edge : lambda of the edge term. 100 by default: the photo-consistency residuals are
        strongly correlated (their sandwich covariance is hundreds of times the plain one on the
        KITTI sample), so at equal per-residual weights they outvote the edges, and on real data
        their rotation is biased (cost profiles at the truth on the KITTI sample: the consistency
        cost still falls 2 deg away in roll while the edge cost has its minimum within 0.1 deg
        of the truth on every axis). Measured from 2 deg / 0.2 m: KITTI sample 0.19 deg / 1.1 cm
        (weight 100, contours dropped; without edges 4.2 deg / 17 cm); synthetic default
        0.12 deg / 2.5 cm (weight 100), 0.15 deg / 6.1 cm (1000), 0.11 deg / 1.5 cm (no edges),
        all before the edge points followed the scan rings and sharp maps dropped contour views.
    covariance_method : ``"sandwich"`` (each term's groups of correlated residuals, see
        ``covariance_cell_m`` and ``covariance_tile_px``, taken as independent) or ``"plain"``.
    covariance_tile_px : tile edge of the sandwich groups of rendered terms, pixels of the finest level.
    min_geometric_fraction : flag directions of the extrinsic whose photo-consistency information
        is geometric (survives a slide of the texture along the surfaces,
        :mod:`lsq_calib.observability`) for less than this fraction (0 disables the check).
        Measured smallest fractions: straight open road 5e-6 and 5e-4 (flagged), synthetic street
        5e-3 (short run; none of the 20 short covariance runs flagged), KITTI sample about 1e-2
        (six benchmark runs, none flagged).
    covariance_cell_m : edge of the world cells that group the photo-consistency observations
        and the edge points for the sandwich (all views of the Gaussians in a cell, all frames'
        edge points in a cell, are one group), m.
    edges_only_below_scale : pyramid levels coarser than this (and not the finest) turn the
        extrinsic about the camera centre to fit the edge term alone, one LM stage with geometry,
        appearance and the camera centre untouched (needs ``edge_alignment``). On the real KITTI
        sample, from one of five 2 deg / 0.2 m starts, photo-consistency at 1/4 resolution moved
        the translation 0.37 m the wrong way in its first stage and the run never recovered
        (0.82 deg / 0.39 m); the edge term with free translation did the same (0.53 m, and
        0.28 m on the synthetic default), since at that blur the translation trades against the
        rotation along a shallow valley (both measured before the image terms were made
        continuous at the image border, which also cured that start). The coarse level's three
        geometry fits also took a third of the run time. 0 keeps photo-consistency at every level.
    geometry_refit_deg : the geometry stage runs again only when the extrinsic rotation moved by
        more than this since the last geometry fit (the depth residuals see only the rotation;
        always at the first round of the first level). With 0.5 deg, 2 rounds and 20 iterations
        a run took half the time but kept 5-9 cm of translation error on the synthetic default
        (the image stages converge linearly under IRLS and were cut short); the defaults are the
        measured slower schedule.
    proxy, render : settings of the proxy construction and of the renderer.
    seed : pixel sampling seed.
    """

    pyramid_scales: tuple[float, ...] = (0.25, 0.5, 1.0)
    max_rounds: int = 3
    tol_rotation_deg: float = 0.01
    tol_translation_m: float = 0.002
    geometry_iterations: int = 3
    appearance_iterations: int = 30
    joint_iterations: int = 10
    max_frames: int = 20
    photometric: str = "consistency"
    consistency_gaussians: int = 20000
    consistency_min_views: int = 3
    consistency_min_gradient: float = 0.02
    consistency_edge_window_px: int | None = None
    contour_window_auto_px: int = 5
    contour_window_sharp_px: int = 3
    sharp_map_thickness_m: float = 0.005
    consistency_max_depth_ratio: float = 0.0
    photometric_pixels: int = 3000
    depth_pixels: int = 2000
    reprojection_pixels: int = 1500
    reprojection_offsets: tuple[int, ...] = (1,)
    sigma_intensity: float = 0.03
    sigma_inv_depth: float = 0.01
    weight_reprojection: float = 0.5
    weight_sparse_depth: float = 1.0
    weight_dense_depth: float = 1.0
    loss: str = "huber"
    f_scale: float = 2.0
    vsm_beta: float = VSM_BETA
    vsm_tau: float = VSM_TAU
    gradient_decoupling: bool = True
    dense_depth: bool = True
    soft_mask: bool = True
    reprojection: bool = False
    edge_alignment: bool = True
    sigma_edge_px: float = 2.0
    edge_max_px: float = 10.0
    edge_min_cells: int = 10
    weight_edge: float = 100.0
    appearance_prefit_iterations: int = 0
    min_diagonal: float = 1.0
    geometry_initial_lambda: float = 10.0
    appearance_solver: str = "schur"
    covariance_method: str = "sandwich"
    covariance_tile_px: int = 32
    covariance_cell_m: float = 2.0
    min_geometric_fraction: float = MIN_GEOMETRIC_FRACTION
    geometry_refit_deg: float = 0.05
    edges_only_below_scale: float = 0.5
    proxy: ProxyConfig = field(default_factory=lambda: ProxyConfig(grayscale=True))
    render: RenderConfig = field(default_factory=RenderConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.pyramid_scales or min(self.pyramid_scales) <= 0 or max(self.pyramid_scales) > 1:
            raise ConfigError("pyramid_scales must be a non-empty tuple of scales in (0, 1]")
        if self.photometric not in ("consistency", "rendered"):
            raise ConfigError(f"photometric must be 'consistency' or 'rendered', got {self.photometric!r}")
        if self.consistency_gaussians < 10 or self.consistency_min_views < 2:
            raise ConfigError("consistency_gaussians >= 10 and consistency_min_views >= 2 are required")
        if self.appearance_solver not in ("cgnr", "schur"):
            raise ConfigError(f"appearance_solver must be 'cgnr' or 'schur', got {self.appearance_solver!r}")
        if self.covariance_method not in ("sandwich", "plain"):
            raise ConfigError(f"covariance_method must be 'sandwich' or 'plain', got {self.covariance_method!r}")
        if min(self.contour_window_auto_px, self.contour_window_sharp_px,
               0 if self.consistency_edge_window_px is None else self.consistency_edge_window_px) < 0:
            raise ConfigError("contour windows (consistency_edge_window_px, contour_window_*_px) must be >= 0")
        if self.consistency_max_depth_ratio != 0 and not self.consistency_max_depth_ratio >= 1:
            raise ConfigError(f"consistency_max_depth_ratio must be 0 (off) or >= 1, got {self.consistency_max_depth_ratio}")
        if not (self.sigma_edge_px > 0 and self.edge_max_px > 0 and self.weight_edge >= 0):
            raise ConfigError("sigma_edge_px > 0, edge_max_px > 0 and weight_edge >= 0 are required")
        if self.edges_only_below_scale < 0:
            raise ConfigError("edges_only_below_scale must be >= 0")
        if not 0 <= self.min_geometric_fraction < 1:
            raise ConfigError(f"min_geometric_fraction must be in [0, 1), got {self.min_geometric_fraction}")
        if self.max_rounds < 1 or self.max_frames < 2:
            raise ConfigError("max_rounds >= 1 and max_frames >= 2 are required")

    def edges_only(self, scale: float) -> bool:
        """Whether the pyramid level at ``scale`` fits the extrinsic to the edge term alone."""
        return (self.edge_alignment and self.weight_edge > 0 and scale < self.edges_only_below_scale
                and scale < max(self.pyramid_scales))

    @property
    def active_terms(self) -> tuple[str, ...]:
        names = ["sparse_depth"]
        if self.dense_depth:
            names.append("dense_depth" + ("" if self.soft_mask else " (no soft mask)"))
        names.append("photometric")
        if self.reprojection:
            names.append("reprojection")
        if self.edge_alignment:
            names.append("edge_alignment")
        return tuple(names)


@dataclass(frozen=True)
class StageRecord:
    """One LM stage of the schedule (``term_costs``: final cost of each residual term by name)."""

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
        the covariance NaN, when the information cannot determine it; ``warnings`` says why).
    geometric_support : directions the scene geometry and motion leave unobserved, which the
        covariance cannot show (:mod:`lsq_calib.observability`; ``None`` when not checked).
    covariance_method : how the covariance was corrected for correlated pixels.
    stages : every LM stage in order, with status and cost history.
    converged : the last level ended by the extrinsic tolerance (not by ``max_rounds``).
    active_terms : residual blocks that were used; ablation switches in ``config``.
    T_cam_lidar_init : the start.
    pose_source : where the LiDAR poses came from.
    error, error_init : errors against the ground truth (when the dataset has one).
    warnings : poorly constrained directions and other findings the user must read.
    timings_s : wall time per phase.
    n_gaussians : size of the proxy.
    config : the effective configuration.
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
    warnings: tuple[str, ...]
    timings_s: dict[str, float]
    n_gaussians: int
    config: CalibrationConfig
    proxy: GaussianProxy = field(repr=False)


# ---------------------------------------------------------------------------------- helpers
def _select_frames(n: int, max_frames: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(int))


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


class _Problem:
    """Per-level data of the calibration: frames, images, depth targets, pixel samples."""

    def __init__(self, sequence: Sequence, T_world_lidar: np.ndarray, frames: np.ndarray,
                 grays: dict[int, np.ndarray], scans: dict[int, np.ndarray], map_world: np.ndarray,
                 config: CalibrationConfig, scale: float, rng: np.random.Generator) -> None:
        self.scale = float(scale)
        self.camera = sequence.camera.scaled(scale)
        self.T_world_lidar = T_world_lidar
        self.frames = frames
        self.config = config
        self.rng = rng
        # every image a residual reads: the residual frames and the reprojection targets
        self.images = {t: _level_image(g, self.camera.width, self.camera.height) for t, g in grays.items()}
        self.scans = scans
        self.map_world = map_world

    # -- depth targets depend on the current rotation (virtual camera [R | 0])
    def depth_samples(self, R_cam_lidar: np.ndarray) -> tuple[list[FrameSamples], list[FrameSamples]]:
        cfg = self.config
        sparse, dense = [], []
        # all sparse draws first: the sparse samples do not depend on whether dense depth is on
        for t in self.frames:
            px, inv = lidar_inverse_depth_samples(self.camera, R_cam_lidar, self.scans[t])
            if len(px) > cfg.depth_pixels:
                keep = self.rng.choice(len(px), cfg.depth_pixels, replace=False)
                px, inv = px[keep], inv[keep]
            sparse.append(FrameSamples(int(t), px, inv))
        for t in self.frames if cfg.dense_depth else ():
            T_virtual = np.eye(4)
            T_virtual[:3, :3] = R_cam_lidar
            T_cam_world_virtual = T_virtual @ se3_inverse(self.T_world_lidar[t])
            inv_img = dense_inverse_depth_image(self.camera, T_cam_world_virtual, self.map_world)
            v, u = np.nonzero(inv_img > 0)
            if len(u) > cfg.depth_pixels:
                keep = self.rng.choice(len(u), cfg.depth_pixels, replace=False)
                u, v = u[keep], v[keep]
            dense.append(FrameSamples(int(t), np.c_[u, v].astype(float), inv_img[v, u]))
        return sparse, dense

    def photometric_samples(self) -> list[FrameSamples]:
        out = []
        for t in self.frames:
            px = gradient_pixel_samples(self.images[t], self.config.photometric_pixels, self.rng)
            out.append(FrameSamples(int(t), px, sample_image(self.images[t], px).reshape(len(px), -1)))
        return out

    def reprojection_pairs(self) -> list[tuple[FrameSamples, int]]:
        pairs = []
        for t in self.frames:
            for s in self.config.reprojection_offsets:
                target = int(t) + s
                if target not in self.images:
                    continue
                px = gradient_pixel_samples(self.images[t], self.config.reprojection_pixels, self.rng)
                pairs.append((FrameSamples(int(t), px, sample_image(self.images[t], px).reshape(len(px), -1)), target))
        return pairs


def _record(stage: str, level: float, rnd: int, res: SolveResult, T_before: np.ndarray, T_after: np.ndarray) -> StageRecord:
    dr, dt = _extrinsic_delta(T_before, T_after)
    log.info("%s (scale %.2f, round %d): cost %.4g -> %.4g in %d it (%s); extrinsic moved %.4f deg, %.4f m",
             stage, level, rnd, res.initial_cost, res.cost, res.n_iterations, res.message, dr, dt)
    return StageRecord(stage, level, rnd, res.status, res.message, res.n_iterations, res.initial_cost, res.cost,
                       tuple(res.cost_history), dr, dt, res.wall_time_s,
                       {name: float(c) for name, c in res.term_costs.items()})


def _log_error(sequence: Sequence, T_cam_lidar: np.ndarray) -> None:
    if sequence.T_cam_lidar_gt is not None:
        err = calibration_error(T_cam_lidar, sequence.T_cam_lidar_gt)
        log.info("error against the ground truth: E_r %.4f deg, E_t %.4f m", err.rotation_deg, err.translation_m)


def needed_image_frames(frames: np.ndarray, offsets: tuple[int, ...], n: int, reprojection: bool) -> list[int]:
    """Frames whose images the residuals read: the sampled frames and their reprojection targets."""
    out = set(int(t) for t in frames)
    if reprojection:
        out |= {int(t) + s for t in frames for s in offsets if 0 <= int(t) + s < n}
    return sorted(out)


def calibrate(
    sequence: Sequence,
    config: CalibrationConfig = CalibrationConfig(),
    T_cam_lidar_init: np.ndarray | None = None,
    progress: ProgressCallback | None = None,
) -> CalibrationResult:
    """Estimate ``T_cam_lidar`` of a sequence, with its 6x6 covariance and diagnostics.

    Parameters
    ----------
    sequence : frames with LiDAR poses (``sequence.T_world_lidar``; run
        :func:`lsq_calib.odometry.estimate_lidar_poses` first for data without poses) and an
        undistorted camera.
    config : :class:`CalibrationConfig`.
    T_cam_lidar_init : (4, 4) initial extrinsic; default the dataset's own initial guess.
    progress : called with a short text before each stage (for progress bars).

    Raises
    ------
    ConfigError : no poses, no initial extrinsic, a distorted camera.
    DegenerateError : too few LiDAR or image samples to constrain the problem.
    DivergedError : the optimisation produced non-finite values.
    """
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    if sequence.T_world_lidar is None:
        raise ConfigError(f"{sequence.name} has no LiDAR poses: estimate them first (lsq_calib.odometry)")
    if T_cam_lidar_init is None:
        T_cam_lidar_init = sequence.T_cam_lidar_init
    if T_cam_lidar_init is None:
        raise ConfigError("no initial extrinsic: pass T_cam_lidar_init (e.g. lsq_calib.metrics.axis_aligned_extrinsic())")
    T_init = np.asarray(T_cam_lidar_init, dtype=float)
    T_world_lidar = np.asarray(sequence.T_world_lidar, dtype=float)
    n = len(sequence)
    rng = np.random.default_rng(config.seed)
    say = progress or (lambda text: None)

    say("building the Gaussian proxy")
    t = time.perf_counter()
    proxy = build_proxy(sequence, T_world_lidar, T_init, config.proxy)
    if config.consistency_edge_window_px is None:
        thickness = surface_thickness(proxy.means, config.proxy.neighbours)
        window = (config.contour_window_auto_px if thickness > config.sharp_map_thickness_m
                  else config.contour_window_sharp_px)
        log.info("map surfaces %.1f mm thick (median): contour views %s", 1e3 * thickness,
                 f"dropped ({window} px window)" if window else "kept")
        config = replace(config, consistency_edge_window_px=window)  # the result records the choice
    timings["proxy"] = time.perf_counter() - t

    t = time.perf_counter()
    frames = _select_frames(n, config.max_frames)
    image_frames = needed_image_frames(frames, config.reprojection_offsets, n, config.reprojection)
    grays = {i: _gray(sequence.image(i)) for i in image_frames}
    scans = {int(i): sequence.scan(int(i)) for i in frames}
    map_world = proxy.means  # the accumulated, voxelised static map
    # edge alignment: the scans' depth edges and the images' Canny edges, both at full resolution
    edges = ({t: (lidar_edge_points(scans[t]), canny_edges(grays[t])) for t in scans} if config.edge_alignment else {})
    notes: list[str] = []  # findings for the result's warnings
    if edges:
        n_points, n_cells = edge_support(sequence.camera, T_init, T_world_lidar, edges, config.covariance_cell_m)
        log.info("edge term: %d LiDAR depth-edge points in view, in %d world cells of %g m", n_points, n_cells,
                 config.covariance_cell_m)
        if n_cells < config.edge_min_cells:
            notes.append(f"edge term off: the LiDAR depth edges in view lie in only {n_cells} world cells of "
                         f"{config.covariance_cell_m:g} m (edge_min_cells={config.edge_min_cells}): too few "
                         "structures to constrain the extrinsic: photo-consistency alone, edge-only levels skipped")
            log.warning("%s", notes[-1])
            edges = {}
            # the edge-only coarse levels go too: photo-consistency there, translation free, ran
            # the straight open road 6.9 m off in its first stage
            config = replace(config, edge_alignment=False,  # the result records the choice
                             pyramid_scales=tuple(s for s in config.pyramid_scales if not config.edges_only(s)))
    timings["data"] = time.perf_counter() - t

    values: dict[str, np.ndarray] = proxy_values(proxy)
    blocks = {name: ParameterBlock(name, v) for name, v in values.items()}
    blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, T_init)
    stages: list[StageRecord] = []
    last_appearance: SolveResult | None = None
    last_terms: list[Term] = []
    converged = False
    t = time.perf_counter()
    finest = max(config.pyramid_scales)
    # one uniform key per Gaussian for the weighted draws of observations: the selection then
    # changes between rounds only where visibility or image gradients change
    priority = rng.uniform(1e-12, 1.0, size=len(proxy.means))
    R_geometry_fit: np.ndarray | None = None
    for scale in config.pyramid_scales:
        problem = _Problem(sequence, T_world_lidar, frames, grays, scans, map_world, config, scale, rng)
        converged = False
        tol_r, tol_t = config.tol_rotation_deg * finest / scale, config.tol_translation_m * finest / scale
        # one set of pixel samples per level for the rendered terms: a new draw each round let
        # colours seen by few samples drift and made each round's first cost jump
        level_terms = _level_image_terms(problem, proxy, config, sequence.camera, edges, blocks[EXTRINSIC].value)
        if config.edges_only(scale):
            say(f"edge alignment (scale {scale:g})")
            T_before = blocks[EXTRINSIC].value
            # rotation about the camera centre only: a translation step here ran 0.3-0.5 m the
            # wrong way (along the optical axis) on the KITTI sample and on the synthetic default
            edge_terms = [replace(term, block=TangentColumns(term.block, EXTRINSIC, slice(3, 6)))
                          for term in level_terms if term.name == "edge_alignment"]
            if edge_terms:
                rotating = dict(blocks)
                rotating[EXTRINSIC] = ParameterBlock.se3_rotation(EXTRINSIC, blocks[EXTRINSIC].value)
                res = solve(edge_terms, rotating, [EXTRINSIC],
                            SolverOptions(max_iterations=config.appearance_iterations,
                                          min_diagonal=config.min_diagonal))
                blocks = {**blocks, EXTRINSIC: ParameterBlock.se3(EXTRINSIC, res.values[EXTRINSIC])}
                stages.append(_record("edges", scale, 0, res, T_before, blocks[EXTRINSIC].value))
                _log_error(sequence, blocks[EXTRINSIC].value)
            continue
        if config.appearance_prefit_iterations > 0:
            # fit the appearance to this level's samples before the extrinsic may move
            say(f"appearance (scale {scale:g})")
            T_before = blocks[EXTRINSIC].value
            image_terms, blocks = _round_image_terms(problem, proxy, blocks, level_terms, config, priority)
            res = solve(image_terms, blocks, list(APPEARANCE_BLOCKS),
                        replace(_appearance_options(config), max_iterations=config.appearance_prefit_iterations,
                                schur_block=None, keep_jacobian=False))
            blocks = dict(res.blocks)
            stages.append(_record("appearance", scale, -1, res, T_before, blocks[EXTRINSIC].value))
        for rnd in range(config.max_rounds):
            T_before = blocks[EXTRINSIC].value
            if config.gradient_decoupling:
                R_now = blocks[EXTRINSIC].value[:3, :3]
                moved_deg = np.inf if R_geometry_fit is None else float(rotation_angle_deg(R_now @ R_geometry_fit.T))
                if moved_deg > config.geometry_refit_deg:
                    say(f"geometry (scale {scale:g}, round {rnd + 1})")
                    depth_terms = _depth_terms(problem, proxy, blocks[EXTRINSIC].value, config,
                                               warmup=R_geometry_fit is None)
                    res = solve(depth_terms, blocks, list(GEOMETRY_BLOCKS),
                                SolverOptions(max_iterations=config.geometry_iterations, linear_solver="cgnr",
                                              cg_rtol=1e-4, cg_maxiter=100, min_diagonal=config.min_diagonal,
                                              initial_lambda=config.geometry_initial_lambda))
                    blocks = dict(res.blocks)
                    R_geometry_fit = R_now
                    stages.append(_record("geometry", scale, rnd, res, T_before, blocks[EXTRINSIC].value))
                say(f"appearance + extrinsic (scale {scale:g}, round {rnd + 1})")
                image_terms, blocks = _round_image_terms(problem, proxy, blocks, level_terms, config, priority)
                res = solve(image_terms, blocks, [EXTRINSIC, *APPEARANCE_BLOCKS], _appearance_options(config))
                stage_name = "appearance+extrinsic"
            else:
                say(f"joint (scale {scale:g}, round {rnd + 1})")
                depth_terms = _depth_terms(problem, proxy, blocks[EXTRINSIC].value, config, warmup=(rnd == 0))
                image_terms, blocks = _round_image_terms(problem, proxy, blocks, level_terms, config, priority)
                res = solve(depth_terms + image_terms, blocks, [EXTRINSIC, *APPEARANCE_BLOCKS, *GEOMETRY_BLOCKS],
                            SolverOptions(max_iterations=config.joint_iterations, linear_solver="cgnr",
                                          cg_rtol=1e-4, cg_maxiter=100, min_diagonal=config.min_diagonal,
                                          initial_lambda=config.geometry_initial_lambda))
                stage_name = "joint"
            last_terms = image_terms
            blocks = dict(res.blocks)
            last_appearance = res
            stages.append(_record(stage_name, scale, rnd, res, T_before, blocks[EXTRINSIC].value))
            _log_error(sequence, blocks[EXTRINSIC].value)
            dr, dtr = _extrinsic_delta(T_before, blocks[EXTRINSIC].value)
            if dr < tol_r and dtr < tol_t:
                converged = True
                break
    timings["optimisation"] = time.perf_counter() - t

    T_est = blocks[EXTRINSIC].value
    t = time.perf_counter()
    assert last_appearance is not None
    if last_appearance.information.H is None or last_appearance.information.jacobian is None:
        # matrix-free solves keep no information matrix: linearise the image terms once more,
        # geometry fixed, for the covariance of the extrinsic given the geometry
        last_appearance = solve(last_terms, blocks, [EXTRINSIC, *APPEARANCE_BLOCKS],
                                SolverOptions(max_iterations=0, keep_jacobian=True))
    group_ids = _covariance_groups(last_terms, last_appearance, config)
    warnings: list[str] = list(notes)
    try:
        cov_est = block_covariance(last_appearance, EXTRINSIC, method=config.covariance_method,
                                   variance="mad", group_ids=group_ids, linear_solver="auto")
        covariance, covariance_method = cov_est.cov, cov_est.method
        report: EigenReport | None = eigen_report(covariance)
        std = report.std
        warnings += report.warnings
        support = _geometric_support(last_terms, last_appearance, covariance, config)
        if support is not None:
            warnings += support.warnings
    except DegenerateError as exc:
        # e.g. fewer image samples than observed colours: the extrinsic's marginal is undefined
        covariance, covariance_method, report, std = np.full((6, 6), np.nan), "none", None, np.full(6, np.nan)
        support = None
        warnings.append(f"no covariance: {exc}")
    timings["covariance"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    if not converged:
        last = stages[-1]
        # measured on the KITTI sample: settled runs moved 0.03-0.05 deg in their last round, the
        # one that ran off along the optical axis 0.15 deg / 4 cm (rounds of 0.4-1.1 deg before)
        warnings.append(f"the extrinsic still moved {last.delta_rotation_deg:.3f} deg / "
                        f"{100 * last.delta_translation_m:.1f} cm in the last round (max_rounds={config.max_rounds}, "
                        f"tolerance {config.tol_rotation_deg:g} deg / {100 * config.tol_translation_m:g} cm): "
                        "not converged; a large last move means the run may have walked off (try another start)")
    gt = sequence.T_cam_lidar_gt
    final_proxy = proxy_from_values(proxy, {k: b.value for k, b in blocks.items() if k != EXTRINSIC})
    return CalibrationResult(
        T_cam_lidar=T_est,
        T_lidar_cam=se3_inverse(T_est),
        covariance=covariance,
        std_translation_m=std[:3],
        std_rotation_deg=std[3:],
        eigen=report,
        geometric_support=support,
        covariance_method=covariance_method,
        stages=tuple(stages),
        converged=converged,
        active_terms=config.active_terms,
        T_cam_lidar_init=T_init,
        pose_source=sequence.pose_source,
        error=None if gt is None else calibration_error(T_est, gt),
        error_init=None if gt is None else calibration_error(T_init, gt),
        warnings=tuple(warnings),
        timings_s=timings,
        n_gaussians=len(proxy.means),
        config=config,
        proxy=final_proxy,
    )


def edge_support(camera: Camera, T_cam_lidar: np.ndarray, T_world_lidar: np.ndarray,
                 edges: dict[int, tuple[np.ndarray, np.ndarray]], cell_m: float) -> tuple[int, int]:
    """(points, world cells of edge ``cell_m``) of the LiDAR depth-edge points in view over the
    frames of ``edges`` (frame -> (edge points (P, 3) LiDAR frame, image edges))."""
    in_world = [transform_points(T_world_lidar[t], points_in_view(camera, T_cam_lidar, points, margin=0.0)[:, :3])
                for t, (points, _) in edges.items()]
    p_world = np.concatenate(in_world) if in_world else np.zeros((0, 3))
    if len(p_world) == 0:
        return 0, 0
    return len(p_world), int(world_cell_groups(p_world, cell_m).max()) + 1


def _appearance_options(config: CalibrationConfig) -> SolverOptions:
    if config.appearance_solver == "schur":
        return SolverOptions(max_iterations=config.appearance_iterations, schur_block=EXTRINSIC, keep_jacobian=True,
                             min_diagonal=config.min_diagonal)
    return SolverOptions(max_iterations=config.appearance_iterations, linear_solver="cgnr", cg_rtol=1e-6,
                         cg_maxiter=300, min_diagonal=config.min_diagonal)


def _depth_terms(problem: _Problem, proxy: GaussianProxy, T_cam_lidar: np.ndarray, config: CalibrationConfig,
                 warmup: bool) -> list[Term]:
    sparse, dense = problem.depth_samples(T_cam_lidar[:3, :3])
    if sum(len(s.pixels) for s in sparse) < 100:
        raise DegenerateError("fewer than 100 LiDAR points project into the images: check the initial extrinsic")
    w = 1.0 / config.sigma_inv_depth
    terms = [Term(SparseDepthResidual(proxy, problem.camera, problem.T_world_lidar, sparse, config.render),
                  weight=w * np.sqrt(config.weight_sparse_depth), loss=config.loss, f_scale=config.f_scale,
                  name="sparse_depth")]
    if config.dense_depth and not warmup and dense:
        block = DenseDepthResidual(proxy, problem.camera, problem.T_world_lidar, dense, beta=config.vsm_beta,
                                   tau=config.vsm_tau, use_soft_mask=config.soft_mask, render_config=config.render)
        scale = w * np.sqrt(config.weight_dense_depth)
        # the block's weights are sqrt(M W / sum(M W)); times sqrt(#samples) keeps the term's
        # scale comparable with the sparse term's (a mean over pixels, as in the paper).
        n_dense = sum(len(s.pixels) for s in dense)
        terms.append(Term(block, weight=lambda v, b=block: scale * np.sqrt(n_dense) * b.weights(v),
                          loss=config.loss, f_scale=config.f_scale, name="dense_depth"))
    return terms


def _level_image_terms(problem: _Problem, proxy: GaussianProxy, config: CalibrationConfig, full_camera: Camera,
                       edges: dict[int, tuple[np.ndarray, np.ndarray]], T_cam_lidar: np.ndarray) -> list[Term]:
    """Terms whose samples are fixed for a level: rendered photometric, reprojection, edge alignment.

    The edge term works on the full-resolution camera and edges at every level, its clip, blur and
    sigma widened by ``1 / scale`` (so in pixels of the level they are the configured ones), with
    the LiDAR edge points near the camera's view under the level's starting extrinsic.
    """
    w = 1.0 / config.sigma_intensity
    terms = []
    if config.edge_alignment and config.weight_edge > 0:
        widen = 1.0 / problem.scale
        max_px = config.edge_max_px * widen
        frames = []
        for t in (int(t) for t in problem.frames):
            if t not in edges:
                continue
            points, image_edges = edges[t]
            points = points_in_view(full_camera, T_cam_lidar, points, margin=0.0)
            if len(points):
                frames.append(EdgeFrame(t, points, distance_field(image_edges, max_px, smooth_sigma=widen),
                                        problem.T_world_lidar[t]))
        if frames:
            terms.append(Term(EdgeAlignmentResidual(full_camera, frames, max_px, group_cell_m=config.covariance_cell_m),
                              weight=np.sqrt(config.weight_edge) / (config.sigma_edge_px * widen), loss=config.loss,
                              f_scale=config.f_scale, name="edge_alignment"))
    if config.photometric == "rendered":
        terms.append(Term(PhotometricResidual(proxy, problem.camera, problem.T_world_lidar,
                                              problem.photometric_samples(), config.render),
                          weight=w, loss=config.loss, f_scale=config.f_scale, name="photometric"))
    if config.reprojection:
        pairs = problem.reprojection_pairs()
        if pairs:
            images = {t: img[:, :, None] for t, img in problem.images.items()}
            terms.append(Term(ReprojectionResidual(proxy, problem.camera, problem.T_world_lidar, pairs, images,
                                                   config.render),
                              weight=w * np.sqrt(config.weight_reprojection), loss=config.loss,
                              f_scale=config.f_scale, name="reprojection"))
    return terms


def _round_image_terms(problem: _Problem, proxy: GaussianProxy, blocks: dict[str, ParameterBlock],
                       level_terms: list[Term], config: CalibrationConfig, priority: np.ndarray
                       ) -> tuple[list[Term], dict[str, ParameterBlock]]:
    """The image terms of one appearance + extrinsic stage, and the blocks to start it from.

    With the consistency form the observations are selected again under the current extrinsic
    and geometry, and the observed colours start at their least-squares values.
    """
    if config.photometric == "rendered":
        return level_terms, blocks
    values = {k: b.value for k, b in blocks.items()}
    current = proxy_from_values(proxy, values)
    T_cam_lidar = values[EXTRINSIC]
    T_lidar_world = se3_inverse(problem.T_world_lidar)
    frames = [int(t) for t in problem.frames]
    obs = select_observations(current, problem.camera, {t: T_cam_lidar @ T_lidar_world[t] for t in frames},
                              {t: problem.images[t] for t in frames}, config.consistency_gaussians, problem.rng,
                              min_views=config.consistency_min_views, min_gradient=config.consistency_min_gradient,
                              depth_margin=config.vsm_tau, render_config=config.render, priority=priority,
                              edge_window_px=config.consistency_edge_window_px,
                              max_depth_ratio=config.consistency_max_depth_ratio)
    if obs.n_gaussians < 50:
        raise DegenerateError(f"only {obs.n_gaussians} Gaussians are seen in {config.consistency_min_views} frames "
                              "with image texture: too little overlap between the LiDAR map and the images")
    block = PhotoConsistencyResidual(proxy, problem.camera, problem.T_world_lidar, obs, problem.images,
                                     group_cell_m=config.covariance_cell_m)
    blocks = dict(blocks)
    blocks["colors"] = ParameterBlock("colors", fitted_colors(block, values))
    log.debug("photo-consistency: %d observations of %d Gaussians", len(obs), obs.n_gaussians)
    w = 1.0 / config.sigma_intensity
    terms = [Term(block, weight=w, loss=config.loss, f_scale=config.f_scale, name="photometric"),
             Term(ExposureGaugeResidual(proxy, frames[0]), weight=1e3, name="exposure_gauge")]
    return terms + level_terms, blocks


def _geometric_support(terms: list[Term], result: SolveResult, covariance: np.ndarray,
                       config: CalibrationConfig) -> GeometricSupport | None:
    """The geometric share of the extrinsic information, or ``None`` (check off, no photo-consistency)."""
    if config.min_geometric_fraction <= 0:
        return None
    information = extrinsic_information(terms, result)
    if information is None:
        return None
    try:
        support = geometric_support(*information, covariance, config.min_geometric_fraction)
    except DegenerateError as exc:
        log.info("no geometric-support check: %s", exc)
        return None
    log.info("geometric share of the extrinsic information per direction (smallest first): %s",
             " ".join(f"{f:.2g}" for f in support.fractions))
    for line in support.warnings:
        log.warning("%s", line)
    return support


def _covariance_groups(terms: list[Term], result: SolveResult, config: CalibrationConfig) -> np.ndarray:
    """Independent groups of the residual rows for the sandwich, each term's own
    ``sample_groups``: world cells for photo-consistency and edge alignment, (frame, image tile)
    for the rendered terms."""
    m = result.residuals.size
    groups = np.zeros(m, dtype=np.int64)
    offset = 0
    for term in terms:
        rows = result.term_slices[term.name]
        ids = term.block.sample_groups(config.covariance_tile_px)
        groups[rows] = ids + offset
        offset += int(ids.max()) + 1 if len(ids) else 0
    return groups
