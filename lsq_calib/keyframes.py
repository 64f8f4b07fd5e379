"""Keyframes chosen by excitation: by how far the LiDAR moved and turned, not by frame index.

Spreading ``max_frames`` evenly over the index range (:func:`even_index_frames`)
wastes the budget on a long stretch with uneven speed: a crawl gets keyframes a few centimetres
apart (no parallax between them), and a stop at a traffic light gets several copies of one view.
:func:`select_keyframes` instead

1. walks the sequence and keeps frame 0, then every frame whose LiDAR moved at least
   ``min_translation_m`` **or** turned at least ``min_rotation_deg`` since the last kept frame
   (a stop, identical poses, adds nothing; a frame must have moved or turned by a non-zero amount
   even when both thresholds are 0);
2. when more than ``max_frames`` frames pass, keeps ``max_frames`` of them spread evenly over
   those candidates, always keeping the first and the last (a steady drive, where every frame
   passes, keeps the even index spread; a stop and a crawl are thinned by step 1 first);
3. when fewer than 2 frames pass (a parked car, or a stretch shorter than the thresholds), falls
   back to the old even index spread capped at ``max_frames``; :attr:`Excitation.selection` is
   then ``"index"`` and :attr:`Excitation.path_length_m` shows how little the LiDAR moved
   (about 0 for a parked car), so the caller can flag the run.

Default thresholds (:data:`DEFAULT_MIN_TRANSLATION_M`, :data:`DEFAULT_MIN_ROTATION_DEG`)
---------------------------------------------------------------------------------------------
* 0.5 m: photo-consistency compares views, and what it measures is parallax, ``f * b / D``
  pixels for a baseline ``b`` at depth ``D``. KITTI (f ~ 720 px): 0.5 m gives 36 px at 10 m and
  18 px at 20 m at full resolution, still 4-9 px at the quarter-resolution level; far above
  LiDAR-odometry translation noise (cm per frame). Below KITTI's ~1 m per frame at 10 Hz, so a
  normal drive keeps every frame as a candidate and the budget spreads them by distance, which
  for a steady speed equals today's index spread; a crawl at 0.08 m per frame keeps one frame in
  7 (6 * 0.08 = 0.48 m < 0.5 m), a stop keeps none.
* 5 deg: a turn on the spot gives no parallax (the camera centre moves only by the lever arm,
  ~0.3 m * 0.087 rad ~ 2.6 cm on KITTI), but it does give a new view: 5 deg shifts the image by
  ~63 px (f ~ 720 px), ~6 % of KITTI's ~80 deg field of view, so neighbours still overlap by
  > 90 %; and rotation is what excites the extrinsic's translation (hand-eye observability).
  Well above odometry rotation noise (~0.1 deg per frame). A 90 deg corner then yields ~18
  candidates.
* Their ratio, 0.1 m per deg (5.7 m per rad), is the factor that puts rotation into the arc
  length: a translation ``b`` shifts the image of a point at depth ``D`` by ``b / D`` rad, a
  rotation ``theta`` by ``theta``, so the two equal for a scene depth of ~5.7 m, a near urban
  scene.
* With the default ``max_frames = 20``, a 4 km KITTI drive (4000 frames, all candidates) keeps a keyframe
  every ~210 m of path, as today's index spread would at steady speed; a 30 s crawl-then-stop
  (15 s at 0.08 m per frame, 12 m, then 15 s parked; 300 frames) keeps its 20 keyframes all in
  the crawl, 0.56-1.12 m apart, where the index spread puts 10 of its 20 frames in the stop,
  identical.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from .errors import ConfigError
from .geometry import rotation_angle_deg

#: Default ``min_translation_m``: enough baseline for parallax (see the module docstring).
DEFAULT_MIN_TRANSLATION_M = 0.5
#: Default ``min_rotation_deg``: a distinct view well above odometry noise (module docstring).
DEFAULT_MIN_ROTATION_DEG = 5.0
#: Rotation-to-distance factor of the arc length when the thresholds give none (a threshold 0 or
#: infinite): the defaults' ratio, 0.5 m / 5 deg.
DEFAULT_M_PER_DEG = DEFAULT_MIN_TRANSLATION_M / DEFAULT_MIN_ROTATION_DEG
#: Tolerance of the rigid-pose check (that of :func:`lsq_calib.geometry.is_rigid`).
RIGID_ATOL = 1e-6
#: Motion at or below these counts as none (round-off of identical poses), m and deg.
_STILL_M = 1e-9
_STILL_DEG = 1e-7


@dataclass(frozen=True)
class Excitation:
    """The keyframes chosen and how much the sequence moved.

    Attributes
    ----------
    frames : kept keyframe indices, increasing.
    path_length_m : distance travelled by the LiDAR origin over the whole sequence (sum of
        frame-to-frame steps), m. About 0 for a parked car.
    rotation_range_deg : the largest geodesic angle between a kept keyframe's LiDAR orientation
        and the first keyframe's, deg in [0, 180] (a full 360 deg loop reads as the angle of the
        last keyframe relative to the first, not 360: see ``rotation_path_deg``).
    rotation_path_deg : the angle turned over the whole sequence (sum of frame-to-frame geodesic
        angles), deg; counts a loop in full.
    spacing_m, spacing_deg : per kept keyframe, the LiDAR's translation (m) and rotation (deg)
        since the previous kept keyframe; 0 for the first.
    n_candidates : frames that passed the thresholds, before the ``max_frames`` budget.
    selection : ``"motion"`` (chosen by the thresholds) or ``"index"`` (fewer than 2 frames
        passed: the even index spread; the caller should flag the run).
    m_per_deg : the ratio of the two thresholds (m per deg of turning), reported only: the budget
        now spreads over the candidates, not along an arc length.
    """

    frames: tuple[int, ...]
    path_length_m: float
    rotation_range_deg: float
    rotation_path_deg: float
    spacing_m: tuple[float, ...]
    spacing_deg: tuple[float, ...]
    n_candidates: int
    selection: str
    m_per_deg: float

    def as_dict(self) -> dict[str, Any]:
        """Plain Python values (lists, floats, ints, str) for JSON."""
        return {
            "frames": [int(t) for t in self.frames],
            "path_length_m": float(self.path_length_m),
            "rotation_range_deg": float(self.rotation_range_deg),
            "rotation_path_deg": float(self.rotation_path_deg),
            "spacing_m": [float(s) for s in self.spacing_m],
            "spacing_deg": [float(s) for s in self.spacing_deg],
            "n_candidates": int(self.n_candidates),
            "selection": str(self.selection),
            "m_per_deg": float(self.m_per_deg),
        }

    def to_json(self) -> str:
        """:meth:`as_dict` as a JSON string."""
        return json.dumps(self.as_dict())


def rotation_equivalent_m_per_deg(min_translation_m: float, min_rotation_deg: float) -> float:
    """Metres of arc length that one degree of turning counts as when spreading the budget.

    The thresholds' ratio, so that turning ``min_rotation_deg`` counts as much as moving
    ``min_translation_m`` (as in the keep rule); :data:`DEFAULT_M_PER_DEG` when either threshold
    is 0 or infinite (the ratio is then 0 or undefined).
    """
    if 0 < min_translation_m < math.inf and 0 < min_rotation_deg < math.inf:
        return float(min_translation_m / min_rotation_deg)
    return DEFAULT_M_PER_DEG


def even_index_frames(n_frames: int, max_frames: int) -> np.ndarray:
    """At most ``max_frames`` indices evenly spread over ``n_frames``."""
    return np.unique(np.linspace(0, n_frames - 1, min(n_frames, max_frames)).round().astype(int))


def _validate(T_world_lidar: Any, max_frames: Any, min_translation_m: Any, min_rotation_deg: Any) -> np.ndarray:
    if isinstance(max_frames, bool) or not isinstance(max_frames, Integral) or max_frames < 2:
        raise ConfigError(f"max_frames must be an integer >= 2, got {max_frames!r}")
    for name, value in (("min_translation_m", min_translation_m), ("min_rotation_deg", min_rotation_deg)):
        if isinstance(value, bool) or not isinstance(value, Real) or math.isnan(value) or value < 0:
            raise ConfigError(f"{name} must be a number >= 0, got {value!r}")
    try:
        T = np.asarray(T_world_lidar, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"T_world_lidar is not a numeric array: {exc}") from None
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 1:
        raise ConfigError(f"T_world_lidar has shape {T.shape}, expected (N, 4, 4) with N >= 1")
    if not np.all(np.isfinite(T)):
        bad = int(np.flatnonzero(~np.isfinite(T).all(axis=(1, 2)))[0])
        raise ConfigError(f"T_world_lidar[{bad}] is not finite")
    R = T[:, :3, :3]
    orth_err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    det_err = np.abs(np.linalg.det(R) - 1.0)
    row_err = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    bad_frames = np.flatnonzero((orth_err > RIGID_ATOL) | (det_err > RIGID_ATOL) | (row_err > RIGID_ATOL))
    if bad_frames.size:
        t = int(bad_frames[0])
        raise ConfigError(f"T_world_lidar[{t}] is not a rigid transform (and {bad_frames.size - 1} more frames)"
                          if bad_frames.size > 1 else f"T_world_lidar[{t}] is not a rigid transform")
    return T


def _threshold_walk(T: np.ndarray, min_translation_m: float, min_rotation_deg: float) -> list[int]:
    """Frame 0, then each frame that moved or turned enough (and at all) since the last kept one."""
    origins = T[:, :3, 3]
    R = T[:, :3, :3]
    kept = [0]
    for t in range(1, T.shape[0]):
        last = kept[-1]
        moved_m = float(np.linalg.norm(origins[t] - origins[last]))
        turned_deg = float(rotation_angle_deg(R[last].T @ R[t]))
        if (moved_m >= min_translation_m and moved_m > _STILL_M) or (
                turned_deg >= min_rotation_deg and turned_deg > _STILL_DEG):
            kept.append(t)
    return kept


def select_keyframes(T_world_lidar: np.ndarray, max_frames: int,
                     min_translation_m: float = DEFAULT_MIN_TRANSLATION_M,
                     min_rotation_deg: float = DEFAULT_MIN_ROTATION_DEG) -> Excitation:
    """Keyframes chosen by motion: at most ``max_frames``, each one having moved at least
    ``min_translation_m`` or turned at least ``min_rotation_deg`` since the previous candidate.

    Parameters
    ----------
    T_world_lidar : (N, 4, 4) finite rigid LiDAR poses, ``p_world = T_world_lidar[t] @ p_lidar``.
    max_frames : the budget, an integer >= 2.
    min_translation_m, min_rotation_deg : keep thresholds, >= 0; ``inf`` switches one criterion
        off. Defaults: :data:`DEFAULT_MIN_TRANSLATION_M`, :data:`DEFAULT_MIN_ROTATION_DEG` (the
        module docstring gives the reasons).

    Returns
    -------
    :class:`Excitation`. ``selection == "index"`` (the even index spread of
    the index spread) when fewer than 2 frames pass the thresholds; ``path_length_m``
    is then about 0 for a sequence without motion.

    Raises
    ------
    ConfigError : poses not (N, 4, 4), not finite or not rigid; ``max_frames`` not an integer
        >= 2; a threshold negative or NaN.
    """
    T = _validate(T_world_lidar, max_frames, min_translation_m, min_rotation_deg)
    max_frames = int(max_frames)
    min_translation_m, min_rotation_deg = float(min_translation_m), float(min_rotation_deg)
    origins, R = T[:, :3, 3], T[:, :3, :3]
    m_per_deg = rotation_equivalent_m_per_deg(min_translation_m, min_rotation_deg)

    # frame-to-frame steps of the whole sequence
    step_m = np.linalg.norm(np.diff(origins, axis=0), axis=1)
    step_deg = rotation_angle_deg(np.swapaxes(R[:-1], 1, 2) @ R[1:])

    candidates = _threshold_walk(T, min_translation_m, min_rotation_deg)
    if len(candidates) < 2:
        frames = even_index_frames(T.shape[0], max_frames)
        selection = "index"
    else:
        frames = np.asarray(candidates, dtype=int)
        if frames.size > max_frames:
            # evenly over the candidates: a normal drive (every frame a candidate) keeps the index
            # spread, while a stop (no candidates) and a crawl (every k-th frame) are thinned first
            frames = frames[even_index_frames(frames.size, max_frames)]
        selection = "motion"

    spacing_m = np.concatenate([[0.0], np.linalg.norm(np.diff(origins[frames], axis=0), axis=1)])
    R_kept = R[frames]
    spacing_deg = np.concatenate([[0.0], rotation_angle_deg(np.swapaxes(R_kept[:-1], 1, 2) @ R_kept[1:])])
    range_deg = float(rotation_angle_deg(R_kept[0].T @ R_kept).max())
    return Excitation(
        frames=tuple(int(t) for t in frames),
        path_length_m=float(step_m.sum()),
        rotation_range_deg=range_deg,
        rotation_path_deg=float(step_deg.sum()),
        spacing_m=tuple(float(s) for s in spacing_m),
        spacing_deg=tuple(float(s) for s in spacing_deg),
        n_candidates=len(candidates),
        selection=selection,
        m_per_deg=m_per_deg,
    )
