"""Group properties, round trips and finite-difference Jacobians of lsq_calib.geometry."""
from __future__ import annotations

import numpy as np
import pytest

from lsq_calib import geometry as g


def random_xi(rng, n, rot_scale=1.0, trans_scale=2.0):
    phi = rng.normal(size=(n, 3))
    phi *= (rng.uniform(0, np.pi * rot_scale, size=n) / np.linalg.norm(phi, axis=1))[:, None]
    return np.hstack([rng.normal(scale=trans_scale, size=(n, 3)), phi])


def test_skew_is_cross_product(rng):
    a, b = rng.normal(size=(2, 3))
    np.testing.assert_allclose(g.skew(a) @ b, np.cross(a, b), atol=1e-14)


def test_so3_exp_is_rotation_and_log_round_trips(rng):
    phi = random_xi(rng, 200)[:, 3:] * 0.999
    R = g.so3_exp(phi)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(g.so3_log(R), phi, atol=1e-9)


@pytest.mark.parametrize("theta", [0.0, 1e-10, 1e-6, 1e-3, np.pi - 1e-6, np.pi - 1e-3])
def test_so3_round_trip_near_identity_and_pi(rng, theta):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    phi = theta * axis
    R = g.so3_exp(phi)
    np.testing.assert_allclose(g.so3_exp(g.so3_log(R)), R, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(g.so3_log(R)), theta, atol=1e-9)


def test_so3_log_at_exactly_pi():
    R = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x
    phi = g.so3_log(R)
    assert np.isclose(np.linalg.norm(phi), np.pi)
    np.testing.assert_allclose(g.so3_exp(phi), R, atol=1e-12)


def test_se3_exp_log_round_trip_and_inverse(rng):
    xi = random_xi(rng, 100) * np.r_[np.ones(3), 0.999 * np.ones(3)]
    T = g.se3_exp(xi)
    np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-8)
    np.testing.assert_allclose(g.se3_inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(g.se3_inverse(T), np.linalg.inv(T), atol=1e-10)


def test_group_axioms(rng):
    A, B, C = g.se3_exp(random_xi(rng, 3))
    np.testing.assert_allclose(g.se3_compose(g.se3_compose(A, B), C), g.se3_compose(A, g.se3_compose(B, C)), atol=1e-12)
    np.testing.assert_allclose(g.se3_inverse(A @ B), g.se3_inverse(B) @ g.se3_inverse(A), atol=1e-12)
    assert g.is_rigid(A @ B)


def test_adjoint_identity(rng):
    T = g.se3_exp(random_xi(rng, 1)[0])
    xi = random_xi(rng, 1)[0] * 0.3
    np.testing.assert_allclose(T @ g.se3_exp(xi) @ g.se3_inverse(T), g.se3_exp(g.se3_adjoint(T) @ xi), atol=1e-10)


def _num_jac(f, x, eps=1e-6):
    cols = []
    for k in range(len(x)):
        d = np.zeros_like(x)
        d[k] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("angle", [1e-7, 0.3, 2.0, 3.1])
def test_so3_left_jacobian_finite_differences(rng, angle):
    phi = rng.normal(size=3)
    phi *= angle / np.linalg.norm(phi)
    R = g.so3_exp(phi)
    # exp(phi + d) = exp(J_l d) exp(phi)  =>  d/dd log(exp(phi+d) R^T) = J_l
    num = _num_jac(lambda p: g.so3_log(g.so3_exp(p) @ R.T), phi)
    np.testing.assert_allclose(num, g.so3_left_jacobian(phi), atol=1e-6)
    np.testing.assert_allclose(g.so3_left_jacobian_inv(phi) @ g.so3_left_jacobian(phi), np.eye(3), atol=1e-9)


@pytest.mark.parametrize("angle", [1e-7, 1e-3, 0.5, 2.5])
def test_se3_left_jacobian_finite_differences(rng, angle):
    phi = rng.normal(size=3)
    phi *= angle / np.linalg.norm(phi)
    xi = np.r_[rng.normal(size=3), phi]
    T = g.se3_exp(xi)
    num = _num_jac(lambda x: g.se3_log(g.se3_exp(x) @ g.se3_inverse(T)), xi)
    np.testing.assert_allclose(num, g.se3_left_jacobian(xi), atol=1e-6)


def test_transform_points_jacobian_left_perturbation(rng):
    T = g.se3_exp(random_xi(rng, 1)[0])
    p = rng.normal(size=(5, 3)) * 4
    p_a, J = g.transform_points(T, p, with_jacobian=True)
    np.testing.assert_allclose(p_a, (T @ np.c_[p, np.ones(5)].T).T[:, :3], atol=1e-12)
    num = _num_jac(lambda xi: g.transform_points(g.se3_exp(xi) @ T, p), np.zeros(6))
    np.testing.assert_allclose(num, J, atol=1e-6)


def test_rotation_angle_and_is_rigid(rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    assert np.isclose(g.rotation_angle_deg(g.so3_exp(np.radians(37.0) * axis)), 37.0)
    T = np.eye(4)
    T[0, 0] = 2
    assert not g.is_rigid(T)
    assert not g.is_rigid(np.full((4, 4), np.nan))
