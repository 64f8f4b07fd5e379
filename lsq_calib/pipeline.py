"""The pipeline: the only code that opens datasets, writes result folders and draws pictures.

Stages of :func:`run`: open the dataset, obtain LiDAR poses (the dataset's own, or LiDAR
odometry cached in the result folder), choose the initial extrinsic, build the Gaussian proxy,
write the result folder. The calibration solver stage joins here when it exists (see the README's
status section); until then the run stops after the proxy and says so in its summary.
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .datasets.base import Sequence
from .errors import ConfigError, InputError
from .geometry import se3_inverse
from .initial import resolve_initial_extrinsic
from .metrics import calibration_error
from .odometry import OdometryConfig, cached_lidar_poses
from .proxy import ProxyConfig
from .datasets.synthetic import PRESETS, SyntheticConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunConfig:
    """Everything a run depends on; written to ``config.json`` in the result folder."""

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
    proxy: ProxyConfig = field(default_factory=ProxyConfig)
    overlay_frames: int = 3

    def with_config_file(self, path: Path) -> "RunConfig":
        """This config with the sections of a ``--config`` file applied (see :mod:`.config_file`)."""
        from dataclasses import replace

        from .config_file import apply_overrides, read_config_file

        sections = read_config_file(path)
        out = self
        for name in ("synthetic", "odometry", "proxy"):
            if name in sections:
                out = replace(out, **{name: apply_overrides(getattr(out, name), sections[name], name)})
        ignored = sorted(set(sections) - {"synthetic", "odometry", "proxy"})
        if ignored:
            log.warning("config sections %s are not used by this version's pipeline", ", ".join(ignored))
        return out


@dataclass(frozen=True)
class RunSummary:
    """What a run did and where its files are."""

    out_dir: Path
    dataset: str
    n_frames: int
    pose_source: str
    init_source: str
    T_cam_lidar_init: np.ndarray
    error_init: dict[str, float] | None
    n_gaussians: int
    timings_s: dict[str, float]
    stages_done: tuple[str, ...]
    stages_missing: tuple[str, ...]

    def table(self) -> str:
        """A short human-readable summary for the terminal."""
        rows = [
            ("dataset", f"{self.dataset} ({self.n_frames} frames)"),
            ("poses", self.pose_source),
            ("initial extrinsic", self.init_source),
        ]
        if self.error_init is not None:
            rows.append(("initial error", f"E_r {self.error_init['E_r_deg']:.3f} deg, E_t {self.error_init['E_t_m']:.3f} m"))
        rows.append(("Gaussians", f"{self.n_gaussians:,}"))
        rows.append(("time", ", ".join(f"{k} {v:.1f} s" for k, v in self.timings_s.items())))
        rows.append(("stages done", ", ".join(self.stages_done)))
        if self.stages_missing:
            rows.append(("not yet run", ", ".join(self.stages_missing) + " (experimental in lsq_calib.calibrate, not yet run by the CLI: see the README)"))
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


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(_jsonable(data), indent=2) + "\n")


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


def write_overlays(sequence: Sequence, T_cam_lidar: np.ndarray, out_dir: Path, tag: str, n: int) -> list[Path]:
    """LiDAR points coloured by depth over ``n`` evenly spread frames; returns the PNG paths."""
    from .viz import overlay_points, project_scan, save_png

    paths = []
    for i in np.unique(np.linspace(0, len(sequence) - 1, n).round().astype(int)):
        uv, depth = project_scan(sequence.camera, T_cam_lidar, sequence.scan(int(i)))
        img = overlay_points(sequence.image(int(i)), uv, depth)
        paths.append(save_png(out_dir / f"overlay_{tag}_{int(sequence.frame_ids[i]):06d}.png", img))
    return paths


def run(config: RunConfig, show_progress: bool = False) -> RunSummary:
    """Run the main job on the dataset of ``config`` and write its result folder."""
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

    t = time.perf_counter()
    from .proxy import build_proxy

    proxy, stats = build_proxy(sequence, sequence.T_world_lidar, T_init, config.proxy, return_stats=True)
    timings["proxy"] = time.perf_counter() - t

    t = time.perf_counter()
    overlays = write_overlays(sequence, T_init, out_dir, "init", config.overlay_frames)
    _write_proxy_render(proxy, sequence, T_init, out_dir)
    timings["pictures"] = time.perf_counter() - t

    from .datasets.io import write_poses_txt

    write_poses_txt(out_dir / "poses_T_world_lidar.txt", sequence.T_world_lidar)
    write_json(out_dir / "config.json", asdict(config))
    summary = RunSummary(
        out_dir=out_dir,
        dataset=sequence.name,
        n_frames=len(sequence),
        pose_source=sequence.pose_source,
        init_source=init_source,
        T_cam_lidar_init=T_init,
        error_init=error_init,
        n_gaussians=stats.n_gaussians,
        timings_s=timings,
        stages_done=("load", "poses", "proxy", "pictures"),
        stages_missing=("calibration solver",),
    )
    write_json(
        out_dir / "run.json",
        {
            "dataset": sequence.name,
            "frame_ids": sequence.frame_ids,
            "pose_source": sequence.pose_source,
            "odometry": odometry_diag,
            "T_cam_lidar_init": T_init,
            "init_source": init_source,
            "T_cam_lidar_gt": sequence.T_cam_lidar_gt,
            "error_init": error_init,
            "proxy": asdict(stats),
            "timings_s": timings,
            "stages_done": summary.stages_done,
            "stages_missing": summary.stages_missing,
            "overlays": [p.name for p in overlays],
        },
    )
    return summary


def _write_proxy_render(proxy, sequence: Sequence, T_cam_lidar: np.ndarray, out_dir: Path) -> None:
    """Rendered colour and depth of the proxy at frame 0 (half resolution), next to the image."""
    import cv2

    from .render import render
    from .viz import depth_colours, save_png

    camera = sequence.camera.scaled(0.5)
    T_cam_world = T_cam_lidar @ se3_inverse(sequence.T_world_lidar[0])
    out = render(proxy, camera, T_cam_world)
    colour = np.clip(out.color.reshape(camera.height, camera.width, -1), 0, 1)
    if colour.shape[2] == 1:
        colour = np.repeat(colour, 3, axis=2)
    valid = out.alpha > 0.5
    # expected termination depth (depth / alpha), in the colours of the LiDAR overlays
    depth_rgb = depth_colours(out.depth / np.maximum(out.alpha, 1e-6))
    depth_rgb[~valid] = 0
    depth_rgb = depth_rgb.reshape(camera.height, camera.width, 3)
    image = cv2.resize(sequence.image(0), (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    save_png(out_dir / "proxy_render_frame0.png", np.vstack([image, (255 * colour).astype(np.uint8), depth_rgb]))
