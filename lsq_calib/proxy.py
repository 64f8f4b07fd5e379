"""The LiDAR-anchored Gaussian proxy: parameter layout and construction from a sequence.

One Gaussian per map voxel. Parameters (G Gaussians, C colour channels, N frames):

* ``means`` (G, 3): world position, m;
* ``log_scales`` (G, 3): log of the standard deviations along the Gaussian's axes, log m;
* ``rotations`` (G, 3): axis-angle of ``world_R_gaussian`` (columns = the Gaussian's axes), rad;
* ``opacity_logits`` (G,): opacity ``sigmoid(logit)``;
* ``colors`` (G, C): colour in [0, 1] (not clamped: the render is linear in it);
* ``exposure`` (N, 2): per-frame photometric ``(gain, bias)``, rendered colour ``gain * C + bias``.

The flat parameter vector concatenates the blocks in the order of :data:`BLOCKS`, each block
row-major (``means`` as ``x0, y0, z0, x1, ...``); :meth:`GaussianProxy.block_slices` names them so a
solver can pick blocks and hold the rest fixed.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Literal, overload

import numpy as np
from scipy.ndimage import minimum_filter

from .camera import Camera
from .datasets.base import Sequence
from .dynamic import DynamicConfig, moving_points
from .errors import ConfigError, InputError
from .geometry import se3_inverse, so3_log, transform_points
from .mapping import accumulate_scans

log = logging.getLogger(__name__)

#: Blocks of the flat parameter vector, in order.
BLOCKS = ("means", "log_scales", "rotations", "opacities", "colors", "exposure")
_FIELDS = {
    "means": "means",
    "log_scales": "log_scales",
    "rotations": "rotations",
    "opacities": "opacity_logits",
    "colors": "colors",
    "exposure": "exposure",
}


@dataclass(frozen=True)
class GaussianProxy:
    """Gaussian-splat scene proxy (see the module docstring for units and layout).

    Attributes
    ----------
    means : (G, 3) m.
    log_scales : (G, 3) log m.
    rotations : (G, 3) axis-angle, rad.
    opacity_logits : (G,).
    colors : (G, C).
    exposure : (N_frames, 2) gain, bias.
    """

    means: np.ndarray
    log_scales: np.ndarray
    rotations: np.ndarray
    opacity_logits: np.ndarray
    colors: np.ndarray
    exposure: np.ndarray

    def __post_init__(self) -> None:
        G = len(self.means)
        shapes = {
            "means": (G, 3),
            "log_scales": (G, 3),
            "rotations": (G, 3),
            "opacity_logits": (G,),
            "exposure": (len(self.exposure), 2),
        }
        for name, shape in shapes.items():
            arr = np.ascontiguousarray(getattr(self, name), dtype=float)
            if arr.shape != shape:
                raise ConfigError(f"proxy {name} has shape {arr.shape}, expected {shape}")
            object.__setattr__(self, name, arr)
        colors = np.ascontiguousarray(self.colors, dtype=float)
        if colors.ndim != 2 or colors.shape[0] != G or colors.shape[1] < 1:
            raise ConfigError(f"proxy colors has shape {colors.shape}, expected ({G}, C)")
        object.__setattr__(self, "colors", colors)

    # ----------------------------------------------------------------- sizes and layout
    @property
    def n_gaussians(self) -> int:
        return len(self.means)

    @property
    def n_channels(self) -> int:
        return self.colors.shape[1]

    @property
    def n_frames(self) -> int:
        return len(self.exposure)

    @property
    def opacities(self) -> np.ndarray:
        """(G,) ``sigmoid(opacity_logits)``."""
        return 1.0 / (1.0 + np.exp(-self.opacity_logits))

    def block_sizes(self) -> dict[str, int]:
        G, C = self.n_gaussians, self.n_channels
        return {"means": 3 * G, "log_scales": 3 * G, "rotations": 3 * G, "opacities": G, "colors": C * G,
                "exposure": 2 * self.n_frames}

    def block_slices(self) -> dict[str, slice]:
        """Block name -> slice of the flat vector; the slices tile ``[0, n_params)`` in :data:`BLOCKS` order."""
        out, start = {}, 0
        for name, size in self.block_sizes().items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def n_params(self) -> int:
        return sum(self.block_sizes().values())

    def block(self, name: str) -> np.ndarray:
        """The array of block ``name`` (its natural shape, not flattened)."""
        if name not in _FIELDS:
            raise ConfigError(f"unknown proxy block '{name}'; blocks are {BLOCKS}")
        return getattr(self, _FIELDS[name])

    def to_vector(self) -> np.ndarray:
        """Flat parameter vector (n_params,)."""
        return np.concatenate([self.block(b).ravel() for b in BLOCKS])

    def from_vector(self, x: np.ndarray) -> GaussianProxy:
        """A new proxy with every block taken from the flat vector ``x`` (n_params,)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.n_params,):
            raise ConfigError(f"parameter vector has shape {x.shape}, expected ({self.n_params},)")
        sl = self.block_slices()
        return replace(self, **{_FIELDS[b]: x[sl[b]].reshape(self.block(b).shape) for b in BLOCKS})

    def with_params(self, block: str, values: np.ndarray) -> GaussianProxy:
        """A new proxy with block ``block`` replaced (values flat or in the block's shape); the
        original is unchanged."""
        shape = self.block(block).shape
        values = np.asarray(values, dtype=float)
        if values.size != int(np.prod(shape)):
            raise ConfigError(f"block '{block}' needs {int(np.prod(shape))} values, got {values.size}")
        return replace(self, **{_FIELDS[block]: values.reshape(shape).copy()})

    def subset(self, index: np.ndarray) -> GaussianProxy:
        """Gaussians ``index`` only (exposures kept)."""
        return replace(self, means=self.means[index], log_scales=self.log_scales[index],
                       rotations=self.rotations[index], opacity_logits=self.opacity_logits[index],
                       colors=self.colors[index])


# =========================================================================== construction
@dataclass(frozen=True)
class ProxyConfig:
    """How :func:`build_proxy` makes the proxy (defaults live here only).

    Attributes
    ----------
    voxel_size : map voxel edge, m (one Gaussian per occupied voxel).
    min_range, max_range : LiDAR returns kept, m from the sensor.
    neighbours : k of the k-nearest-neighbour PCA that orients the discs.
    inplane_scale_factor : in-plane std = factor * sqrt(PCA eigenvalue), clipped to
        ``[min_inplane_scale, max_inplane_scale]`` voxel sizes.
    min_inplane_scale, max_inplane_scale : bounds of the in-plane std, in voxel sizes.
    normal_scale : std along the normal, in voxel sizes (flat discs).
    opacity_init : initial opacity of every Gaussian.
    remove_dynamic : drop voxels that other scans see through (moving objects).
    dynamic_min_free : a voxel is dropped when at least this many scans see free space through it ...
    dynamic_free_ratio : ... and free-space scans outnumber the scans that see it occupied by this factor.
    range_bins : (azimuth, elevation) bin size of the range images of the free-space test, degrees.
    free_margin : a return counts as "beyond" the voxel when farther by max(free_margin, 3 % range), m.
    grayscale : one colour channel (mean of RGB) instead of three.
    color_zbuffer_px : z-buffer cell size, px, for the occlusion test when colouring.
    color_depth_tolerance : a sample is visible when its depth is within this fraction of the
        z-buffer's nearest depth (plus one voxel).
    default_color : colour of Gaussians no image sees.
    remove_moving_clusters : also drop the scan points of moving objects found by
        :func:`lsq_calib.dynamic.moving_points` (clusters registered across neighbouring scans)
        before the map is made; off by default (it costs ~2 s per scan). The free-space test
        above is unchanged and still runs, on the full scans.
    moving_clusters : settings of that detector; ``None``: its defaults with this config's
        ``min_range`` and ``max_range``.
    """

    voxel_size: float = 0.10
    min_range: float = 2.5
    max_range: float = 80.0
    neighbours: int = 16
    inplane_scale_factor: float = 0.5
    min_inplane_scale: float = 0.35
    max_inplane_scale: float = 1.5
    normal_scale: float = 0.1
    opacity_init: float = 0.9
    remove_dynamic: bool = True
    dynamic_min_free: int = 2
    dynamic_free_ratio: float = 1.0
    range_bins: tuple[float, float] = (0.25, 0.5)
    free_margin: float = 0.3
    grayscale: bool = False
    color_zbuffer_px: int = 4
    color_depth_tolerance: float = 0.05
    default_color: float = 0.5
    remove_moving_clusters: bool = False
    moving_clusters: DynamicConfig | None = None

    def __post_init__(self) -> None:
        if self.moving_clusters is not None and not isinstance(self.moving_clusters, DynamicConfig):
            raise ConfigError("moving_clusters must be a lsq_calib.dynamic.DynamicConfig or None")
        if self.voxel_size <= 0 or self.neighbours < 3 or not 0 < self.opacity_init < 1:
            raise ConfigError("voxel_size > 0, neighbours >= 3 and 0 < opacity_init < 1 are required")
        if not 0 < self.min_inplane_scale <= self.max_inplane_scale or self.normal_scale <= 0:
            raise ConfigError("0 < min_inplane_scale <= max_inplane_scale and normal_scale > 0 are required")


def logit(p: float | np.ndarray) -> float | np.ndarray:
    """Inverse of the sigmoid."""
    return np.log(p) - np.log1p(-p)


def disc_frames(points: np.ndarray, voxel_size: float, config: ProxyConfig) -> tuple[np.ndarray, np.ndarray]:
    """Flat-disc log-scales and rotations from a k-NN PCA of each point's neighbourhood.

    Parameters
    ----------
    points : (G, 3) map points (the Gaussian means), m.
    voxel_size : m.
    config : scale settings.

    Returns
    -------
    log_scales : (G, 3) log m, axes ordered (largest in-plane, second in-plane, normal).
    rotations : (G, 3) axis-angle of ``world_R_gaussian`` whose third column is the normal.
    """
    import open3d as o3d

    G = len(points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(knn=int(config.neighbours)))
    cov = np.asarray(pcd.covariances).reshape(G, 3, 3)
    evals, evecs = np.linalg.eigh(cov)  # ascending: column 0 is the normal
    evals = np.clip(evals, 0.0, None)
    axes = evecs[:, :, ::-1].copy()  # (largest, middle, normal)
    flip = np.linalg.det(axes) < 0
    axes[flip, :, 2] *= -1.0
    inplane = config.inplane_scale_factor * np.sqrt(evals[:, ::-1][:, :2])
    inplane = np.clip(inplane, config.min_inplane_scale * voxel_size, config.max_inplane_scale * voxel_size)
    scales = np.column_stack([inplane, np.full(G, config.normal_scale * voxel_size)])
    bad = ~np.all(np.isfinite(axes), axis=(1, 2))
    axes[bad] = np.eye(3)
    scales[bad] = 0.5 * voxel_size
    return np.log(scales), so3_log(axes)


def _range_image(p_lidar: np.ndarray, bins: tuple[float, float]) -> tuple[np.ndarray, tuple[int, float]]:
    """Nearest range per (elevation, azimuth) bin of a scan; returns (image (E, A), (n_az, el_min))."""
    r = np.linalg.norm(p_lidar, axis=1)
    az = np.degrees(np.arctan2(p_lidar[:, 1], p_lidar[:, 0])) + 180.0
    el = np.degrees(np.arcsin(np.clip(p_lidar[:, 2] / np.maximum(r, 1e-9), -1, 1)))
    n_az = int(math.ceil(360.0 / bins[0]))
    el_min, el_max = -90.0, 90.0
    n_el = int(math.ceil((el_max - el_min) / bins[1]))
    ia = np.minimum((az / bins[0]).astype(np.int64), n_az - 1)
    ie = np.minimum(((el - el_min) / bins[1]).astype(np.int64), n_el - 1)
    img = np.full(n_el * n_az, np.inf)
    np.minimum.at(img, ie * n_az + ia, r)
    # nearest return over the 3x3 neighbouring bins: a point only counts as seen-through when
    # no nearby beam stops before it (rings at grazing angles fall unevenly into bins)
    img = minimum_filter(img.reshape(n_el, n_az), size=3, mode="wrap")
    return img, (n_az, el_min)


def dynamic_mask(
    p_world: np.ndarray, scans: list[np.ndarray], T_world_lidar: np.ndarray, config: ProxyConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free-space test: which map points other scans see through (moving objects).

    For each scan a range image (nearest return per azimuth/elevation bin, then the nearest over
    the 3x3 neighbouring bins) is built; a map point
    counts as *free* for that scan when the bin's nearest return is beyond the point by
    ``max(free_margin, 0.03 r)`` (the beam passed through the point's place), as *occupied* when
    a return lies within that margin, and neither when it is occluded or out of range.

    Returns
    -------
    dynamic : (K,) bool, ``free >= dynamic_min_free`` and ``free > dynamic_free_ratio * occupied``.
    free, occupied : (K,) counts of scans.
    """
    free = np.zeros(len(p_world), dtype=np.int64)
    occ = np.zeros(len(p_world), dtype=np.int64)
    bins = config.range_bins
    for scan, T in zip(scans, T_world_lidar):
        xyz = np.asarray(scan, dtype=float)[:, :3]
        rs = np.linalg.norm(xyz, axis=1)
        xyz = xyz[(rs > config.min_range) & (rs < config.max_range)]
        img, (n_az, el_min) = _range_image(xyz, bins)
        p = transform_points(se3_inverse(T), p_world)
        r = np.linalg.norm(p, axis=1)
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) + 180.0
        el = np.degrees(np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1)))
        ia = np.minimum((az / bins[0]).astype(np.int64), n_az - 1)
        ie = np.clip(((el - el_min) / bins[1]).astype(np.int64), 0, img.shape[0] - 1)
        r_scan = img[ie, ia]
        margin = np.maximum(config.free_margin, 0.03 * r)
        in_range = (r > config.min_range) & (r < config.max_range) & np.isfinite(r_scan)
        free += in_range & (r_scan > r + margin)
        occ += in_range & (np.abs(r_scan - r) <= margin)
    dynamic = (free >= config.dynamic_min_free) & (free > config.dynamic_free_ratio * occ)
    return dynamic, free, occ


def project_colors(
    p_world: np.ndarray,
    images: list[np.ndarray],
    camera: Camera,
    T_cam_world: np.ndarray,
    config: ProxyConfig,
    voxel_size: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour of each point: median over the frames that see it (z-buffer occlusion test).

    Parameters
    ----------
    p_world : (G, 3) m.
    images : N uint8 images (H, W, 3) or (H, W), undistorted, matching ``camera``.
    camera : undistorted camera.
    T_cam_world : (N, 4, 4) camera poses.
    config, voxel_size : occlusion settings.

    Returns
    -------
    colors : (G, C) in [0, 1], ``default_color`` where no frame sees the point.
    n_seen : (G,) number of frames that contributed.
    """
    G = len(p_world)
    C = 1 if config.grayscale else 3
    samples = np.full((len(images), G, C), np.nan, dtype=np.float32)
    cell = max(1, int(config.color_zbuffer_px))
    for f, (img, T) in enumerate(zip(images, T_cam_world)):
        img = np.asarray(img)
        if img.shape[:2] != camera.shape:
            raise InputError(f"image {f}", f"size {img.shape[:2]} differs from the camera's {camera.shape}")
        img_f = img.astype(np.float32) / 255.0
        if img_f.ndim == 2:
            img_f = img_f[:, :, None]
        if C == 1 and img_f.shape[2] > 1:
            img_f = img_f.mean(axis=2, keepdims=True)
        elif C == 3 and img_f.shape[2] == 1:
            img_f = np.repeat(img_f, 3, axis=2)
        mask, uv, z = camera.visible(transform_points(T, p_world), min_depth=0.5)
        idx = np.flatnonzero(mask)
        ui = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
        vi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
        zc_w = (camera.width + cell - 1) // cell
        cell_id = (vi // cell) * zc_w + ui // cell
        zbuf = np.full(((camera.height + cell - 1) // cell) * zc_w, np.inf)
        np.minimum.at(zbuf, cell_id, z)
        ok = z <= zbuf[cell_id] * (1.0 + config.color_depth_tolerance) + voxel_size
        samples[f, idx[ok]] = img_f[vi[ok], ui[ok]]
    n_seen = np.sum(np.isfinite(samples[:, :, 0]), axis=0)
    colors = np.full((G, C), config.default_color)
    seen = n_seen > 0
    if seen.any():
        colors[seen] = np.nanmedian(samples[:, seen], axis=0)
    return colors, n_seen


def moving_scan_points(sequence: Sequence, scans: list[np.ndarray], T_world_lidar: np.ndarray,
                       config: ProxyConfig) -> list[np.ndarray]:
    """Per scan, (M_t,) bool: the points on moving objects (:func:`lsq_calib.dynamic.moving_points`
    with ``config.moving_clusters``, or its defaults at the proxy's range cut)."""
    dyn_config = config.moving_clusters or DynamicConfig(min_range=config.min_range, max_range=config.max_range)
    times = np.asarray(sequence.timestamps, dtype=float)
    masks = moving_points(scans, T_world_lidar, dyn_config, times=times - times[0])
    log.info("moving objects: %d scan points on moving clusters", int(sum(int(m.sum()) for m in masks)))
    return masks


@dataclass(frozen=True)
class ProxyStats:
    """What :func:`build_proxy` did (counts)."""

    n_map_points: int
    n_dynamic_removed: int
    n_gaussians: int
    n_colored: int
    n_moving_points_removed: int = 0  # scan points of moving clusters (remove_moving_clusters)


@overload
def build_proxy(sequence: Sequence, T_world_lidar: np.ndarray, T_cam_lidar_init: np.ndarray,
                config: ProxyConfig = ..., return_stats: Literal[False] = False,
                moving: list[np.ndarray] | None = None) -> GaussianProxy: ...
@overload
def build_proxy(sequence: Sequence, T_world_lidar: np.ndarray, T_cam_lidar_init: np.ndarray,
                config: ProxyConfig = ..., *, return_stats: Literal[True],
                moving: list[np.ndarray] | None = None) -> tuple[GaussianProxy, ProxyStats]: ...
@overload
def build_proxy(sequence: Sequence, T_world_lidar: np.ndarray, T_cam_lidar_init: np.ndarray,
                config: ProxyConfig = ..., return_stats: bool = False,
                moving: list[np.ndarray] | None = None) -> GaussianProxy | tuple[GaussianProxy, ProxyStats]: ...
def build_proxy(
    sequence: Sequence,
    T_world_lidar: np.ndarray,
    T_cam_lidar_init: np.ndarray,
    config: ProxyConfig = ProxyConfig(),
    return_stats: bool = False,
    moving: list[np.ndarray] | None = None,
) -> GaussianProxy | tuple[GaussianProxy, ProxyStats]:
    """Build the Gaussian proxy of a sequence.

    Steps: accumulate the scans in the world frame and voxel-downsample them
    (:func:`lsq_calib.mapping.accumulate_scans`); optionally drop voxels that other scans see
    through (:func:`dynamic_mask`); one flat disc per voxel oriented by a k-NN PCA
    (:func:`disc_frames`); opacity ``opacity_init``; colours by projecting the means into every
    image under ``T_cam_world[t] = T_cam_lidar_init @ inv(T_world_lidar[t])`` (median over the frames
    that see them unoccluded, :func:`project_colors`); exposures ``(1, 0)``.

    Parameters
    ----------
    sequence : the frames (a pinhole camera: distorted recordings are undistorted as they are read).
    T_world_lidar : (N, 4, 4) LiDAR poses.
    T_cam_lidar_init : (4, 4) initial extrinsic.
    config : construction settings.
    return_stats : also return :class:`ProxyStats`.
    moving : per scan, (M_t,) bool points on moving objects, left out of the map (computed by
        :func:`moving_scan_points` when ``None`` and ``config.remove_moving_clusters``).
    """
    T_world_lidar = np.asarray(T_world_lidar, dtype=float)
    n = len(sequence)
    if T_world_lidar.shape != (n, 4, 4):
        raise ConfigError(f"T_world_lidar has shape {T_world_lidar.shape}, expected ({n}, 4, 4)")
    scans = [sequence.scan(i) for i in range(n)]
    if moving is None and config.remove_moving_clusters and n > 1:
        moving = moving_scan_points(sequence, scans, T_world_lidar, config)
    if moving is not None and [len(m) for m in moving] != [len(scan) for scan in scans]:
        raise ConfigError("moving: one (M_t,) mask per scan is needed")
    map_scans = scans if moving is None else [scan[~m] for scan, m in zip(scans, moving)]
    n_moving = 0 if moving is None else int(sum(int(m.sum()) for m in moving))
    p_world = accumulate_scans(map_scans, T_world_lidar, voxel_size=config.voxel_size,
                               min_range=config.min_range, max_range=config.max_range)
    n_map = len(p_world)
    if n_map < config.neighbours:
        raise InputError(sequence.scan_paths[0].parent if sequence.scan_paths else sequence.name,
                         f"only {n_map} map points after voxelisation: too few for a proxy")
    n_dyn = 0
    if config.remove_dynamic and n > 1:
        dyn, _, _ = dynamic_mask(p_world, scans, T_world_lidar, config)
        n_dyn = int(dyn.sum())
        p_world = p_world[~dyn]
    log_scales, rotations = disc_frames(p_world, config.voxel_size, config)
    T_cam_world = np.asarray(T_cam_lidar_init, dtype=float) @ se3_inverse(T_world_lidar)
    images = [sequence.image(i) for i in range(n)]
    colors, n_seen = project_colors(p_world, images, sequence.camera, T_cam_world, config, config.voxel_size)
    G = len(p_world)
    proxy = GaussianProxy(
        means=p_world,
        log_scales=log_scales,
        rotations=rotations,
        opacity_logits=np.full(G, float(logit(config.opacity_init))),
        colors=colors,
        exposure=np.tile([1.0, 0.0], (n, 1)),
    )
    stats = ProxyStats(n_map, n_dyn, G, int((n_seen > 0).sum()), n_moving)
    log.info("proxy: %d map voxels, %d dynamic removed, %d Gaussians, %d coloured", n_map, n_dyn, G, stats.n_colored)
    return (proxy, stats) if return_stats else proxy
