"""The pipeline: the only code that opens datasets, writes result folders and draws pictures.

Stages of :func:`run`: open the dataset, obtain LiDAR poses (the dataset's own, or LiDAR
odometry cached in the result folder), choose the initial extrinsic, calibrate
(:func:`lsq_calib.calibrate.calibrate`: proxy, block-coordinate LM, covariance), then write the
result folder: ``result.json``, ``calib_kitti.txt``, ``ros2_static_transform.txt``,
``config.json``, ``run.json``, the poses, and the pictures (overlays before and after, edge
alignment, proxy render, convergence plot, coloured point cloud).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .calibrate import CalibrationConfig, CalibrationResult
from .datasets.base import Sequence
from .datasets.synthetic import PRESETS, SyntheticConfig
from .errors import ConfigError, InputError, LsqCalibError
from .geometry import se3_inverse
from .initial import resolve_initial_extrinsic
from .metrics import calibration_error
from .odometry import OdometryConfig, cached_lidar_poses
from .report import kitti_calib_line, result_dict, ros2_static_transform_command, rotation_to_rpy_deg, to_jsonable

log = logging.getLogger(__name__)

#: ``--ablation`` names -> the :class:`CalibrationConfig` switch each turns off
ABLATIONS: dict[str, str] = {
    "no-decoupling": "gradient_decoupling",
    "no-dense-depth": "dense_depth",
    "no-soft-mask": "soft_mask",
    "no-reprojection": "reprojection",
    "no-edges": "edge_alignment",
}
ABLATION_HELP = (
    "comma list of components to switch off (the paper's ablations): no-decoupling (one joint LM "
    "over geometry, appearance and extrinsic instead of the block-coordinate schedule), "
    "no-dense-depth (sparse LiDAR depth only), no-soft-mask (dense depth without the volumetric "
    "soft mask), no-reprojection (no multi-frame reprojection term), no-edges (no LiDAR-to-image "
    "edge alignment term)"
)

#: frame ids of the LiDAR and camera in ``ros2_static_transform.txt``
ROS_PARENT_FRAME = "lidar"
ROS_CHILD_FRAME = "camera"


def parse_ablation(text: str | None) -> dict[str, bool]:
    """``"no-dense-depth,no-soft-mask"`` -> ``{"dense_depth": False, "soft_mask": False}``.

    Raises :class:`ConfigError` for an unknown name.
    """
    if text is None or not text.strip():
        return {}
    out: dict[str, bool] = {}
    for name in (part.strip() for part in text.split(",")):
        if not name:
            continue
        if name not in ABLATIONS:
            raise ConfigError(f"--ablation '{name}' is not known; choose from {', '.join(ABLATIONS)}")
        out[ABLATIONS[name]] = False
    return out


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; written to ``config.json`` in the result folder.

    Attributes
    ----------
    dataset, seq, root, path, frames, camera : which data (see :func:`open_sequence`).
    init : ``--init`` specification (:func:`lsq_calib.initial.resolve_initial_extrinsic`).
    seed : seed of the initial perturbation (the calibration's own seed is ``calibration.seed``).
    out, force : result folder, and whether a non-empty one may be written into.
    synthetic, odometry, calibration : settings of the synthetic scene, the LiDAR odometry (data
        without poses) and :func:`lsq_calib.calibrate.calibrate` (proxy and renderer included).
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
    init: str = "auto"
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

    def with_config_file(self, path: Path) -> "RunConfig":
        """This config with the sections of a ``--config`` file applied (see :mod:`.config_file`).

        ``calibration`` sets :class:`CalibrationConfig` fields; ``proxy`` and ``render`` (top-level
        sections, or mappings inside ``calibration``) set its ``proxy`` and ``render`` fields.
        """
        from .config_file import apply_overrides, read_config_file

        sections = read_config_file(path)
        out = self
        for name in ("synthetic", "odometry"):
            if name in sections:
                out = replace(out, **{name: apply_overrides(getattr(out, name), sections[name], name)})
        calibration = out.calibration
        cal_section = dict(sections.get("calibration", {}))
        nested = {name: cal_section.pop(name) for name in ("proxy", "render") if isinstance(cal_section.get(name), dict)}
        if cal_section:
            calibration = apply_overrides(calibration, cal_section, "calibration")
        for name in ("proxy", "render"):
            for where, values in ((f"calibration.{name}", nested.get(name)), (name, sections.get(name))):
                if values:
                    calibration = replace(calibration, **{name: apply_overrides(getattr(calibration, name), values, where)})
        return replace(out, calibration=calibration)

    def with_ablation(self, text: str | None) -> "RunConfig":
        """This config with the ``--ablation`` switches turned off."""
        switches = parse_ablation(text)
        if not switches:
            return self
        return replace(self, calibration=replace(self.calibration, **switches))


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
    problem : the poorly constrained direction the covariance found, or ``None``; the CLI ends
        with exit code 4 and this message after the files are written.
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
    problem: str | None

    def table(self) -> str:
        """The final summary for the terminal."""
        r = self.result
        rows: list[tuple[str, str]] = [
            ("dataset", f"{self.dataset} ({self.n_frames} frames)"),
            ("poses", self.pose_source),
            ("initial extrinsic", self.init_source),
            ("residual terms", ", ".join(r.active_terms) + ("" if r.config.gradient_decoupling else "; joint LM (no decoupling)")),
        ]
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
        rows.append(("converged", "yes" if r.converged else f"no (stopped by max_rounds={r.config.max_rounds})"))
        for k, w in enumerate(r.warnings):
            rows.append(("warnings" if k == 0 else "", w if len(w) <= 200 else w[:197] + "..."))
        rows.append(("time", ", ".join(f"{k} {v:.1f} s" for k, v in self.timings_s.items())))
        rows.append(("results", str(self.out_dir)))
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows)


def open_sequence(config: RunConfig) -> Sequence:
    """The dataset a run config names, frame selection applied."""
    if config.dataset == "synthetic":
        from .datasets.synthetic import load_synthetic

        return load_synthetic(config.synthetic, frames=config.frames)
    from .datasets.registry import open_dataset

    return open_dataset(
        config.dataset, root=config.root, seq=config.seq, camera=config.camera, frames=config.frames, path=config.path
    )


def prepare_out_dir(out: Path | None, dataset: str, force: bool) -> Path:
    """Create the result folder; refuse an existing non-empty one unless ``force``."""
    if out is None:
        out = Path("outputs") / f"{dataset}-{datetime.now():%Y%m%d-%H%M%S}"
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "result path exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise InputError(out, "result folder exists and is not empty; choose another --out or pass --force")
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN and infinities as ``null``); returns the path."""
    path.write_text(json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")
    return path


def _progress(show: bool, desc: str):
    """A ``(done, total)`` callback drawing a tqdm bar, or ``None``."""
    if not show:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="frame", leave=False)

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    return update, bar.close


def expected_stage_count(config: CalibrationConfig) -> int:
    """Upper bound of the progress texts :func:`~lsq_calib.calibrate.calibrate` sends (proxy + LM stages)."""
    per_round = 2 if config.gradient_decoupling else 1
    prefit = 1 if config.appearance_prefit_iterations > 0 else 0
    n_edge_levels = sum(config.edges_only(s) for s in config.pyramid_scales)
    n_full_levels = len(config.pyramid_scales) - n_edge_levels
    return 1 + n_edge_levels + n_full_levels * (prefit + config.max_rounds * per_round)


def _stage_progress(show: bool, total: int, desc: str) -> tuple[Callable[[str], None], Callable[[], None]]:
    """A callback taking one text per step: a tqdm bar over ``total`` steps (or log lines), and its closer."""
    if not show:
        return (lambda text: log.info("%s: %s", desc, text)), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", leave=False)
    started = [False]

    def say(text: str) -> None:
        if started[0]:
            bar.update(1)  # the previous step is done
        started[0] = True
        bar.set_postfix_str(text)

    return say, bar.close


def poorly_constrained_message(result: CalibrationResult) -> str | None:
    """The finding that makes a run end with exit code 4 (after its files), or ``None``.

    A run is flagged when the eigen report of the covariance has warnings, or a warning of the
    result says a direction is poorly constrained.
    """
    findings: list[str] = []
    if result.eigen is not None:
        findings += list(result.eigen.warnings)
    findings += [w for w in result.warnings if "poorly constrained" in w and w not in findings]
    if not findings:
        return None
    named = [w for w in findings if "poorly constrained" in w]
    return (named or findings)[0]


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
    from .viz import depth_discontinuities, edge_alignment_px, edge_overlay, image_edges, save_png, stack_labelled, zbuffer_depth_image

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
    """Image, rendered colour and rendered depth of ``result.proxy`` at the calibrated extrinsic (full image)."""
    from .render import render
    from .viz import render_pictures, save_png, stack_labelled

    camera = sequence.camera
    out = render(result.proxy, camera, _T_cam_world(result.T_cam_lidar, sequence.T_world_lidar[frame]),
                 frame_index=frame if frame < result.proxy.exposure.shape[0] else None, config=result.config.render)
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


def run(config: RunConfig, show_progress: bool = False) -> RunSummary:
    """Calibrate the dataset of ``config`` and write its result folder.

    Raises
    ------
    InputError, ConfigError : bad data or options (before anything but the folder is written).
    DegenerateError, DivergedError : from :func:`~lsq_calib.calibrate.calibrate`; ``run.json``
        then records the error.
    """
    from .calibrate import calibrate

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    sequence = open_sequence(config)
    if len(sequence) < 2:
        raise ConfigError(f"{sequence.name}: calibration needs at least 2 frames, the selection has {len(sequence)}")
    out_dir = prepare_out_dir(config.out, config.dataset, config.force)
    timings["load"] = time.perf_counter() - t0
    log.info("dataset %s: %d frames, camera %dx%d", sequence.name, len(sequence), sequence.camera.width, sequence.camera.height)

    t = time.perf_counter()
    odometry_diag = None
    if not sequence.has_poses:
        update, close = _progress(show_progress, "LiDAR odometry")
        try:
            odo = cached_lidar_poses(sequence, out_dir / "lidar_odometry.npz", config.odometry, update)
        finally:
            close()
        sequence = sequence.with_poses(odo.T_world_lidar, "lidar odometry (scan-to-map point-to-plane ICP)")
        odometry_diag = {
            "fitness": odo.fitness,
            "inlier_rmse_m": odo.inlier_rmse,
            "median_inlier_rmse_m": float(np.nanmedian(odo.inlier_rmse)),
            "path_length_m": odo.path_length,
        }
        timings["odometry"] = time.perf_counter() - t

    T_init, init_source = resolve_initial_extrinsic(config.init, sequence, config.seed)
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
        "pose_source": sequence.pose_source,
        "odometry": odometry_diag,
        "T_cam_lidar_init": T_init,
        "init_source": init_source,
        "T_cam_lidar_gt": sequence.T_cam_lidar_gt,
        "error_init": error_init,
    }

    t = time.perf_counter()
    say, close = _stage_progress(show_progress, expected_stage_count(config.calibration), "calibration")
    try:
        result = calibrate(sequence, config.calibration, T_init, say)
    except LsqCalibError as exc:
        run_info["timings_s"] = timings
        run_info["error"] = f"{exc.__class__.__name__}: {exc}"
        write_json(out_dir / "run.json", run_info)
        raise
    finally:
        close()
    timings["calibration"] = time.perf_counter() - t

    t = time.perf_counter()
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
    write_json(out_dir / "result.json", result_dict(result, run_info))
    (out_dir / "calib_kitti.txt").write_text(kitti_calib_line(result.T_cam_lidar) + "\n")
    (out_dir / "ros2_static_transform.txt").write_text(
        ros2_static_transform_command(result.T_lidar_cam, ROS_PARENT_FRAME, ROS_CHILD_FRAME) + "\n")
    problem = poorly_constrained_message(result)
    write_json(out_dir / "run.json", {**run_info, "converged": result.converged, "warnings": result.warnings,
                                      "poorly_constrained": problem, "n_gaussians": result.n_gaussians})
    files = tuple(sorted(p.name for p in out_dir.iterdir()))
    return RunSummary(
        out_dir=out_dir,
        dataset=sequence.name,
        n_frames=len(sequence),
        pose_source=sequence.pose_source,
        init_source=init_source,
        result=result,
        timings_s=phases,
        edge_alignment_px=edge_scores,
        files=files,
        problem=problem,
    )
