"""Reading ``--config FILE``: a YAML/JSON mapping of sections onto the frozen config dataclasses.

Example (YAML)::

    calibration:          # CalibrationConfig (lsq_calib.config), one mapping per group
      schedule:
        max_frames: 6
        pyramid_scales: [0.25, 0.5]
      image:
        edges: false
      map:
        voxel_size_m: 0.3
      seed: 1
    odometry:             # OdometryConfig fields
      window_size: 8
    synthetic:            # SyntheticConfig fields (the built-in scene)
      n_frames: 10

Unknown sections or fields are errors, so a typo never silently falls back to a default; so are
the settings of earlier versions (flat ``calibration`` fields, the ``proxy`` and ``render``
sections), with a message that says where each one went. Values are checked against the field
types (numbers finite, lists become tuples) before the dataclasses check their ranges.

:func:`merge_config_file` is the one way a file reaches an application config
(:class:`lsq_calib.pipeline.RunConfig`, :class:`lsq_calib.eval.EvalConfig`).
"""
from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError, InputError

T = TypeVar("T")

#: sections of a config file, in the order they are applied
SECTIONS = ("calibration", "odometry", "synthetic")

#: flat fields of ``calibration`` before the settings were grouped -> their dotted place now
MOVED: dict[str, str] = {
    "pyramid_scales": "schedule.pyramid_scales",
    "edges_only_below_scale": "schedule.edges_only_below_scale",
    "max_rounds": "schedule.max_rounds",
    "max_frames": "schedule.max_frames",
    "geometry_iterations": "schedule.geometry_iterations",
    "appearance_iterations": "schedule.image_iterations",
    "joint_iterations": "schedule.joint_iterations",
    "geometry_refit_deg": "schedule.geometry_refit_deg",
    "tol_rotation_deg": "schedule.tol_rotation_deg",
    "tol_translation_m": "schedule.tol_translation_m",
    "gradient_decoupling": "schedule.decoupled",
    "sigma_inv_depth": "depth.sigma_inv_depth",
    "depth_pixels": "depth.samples_per_frame",
    "dense_depth": "depth.dense",
    "soft_mask": "depth.soft_mask",
    "sigma_intensity": "image.sigma_intensity",
    "consistency_gaussians": "image.gaussians",
    "consistency_min_views": "image.min_views",
    "edge_alignment": "image.edges",
    "weight_edge": "image.weight_edge",
    "edge_min_cells": "image.edge_min_cells",
    "loss": "robust.loss",
    "f_scale": "robust.f_scale",
    "covariance_method": "covariance.method",
    "covariance_cell_m": "covariance.cell_m",
    "min_geometric_fraction": "covariance.min_geometric_fraction",
    "photometric": "experimental.rendered_photometric (true for the old 'rendered')",
    "proxy.voxel_size": "map.voxel_size_m",
    "proxy.remove_dynamic": "map.remove_dynamic",
}

_REPROJECTION = "was removed together with the reprojection term"
_CONTOUR = "was removed: each run decides its contour window from the map (result.json: decisions)"
_INTERNAL = "was removed: it is no longer a setting"

#: fields of ``calibration`` before the settings were grouped that are gone -> why
REMOVED: dict[str, str] = {
    "reprojection": _REPROJECTION,
    "reprojection_pixels": _REPROJECTION,
    "reprojection_offsets": _REPROJECTION,
    "weight_reprojection": _REPROJECTION,
    "consistency_edge_window_px": _CONTOUR,
    "contour_window_auto_px": _CONTOUR,
    "contour_window_sharp_px": _CONTOUR,
    "sharp_map_thickness_m": _CONTOUR,
    "render": "was removed: the renderer runs with its defaults",
    "proxy": "was removed: of the proxy settings only calibration.map.voxel_size_m and "
             "calibration.map.remove_dynamic remain",
    **{name: _INTERNAL for name in (
        "consistency_max_depth_ratio", "photometric_pixels", "weight_sparse_depth", "weight_dense_depth",
        "vsm_beta", "vsm_tau", "appearance_prefit_iterations", "min_diagonal", "geometry_initial_lambda",
        "appearance_solver", "covariance_tile_px", "consistency_min_gradient", "sigma_edge_px", "edge_max_px")},
}


def _section_defaults() -> dict[str, Any]:
    """The dataclass each section overrides, at its defaults (imported here: the modules are heavy)."""
    from .config import CalibrationConfig
    from .datasets.synthetic import SyntheticConfig
    from .odometry import OdometryConfig

    return {"calibration": CalibrationConfig(), "odometry": OdometryConfig(), "synthetic": SyntheticConfig()}


def _old_settings(sections: dict[str, Any]) -> list[str]:
    """One line per setting of an earlier version found in ``sections`` (empty when none)."""
    lines: list[str] = []
    calibration = sections.get("calibration")
    calibration = calibration if isinstance(calibration, dict) else {}
    for name in ("proxy", "render"):  # top-level sections, or mappings inside calibration
        if name in sections:
            lines += _old_group(name, name, sections[name])
        if name in calibration:
            lines += _old_group(f"calibration.{name}", name, calibration[name])
    for name in calibration:
        if name in MOVED:
            lines.append(f"calibration.{name} is now calibration.{MOVED[name]}")
        elif name in REMOVED and name not in ("proxy", "render"):
            lines.append(f"calibration.{name} {REMOVED[name]}")
    return lines


def _old_group(where: str, name: str, values: Any) -> list[str]:
    if name == "proxy" and isinstance(values, dict):
        moved = [f"{where}.{k} is now calibration.{MOVED[f'proxy.{k}']}" for k in values if f"proxy.{k}" in MOVED]
        if len(moved) == len(values) and moved:
            return moved
        return moved + [f"{where} {REMOVED['proxy']}"]
    return [f"{where} {REMOVED[name]}"]


def read_config_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The sections of a config file, each a (nested) mapping, checked against the dataclasses.

    Raises
    ------
    InputError : the file is missing or unreadable, is not a mapping, or has an unknown section.
    ConfigError : an unknown, moved or removed field, or a bad value; the message names the file
        and the field (``"f.yaml: calibration.max_rounds is now calibration.schedule.max_rounds"``).
    """
    path = Path(path)
    data = _parse(path)
    old = _old_settings(data)
    if old:
        raise ConfigError(f"{path}: settings of an earlier version: " + "; ".join(old))
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise InputError(path, f"unknown config section(s) {', '.join(unknown)}; known: {', '.join(SECTIONS)}")
    sections: dict[str, dict[str, Any]] = {}
    defaults = _section_defaults()
    for name, section in data.items():
        if section is not None and not isinstance(section, dict):
            raise InputError(path, f"config section '{name}' must be a mapping")
        sections[name] = dict(section or {})
        try:
            apply_overrides(defaults[name], sections[name], name)  # every field and value checked now
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    return sections


def _parse(path: Path) -> dict[str, Any]:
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
    return data


def apply_overrides(base: T, overrides: dict[str, Any], where: str) -> T:
    """``base`` (a frozen dataclass) with ``overrides`` applied; nested dataclass fields take
    nested mappings (``{"schedule": {"max_rounds": 2}}``).

    Values are checked against the field types first: numbers must be finite, booleans and
    integers exact, lists become tuples. Then the dataclass checks its ranges.

    Parameters
    ----------
    base : the dataclass instance to start from.
    overrides : field name -> value (or mapping, for a nested dataclass field).
    where : dotted name of ``base`` in messages (``"calibration"``, ``"synthetic"``).

    Raises
    ------
    ConfigError : an unknown field or a bad value, naming the field (``calibration.schedule.max_rounds``).
    """
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where} must be a mapping of its fields, got {overrides!r}")
    fields = {f.name: f for f in dataclasses.fields(base)}  # type: ignore[arg-type]
    unknown = [k for k in overrides if k not in fields]
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(_with_hint(k, fields) for k in unknown)}; "
                          f"known: {', '.join(fields)}")
    try:
        hints = typing.get_type_hints(type(base))
    except Exception:  # an annotation that cannot be evaluated here: its values are not type-checked
        hints = {}
    clean: dict[str, Any] = {}
    for name, value in overrides.items():
        current = getattr(base, name)
        if dataclasses.is_dataclass(current):
            clean[name] = apply_overrides(current, value, f"{where}.{name}")
        else:
            clean[name] = _conform(value, hints.get(name, Any), f"{where}.{name}")
    try:
        return dataclasses.replace(base, **clean)  # type: ignore[type-var]
    except ConfigError as exc:  # the dataclass's own check: make sure the message names the section
        message = str(exc)
        if message.startswith(where.split(".")[0]):
            raise
        raise ConfigError(f"{where}: {message}") from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _with_hint(name: str, known: Any) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    return f"{name} (did you mean {close[0]}?)" if close else name


def _describe(hint: Any) -> str:
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return "a finite number"
    if hint is str:
        return "a string"
    if hint is Path:
        return "a path"
    args = typing.get_args(hint)
    if typing.get_origin(hint) is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {len(args)} values"
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _describe(a) for a in args)
    return str(hint)


def _conform(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the type ``hint`` asks for (lists -> tuples, ints -> floats); :class:`ConfigError` if it is not."""
    ok, out = _try_conform(value, hint)
    if not ok:
        raise ConfigError(f"{where} must be {_describe(hint)}, got {value!r}")
    return out


def _try_conform(value: Any, hint: Any) -> tuple[bool, Any]:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True, _tuples(value)
    if hint is bool:
        return isinstance(value, bool), value
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if hint is float:
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        return (number and math.isfinite(value)), float(value) if number else value
    if hint is str:
        return isinstance(value, str), value
    if hint is Path:
        return isinstance(value, (str, Path)), Path(value) if isinstance(value, (str, Path)) else value
    if origin in (typing.Union, types.UnionType):
        if value is None:
            return type(None) in args, None
        for arg in (a for a in args if a is not type(None)):
            ok, out = _try_conform(value, arg)
            if ok:
                return True, out
        return False, value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False, value
        items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
        if len(items) != len(value):
            return False, value
        done = [_try_conform(v, h) for v, h in zip(value, items)]
        return all(ok for ok, _ in done), tuple(v for _, v in done)
    if isinstance(hint, type):
        return isinstance(value, hint), value
    return True, _tuples(value)


def _tuples(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


def merge_config_file(config: T, path: str | Path) -> T:
    """An application config with the sections of a config file applied: the one merge of a
    ``--config`` file, used by the pipeline and the evaluation harness.

    Parameters
    ----------
    config : a frozen dataclass with the fields ``calibration``
        (:class:`~lsq_calib.config.CalibrationConfig`) and ``odometry``
        (:class:`~lsq_calib.odometry.OdometryConfig`), and either ``synthetic`` (a
        :class:`~lsq_calib.datasets.synthetic.SyntheticConfig`: the file's fields replace its
        own) or ``synthetic_overrides`` (``(field, value)`` pairs applied to every synthetic
        preset: the file's fields are merged into them).
    path : the YAML/JSON file (see :func:`read_config_file`).

    Raises
    ------
    InputError, ConfigError : as :func:`read_config_file`; messages name the file.
    """
    sections = read_config_file(path)
    changes: dict[str, Any] = {}
    try:
        for name in ("calibration", "odometry"):
            if name in sections:
                changes[name] = apply_overrides(getattr(config, name), sections[name], name)
        if "synthetic" in sections:
            if hasattr(config, "synthetic_overrides"):
                merged = {**dict(config.synthetic_overrides), **sections["synthetic"]}  # type: ignore[attr-defined]
                changes["synthetic_overrides"] = tuple((k, _tuples(v)) for k, v in merged.items())
            else:
                changes["synthetic"] = apply_overrides(config.synthetic, sections["synthetic"], "synthetic")  # type: ignore[attr-defined]
    except ConfigError as exc:
        raise ConfigError(f"{Path(path)}: {exc}") from None
    return dataclasses.replace(config, **changes)  # type: ignore[type-var]


def nested(dotted: dict[str, Any]) -> dict[str, Any]:
    """``{"schedule.decoupled": False}`` -> ``{"schedule": {"decoupled": False}}`` (for :func:`apply_overrides`)."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        *groups, name = key.split(".")
        node = out
        for group in groups:
            node = node.setdefault(group, {})
        node[name] = value
    return out
