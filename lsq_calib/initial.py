"""Parsing the user's choice of initial extrinsic (``--init``)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .datasets.base import Sequence
from .errors import ConfigError, InputError
from .metrics import axis_aligned_extrinsic, perturb_extrinsic
from .verdict import DEFAULT_START_UNCERTAINTY, StartUncertainty

INIT_HELP = (
    "initial T_cam_lidar: 'auto' (the dataset's own initial guess, else axis-aligned), "
    "'axis-aligned' (camera axes aligned with the LiDAR's, zero translation), "
    "'perturb:DEG,M' (ground truth turned by exactly DEG degrees about a random axis and moved "
    "by exactly M metres; needs a ground truth; seeded by --seed), 'gt' (the ground truth), "
    "or a file holding a 4x4 matrix (JSON/YAML nested list or 16 numbers, or text)"
)


def read_transform_file(path: str | Path) -> np.ndarray:
    """A 4x4 rigid transform from JSON/YAML (nested list, 16 numbers, or a mapping with key
    ``T_cam_lidar``) or plain text (16 or 12 numbers, row-major)."""
    from .datasets.io import read_text_file

    path = Path(path)
    text = read_text_file(path, "extrinsic file")
    try:
        if path.suffix.lower() in (".json",):
            data = json.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = [float(x) for x in text.replace(",", " ").split()]
    except Exception as exc:
        raise InputError(path, f"cannot parse extrinsic ({exc.__class__.__name__})") from None
    if isinstance(data, dict):
        if "T_cam_lidar" not in data:
            raise InputError(path, "extrinsic mapping lacks the key 'T_cam_lidar'")
        data = data["T_cam_lidar"]
    try:
        arr = np.asarray(data, dtype=float).ravel()
    except (TypeError, ValueError):
        raise InputError(path, "extrinsic must be 16 (or 12) numbers") from None
    if arr.size == 12:
        arr = np.r_[arr, 0.0, 0.0, 0.0, 1.0]
    if arr.size != 16:
        raise InputError(path, f"extrinsic must be 16 (or 12) numbers, found {arr.size}")
    from .datasets.io import require_rigid

    return require_rigid(arr.reshape(4, 4), path, "extrinsic", atol=1e-4)


def start_uncertainty(init: str, stated: str | None = None) -> StartUncertainty:
    """How far the start of ``--init`` may be from the truth: ``--init-uncertainty DEG,M`` when
    given, else by the kind of start: ``perturb:DEG,M`` exactly DEG / M, ``gt`` 1 deg / 0.1 m, a
    dataset's guess or a file 5 deg / 0.5 m, the axis-aligned guess
    :data:`lsq_calib.verdict.DEFAULT_START_UNCERTAINTY`."""
    if stated is not None:
        deg, metres = _pair(stated, "--init-uncertainty", "DEG,M, e.g. 5,0.5")
        if deg > 180.0:
            raise ConfigError(f"--init-uncertainty '{stated}': {deg:g} deg is more than 180 deg; "
                              "give the angle in degrees, 0 to 180")
        return StartUncertainty(deg, metres)
    spec = (init or "auto").strip()
    if spec.startswith("perturb:"):
        deg, metres = _perturbation(spec)
        # a start of exactly 0 deg or 0 m is still allowed its own estimate's error
        return StartUncertainty(max(deg, 0.1), max(metres, 0.01))
    if spec == "gt":
        return StartUncertainty(1.0, 0.1)
    if spec in ("axis-aligned", "auto"):
        return DEFAULT_START_UNCERTAINTY
    return StartUncertainty(5.0, 0.5)


def _pair(text: str, option: str, expected: str) -> tuple[float, float]:
    """``"DEG,M"`` as two finite numbers, else a :class:`ConfigError` naming the option."""
    import math

    try:
        deg_text, m_text = text.split(",")
        deg, metres = float(deg_text), float(m_text)
    except ValueError:
        raise ConfigError(f"{option} must look like {expected}") from None
    if not (math.isfinite(deg) and math.isfinite(metres) and deg >= 0 and metres >= 0):
        raise ConfigError(f"{option} needs two finite numbers >= 0 ({expected}), got {text!r}")
    return deg, metres


def _perturbation(spec: str) -> tuple[float, float]:
    """DEG and M of ``perturb:DEG,M`` (a rotation of at most 180 deg), else :class:`ConfigError`."""
    deg, metres = _pair(spec.split(":", 1)[1] if ":" in spec else "", f"--init '{spec}'",
                        "perturb:DEG,M, e.g. perturb:2,0.2")
    if deg > 180.0:
        raise ConfigError(f"--init '{spec}': a rotation of {deg:g} deg is more than 180 deg; "
                          f"give the angle in degrees, 0 to 180")
    return deg, metres


def resolve_initial_extrinsic(spec: str, sequence: Sequence, seed: int) -> tuple[np.ndarray, str]:
    """The initial ``T_cam_lidar`` (4, 4) for ``--init`` and a description of where it came from."""
    spec = (spec or "auto").strip()
    if spec == "auto":
        if sequence.T_cam_lidar_init is not None:
            return np.asarray(sequence.T_cam_lidar_init, float), "dataset initial guess"
        return axis_aligned_extrinsic(), "axis-aligned (dataset has no initial guess)"
    if spec == "axis-aligned":
        return axis_aligned_extrinsic(), "axis-aligned"
    if spec in ("gt", "perturb") or spec.startswith("perturb:"):
        if sequence.T_cam_lidar_gt is None:
            raise ConfigError(f"--init {spec} needs a ground-truth extrinsic, and {sequence.name} has none")
        if spec == "gt":
            return np.asarray(sequence.T_cam_lidar_gt, float), "ground truth"
        deg, metres = _perturbation(spec)
        T0 = perturb_extrinsic(sequence.T_cam_lidar_gt, deg, metres, np.random.default_rng(seed))
        return T0, f"ground truth perturbed by {deg:g} deg / {metres:g} m (seed {seed})"
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"--init '{spec}' is neither a known mode nor an existing file ({INIT_HELP})")
    return read_transform_file(path), f"file {path}"
