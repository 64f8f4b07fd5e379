"""Settings of :func:`lsq_calib.calibrate.calibrate`, in small groups (defaults live here only).

Every field is user-facing: a ``--config`` file sets it under ``calibration:``, one mapping per
group (``calibration: {schedule: {max_rounds: 2}, image: {edges: false}}``). The proxy and
renderer have component settings of their own (:class:`lsq_calib.proxy.ProxyConfig`,
:class:`lsq_calib.render.RenderConfig`); :meth:`CalibrationConfig.proxy_config` derives the
proxy's from :class:`MapConfig`, and the renderer runs with its defaults.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from .errors import ConfigError


def _check(group: str, name: str, ok: bool, expected: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"calibration.{group}.{name} must be {expected}, got {value!r}")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive(value: Any) -> bool:
    return _finite(value) and value > 0


def _count(value: Any, minimum: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= minimum


@dataclass(frozen=True)
class ScheduleConfig:
    """The coarse-to-fine schedule of LM stages (:mod:`lsq_calib.schedule`).

    Attributes
    ----------
    pyramid_scales : image scales of the levels, coarse to fine, each in (0, 1] of the dataset camera.
    edges_only_below_scale : levels coarser than this (and not the finest) only turn the
        extrinsic about the camera centre to fit the edge term (0: none).
    max_rounds : geometry / image alternations per level.
    max_frames : frames that contribute residuals: keyframes spread evenly along the motion
        (:func:`lsq_calib.keyframes.select_keyframes`).
    keyframe_min_motion_m : a frame is a keyframe candidate only when the LiDAR moved at least
        this far, or turned at least ten times this many degrees, since the last one, m (a
        stop adds no copies; a crawl spaces its keyframes along the path).
    geometry_iterations, image_iterations : LM iterations of one geometry stage and of one
        appearance + extrinsic (or edges-only) stage.
    geometry_refit_deg : a geometry stage runs again only when the extrinsic rotation moved more
        than this since the last geometry fit, degrees.
    tol_rotation_deg, tol_translation_m : a round whose extrinsic update is below both ends the
        level (deg, m at the finest level; divided by the scale at coarser ones).
    step_tol_fraction : an image or edges stage ends before its iteration cap after two accepted
        LM steps in a row that turn and move the extrinsic by less than this fraction of
        ``tol_rotation_deg`` and ``tol_translation_m`` (scaled as they are) while the cost falls
        by less than 1e-5 of itself. 0: every stage runs to its cap.
    decoupled : gradient decoupling: geometry fitted to depth only, appearance and extrinsic to
        the image terms with the geometry fixed. ``False``: one joint LM over every block and
        every term per round (the paper's "Base").
    joint_iterations : LM iterations of one joint stage (``decoupled=False``).
    coarse_search_step_deg : before the LM stages, turn the start to the best rotation of a grid
        of this step (degrees) over the start's stated uncertainty, and finer grids around its
        best, scored by the edge evidence above chance (:mod:`lsq_calib.search`; needs the edge
        term). 0: off.
    far_move_starts : when the answer lies farther from the start than one LM basin
        (:func:`lsq_calib.verdict.beyond_basin`), calibrate from this many starts in all (the
        given one and draws around it, :mod:`lsq_calib.multistart`): the answer stays the given
        start's, ``failed`` when the starts disagree. 1: off (one start, whatever its move).
    """

    pyramid_scales: tuple[float, ...] = (0.25, 0.5, 1.0)
    edges_only_below_scale: float = 0.5
    max_rounds: int = 3
    max_frames: int = 20
    keyframe_min_motion_m: float = 0.1
    geometry_iterations: int = 3
    image_iterations: int = 30
    geometry_refit_deg: float = 0.05
    tol_rotation_deg: float = 0.01
    tol_translation_m: float = 0.002
    step_tol_fraction: float = 0.1
    decoupled: bool = True
    joint_iterations: int = 10
    coarse_search_step_deg: float = 1.0
    far_move_starts: int = 3

    def __post_init__(self) -> None:
        scales = self.pyramid_scales
        _check("schedule", "pyramid_scales", isinstance(scales, tuple) and len(scales) > 0
               and all(_finite(s) and 0 < s <= 1 for s in scales), "a non-empty list of scales in (0, 1]", scales)
        _check("schedule", "edges_only_below_scale", _finite(self.edges_only_below_scale)
               and self.edges_only_below_scale >= 0, "a number >= 0", self.edges_only_below_scale)
        _check("schedule", "max_rounds", _count(self.max_rounds, 1), "an integer >= 1", self.max_rounds)
        _check("schedule", "far_move_starts", _count(self.far_move_starts, 1), "an integer >= 1",
               self.far_move_starts)
        _check("schedule", "max_frames", _count(self.max_frames, 2), "an integer >= 2", self.max_frames)
        for name in ("geometry_iterations", "image_iterations", "joint_iterations"):
            _check("schedule", name, _count(getattr(self, name), 0), "an integer >= 0", getattr(self, name))
        _check("schedule", "keyframe_min_motion_m", _finite(self.keyframe_min_motion_m)
               and self.keyframe_min_motion_m >= 0, "a number >= 0", self.keyframe_min_motion_m)
        for name in ("geometry_refit_deg", "tol_rotation_deg", "tol_translation_m"):
            _check("schedule", name, _finite(getattr(self, name)), "a finite number", getattr(self, name))
        _check("schedule", "step_tol_fraction", _finite(self.step_tol_fraction) and self.step_tol_fraction >= 0,
               "a number >= 0", self.step_tol_fraction)
        _check("schedule", "decoupled", isinstance(self.decoupled, bool), "true or false", self.decoupled)
        _check("schedule", "coarse_search_step_deg", _finite(self.coarse_search_step_deg)
               and self.coarse_search_step_deg >= 0, "a number of degrees >= 0", self.coarse_search_step_deg)


@dataclass(frozen=True)
class DepthConfig:
    """The inverse-depth terms that fit the Gaussian geometry.

    Attributes
    ----------
    sigma_inv_depth : expected inverse-depth noise, 1/m.
    samples_per_frame : LiDAR (sparse) and map (dense) depth samples per frame and level.
    dense : dense depth anchoring: the accumulated map z-buffered into each virtual view, from the
        second geometry fit on (``False``: the frame's own scan only).
    soft_mask : the volumetric soft mask weights dense depth (``False``: weight 1).
    """

    sigma_inv_depth: float = 0.01
    samples_per_frame: int = 2000
    dense: bool = True
    soft_mask: bool = True

    def __post_init__(self) -> None:
        _check("depth", "sigma_inv_depth", _positive(self.sigma_inv_depth), "a number > 0", self.sigma_inv_depth)
        _check("depth", "samples_per_frame", _count(self.samples_per_frame, 1), "an integer >= 1",
               self.samples_per_frame)
        for name in ("dense", "soft_mask"):
            _check("depth", name, isinstance(getattr(self, name), bool), "true or false", getattr(self, name))


@dataclass(frozen=True)
class ImageConfig:
    """The image terms that fit appearance and extrinsic: photo-consistency and edge alignment.

    Attributes
    ----------
    sigma_intensity : expected photometric noise, intensity units (images in [0, 1]).
    gaussians : Gaussians drawn per round for photo-consistency (weighted by image gradient).
    min_views : frames a drawn Gaussian must be seen in.
    edges : the LiDAR depth edges of each frame's scan against the image's Canny edges.
    weight_edge : weight of the edge term relative to photo-consistency (a lambda, unitless).
    edge_loss_px : the robust loss threshold of the edge term, pixels of edge distance (at
        every pyramid level, in that level's pixels). It must lie above the distance field's
        floor: smoothed, the field reads 0.73 px on a straight edge, so a threshold below that
        (0.4 px, what ``robust.f_scale`` gave at weight 100) puts every point in the Huber loss's
        linear part, where its curvature is 0 and the covariance gets no information from edges.
    edge_loss : the robust loss of the edge term at the finest pyramid level (a name of
        :mod:`lsq_calib.robust`: ``"huber"``, ``"cauchy"``, ...), at the threshold
        ``edge_loss_px``; the coarser levels and every other term keep ``robust.loss``. A
        redescending loss (``"cauchy"``) lets go of the LiDAR edge points whose image edge Canny
        missed, which a Huber loss drags to whatever edge is near; at the coarse levels, 2 deg
        from the truth, it lets go of the far points too and lost the traffic scene's basin.
    edge_min_cells : the edge term is used only when the LiDAR depth edges in view lie in at
        least this many world cells (of ``covariance.cell_m``); otherwise it is switched off and
        the result records that decision.
    texture_max_density : drop the image edges where more than this fraction of a 15 px window
        are edges (dense texture: a hedge, foliage; :func:`lsq_calib.features.without_texture`);
        0 keeps every Canny edge. Off by default: 0.25 takes the KITTI-360 excerpt's coarse stage
        from 1.8-7.6 deg to 0.5-1.6 deg off, but cost the KITTI sample 0.02-0.05 deg (three
        starts, docs/results.md).
    """

    sigma_intensity: float = 0.03
    gaussians: int = 20000
    min_views: int = 3
    edges: bool = True
    weight_edge: float = 100.0
    edge_loss_px: float = 1.5
    edge_loss: str = "huber"
    edge_min_cells: int = 10
    texture_max_density: float = 0.0

    def __post_init__(self) -> None:
        _check("image", "sigma_intensity", _positive(self.sigma_intensity), "a number > 0", self.sigma_intensity)
        _check("image", "gaussians", _count(self.gaussians, 10), "an integer >= 10", self.gaussians)
        _check("image", "min_views", _count(self.min_views, 2), "an integer >= 2", self.min_views)
        _check("image", "edges", isinstance(self.edges, bool), "true or false", self.edges)
        _check("image", "weight_edge", _finite(self.weight_edge) and self.weight_edge >= 0, "a number >= 0",
               self.weight_edge)
        _check("image", "edge_loss_px", _positive(self.edge_loss_px), "a number > 0 (px)", self.edge_loss_px)
        from .robust import LOSSES

        _check("image", "edge_loss", self.edge_loss in LOSSES, f"one of {', '.join(LOSSES)}", self.edge_loss)
        _check("image", "edge_min_cells", _count(self.edge_min_cells, 0), "an integer >= 0", self.edge_min_cells)
        _check("image", "texture_max_density", _finite(self.texture_max_density) and 0 <= self.texture_max_density <= 1,
               "a number in [0, 1]", self.texture_max_density)

    @property
    def edges_on(self) -> bool:
        """Whether the edge term is asked for (switched on and weighted)."""
        return self.edges and self.weight_edge > 0


@dataclass(frozen=True)
class RobustConfig:
    """The robust loss of every term (IRLS).

    Attributes
    ----------
    loss : ``"huber"``, ``"cauchy"``, ``"soft_l1"``, ``"arctan"`` or ``"linear"`` (none).
    f_scale : the loss threshold, in sigmas of the whitened residual.
    """

    loss: str = "huber"
    f_scale: float = 2.0

    def __post_init__(self) -> None:
        from .robust import LOSSES

        _check("robust", "loss", self.loss in LOSSES, f"one of {', '.join(LOSSES)}", self.loss)
        _check("robust", "f_scale", _positive(self.f_scale), "a number > 0", self.f_scale)


@dataclass(frozen=True)
class CovarianceConfig:
    """The covariance of the extrinsic and the observability check.

    Attributes
    ----------
    method : ``"sandwich"`` (groups of correlated residuals taken as independent) or ``"plain"``.
    cell_m : edge of the world cells that group photo-consistency views and edge points, m.
    min_geometric_fraction : flag directions whose photo-consistency information survives a slide
        of the texture along the surfaces for less than this fraction (0: no check).
    """

    method: str = "sandwich"
    cell_m: float = 2.0
    min_geometric_fraction: float = 1e-3

    def __post_init__(self) -> None:
        _check("covariance", "method", self.method in ("sandwich", "plain"), "'sandwich' or 'plain'", self.method)
        _check("covariance", "cell_m", _positive(self.cell_m), "a number > 0", self.cell_m)
        _check("covariance", "min_geometric_fraction", _finite(self.min_geometric_fraction)
               and 0 <= self.min_geometric_fraction < 1, "a number in [0, 1)", self.min_geometric_fraction)


@dataclass(frozen=True)
class MapConfig:
    """The accumulated LiDAR map the Gaussian proxy is built from.

    Attributes
    ----------
    voxel_size_m : one Gaussian per voxel of this edge, m.
    remove_dynamic : drop map points where other scans see free space (moving objects).
    deskew : move each scan's points to where they lay at the frame's time, from the LiDAR's
        motion (the poses) and the dataset's sweep model (:mod:`lsq_calib.deskew`); datasets
        that state no sweep model (synthetic, already compensated) are used as stored. Off by
        default: it brings the LiDAR edges closer to the image edges at the truth (KITTI-360
        10.45 -> 9.57 px), but a full run on the KITTI sample ended 0.206 deg off with it and
        0.185 deg without (start #2), and KITTI-360 stayed failed.
    remove_moving_objects : find moving objects as clusters registered across neighbouring scans
        (:mod:`lsq_calib.dynamic`), leave their points out of the map, and drop the
        photo-consistency views they occlude. Catches the vehicles alongside at a crawl that
        the free-space test misses (it sees through nothing they left).
    """

    voxel_size_m: float = 0.10
    remove_dynamic: bool = True
    deskew: bool = False
    remove_moving_objects: bool = False

    def __post_init__(self) -> None:
        _check("map", "voxel_size_m", _positive(self.voxel_size_m), "a number > 0", self.voxel_size_m)
        _check("map", "remove_dynamic", isinstance(self.remove_dynamic, bool), "true or false", self.remove_dynamic)
        _check("map", "deskew", isinstance(self.deskew, bool), "true or false", self.deskew)
        _check("map", "remove_moving_objects", isinstance(self.remove_moving_objects, bool), "true or false",
               self.remove_moving_objects)


@dataclass(frozen=True)
class ExperimentalConfig:
    """Terms kept for the paper's comparisons, off the default path.

    Attributes
    ----------
    rendered_photometric : replace photo-consistency by the paper's photometric term (the
        rendered proxy colour at sampled pixels against the image).
    """

    rendered_photometric: bool = False

    def __post_init__(self) -> None:
        _check("experimental", "rendered_photometric", isinstance(self.rendered_photometric, bool), "true or false",
               self.rendered_photometric)


@dataclass(frozen=True)
class CalibrationConfig:
    """Everything :func:`~lsq_calib.calibrate.calibrate` can be told, in groups.

    Attributes
    ----------
    schedule, depth, image, robust, covariance, map, experimental : the groups above.
    seed : seed of every random draw (each stage draws from its own generator, seeded from this
        seed and the stage's place in the schedule).
    """

    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    robust: RobustConfig = field(default_factory=RobustConfig)
    covariance: CovarianceConfig = field(default_factory=CovarianceConfig)
    map: MapConfig = field(default_factory=MapConfig)
    experimental: ExperimentalConfig = field(default_factory=ExperimentalConfig)
    seed: int = 0

    def __post_init__(self) -> None:
        if not _count(self.seed, 0):
            raise ConfigError(f"calibration.seed must be an integer >= 0, got {self.seed!r}")

    def proxy_config(self):  # -> ProxyConfig (imported lazily: proxy imports heavy modules)
        """The proxy's component settings for this configuration."""
        from .proxy import ProxyConfig

        return ProxyConfig(voxel_size=self.map.voxel_size_m, remove_dynamic=self.map.remove_dynamic, grayscale=True,
                           remove_moving_clusters=self.map.remove_moving_objects)

    @property
    def active_terms(self) -> tuple[str, ...]:
        """Names of the residual terms this configuration asks for."""
        names = ["sparse_depth"]
        if self.depth.dense:
            names.append("dense_depth" + ("" if self.depth.soft_mask else " (no soft mask)"))
        names.append("photometric (rendered)" if self.experimental.rendered_photometric else "photo_consistency")
        if self.image.edges_on:
            names.append("edge_alignment")
        return tuple(names)


def user_fields(config: Any = None, prefix: str = "") -> list[str]:
    """Dotted names of every user-facing field of :class:`CalibrationConfig` (for docs and tests)."""
    config = CalibrationConfig() if config is None else config
    out: list[str] = []
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value):
            out += user_fields(value, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out
