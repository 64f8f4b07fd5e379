"""ROS bags (lsq_calib.datasets.rosbag): bags written here with rosbags' writers from the tiny
synthetic scene, read back through the extraction and the folder reader."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402

from lsq_calib.camera import Camera  # noqa: E402
from lsq_calib.cli import main as cli_main  # noqa: E402
from lsq_calib.datasets import rosbag  # noqa: E402
from lsq_calib.datasets.folder import load_folder  # noqa: E402
from lsq_calib.datasets.io import read_image  # noqa: E402
from lsq_calib.datasets.registry import open_dataset  # noqa: E402
from lsq_calib.errors import InputError  # noqa: E402
from lsq_calib.lens import undistort_image  # noqa: E402

T0 = 1_700_000_000.0  # bag stamps are absolute times
STORAGES = ["ros1", "sqlite3", "mcap"]


# ------------------------------------------------------------------------------ writing bags
def _typestore(storage: str) -> Any:
    if storage == "ros1":
        ts = get_typestore(Stores.ROS1_NOETIC)
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        return ts
    return get_typestore(Stores.LATEST)


def _make(ts: Any, msgtype: str, **values: Any) -> Any:
    """A message of ``msgtype``, fields matched case-insensitively (ROS 1 ``K``, ROS 2 ``k``);
    ROS 1 headers get ``seq = 0``."""
    cls = ts.types[msgtype]
    names = {f.name.lower(): f.name for f in dataclasses.fields(cls) if f.name != "__msgtype__"}
    kwargs = {names[k.lower()]: v for k, v in values.items() if k.lower() in names}
    if "seq" in names and "seq" not in kwargs:
        kwargs["seq"] = 0
    return cls(**kwargs)


def _header(ts: Any, t: float, frame: str) -> Any:
    sec = int(np.floor(t))
    stamp = _make(ts, "builtin_interfaces/msg/Time", sec=sec, nanosec=int(round((t - sec) * 1e9)))
    return _make(ts, "std_msgs/msg/Header", stamp=stamp, frame_id=frame)


def _quat(ts: Any, R: np.ndarray) -> Any:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return _make(ts, "geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)


def _cloud(ts: Any, t: float, points: np.ndarray, times: np.ndarray | None = None, nan_rows: int = 0) -> Any:
    """PointCloud2 with x, y, z, intensity (float32) and a padding byte block, plus a uint32
    ``t`` (ns) field when ``times`` is given; ``nan_rows`` NaN points appended."""
    pf = "sensor_msgs/msg/PointField"
    fields = [_make(ts, pf, name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate(["x", "y", "z"])]
    fields.append(_make(ts, pf, name="intensity", offset=16, datatype=7, count=1))  # a gap at 12..16
    names, formats, offsets = ["x", "y", "z", "intensity"], ["<f4"] * 4, [0, 4, 8, 16]
    if times is not None:
        fields.append(_make(ts, pf, name="t", offset=20, datatype=6, count=1))
        names, formats, offsets = names + ["t"], formats + ["<u4"], offsets + [20]
    step = 32
    pts = np.vstack([points, np.full((nan_rows, 4), np.nan, np.float32)]) if nan_rows else points
    rec = np.zeros(len(pts), dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step}))
    for k, n in enumerate(["x", "y", "z", "intensity"]):
        rec[n] = pts[:, k]
    if times is not None:
        rec["t"] = np.concatenate([np.round(times * 1e9), np.zeros(nan_rows)]).astype(np.uint32)
    return _make(ts, "sensor_msgs/msg/PointCloud2", header=_header(ts, t, "lidar"), height=1, width=len(pts),
                 fields=fields, is_bigendian=False, point_step=step, row_step=step * len(pts),
                 data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=False)


def _image(ts: Any, t: float, rgb: np.ndarray, compressed: str | None = None) -> Any:
    if compressed:
        ok, buf = cv2.imencode(f".{compressed}", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        assert ok
        return _make(ts, "sensor_msgs/msg/CompressedImage", header=_header(ts, t, "camera"), format=compressed,
                     data=buf.ravel())
    h, w = rgb.shape[:2]
    return _make(ts, "sensor_msgs/msg/Image", header=_header(ts, t, "camera"), height=h, width=w, encoding="rgb8",
                 is_bigendian=0, step=3 * w, data=rgb.ravel().copy())


def _info(ts: Any, t: float, cam: Any, model: str = "plumb_bob", D: list[float] | None = None) -> Any:
    roi = _make(ts, "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    P = np.hstack([cam.K, np.zeros((3, 1))])
    return _make(ts, "sensor_msgs/msg/CameraInfo", header=_header(ts, t, "camera"), height=cam.height,
                 width=cam.width, distortion_model=model, D=np.array(D if D is not None else [0.0] * 5),
                 K=cam.K.ravel(), R=np.eye(3).ravel(), P=P.ravel(), binning_x=0, binning_y=0, roi=roi)


def _tf_static(ts: Any, parent: str, child: str, T_parent_child: np.ndarray) -> Any:
    tr = _make(ts, "geometry_msgs/msg/Vector3", x=T_parent_child[0, 3], y=T_parent_child[1, 3], z=T_parent_child[2, 3])
    transform = _make(ts, "geometry_msgs/msg/Transform", translation=tr, rotation=_quat(ts, T_parent_child[:3, :3]))
    stamped = _make(ts, "geometry_msgs/msg/TransformStamped", header=_header(ts, T0, parent), child_frame_id=child,
                    transform=transform)
    return _make(ts, "tf2_msgs/msg/TFMessage", transforms=[stamped])


def _odometry(ts: Any, t: float, T_world_child: np.ndarray, child: str) -> Any:
    p = T_world_child[:3, 3]
    pose = _make(ts, "geometry_msgs/msg/Pose", position=_make(ts, "geometry_msgs/msg/Point", x=p[0], y=p[1], z=p[2]),
                 orientation=_quat(ts, T_world_child[:3, :3]))
    zero = _make(ts, "geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
    return _make(ts, "nav_msgs/msg/Odometry", header=_header(ts, t, "odom"), child_frame_id=child,
                 pose=_make(ts, "geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=np.zeros(36)),
                 twist=_make(ts, "geometry_msgs/msg/TwistWithCovariance",
                             twist=_make(ts, "geometry_msgs/msg/Twist", linear=zero, angular=zero),
                             covariance=np.zeros(36)))


def write_bag(path: Path, storage: str, messages: list[tuple[str, str, float, Any]]) -> Path:
    """Write ``(topic, msgtype, time, message)`` with the ROS 1 or ROS 2 writer; returns the bag."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    ts = _typestore(storage)
    if storage == "ros1":
        writer: Any = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    connections: dict[str, Any] = {}
    with writer:
        for topic, msgtype, t, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(connections[topic], int(round(t * 1e9)), serialize(msg, msgtype))
    return path


#: the LiDAR's pose on the base frame the odometry reports (tf_static base_link -> lidar)
T_BASE_LIDAR = np.array([[1, 0, 0, 0.5], [0, 1, 0, 0.0], [0, 0, 1, 1.2], [0, 0, 0, 1.0]])


def scene_bag(tmp: Path, seq: Any, storage: str, *, compressed: str | None = None, odometry: bool = False,
              tf: bool = True, info: bool = True, extra_image: bool = True, extra_scan: bool = True,
              times: bool = False, D: list[float] | None = None, model: str = "plumb_bob",
              image_jitter_s: float = 0.003, more: list[tuple[str, str, float, Any]] | None = None) -> Path:
    """A bag of the tiny scene: its frames (images ``image_jitter_s`` after the scans), plus an
    image without a scan and a scan without an image (0.5 s away), CameraInfo, /tf_static, and
    the ``more`` messages."""
    ts = _typestore(storage)
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    image_topic = "/camera/image/compressed" if compressed else "/camera/image_raw"
    msgs: list[tuple[str, str, float, Any]] = list(more or [])
    n = len(seq)
    for i in range(n):
        t = T0 + float(seq.timestamps[i])
        scan = seq.scan(i)
        tt = np.linspace(0.0, 0.09, len(scan)) if times else None
        msgs.append(("/lidar/points", "sensor_msgs/msg/PointCloud2", t, _cloud(ts, t, scan, tt, nan_rows=5)))
        msgs.append((image_topic, image_type, t + image_jitter_s, _image(ts, t + image_jitter_s, seq.image(i), compressed)))
    last = T0 + float(seq.timestamps[-1])
    if extra_image:
        msgs.append((image_topic, image_type, last + 0.5, _image(ts, last + 0.5, seq.image(0), compressed)))
    if extra_scan:
        msgs.append(("/lidar/points", "sensor_msgs/msg/PointCloud2", last + 1.0, _cloud(ts, last + 1.0, seq.scan(0))))
    if info:
        msgs.append(("/camera/camera_info", "sensor_msgs/msg/CameraInfo", T0, _info(ts, T0, seq.camera, model, D)))
    if tf:
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0, _tf_static(ts, "camera", "lidar", seq.T_cam_lidar_gt)))
        msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0,
                     _tf_static(ts, "base_link", "lidar", T_BASE_LIDAR)))
    if odometry:
        for i in range(n):
            t = T0 + float(seq.timestamps[i])
            T_world_base = seq.T_world_lidar[i] @ np.linalg.inv(T_BASE_LIDAR)
            msgs.append(("/odom", "nav_msgs/msg/Odometry", t, _odometry(ts, t, T_world_base, "base_link")))
    name = "scene.bag" if storage == "ros1" else f"scene_{storage}"
    return write_bag(tmp / name, storage, msgs)


@pytest.fixture(scope="module")
def scene(tiny_scene):
    return tiny_scene[0]


# ------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("storage", STORAGES)
def test_bag_round_trip(scene, tmp_path: Path, storage: str) -> None:
    bag = scene_bag(tmp_path, scene, storage, odometry=True, times=True)
    seq = rosbag.load_rosbag(bag, rosbag.BagOptions(poses_topic="/odom"), cache_dir=tmp_path / "cache")
    assert len(seq) == len(scene) and seq.name == f"rosbag/{bag.name}"
    for i in range(len(scene)):
        assert np.array_equal(seq.image(i), scene.image(i))  # pixel-exact
        assert np.array_equal(seq.scan(i), scene.scan(i))  # float32-exact, NaN points dropped
    np.testing.assert_allclose(seq.camera.K, scene.camera.K, rtol=0, atol=1e-12)
    assert seq.camera.shape == scene.camera.shape and seq.lens is None
    np.testing.assert_allclose(seq.timestamps, T0 + np.asarray(scene.timestamps), atol=1e-6)
    # the poses: odometry of base_link, moved to the LiDAR through /tf_static
    assert seq.has_poses and "/odom" in seq.pose_source
    np.testing.assert_allclose(seq.T_world_lidar, scene.T_world_lidar, atol=1e-9)
    np.testing.assert_allclose(seq.T_cam_lidar_init, scene.T_cam_lidar_gt, atol=1e-9)  # from /tf_static
    folder = next((tmp_path / "cache").iterdir())
    manifest = json.loads((folder / "bag.json").read_text())
    assert manifest["dropped"] == {"images_unpaired": 1, "scans_unpaired": 1}
    assert manifest["point_times"] and manifest["image_topic"] == "/camera/image_raw"
    times = np.load(folder / "scan_times" / "000001.npy")
    np.testing.assert_allclose(times, np.linspace(0.0, 0.09, len(scene.scan(1))), atol=1e-9)
    if storage == "mcap":  # a bare .mcap file, without its folder's metadata.yaml, reads the same
        bare = tmp_path / "bare.mcap"
        bare.write_bytes(next(bag.glob("*.mcap")).read_bytes())
        alone = rosbag.load_rosbag(bare, rosbag.BagOptions(poses_topic="/odom"), cache_dir=tmp_path / "bare_cache")
        assert len(alone) == len(seq) and np.array_equal(alone.scan(2), seq.scan(2))
    # a second open reuses the extraction
    again = rosbag.load_rosbag(bag, rosbag.BagOptions(poses_topic="/odom"), cache_dir=tmp_path / "cache")
    assert again.image_paths == seq.image_paths and len(list((tmp_path / "cache").iterdir())) == 1


def test_without_poses_runs_odometry_and_registry(scene, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = scene_bag(tmp_path, scene, "sqlite3", tf=False)
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path / "cache"))
    seq = open_dataset("rosbag", path=bag, frames="0:2")
    assert len(seq) == 2 and not seq.has_poses and seq.pose_source == "none"
    assert seq.T_cam_lidar_init is None  # no /tf_static: --init as for other datasets
    assert (tmp_path / "cache" / "rosbag").is_dir()


def test_compressed_images(scene, tmp_path: Path) -> None:
    bag = scene_bag(tmp_path, scene, "ros1", compressed="png")
    seq = rosbag.load_rosbag(bag, cache_dir=tmp_path / "png")
    assert np.array_equal(seq.image(2), scene.image(2))
    (tmp_path / "jpg").mkdir()
    bag = scene_bag(tmp_path / "jpg", scene, "mcap", compressed="jpg")
    seq = rosbag.load_rosbag(bag, cache_dir=tmp_path / "jpgcache")
    assert len(seq) == len(scene)
    diff = np.abs(seq.image(0).astype(int) - scene.image(0).astype(int))
    assert diff.mean() < 4.0


def test_pairing_tolerance(scene, tmp_path: Path) -> None:
    bag = scene_bag(tmp_path, scene, "sqlite3", image_jitter_s=0.03)  # images 30 ms after the scans
    with pytest.raises(InputError, match=r"never pair within 20 ms \(the nearest image and scan are 30\.0 ms apart"):
        rosbag.extract_bag(bag, tmp_path / "out")
    manifest = rosbag.extract_bag(bag, tmp_path / "out", rosbag.BagOptions(pair_tolerance_ms=40))
    assert manifest["frames"] == len(scene)


def test_pair_stamps_one_image_per_scan() -> None:
    images = np.array([0.0, 0.1, 0.2, 0.5])
    scans = np.array([0.005, 0.012, 0.19, 0.9])
    # scans 0 and 1 both want image 0: the nearer (scan 0) keeps it; scan 3 is too far
    assert rosbag.pair_stamps(images, scans, 0.02) == [(0, 0), (2, 2)]


# ------------------------------------------------------------------------------ topics and errors
def test_topic_choice(scene, tmp_path: Path) -> None:
    ts = _typestore("sqlite3")
    msgs = []
    for topic in ("/cam_front/image_raw", "/cam_side/image_raw/compressed"):
        compressed = "png" if topic.endswith("compressed") else None
        msgs.append((topic, f"sensor_msgs/msg/{'Compressed' if compressed else ''}Image", T0,
                     _image(ts, T0, scene.image(0), compressed)))
    msgs.append(("/lidar/points", "sensor_msgs/msg/PointCloud2", T0, _cloud(ts, T0, scene.scan(0))))
    msgs.append(("/cam_front/camera_info", "sensor_msgs/msg/CameraInfo", T0, _info(ts, T0, scene.camera)))
    msgs.append(("/cam_side/camera_info", "sensor_msgs/msg/CameraInfo", T0, _info(ts, T0, scene.camera)))
    bag = write_bag(tmp_path / "two_cams", "sqlite3", msgs)
    with pytest.raises(InputError, match=r"2 image topics \(/cam_front/image_raw, /cam_side/image_raw/compressed\): choose one "
                                         r"with --image-topic"):
        rosbag.extract_bag(bag, tmp_path / "a")
    with pytest.raises(InputError, match=r"no topic /nope in the bag \(image topics there: /cam_front"):
        rosbag.extract_bag(bag, tmp_path / "a", rosbag.BagOptions(image_topic="/nope"))
    with pytest.raises(InputError, match=r"topic /lidar/points is sensor_msgs/PointCloud2, not sensor_msgs/Image or "
                                         r"sensor_msgs/CompressedImage"):
        rosbag.extract_bag(bag, tmp_path / "a", rosbag.BagOptions(image_topic="/lidar/points"))
    # the camera info beside the chosen image topic is found
    manifest = rosbag.extract_bag(bag, tmp_path / "b", rosbag.BagOptions(image_topic="/cam_side/image_raw/compressed"))
    assert manifest["intrinsics"] == "/cam_side/camera_info" and manifest["frames"] == 1


def test_bad_bags(scene, tmp_path: Path) -> None:
    bag = scene_bag(tmp_path, scene, "ros1", info=False)
    with pytest.raises(InputError, match="no sensor_msgs/CameraInfo topic: give the intrinsics with --intrinsics"):
        rosbag.extract_bag(bag, tmp_path / "out")
    intr = tmp_path / "intrinsics.yaml"
    intr.write_text(json.dumps({"width": scene.camera.width, "height": scene.camera.height, "K": scene.camera.K.tolist()}))
    assert rosbag.extract_bag(bag, tmp_path / "out", rosbag.BagOptions(intrinsics=intr))["frames"] == len(scene)
    with pytest.raises(InputError, match="not empty"):
        rosbag.extract_bag(bag, tmp_path / "out", rosbag.BagOptions(intrinsics=intr))
    with pytest.raises(InputError, match="bag not found"):
        rosbag.extract_bag(tmp_path / "missing.bag", tmp_path / "o2")
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    with pytest.raises(InputError, match="garbage.bag: cannot open bag"):
        rosbag.extract_bag(garbage, tmp_path / "o2")
    truncated = tmp_path / "truncated.bag"
    truncated.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    with pytest.raises(InputError, match="truncated.bag: "):
        rosbag.extract_bag(truncated, tmp_path / "o4", rosbag.BagOptions(intrinsics=intr))
    ts = _typestore("sqlite3")
    no_points = write_bag(tmp_path / "no_points", "sqlite3",
                          [("/img", "sensor_msgs/msg/Image", T0, _image(ts, T0, scene.image(0)))])
    with pytest.raises(InputError, match=r"no_points: no point cloud topic \(sensor_msgs/PointCloud2\) in the bag"):
        rosbag.extract_bag(no_points, tmp_path / "o3")


def test_unknown_distortion_model_refused(scene, tmp_path: Path) -> None:
    bag = scene_bag(tmp_path, scene, "sqlite3", model="kannala_brandt", D=[0.1])
    with pytest.raises(InputError, match="/camera/camera_info: .*unknown distortion model 'kannala_brandt'"):
        rosbag.extract_bag(bag, tmp_path / "out")


@pytest.mark.parametrize("model, D, n", [
    ("plumb_bob", [0.1, -0.02, 0.001, 0.002, 0.003], 5),
    ("rational_polynomial", [0.1, -0.02, 0.001, 0.002, 0.003, 0.0, 0.0, 0.0], 8),
    ("rational_polynomial", [0.1, -0.02, 0.001, 0.002, 0.003, 0.2, 0.0, 0.0], 8),
    ("equidistant", [0.02, -0.004, 0.0005, 0.0], 4),
])
def test_distortion_models_read(scene, model: str, D: list[float], n: int) -> None:
    ts = _typestore("ros1")
    lens = rosbag.lens_from_info(_info(ts, T0, scene.camera, model, D), "x")
    assert lens.has_distortion and lens.coefficients == tuple(D[:n]) and lens.model == model


def test_pinhole_camera_infos_read() -> None:
    ts = _typestore("ros1")
    cam = Camera(70.0, 70.0, 40.0, 20.0, 80, 40)
    lens = rosbag.lens_from_info(_info(ts, T0, cam, "equidistant", [0, 0, 0, 0]), "x")
    assert lens.model == "plumb_bob" and not lens.has_distortion  # all-zero D of any model is a pinhole
    lens = rosbag.lens_from_info(_info(ts, T0, cam, "plumb_bob", [0.1, 0, 0, 0, 0]), "x", rectified=True)
    assert not lens.has_distortion  # image_rect: P, no distortion


# ------------------------------------------------------------------------------ decoders
def _raw_image(encoding: str, pixels: np.ndarray, big: bool = False, pad: int = 0) -> Any:
    h, w = pixels.shape[:2]
    dtype = pixels.dtype.newbyteorder(">" if big else "<")
    rows = pixels.astype(dtype).reshape(h, -1).view(np.uint8)
    rows = np.hstack([rows, np.zeros((h, pad), np.uint8)])
    return _make(_typestore("sqlite3"), "sensor_msgs/msg/Image", header=_header(_typestore("sqlite3"), T0, "c"),
                 height=h, width=w, encoding=encoding, is_bigendian=int(big), step=rows.shape[1], data=rows.ravel())


def test_decode_image_encodings(rng: np.random.Generator) -> None:
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    assert np.array_equal(rosbag.decode_image(_raw_image("rgb8", rgb, pad=3), "x"), rgb)
    assert np.array_equal(rosbag.decode_image(_raw_image("bgr8", rgb[:, :, ::-1].copy()), "x"), rgb)
    grey = rgb[:, :, 0].copy()
    assert np.array_equal(rosbag.decode_image(_raw_image("mono8", grey, pad=1), "x"), grey)
    deep = rng.integers(0, 65536, (5, 7), dtype=np.uint16)
    for big in (False, True):
        out = rosbag.decode_image(_raw_image("mono16", deep, big=big, pad=2), "x")
        assert out.dtype == np.uint16 and np.array_equal(out, deep)
    with pytest.raises(InputError, match="x: image encoding 'yuv422' is not read"):
        rosbag.decode_image(_raw_image("yuv422", grey), "x")


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_decode_bayer(pattern: str) -> None:
    """A smooth image mosaicked in each pattern comes back (OpenCV's bilinear demosaicing is
    exact on it away from the border)."""
    v, u = np.mgrid[0:40, 0:60]
    rgb = cv2.GaussianBlur(np.stack([(u * 4) % 256, (v * 6) % 256, ((u + v) * 2) % 256], -1).astype(np.uint8),
                           (7, 7), 3)
    mosaic = np.zeros(rgb.shape[:2], np.uint8)
    for dy in (0, 1):
        for dx in (0, 1):
            mosaic[dy::2, dx::2] = rgb[dy::2, dx::2, "rgb".index(pattern[2 * dy + dx])]
    out = rosbag.decode_image(_raw_image(f"bayer_{pattern}8", mosaic), "x")
    assert out.shape == rgb.shape and np.abs(out.astype(int) - rgb)[4:-4, 4:-4].max() <= 1


def test_decode_pointcloud2_big_endian_float64_rows() -> None:
    ts = _typestore("sqlite3")
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0, 0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]])
    stamp = T0 + 0.25
    rec = np.zeros(4, dtype=np.dtype({"names": ["x", "y", "z", "timestamp"], "formats": [">f8"] * 3 + [">f8"],
                                      "offsets": [0, 8, 16, 24], "itemsize": 40}))
    rec["x"], rec["y"], rec["z"] = pts.T
    rec["timestamp"] = stamp + np.array([0.0, 0.01, 0.02, 0.03])  # absolute times, seconds
    rows = rec.tobytes()
    data = np.frombuffer(rows[:80] + b"\0" * 8 + rows[80:] + b"\0" * 8, np.uint8)  # 2 rows of 2, row padding
    pf = "sensor_msgs/msg/PointField"
    fields = [_make(ts, pf, name=n, offset=8 * k, datatype=8, count=1) for k, n in enumerate(["x", "y", "z", "timestamp"])]
    msg = _make(ts, "sensor_msgs/msg/PointCloud2", header=_header(ts, stamp, "l"), height=2, width=2, fields=fields,
                is_bigendian=True, point_step=40, row_step=88, data=data, is_dense=False)
    points, times = rosbag.decode_pointcloud2(msg, "x")
    np.testing.assert_array_equal(points[:, :3], pts[[0, 2, 3]].astype(np.float32))
    assert np.all(points[:, 3] == 0)
    np.testing.assert_allclose(times, [0.0, 0.02, 0.03], atol=1e-6)
    # absolute times in nanoseconds, as float64 (some drivers)
    rec["timestamp"] = (stamp + np.array([0.0, 0.01, 0.02, 0.03])) * 1e9
    rows = rec.tobytes()
    msg.data = np.frombuffer(rows[:80] + b"\0" * 8 + rows[80:] + b"\0" * 8, np.uint8)
    np.testing.assert_allclose(rosbag.decode_pointcloud2(msg, "x")[1], [0.0, 0.02, 0.03], atol=1e-6)


def test_interpolate_poses() -> None:
    from lsq_calib.geometry import se3_exp

    xi = np.array([1.0, 0.2, 0.0, 0.0, 0.0, 0.3])
    stamps = np.array([0.0, 1.0])
    T = np.stack([np.eye(4), se3_exp(xi)])
    mid = rosbag.interpolate_poses(stamps, T, np.array([0.5]))[0]
    np.testing.assert_allclose(mid[:3, :3], se3_exp(0.5 * xi)[:3, :3], atol=1e-12)
    np.testing.assert_allclose(mid[:3, 3], 0.5 * T[1, :3, 3], atol=1e-12)


# ------------------------------------------------------------------------------ convert
def test_convert_round_trip(scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = scene_bag(tmp_path, scene, "mcap", odometry=True)
    out = tmp_path / "folder"
    assert cli_main(["convert", "--dataset", "rosbag", "--path", str(bag), "--out", str(out),
                     "--poses-topic", "/odom"]) == 0
    printed = capsys.readouterr().out
    assert "3 frames" in printed and "dropped: 1 image without a scan within 20 ms, 1 scan without an image" in printed
    seq = load_folder(out)
    assert len(seq) == len(scene) and seq.pose_source == "poses.txt"
    assert np.array_equal(seq.image(1), scene.image(1)) and np.array_equal(seq.scan(1), scene.scan(1))
    np.testing.assert_allclose(seq.T_world_lidar, scene.T_world_lidar, atol=1e-9)
    np.testing.assert_allclose(seq.T_cam_lidar_init, scene.T_cam_lidar_gt, atol=1e-9)
    # a non-empty folder needs --force
    assert cli_main(["convert", "--dataset", "rosbag", "--path", str(bag), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert cli_main(["convert", "--dataset", "rosbag", "--path", str(bag), "--out", str(out), "--force"]) == 0
    assert not (out / "poses.txt").exists()  # the re-conversion had no poses topic


def test_cli_errors_are_one_line(scene, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = scene_bag(tmp_path, scene, "ros1")
    code = cli_main(["convert", "--dataset", "rosbag", "--path", str(bag), "--out", str(tmp_path / "o"),
                     "--points-topic", "/velodyne_points"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0
    assert err == f"lsq-calib: error: {bag}: no topic /velodyne_points in the bag (point cloud topics there: /lidar/points)"


# ------------------------------------------------------------------------------ calibration smoke
@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_bag_calibrates_as_the_kitti_layout_copy(scene, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 storage: str) -> None:
    """The tiny scene from a ROS 1 or ROS 2 bag (poses from Odometry via /tf_static) and from its
    KITTI layout give the same extrinsic (two tiny runs: about 15 s)."""
    from lsq_calib.geometry import se3_exp

    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path / "cache"))
    bag = scene_bag(tmp_path, scene, storage, odometry=True)
    init = tmp_path / "init.txt"
    np.savetxt(init, se3_exp(np.array([0.05, -0.03, 0.04, 0.01, -0.015, 0.02])) @ scene.T_cam_lidar_gt)
    kitti_root = Path(scene.image_paths[0]).parents[3]  # <cache>/<key>/sequences/00/image_2/000000.png
    common = ["--config", "data/tiny_synthetic.yaml", "--init", str(init)]
    cli_main(["--dataset", "rosbag", "--path", str(bag), "--poses-topic", "/odom", "--out", str(tmp_path / "bag"),
              *common])
    cli_main(["--dataset", "kitti", "--root", str(kitti_root), "--seq", "0", "--out", str(tmp_path / "kitti"), *common])
    from_bag, from_kitti = (json.loads((tmp_path / d / "result.json").read_text()) for d in ("bag", "kitti"))
    assert from_bag["status"] == from_kitti["status"]
    np.testing.assert_allclose(from_bag["T_cam_lidar"]["matrix"], from_kitti["T_cam_lidar"]["matrix"], rtol=0, atol=1e-6)


def test_a_distorted_bag_is_undistorted_as_it_is_read(scene, tmp_path: Path) -> None:
    """convert keeps the recorded images and the distortion; the dataset undistorts them when read."""
    D = [0.1, -0.02, 0.001, 0.002, 0.003]
    bag = scene_bag(tmp_path, scene, "sqlite3", D=D)
    rosbag.extract_bag(bag, tmp_path / "out")
    assert "0.003" in (tmp_path / "out" / "intrinsics.yaml").read_text()
    from_folder = load_folder(tmp_path / "out")
    from_bag = rosbag.load_rosbag(bag, cache_dir=tmp_path / "cache")
    for seq in (from_folder, from_bag):
        assert seq.lens is not None and seq.lens.coefficients == tuple(D)
        assert seq.camera == seq.lens.undistorted_camera()
        assert np.array_equal(seq.image(1), undistort_image(seq.lens, scene.image(1)))


def test_poses_cover_part_of_the_bag(scene, tmp_path: Path) -> None:
    ts = _typestore("mcap")
    odom = [("/lidar/odom", "nav_msgs/msg/Odometry", T0 + t, _odometry(ts, T0 + t, np.eye(4), "lidar"))
            for t in (0.05, 0.25)]  # frames at 0.1 and 0.2 lie inside, 0.0 outside
    bag = scene_bag(tmp_path, scene, "mcap", extra_image=False, extra_scan=False, more=odom)
    manifest = rosbag.extract_bag(bag, tmp_path / "out", rosbag.BagOptions(poses_topic="/lidar/odom"))
    assert manifest["frames"] == len(scene) - 1 and manifest["dropped"]["scans_outside_poses"] == 1
    np.testing.assert_allclose(load_folder(tmp_path / "out").T_world_lidar, np.tile(np.eye(4), (2, 1, 1)), atol=1e-12)


def test_poses_from_tf(scene, tmp_path: Path) -> None:
    """/tf with map -> odom (fixed) and odom -> base_link (moving): the edge that ends at a frame
    tied to the LiDAR is the pose, moved to the LiDAR through /tf_static."""
    ts = _typestore("ros1")
    more = []
    for i in range(len(scene)):
        t = T0 + float(scene.timestamps[i])
        msg = _tf_static(ts, "odom", "base_link", scene.T_world_lidar[i] @ np.linalg.inv(T_BASE_LIDAR))
        msg.transforms[0].header = _header(ts, t, "odom")
        also = _tf_static(ts, "map", "odom", np.eye(4)).transforms[0]
        also.header = _header(ts, t, "map")
        msg.transforms.append(also)
        more.append(("/tf", "tf2_msgs/msg/TFMessage", t, msg))
    bag = scene_bag(tmp_path, scene, "ros1", more=more)
    manifest = rosbag.extract_bag(bag, tmp_path / "out", rosbag.BagOptions(poses_topic="/tf"))
    assert "tf odom -> base_link via /tf_static base_link -> lidar" in manifest["pose_source"]
    np.testing.assert_allclose(load_folder(tmp_path / "out").T_world_lidar, scene.T_world_lidar, atol=1e-9)


class _AsRecorded:
    """A sequence with a lens, its frames as the files hold them (before the reader undistorts them)."""

    def __init__(self, seq: Any) -> None:
        self._seq, self.camera = seq, seq.lens
        self.timestamps, self.T_cam_lidar_gt, self.T_world_lidar = seq.timestamps, seq.T_cam_lidar_gt, seq.T_world_lidar

    def __len__(self) -> int:
        return len(self._seq)

    def scan(self, i: int) -> np.ndarray:
        return self._seq.scan(i)

    def image(self, i: int) -> np.ndarray:
        return read_image(self._seq.image_paths[i], self.camera.shape)


@pytest.mark.slow
def test_a_fisheye_jpeg_bag_calibrates(tmp_path: Path) -> None:
    """Issue 19's fisheye target through a bag: the synthetic ``fisheye`` preset (180 deg,
    equidistant) as JPEG CompressedImages in a ROS 2 mcap bag with its CameraInfo and odometry,
    from a 2 deg / 0.2 m start, ends `calibrated` within 0.15 deg / 3 cm (about 4 min alone).
    Measured 2026-12-17 from the PNG dataset: 0.093 deg / 0.9 cm."""
    from lsq_calib import calibrate as C
    from lsq_calib.datasets.synthetic import PRESETS, load_synthetic
    from lsq_calib.metrics import perturb_extrinsic
    from lsq_calib.verdict import StartUncertainty

    fisheye = load_synthetic(PRESETS["fisheye"])
    assert fisheye.lens is not None and fisheye.lens.is_fisheye
    bag = scene_bag(tmp_path, _AsRecorded(fisheye), "mcap", odometry=True, compressed="jpg",
                    model="equidistant", D=list(fisheye.lens.coefficients))
    seq = rosbag.load_rosbag(bag, rosbag.BagOptions(poses_topic="/odom"), cache_dir=tmp_path / "cache")
    assert seq.lens == fisheye.lens and seq.camera == fisheye.camera and len(seq) == len(fisheye)
    gt = fisheye.T_cam_lidar_gt
    T_init = perturb_extrinsic(gt, 2.0, 0.2, np.random.default_rng(0))
    res = C.calibrate(seq, C.CalibrationConfig(), T_init, start_uncertainty=StartUncertainty(2.0, 0.2))
    from lsq_calib.metrics import calibration_error

    err = calibration_error(res.T_cam_lidar, gt)
    print(f"fisheye bag: {res.status}, E_r {err.rotation_deg:.3f} deg, E_t {err.translation_m:.4f} m, "
          f"{res.timings_s['total']:.0f} s")
    assert res.status == "calibrated" and err.rotation_deg <= 0.15 and err.translation_m <= 0.03


def test_two_image_topics_calibrate_as_a_rig(scene, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A bag with two image topics (the same camera recorded twice, each with its CameraInfo) and
    ``--image-topic A,B``: one result folder per topic, and rig.json relating them (the same
    data twice: the identity)."""
    monkeypatch.setenv("LSQ_CALIB_CACHE", str(tmp_path / "cache"))
    ts = _typestore("mcap")
    msgs = []
    for i in range(len(scene)):
        t = T0 + float(scene.timestamps[i])
        msgs.append(("/lidar/points", "sensor_msgs/msg/PointCloud2", t, _cloud(ts, t, scene.scan(i))))
        for cam in ("front", "left"):
            msgs.append((f"/{cam}/image_raw", "sensor_msgs/msg/Image", t + 0.003, _image(ts, t + 0.003, scene.image(i))))
    for cam in ("front", "left"):
        msgs.append((f"/{cam}/camera_info", "sensor_msgs/msg/CameraInfo", T0, _info(ts, T0, scene.camera)))
    msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0, _tf_static(ts, "camera", "lidar", scene.T_cam_lidar_gt)))
    bag = write_bag(tmp_path / "two_cameras", "mcap", msgs)
    out = tmp_path / "rig"
    code = cli_main(["--dataset", "rosbag", "--path", str(bag), "--image-topic", "/front/image_raw,/left/image_raw",
                     "--config", "data/tiny_synthetic.yaml", "--out", str(out)])
    rig = json.loads((out / "rig.json").read_text())
    assert list(rig["cameras"]) == ["front_image_raw", "left_image_raw"]
    assert all((out / name / "result.json").is_file() for name in rig["cameras"])
    (pair,) = rig["pairs"]
    np.testing.assert_allclose(pair["T_b_a"]["matrix"], np.eye(4), atol=1e-9)
    assert pair["known"] is None  # a bag has no ground truth
    # the odometry ran once: the second topic's scans (extracted apart, same content) took its poses
    assert json.loads((out / "left_image_raw" / "run.json").read_text())["pose_source"].startswith(
        "LiDAR odometry of front_image_raw")
    status = json.loads((out / "front_image_raw" / "result.json").read_text())["status"]
    assert code == {"calibrated": 0, "poorly_constrained": 4, "failed": 6}[status]
