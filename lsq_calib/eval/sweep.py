"""The noise sweep of an evaluation: errors against the size of the initial error.

With two or more perturbation sizes (``--perturb`` repeated, or ``--noise-sweep`` for the
paper's nine levels), :func:`sweep_levels` groups the seeded random starts of the first
ablation by dataset and size, :func:`sweep_markdown` writes the sweep table of ``summary.md``
and :func:`sweep_plot` draws ``noise_sweep.png``: E_r and E_t against the level, the median and
the min-max range per level, each run a dot (a cross where its verdict was ``failed``).

A level *holds* when every start ends within the success thresholds or is flagged ``failed``
by the verdict: a wrong answer must not come back as ``calibrated`` or ``poorly_constrained``.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..viz import put_text
from .records import RunRecord
from .specs import EvalConfig

#: the paper's noise sweep: k deg of rotation and 0.1 k m of translation, k = 1 .. 9
PAPER_SWEEP_LEVELS: tuple[tuple[float, float], ...] = tuple((float(k), round(0.1 * k, 10)) for k in range(1, 10))


@dataclass(frozen=True)
class SweepLevel:
    """The runs of one dataset at one initial error.

    Attributes
    ----------
    dataset : dataset label.
    perturbation_deg, perturbation_m : the initial error of every start of the level.
    runs : the level's runs (seeded random starts of the first ablation), in start order.
    success_rotation_deg, success_translation_m : the thresholds of "within".
    """

    dataset: str
    perturbation_deg: float
    perturbation_m: float
    runs: tuple[RunRecord, ...]
    success_rotation_deg: float
    success_translation_m: float

    def _errors(self, name: str) -> np.ndarray:
        return np.array([getattr(r, name) for r in self.runs if r.ok], float)

    @property
    def E_r_deg(self) -> np.ndarray:
        """(n_ok,) final rotation errors of the runs that returned a result, degrees."""
        return self._errors("E_r_deg")

    @property
    def E_t_m(self) -> np.ndarray:
        """(n_ok,) final translation errors of the runs that returned a result, metres."""
        return self._errors("E_t_m")

    def within(self, r: RunRecord) -> bool:
        return r.ok and r.E_r_deg <= self.success_rotation_deg and r.E_t_m <= self.success_translation_m

    @staticmethod
    def flagged_failed(r: RunRecord) -> bool:
        """The run raised, or its verdict is ``failed``."""
        return (not r.ok) or r.verdict == "failed"

    @property
    def n_within(self) -> int:
        return sum(self.within(r) for r in self.runs)

    @property
    def n_failed(self) -> int:
        return sum(self.flagged_failed(r) for r in self.runs)

    @property
    def n_wrong_unflagged(self) -> int:
        """Runs outside the thresholds whose verdict is not ``failed`` (``calibrated`` or
        ``poorly_constrained`` while wrong)."""
        return sum(not self.within(r) and not self.flagged_failed(r) for r in self.runs)

    @property
    def n_calibrated_wrong(self) -> int:
        """Runs outside the thresholds with the verdict ``calibrated``."""
        return sum(not self.within(r) and r.ok and r.verdict == "calibrated" for r in self.runs)

    @property
    def holds(self) -> bool:
        """Every start ends within the thresholds or is flagged ``failed``."""
        return bool(self.runs) and self.n_wrong_unflagged == 0

    @property
    def label(self) -> str:
        return f"{self.perturbation_deg:g} deg / {self.perturbation_m:g} m"


def sweep_levels(records: Sequence[RunRecord], config: EvalConfig) -> list[SweepLevel]:
    """The sweep levels of the first ablation's seeded starts, per dataset in order, levels by
    increasing rotation then translation; empty when the evaluation has fewer than two sizes."""
    if len(config.perturbations) < 2 or not config.ablations:
        return []
    main = next((a for a in config.ablations if any(r.ablation == a for r in records)), None)
    seeded = [r for r in records if r.ablation == main and math.isfinite(r.perturbation_deg)]
    levels = []
    for dataset in dict.fromkeys(r.dataset for r in seeded):
        for deg, m in sorted(set(config.perturbations)):
            runs = tuple(r for r in seeded if r.dataset == dataset and r.perturbation_deg == deg
                         and r.perturbation_m == m)
            if runs:
                levels.append(SweepLevel(dataset, deg, m, runs, config.success_rotation_deg,
                                         config.success_translation_m))
    return levels


def largest_holding_level(levels: Sequence[SweepLevel], dataset: str, within: bool = False) -> SweepLevel | None:
    """The largest level of ``dataset`` up to which every level holds, or with ``within`` up to
    which every run ends within the thresholds (``None``: the smallest level does not)."""
    best = None
    for level in (lv for lv in levels if lv.dataset == dataset):
        if not (level.n_within == len(level.runs) if within else level.holds):
            break
        best = level
    return best


def _range(values: np.ndarray, digits: int) -> tuple[str, str]:
    if values.size == 0:
        return "-", "-"
    return (f"{np.median(values):.{digits}f}", f"{values.min():.{digits}f} - {values.max():.{digits}f}")


def sweep_markdown(levels: Sequence[SweepLevel]) -> list[str]:
    """The sweep section of ``summary.md`` (no lines without levels)."""
    if not levels:
        return []
    lines = ["## Noise sweep (seeded starts at each initial error)", "",
             "| Dataset | Start | Runs | E_r [deg] median | E_r min - max | E_t [m] median | E_t min - max | "
             "within | failed | wrong, not flagged | holds |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for lv in levels:
        r_med, r_rng = _range(lv.E_r_deg, 3)
        t_med, t_rng = _range(lv.E_t_m, 3)
        lines.append(f"| {lv.dataset} | {lv.label} | {len(lv.runs)} | {r_med} | {r_rng} | {t_med} | {t_rng} | "
                     f"{lv.n_within} | {lv.n_failed} | {lv.n_wrong_unflagged} | {'yes' if lv.holds else 'no'} |")
    lines.append("")
    for dataset in dict.fromkeys(lv.dataset for lv in levels):
        best = largest_holding_level(levels, dataset)
        inside = largest_holding_level(levels, dataset, within=True)
        lines.append(f"- {dataset}: " + (f"every level up to {best.label} holds" if best is not None
                                         else "the smallest level does not hold")
                     + "; " + (f"every start within up to {inside.label}" if inside is not None
                               else "a start of the smallest level ends outside"))
    first = levels[0]
    lines += ["", f"within: E_r <= {first.success_rotation_deg:g} deg and E_t <= {first.success_translation_m:g} m; "
              "failed: the verdict is `failed` (or the run raised); a level holds when each of its runs is within "
              "or failed. The picture: noise_sweep.png.", ""]
    return lines


# ------------------------------------------------------------------------------ the picture
_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14), (23, 190, 207)]


def _log_axis(values: np.ndarray, floor: float) -> tuple[float, float]:
    """Decades (lo, hi) of a log axis covering ``values`` (those above ``floor``) and ``floor`` itself."""
    v = values[np.isfinite(values) & (values > 0)]
    lo = math.floor(math.log10(min(v.min(), floor) if v.size else floor))
    hi = math.ceil(math.log10(max(v.max(), floor) if v.size else floor * 10))
    return float(lo), float(hi if hi > lo else lo + 1)


def _panel(img: np.ndarray, box: tuple[int, int, int, int], levels: list[SweepLevel], datasets: list[str],
           attribute: str, threshold: float, title: str, unit: str) -> None:
    """One panel: ``attribute`` of every run against the level, log y axis, threshold dashed."""
    import cv2

    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
    put_text(img, title, (x0, y0 - 8), 0.5)
    labels = list(dict.fromkeys(lv.label for lv in levels))
    every = np.concatenate([getattr(lv, attribute) for lv in levels]) if levels else np.zeros(0)
    lo, hi = _log_axis(every, threshold)

    def y_of(value: float) -> int:
        v = min(max(value, 10.0 ** lo), 10.0 ** hi)
        return int(round(y1 - (math.log10(v) - lo) / (hi - lo) * (y1 - y0)))

    def x_of(index: float) -> int:
        return int(round(x0 + 30 + index * (x1 - x0 - 60) / max(len(labels) - 1, 1)))

    for e in range(int(lo), int(hi) + 1):
        y = y_of(10.0 ** e)
        cv2.line(img, (x0, y), (x1, y), (228, 228, 228), 1)
        put_text(img, f"{10.0 ** e:g}", (x0 - 46, y + 4), 0.38)
    y_thr = y_of(threshold)
    for x in range(x0, x1, 12):  # dashed threshold line
        cv2.line(img, (x, y_thr), (min(x + 6, x1), y_thr), (90, 90, 90), 1)
    put_text(img, f"success {threshold:g} {unit}", (x0 + 4, y_thr - 5), 0.38, (90, 90, 90))
    for i, label in enumerate(labels):
        deg_text, m_text = label.split(" / ")
        put_text(img, deg_text, (x_of(i) - 16, y1 + 16), 0.36)
        put_text(img, m_text, (x_of(i) - 16, y1 + 30), 0.36)
    offsets = np.linspace(-6.0, 6.0, len(datasets)) if len(datasets) > 1 else np.zeros(1)
    for d, dataset in enumerate(datasets):
        colour = _COLOURS[d % len(_COLOURS)]
        of_dataset = [lv for lv in levels if lv.dataset == dataset]
        medians = []
        for lv in of_dataset:
            i = labels.index(lv.label)
            x = x_of(i) + int(offsets[d])
            values = getattr(lv, attribute)
            if values.size:
                cv2.line(img, (x, y_of(values.min())), (x, y_of(values.max())), colour, 2, cv2.LINE_AA)
                medians.append((x, y_of(float(np.median(values)))))
            ok_runs = [r for r in lv.runs if r.ok]
            for r, value in zip(ok_runs, values):
                p = (x + 5, y_of(float(value)))
                if r.verdict == "failed":
                    cv2.drawMarker(img, p, colour, cv2.MARKER_TILTED_CROSS, 9, 1, cv2.LINE_AA)
                else:
                    cv2.circle(img, p, 3, colour, -1, cv2.LINE_AA)
        if len(medians) > 1:
            cv2.polylines(img, [np.array(medians, np.int32)], False, colour, 1, cv2.LINE_AA)
        for p in medians:
            cv2.circle(img, p, 4, colour, 1, cv2.LINE_AA)


def sweep_plot(levels: Sequence[SweepLevel], width: int = 1100, height: int = 470) -> np.ndarray:
    """``noise_sweep.png``: (height, width, 3) uint8 RGB, E_r (left) and E_t (right) per level.

    Per dataset (one colour): a vertical bar from the smallest to the largest error of the level,
    its median as a ring joined across levels, and every run as a dot, or a cross where the
    verdict was ``failed``. Log y axes; the dashed line is the success threshold.
    """
    import cv2

    levels = list(levels)
    img = np.full((height, width, 3), 255, np.uint8)
    datasets = list(dict.fromkeys(lv.dataset for lv in levels))
    thr_r = levels[0].success_rotation_deg if levels else 0.5
    thr_t = levels[0].success_translation_m if levels else 0.1
    mid = width // 2
    top, bottom = 60, height - 90
    _panel(img, (70, top, mid - 30, bottom), levels, datasets, "E_r_deg", thr_r, "final E_r [deg] (log)", "deg")
    _panel(img, (mid + 70, top, width - 30, bottom), levels, datasets, "E_t_m", thr_t, "final E_t [m] (log)", "m")
    put_text(img, "initial error; bar: min-max over the starts, ring: median, dot: a run, cross: verdict failed",
          (70, height - 40), 0.42)
    for d, dataset in enumerate(datasets):
        colour = _COLOURS[d % len(_COLOURS)]
        x = 70 + 260 * d
        cv2.rectangle(img, (x, height - 24), (x + 12, height - 14), colour, -1)
        put_text(img, dataset, (x + 18, height - 14), 0.42)
    put_text(img, "noise sweep", (70, 24), 0.6)
    return img
