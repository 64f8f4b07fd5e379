"""The calibration run of ``lsq-calib``: the only code that writes a calibration result folder
and draws its pictures.

Stages of :func:`run`: open the dataset, obtain LiDAR poses (the dataset's own, or LiDAR
odometry cached in the result folder), choose the initial extrinsic, calibrate
(:func:`lsq_calib.calibrate.calibrate`: proxy, block-coordinate LM, covariance), then write the
result folder: ``result.json``, ``calib_kitti.txt``, ``ros2_static_transform.txt``,
``config.json``, ``run.json``, the poses, and the pictures (overlays before and after, edge
alignment, proxy render, convergence plot, coloured point cloud).
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .app import open_sequence, prepare_out_dir, with_odometry_poses, write_json
from .calibrate import CalibrationResult, check_frame_count
from .config import CalibrationConfig
from .datasets.base import Sequence
from .datasets.synthetic import PRESETS, SyntheticConfig
from .errors import LsqCalibError
from .findings import Finding, flagging
from .geometry import se3_inverse
from .initial import resolve_initial_extrinsic, start_uncertainty
from .metrics import calibration_error
from .odometry import OdometryConfig
from .report import kitti_calib_line, result_dict, ros2_static_transform_command, rotation_to_rpy_deg
from .verdict import StartUncertainty

log = logging.getLogger(__name__)
#: one plain line per step where no progress bar is drawn (stderr not a terminal: a CI log, nohup)
progress_log = logging.getLogger("lsq_calib.progress")

#: frame ids of the LiDAR and camera in ``ros2_static_transform.txt``
ROS_PARENT_FRAME = "lidar"
ROS_CHILD_FRAME = "camera"


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; written to ``config.json`` in the result folder.

    Attributes
    ----------
    dataset, seq, root, path, frames, camera, drive : which data (see :func:`lsq_calib.app.open_sequence`).
    dataset_options : the kind's own options (``rosbag``: topics, pairing tolerance, intrinsics).
    init : ``--init`` specification (:func:`lsq_calib.initial.resolve_initial_extrinsic`).
    seed : seed of the initial perturbation (the calibration's own seed is ``calibration.seed``).
    out, force : result folder, and whether a non-empty one may be written into.
    synthetic, odometry, calibration : settings of the synthetic scene, the LiDAR odometry (data
        without poses) and :func:`lsq_calib.calibrate.calibrate`; a ``--config`` file sets them
        (:func:`lsq_calib.config_file.merge_config_file`).
    overlay_frames : frames of the before/after overlays and edge views (evenly spread).
    ply_frames : views that colour the point cloud (evenly spread).
    ply_voxel_size : voxel of the coloured point cloud, m.
    edge_window : the LiDAR depth edges of frame t use the scans of frames t - w .. t + w (0: its
        own scan; on the real KITTI sample more frames added ghosts of moving vehicles and raised
        the edge distance from 2.8 to 4.2 px).
    edge_fill_px : radius of the hole closing of the LiDAR depth images (KITTI's rings are about
        5 px apart at full resolution).
    """

    dataset: str = "synthetic"
    seq: str | int | None = "0"
    root: Path | None = None
    path: Path | None = None
    frames: str | None = None
    camera: str = "cam2"
    drive: str | int | None = None
    dataset_options: dict[str, Any] = field(default_factory=dict)
    init: str = "auto"
    init_uncertainty: str | None = None
    starts: int = 1
    seed: int = 0
    out: Path | None = None
    force: bool = False
    synthetic: SyntheticConfig = field(default_factory=lambda: PRESETS["default"])
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    overlay_frames: int = 3
    ply_frames: int = 10
    ply_voxel_size: float = 0.05
    edge_window: int = 0
    edge_fill_px: int = 3


@dataclass(frozen=True)
class RunSummary:
    """What a run did and where its files are.

    Attributes
    ----------
    out_dir : the result folder.
    dataset, n_frames, pose_source, init_source : the data and where poses and start came from.
    result : the calibration result.
    timings_s : wall time per phase of the run (the calibration's own phases included).
    edge_alignment_px : ``{"init": .., "final": ..}`` mean distance (px) of LiDAR depth edges to
        image edges over the overlay frames (NaN when no edges were found).
    files : names of the files written.
    problems : the findings behind the result's verdict (failing or flagging ones), in order; the
        CLI ends with the verdict's exit code after the files are written.
    """

    out_dir: Path
    dataset: str
    n_frames: int
    pose_source: str
    init_source: str
    result: CalibrationResult
    timings_s: dict[str, float]
    edge_alignment_px: dict[str, float]
    files: tuple[str, ...]
    problems: tuple[Finding, ...]

    def table(self) -> str:
        """The final summary for the terminal."""
        r = self.result
        schedule = r.config.schedule
        rows: list[tuple[str, str]] = [
            ("status", r.status + "".join(f"; {reason}" for reason in r.verdict.reasons[:1])
             + (f" (+{len(r.verdict.reasons) - 1} more)" if len(r.verdict.reasons) > 1 else "")),
            ("dataset", f"{self.dataset} ({self.n_frames} frames)"),
            ("poses", self.pose_source),
            ("initial extrinsic", self.init_source),
            ("residual terms", ", ".join(r.active_terms) + ("" if schedule.decoupled else "; joint LM (no decoupling)")),
        ]
        if r.decisions:
            rows.append(("decided", ", ".join(f"{k} {_short(v)}" for k, v in r.decisions.items())))
        for name, T in (("T_cam_lidar", r.T_cam_lidar), ("T_lidar_cam", r.T_lidar_cam)):
            t = T[:3, 3]
            roll, pitch, yaw = rotation_to_rpy_deg(T[:3, :3])
            rows.append((name, f"t [m] {t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f}   "
                               f"roll/pitch/yaw [deg] {roll:+.3f} {pitch:+.3f} {yaw:+.3f}"))
        st, sr = np.asarray(r.std_translation_m, float), np.asarray(r.std_rotation_deg, float)
        if np.all(np.isfinite(st)) and np.all(np.isfinite(sr)):
            rows.append(("1-sigma", f"t [m] {st[0]:.4f} {st[1]:.4f} {st[2]:.4f}   rot [deg] "
                                    f"{sr[0]:.3f} {sr[1]:.3f} {sr[2]:.3f}  (about camera x, y, z)"))
        else:
            rows.append(("1-sigma", "not determined (see the warnings below)"))
        if r.error is not None and r.error_init is not None:
            rows.append(("error vs ground truth", f"E_r {r.error_init.rotation_deg:.3f} -> {r.error.rotation_deg:.3f} deg, "
                                                  f"E_t {r.error_init.translation_m:.3f} -> {r.error.translation_m:.3f} m"))
        ea = self.edge_alignment_px
        rows.append(("edge distance", f"{ea.get('init', float('nan')):.2f} -> {ea.get('final', float('nan')):.2f} px "
                                      "(LiDAR depth edges to image edges, mean)"))
        rows.append(("converged", "yes" if r.converged else f"no (stopped by max_rounds={schedule.max_rounds})"))
        for k, w in enumerate(r.warnings):
            rows.append(("warnings" if k == 0 else "", w if len(w) <= 200 else w[:197] + "..."))
        rows.append(("time", ", ".join(f"{k} {v:.1f} s" for k, v in self.timings_s.items())))
        rows.append(("results", str(self.out_dir)))
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


def _short(value: Any) -> str:
    """A decision's value for the summary table (long lists cut)."""
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, (list, tuple)):
        items = [_short(v) for v in value]
        return "[" + ", ".join(items if len(items) <= 6 else items[:5] + [f"... ({len(items)})"]) + "]"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _progress(show: bool, desc: str):
    """A ``(done, total)`` callback drawing a tqdm bar (or a :data:`progress_log` line per tenth)."""
    if not show:
        last = [-1]

        def line(done: int, total: int) -> None:
            tenth = 10 * done // max(total, 1)
            if tenth != last[0]:
                last[0] = tenth
                progress_log.info("%s: %d/%d frames", desc, done, total)

        return line, lambda: None
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="frame", leave=False)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return update, bar.close


def _stage_progress(show: bool, total: int, desc: str) -> tuple[Callable[[str], None], Callable[[], None]]:
    """A callback taking one text per step: a tqdm bar over ``total`` steps (or :data:`progress_log`
    lines), and its closer."""
    if not show:
        return (lambda text: progress_log.info("%s: %s", desc, text)), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", leave=False)
    started = [False]

    def say(text: str) -> None:
        if started[0]:
            bar.update(1)  # the previous step is done
        started[0] = True
        bar.set_postfix_str(text)

    return say, bar.close


def _evenly_spread(n: int, k: int) -> list[int]:
    return [int(i) for i in np.unique(np.linspace(0, n - 1, max(1, min(k, n))).round().astype(int))]


def _T_cam_world(T_cam_lidar: np.ndarray, T_world_lidar: np.ndarray) -> np.ndarray:
    return T_cam_lidar @ se3_inverse(T_world_lidar)


def write_overlays(sequence: Sequence, T_cam_lidar: np.ndarray, out_dir: Path, tag: str, frames: list[int]) -> list[Path]:
    """LiDAR points coloured by depth over the images of ``frames``; returns the PNG paths."""
    from .viz import overlay_points, project_scan, save_png

    paths = []
    for i in frames:
        uv, depth = project_scan(sequence.camera, T_cam_lidar, sequence.scan(i))
        img = overlay_points(sequence.image(i), uv, depth)
        paths.append(save_png(out_dir / f"overlay_{tag}_{int(sequence.frame_ids[i]):06d}.png", img))
    return paths


def write_edge_views(sequence: Sequence, T_init: np.ndarray, T_final: np.ndarray, out_dir: Path, frames: list[int],
                     window: int = 0, fill_px: int = 3) -> tuple[list[Path], dict[str, float]]:
    """Image edges against LiDAR depth edges, initial extrinsic above, calibrated below.

    Returns the PNG paths and the mean edge distance (px) over the frames for ``"init"`` and ``"final"``.
    """
    from .mapping import accumulate_scans
    from .viz import (
        depth_discontinuities,
        edge_alignment_px,
        edge_overlay,
        image_edges,
        save_png,
        stack_labelled,
        zbuffer_depth_image,
    )

    paths: list[Path] = []
    scores: dict[str, list[float]] = {"init": [], "final": []}
    n = len(sequence)
    for i in frames:
        near = range(max(0, i - window), min(n, i + window + 1))
        map_world = accumulate_scans((sequence.scan(j) for j in near), sequence.T_world_lidar[list(near)])
        image = sequence.image(i)
        img_edges = image_edges(image)
        panels, labels = [], []
        for tag, T in (("init", T_init), ("final", T_final)):
            depth = zbuffer_depth_image(sequence.camera, _T_cam_world(T, sequence.T_world_lidar[i]), map_world, fill_px)
            lidar_edges = depth_discontinuities(depth)
            score = edge_alignment_px(img_edges, lidar_edges)
            scores[tag].append(score)
            panels.append(edge_overlay(image, img_edges, lidar_edges))
            labels.append(f"{'initial' if tag == 'init' else 'calibrated'}: image edges green, LiDAR depth edges "
                          f"magenta (both: white), mean distance {score:.2f} px")
        paths.append(save_png(out_dir / f"edges_{int(sequence.frame_ids[i]):06d}.png", stack_labelled(panels, labels)))
    mean = {k: float(np.nanmean(v)) if np.any(np.isfinite(v)) else float("nan") for k, v in scores.items()}
    return paths, mean


def write_proxy_render(result: CalibrationResult, sequence: Sequence, out_dir: Path, frame: int = 0) -> Path:
    """Image, rendered colour and rendered depth of ``result.proxy`` at the calibrated extrinsic
    (full image; the renderer at its defaults, as the calibration runs it)."""
    from .render import render
    from .viz import render_pictures, save_png, stack_labelled

    camera = sequence.camera
    out = render(result.proxy, camera, _T_cam_world(result.T_cam_lidar, sequence.T_world_lidar[frame]),
                 frame_index=frame if frame < result.proxy.exposure.shape[0] else None)
    colour, depth = render_pictures(out.color, out.depth, out.alpha, camera.width, camera.height)
    fid = int(sequence.frame_ids[frame])
    return save_png(out_dir / f"proxy_render_{fid:06d}.png", stack_labelled(
        [sequence.image(frame), colour, depth],
        [f"image {fid}", "proxy colour at the calibrated extrinsic (normalised by opacity)",
         "proxy depth (red near, blue 50 m and beyond; black: nothing rendered)"]))


def write_coloured_cloud(sequence: Sequence, T_cam_lidar: np.ndarray, out_dir: Path, n_views: int,
                         voxel_size: float) -> tuple[Path, dict[str, int]]:
    """The accumulated map in the LiDAR frame of frame 0, coloured from the images (z-buffered)."""
    from .mapping import accumulate_scans
    from .viz import colour_points_from_images, write_ply

    n = len(sequence)
    map_world = accumulate_scans((sequence.scan(j) for j in range(n)), sequence.T_world_lidar, voxel_size)
    views = _evenly_spread(n, n_views)
    colours, seen = colour_points_from_images(
        map_world, sequence.camera, [_T_cam_world(T_cam_lidar, sequence.T_world_lidar[i]) for i in views],
        [sequence.image(i) for i in views])
    T_lidar0_world = se3_inverse(sequence.T_world_lidar[0])
    p_lidar0 = map_world[seen] @ T_lidar0_world[:3, :3].T + T_lidar0_world[:3, 3]
    path = write_ply(out_dir / "cloud_coloured.ply", p_lidar0, colours[seen])
    return path, {"n_map_points": int(len(map_world)), "n_coloured": int(seen.sum()), "n_views": len(views)}


def run(config: RunConfig, show_progress: bool = False,
        poses: tuple[np.ndarray, str] | None = None) -> RunSummary:
    """Calibrate the dataset of ``config`` and write its result folder.

    ``poses``: ``(T_world_lidar (N, 4, 4), source)`` for a dataset without poses of its own,
    instead of running the LiDAR odometry (the other cameras of a rig reuse the first's).

    Raises
    ------
    InputError, ConfigError : bad data or options, before the result folder is made (the data's
        files, the start and the folder are checked first; odometry and calibration come after).
    DegenerateError, DivergedError : from :func:`~lsq_calib.calibrate.calibrate`; ``run.json``
        then records the error.
    """
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    sequence = open_sequence(config.dataset, synthetic=config.synthetic, root=config.root, seq=config.seq,
                             path=config.path, camera=config.camera, frames=config.frames, drive=config.drive,
                             options=config.dataset_options)
    check_frame_count(len(sequence), config.calibration, sequence.name)
    # the start is chosen (and a bad --init refused) before the result folder and the odometry
    T_init, init_source = resolve_initial_extrinsic(config.init, sequence, config.seed)
    start = start_uncertainty(config.init, config.init_uncertainty)
    out_dir = prepare_out_dir(config.out, config.dataset, config.force)
    timings["load"] = time.perf_counter() - t0
    log.info("dataset %s: %d frames, camera %dx%d", sequence.name, len(sequence), sequence.camera.width, sequence.camera.height)

    t = time.perf_counter()
    odometry_diag = None
    if poses is not None and not sequence.has_poses:
        sequence = sequence.with_poses(*poses)
    if not sequence.has_poses:
        sequence, odometry_diag = _odometry_poses(sequence, out_dir, config, show_progress)
        timings["odometry"] = time.perf_counter() - t

    error_init = None
    if sequence.T_cam_lidar_gt is not None:
        error_init = calibration_error(T_init, sequence.T_cam_lidar_gt).as_dict()
    from .datasets.io import write_poses_txt

    write_poses_txt(out_dir / "poses_T_world_lidar.txt", sequence.T_world_lidar)
    write_json(out_dir / "config.json", asdict(config))
    run_info: dict[str, Any] = {
        "dataset": sequence.name,
        "frame_ids": sequence.frame_ids,
        "camera": asdict(sequence.camera),
        "lens": None if sequence.lens is None else asdict(sequence.lens),
        "pose_source": sequence.pose_source,
        "odometry": odometry_diag,
        "T_cam_lidar_init": T_init,
        "init_source": init_source,
        "start_uncertainty": {"rotation_deg": start.rotation_deg, "translation_m": start.translation_m},
        "starts": config.starts,
        "T_cam_lidar_gt": sequence.T_cam_lidar_gt,
        "error_init": error_init,
    }

    t = time.perf_counter()
    result = _calibrate(sequence, config.calibration, T_init, start, config.starts, show_progress, out_dir,
                        {**run_info, "timings_s": timings})
    timings["calibration"] = time.perf_counter() - t

    t = time.perf_counter()
    pictures, edge_scores, cloud_stats = write_pictures(sequence, T_init, result, out_dir, config, show_progress)
    timings["pictures"] = time.perf_counter() - t

    # phases in order, the calibration split into its own phases
    phases = {k: timings[k] for k in ("load", "odometry") if k in timings}
    for key in ("proxy", "data", "optimisation", "covariance"):
        if key in result.timings_s:
            phases[key] = result.timings_s[key]
    phases["pictures"] = timings["pictures"]
    phases["total"] = time.perf_counter() - t0
    run_info.update({
        "timings_s": {**phases, "calibration": timings["calibration"]},
        "edge_alignment_px": edge_scores,
        "coloured_cloud": cloud_stats,
        "pictures": pictures,
    })
    problems = tuple(f for f in result.findings if f.message in result.verdict.reasons)
    _write_results(out_dir, result, run_info, problems)
    return RunSummary(
        out_dir=out_dir,
        dataset=sequence.name,
        n_frames=len(sequence),
        pose_source=sequence.pose_source,
        init_source=init_source,
        result=result,
        timings_s=phases,
        edge_alignment_px=edge_scores,
        files=tuple(sorted(p.name for p in out_dir.iterdir())),
        problems=problems,
    )


def _odometry_poses(sequence: Sequence, out_dir: Path, config: RunConfig,
                    show_progress: bool) -> tuple[Sequence, dict[str, Any]]:
    """The sequence with LiDAR odometry poses (cached in the result folder) and their diagnostics."""
    update, close = _progress(show_progress, "LiDAR odometry")
    try:
        sequence, odo = with_odometry_poses(sequence, out_dir / "lidar_odometry.npz", config.odometry, update)
    finally:
        close()
    return sequence, {
        "fitness": odo.fitness,
        "inlier_rmse_m": odo.inlier_rmse,
        "median_inlier_rmse_m": float(np.nanmedian(odo.inlier_rmse)),
        "path_length_m": odo.path_length,
    }


def _calibrate(sequence: Sequence, calibration: CalibrationConfig, T_init: np.ndarray, start: StartUncertainty,
               starts: int, show_progress: bool, out_dir: Path, run_info: dict[str, Any]) -> CalibrationResult:
    """:func:`~lsq_calib.calibrate.calibrate` (or :func:`~lsq_calib.multistart.calibrate_starts`
    for several starts) with a progress bar; an error is recorded in ``run.json``, then raised."""
    from .calibrate import calibrate
    from .multistart import calibrate_starts
    from .schedule import max_stage_count

    say, close = _stage_progress(show_progress, starts * max_stage_count(calibration), "calibration")
    try:
        if starts > 1:
            return calibrate_starts(sequence, calibration, T_init, starts, start, say)[0]
        return calibrate(sequence, calibration, T_init, say, start_uncertainty=start)
    except LsqCalibError as exc:
        write_json(out_dir / "run.json", {**run_info, "error": f"{exc.__class__.__name__}: {exc}"})
        raise
    finally:
        close()


def write_pictures(sequence: Sequence, T_init: np.ndarray, result: CalibrationResult, out_dir: Path,
                   config: RunConfig, show_progress: bool) -> tuple[list[str], dict[str, float], dict[str, int]]:
    """Overlays, edge views, proxy render, convergence plot and coloured cloud: (file names,
    edge distances, cloud statistics)."""
    frames = _evenly_spread(len(sequence), config.overlay_frames)
    say, close = _stage_progress(show_progress, 6, "pictures")
    try:
        say("overlays")
        pictures = [p.name for p in write_overlays(sequence, T_init, out_dir, "init", frames)]
        pictures += [p.name for p in write_overlays(sequence, result.T_cam_lidar, out_dir, "final", frames)]
        say("edge views")
        edge_paths, edge_scores = write_edge_views(sequence, T_init, result.T_cam_lidar, out_dir, frames,
                                                   config.edge_window, config.edge_fill_px)
        pictures += [p.name for p in edge_paths]
        say("proxy render")
        pictures.append(write_proxy_render(result, sequence, out_dir).name)
        say("convergence plot")
        from .viz import convergence_plot, save_png

        pictures.append(save_png(out_dir / "convergence.png", convergence_plot(list(result.stages))).name)
        say("coloured point cloud")
        cloud_path, cloud_stats = write_coloured_cloud(sequence, result.T_cam_lidar, out_dir, config.ply_frames,
                                                       config.ply_voxel_size)
        pictures.append(cloud_path.name)
        say("done")
    finally:
        close()
    return pictures, edge_scores, cloud_stats


def _write_results(out_dir: Path, result: CalibrationResult, run_info: dict[str, Any],
                   problems: tuple[Finding, ...]) -> None:
    """``result.json``, ``calib_kitti.txt``, ``ros2_static_transform.txt`` and ``run.json``."""
    write_json(out_dir / "result.json", result_dict(result, run_info))
    (out_dir / "calib_kitti.txt").write_text(kitti_calib_line(result.T_cam_lidar) + "\n")
    (out_dir / "ros2_static_transform.txt").write_text(
        ros2_static_transform_command(result.T_lidar_cam, ROS_PARENT_FRAME, ROS_CHILD_FRAME) + "\n")
    write_json(out_dir / "run.json", {
        **run_info, "converged": result.converged, "warnings": list(result.warnings),
        "findings": [f.as_dict() for f in result.findings], "decisions": dict(result.decisions),
        "status": result.status, "verdict": result.verdict.as_dict(),
        "poorly_constrained": next((f.message for f in flagging(result.findings)), None),
        "n_gaussians": result.n_gaussians})
