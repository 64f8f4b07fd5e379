"""Several cameras around one LiDAR: each camera's ``T_cam_lidar``, and how well they agree.

``--camera cam2,cam3`` (or, for a bag, ``--image-topic /front/image_raw,/left/image_raw``) runs
:func:`lsq_calib.pipeline.run` once per camera on the same scans and the same LiDAR poses (the
odometry runs for the first camera; the others take its poses when their scans have the same
content), each into its own folder ``OUT/<camera>/`` (a topic's folder is its name with ``/`` as
``_``). The cameras are then compared pair by pair with the first: the estimated
camera-to-camera transform ``T_b_a = T_b_lidar @ inv(T_a_lidar)``, its covariance, and, where
the dataset knows both extrinsics (KITTI's ``P2``, ``P3``), the known transform and the
difference. ``OUT/rig.json`` holds the comparison.

The calibrations are independent: the covariance of ``T_b_a`` (left perturbation ``[rho (m),
phi (rad)]`` of ``T_b_a``) is ``Sigma_b + Ad(T_b_a) Sigma_a Ad(T_b_a)^T``, which leaves out what
the cameras share (the LiDAR map and poses), so it is a lower bound when the map is biased.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from .app import camera_names, open_sequence, prepare_out_dir, write_json
from .calibrate import CalibrationResult
from .errors import ConfigError
from .geometry import se3_adjoint, se3_inverse
from .metrics import calibration_error
from .odometry import OdometryResult, scan_fingerprint
from .pipeline import RunConfig, RunSummary, run
from .report import transform_dict

#: the exit code of a rig is its worst camera's: a failed camera fails the rig
_SEVERITY = {"calibrated": 0, "poorly_constrained": 1, "failed": 2}


def is_rig(config: RunConfig) -> bool:
    """``config`` names several cameras: ``camera`` or, for a bag, ``image_topic`` comma-separated."""
    topic = config.dataset_options.get("image_topic") if config.dataset == "rosbag" else None
    return "," in config.camera or (topic is not None and "," in str(topic))


def rig_members(config: RunConfig) -> list[tuple[str, RunConfig]]:
    """``(name, one-camera config)`` per camera of a rig config (:func:`is_rig`), in the order given.

    A bag's image topics may come with as many ``info_topic`` entries (comma-separated, in the
    same order); else each topic's ``CameraInfo`` is found beside it."""
    if "," in config.camera:
        return [(name, replace(config, camera=name)) for name in camera_names(config.camera)]
    options = config.dataset_options
    topics = camera_names(str(options["image_topic"]))
    infos: list[str | None] = [None] * len(topics)
    if options.get("info_topic"):
        infos = list(camera_names(str(options["info_topic"])))
        if len(infos) != len(topics):
            raise ConfigError(f"--info-topic names {len(infos)} topics for {len(topics)} image topics")
    return [(topic.strip("/").replace("/", "_") or "camera",
             replace(config, dataset_options={**options, "image_topic": topic, "info_topic": info}))
            for topic, info in zip(topics, infos)]


def relative_pose(ra: CalibrationResult, rb: CalibrationResult, gt_a: np.ndarray | None = None,
                  gt_b: np.ndarray | None = None) -> dict[str, Any]:
    """Camera b relative to camera a, from their results: the estimate, its covariance and sigmas,
    and, when both ground truths ``gt_a``, ``gt_b`` (``T_cam_lidar``) are known, the known
    transform and the difference."""
    T_b_a = rb.T_cam_lidar @ se3_inverse(ra.T_cam_lidar)
    Ad = se3_adjoint(T_b_a)
    cov = np.asarray(rb.covariance, float) + Ad @ np.asarray(ra.covariance, float) @ Ad.T
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    out: dict[str, Any] = {
        "T_b_a": transform_dict(T_b_a),
        "baseline_m": float(np.linalg.norm(T_b_a[:3, 3])),
        "covariance": cov,
        "std_translation_m": std[:3],
        "std_rotation_deg": np.degrees(std[3:]),
        "known": None,
    }
    if gt_a is not None and gt_b is not None:
        known = gt_b @ se3_inverse(gt_a)
        err = calibration_error(T_b_a, known)
        out["known"] = {"T_b_a": transform_dict(known), "baseline_m": float(np.linalg.norm(known[:3, 3])),
                        "rotation_deg": err.rotation_deg, "translation_m": err.translation_m}
    return out


@dataclass(frozen=True)
class RigSummary:
    """What a multi-camera run did.

    Attributes
    ----------
    out_dir : the rig's folder (one result folder per camera inside, and ``rig.json``).
    cameras : the camera names, in the order given.
    summaries : one :class:`~lsq_calib.pipeline.RunSummary` per camera.
    pairs : ``{"a": name, "b": name, **relative_pose(...)}`` for each camera after the first.
    """

    out_dir: Path
    cameras: tuple[str, ...]
    summaries: tuple[RunSummary, ...]
    pairs: tuple[dict[str, Any], ...]

    @property
    def exit_code(self) -> int:
        """The worst camera's verdict exit code."""
        worst = max(self.summaries, key=lambda s: _SEVERITY.get(s.result.status, 2))
        return worst.result.verdict.exit_code

    def table(self) -> str:
        """Each camera's status and extrinsic, then each pair's transform against the known one."""
        lines = [f"{'camera':<8} {'status':<19} {'t [m]':<26} {'E_r deg':>8} {'E_t m':>7}  results"]
        for name, s in zip(self.cameras, self.summaries):
            t = s.result.T_cam_lidar[:3, 3]
            err = s.result.error
            e_r = f"{err.rotation_deg:8.3f}" if err is not None else f"{'-':>8}"
            e_t = f"{err.translation_m:7.3f}" if err is not None else f"{'-':>7}"
            lines.append(f"{name:<8} {s.result.status:<19} {t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f}   {e_r} {e_t}  {s.out_dir}")
        for p in self.pairs:
            t = np.asarray(p["T_b_a"]["matrix"])[:3, 3]
            st = p["std_translation_m"]
            text = (f"{p['b']} from {p['a']}: t [m] {t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f} (sigma {st[0]:.4f} {st[1]:.4f} "
                    f"{st[2]:.4f}), baseline {p['baseline_m']:.4f} m")
            if p["known"] is not None:
                k = p["known"]
                text += (f"; known baseline {k['baseline_m']:.4f} m, off by {k['rotation_deg']:.3f} deg / "
                         f"{k['translation_m']:.4f} m")
            lines.append(text)
        lines.append(f"rig: {self.out_dir / 'rig.json'}")
        return "\n".join(lines)


def run_cameras(config: RunConfig, show_progress: bool = False) -> RigSummary:
    """Calibrate each camera of a rig config (:func:`rig_members`) and compare them (module doc).

    Every camera's data is opened and checked before anything is written; the LiDAR odometry
    (when the data has no poses) runs for the first camera, and a camera whose scans have the
    same content (size and sampled hash, whatever their path) takes its poses.

    Raises
    ------
    ConfigError : fewer than two cameras, or a bad name; as :func:`lsq_calib.pipeline.run` raises.
    """
    members = rig_members(config)
    names = [name for name, _ in members]
    if len(members) < 2:
        raise ConfigError(f"--camera '{config.camera}': a rig run needs two or more cameras")
    truths, scan_contents = [], []
    for _, member in members:  # bad data of any camera stops the run before a folder is made
        sequence = open_sequence(member.dataset, synthetic=member.synthetic, root=member.root, seq=member.seq,
                                 path=member.path, camera=member.camera, frames=member.frames, drive=member.drive,
                                 options=member.dataset_options)
        truths.append(sequence.T_cam_lidar_gt)
        scan_contents.append(None if sequence.has_poses else [scan_fingerprint(p)[1::2] for p in sequence.scan_paths])
    out_dir = prepare_out_dir(config.out, config.dataset, config.force)
    summaries: list[RunSummary] = []
    first_poses: tuple[np.ndarray, str] | None = None
    for k, (name, member) in enumerate(members):
        camera_dir = out_dir / name
        # the same scans (by content: a bag's topics are extracted apart) take the first camera's poses
        shared = first_poses if scan_contents[k] is not None and scan_contents[k] == scan_contents[0] else None
        summary = run(replace(member, out=camera_dir, force=True), show_progress, poses=shared)
        cache = camera_dir / "lidar_odometry.npz"
        if k == 0 and cache.is_file():
            first_poses = (OdometryResult.load(cache).T_world_lidar, f"LiDAR odometry of {name} ({cache})")
        summaries.append(summary)
    pairs = tuple({"a": names[0], "b": b, **relative_pose(summaries[0].result, s.result, truths[0], gt)}
                  for b, s, gt in zip(names[1:], summaries[1:], truths[1:]))
    write_json(out_dir / "rig.json", {
        "cameras": {name: {"status": s.result.status, "T_cam_lidar": transform_dict(s.result.T_cam_lidar),
                           "std_translation_m": s.result.std_translation_m,
                           "std_rotation_deg": s.result.std_rotation_deg,
                           "error": None if s.result.error is None else s.result.error.as_dict(),
                           "result": str(s.out_dir / "result.json")}
                    for name, s in zip(names, summaries)},
        "pairs": pairs,
        "note": "pairs: T_b_a = T_b_lidar @ inv(T_a_lidar); its covariance treats the cameras' "
                "calibrations as independent (the shared LiDAR map is left out)",
    })
    return RigSummary(out_dir, tuple(names), tuple(summaries), pairs)
