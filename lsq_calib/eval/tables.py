"""The tables of an evaluation: ``results.csv`` (one row per run), ``summary.csv``, ``summary.md``
and, for a noise sweep, ``noise_sweep.png``."""
from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import CalibrationConfig
from ..viz import save_png
from .records import RunRecord
from .specs import EvalConfig, start_group
from .sweep import sweep_levels, sweep_markdown, sweep_plot


@dataclass(frozen=True)
class SummaryRow:
    """Statistics of a group of runs (one table row; one row of ``summary.csv``).

    Error statistics are over the runs that produced a result (``n_ok``); the fractions are over
    all runs (``n_runs``), a failed run counting as neither converged nor successful;
    ``within_2sigma_fraction`` is over the ``n_with_sigma`` runs with finite sigmas. ``std`` is
    the sample standard deviation (ddof 1; NaN for a single run), ``p90`` the 90th percentile
    (linear interpolation). The switches (``gradient_decoupling`` ... ``rendered_photometric``)
    are those of the calibration settings of the row's ablation.
    """

    table: str
    dataset: str
    start: str
    ablation: str
    gradient_decoupling: bool
    dense_depth: bool
    soft_mask: bool
    edges: bool
    rendered_photometric: bool
    n_runs: int
    n_ok: int
    n_failed: int
    E_r_mean_deg: float
    E_r_std_deg: float
    E_r_median_deg: float
    E_r_p90_deg: float
    E_t_mean_m: float
    E_t_std_m: float
    E_t_median_m: float
    E_t_p90_m: float
    time_median_s: float
    converged_fraction: float
    success_fraction: float
    n_with_sigma: int
    within_2sigma_fraction: float

    def as_row(self) -> dict[str, Any]:
        row = asdict(self)
        for key in SWITCHES:
            row[key] = int(row[key])
        return row


#: the component switches of a :class:`SummaryRow`, as columns of ``summary.csv``
SWITCHES = ("gradient_decoupling", "dense_depth", "soft_mask", "edges", "rendered_photometric")


def switches(calibration: CalibrationConfig) -> tuple[bool, bool, bool, bool, bool]:
    """The values of :data:`SWITCHES` in ``calibration`` (``edges``: the edge term is asked for)."""
    return (calibration.schedule.decoupled, calibration.depth.dense, calibration.depth.soft_mask,
            calibration.image.edges_on, calibration.experimental.rendered_photometric)


def _stats(values: list[float]) -> tuple[float, float, float, float]:
    """mean, sample std (ddof 1), median, 90th percentile; NaN where undefined."""
    if not values:
        return (math.nan,) * 4
    v = np.asarray(values, float)
    std = float(np.std(v, ddof=1)) if len(v) > 1 else math.nan
    return float(np.mean(v)), std, float(np.median(v)), float(np.percentile(v, 90))


def summarise(records: list[RunRecord], table: str, dataset: str, start: str, ablation: str,
              calibration: CalibrationConfig) -> SummaryRow:
    """One :class:`SummaryRow` over ``records``."""
    ok = [r for r in records if r.ok]
    with_sigma = [r.within_2sigma_all for r in ok if r.within_2sigma_all is not None]
    n = len(records)
    return SummaryRow(
        table, dataset, start, ablation, *switches(calibration), n, len(ok), n - len(ok),
        *_stats([r.E_r_deg for r in ok]), *_stats([r.E_t_m for r in ok]),
        float(np.median([r.wall_time_s for r in ok])) if ok else math.nan,
        sum(r.converged for r in records) / n if n else math.nan,
        sum(r.success for r in records) / n if n else math.nan,
        len(with_sigma), sum(with_sigma) / len(with_sigma) if with_sigma else math.nan,
    )


def _ordered(values: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(values))


def summary_rows(records: list[RunRecord], config: EvalConfig) -> list[SummaryRow]:
    """The accuracy table (first ablation run: per dataset and start set, then "Average" over all
    its runs) and, with several ablations, the component table (per dataset and ablation over
    all its starts, as the paper's table on one benchmark; then "Average" over the datasets when
    there are several)."""
    rows: list[SummaryRow] = []
    ablations = [a for a in config.ablations if any(r.ablation == a for r in records)]
    if not ablations:
        return rows
    main = ablations[0]
    main_cfg = config.ablation_config(main)
    main_records = [r for r in records if r.ablation == main]
    for dataset in _ordered(r.dataset for r in main_records):
        of_dataset = [r for r in main_records if r.dataset == dataset]
        for group in _ordered(r.start_group for r in of_dataset):
            rows.append(summarise([r for r in of_dataset if r.start_group == group], "accuracy", dataset, group,
                                  main, main_cfg))
    rows.append(summarise(main_records, "accuracy", "Average", "all", main, main_cfg))
    if len(ablations) > 1:
        datasets = _ordered(r.dataset for r in records)
        for dataset in datasets + (["Average"] if len(datasets) > 1 else []):
            for ablation in ablations:
                of = _component_runs(records, dataset, ablation)
                if of:
                    rows.append(summarise(of, "components", dataset, "all", ablation, config.ablation_config(ablation)))
    return rows


def fmt(value: float, digits: int = 3) -> str:
    """A number for the tables; ``-`` for NaN."""
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def mean_std(mean: float, std: float, digits: int = 3) -> str:
    """``"0.123 (0.045)"`` as in the paper's tables (``(-)`` when the std is undefined)."""
    return f"{fmt(mean, digits)} ({fmt(std, digits)})"


def _fraction(value: float, n: int) -> str:
    return "-" if not math.isfinite(value) else f"{value:.0%} of {n}"


_STAT_HEADER = ("E_r [deg] mean (std)", "E_t [m] mean (std)", "E_r median", "E_r p90", "E_t median", "E_t p90",
                "time median [s]", "converged", "success", "within 2 sigma", "raised")


def _stat_cells(row: SummaryRow) -> list[str]:
    return [mean_std(row.E_r_mean_deg, row.E_r_std_deg), mean_std(row.E_t_mean_m, row.E_t_std_m),
            fmt(row.E_r_median_deg), fmt(row.E_r_p90_deg), fmt(row.E_t_median_m), fmt(row.E_t_p90_m),
            fmt(row.time_median_s, 1), _fraction(row.converged_fraction, row.n_runs),
            _fraction(row.success_fraction, row.n_runs), _fraction(row.within_2sigma_fraction, row.n_with_sigma),
            str(row.n_failed)]


def _component_runs(records: list[RunRecord], dataset: str, ablation: str) -> list[RunRecord]:
    """The runs of one component-table row (``dataset`` "Average": every dataset's)."""
    return [r for r in records if r.ablation == ablation and dataset in ("Average", r.dataset)]


def _verdicts(records: list[RunRecord], row: SummaryRow) -> str:
    """``"3 calibrated, 1 failed"``: the verdicts of a component row's runs (``raised``: no result)."""
    counts: dict[str, int] = {}
    for r in _component_runs(records, row.dataset, row.ablation):
        name = (r.verdict or "no verdict") if r.ok else "raised"
        counts[name] = counts.get(name, 0) + 1
    return ", ".join(f"{n} {name}" for name, n in counts.items())


def _md_table(header: Iterable[str], body: list[list[str]]) -> list[str]:
    header = list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(cells) + " |" for cells in body]


def markdown_summary(rows: list[SummaryRow], records: list[RunRecord], config: EvalConfig) -> str:
    """``summary.md``: the tables and the definitions of their columns."""
    accuracy = [r for r in rows if r.table == "accuracy"]
    components = [r for r in rows if r.table == "components"]
    lines: list[str] = []
    if accuracy:
        lines += [f"## Calibration accuracy (ablation: {accuracy[0].ablation})", ""]
        body = [[("**Average**" if r.dataset == "Average" else r.dataset), r.start, str(r.n_runs), *_stat_cells(r)]
                for r in accuracy]
        lines += _md_table(("Dataset", "Start", "Runs", *_STAT_HEADER), body) + [""]
    if components:
        lines += ["## Components (per dataset, all its starts)", ""]
        body = []
        for r in components:
            vsm = ("x" if r.soft_mask else "") if r.dense_depth else "n/a"  # the soft mask needs dense depth
            body.append([("**Average**" if r.dataset == "Average" else r.dataset), r.ablation,
                         "x" if r.gradient_decoupling else "", "x" if r.dense_depth else "", vsm,
                         "x" if r.edges else "", "rendered" if r.rendered_photometric else "consistency",
                         str(r.n_runs), *_stat_cells(r), _verdicts(records, r)])
        lines += _md_table(("Dataset", "Ablation", "GD", "DDA", "VSM", "Edges", "Photometric", "Runs", *_STAT_HEADER,
                            "verdicts"), body)
        lines += ["", "GD: gradient decoupling; DDA: dense depth anchoring; VSM: volumetric soft mask; Edges: the "
                  "edge alignment term; Photometric: photo-consistency or the rendered photometric term.", ""]
    lines += sweep_markdown(sweep_levels(records, config))
    pose_sources = _ordered(f"{r.dataset}: {r.pose_source}" for r in records)
    peak = max((r.peak_rss_mib for r in records), default=math.nan)
    lines += [
        "Errors as in the paper: E_r the geodesic rotation angle (degrees), E_t the translation distance (metres) "
        "against the ground truth. mean (std) and the percentiles are over the runs that returned a result "
        "(std: sample standard deviation, ddof 1; p90: 90th percentile, linear interpolation); a run that "
        "raised (no result, `n_failed` in summary.csv) is counted under 'raised' and as neither converged nor "
        "successful; a `failed` verdict is a result and is counted in the verdicts. The Average row pools every run "
        "of the table.",
        f"converged: the solver's own flag (the extrinsic update fell below its tolerance); success: "
        f"E_r <= {config.success_rotation_deg:g} deg and E_t <= {config.success_translation_m:g} m; "
        "within 2 sigma: the true error lies within twice the reported standard deviation on all six axes "
        "(tangent error log(T_gt inv(T_est)), over the runs that have a covariance).",
        f"Starts: {config.n_starts} seeded random start(s) (seed {config.seed}) per perturbation "
        f"({', '.join(start_group(d, m) for d, m in config.perturbations) or 'none'}), exact initial errors"
        + (", plus the axis-aligned start" if config.axis_aligned else "") + "; the same starts for every ablation.",
        "time: wall time of calibrate() per run, without dataset opening and LiDAR odometry. "
        f"Peak resident memory of the whole process: {fmt(peak / 1024, 2)} GiB.",
        "Poses: " + "; ".join(pose_sources) + ".",
    ]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        # every row's columns, in order of first appearance (a failed run has no phase times)
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for row in rows for k in row)), restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})


def write_results_csv(records: list[RunRecord], path: Path) -> None:
    """``results.csv``: one row per run (floats written exactly, ``repr``)."""
    if records:
        _write_csv(path, [r.as_row() for r in records])


def write_tables(records: list[RunRecord], config: EvalConfig, out_dir: Path) -> list[SummaryRow]:
    """Write ``results.csv``, ``summary.csv`` and ``summary.md`` into ``out_dir``, and
    ``noise_sweep.png`` when the evaluation has two or more perturbation sizes."""
    write_results_csv(records, out_dir / "results.csv")
    rows = summary_rows(records, config)
    if rows:
        _write_csv(out_dir / "summary.csv", [r.as_row() for r in rows])
    (out_dir / "summary.md").write_text(markdown_summary(rows, records, config))
    levels = sweep_levels(records, config)
    if levels:
        save_png(out_dir / "noise_sweep.png", sweep_plot(levels))
    return rows
