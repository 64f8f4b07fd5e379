"""The reported covariance of calibrate() against the true error (slow: about 20 short runs, each
on its own draw of pixel and LiDAR range noise), and the check for directions it cannot show.

A reduced schedule keeps the runs short (the full-resolution level alone, 10 frames, one round
of 15 LM iterations, starts 0.5 deg / 5 cm from the truth; 25-50 s a run here, plus 10 s to
render each noise draw): the covariance
describes the estimate the schedule returns, so its honesty can be checked on any schedule that
converges. Half resolution alone is no longer such a schedule: with contour views dropped on the
sharp synthetic map it keeps too few photo-consistency views (sigma_z 5 cm, flagged poorly
constrained) for the question to mean much.
"""
import shutil
from dataclasses import replace

import numpy as np
import pytest

from lsq_calib.calibrate import CalibrationConfig, calibrate
from lsq_calib.config import ScheduleConfig
from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
from lsq_calib.findings import FindingKind
from lsq_calib.geometry import se3_inverse, se3_log
from lsq_calib.metrics import perturb_extrinsic, sample_initial_extrinsics

SHORT = CalibrationConfig(schedule=ScheduleConfig(pyramid_scales=(1.0,), max_rounds=1, image_iterations=15, max_frames=10))
N_RUNS = 20


#: Sensor noise of the Monte-Carlo draws (the "realistic" preset's): the default scene itself has none.
NOISE = dict(pixel_noise_sigma=2.0, lidar_range_noise_m=0.02)


@pytest.fixture(scope="module")
def default_runs(tmp_path_factory):
    """(errors (N, 6), sigmas (N, 6), findings per run) of N seeded starts, each on its own noise
    draw (pixel and LiDAR range noise, ``noise_seed``) of the default scene. The draws (45 MB
    each) are rendered into a temporary folder and removed after their run, not cached."""
    truth = load_synthetic().T_cam_lidar_gt
    errors, sigmas, findings = [], [], []
    for k, T0 in enumerate(sample_initial_extrinsics(truth, 0.5, 0.05, N_RUNS, seed=123)):
        draw = tmp_path_factory.mktemp(f"noise_draw_{k}")
        seq = load_synthetic(replace(PRESETS["default"], noise_seed=k + 1, **NOISE), cache_dir=draw)
        res = calibrate(seq, replace(SHORT, seed=k), T0)
        shutil.rmtree(draw)
        errors.append(se3_log(seq.T_cam_lidar_gt @ se3_inverse(res.T_cam_lidar)))
        sigmas.append(np.sqrt(np.diag(res.covariance)))
        findings.append(res.findings)
    return np.array(errors), np.array(sigmas), findings


@pytest.mark.slow
def test_true_error_lies_within_two_sigma_in_most_runs(default_runs):
    """Issue 5 asks: over seeded starts and noise draws, the true error within 2 sigma on each axis
    in at least 80 % of the runs, and sigma at most 5x the RMS error; asserted as asked. Measured
    (20 runs, 2026-12-15): within 2 sigma 1.0, 1.0, 1.0, 1.0, 0.95, 1.0 (tx ty tz rx ry rz);
    median sigma / RMS error 1.34, 2.13, 1.64, 0.99, 0.99, 4.15 (printed with -s). On one noise
    realisation for all runs (before noise draws: the default scene is noise-free) rz read 5.1:
    the error of a single draw is one sample of the spread the covariance describes.
    """
    errors, sigmas, _ = default_runs
    assert np.all(np.isfinite(sigmas))
    within = np.mean(np.abs(errors) <= 2.0 * sigmas, axis=0)
    ratio = np.median(sigmas, axis=0) / np.sqrt(np.mean(errors**2, axis=0))
    print(f"within 2 sigma (tx ty tz rx ry rz): {np.round(within, 2)}; median sigma / RMS error: {np.round(ratio, 2)}")
    assert np.all(within >= 0.8), f"fraction within 2 sigma per axis (tx ty tz rx ry rz): {within}"
    assert np.all((ratio >= 0.5) & (ratio <= 5.0)), f"median sigma / RMS error per axis: {ratio}"


@pytest.mark.slow
def test_street_scene_flags_no_direction(default_runs):
    _, _, findings = default_runs
    flagging = {FindingKind.UNOBSERVED_DIRECTION, FindingKind.POORLY_CONSTRAINED}
    assert not any(f.kind in flagging for run in findings for f in run), [f.message for run in findings for f in run]


@pytest.mark.slow
def test_straight_flat_scene_flags_a_poorly_constrained_direction():
    """The issue's check: on the straight, flat scene the result flags the poorly constrained
    direction. The covariance cannot: photo-consistency has a minimum about 19 cm along the
    direction of travel there (the views' blur disagreement, not geometry), with sigma_z 8 mm.
    The geometric check does: measured fractions 5e-6 (rho_x, with some rho_z) and 5e-4 (rho_z),
    the two translations parallel to the road, against 5e-3 on the street and about 1e-2 on KITTI."""
    seq = load_synthetic(PRESETS["degenerate_straight"])
    T0 = perturb_extrinsic(seq.T_cam_lidar_gt, 0.5, 0.05, np.random.default_rng(0))
    res = calibrate(seq, SHORT, T0)
    support = res.geometric_support
    assert support is not None and len(support.unobserved) >= 1
    unobserved = [f for f in res.findings if f.kind == FindingKind.UNOBSERVED_DIRECTION]
    assert len(unobserved) == len(support.unobserved) and "scene geometry" in unobserved[0].message
    flagged = support.directions[:, list(support.unobserved)]
    # translations within the road plane (camera x across, z along): no rotation, no height
    assert np.abs(flagged[[0, 2]]).max(axis=0).min() > 0.9
    assert np.abs(flagged[[1, 3, 4, 5]]).max() < 0.3
    # the error along the direction of travel lies within what the check reports without the slide
    error = se3_log(seq.T_cam_lidar_gt @ se3_inverse(res.T_cam_lidar))
    assert abs(error[2]) < 2.0 * np.abs(support.displacements[2, list(support.unobserved)]).max()
