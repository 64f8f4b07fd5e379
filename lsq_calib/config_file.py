"""Reading ``--config FILE``: a YAML/JSON mapping of sections onto the frozen config dataclasses.

Example (YAML)::

    calibration:          # CalibrationConfig fields
      max_frames: 6
      pyramid_scales: [0.25, 0.5]
    proxy:                # ProxyConfig fields (nested in calibration)
      voxel_size: 0.12
    odometry:             # OdometryConfig fields
      window_size: 8
    synthetic:            # SyntheticConfig fields (the built-in scene)
      n_frames: 10

Unknown sections or fields are errors, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError, InputError

T = TypeVar("T")

SECTIONS = ("calibration", "proxy", "render", "odometry", "synthetic")


def read_config_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The sections of a config file (each a mapping); :class:`InputError` when unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "config file not found")
    try:
        text = path.read_text()
        if path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:
        raise InputError(path, f"cannot parse config ({exc.__class__.__name__}: {exc})".splitlines()[0]) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(path, "config file must hold a mapping of sections")
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise InputError(path, f"unknown config section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    for name, section in data.items():
        if section is not None and not isinstance(section, dict):
            raise InputError(path, f"config section '{name}' must be a mapping")
    return {k: dict(v or {}) for k, v in data.items()}


def apply_overrides(base: T, overrides: dict[str, Any], section: str) -> T:
    """``dataclasses.replace(base, **overrides)`` with lists turned into tuples and unknown
    fields reported as :class:`ConfigError`."""
    fields = {f.name: f for f in dataclasses.fields(base)}  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ConfigError(f"config section '{section}': unknown field(s) {', '.join(unknown)}")
    clean = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    try:
        return dataclasses.replace(base, **clean)  # type: ignore[type-var]
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config section '{section}': {exc}") from None
