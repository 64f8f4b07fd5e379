"""Shared fixtures: the real KITTI sample (from LSQ_CALIB_KITTI_SAMPLE) and seeded RNGs; the
run's time per test file, printed at the end."""
from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

KITTI_SAMPLE_ENV = "LSQ_CALIB_KITTI_SAMPLE"
KITTI360_SAMPLE_ENV = "LSQ_CALIB_KITTI360_SAMPLE"

#: test file -> seconds spent in its tests (setup, call and teardown)
_FILE_SECONDS: defaultdict[str, float] = defaultdict(float)


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    _FILE_SECONDS[report.nodeid.split("::")[0]] += report.duration


def pytest_terminal_summary(terminalreporter) -> None:
    """Time per test file, slowest first (where the suite's time goes, and what CI pays for)."""
    if not _FILE_SECONDS:
        return
    terminalreporter.write_sep("-", "time per test file")
    for name, seconds in sorted(_FILE_SECONDS.items(), key=lambda item: -item[1]):
        terminalreporter.write_line(f"{seconds:8.1f} s  {name}")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def _shared_sample(env: str, what: str, folder: str, marker: str) -> Path:
    """The folder ``$env`` names when it holds ``marker``; skips, saying why, otherwise."""
    root = os.environ.get(env)
    if not root:
        pytest.skip(f"{what} not configured: set {env} to the {folder} folder")
    path = Path(root)
    if not (path / marker).exists():
        pytest.skip(f"{env}={root} does not hold {marker}")
    return path


@pytest.fixture(scope="session")
def kitti_sample() -> Path:
    """Root of the shared real KITTI sample (holds ``sequences/00``); skips when absent."""
    return _shared_sample(KITTI_SAMPLE_ENV, "real KITTI sample", "kitti_raw_2011_09_26_0060", "sequences/00/calib.txt")


@pytest.fixture(scope="session")
def kitti360_sample() -> Path:
    """The shared KITTI-360 excerpt (holds ``calibration/``, ``data_2d_raw/``, ``data_3d_raw/``); skips when absent."""
    return _shared_sample(KITTI360_SAMPLE_ENV, "real KITTI-360 excerpt", "kitti360_excerpt", "calibration")


#: The tiny synthetic scene's config file (3 frames at quarter resolution; seconds per run).
TINY_CONFIG = Path(__file__).resolve().parents[1] / "data" / "tiny_synthetic.yaml"


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory: pytest.TempPathFactory):
    """``(sequence, sections)``: the tiny synthetic scene (built in a temporary cache) and the
    sections of its config file."""
    from lsq_calib.config_file import apply_overrides, read_config_file
    from lsq_calib.datasets.synthetic import PRESETS, load_synthetic

    sections = read_config_file(TINY_CONFIG)
    synthetic = apply_overrides(PRESETS["default"], sections["synthetic"], "synthetic")
    return load_synthetic(synthetic, cache_dir=tmp_path_factory.mktemp("tiny_cache")), sections


#: The calibration settings of data/tiny_synthetic.yaml, in code (tests of calibrate() that do not
#: test the config loader); tests/test_config_file.py checks that the file gives the same.
def tiny_calibration_config():
    from lsq_calib.config import CalibrationConfig, ImageConfig, MapConfig, ScheduleConfig

    return CalibrationConfig(
        schedule=ScheduleConfig(pyramid_scales=(1.0,), max_rounds=1, geometry_iterations=1, image_iterations=5,
                                max_frames=3),
        image=ImageConfig(min_views=2),
        map=MapConfig(voxel_size_m=0.3),
    )
