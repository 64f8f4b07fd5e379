"""Hard drives end to end (slow): the synthetic crawl in traffic calibrates and is never
`calibrated` while wrong, and a run that walks off comes back `failed` with a non-zero exit code."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lsq_calib import calibrate as C
from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
from lsq_calib.metrics import perturb_extrinsic
from lsq_calib.verdict import StartUncertainty


@pytest.fixture(scope="module")
def traffic_runs() -> list[tuple[str, float, float, tuple[str, ...]]]:
    """``traffic`` (1.1 m of path in 2 s with a stop, a truck alongside, cars ahead and across)
    from three seeded 2 deg / 0.2 m starts, default settings: (status, E_r deg, E_t m, reasons)
    per run (about 2 minutes each here)."""
    seq = load_synthetic(PRESETS["traffic"])
    rows = []
    for seed in range(3):
        T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 2.0, 0.2, np.random.default_rng(seed))
        res = C.calibrate(seq, C.CalibrationConfig(), T_init, start_uncertainty=StartUncertainty(2.0, 0.2))
        print(f"seed {seed}: {res.status}, E_r {res.error.rotation_deg:.3f} deg, E_t {res.error.translation_m:.4f} m, "
              f"sigma {np.round(res.std_translation_m, 4)} m {np.round(res.std_rotation_deg, 3)} deg, "
              f"{res.timings_s['total']:.0f} s; {res.verdict.reasons[:1]}")
        rows.append((res.status, res.error.rotation_deg, res.error.translation_m, res.verdict.reasons))
    return rows


@pytest.mark.slow
def test_traffic_crawl_is_never_calibrated_while_wrong(traffic_runs) -> None:
    """Whatever the crawl gives, a run beyond 0.5 deg / 0.1 m must come back `failed` or
    `poorly_constrained`, with its reasons."""
    for status, e_r, e_t, reasons in traffic_runs:
        if e_r > 0.5 or e_t > 0.1:
            assert status in ("failed", "poorly_constrained") and reasons, (status, e_r, e_t)


@pytest.mark.slow
def test_traffic_crawl_calibrates_from_three_starts(traffic_runs) -> None:
    """Issue 16's target: every run `calibrated` within 0.15 deg / 3 cm. Measured (2026-12-18,
    with the grid start): 0.062-0.065 deg / 2.33-2.37 cm, sigmas 0.8-1.3 cm (0.069-0.073 deg /
    2.36-2.39 cm without it); with the edge loss threshold at 0.4 px instead of 1.5 px the
    answers read sigmas of 0.10-0.23 m (poorly constrained)."""
    assert all(status == "calibrated" and e_r <= 0.15 and e_t <= 0.03 for status, e_r, e_t, _ in traffic_runs)


@pytest.mark.slow
def test_a_run_that_walks_off_is_failed_with_exit_code_6(tmp_path) -> None:
    """The synthetic street from 8 deg / 0.8 m while the user states 2 deg / 0.2 m: reaching the
    truth means walking 6 deg beyond what the start allows, so the run must come back `failed`
    (exit code 6), never `calibrated`, with its files written."""
    from lsq_calib.cli import main

    out = tmp_path / "walked"
    code = main(["--frames", "0:10", "--init", "perturb:8,0.8", "--seed", "1", "--init-uncertainty", "2,0.2",
                 "--out", str(out)])
    result = json.loads((out / "result.json").read_text())
    print(result["status"], result["verdict"]["reasons"][:2])
    assert code == 6 and result["status"] == "failed"
    assert any("beyond its stated uncertainty" in reason for reason in result["verdict"]["reasons"])
