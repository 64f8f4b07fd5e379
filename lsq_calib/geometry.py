"""Rigid-body geometry on SO(3) and SE(3): small pure functions.

Conventions (used everywhere in ``lsq_calib``)
----------------------------------------------
* ``T_a_b`` is a 4x4 homogeneous matrix that maps points in frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``. Composition chains frames: ``T_a_c = T_a_b @ T_b_c``.
  The calibration unknown is ``T_cam_lidar``.
* Tangent vectors are ``xi = [rho, phi]`` (6,), translation first: ``rho`` in metres,
  ``phi`` an axis-angle rotation in radians.
* Perturbations are applied on the **left**: ``T <- exp(xi) @ T``. Every Jacobian with respect
  to a pose in this package is with respect to such a left perturbation, and covariances of a
  pose are expressed in the same order and in the frame of the pose's left (output) side.
* Pixels are ``(u, v)`` with the origin at the centre of the top-left pixel (OpenCV); depth is
  in metres along the camera z axis, inverse depth in 1/m.
* Camera pose of frame ``t``: ``T_cam_world[t] = T_cam_lidar @ inv(T_world_lidar[t])``.

Functions accept a single element or a batch with leading dimensions where noted.
"""
from __future__ import annotations

from typing import Literal, overload

import numpy as np
from scipy.spatial.transform import Rotation

_EPS = 1e-8


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]x`` so that ``skew(a) @ b == cross(a, b)``; (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def _rodrigues_coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``a = sin(t)/t``, ``b = (1 - cos t)/t^2``, ``c = (t - sin t)/t^3`` with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0, (ts - np.sin(ts)) / (ts**3))
    return a, b, c


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of axis-angle ``phi`` (rad); (..., 3) -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    a, b, _ = _rodrigues_coefficients(theta)
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle (rad) of rotation matrix ``R``, angle in [0, pi]; (..., 3, 3) -> (..., 3).

    Robust near identity and near pi (goes through a unit quaternion).
    """
    R = np.asarray(R, dtype=float)
    flat = R.reshape(-1, 3, 3)
    phi = Rotation.from_matrix(flat).as_rotvec()
    return phi.reshape(R.shape[:-2] + (3,))


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian ``J_l(phi)`` of SO(3): ``exp(phi + d) ~= exp(J_l d) exp(phi)``; (..., 3) -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    _, b, c = _rodrigues_coefficients(theta)
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + b[..., None, None] * K + c[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse of the SO(3) left Jacobian; (..., 3) -> (..., 3, 3). Finite for angles below 2*pi."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    # 1/t^2 - (1 + cos t) / (2 t sin t) == 1/t^2 - cot(t/2) / (2 t): stable up to t -> pi.
    d = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / ts**2 - 1.0 / (2.0 * ts * np.tan(ts / 2.0)))
    K = skew(phi)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye - 0.5 * K + d[..., None, None] * (K @ K)


def se3_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from rotation (..., 3, 3) and translation (..., 3)."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) exponential of ``xi = [rho (m), phi (rad)]``; (..., 6) -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[..., :3], xi[..., 3:]
    R = so3_exp(phi)
    t = np.einsum("...ij,...j->...i", so3_left_jacobian(phi), rho)
    return se3_from_rt(R, t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """SE(3) logarithm ``[rho (m), phi (rad)]``; (..., 4, 4) -> (..., 6)."""
    T = np.asarray(T, dtype=float)
    phi = so3_log(T[..., :3, :3])
    rho = np.einsum("...ij,...j->...i", so3_left_jacobian_inv(phi), T[..., :3, 3])
    return np.concatenate([rho, phi], axis=-1)


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (no general matrix inverse); (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    t = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    return se3_from_rt(Rt, t)


def se3_compose(*Ts: np.ndarray) -> np.ndarray:
    """Product ``T_1 @ T_2 @ ...`` of rigid transforms (batches broadcast)."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (6x6) in ``[rho, phi]`` order: ``T exp(xi) T^-1 = exp(Ad_T xi)``; (..., 4, 4) -> (..., 6, 6)."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    Ad = np.zeros(T.shape[:-2] + (6, 6))
    Ad[..., :3, :3] = R
    Ad[..., 3:, 3:] = R
    Ad[..., :3, 3:] = skew(t) @ R
    return Ad


def _se3_q(rho: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The Q block of the SE(3) left Jacobian (Barfoot, eq. 7.86b); single element only."""
    theta = float(np.linalg.norm(phi))
    P, F = skew(rho), skew(phi)
    if theta < 1e-4:
        # Limits of the coefficients below as theta -> 0.
        return (
            0.5 * P
            + (F @ P + P @ F + F @ P @ F) / 6.0
            + (F @ F @ P + P @ F @ F - 3 * F @ P @ F) / 24.0
            + (F @ P @ F @ F + F @ F @ P @ F) / 120.0
        )
    s, c = np.sin(theta), np.cos(theta)
    t2, t3, t4, t5 = theta**2, theta**3, theta**4, theta**5
    return (
        0.5 * P
        + (theta - s) / t3 * (F @ P + P @ F + F @ P @ F)
        + (t2 + 2 * c - 2) / (2 * t4) * (F @ F @ P + P @ F @ F - 3 * F @ P @ F)
        + (2 * theta - 3 * s + theta * c) / (2 * t5) * (F @ P @ F @ F + F @ F @ P @ F)
    )


def se3_left_jacobian(xi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SE(3) (6x6): ``exp(xi + d) ~= exp(J_l(xi) d) exp(xi)``; xi (6,)."""
    xi = np.asarray(xi, dtype=float)
    rho, phi = xi[:3], xi[3:]
    J = so3_left_jacobian(phi)
    out = np.zeros((6, 6))
    out[:3, :3] = J
    out[3:, 3:] = J
    out[:3, 3:] = _se3_q(rho, phi)
    return out


@overload
def transform_points(T_a_b: np.ndarray, p_b: np.ndarray, with_jacobian: Literal[False] = False) -> np.ndarray: ...
@overload
def transform_points(T_a_b: np.ndarray, p_b: np.ndarray, with_jacobian: Literal[True]) -> tuple[np.ndarray, np.ndarray]: ...
@overload
def transform_points(
    T_a_b: np.ndarray, p_b: np.ndarray, with_jacobian: bool
) -> np.ndarray | tuple[np.ndarray, np.ndarray]: ...
def transform_points(
    T_a_b: np.ndarray, p_b: np.ndarray, with_jacobian: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Map points from frame b to frame a: ``p_a = R p_b + t``.

    Parameters
    ----------
    T_a_b : (4, 4) transform.
    p_b : (N, 3) points in frame b, metres.
    with_jacobian : also return ``d p_a / d xi`` for a left perturbation ``exp(xi) @ T_a_b``.

    Returns
    -------
    p_a : (N, 3) points in frame a.
    J : (N, 3, 6), ``[I, -[p_a]x]``, only when ``with_jacobian``.
    """
    T_a_b = np.asarray(T_a_b, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    p_a = p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]
    if not with_jacobian:
        return p_a
    J = np.zeros(p_a.shape[:-1] + (3, 6))
    J[..., :, :3] = np.eye(3)
    J[..., :, 3:] = -skew(p_a)
    return p_a, J


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of a rotation, degrees, in [0, 180]; (..., 3, 3) -> (...).

    ``atan2(|axis|, cos)`` with ``axis`` from the skew part: accurate near 0 deg, where
    ``arccos(trace)`` loses digits (a rotation off orthonormal by 5e-8 read as 0.012 deg).
    """
    R = np.asarray(R, dtype=float)
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(axis, axis=-1)
    return np.degrees(np.arctan2(sin, cos))


def is_rigid(T: np.ndarray, atol: float = 1e-6) -> bool:
    """True when ``T`` is a finite 4x4 rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=atol)
        and abs(np.linalg.det(R) - 1.0) < atol
        and np.allclose(T[3], [0, 0, 0, 1], atol=atol)
    )
