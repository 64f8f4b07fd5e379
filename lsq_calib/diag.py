"""Diagnostics: look at a dataset, its odometry and the calibration's image cost without calibrating.

``python -m lsq_calib.diag SUBCOMMAND [options]`` (or :func:`main`). Every subcommand opens a
dataset as ``lsq-calib`` does (``--dataset``, ``--root``, ``--seq``, ``--path``, ``--frames``,
``--camera``, ``--synthetic``, ``--config``; default: the built-in synthetic scene) and writes
into ``--out`` (default ``out/``).

``cost-profile``
    The cost of the image terms of one pyramid level (photo-consistency with its exposure gauge,
    edge alignment; what the calibration's appearance + extrinsic stage minimises) along each of
    the six axes of the extrinsic around a given one (``--extrinsic``, as ``--init``; default the
    ground truth), geometry fixed. The proxy, the observation set and the edge points are those
    of the centre, so every offset evaluates the same residuals. Two costs per offset: with the
    appearance (colours, exposures) fitted at the centre, and with it refitted at the offset
    (least-squares colours, then ``--refit-iterations`` LM iterations on colours and exposures),
    which is the cost the extrinsic actually sees once the appearance follows. An informative
    objective has its minimum at offset 0 on every axis; a flat axis is one the data leave weak.
    Axes: ``tx ty tz`` (m) and ``rx ry rz`` (deg) of the left perturbation ``exp(xi) @ T`` in
    the camera frame (x right, y down, z forward: ``rx`` pitch, ``ry`` yaw, ``rz`` roll).
    Writes ``cost_profile.json``.

``overlay``
    One frame's LiDAR scan projected on its image with an extrinsic (default the ground truth),
    coloured by depth: the first check of a new dataset's calibration files. Writes
    ``overlay_frame<i>.png`` and ``image_frame<i>.png``; prints how long the dataset took to open
    (a synthetic scene is built on first use, then cached).

``render``
    One frame rendered from the Gaussian proxy (colour, alpha-normalised depth, opacity) above
    the real image. Poses: the dataset's, else LiDAR odometry (cached in ``--out``). Writes
    ``render_frame<i>.png``.

``odometry-overlay``
    Check LiDAR odometry by eye: the scans accumulated into a world map with the estimated
    poses (the dataset's own poses are ignored), optionally only voxels seen in several scans and
    without points that later scans see through (moving objects), projected into frame 0's image
    with the extrinsic, z-buffered and coloured by depth. With good poses the map looks like a
    denser single scan; bad poses double or smear edges. Writes ``odometry_map_frame0.png``,
    ``odometry_single_scan_frame0.png``, ``odometry_map_no_motion_frame0.png`` (every pose the
    identity: what missing poses look like), ``odometry_crops_frame0.png``, a top view
    ``odometry_map_bev.png``, the cache ``odometry_poses.npz`` and ``odometry_config.json``, and
    prints per-frame fitness, inlier RMSE, conditioning and step length.

Exit codes as ``lsq-calib``: 0 ok, 2 bad input file or folder, 3 bad option, 4 degenerate data, ...
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence as SequenceOf
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .app import DATASET_KINDS, ArgumentParser, HelpFormatter, command_logging, open_sequence, with_odometry_poses
from .config import CalibrationConfig
from .datasets.synthetic import PRESETS, SyntheticConfig
from .errors import ConfigError, InputError, LsqCalibError
from .initial import INIT_HELP, resolve_initial_extrinsic
from .odometry import OdometryConfig

if TYPE_CHECKING:
    from .camera import Camera
    from .datasets.base import Sequence

#: the command's name in usage and error messages
PROG = "lsq-calib diag"

#: axes of a cost profile: the tangent ``xi = [rho, phi]`` of a left perturbation, camera frame
AXES: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")


@dataclass(frozen=True)
class DiagConfig:
    """The settings a diagnostic reads from ``--config`` (the sections of ``lsq-calib``'s file)."""

    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)


# ------------------------------------------------------------------------------ cost profile
@dataclass(frozen=True)
class ProfilePoint:
    """The image-term costs at one offset of one axis.

    Attributes
    ----------
    axis : one of :data:`AXES`.
    offset : along the axis, metres (``t*``) or degrees (``r*``).
    cost_held : total cost with the appearance fitted at the centre.
    cost_refit : total cost with the appearance refitted at this offset (``None``: no refit,
        or no appearance in the terms).
    terms_held, terms_refit : the same per term.
    """

    axis: str
    offset: float
    cost_held: float
    cost_refit: float | None
    terms_held: dict[str, float]
    terms_refit: dict[str, float] | None


@dataclass(frozen=True)
class CostProfile:
    """Costs of the image terms along the axes of the extrinsic around ``T_centre``."""

    T_centre: np.ndarray
    centre: str
    level_scale: float
    terms: tuple[str, ...]
    n_residuals: int
    points: tuple[ProfilePoint, ...]

    def minima(self) -> dict[str, float]:
        """Per axis, the offset of the lowest cost (the refitted one where there is one)."""
        out: dict[str, float] = {}
        for axis in dict.fromkeys(p.axis for p in self.points):
            pts = [p for p in self.points if p.axis == axis]
            best = min(pts, key=lambda p: p.cost_refit if p.cost_refit is not None else p.cost_held)
            out[axis] = best.offset
        return out

    def table(self) -> str:
        """The profile as a text table, one line per offset."""
        lines = [f"cost profile around {self.centre} at scale {self.level_scale:g}: terms {', '.join(self.terms)} "
                 f"({self.n_residuals} residuals)",
                 f"{'axis':>4} {'offset':>12} {'held':>13} {'refit':>13}  per term (refit where there is one)"]
        for p in self.points:
            unit = "m" if p.axis.startswith("t") else "deg"
            refit = f"{p.cost_refit:13.7g}" if p.cost_refit is not None else f"{'-':>13}"
            per_term = p.terms_refit if p.terms_refit is not None else p.terms_held
            lines.append(f"{p.axis:>4} {p.offset:+8.3f} {unit:<3} {p.cost_held:13.7g} {refit}  "
                         + ", ".join(f"{k} {v:.6g}" for k, v in per_term.items()))
        lines.append("held: appearance fitted at the centre; refit: refitted at each offset")
        lines.append("lowest cost at: " + ", ".join(
            f"{axis} {off:+g} {'m' if axis.startswith('t') else 'deg'}" for axis, off in self.minima().items()))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "T_centre": np.asarray(self.T_centre, dtype=float).tolist(),
            "centre": self.centre,
            "level_scale": self.level_scale,
            "terms": list(self.terms),
            "n_residuals": self.n_residuals,
            "axes": "tangent xi = [rho (m), phi] of a left perturbation exp(xi) @ T_centre, camera frame; "
                    "offsets in m (t*) and deg (r*)",
            "minima": self.minima(),
            "points": [asdict(p) for p in self.points],
        }


def cost_profile(
    sequence: Sequence,
    config: CalibrationConfig,
    T_centre: np.ndarray,
    *,
    centre: str = "given extrinsic",
    axes: SequenceOf[str] = AXES,
    n_steps: int = 2,
    step_m: float = 0.05,
    step_deg: float = 0.5,
    level: int = -1,
    refit_iterations: int = 3,
) -> CostProfile:
    """The costs of the image terms of one level along the axes of the extrinsic (module doc).

    Parameters
    ----------
    sequence : frames with LiDAR poses.
    config : the calibration settings (terms, weights, pyramid, frames).
    T_centre : (4, 4) extrinsic the offsets are taken around; the proxy's colours, the
        observations and the edge points in view are those of this extrinsic.
    centre : how the table names ``T_centre``.
    axes : which of :data:`AXES`.
    n_steps : offsets ``-n_steps .. n_steps`` steps.
    step_m, step_deg : step along the translation and rotation axes.
    level : index into the calibration's pyramid levels (default the finest, the last).
    refit_iterations : LM iterations of the appearance refit after the least-squares colours;
        negative: no refit.

    Raises
    ------
    ConfigError : no poses, an unknown axis or level, non-positive steps.
    DegenerateError : too few observations for photo-consistency (as the calibration).
    """
    from . import calibrate as C
    from .features import contour_window_px
    from .geometry import se3_exp
    from .proxy import build_proxy
    from .residuals import APPEARANCE_BLOCKS, EXTRINSIC, PhotoConsistencyResidual, fitted_colors, proxy_values
    from .schedule import EDGE_ALIGNMENT, PHOTOMETRIC, build_schedule
    from .solver import ParameterBlock, SolverOptions, Term, solve

    unknown = [a for a in axes if a not in AXES]
    if unknown or not axes:
        raise ConfigError(f"axes must be some of {', '.join(AXES)}, got {', '.join(axes) or 'none'}")
    if n_steps < 1 or not (step_m > 0 and step_deg > 0 and math.isfinite(step_m) and math.isfinite(step_deg)):
        raise ConfigError("the profile needs n_steps >= 1 and finite positive steps")
    if sequence.T_world_lidar is None:
        raise ConfigError(f"{sequence.name} has no LiDAR poses: estimate them first (lsq_calib.odometry)")
    T_centre = np.asarray(T_centre, dtype=float)
    T_world_lidar = np.asarray(sequence.T_world_lidar, dtype=float)

    proxy_config = config.proxy_config()
    proxy = build_proxy(sequence, T_world_lidar, T_centre, proxy_config)
    window, _ = contour_window_px(proxy.means, proxy_config.neighbours)
    data, _, _ = C.decide_edge_term(C.load_frame_data(sequence, T_world_lidar, proxy, config), T_centre, config)
    schedule = build_schedule(config, edge_term=bool(data.edges))
    if not -len(schedule) <= level < len(schedule):
        raise ConfigError(f"level {level} out of range: the pyramid has {len(schedule)} level(s) "
                          f"(scales {', '.join(f'{lv.scale:g}' for lv in schedule)})")
    level_spec = schedule[level]
    # the stage of the level that moves the extrinsic on image terms (the last one of a round)
    index, stage = next((i, s) for i, s in reversed(list(enumerate(level_spec.stages))) if EXTRINSIC in s.blocks)
    level_data = C.LevelData(data, level_spec)
    fixed = C.level_terms(level_data, proxy, config, T_centre, C.stage_rng(config.seed, level_spec.index, -1, -1))
    blocks = {name: ParameterBlock(name, v) for name, v in proxy_values(proxy).items()}
    blocks[EXTRINSIC] = ParameterBlock.se3(EXTRINSIC, T_centre)
    terms: list[Term] = []
    if PHOTOMETRIC in stage.terms and not config.experimental.rendered_photometric:
        priority = np.random.default_rng(config.seed).uniform(1e-12, 1.0, size=len(proxy.means))
        terms, blocks = C.photo_consistency_terms(level_data, proxy, blocks, config, window, priority,
                                                  C.stage_rng(config.seed, level_spec.index, 0, index))
    terms += [fixed[name] for name in (EDGE_ALIGNMENT, PHOTOMETRIC) if name in stage.terms and name in fixed]
    if not terms:
        raise ConfigError(f"the level at scale {level_spec.scale:g} has no image term to profile")
    photo = next((t.block for t in terms if isinstance(t.block, PhotoConsistencyResidual)), None)
    used = {name for t in terms for name in t.block.parameter_names}
    appearance = [name for name in APPEARANCE_BLOCKS if name in used]

    evaluate = SolverOptions(max_iterations=0)
    refit_options = SolverOptions(max_iterations=max(refit_iterations, 0))
    points = []
    n_residuals = 0
    for axis in axes:
        k = AXES.index(axis)
        step = step_m if k < 3 else step_deg
        for j in range(-n_steps, n_steps + 1):
            offset = j * step
            xi = np.zeros(6)
            xi[k] = offset if k < 3 else math.radians(offset)
            at = {**blocks, EXTRINSIC: ParameterBlock.se3(EXTRINSIC, se3_exp(xi) @ T_centre)}
            held = solve(terms, at, [EXTRINSIC], evaluate)
            n_residuals = int(held.residuals.size)
            refit = None
            if appearance and refit_iterations >= 0:
                if photo is not None:
                    values = {name: b.value for name, b in at.items()}
                    at = {**at, "colors": ParameterBlock("colors", fitted_colors(photo, values))}
                refit = solve(terms, at, appearance, refit_options)
            points.append(ProfilePoint(
                axis, float(offset), float(held.cost), None if refit is None else float(refit.cost),
                {name: float(c) for name, c in held.term_costs.items()},
                None if refit is None else {name: float(c) for name, c in refit.term_costs.items()}))
    return CostProfile(T_centre, centre, float(level_spec.scale), tuple(t.name for t in terms), n_residuals,
                       tuple(points))


# ------------------------------------------------------------------------------ odometry overlay
def static_points(
    scans: list[np.ndarray], T_world_lidar: np.ndarray, p_world: np.ndarray, voxel_size: float, min_scans: int
) -> np.ndarray:
    """Points of ``p_world`` (K, 3) whose ``voxel_size`` voxel is hit by at least ``min_scans`` scans."""
    from .geometry import transform_points

    keys_per_scan = []
    for scan, T in zip(scans, T_world_lidar):
        xyz = scan[:, :3].astype(float)
        r = np.linalg.norm(xyz, axis=1)
        xyz = xyz[(r > 2.5) & (r < 80.0)]
        keys_per_scan.append(np.unique(np.floor(transform_points(T, xyz) / voxel_size).astype(np.int64), axis=0))
    keys, counts = np.unique(np.concatenate(keys_per_scan), axis=0, return_counts=True)
    static = keys[counts >= min_scans]
    map_keys = np.floor(p_world / voxel_size).astype(np.int64)

    def as_rows(a: np.ndarray) -> np.ndarray:
        """Row membership via a structured view of the int64 triples."""
        return np.ascontiguousarray(a).view([("x", np.int64), ("y", np.int64), ("z", np.int64)]).ravel()

    return p_world[np.isin(as_rows(map_keys), as_rows(static))]


def free_space_votes(
    scans: list[np.ndarray],
    T_world_lidar: np.ndarray,
    p_world: np.ndarray,
    margin: float = 0.5,
    relative_margin: float = 0.03,
    azimuth_bins: int = 2048,
    elevation_step_deg: float = 0.42,
) -> np.ndarray:
    """(K,) number of scans whose rays pass through each map point (K, 3): evidence of motion.

    Every scan becomes a spherical range image (nearest return per azimuth x elevation cell;
    the cells match the HDL-64E beam spacing). A map point votes "free" for a scan when that
    scan measured, in the point's cell, a return clearly behind it: the laser went through the
    place where the point was, so it was a moving object there. Taking the nearest return per
    cell keeps the test conservative at object edges.
    """
    from .geometry import se3_inverse, transform_points

    votes = np.zeros(len(p_world), dtype=np.int32)
    el_min = np.radians(-26.0)
    n_el = int(np.ceil(np.radians(30.0) / np.radians(elevation_step_deg)))

    def cells(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r = np.linalg.norm(p, axis=1)
        az = np.arctan2(p[:, 1], p[:, 0])
        el = np.arcsin(np.clip(p[:, 2] / np.maximum(r, 1e-9), -1, 1))
        ai = (np.floor((az + np.pi) / (2 * np.pi) * azimuth_bins).astype(np.int64)) % azimuth_bins
        ei = np.floor((el - el_min) / np.radians(elevation_step_deg)).astype(np.int64)
        return r, ai, ei

    for scan, T in zip(scans, T_world_lidar):
        xyz = scan[:, :3].astype(float)
        r, ai, ei = cells(xyz)
        ok = (r > 2.5) & (ei >= 0) & (ei < n_el)
        image = np.full(n_el * azimuth_bins, np.inf)
        np.minimum.at(image, ei[ok] * azimuth_bins + ai[ok], r[ok])
        rq, aq, eq = cells(transform_points(se3_inverse(T), p_world))
        inside = (eq >= 0) & (eq < n_el)
        measured = np.full(len(p_world), np.inf)
        measured[inside] = image[eq[inside] * azimuth_bins + aq[inside]]
        seen = np.isfinite(measured)
        votes[seen] += rq[seen] < measured[seen] * (1.0 - relative_margin) - margin
    return votes


def ground_mask(p_world: np.ndarray, distance: float = 0.2) -> np.ndarray:
    """(K,) bool: points of the dominant plane (RANSAC, open3d), taken as the road surface.

    The road never moves, and grazing rays make the free-space test unreliable on it.
    """
    import open3d as o3d

    mask = np.zeros(len(p_world), dtype=bool)
    if len(p_world) < 3:
        return mask
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_world))
    _, inliers = pcd.segment_plane(distance_threshold=distance, ransac_n=3, num_iterations=500)
    mask[np.asarray(inliers, dtype=np.int64)] = True
    return mask


def render_depth_overlay(
    image_rgb: np.ndarray, camera: Camera, p_cam: np.ndarray, splat: int = 2, max_depth: float = 50.0
) -> np.ndarray:
    """Points (N, 3) in the camera frame drawn on a dimmed image, nearest point per pixel, coloured by depth.

    Each point covers a ``splat x splat`` pixel square; the z-buffer keeps the nearest point of
    every pixel. Colour: jet on log depth from 2 m (red) to ``max_depth`` (blue).
    """
    import cv2

    _, uv, depth = camera.visible(p_cam, min_depth=0.5)
    pix = np.round(uv).astype(np.int64)
    offsets = np.array([(du, dv) for du in range(splat) for dv in range(splat)]) - (splat - 1) // 2
    pix = (pix[:, None, :] + offsets[None]).reshape(-1, 2)
    depth = np.repeat(depth, len(offsets))
    ok = (pix[:, 0] >= 0) & (pix[:, 0] < camera.width) & (pix[:, 1] >= 0) & (pix[:, 1] < camera.height)
    pix, depth = pix[ok], depth[ok]
    flat = pix[:, 1] * camera.width + pix[:, 0]
    order = np.lexsort((depth, flat))
    flat, depth = flat[order], depth[order]
    first = np.unique(flat, return_index=True)[1]  # nearest point of each pixel
    flat, depth = flat[first], depth[first]
    t = np.clip(np.log(depth / 2.0) / np.log(max_depth / 2.0), 0.0, 1.0)
    colours = cv2.applyColorMap((255 * (1.0 - t)).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    out = (0.45 * image_rgb).astype(np.uint8).reshape(-1, 3)
    out[flat] = colours[:, ::-1]  # BGR -> RGB
    return out.reshape(image_rgb.shape)


def render_bird_eye(p_world: np.ndarray, T_world_lidar: np.ndarray, extent: float = 40.0,
                    resolution: float = 0.05) -> np.ndarray:
    """Top view (x forward up, y left to the left) of the non-ground map around the path, (H, W, 3) RGB.

    Each pixel shows the highest point above it, coloured by height; the trajectory is drawn
    in white. Doubled walls or poles here mean inconsistent poses.
    """
    import cv2

    centre = T_world_lidar[:, :3, 3].mean(axis=0)
    q = p_world - centre
    keep = (np.abs(q[:, 0]) < extent) & (np.abs(q[:, 1]) < extent) & (q[:, 2] > -1.3) & (q[:, 2] < 3.0)
    q = q[keep]
    n = int(2 * extent / resolution)
    row = ((extent - q[:, 0]) / resolution).astype(np.int64).clip(0, n - 1)
    col = ((extent - q[:, 1]) / resolution).astype(np.int64).clip(0, n - 1)
    height = np.full(n * n, -np.inf)
    np.maximum.at(height, row * n + col, q[:, 2])
    seen = np.isfinite(height)
    t = np.zeros(n * n)
    t[seen] = np.clip((height[seen] + 1.3) / 4.3, 0, 1)
    out = cv2.applyColorMap((255 * t).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(-1, 3)[:, ::-1].copy()
    out[~seen] = 0
    out = out.reshape(n, n, 3)
    path = T_world_lidar[:, :3, 3] - centre
    for x, y in path[:, :2]:
        cv2.circle(out, (int((extent - y) / resolution), int((extent - x) / resolution)), 2, (255, 255, 255), -1)
    return out


# ------------------------------------------------------------------------------ command line
def _described(name: str) -> str:
    """The paragraph of the module docstring under ````name````, dedented."""
    import textwrap

    doc = __doc__ or ""
    start = doc.index(f"``{name}``\n") + len(name) + 5
    lines = []
    for line in doc[start:].splitlines():
        if line and not line.startswith("    "):
            break
        lines.append(line)
    return textwrap.dedent("\n".join(lines)).strip()


class _DescriptionFormatter(HelpFormatter):
    """Keeps the description's paragraphs (the options' help is wrapped as usual)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        import textwrap

        return "\n\n".join(textwrap.fill(p, width, initial_indent=indent, subsequent_indent=indent)
                           for p in text.split("\n\n"))


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                       epilog="Each subcommand has its own --help.")
    sub = p.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND", parser_class=ArgumentParser)

    def command(name: str, help_text: str, extrinsic: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_text, description=_described(name),
                            formatter_class=_DescriptionFormatter)
        sp.add_argument("--extrinsic", default=None, metavar="SPEC",
                        help=f"{extrinsic}: as lsq-calib --init (default: gt where the dataset has one, else auto): "
                        + INIT_HELP)
        sp.add_argument("--seed", type=int, default=0, help="seed of --extrinsic perturb:DEG,M")
        sp.add_argument("--dataset", choices=list(DATASET_KINDS), default="synthetic",
                        help="kind of data, as lsq-calib --dataset")
        sp.add_argument("--seq", default="0", help="KITTI odometry sequence number")
        sp.add_argument("--root", type=Path, default=None, help="KITTI odometry root (default: $KITTI_ODOMETRY_ROOT)")
        sp.add_argument("--path", type=Path, default=None, help="folder of a KITTI raw drive or of the generic format")
        sp.add_argument("--frames", default=None, help="frame selection start:stop:step (default: all)")
        sp.add_argument("--camera", default="cam2", choices=["cam2", "cam3"], help="KITTI camera")
        sp.add_argument("--synthetic", default="default", choices=sorted(PRESETS),
                        help="preset of the built-in synthetic scene")
        sp.add_argument("--config", type=Path, default=None,
                        help="lsq-calib's YAML/JSON config file (sections calibration, odometry, synthetic)")
        sp.add_argument("--out", type=Path, default=Path("out"), help="folder for the pictures and files")
        sp.add_argument("-v", "--verbose", action="count", default=0, help="show the log (-vv for debug)")
        return sp

    cp = command("cost-profile", "image-term costs along the six axes of the extrinsic around one, geometry fixed",
                 "centre of the profile")
    cp.add_argument("--axes", default=",".join(AXES), help="comma list of axes (tx,ty,tz in m; rx,ry,rz in deg)")
    cp.add_argument("--steps", type=int, default=2, help="offsets -STEPS..STEPS steps")
    cp.add_argument("--step-m", type=float, default=0.05, help="step along tx, ty, tz (m)")
    cp.add_argument("--step-deg", type=float, default=0.5, help="step along rx, ry, rz (deg)")
    cp.add_argument("--level", type=int, default=-1, help="pyramid level (index; -1 the finest)")
    cp.add_argument("--refit-iterations", type=int, default=3,
                    help="LM iterations of the appearance refit at each offset (-1: no refit)")

    ov = command("overlay", "one frame's LiDAR scan projected on its image, coloured by depth",
                 "extrinsic to project with")
    ov.add_argument("--frame", type=int, default=0, help="frame index within the selection")
    ov.add_argument("--max-depth", type=float, default=40.0, help="depth (m) of the far colour")

    rd = command("render", "one frame rendered from the Gaussian proxy, above the real image",
                 "extrinsic of the proxy's colours and of the render")
    rd.add_argument("--frame", type=int, default=0, help="frame index within the selection")
    rd.add_argument("--max-depth", type=float, default=40.0, help="depth (m) of the far colour")

    od = command("odometry-overlay", "the odometry's accumulated map projected into frame 0's image",
                 "extrinsic to project with")
    od.add_argument("--map-voxel", type=float, default=0.05, help="voxel size of the drawn map (m)")
    od.add_argument("--static-voxel", type=float, default=0.3, help="voxel size of the seen-by-k-scans test (m)")
    od.add_argument("--min-scans", type=int, default=3,
                    help="keep map voxels seen in at least this many scans (1: all)")
    od.add_argument("--free-votes", type=int, default=2,
                    help="drop non-ground points seen through by this many scans (0: off)")
    od.add_argument("--no-cache", action="store_true", help="always recompute the odometry")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m lsq_calib.diag``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) and usage errors (3)
        return int(exc.code or 0)
    run = {"cost-profile": _cost_profile, "overlay": _overlay, "render": _render,
           "odometry-overlay": _odometry_overlay}[args.command]
    with command_logging(args.verbose):
        try:
            return run(args)
        except LsqCalibError as exc:
            print(f"{PROG} {args.command}: error: {exc}", file=sys.stderr)
            return exc.exit_code
        except OSError as exc:  # a file system refusal the checks could not foresee
            from .app import os_error_message

            print(f"{PROG} {args.command}: error: {os_error_message(exc)}", file=sys.stderr)
            return InputError.exit_code


def _settings(args: argparse.Namespace) -> DiagConfig:
    config = DiagConfig(synthetic=PRESETS[args.synthetic])
    if args.config is not None:
        from .config_file import merge_config_file

        config = merge_config_file(config, args.config)
    return config


def _open(args: argparse.Namespace, config: DiagConfig) -> Sequence:
    return open_sequence(args.dataset, synthetic=config.synthetic, root=args.root, seq=args.seq, path=args.path,
                         camera=args.camera, frames=args.frames)


def _with_poses(sequence: Sequence, args: argparse.Namespace, config: DiagConfig) -> Sequence:
    """The sequence with its own poses, else with LiDAR odometry cached in ``--out``."""
    if sequence.T_world_lidar is not None:
        return sequence
    print(f"{sequence.name} has no poses: LiDAR odometry (cached in {args.out})", file=sys.stderr)
    return with_odometry_poses(sequence, args.out / "odometry_poses.npz", config.odometry)[0]


def _extrinsic(args: argparse.Namespace, sequence: Sequence) -> tuple[np.ndarray, str]:
    """``--extrinsic`` (as ``--init``); default the ground truth, else the dataset's initial guess."""
    spec = args.extrinsic or ("gt" if sequence.T_cam_lidar_gt is not None else "auto")
    return resolve_initial_extrinsic(spec, sequence, args.seed)


def _frame(sequence: Sequence, frame: int) -> int:
    if not 0 <= frame < len(sequence):
        raise ConfigError(f"--frame {frame} out of range: the selection has {len(sequence)} frames")
    return frame


def _cost_profile(args: argparse.Namespace) -> int:
    config = _settings(args)
    axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    sequence = _open(args, config)
    T_centre, centre = _extrinsic(args, sequence)
    sequence = _with_poses(sequence, args, config)
    t0 = time.perf_counter()
    profile = cost_profile(sequence, config.calibration, T_centre, centre=centre, axes=axes, n_steps=args.steps,
                           step_m=args.step_m, step_deg=args.step_deg, level=args.level,
                           refit_iterations=args.refit_iterations)
    print(profile.table())
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "cost_profile.json"
    path.write_text(json.dumps(profile.to_dict(), indent=2) + "\n")
    print(f"{len(profile.points)} offsets in {time.perf_counter() - t0:.1f} s; wrote {path}")
    return 0


def _overlay(args: argparse.Namespace) -> int:
    from .viz import overlay_points, project_scan, save_png

    config = _settings(args)
    t0, c0 = time.perf_counter(), time.process_time()
    sequence = _open(args, config)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"{sequence.name}: {len(sequence)} frames opened in {wall:.1f} s wall, {cpu:.1f} s CPU "
          f"(a synthetic scene is built once, then read from its cache)")
    i = _frame(sequence, args.frame)
    T, source = _extrinsic(args, sequence)
    image, scan = sequence.image(i), sequence.scan(i)
    uv, depth = project_scan(sequence.camera, T, scan)
    radius = 0 if sequence.camera.width < 800 else 1
    out_overlay = save_png(args.out / f"overlay_frame{i}.png",
                           overlay_points(image, uv, depth, max_depth=args.max_depth, radius=radius))
    out_image = save_png(args.out / f"image_frame{i}.png", image)
    span = f"depth {np.min(depth):.1f}..{np.max(depth):.1f} m" if len(depth) else "none in view"
    print(f"frame {i}: {len(scan)} points, {len(uv)} in view ({span}) with the {source}")
    print(f"wrote {out_overlay} and {out_image}")
    return 0


def _render(args: argparse.Namespace) -> int:
    from .geometry import se3_inverse
    from .proxy import ProxyConfig, build_proxy
    from .render import RenderConfig, render
    from .viz import render_pictures, save_png, stack_labelled

    config = _settings(args)
    sequence = _open(args, config)
    i = _frame(sequence, args.frame)
    T_cam_lidar, source = _extrinsic(args, sequence)
    sequence = _with_poses(sequence, args, config)
    T_world_lidar = np.asarray(sequence.T_world_lidar, dtype=float)
    map_config = config.calibration.map
    proxy = build_proxy(sequence, T_world_lidar, T_cam_lidar,
                        ProxyConfig(voxel_size=map_config.voxel_size_m, remove_dynamic=map_config.remove_dynamic))
    cam = sequence.camera
    out = render(proxy, cam, T_cam_lidar @ se3_inverse(T_world_lidar[i]), None, i, config=RenderConfig())
    colour, depth = render_pictures(out.color, out.depth, out.alpha, cam.width, cam.height, max_depth=args.max_depth)
    alpha = np.repeat((255 * np.clip(out.alpha, 0.0, 1.0)).round().astype(np.uint8).reshape(cam.height, cam.width, 1),
                      3, axis=2)
    picture = stack_labelled([sequence.image(i), colour, depth, alpha],
                             ["image", "rendered colour", "rendered depth", "opacity"])
    path = save_png(args.out / f"render_frame{i}.png", picture)
    print(f"frame {i}: {proxy.n_gaussians} Gaussians, {out.n_visible} visible, {out.n_pairs} pairs, "
          f"{100 * float(np.mean(out.alpha > 0.5)):.1f} % of the pixels with alpha > 0.5 (extrinsic: {source})")
    print(f"wrote {path}")
    return 0


def _odometry_overlay(args: argparse.Namespace) -> int:
    import cv2

    from .geometry import se3_inverse, transform_points
    from .mapping import accumulate_scans
    from .odometry import OdometryResult, cached_lidar_poses, estimate_lidar_poses
    from .viz import save_png

    config = _settings(args)
    seq = _open(args, config)
    if seq.has_poses:
        print(f"{seq.name} has poses ({seq.pose_source}); ignoring them: this checks the odometry", file=sys.stderr)
    T_cam_lidar, source = _extrinsic(args, seq)
    args.out.mkdir(parents=True, exist_ok=True)
    tic = time.perf_counter()
    if args.no_cache:
        result: OdometryResult = estimate_lidar_poses([seq.scan(i) for i in range(len(seq))], config.odometry)
    else:
        result = cached_lidar_poses(seq, args.out / "odometry_poses.npz", config.odometry)
    wall = time.perf_counter() - tic

    print(f"{'frame':>5} {'fitness':>8} {'rmse_m':>7} {'cond':>9} {'step_m':>7} {'s':>5}")
    steps = np.r_[0.0, np.linalg.norm(np.diff(result.T_world_lidar[:, :3, 3], axis=0), axis=1)]
    for i in range(len(result)):
        print(f"{i:5d} {result.fitness[i]:8.3f} {result.inlier_rmse[i]:7.3f} "
              f"{result.conditioning[i]:9.2e} {steps[i]:7.3f} {result.seconds[i]:5.2f}")
    print(f"fitness: median {np.nanmedian(result.fitness):.3f}, min {np.nanmin(result.fitness):.3f}, "
          f"max {np.nanmax(result.fitness):.3f}")
    print(f"inlier RMSE: median {np.nanmedian(result.inlier_rmse):.3f} m, max {np.nanmax(result.inlier_rmse):.3f} m")
    print(f"path length: {result.path_length:.2f} m over {len(result)} frames")
    print(f"time per frame: mean {np.mean(result.seconds):.2f} s, median {np.median(result.seconds):.2f} s, "
          f"max {np.max(result.seconds):.2f} s (when the poses were computed); this run {wall:.1f} s incl. cache and IO")
    (args.out / "odometry_config.json").write_text(json.dumps(asdict(config.odometry), indent=2) + "\n")

    scans = [seq.scan(i) for i in range(len(seq))]
    T_world_lidar = result.T_world_lidar
    p_world = accumulate_scans(scans, T_world_lidar, voxel_size=args.map_voxel)
    if args.min_scans > 1:
        n_all = len(p_world)
        p_world = static_points(scans, T_world_lidar, p_world, args.static_voxel, args.min_scans)
        print(f"static map: kept {len(p_world)} of {n_all} points (voxels seen in >= {args.min_scans} scans)")
    if args.free_votes > 0:
        n_all = len(p_world)
        votes = free_space_votes(scans, T_world_lidar, p_world)
        p_world = p_world[ground_mask(p_world) | (votes < args.free_votes)]
        print(f"free-space carving: kept {len(p_world)} of {n_all} points (seen through by < {args.free_votes} scans)")
    p_still = accumulate_scans(scans, np.tile(np.eye(4), (len(scans), 1, 1)), voxel_size=args.map_voxel)

    T_cam_world = T_cam_lidar @ se3_inverse(T_world_lidar[0])
    image = seq.image(0)
    views = {
        "odometry_map_frame0.png": render_depth_overlay(image, seq.camera, transform_points(T_cam_world, p_world)),
        "odometry_single_scan_frame0.png": render_depth_overlay(
            image, seq.camera, transform_points(T_cam_lidar, accumulate_scans(scans[:1], T_world_lidar[:1]))),
        "odometry_map_no_motion_frame0.png": render_depth_overlay(
            image, seq.camera, transform_points(T_cam_lidar, p_still)),
    }
    for name, rgb in views.items():
        save_png(args.out / name, np.ascontiguousarray(rgb))
        print(f"wrote {args.out / name}")
    bev = render_bird_eye(p_world, T_world_lidar)
    save_png(args.out / "odometry_map_bev.png", np.ascontiguousarray(bev))
    print(f"wrote {args.out / 'odometry_map_bev.png'} (top view, 5 cm/pixel, colour = height)")
    # enlarged crops of the image centre (bridge, poles, signs), one row per view
    w = image.shape[1]
    crops = [cv2.resize(v[:, w // 4: 3 * w // 4], None, fx=1.5, fy=1.5, interpolation=cv2.INTER_NEAREST)
             for v in views.values()]
    save_png(args.out / "odometry_crops_frame0.png", np.ascontiguousarray(np.vstack(crops)))
    print(f"wrote {args.out / 'odometry_crops_frame0.png'} (rows: map, single scan, map without motion; "
          f"extrinsic: {source})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
