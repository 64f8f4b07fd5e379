"""Pixel sampling, z-buffered depth targets and bilinear image sampling."""
from __future__ import annotations

import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_from_rt, so3_exp, transform_points
from lsq_calib.sampling import (
    dense_inverse_depth_image,
    gradient_pixel_samples,
    image_gradients,
    lidar_inverse_depth_samples,
    sample_dense_targets,
    sample_image,
    sample_image_with_gradient,
)

CAM = Camera(40.0, 42.0, 19.5, 14.2, 40, 30)
R_CAM_LIDAR = so3_exp(np.array([0.03, -0.02, 0.01])) @ np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def brute_force_zbuffer(camera: Camera, p_cam: np.ndarray, min_depth: float) -> np.ndarray:
    """(H, W) nearest depth per pixel by a plain loop (inf = none)."""
    img = np.full(camera.shape, np.inf)
    for p in p_cam:
        if p[2] <= min_depth:
            continue
        u = camera.fx * p[0] / p[2] + camera.cx
        v = camera.fy * p[1] / p[2] + camera.cy
        if -0.5 <= u <= camera.width - 0.5 and -0.5 <= v <= camera.height - 0.5:
            i, j = min(int(round(v)), camera.height - 1), min(int(round(u)), camera.width - 1)
            img[i, j] = min(img[i, j], p[2])
    return img


def test_lidar_samples_match_a_brute_force_zbuffer(rng):
    p_virtual = np.column_stack([rng.uniform(-6, 6, 3000), rng.uniform(-4, 4, 3000), rng.uniform(-2, 12, 3000)])
    scan = np.column_stack([p_virtual @ R_CAM_LIDAR, rng.uniform(0, 1, 3000)])  # + intensity column
    px, inv_depth = lidar_inverse_depth_samples(CAM, R_CAM_LIDAR, scan, min_depth=1.0)
    ref = brute_force_zbuffer(CAM, p_virtual, 1.0)
    v, u = np.nonzero(np.isfinite(ref))
    np.testing.assert_array_equal(px, np.column_stack([u, v]).astype(float))  # pixel centres, row-major
    np.testing.assert_allclose(inv_depth, 1.0 / ref[v, u], rtol=1e-12)
    assert len(px) > 300 and np.all(inv_depth < 1.0)  # min_depth respected


def test_lidar_samples_nearest_point_wins_and_translation_is_ignored():
    R = np.eye(3)
    far, near = np.array([0.5, 0.2, 8.0]), np.array([0.25, 0.1, 4.0])  # same ray -> same pixel
    px, inv_depth = lidar_inverse_depth_samples(CAM, R, np.stack([far, near, [0, 0, 0.5], [0, 0, -3]]))
    assert px.shape == (1, 2)
    np.testing.assert_allclose(inv_depth, [0.25])
    np.testing.assert_allclose(px[0], np.rint(CAM.project(near[None])[0][0]))
    with pytest.raises(ConfigError):
        lidar_inverse_depth_samples(CAM, np.eye(4), np.zeros((3, 3)))


def test_dense_inverse_depth_image_matches_brute_force(rng):
    T_cam_world = se3_from_rt(so3_exp(np.array([0.1, -0.2, 0.05])), np.array([0.5, -0.3, 1.0]))
    p_world = rng.uniform(-8, 8, (5000, 3))
    img = dense_inverse_depth_image(CAM, T_cam_world, p_world, min_depth=1.0)
    ref = brute_force_zbuffer(CAM, transform_points(T_cam_world, p_world), 1.0)
    assert img.shape == CAM.shape
    np.testing.assert_allclose(img, np.where(np.isfinite(ref), 1.0 / ref, 0.0), rtol=1e-12)
    assert 0 < np.count_nonzero(img) < img.size


def test_sample_dense_targets(rng):
    image = np.zeros((30, 40))
    image[rng.integers(0, 30, 200), rng.integers(0, 40, 200)] = rng.uniform(0.05, 1.0, 200)
    n_valid = np.count_nonzero(image)
    px, val = sample_dense_targets(image, 50, rng)
    assert px.shape == (50, 2) and len(np.unique(px, axis=0)) == 50
    np.testing.assert_array_equal(val, image[px[:, 1].astype(int), px[:, 0].astype(int)])
    assert np.all(val > 0)
    px_all, _ = sample_dense_targets(image, 10_000, rng)
    assert len(px_all) == n_valid


def test_gradient_samples_prefer_edges(rng):
    image = np.zeros((60, 80))
    image[:, 40:] = 1.0  # a vertical step: gradient 0.5 at columns 39 and 40, 0 elsewhere
    px = gradient_pixel_samples(image, 200, rng, min_grad=0.005, border=3)
    assert px.shape == (200, 2) and len(np.unique(px, axis=0)) == 200
    assert np.all((px[:, 0] >= 3) & (px[:, 0] <= 76) & (px[:, 1] >= 3) & (px[:, 1] <= 56))
    on_edge = np.isin(px[:, 0], [39, 40])
    # 108 edge pixels of weight 0.5 vs 3996 flat ones of weight 0.005: nearly every edge pixel is
    # drawn (uniform sampling would draw ~5 of them)
    assert on_edge.sum() > 95
    assert (~on_edge).sum() > 10  # the floor keeps flat regions sampled
    # without a floor only the edge can be drawn, and there are only 108 such pixels
    only = gradient_pixel_samples(image, 500, rng, min_grad=0.0, border=3)
    assert len(only) == 108 and np.all(np.isin(only[:, 0], [39, 40]))
    assert gradient_pixel_samples(np.ones((20, 20)), 5, rng, min_grad=0.0).shape == (0, 2)
    with pytest.raises(ConfigError):
        gradient_pixel_samples(np.zeros((10, 10, 3)), 5, rng)


def test_bilinear_sampling_is_exact_on_linear_images(rng):
    v, u = np.mgrid[0:30, 0:40].astype(float)
    image = np.dstack([0.1 + 0.02 * u - 0.01 * v, 0.5 - 0.005 * u + 0.03 * v])
    px = np.column_stack([rng.uniform(0, 39, 100), rng.uniform(0, 29, 100)])
    expected = np.column_stack([0.1 + 0.02 * px[:, 0] - 0.01 * px[:, 1], 0.5 - 0.005 * px[:, 0] + 0.03 * px[:, 1]])
    np.testing.assert_allclose(sample_image(image, px), expected, atol=1e-12)
    np.testing.assert_allclose(sample_image(image[:, :, 0], px), expected[:, 0], atol=1e-12)
    ij = np.column_stack([rng.integers(0, 40, 20), rng.integers(0, 30, 20)]).astype(float)
    np.testing.assert_array_equal(sample_image(image, ij), image[ij[:, 1].astype(int), ij[:, 0].astype(int)])
    np.testing.assert_allclose(sample_image(image, [[-3.0, -2.0]]), image[:1, 0], atol=1e-12)  # clamped
    for gu, gv in [(None, None), image_gradients(image)]:
        vals, grad = sample_image_with_gradient(image, px, gu, gv)
        np.testing.assert_allclose(vals, expected, atol=1e-12)
        np.testing.assert_allclose(grad[:, 0], np.tile([0.02, -0.01], (100, 1)), atol=1e-12)
        np.testing.assert_allclose(grad[:, 1], np.tile([-0.005, 0.03], (100, 1)), atol=1e-12)


def assert_gradient_matches_fd(image, px, grad):
    """``grad`` (P, 1, 2) of a 2-D image against central differences of :func:`sample_image`."""
    eps = 1e-6
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        fd = (sample_image(image, px + d) - sample_image(image, px - d)) / (2 * eps)
        np.testing.assert_allclose(grad[:, 0, k], fd, rtol=1e-6, atol=1e-8)


def test_bilinear_gradient_is_the_interpolants_derivative(rng):
    image = rng.uniform(0, 1, (30, 40)).astype(np.float32)
    px = np.column_stack([rng.uniform(1, 38, 50), rng.uniform(1, 28, 50)])
    _, grad = sample_image_with_gradient(image, px)
    assert_gradient_matches_fd(image, px, grad)
    smooth = np.sin(0.05 * np.arange(40))[None, :] * np.ones((30, 1))
    gu, gv = image_gradients(smooth)
    np.testing.assert_allclose(gu[:, 1:-1], 0.05 * np.cos(0.05 * np.arange(1, 39))[None] * np.ones((30, 1)), rtol=1e-3)
    np.testing.assert_allclose(gv, 0.0, atol=1e-15)
    with pytest.raises(ConfigError):
        sample_image_with_gradient(image, px, gu, None)


def test_gradient_is_zero_across_the_border_where_the_value_is_clamped(rng):
    """Outside the image the value is the border's (replicate): its derivative along the clamped
    axis is zero, along the other the border's own, matching finite differences."""
    v, u = np.mgrid[0:30, 0:40].astype(float)
    image = np.sin(0.2 * u) + 0.05 * v**1.5
    px = np.array([[-2.5, 10.3], [45.0, 7.7], [12.4, -4.0], [20.2, 33.0], [-1.0, -1.0], [15.5, 12.5]])
    for gu, gv in [(None, None), image_gradients(image)]:
        vals, grad = sample_image_with_gradient(image, px, gu, gv)
        np.testing.assert_allclose(vals[:, 0], sample_image(image, px))
        assert grad[0, 0, 0] == 0 and grad[1, 0, 0] == 0 and grad[2, 0, 1] == 0 and grad[3, 0, 1] == 0
        assert np.all(grad[4] == 0) and np.all(grad[5] != 0)
    _, grad = sample_image_with_gradient(image, px)
    assert_gradient_matches_fd(image, px, grad)


def _numpy_bilinear(image, pixels):
    """Reference bilinear interpolation in plain numpy (border clamped)."""
    H, W = image.shape[:2]
    u = np.clip(pixels[:, 0], 0.0, W - 1.0)
    v = np.clip(pixels[:, 1], 0.0, H - 1.0)
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), H - 2)
    a, b = u - u0, v - v0
    if image.ndim == 3:
        a, b = a[:, None], b[:, None]
    i00, i01 = image[v0, u0].astype(float), image[v0, u0 + 1].astype(float)
    i10, i11 = image[v0 + 1, u0].astype(float), image[v0 + 1, u0 + 1].astype(float)
    return (1 - b) * ((1 - a) * i00 + a * i01) + b * ((1 - a) * i10 + a * i11)


@pytest.mark.parametrize("shape, dtype", [((40, 70), np.float64), ((40, 70, 3), np.float32), ((40, 70), np.uint8)])
def test_bilinear_kernels_match_numpy_to_the_last_bit(rng, shape, dtype):
    """The numba kernels give the plain numpy formula's values exactly, inside, on and beyond
    the border, for 2-D and multi-channel images of any dtype."""
    image = (rng.random(shape) * 255).astype(dtype)
    gu, gv = rng.random(shape), rng.random(shape)
    pixels = np.column_stack([rng.uniform(-3, shape[1] + 3, 500), rng.uniform(-3, shape[0] + 3, 500)])
    pixels[:4] = [[0.0, 0.0], [shape[1] - 1, shape[0] - 1], [np.inf, 2.0], [-np.inf, -1e9]]
    np.testing.assert_array_equal(sample_image(image, pixels), _numpy_bilinear(image, pixels))
    values, grad = sample_image_with_gradient(image, pixels, gu, gv)
    inside = np.column_stack([(pixels[:, 0] >= 0) & (pixels[:, 0] <= shape[1] - 1),
                              (pixels[:, 1] >= 0) & (pixels[:, 1] <= shape[0] - 1)])
    expected_grad = np.stack([_numpy_bilinear(gu, pixels), _numpy_bilinear(gv, pixels)], axis=-1)
    expected_grad = expected_grad.reshape(len(pixels), -1, 2) * inside[:, None, :]
    np.testing.assert_array_equal(values, _numpy_bilinear(image, pixels).reshape(len(pixels), -1))
    np.testing.assert_array_equal(grad, expected_grad)


def test_bilinear_sampling_rejects_nan_positions():
    image = np.zeros((5, 5))
    with pytest.raises(ConfigError, match="NaN"):
        sample_image(image, np.array([[1.0, np.nan]]))
    with pytest.raises(ConfigError, match="NaN"):
        sample_image_with_gradient(image, np.array([[np.nan, 1.0]]), image, image)
