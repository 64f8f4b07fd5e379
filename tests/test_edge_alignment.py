"""Edge alignment residual: LiDAR depth edges against image edges (lsq_calib.residuals.edge_alignment)."""
import numpy as np
import pytest

from lsq_calib.camera import Camera
from lsq_calib.errors import ConfigError
from lsq_calib.features import edge_distance_field, lidar_edge_points, scan_rings
from lsq_calib.geometry import se3_exp, se3_inverse, transform_points
from lsq_calib.residuals import EXTRINSIC
from lsq_calib.residuals.edge_alignment import EdgeAlignmentResidual, EdgeFrame
from lsq_calib.sampling import sample_image
from lsq_calib.solver import ParameterBlock, SolverOptions, Term, solve

# camera looking along the LiDAR's x axis (LiDAR x forward, y left, z up; camera x right, y down)
R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_TRUE = np.eye(4)
T_TRUE[:3, :3] = R_CAM_LIDAR
T_TRUE[:3, 3] = [0.05, -0.10, -0.20]
CAMERA = Camera(fx=300.0, fy=300.0, cx=199.5, cy=149.5, width=400, height=300)
WALL_X = 25.0
# sheared panels facing the sensor: (x distance, y_min, y_max, z_min, z_max, shear), metres in the
# LiDAR frame; a panel covers y_min + shear z <= y <= y_max + shear z (slanted sides, so edges
# found along the rings also constrain pitch and roll)
BOXES = [(6.0, 0.5, 2.0, -1.5, 0.8, 0.6), (9.0, -3.0, -1.2, -0.5, 2.0, -0.8), (13.0, -0.8, 0.9, 1.0, 3.0, 0.4),
         (7.5, -1.0, 0.2, -2.0, -1.0, -1.0)]


def _hit(origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range along unit-ish rays ``d`` (N, 3) from ``origin`` to the first box or the wall; box id (-1: wall)."""
    t_best = (WALL_X - origin[0]) / d[:, 0]
    which = np.full(len(d), -1)
    for k, (x, y0, y1, z0, z1, shear) in enumerate(BOXES):
        t = (x - origin[0]) / d[:, 0]
        p = origin + t[:, None] * d
        y = p[:, 1] - shear * p[:, 2]
        hit = (t > 0) & (t < t_best) & (y >= y0) & (y <= y1) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
        t_best = np.where(hit, t, t_best)
        which = np.where(hit, k, which)
    return t_best, which


def _scan() -> np.ndarray:
    az, el = np.meshgrid(np.radians(np.arange(-45, 45, 0.1)), np.radians(np.arange(-15, 15, 0.5)))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)
    t, _ = _hit(np.zeros(3), d)
    return t[:, None] * d


def _image() -> np.ndarray:
    """Grey image of the scene seen by the camera at T_TRUE: each box its own grey, wall dark."""
    u, v = np.meshgrid(np.arange(CAMERA.width) + 0.0, np.arange(CAMERA.height) + 0.0)
    rays_cam = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u)], -1).reshape(-1, 3)
    T_lidar_cam = se3_inverse(T_TRUE)
    d = rays_cam @ T_lidar_cam[:3, :3].T
    _, which = _hit(T_lidar_cam[:3, 3], d)
    grey = np.array([0.9, 0.7, 0.55, 0.8])
    return np.where(which >= 0, grey[np.maximum(which, 0)], 0.15).reshape(CAMERA.height, CAMERA.width)


@pytest.fixture(scope="module")
def block() -> EdgeAlignmentResidual:
    pts = lidar_edge_points(_scan())
    return EdgeAlignmentResidual(CAMERA, [EdgeFrame(0, pts, edge_distance_field(_image(), 10.0))], 10.0)


def test_edge_points_lie_on_the_panel_silhouettes():
    pts = lidar_edge_points(_scan())
    assert len(pts) > 100
    # every point sits at a panel's distance (the near side of the jump, never the wall) and on
    # its outline, to within the bin quantisation (half a 0.5 deg ring step: 0.005 x its distance); a ring crossing
    # a panel's bottom or top obliquely gives outline points there too
    xs = np.array([b[0] for b in BOXES])
    k = np.argmin(np.abs(pts[:, :1] - xs[None, :]), axis=1)
    assert np.all(np.abs(pts[:, 0] - xs[k]) < 0.02 * xs[k]), "an edge point lies on the wall"
    found = np.zeros((len(BOXES), 2), dtype=bool)
    for i, (x, y0, y1, z0, z1, shear) in enumerate(BOXES):
        on = pts[k == i]
        y = on[:, 1] - shear * on[:, 2]
        side = np.minimum.reduce([np.abs(y - y0), np.abs(y - y1), np.abs(on[:, 2] - z0), np.abs(on[:, 2] - z1)])
        assert np.all(side < 0.005 * x), f"panel {i}: {side.max():.3f} m off its outline"
        found[i] = [np.any(np.abs(y - y0) < 0.005 * x), np.any(np.abs(y - y1) < 0.005 * x)]
    assert found.all(), "each panel's left and right silhouettes are found"
    # no edges where there is no data: an empty scan, and a single flat wall
    assert lidar_edge_points(np.zeros((0, 3))).shape == (0, 3)
    az = np.radians(np.arange(-30, 30, 0.1))
    wall = np.stack([np.full_like(az, 10.0), 10.0 * np.tan(az), np.zeros_like(az)], axis=1)
    assert len(lidar_edge_points(wall)) == 0


def _ring_directions(elevations_deg: np.ndarray, azimuth_step_deg: float) -> np.ndarray:
    """Unit rays (rings, azimuths, 3), ring after ring, azimuth rising from -180 deg."""
    az = np.radians(np.arange(-180.0, 180.0, azimuth_step_deg))
    el = np.radians(elevations_deg)[:, None]
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) + 0 * az], axis=-1)


def test_scan_rings_from_scan_order_elevation_clusters_or_bins():
    rng = np.random.default_rng(0)
    elevations = np.linspace(2.0, -8.33, 32)  # 1/3 deg apart: a 0.4 deg bin would merge rings
    d = _ring_directions(elevations, 0.5)
    truth = np.repeat(np.arange(32), d.shape[1])
    # ring-major storage (KITTI .bin): one azimuth wrap per ring; jittered elevations (beam
    # offsets) do not matter, and the rings are ranked top first whatever order they are stored in
    perm = rng.permutation(32)
    ring_major = np.concatenate([20.0 * d[k] for k in perm])
    ring_major[:, 2] += 20.0 * np.radians(rng.normal(0.0, 0.05, len(ring_major)))
    assert np.array_equal(scan_rings(ring_major), np.repeat(perm, d.shape[1]))
    # column-major storage with exact elevations (a simulator): clusters of equal elevation
    column_major = 20.0 * d.transpose(1, 0, 2).reshape(-1, 3)
    assert np.array_equal(scan_rings(column_major), truth.reshape(32, -1).T.ravel())
    # neither: elevation bins
    cloud = rng.normal(size=(5000, 3))
    rings = scan_rings(cloud, elevation_bin_deg=10.0)
    el = np.degrees(np.arcsin(cloud[:, 2] / np.linalg.norm(cloud, axis=1)))
    assert rings.max() < 18 and np.all(np.diff(rings[np.argsort(-el)]) >= 0)


def test_grazing_road_gives_no_edges_but_a_box_on_it_does():
    """Flat road under a 64-ring sensor: its ranges grow 10-20 % per ring with no contour."""
    elevations = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.87, -24.9, 32)])
    d = _ring_directions(elevations, 0.2).reshape(-1, 3)
    height = 1.73
    down = d[:, 2] < -1e-6
    t_road = np.where(down, height / np.maximum(-d[:, 2], 1e-9), np.inf)
    # a 1 m high box 12 m ahead, 2 m wide: the rays that meet its front face stop there
    t_box = 12.0 / np.maximum(d[:, 0], 1e-9)
    on_box = (d[:, 0] > 0) & (np.abs(t_box * d[:, 1]) < 1.0) & (t_box * d[:, 2] > -height) & (t_box * d[:, 2] < -height + 1.0)
    t = np.where(on_box & (t_box < t_road), t_box, t_road)
    keep = np.isfinite(t) & (t < 80.0)
    scan = (t[:, None] * d)[keep]
    road_keep = np.isfinite(t_road) & (t_road < 80.0)
    road = (t_road[:, None] * d)[road_keep]
    assert len(lidar_edge_points(road)) == 0
    assert len(lidar_edge_points(road, grazing_ratio=0.0)) > 100  # the test off: the far road jumps
    edges = lidar_edge_points(scan)
    assert len(edges) > 10
    assert np.all(np.abs(edges[:, 0] - 12.0) < 0.05), "every edge point is on the box's front face"
    top = np.abs(edges[:, 2] - (-height + 1.0)) < 0.05
    sides = np.abs(np.abs(edges[:, 1]) - 1.0) < 0.05
    assert top.any() and sides.any() and np.all(top | sides)


def test_distance_field_is_zero_on_edges_and_clipped():
    img = np.zeros((60, 80))
    img[:, 40:] = 1.0
    dist = edge_distance_field(img, max_px=8.0, smooth_sigma=0.0)
    assert dist.shape == img.shape and dist.dtype == np.float32
    assert dist[30, 39:41].min() == 0.0
    assert dist[30, 0] == pytest.approx(8.0) and dist[30, 20] == pytest.approx(8.0)
    assert 2.0 <= dist[30, 44] <= 5.0
    assert np.all(edge_distance_field(np.full((20, 20), 0.5), 5.0) == 5.0)


def test_residual_is_small_at_the_truth_and_grows_with_misalignment(block):
    r0, _ = block.evaluate({EXTRINSIC: T_TRUE})
    assert r0.shape == (block.n_residuals,)
    assert np.median(r0) < 1.5
    for xi in ([0.1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, np.radians(1.0)], [0, 0, 0, np.radians(0.7), 0, 0]):
        r, _ = block.evaluate({EXTRINSIC: se3_exp(np.array(xi)) @ T_TRUE})
        assert np.mean(r) > 1.2 * np.mean(r0), xi


def test_jacobian_matches_finite_differences(block):
    # on a linear field bilinear interpolation and central differences are exact, so the chain
    # rule (field gradient x projection x pose) is checked to rounding
    u, v = np.meshgrid(np.arange(CAMERA.width, dtype=float), np.arange(CAMERA.height, dtype=float))
    field = 50.0 + 0.03 * u - 0.05 * v
    linear = EdgeAlignmentResidual(CAMERA, [EdgeFrame(0, block.frames[0].points_lidar, field)], 100.0)
    T = se3_exp(np.array([0.02, -0.01, 0.03, 0.004, -0.003, 0.005])) @ T_TRUE
    r, J = linear.evaluate({EXTRINSIC: T}, True, {EXTRINSIC})
    J = J[EXTRINSIC]
    assert J.shape == (block.n_residuals, 6)
    h = 1e-6
    num = np.zeros_like(J)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        rp, _ = linear.evaluate({EXTRINSIC: se3_exp(d) @ T})
        rm, _ = linear.evaluate({EXTRINSIC: se3_exp(-d) @ T})
        num[:, k] = (rp - rm) / (2 * h)
    assert np.abs(J).max() > 1.0
    np.testing.assert_allclose(J, num, rtol=1e-4, atol=1e-4)


def test_points_leaving_the_image_read_the_border_continuously(block):
    """A point pushed out of the image reads the field at the nearest border pixel: the cost is
    continuous across the border (a jump to the clip there stalled LM), with no pull along the
    axis it crossed; only points behind the camera read the clip."""
    T = se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.radians(60.0), 0.0])) @ T_TRUE
    r, J = block.evaluate({EXTRINSIC: T}, True, {EXTRINSIC})
    frame = block.frames[0]
    uv, _ = CAMERA.project(transform_points(T, frame.points_lidar))
    out_u = (uv[:, 0] < 0) | (uv[:, 0] > CAMERA.width - 1)
    assert out_u.sum() > 0
    u_b = np.clip(uv[:, 0], 0, CAMERA.width - 1)
    np.testing.assert_allclose(r[out_u], sample_image(frame.distance, np.c_[u_b, uv[:, 1]])[out_u])
    # the Jacobian is that of the border read (no pull across the border): finite differences
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        rp, _ = block.evaluate({EXTRINSIC: se3_exp(d) @ T})
        rm, _ = block.evaluate({EXTRINSIC: se3_exp(-d) @ T})
        np.testing.assert_allclose(J[EXTRINSIC][out_u, k], ((rp - rm) / (2 * h))[out_u], rtol=1e-4, atol=1e-4)
    behind = se3_exp(np.array([0.0, 0.0, 0.0, 0.0, np.pi, 0.0])) @ T_TRUE
    r_b, J_b = block.evaluate({EXTRINSIC: behind}, True, {EXTRINSIC})
    assert np.all(r_b == block.max_px) and np.all(J_b[EXTRINSIC] == 0.0)


def test_lm_aligns_the_edges_from_one_frame(block):
    """From 0.8 deg / 3 cm the edges line up again: the mean point-to-edge distance falls to its
    value at the truth. One frame of panels 6-13 m away does not separate a pitch from a vertical
    shift (1 deg ~ 15 cm at 9 m) and points may slide along their edges, so the pose itself is
    not asserted: the calibration gets it from many frames and the photo-consistency term."""
    rng = np.random.default_rng(3)
    r_true, _ = block.evaluate({EXTRINSIC: T_TRUE})
    for _ in range(3):
        axis = rng.normal(size=3)
        xi = np.concatenate([rng.normal(size=3) * 0.02, np.radians(0.8) * axis / np.linalg.norm(axis)])
        T0 = se3_exp(xi) @ T_TRUE
        res = solve([Term(block, weight=0.5, loss="huber", f_scale=2.0)], {EXTRINSIC: ParameterBlock.se3(EXTRINSIC, T0)},
                    [EXTRINSIC], SolverOptions(max_iterations=50))
        r0, _ = block.evaluate({EXTRINSIC: T0})
        r, _ = block.evaluate({EXTRINSIC: res.values[EXTRINSIC]})
        assert np.mean(r0) > 1.5 * np.mean(r_true)
        assert np.mean(r) <= 1.05 * np.mean(r_true)


def test_bad_inputs_are_refused():
    pts = lidar_edge_points(_scan())
    with pytest.raises(ConfigError, match="does not match"):
        EdgeAlignmentResidual(CAMERA, [EdgeFrame(0, pts, np.zeros((10, 10), np.float32))], 10.0)
    with pytest.raises(ConfigError, match="at least one"):
        EdgeAlignmentResidual(CAMERA, [EdgeFrame(0, np.zeros((0, 3)), np.zeros((300, 400), np.float32))], 10.0)


def test_sample_groups_are_world_cells(block):
    pts = block.frames[0].points_lidar
    T_far = np.eye(4)
    T_far[:3, 3] = [100.0, 0.0, 0.0]
    # the same points seen from the same pose in two frames share groups; from 100 m away not
    same = EdgeAlignmentResidual(CAMERA, [block.frames[0], EdgeFrame(5, pts, block.frames[0].distance)], 10.0)
    far = EdgeAlignmentResidual(CAMERA, [block.frames[0], EdgeFrame(5, pts, block.frames[0].distance, T_far)], 10.0)
    n = len(pts)
    g = same.sample_groups(32)
    assert g.shape == (2 * n,) and np.array_equal(g[:n], g[n:])
    assert 1 < len(np.unique(g[:n])) < n  # 2 m cells: several points per cell, several cells
    h = far.sample_groups(32)
    assert not set(h[:n]) & set(h[n:])


def test_dense_texture_edges_are_removed_and_structure_edges_kept() -> None:
    """A hedge-like patch of random blobs loses its edges; a lone straight contour keeps them."""
    from lsq_calib.features import canny_edges, without_texture

    rng = np.random.default_rng(0)
    img = np.full((120, 240), 0.5, dtype=np.float32)
    img[:, 120:] = 0.2  # one vertical contour at u = 120
    blobs = (rng.uniform(size=(30, 30)) > 0.5).astype(np.float32)
    img[20:100, 10:90] = np.kron(blobs, np.ones((3, 3), np.float32))[:80, :80] * 0.8 + 0.1
    edges = canny_edges(img)
    kept = without_texture(edges)
    texture, contour = np.s_[25:95, 15:85], np.s_[10:110, 115:125]
    assert edges[texture].mean() > 0.25 and kept[texture].mean() < 0.2 * edges[texture].mean()
    assert kept[contour].sum() == edges[contour].sum() >= 100  # both sides of the step, all rows


@pytest.mark.parametrize("widen", [1.0, 2.0, 4.0])
def test_a_point_on_its_edge_is_an_inlier_of_the_default_edge_loss(widen):
    """The smoothed field does not reach 0 on an edge (0.73 px at the 1 px blur): the default loss
    threshold lies above that floor at every pyramid level, so points on their edges are in the
    Huber loss's quadratic part and give the covariance curvature (at 0.4 px none did)."""
    from lsq_calib.calibrate import SIGMA_EDGE_PX
    from lsq_calib.config import ImageConfig
    from lsq_calib.features import distance_field
    from lsq_calib.robust import curvature_weights

    edges = np.zeros((128, 128), dtype=bool)
    edges[:, 64] = True
    floor = float(distance_field(edges, 10.0 * widen, smooth_sigma=widen)[64, 64])  # full-resolution px
    assert 0.5 * widen < floor < widen
    img = ImageConfig()
    weight = np.sqrt(img.weight_edge) / (SIGMA_EDGE_PX * widen)  # as calibrate.level_terms whitens
    f_scale = np.sqrt(img.weight_edge) * img.edge_loss_px / SIGMA_EDGE_PX
    assert curvature_weights(np.array([weight * floor]), "huber", f_scale)[0] > 0
    assert curvature_weights(np.array([weight * floor]), "huber", np.sqrt(img.weight_edge) * 0.4 / SIGMA_EDGE_PX)[0] == 0


def test_on_surface_puts_a_grazed_top_face_edge_on_the_face_and_leaves_a_facing_one():
    """A 4 m deep slab whose top face lies 0.3 m below a 64-ring sensor (a car cab's roof): the
    last return on the top face is nearer than its far edge, so at the near range the point sits
    above the face; ``on_surface`` moves it along its ray onto the face. Where the last return is
    on the front face (the top face unsampled in that column) nothing tells where the far edge is
    and the point stays; a wall facing the sensor keeps its points."""
    elevations = np.linspace(2.0, -8.33, 32)
    d = _ring_directions(elevations, 0.2).reshape(-1, 3)
    d = d[(d[:, 0] > 0.9) & (np.abs(d[:, 1]) < 0.1)]
    top, x0, x1 = -0.3, 8.0, 12.0
    t = np.full(len(d), 40.0 / d[:, 0])  # a far wall
    t_top = np.where(d[:, 2] < 0, top / np.minimum(d[:, 2], -1e-9), np.inf)
    on_top = (t_top * d[:, 0] >= x0) & (t_top * d[:, 0] <= x1)
    t_front = x0 / d[:, 0]
    on_front = (t_front * d[:, 2] <= top) & (t_front * d[:, 2] >= top - 1.0)
    t = np.where(on_top, np.minimum(t, t_top), t)
    t = np.where(on_front, np.minimum(t, t_front), t)
    scan = t[:, None] * d
    plain, moved = lidar_edge_points(scan), lidar_edge_points(scan, on_surface=True)
    assert len(plain) == len(moved) > 5
    upper = plain[:, 2] > top - 0.1  # the slab's top edge (its sides give the rest)
    grazed = upper & (plain[:, 0] > x0 + 0.05)  # the last return on the top face
    assert grazed.sum() > 5
    assert np.all(plain[grazed, 2] > top + 0.005), "at the near range the points float above the top face"
    # on the face where the return before the last one was on it too (with it on the front face
    # the extended line is a crease's, and the point moves only part of the way)
    assert np.mean(np.abs(moved[grazed, 2] - top) < 0.005) > 0.25, "on the surface they lie on the top face"
    assert np.all(np.abs(moved[grazed, 2] - top) <= np.abs(plain[grazed, 2] - top) + 1e-9)
    assert np.all(np.linalg.norm(moved, axis=1) >= np.linalg.norm(plain, axis=1) - 1e-9)
    # a wall facing the sensor keeps its points at the near range
    az = np.radians(np.arange(-10, 10, 0.2))
    wall = np.stack([np.full_like(az, 10.0), 10.0 * np.tan(az), np.zeros_like(az)], axis=1)
    wall = np.vstack([wall[np.abs(wall[:, 1]) < 1.0], 2.0 * wall[np.abs(wall[:, 1]) >= 1.0]])
    wall = wall[np.argsort(np.arctan2(wall[:, 1], wall[:, 0]))]
    np.testing.assert_allclose(lidar_edge_points(wall, on_surface=True), lidar_edge_points(wall), atol=0.01)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_image_edge_loss_is_the_edge_terms_loss_at_the_finest_level(loss):
    """``image.edge_loss`` sets the robust loss of the edge term at the finest level (at the
    ``edge_loss_px`` threshold); the coarser levels, and every other term, keep ``robust.loss``."""
    from dataclasses import replace
    from types import SimpleNamespace

    from lsq_calib.calibrate import EDGE_ALIGNMENT, SIGMA_EDGE_PX, LevelData, level_terms
    from lsq_calib.config import CalibrationConfig, ImageConfig, RobustConfig

    edges = np.zeros((CAMERA.height, CAMERA.width), dtype=bool)
    edges[:, 200] = True
    points = np.c_[np.zeros(20), np.linspace(-1.0, 1.0, 20), np.full(20, 10.0)]  # on the edge, 10 m ahead
    data = SimpleNamespace(camera=CAMERA, T_world_lidar={0: np.eye(4)}, frames=np.array([0]), grays={},
                           edges={0: (points, edges)}, edge_term=True)
    config = replace(CalibrationConfig(), image=ImageConfig(edge_loss=loss), robust=RobustConfig(loss="soft_l1"))

    def edge_term(scale):
        return level_terms(LevelData(data, SimpleNamespace(scale=scale)), None, config, np.eye(4),  # type: ignore
                           np.random.default_rng(0))[EDGE_ALIGNMENT]

    term = edge_term(1.0)
    assert term.loss == loss
    assert np.isclose(term.f_scale, np.sqrt(config.image.weight_edge) * config.image.edge_loss_px / SIGMA_EDGE_PX)
    assert [edge_term(s).loss for s in config.schedule.pyramid_scales[:-1]] == ["soft_l1"] * 2
    assert CalibrationConfig().image.edge_loss == "huber"
    with pytest.raises(ConfigError, match="image.edge_loss"):
        ImageConfig(edge_loss="tukey")
