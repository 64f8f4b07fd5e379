"""--init parsing: modes, exact perturbations, transform files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.datasets.base import Sequence
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.geometry import se3_exp
from lsq_calib.initial import read_transform_file, resolve_initial_extrinsic
from lsq_calib.metrics import axis_aligned_extrinsic, calibration_error


def make_sequence(gt=None, init=None) -> Sequence:
    cam = Camera(100.0, 100.0, 50.0, 40.0, 100, 80)
    return Sequence("toy", cam, (Path("a.png"),), (Path("a.bin"),), np.zeros(1), T_cam_lidar_gt=gt, T_cam_lidar_init=init)


def test_auto_prefers_dataset_guess_then_axis_aligned(rng) -> None:
    T = se3_exp(rng.normal(size=6))
    assert np.array_equal(resolve_initial_extrinsic("auto", make_sequence(init=T), 0)[0], T)
    T0, source = resolve_initial_extrinsic("auto", make_sequence(), 0)
    assert np.array_equal(T0, axis_aligned_extrinsic()) and "axis-aligned" in source


def test_perturb_is_exact_and_seeded(rng) -> None:
    gt = se3_exp(rng.normal(size=6))
    T0, source = resolve_initial_extrinsic("perturb:1.5,0.1", make_sequence(gt=gt), 4)
    err = calibration_error(T0, gt)
    assert err.rotation_deg == pytest.approx(1.5, abs=1e-6) and err.translation_m == pytest.approx(0.1)
    assert np.array_equal(T0, resolve_initial_extrinsic("perturb:1.5,0.1", make_sequence(gt=gt), 4)[0])
    assert "seed 4" in source
    with pytest.raises(ConfigError, match="needs a ground-truth"):
        resolve_initial_extrinsic("perturb:1,0.1", make_sequence(), 0)


def test_transform_files(tmp_path: Path, rng) -> None:
    T = se3_exp(rng.normal(size=6))
    (tmp_path / "t.json").write_text(json.dumps({"T_cam_lidar": T.tolist()}))
    (tmp_path / "t.txt").write_text(" ".join(f"{x!r}" for x in T[:3].ravel().tolist()))
    np.testing.assert_allclose(read_transform_file(tmp_path / "t.json"), T)
    np.testing.assert_allclose(read_transform_file(tmp_path / "t.txt"), T)
    np.testing.assert_allclose(resolve_initial_extrinsic(str(tmp_path / "t.json"), make_sequence(), 0)[0], T)
    (tmp_path / "bad.txt").write_text("1 2 3")
    with pytest.raises(InputError, match=r"bad\.txt: extrinsic must be 16"):
        read_transform_file(tmp_path / "bad.txt")
    (tmp_path / "scaled.txt").write_text(" ".join(f"{x!r}" for x in (2 * np.eye(4)).ravel().tolist()))
    with pytest.raises(InputError, match="not a rigid transform"):
        read_transform_file(tmp_path / "scaled.txt")
