"""The ablations of the paper: named variants of a :class:`~lsq_calib.config.CalibrationConfig`.

One table for the command line (``lsq-calib --ablation``) and the evaluation harness
(``lsq-calib eval --ablation``). Each name sets fields of the nested config, given as dotted
names (``"schedule.decoupled": False``), on top of whatever the configuration already is.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from .config import CalibrationConfig
from .config_file import apply_overrides, nested
from .errors import ConfigError

#: ablation name -> the fields of :class:`CalibrationConfig` it sets (dotted names)
ABLATIONS: dict[str, dict[str, Any]] = {
    "full": {},
    "base": {"schedule.decoupled": False, "depth.dense": False},
    "no-decoupling": {"schedule.decoupled": False},
    "no-dense-depth": {"depth.dense": False},
    "no-soft-mask": {"depth.soft_mask": False},
    "no-edges": {"image.edges": False},
    "rendered-photometric": {"experimental.rendered_photometric": True},
    "no-grid-start": {"schedule.coarse_search_step_deg": 0.0},
}

#: what each ablation does, for ``--help``
DESCRIPTIONS: dict[str, str] = {
    "full": "every term, with gradient decoupling (the defaults)",
    "base": "no gradient decoupling and no dense depth anchoring (the paper's Base row)",
    "no-decoupling": "one joint LM over geometry, appearance and extrinsic instead of the block-coordinate schedule",
    "no-dense-depth": "sparse LiDAR depth only",
    "no-soft-mask": "dense depth without the volumetric soft mask",
    "no-edges": "no LiDAR-to-image edge alignment term",
    "rendered-photometric": "the paper's rendered photometric term instead of photo-consistency",
    "no-grid-start": "the LM stages from the start itself, without the rotation grid search before them",
}

#: names of earlier versions -> why they are gone
REMOVED: dict[str, str] = {"no-reprojection": "the reprojection term was removed"}


def ablation_help() -> str:
    """One line per ablation: ``name (what it does)``, comma separated."""
    return "; ".join(f"{name} ({DESCRIPTIONS[name]})" for name in ABLATIONS)


def check_ablation(name: str, option: str = "--ablation") -> str:
    """``name`` when it is in :data:`ABLATIONS`; :class:`ConfigError` otherwise (removed names say why)."""
    if name in REMOVED:
        raise ConfigError(f"{option} '{name}' was removed: {REMOVED[name]}")
    if name not in ABLATIONS:
        raise ConfigError(f"{option} '{name}' is not known; choose from {', '.join(ABLATIONS)}")
    return name


def parse_ablations(text: str | None, option: str = "--ablation") -> tuple[str, ...]:
    """``"no-dense-depth, no-soft-mask"`` -> ``("no-dense-depth", "no-soft-mask")``, each checked."""
    if text is None:
        return ()
    return tuple(check_ablation(name, option) for name in (p.strip() for p in text.split(",")) if name)


def ablation_overrides(names: Iterable[str]) -> dict[str, Any]:
    """The dotted fields the ablations ``names`` set together (later names win)."""
    out: dict[str, Any] = {}
    for name in names:
        out.update(ABLATIONS[check_ablation(name)])
    return out


def with_ablations(config: CalibrationConfig, names: Iterable[str]) -> CalibrationConfig:
    """``config`` with the fields of the ablations ``names`` set."""
    overrides = ablation_overrides(names)
    return apply_overrides(config, nested(overrides), "calibration") if overrides else config
