"""Tables of several evaluations together: ``lsq-calib eval --merge DIR --merge DIR --out OUT``.

A long evaluation (the component table over four datasets, a nine-level noise sweep) can run in
parts: one folder per dataset, per group of levels or per session, each with its own
``results.csv``. :func:`merge_results` reads them back (:func:`~.records.read_results_csv`),
refuses a run that two folders both hold, and :func:`merged_config` describes the union (its
datasets, perturbation sizes, ablations and starts) so that :func:`~.tables.write_tables` writes
the tables, the component table and the noise sweep as one evaluation would.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from ..errors import ConfigError, InputError
from .records import RunRecord, read_results_csv
from .specs import EvalConfig


def merge_results(folders: Sequence[Path]) -> list[RunRecord]:
    """The runs of every folder's ``results.csv``, in folder order.

    Raises
    ------
    InputError : a folder has no readable ``results.csv``.
    ConfigError : two folders hold the same run (dataset, ablation, start and calibration seed).
    """
    records: list[RunRecord] = []
    seen: dict[tuple, Path] = {}
    for folder in folders:
        path = Path(folder) / "results.csv"
        if not path.is_file():
            raise InputError(path, "not found: --merge takes result folders of lsq-calib eval")
        for r in read_results_csv(path):
            key = (r.dataset, r.ablation, r.start, r.calibration_seed)
            if key in seen:
                raise ConfigError(f"the run {r.dataset} / {r.ablation} / {r.start} (seed {r.calibration_seed}) is in "
                                  f"both {seen[key]} and {folder}: merge each run once")
            seen[key] = Path(folder)
            records.append(r)
    if not records:
        raise ConfigError(f"no runs in {', '.join(str(f) for f in folders)}")
    return records


def merged_config(records: Sequence[RunRecord], base: EvalConfig) -> EvalConfig:
    """``base`` with the datasets, perturbation sizes, ablations and starts of ``records``
    (in order of first appearance; ``n_starts``: the most seeded starts of one start set)."""
    perturbations = tuple(dict.fromkeys((r.perturbation_deg, r.perturbation_m) for r in records
                                        if math.isfinite(r.perturbation_deg)))
    per_set = Counter((r.dataset, r.ablation, r.start_group) for r in records if math.isfinite(r.perturbation_deg))
    return replace(base,
                   datasets=tuple(dict.fromkeys(r.dataset_spec for r in records)),
                   ablations=tuple(dict.fromkeys(r.ablation for r in records)),
                   perturbations=perturbations,
                   n_starts=max(per_set.values(), default=0),
                   axis_aligned=any(not math.isfinite(r.perturbation_deg) for r in records))
