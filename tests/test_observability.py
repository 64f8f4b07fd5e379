"""The geometric-support check on known information matrices (the physics is tested with the
photo-consistency block in test_photo_consistency.py and on the degenerate scene in the slow
covariance tests)."""
import numpy as np
import pytest

from lsq_calib.errors import DegenerateError
from lsq_calib.observability import NO_FRACTION, geometric_support


def _spd(rng, scales):
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    return (Q * scales) @ Q.T


def test_all_geometric_information_flags_nothing_and_keeps_the_covariance():
    rng = np.random.default_rng(0)
    H = _spd(rng, np.logspace(4, 9, 6))
    support = geometric_support(H, H, np.linalg.inv(H))
    np.testing.assert_allclose(support.fractions, 1.0, atol=1e-9)
    assert support.unobserved == () and support.warnings == []
    # without any slide-explained information, the displacements are the covariance's own sigmas
    scale = np.r_[np.ones(3), np.full(3, 180 / np.pi)] / np.array([0.05] * 3 + [0.5] * 3)
    C = np.linalg.inv(H) * np.outer(scale, scale)
    for j in range(6):
        v = support.directions[:, j]
        assert np.linalg.norm(v) == pytest.approx(1.0)
        sigma = np.sqrt(v @ C @ v)
        np.testing.assert_allclose(support.displacements[:, j], v * sigma * np.array([0.05] * 3 + [0.5] * 3))


@pytest.mark.parametrize("fraction", [1e-5, 0.0])
def test_a_direction_with_little_geometric_information_is_found_and_reported(fraction):
    rng = np.random.default_rng(1)
    H = _spd(rng, np.logspace(5, 8, 6))
    d = np.array([0.03, 0.0, 0.04, 0.0, 0.0, 0.0])  # a translation in the x-z plane, metres
    a = H @ d / np.sqrt(d @ H @ d)  # removes all but `fraction` of the information along d
    H_geo = H - (1.0 - fraction) * np.outer(a, a)
    support = geometric_support(H, H_geo, np.linalg.inv(H))
    assert support.unobserved == (0,)
    assert support.fractions[0] == pytest.approx(fraction, abs=1e-9) and support.fractions[1] > 0.5
    v = support.directions[:, 0] * np.sign(support.directions[2, 0])
    expected = d / np.array([0.05] * 3 + [0.5] * 3)
    np.testing.assert_allclose(v, expected / np.linalg.norm(expected), atol=1e-6)
    (line,) = support.warnings
    assert "rho_z" in line and "rho_x" in line and "scene geometry" in line
    assert ("unbounded" in line) == (fraction <= NO_FRACTION)


def test_no_image_information_on_a_direction_is_refused():
    H = np.diag([1e6, 1e6, 0.0, 1e8, 1e8, 1e8])
    with pytest.raises(DegenerateError, match="no information"):
        geometric_support(H, H, np.eye(6))
