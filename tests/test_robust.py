"""Robust losses against scipy.optimize.least_squares' own definitions."""
from __future__ import annotations

import importlib

import numpy as np
import pytest

from lsq_calib import robust
from lsq_calib.errors import ConfigError

# scipy's private module holding the loss definitions (the package re-exports a function of the same name).
scipy_lsq = importlib.import_module("scipy.optimize._lsq.least_squares")


@pytest.mark.parametrize("loss", robust.LOSSES)
def test_rho_matches_scipy(loss: str, rng: np.random.Generator) -> None:
    z = np.concatenate([[0.0, 1.0, 1e-12], rng.exponential(2.0, 200), rng.uniform(0, 1, 50)])
    ours = robust.rho(z, loss)
    if loss == "linear":
        expected = np.stack([z, np.ones_like(z), np.zeros_like(z)])
    else:
        expected = np.empty((3, z.size))
        scipy_lsq.IMPLEMENTED_LOSSES[loss](z, expected, cost_only=False)
    np.testing.assert_allclose(ours, expected, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("loss", robust.LOSSES)
@pytest.mark.parametrize("f_scale", [0.3, 1.0, 4.0])
def test_cost_matches_scipy_loss_function(loss: str, f_scale: float, rng: np.random.Generator) -> None:
    e = rng.standard_normal(300) * 3.0
    cost_fn = scipy_lsq.construct_loss_function(e.size, loss, f_scale)
    expected = 0.5 * float(e @ e) if cost_fn is None else cost_fn(e, cost_only=True)
    assert robust.robust_cost(e, loss, f_scale) == pytest.approx(expected, rel=1e-13)
    cost, w = robust.evaluate_loss(e, loss, f_scale)
    assert cost == pytest.approx(expected, rel=1e-13)
    np.testing.assert_allclose(w, robust.irls_weights(e, loss, f_scale))


@pytest.mark.parametrize("loss", robust.LOSSES)
def test_derivatives_by_finite_differences(loss: str, rng: np.random.Generator) -> None:
    z = rng.uniform(0.05, 6.0, 100)
    z = z[np.abs(z - 1.0) > 1e-3]  # huber's second derivative jumps at z = 1
    h = 1e-6
    r0, r1, r2 = robust.rho(z, loss)
    fd1 = (robust.rho(z + h, loss)[0] - robust.rho(z - h, loss)[0]) / (2 * h)
    fd2 = (robust.rho(z + h, loss)[1] - robust.rho(z - h, loss)[1]) / (2 * h)
    np.testing.assert_allclose(r1, fd1, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r2, fd2, rtol=1e-5, atol=1e-8)


def test_irls_weight_is_gradient_factor(rng: np.random.Generator) -> None:
    """d/de of 0.5 f^2 rho((e/f)^2) equals rho'(z) e, the IRLS weight times the residual."""
    e = rng.standard_normal(50) * 2
    for loss in robust.LOSSES:
        h = 1e-6
        grad = np.array(
            [
                (robust.robust_cost(e + h * np.eye(50)[i], loss, 0.7) - robust.robust_cost(e - h * np.eye(50)[i], loss, 0.7)) / (2 * h)
                for i in range(50)
            ]
        )
        np.testing.assert_allclose(grad, robust.irls_weights(e, loss, 0.7) * e, rtol=1e-6, atol=1e-9)


def test_huber_and_cauchy_downweight_outliers() -> None:
    e = np.array([0.1, 1.0, 10.0, 100.0])
    w_h = robust.irls_weights(e, "huber", 1.0)
    w_c = robust.irls_weights(e, "cauchy", 1.0)
    np.testing.assert_allclose(w_h, [1.0, 1.0, 0.1, 0.01])
    np.testing.assert_allclose(w_c, 1.0 / (1.0 + e**2))


def test_callable_loss_and_errors() -> None:
    def my_cauchy(z: np.ndarray) -> np.ndarray:
        return np.stack([np.log1p(z), 1 / (1 + z), -1 / (1 + z) ** 2])

    e = np.array([0.5, 3.0])
    assert robust.robust_cost(e, my_cauchy, 2.0) == pytest.approx(robust.robust_cost(e, "cauchy", 2.0))
    with pytest.raises(ConfigError, match="unknown robust loss"):
        robust.rho(np.ones(3), "tukey")
    with pytest.raises(ConfigError, match="f_scale"):
        robust.check_loss("huber", 0.0)
    with pytest.raises(ConfigError, match="shape"):
        robust.rho(np.ones(3), lambda z: z)


@pytest.mark.parametrize("loss", robust.LOSSES)
def test_curvature_weights_match_scipy_jacobian_scale(loss: str, rng: np.random.Generator) -> None:
    """rho' + 2 z rho'' is scipy's J_scale^2 (scale_for_robust_loss_function), before its EPS floor."""
    e = rng.standard_normal(200) * 4.0
    f_scale = 1.3
    cost_fn = scipy_lsq.construct_loss_function(e.size, loss, f_scale)
    if cost_fn is None:
        expected = np.ones_like(e)
    else:
        r = cost_fn(e)
        expected = np.clip(r[1] + 2 * r[2] * e**2, 0.0, None)
    np.testing.assert_allclose(robust.curvature_weights(e, loss, f_scale), expected, rtol=1e-12, atol=1e-15)
    if loss == "huber":
        z = (e / f_scale) ** 2
        np.testing.assert_allclose(robust.curvature_weights(e, loss, f_scale), np.where(z <= 1, 1.0, 0.0), atol=1e-12)
