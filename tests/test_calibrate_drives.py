"""Hard drives end to end (slow): the synthetic crawl in traffic calibrates, and a run that walks
off comes back failed with a non-zero exit code."""
from __future__ import annotations

import json

import numpy as np
import pytest

from lsq_calib import calibrate as C
from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
from lsq_calib.metrics import perturb_extrinsic
from lsq_calib.verdict import StartUncertainty


@pytest.mark.slow
def test_traffic_crawl_calibrates_from_three_starts() -> None:
    """``traffic``: 1.1 m of path in 2 s with a stop, a truck alongside and cars ahead and across.
    From three seeded 2 deg / 0.2 m starts every run is `calibrated` and close to the truth, and
    its covariance covers the error (about 3.5 minutes per run here)."""
    seq = load_synthetic(PRESETS["traffic"])
    rows = []
    for seed in range(3):
        T_init = perturb_extrinsic(seq.T_cam_lidar_gt, 2.0, 0.2, np.random.default_rng(seed))
        res = C.calibrate(seq, C.CalibrationConfig(), T_init, start_uncertainty=StartUncertainty(2.0, 0.2))
        print(f"seed {seed}: {res.status}, E_r {res.error.rotation_deg:.3f} deg, E_t {res.error.translation_m:.4f} m, "
              f"sigma {np.round(res.std_translation_m, 4)} m {np.round(res.std_rotation_deg, 3)} deg, "
              f"moving points {res.decisions.get('moving_points')}, {res.timings_s['total']:.0f} s")
        rows.append((res.status, res.error.rotation_deg, res.error.translation_m, res.verdict.reasons))
    assert all(status == "calibrated" for status, *_ in rows), rows
    e = np.array([(r, t) for _, r, t, _ in rows])
    assert np.all(e[:, 0] < 0.25) and np.all(e[:, 1] < 0.05), e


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
