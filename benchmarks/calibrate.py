"""Benchmark calibrate() on five drives: per-run E_r, E_t, status and time, and per dataset the
median, held against the targets of issue 16 (and of issue 5 before it) and, for the KITTI sample
and the synthetic default, the recorded time and accuracy before the speed-up of issue 18.

The datasets (``--dataset``, repeatable; default all five):

- ``synthetic``: the synthetic default street (exact ground truth);
- ``traffic``: the synthetic crawl in stop-and-go traffic, vehicles alongside and across;
- ``straight_fast``: the synthetic straight road at 1 m per frame;
- ``kitti``: the shared KITTI sample (30 real frames, LiDAR odometry poses);
- ``kitti360``: the shared KITTI-360 excerpt, frames 0-19 (another car, calibration and year;
  LiDAR odometry poses).

Each runs the evaluation harness (:func:`lsq_calib.eval.run_eval`) from ``--starts`` seeded starts
at exactly 2 deg / 0.2 m from the ground truth (stated to be that uncertain) plus the axis-aligned
start, with the default :class:`~lsq_calib.config.CalibrationConfig`. The real samples get their
poses from :mod:`lsq_calib.odometry`, cached in ``OUT/<dataset>/odometry/``.

Run (minutes per run; the whole benchmark takes a few hours on 2 cores)::

    .venv/bin/python benchmarks/calibrate.py                                  # all five, 5 + 1 starts
    .venv/bin/python benchmarks/calibrate.py --dataset kitti360 --starts 2    # one dataset, 2 + 1

Old against new in one run (``--against``): the machine's speed drifts by the hour, so a speed-up
is only measured against a baseline timed in the same run. Check the baseline out beside this
tree and pass it; each of ``--pairs`` starts (seeds ``--seed``, ``--seed`` + 1, ...; one 2 deg /
0.2 m start each) then runs with both trees, alternately (new, old, old, new, ...), each run in a
fresh process of ``python -m lsq_calib.eval``, after one untimed run of each tree (numba compiles
and caches its kernels in a tree's first run), and the medians and their ratio are printed::

    git worktree add --detach /tmp/base <commit>
    .venv/bin/python benchmarks/calibrate.py --dataset synthetic --against /tmp/base --pairs 3

The samples are found at ``$LSQ_CALIB_KITTI_SAMPLE`` / ``$LSQ_CALIB_KITTI360_SAMPLE`` or beside
the project in ``../shared/data``. The result folder (``--out``, default
``out/benchmark_calibrate``) is overwritten; each dataset's tables (``results.csv``,
``summary.md``, ``summary.csv``) are those of ``python -m lsq_calib.eval``; each dataset also gets its
median time per phase of ``calibrate()`` (proxy, data, geometry and image stages, covariance,
verdict), of the run's pictures (those of ``lsq-calib run``, written to ``OUT/<dataset>/pictures/``;
not part of a run's time) and the time of its opening and odometry.
"""
from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

#: the environment as the user gave it (importing lsq_calib sets OMP_WAIT_POLICY unless set):
#: the runs of ``--against`` get this one, so that either tree's own defaults apply
USER_ENVIRONMENT = dict(os.environ)

from lsq_calib.app import command_logging  # noqa: E402
from lsq_calib.config_file import merge_config_file  # noqa: E402
from lsq_calib.errors import LsqCalibError  # noqa: E402
from lsq_calib.eval import EvalConfig, RunRecord, fmt, run_eval  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT_KITTI = os.environ.get("LSQ_CALIB_KITTI_SAMPLE", str(SHARED / "kitti_raw_2011_09_26_0060"))
DEFAULT_KITTI360 = os.environ.get("LSQ_CALIB_KITTI360_SAMPLE", str(SHARED / "kitti360_excerpt"))

#: name -> (harness dataset spec, frames); the KITTI paths are filled in from the options
DATASETS = {
    "synthetic": ("synthetic:default", None),
    "traffic": ("synthetic:traffic", None),
    "straight_fast": ("synthetic:straight_fast", None),
    "kitti": ("kitti:{kitti}/sequences/00", None),
    "kitti360": ("kitti360:{kitti360}", "0:20"),
}

#: Issue 16: median E_r / E_t of a dataset whose runs are all `calibrated` (KITTI-360: its own);
#: the drives that must come out `calibrated`; no run beyond 0.5 deg / 0.1 m unless flagged; the
#: KITTI sample at least as accurate as before this issue (median 0.149 deg / 0.031 m).
MEDIAN_E_R_DEG, MEDIAN_E_T_M = 0.15, 0.03
KITTI360_MEDIAN_E_R_DEG, KITTI360_MEDIAN_E_T_M = 0.2, 0.06
MUST_CALIBRATE = ("traffic", "straight_fast", "kitti360", "synthetic", "kitti")
WRONG_E_R_DEG, WRONG_E_T_M = 0.5, 0.1
KITTI_BEFORE_E_R_DEG, KITTI_BEFORE_E_T_M = 0.149, 0.031
FLAGGED = ("failed", "poorly_constrained")

#: Issue 18: median seconds per run before the speed-up, with the code of 2026-12-17 (commit
#: d351536), the same starts (seed 0, 2 deg / 0.2 m, no axis-aligned) run alone on this 2-core
#: machine: dataset -> (median time s, median E_r deg, median E_t m, runs)
BASELINE = {
    "kitti": (121.3, 0.122, 0.031, 5),  # start #5 failed (walked off, 1.42 deg), the others 0.120-0.124 deg
    "synthetic": (109.1, 0.047, 0.014, 3),
}
SPEED_TARGET_S = {"kitti": 90.0}


def verdict(ok: bool) -> str:
    return "met" if ok else "NOT met"


def print_runs(records: list[RunRecord]) -> None:
    """One line per run: errors, sigmas, time, memory."""
    print(f"{'dataset':<22} {'start':<20} {'E_r deg':>8} {'E_t m':>7} {'sigma t (x,y,z) mm':>20} "
          f"{'sigma r (x,y,z) deg':>21} {'time s':>7} {'RSS GiB':>7}  converged  status")
    for r in records:
        if not r.ok:
            print(f"{r.dataset:<22} {r.start:<20} FAILED after {r.wall_time_s:.1f} s: {r.error}")
            continue
        sig_t = ",".join(fmt(1e3 * s, 1) for s in r.std_translation_m)
        sig_r = ",".join(fmt(s, 3) for s in r.std_rotation_deg)
        print(f"{r.dataset:<22} {r.start:<20} {r.E_r_deg:8.3f} {r.E_t_m:7.3f} {sig_t:>20} {sig_r:>21} "
              f"{r.wall_time_s:7.1f} {r.peak_rss_mib / 1024:7.2f}  {'yes' if r.converged else 'no':<9}  {r.verdict}"
              + (f" ({r.verdict_reasons[0][:90]})" if r.verdict_reasons and r.verdict != "calibrated" else ""))
    print("(RSS: peak resident memory of the whole process so far, getrusage)")


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def print_phases(name: str, records: list[RunRecord], outside_runs_s: float) -> None:
    """Median seconds per phase of ``calibrate()`` over the runs of one dataset, of their pictures
    (written after each run, not in its time), and the time the dataset took outside its runs
    (opening it and the LiDAR odometry, once per dataset)."""
    phases = [dict(r.phase_s) for r in records if r.ok and r.phase_s]
    names = list(dict.fromkeys(k for p in phases for k in p if k != "pictures"))
    medians = ", ".join(f"{k} {fmt(_median([p[k] for p in phases if k in p]), 1)}" for k in names)
    pictures = [p["pictures"] for p in phases if "pictures" in p]
    print(f"  time per phase (median s): {medians or 'none'}; pictures (after each run) "
          f"{fmt(_median(pictures), 1) if pictures else 'none'}; dataset and odometry (once): {outside_runs_s:.1f} s")


def print_baseline(name: str, records: list[RunRecord]) -> list[bool]:
    """The median time and errors against the recorded :data:`BASELINE` (issue 18); returns the
    speed target's outcome where the dataset has one."""
    ok = [r for r in records if r.ok]
    if name not in BASELINE or not ok:
        return []
    t0, e_r0, e_t0, n0 = BASELINE[name]
    t, e_r, e_t = (_median([r.wall_time_s for r in ok]), _median([r.E_r_deg for r in ok]),
                   _median([r.E_t_m for r in ok]))
    print(f"  against the recorded baseline ({n0} runs of commit d351536): median time {fmt(t, 1)} s vs "
          f"{fmt(t0, 1)} s (x{fmt(t / t0, 2)}), E_r {fmt(e_r)} vs {fmt(e_r0)} deg, E_t {fmt(e_t)} vs {fmt(e_t0)} m")
    outcomes = []
    if name in SPEED_TARGET_S:
        met = t <= SPEED_TARGET_S[name]
        outcomes.append(met)
        print(f"  target: median time <= {SPEED_TARGET_S[name]:g} s per run (run alone): {verdict(met)}")
    met = e_r <= 1.1 * e_r0 and e_t <= 1.1 * e_t0
    outcomes.append(met)
    print(f"  target: median E_r and E_t within 10 % of the baseline's or better: {verdict(met)}")
    return outcomes


def print_medians_and_targets(name: str, records: list[RunRecord]) -> list[bool]:
    """Medians over the runs of one dataset and the issue 16 targets; returns the targets' outcomes."""
    ok = [r for r in records if r.ok]
    e_r, e_t = _median([r.E_r_deg for r in ok]), _median([r.E_t_m for r in ok])
    statuses = [r.verdict if r.ok else "error" for r in records]
    counts = ", ".join(f"{statuses.count(s)} {s}" for s in dict.fromkeys(statuses))
    print(f"\n{name}: {len(records)} runs ({counts}); median E_r {fmt(e_r)} deg, median E_t {fmt(e_t)} m, "
          f"median time {fmt(_median([r.wall_time_s for r in ok]), 1)} s, "
          f"peak RSS {fmt(max((r.peak_rss_mib for r in records), default=0.0) / 1024, 2)} GiB")
    outcomes = []
    all_calibrated = bool(records) and all(s == "calibrated" for s in statuses)
    if name in MUST_CALIBRATE:
        outcomes.append(all_calibrated)
        print(f"  target: every run calibrated: {verdict(all_calibrated)}")
    max_r, max_t = ((KITTI360_MEDIAN_E_R_DEG, KITTI360_MEDIAN_E_T_M) if name == "kitti360"
                    else (MEDIAN_E_R_DEG, MEDIAN_E_T_M))
    if all_calibrated:
        met = e_r <= max_r and e_t <= max_t
        outcomes.append(met)
        print(f"  target: median E_r <= {max_r} deg and E_t <= {max_t} m: {verdict(met)} "
              f"(median {e_r:.4f} deg, {e_t:.5f} m)")
    if name == "kitti":
        met = e_r <= KITTI_BEFORE_E_R_DEG and e_t <= KITTI_BEFORE_E_T_M
        outcomes.append(met)
        print(f"  target: at least as accurate as before ({KITTI_BEFORE_E_R_DEG} deg / {KITTI_BEFORE_E_T_M} m): "
              f"{verdict(met)}")
    wrong = [r for r in ok if (r.E_r_deg > WRONG_E_R_DEG or r.E_t_m > WRONG_E_T_M) and r.verdict not in FLAGGED]
    outcomes.append(not wrong)
    print(f"  target: no run beyond {WRONG_E_R_DEG} deg / {WRONG_E_T_M} m unless failed or poorly constrained: "
          f"{verdict(not wrong)}" + "".join(f"; {r.start}: {r.E_r_deg:.3f} deg / {r.E_t_m:.3f} m {r.verdict}"
                                            for r in wrong))
    return outcomes


def _eval_one_start(src: Path, spec: str, frames: str | None, seed: int, config: Path | None,
                    out: Path) -> dict[str, str]:
    """One 2 deg / 0.2 m start (seed ``seed``) with the code of the source tree ``src``, in a fresh
    process of ``python -m lsq_calib.eval``; returns its row of ``results.csv``."""
    cmd = [sys.executable, "-m", "lsq_calib.eval", "--dataset", spec, "--starts", "1", "--seed", str(seed),
           "--perturb", "2,0.2", "--no-axis-aligned", "--out", str(out.resolve()), "--force"]
    if frames:
        cmd += ["--frames", frames]
    if config is not None:
        cmd += ["--config", str(config.resolve())]
    env = dict(USER_ENVIRONMENT, PYTHONPATH=str(src.resolve()))
    done = subprocess.run(cmd, cwd=src, env=env, capture_output=True, text=True)
    rows = list(csv.DictReader((out / "results.csv").open())) if (out / "results.csv").is_file() else []
    if done.returncode not in (0, 6) or not rows:  # 6: a run whose verdict is `failed` still has its row
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        raise LsqCalibError(f"{src}: lsq_calib.eval exited {done.returncode}: {tail[0]}")
    return rows[0]


def run_against(args: argparse.Namespace) -> int:
    """Alternate runs of this tree and the baseline tree ``args.against`` on the same starts; print
    per pair and the medians, with the ratio new / old measured in this run."""
    here = Path(__file__).resolve().parents[1]
    trees = {"new": here, "old": args.against}
    if not (args.against / "lsq_calib" / "__init__.py").is_file():
        print(f"benchmark: {args.against}: not a source tree of lsq_calib (no lsq_calib/__init__.py)", file=sys.stderr)
        return 2
    print(f"load average at start (2-core machine): {os.getloadavg()}")
    print(f"new: {here}; old: {args.against}; {args.pairs} pair(s) of runs per dataset, alternating")
    for name in args.dataset or ["synthetic"]:
        spec, frames = DATASETS[name]
        spec = spec.format(kitti=args.kitti, kitti360=args.kitti360)
        rows: dict[str, list[dict[str, str]]] = {"new": [], "old": []}
        if not args.no_warm_up:
            for label in ("new", "old"):
                row = _eval_one_start(trees[label], spec, frames, args.seed, args.config, args.out / name / label)
                print(f"{name} warm-up {label} (untimed): {float(row['wall_time_s']):.1f} s", flush=True)
        for i in range(args.pairs):
            for label in (("new", "old") if i % 2 == 0 else ("old", "new")):
                row = _eval_one_start(trees[label], spec, frames, args.seed + i, args.config,
                                      args.out / name / label)
                rows[label].append(row)
                print(f"{name} seed {args.seed + i} {label}: {float(row['wall_time_s']):.1f} s, "
                      f"E_r {float(row['E_r_deg']):.3f} deg, E_t {float(row['E_t_m']):.3f} m, {row['verdict']}",
                      flush=True)
        med = {k: {c: _median([float(r[c]) for r in v]) for c in ("wall_time_s", "E_r_deg", "E_t_m")}
               for k, v in rows.items()}
        pair_ratios = [float(n["wall_time_s"]) / float(o["wall_time_s"]) for n, o in zip(rows["new"], rows["old"])]
        print(f"\n{name}: median time new {med['new']['wall_time_s']:.1f} s, old {med['old']['wall_time_s']:.1f} s: "
              f"x{med['new']['wall_time_s'] / med['old']['wall_time_s']:.2f} (median of the pairs' ratios "
              f"x{_median(pair_ratios):.2f}); median E_r {med['new']['E_r_deg']:.3f} vs {med['old']['E_r_deg']:.3f} deg, "
              f"E_t {med['new']['E_t_m']:.4f} vs {med['old']['E_t_m']:.4f} m")
        for phase in [c for c in rows["new"][0] if c.startswith("time_") and c in rows["old"][0]]:
            new_s = _median([float(r[phase]) for r in rows["new"] if r[phase]])
            old_s = _median([float(r[phase]) for r in rows["old"] if r[phase]])
            print(f"  {phase[5:]:<24} new {new_s:7.1f} s  old {old_s:7.1f} s")
    print(f"load average at end: {os.getloadavg()}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", action="append", choices=list(DATASETS), default=None,
                    help="dataset to run, repeatable (default: all five)")
    ap.add_argument("--starts", type=int, default=5, help="seeded 2 deg / 0.2 m starts per dataset (default 5)")
    ap.add_argument("--no-axis-aligned", action="store_true", help="leave out the axis-aligned start")
    ap.add_argument("--kitti", default=DEFAULT_KITTI, help="the KITTI sample folder (holds sequences/00)")
    ap.add_argument("--kitti360", default=DEFAULT_KITTI360, help="the KITTI-360 excerpt folder")
    ap.add_argument("--config", type=Path, default=None,
                    help="--config file of the harness (calibration, odometry, synthetic sections)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    ap.add_argument("--out", type=Path, default=Path("out/benchmark_calibrate"), help="result folder (overwritten)")
    ap.add_argument("-v", "--verbose", action="store_true", help="show the calibration log")
    ap.add_argument("--against", type=Path, default=None,
                    help="source tree of a baseline commit: time it against this tree, alternately, on the same "
                         "starts (see above; default dataset: synthetic)")
    ap.add_argument("--pairs", type=int, default=3, help="with --against: starts run by both trees (default 3)")
    ap.add_argument("--no-warm-up", action="store_true",
                    help="with --against: no untimed first run per tree (its numba cache is already warm)")
    args = ap.parse_args(argv)
    with command_logging(1 if args.verbose else 0):
        if args.against is not None:
            try:
                return run_against(args)
            except LsqCalibError as exc:
                print(f"benchmark: error: {exc}", file=sys.stderr)
                return 1
        return run_benchmark(args)


def run_benchmark(args: argparse.Namespace) -> int:
    """The benchmark of parsed arguments; returns the exit code (0 when every run returned a result)."""
    names = args.dataset or list(DATASETS)
    print(f"load average at start (2-core machine): {os.getloadavg()}")
    print(f"datasets: {', '.join(names)}; {args.starts} start(s) at 2 deg / 0.2 m"
          + ("" if args.no_axis_aligned else " + axis-aligned") + f"; results in {args.out}")
    records: dict[str, list[RunRecord]] = {}
    outside: dict[str, float] = {}
    for name in names:
        spec, frames = DATASETS[name]
        spec = spec.format(kitti=args.kitti, kitti360=args.kitti360)
        config = EvalConfig(datasets=(spec,), frames=frames, n_starts=args.starts, perturbations=((2.0, 0.2),),
                            axis_aligned=not args.no_axis_aligned, seed=args.seed, ablations=("full",),
                            out=args.out / name, force=True, pictures=True)
        try:
            if args.config is not None:
                config = replace(merge_config_file(config, args.config), out=args.out / name, force=True)
            t0 = time.perf_counter()
            records[name] = run_eval(config, progress=lambda text: print(text, flush=True))
            outside[name] = time.perf_counter() - t0 - sum(r.wall_time_s + dict(r.phase_s).get("pictures", 0.0)
                                                           for r in records[name])
        except LsqCalibError as exc:
            print(f"benchmark: {name}: error: {exc}", file=sys.stderr)
            records[name] = []
    print()
    print_runs([r for runs in records.values() for r in runs])
    outcomes = []
    for name, runs in records.items():
        outcomes += print_medians_and_targets(name, runs)
        outcomes += print_baseline(name, runs)
        print_phases(name, runs, outside.get(name, float("nan")))
    print(f"\ntargets met: {sum(outcomes)} of {len(outcomes)}; load average at end: {os.getloadavg()}")
    return 0 if all(runs and all(r.ok for r in runs) for runs in records.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
