"""ROS 1 ``.bag`` and ROS 2 bags (sqlite3 ``.db3`` or ``.mcap``) -> :class:`~lsq_calib.datasets.base.Sequence`.

Read with the pure-Python ``rosbags`` library (no ROS install).

What is read
------------
* the image topic: ``sensor_msgs/Image`` (encodings in :data:`IMAGE_ENCODINGS`) or
  ``sensor_msgs/CompressedImage`` (anything OpenCV decodes: JPEG, PNG);
* the points topic: ``sensor_msgs/PointCloud2`` with fields ``x, y, z`` and optionally
  ``intensity`` (else 0) and a per-point time ``time``, ``t`` or ``timestamp``; each field's
  datatype and offset, ``point_step``, ``row_step`` and ``is_bigendian`` are honoured; points
  with a NaN or infinite coordinate are dropped;
* the intrinsics from ``sensor_msgs/CameraInfo`` (its first message) or an intrinsics file
  (:func:`lsq_calib.lens.read_lens`), with its distortion model (:func:`lens_from_info`); a
  distorted or fisheye camera's images are undistorted as they are read (:mod:`lsq_calib.lens`);
* optional LiDAR poses from a ``nav_msgs/Odometry`` topic or ``/tf`` (:func:`_read_poses`),
  interpolated to the scan stamps (linear in position, slerp in rotation); without them the
  pipeline runs its LiDAR odometry;
* ``/tf_static`` (``tf2_msgs/TFMessage``): the transform between the image's and the cloud's
  ``frame_id`` becomes the initial guess ``T_cam_lidar_init`` (``--init auto``), and the one
  between the odometry's ``child_frame_id`` and the LiDAR frame maps its poses to the LiDAR.

Topics are found by type when the bag has exactly one of each kind; otherwise they must be
named (:class:`BagOptions`). Stamps are the messages' ``header.stamp``.

Pairing: each scan is paired with the image nearest in stamp, within
:attr:`BagOptions.pair_tolerance_ms`, one image per scan (the nearer scan wins an image two
scans want). Images and scans without a partner are dropped, and the counts logged and kept in
``bag.json``. Frame ``k`` has the ``k``-th paired scan's stamp.

How it is read: the bag is written once into the generic folder format
(:mod:`lsq_calib.datasets.folder`) by :func:`extract_bag`, in a cache folder
(``$LSQ_CALIB_CACHE/rosbag/<key>`` or ``~/.cache/lsq_calib/rosbag/<key>``, the key made of the
bag's files, sizes and times and the options), and read from there; ``lsq-calib convert``
writes the same folder where the user asks. Besides the folder format it holds ``bag.json``
(topics, counts, stamps) and, where the cloud has per-point times, ``scan_times/NNNNNN.npy``
(float64 seconds relative to the scan's stamp; the folder reader does not read them).
"""
from __future__ import annotations

import hashlib
import importlib
import json
import logging
import os
import shutil
import struct
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..lens import MODEL_COEFFICIENTS, Lens, lens_to_dict, read_lens

log = logging.getLogger(__name__)

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
POINTS_TYPE = "sensor_msgs/msg/PointCloud2"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"

#: ``sensor_msgs/Image`` encodings read: name -> (channels, numpy dtype, channel order)
IMAGE_ENCODINGS: dict[str, tuple[int, str, str]] = {
    "mono8": (1, "u1", "grey"), "8uc1": (1, "u1", "grey"),
    "mono16": (1, "u2", "grey"), "16uc1": (1, "u2", "grey"),
    "rgb8": (3, "u1", "rgb"), "bgr8": (3, "u1", "bgr"), "8uc3": (3, "u1", "bgr"),
    "rgba8": (4, "u1", "rgba"), "bgra8": (4, "u1", "bgra"),
    "rgb16": (3, "u2", "rgb"), "bgr16": (3, "u2", "bgr"),
    "bayer_rggb8": (1, "u1", "bayer_rggb"), "bayer_bggr8": (1, "u1", "bayer_bggr"),
    "bayer_gbrg8": (1, "u1", "bayer_gbrg"), "bayer_grbg8": (1, "u1", "bayer_grbg"),
}

#: OpenCV's demosaicing code of each Bayer pattern (OpenCV names a pattern by its second row:
#: RGGB is ``BayerBG``, as cv_bridge maps them; checked on a mosaicked image in the tests)
_BAYER_CODES = {"bayer_rggb": "COLOR_BayerBG2RGB", "bayer_bggr": "COLOR_BayerRG2RGB",
                "bayer_gbrg": "COLOR_BayerGR2RGB", "bayer_grbg": "COLOR_BayerGB2RGB"}

#: ``sensor_msgs/PointField`` datatypes
_POINT_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_TIME_FIELDS = ("time", "t", "timestamp")
_INTENSITY_FIELDS = ("intensity", "intensities", "reflectivity", "i")

#: bump when what :func:`extract_bag` writes changes: cached extractions are then rebuilt
EXTRACT_VERSION = 1
MANIFEST = "bag.json"


@dataclass(frozen=True)
class BagOptions:
    """What to read from a bag.

    Attributes
    ----------
    image_topic, points_topic : the image (``Image`` or ``CompressedImage``) and
        ``PointCloud2`` topics; ``None``: the bag's only topic of that type.
    info_topic : the ``CameraInfo`` topic; ``None``: the bag's only one, or the one beside the
        image topic (``<namespace>/camera_info``) when there are several.
    poses_topic : a ``nav_msgs/Odometry`` topic, or ``/tf``, with the poses of the LiDAR (or of
        a frame ``/tf_static`` ties to it); ``None``: no poses (LiDAR odometry runs).
    intrinsics : an intrinsics file used instead of ``CameraInfo``.
    pair_tolerance_ms : an image and a scan further apart in stamp are not paired.
    """

    image_topic: str | None = None
    points_topic: str | None = None
    info_topic: str | None = None
    poses_topic: str | None = None
    intrinsics: Path | None = None
    pair_tolerance_ms: float = 20.0


# ------------------------------------------------------------------------------ opening
def _bag_paths(bag: Path) -> list[Path]:
    """What ``AnyReader`` opens: a ROS 1 ``.bag`` file, a ROS 2 bag folder (a ``.db3`` or
    ``.mcap`` file inside one stands for its folder), or a bare ``.mcap`` file."""
    if not bag.exists():
        raise InputError(bag, "bag not found (a ROS 1 .bag file or a ROS 2 bag folder with metadata.yaml)")
    if bag.is_file() and bag.suffix in (".db3", ".mcap") and (bag.parent / "metadata.yaml").is_file():
        bag = bag.parent
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise InputError(bag, "not a ROS 2 bag folder (no metadata.yaml)")
    if bag.is_file() and bag.suffix not in (".bag", ".mcap"):
        raise InputError(bag, f"not a bag: a ROS 1 bag ends in .bag, a ROS 2 bag is a folder or an .mcap file "
                         f"(got '{bag.suffix}')")
    return [bag]


class _Bag:
    """An open bag: its reader, its topics and types, and stamps peeked from raw messages."""

    def __init__(self, path: Path) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = path
        paths = _bag_paths(path)
        try:
            self.reader = AnyReader(paths, default_typestore=get_typestore(Stores.LATEST))
            self.reader.open()
        except Exception as exc:  # AnyReaderError, and the per-format readers' own error classes
            raise InputError(path, f"cannot open bag ({exc.__class__.__name__}: {exc})") from None
        self.topics: dict[str, str] = {c.topic: c.msgtype for c in self.reader.connections}

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> _Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connections(self, topic: str) -> list[Any]:
        return [c for c in self.reader.connections if c.topic == topic]

    def raw(self, topic: str) -> Iterator[tuple[Any, bytes]]:
        """``(connection, raw bytes)`` of every message of ``topic``; a damaged bag is an
        :class:`InputError` naming it and the topic."""
        messages = self.reader.messages(connections=self.connections(topic))
        while True:
            try:
                conn, _, raw = next(messages)
            except StopIteration:
                return
            except Exception as exc:
                raise InputError(self.path, f"{topic}: cannot read the bag ({exc.__class__.__name__}: {exc})") from None
            yield conn, raw

    def messages(self, topic: str) -> Iterator[Any]:
        for conn, raw in self.raw(topic):
            yield self.deserialize(raw, conn.msgtype, topic)

    def deserialize(self, raw: bytes, msgtype: str, topic: str) -> Any:
        try:
            return self.reader.deserialize(raw, msgtype)
        except Exception as exc:
            raise InputError(self.path, f"{topic}: cannot decode a {msgtype} message ({exc})") from None

    def header_stamp(self, raw: bytes) -> float:
        """``header.stamp`` (s) of a raw message that starts with a ``std_msgs/Header``, without
        deserialising it (ROS 1: seq, sec, nsec; CDR: 4 bytes encapsulation, sec, nanosec)."""
        if self.reader.is2:
            endian = "<" if raw[1] == 1 else ">"
            sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
        else:
            sec, nsec = struct.unpack_from("<II", raw, 4)
        return sec + nsec * 1e-9


def stamp_seconds(header: Any) -> float:
    """``header.stamp`` in seconds (ROS 1 and ROS 2 alike: ``rosbags`` gives ``sec, nanosec``)."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def _field(msg: Any, *names: str) -> Any:
    """The first of ``names`` the message has (ROS 1 ``K``, ROS 2 ``k``)."""
    for name in names:
        if hasattr(msg, name):
            return getattr(msg, name)
    raise AttributeError(names[0])


def choose_topic(bag: Path, topics: dict[str, str], types: tuple[str, ...], given: str | None, what: str,
                 option: str) -> str:
    """The topic of one of ``types``: ``given`` (checked), else the bag's only one.

    Raises :class:`InputError` naming the bag: the given topic is missing or of another type,
    or there are none or several candidates (listed).
    """
    short = " or ".join(t.replace("/msg/", "/") for t in types)
    candidates = sorted(t for t, ty in topics.items() if ty in types)
    if given is not None:
        if given not in topics:
            listed = ", ".join(candidates) or "none"
            raise InputError(bag, f"no topic {given} in the bag ({what} topics there: {listed})")
        if topics[given] not in types:
            raise InputError(bag, f"topic {given} is {topics[given].replace('/msg/', '/')}, not {short}")
        return given
    if not candidates:
        raise InputError(bag, f"no {what} topic ({short}) in the bag")
    if len(candidates) > 1:
        raise InputError(bag, f"{len(candidates)} {what} topics ({', '.join(candidates)}): choose one with {option}")
    return candidates[0]


# ------------------------------------------------------------------------------ decoding
def decode_image(msg: Any, where: str) -> np.ndarray:
    """A ``sensor_msgs/Image`` as stored: uint8 or uint16, (H, W) grey or (H, W, 3) RGB (Bayer
    mosaics demosaicked by OpenCV).

    ``where`` names the bag and topic in errors (:class:`InputError`).
    """
    encoding = str(msg.encoding).lower()
    if encoding not in IMAGE_ENCODINGS:
        raise InputError(where, f"image encoding '{msg.encoding}' is not read "
                         f"(read: {', '.join(k for k in IMAGE_ENCODINGS if not k[0].isdigit())}, 8UC1, 8UC3, "
                         "16UC1)")
    channels, kind, order = IMAGE_ENCODINGS[encoding]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    if h <= 0 or w <= 0 or step < row or data.size < h * step:
        raise InputError(where, f"image of {w}x{h} {msg.encoding} with step {step} needs {h * step} bytes, has {data.size}")
    pixels = data[: h * step].reshape(h, step)[:, :row].copy().view(dtype).reshape(h, w, channels)
    pixels = pixels.astype(dtype.newbyteorder("="))
    if order == "grey":
        return pixels[:, :, 0]
    if order in _BAYER_CODES:
        import cv2

        return cv2.cvtColor(np.ascontiguousarray(pixels[:, :, 0]), getattr(cv2, _BAYER_CODES[order]))
    if order in ("bgr", "bgra"):
        pixels = pixels[:, :, [2, 1, 0]]
    return np.ascontiguousarray(pixels[:, :, :3])


def decode_compressed_image(msg: Any, where: str) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` decoded by OpenCV: (H, W) grey or (H, W, 3) RGB."""
    import cv2

    img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8).ravel(), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(where, f"cannot decode a compressed image (format '{msg.format}')")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def decode_pointcloud2(msg: Any, where: str, stamp: float | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """A ``sensor_msgs/PointCloud2`` -> ``(points, times)``.

    Returns
    -------
    points : (M, 4) float32 x, y, z (m), intensity (0 without an intensity field); points with
        a non-finite coordinate are dropped.
    times : (M,) float64 seconds relative to ``stamp`` (the message's header stamp when
        ``None``) from the field ``time``, ``t`` or ``timestamp``, or ``None`` without one.
        Integer fields are taken as nanoseconds, float fields as seconds unless above 1e12 (then
        nanoseconds); times above 1e6 s are absolute and have the stamp subtracted.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        raise InputError(where, f"PointCloud2 lacks the field(s) {', '.join(missing)} "
                         f"(has: {', '.join(fields) or 'none'})")
    endian = ">" if msg.is_bigendian else "<"
    wanted = ["x", "y", "z"]
    wanted += [n for n in _INTENSITY_FIELDS if n in fields][:1]
    wanted += [n for n in _TIME_FIELDS if n in fields][:1]
    formats = []
    for name in wanted:
        f = fields[name]
        if f.datatype not in _POINT_DATATYPES:
            raise InputError(where, f"PointCloud2 field '{name}' has unknown datatype {f.datatype}")
        formats.append(endian + _POINT_DATATYPES[f.datatype])
    point_step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    dtype = np.dtype({"names": wanted, "formats": formats, "offsets": [int(fields[n].offset) for n in wanted],
                      "itemsize": point_step})
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    row_step = int(msg.row_step) or width * point_step
    if point_step < dtype.itemsize or max(int(fields[n].offset) + np.dtype(fmt).itemsize
                                          for n, fmt in zip(wanted, formats)) > point_step:
        raise InputError(where, f"PointCloud2 fields do not fit in point_step {point_step}")
    if height and data.size < (height - 1) * row_step + width * point_step:
        raise InputError(where, f"PointCloud2 of {width}x{height} points needs more bytes than its {data.size}")
    rows = [data[r * row_step: r * row_step + width * point_step] for r in range(height)]
    buf = np.concatenate(rows) if len(rows) != 1 else rows[0]
    cloud = np.frombuffer(buf.tobytes(), dtype=dtype, count=width * height)
    points = np.zeros((len(cloud), 4), np.float32)
    for j, name in enumerate(wanted[:3]):
        points[:, j] = cloud[name]
    if len(wanted) > 3 and wanted[3] in _INTENSITY_FIELDS:
        points[:, 3] = cloud[wanted[3]]
    times = None
    time_name = next((n for n in wanted if n in _TIME_FIELDS), None)
    if time_name is not None:
        raw = cloud[time_name].astype(np.float64)
        size = float(np.nanmedian(np.abs(raw))) if raw.size else 0.0
        nanoseconds = cloud[time_name].dtype.kind in "iu" or size > 1e12
        times = raw * 1e-9 if nanoseconds else raw
        if size * (1e-9 if nanoseconds else 1.0) > 1e6:  # absolute times
            times = times - (stamp_seconds(msg.header) if stamp is None else stamp)
    finite = np.all(np.isfinite(points[:, :3]), axis=1)
    if not finite.all():
        points = points[finite]
        times = None if times is None else times[finite]
    return points, times


def lens_from_info(msg: Any, where: str, rectified: bool = False) -> Lens:
    """The :class:`~lsq_calib.lens.Lens` of a ``sensor_msgs/CameraInfo``.

    ``rectified`` (:func:`is_rectified_topic`): the images are already rectified, so the
    intrinsics are ``P[:, :3]`` and there is no distortion. Otherwise ``K``, ``D`` and
    ``distortion_model``: ``plumb_bob``, ``rational_polynomial`` or ``equidistant``
    (:mod:`lsq_calib.lens`; a ``D`` of zeros is a pinhole whatever the model). Another model, or
    a ``D`` of the wrong length, is an :class:`InputError`.
    """
    K = np.asarray(_field(msg, "k", "K"), dtype=float).ravel()
    P = np.asarray(_field(msg, "p", "P"), dtype=float).ravel()
    D = np.asarray(_field(msg, "d", "D"), dtype=float).ravel()
    model = str(msg.distortion_model)
    width, height = int(msg.width), int(msg.height)
    if rectified:
        if P.size != 12 or P[0] == 0:
            raise InputError(where, "CameraInfo of a rectified image topic has no projection matrix P")
        return Lens.from_K(P.reshape(3, 4)[:, :3], width, height, source=where)
    if K.size != 9 or K[0] == 0:
        raise InputError(where, "CameraInfo has no intrinsic matrix K (all zero: an uncalibrated camera)")
    if D.size == 0 or not np.any(D):
        return Lens.from_K(K.reshape(3, 3), width, height, source=where)
    if model not in MODEL_COEFFICIENTS:
        raise InputError(where, f"CameraInfo has the unknown distortion model '{model}' "
                         f"(known: {', '.join(MODEL_COEFFICIENTS)})")
    return Lens.from_K(K.reshape(3, 3), width, height, model, D, source=where)


def transform_from(translation: Any, rotation: Any) -> np.ndarray:
    """4x4 from a ``geometry_msgs`` translation / position (x, y, z) and quaternion (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=float)
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"bad quaternion {q.tolist()}")
    T[:3, :3] = Rotation.from_quat(q).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def _frame(name: str) -> str:
    return str(name).lstrip("/")


class StaticTransforms:
    """The ``/tf_static`` tree: ``T_parent_child`` edges, looked up in either direction."""

    def __init__(self) -> None:
        self.edges: dict[str, dict[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        parent, child = _frame(parent), _frame(child)
        self.edges.setdefault(parent, {})[child] = T_parent_child
        self.edges.setdefault(child, {})[parent] = np.linalg.inv(T_parent_child)

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_source`` (maps points in ``source`` into ``target``), or ``None``."""
        target, source = _frame(target), _frame(source)
        if target == source:
            return np.eye(4)
        # breadth-first from target: T_target_frame for every frame reached
        reached = {target: np.eye(4)}
        queue = [target]
        while queue:
            frame = queue.pop(0)
            for nxt, T_frame_nxt in self.edges.get(frame, {}).items():
                if nxt not in reached:
                    reached[nxt] = reached[frame] @ T_frame_nxt
                    if nxt == source:
                        return reached[nxt]
                    queue.append(nxt)
        return None


def read_static_transforms(bag: _Bag) -> StaticTransforms:
    tf = StaticTransforms()
    for topic, msgtype in bag.topics.items():
        if msgtype != TF_TYPE or not topic.rstrip("/").endswith("tf_static"):
            continue
        for msg in bag.messages(topic):
            for t in msg.transforms:
                try:
                    tf.add(t.header.frame_id, t.child_frame_id, transform_from(t.transform.translation, t.transform.rotation))
                except ValueError as exc:
                    raise InputError(bag.path, f"{topic}: {t.header.frame_id} -> {t.child_frame_id}: {exc}") from None
    return tf


def interpolate_poses(stamps: np.ndarray, T_world: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) at stamps ``at`` (s) from poses ``T_world`` (M, 4, 4) at sorted ``stamps``:
    linear in translation, slerp in rotation; ``at`` must lie within ``stamps``."""
    from scipy.spatial.transform import Rotation, Slerp

    out = np.tile(np.eye(4), (len(at), 1, 1))
    if len(stamps) == 1:
        out[:] = T_world[0]
        return out
    out[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(T_world[:, :3, :3]))(at).as_matrix()
    for j in range(3):
        out[:, j, 3] = np.interp(at, stamps, T_world[:, j, 3])
    return out


# ------------------------------------------------------------------------------ pairing
def pair_stamps(image_stamps: np.ndarray, scan_stamps: np.ndarray, tolerance_s: float) -> list[tuple[int, int]]:
    """``(image index, scan index)`` pairs, in scan stamp order: each scan's nearest image within
    ``tolerance_s``, one scan per image (the nearest of the scans that want it)."""
    image_stamps = np.asarray(image_stamps, float)
    order = np.argsort(image_stamps)
    sorted_stamps = image_stamps[order]
    best: dict[int, tuple[float, int]] = {}
    for j, t in enumerate(np.asarray(scan_stamps, float)):
        if not len(sorted_stamps):
            break
        k = int(np.searchsorted(sorted_stamps, t))
        near = [c for c in (k - 1, k) if 0 <= c < len(sorted_stamps)]
        c = min(near, key=lambda c: abs(sorted_stamps[c] - t))
        dt = abs(sorted_stamps[c] - t)
        i = int(order[c])
        if dt <= tolerance_s and (i not in best or dt < best[i][0]):
            best[i] = (dt, j)
    scan_stamps = np.asarray(scan_stamps, float)
    return sorted(((i, j) for i, (_, j) in best.items()), key=lambda p: (scan_stamps[p[1]], p[1]))


# ------------------------------------------------------------------------------ extraction
def _stamps(bag: _Bag, topic: str) -> list[float]:
    """Header stamps of every message of ``topic``, peeked; checked against a full decode of
    the first message (a mismatch falls back to decoding them all)."""
    stamps, first = [], None
    for conn, raw in bag.raw(topic):
        if first is None:
            first = stamp_seconds(bag.deserialize(raw, conn.msgtype, topic).header)
            if abs(bag.header_stamp(raw) - first) > 1e-9:
                return [stamp_seconds(m.header) for m in bag.messages(topic)]
        stamps.append(bag.header_stamp(raw))
    return stamps


def _write_image(path: Path, img: np.ndarray) -> None:
    import cv2

    out = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), out):
        raise InputError(path, "cannot write image")


def _read_poses(bag: _Bag, topic: str, lidar_frame: str, tf: StaticTransforms) -> tuple[np.ndarray, np.ndarray, str]:
    """``(stamps (M,), T_world_lidar (M, 4, 4), source)`` of a poses topic, sorted by stamp.

    ``nav_msgs/Odometry``: the pose of ``child_frame_id`` in ``header.frame_id``.
    ``tf2_msgs/TFMessage`` (``/tf``): the one transform ``parent -> child`` whose child is the
    LiDAR frame or tied to it by ``/tf_static`` (``odom -> base_link``), ``parent`` the world.
    Either way the child is moved to the LiDAR frame through ``/tf_static``.
    """
    where = f"{bag.path}: {topic}"
    series: dict[tuple[str, str], list[tuple[float, np.ndarray]]] = {}
    kind = bag.topics[topic]
    for msg in bag.messages(topic):
        if kind == ODOMETRY_TYPE:
            items = [(_frame(msg.header.frame_id), _frame(msg.child_frame_id), stamp_seconds(msg.header),
                      msg.pose.pose.position, msg.pose.pose.orientation)]
        else:
            items = [(_frame(t.header.frame_id), _frame(t.child_frame_id), stamp_seconds(t.header),
                      t.transform.translation, t.transform.rotation) for t in msg.transforms]
        for parent, child, stamp, position, orientation in items:
            try:
                series.setdefault((parent, child), []).append((stamp, transform_from(position, orientation)))
            except ValueError as exc:
                raise InputError(where, f"pose of '{child}' at {stamp:.6f} s: {exc}") from None
    if not series:
        raise InputError(where, "the poses topic has no messages")
    if kind == ODOMETRY_TYPE:
        if len({child for _, child in series}) > 1:
            raise InputError(where, f"odometry of several frames ({', '.join(sorted({c for _, c in series}))})")
        candidates = list(series)
    else:
        candidates = [edge for edge in series if edge[1] == lidar_frame or tf.lookup(edge[1], lidar_frame) is not None]
        if len(candidates) != 1:
            listed = ", ".join(f"{p} -> {c}" for p, c in sorted(series))
            problem = "none" if not candidates else "several"
            raise InputError(where, f"{problem} of its transforms ({listed}) end in the LiDAR frame '{lidar_frame}' "
                             "or a frame /tf_static ties to it")
    parent, child = candidates[0]
    T_child_lidar = np.eye(4)
    if child and child != lidar_frame:
        found = tf.lookup(child, lidar_frame)
        if found is None:
            raise InputError(where, f"odometry of frame '{child}', scans in '{lidar_frame}', and /tf_static does not "
                             "relate them")
        T_child_lidar = found
    stamps = np.array([stamp for stamp, _ in series[(parent, child)]])
    poses = np.stack([T for _, T in series[(parent, child)]])
    unique, order = np.unique(stamps, return_index=True)  # sorted, a repeated stamp once
    T = poses[order] @ T_child_lidar
    via = f" via /tf_static {child} -> {lidar_frame}" if child and child != lidar_frame else ""
    what = "nav_msgs/Odometry" if kind == ODOMETRY_TYPE else f"tf {parent} -> {child}"
    return unique, T, f"{topic} ({what}{via}, interpolated to the scan stamps)"


def extract_bag(bag: str | Path, out: str | Path, options: BagOptions = BagOptions(), force: bool = False) -> dict[str, Any]:
    """Write the paired frames of a bag into the folder format (module docstring) in ``out``.

    ``out`` must be absent or empty unless ``force`` (then its folder-format files are replaced).
    Returns the manifest written to ``out/bag.json``.

    Raises
    ------
    InputError
        Naming the bag (and topic): it cannot be opened, a topic is missing or ambiguous, a
        message cannot be decoded, no CameraInfo and no intrinsics file, stamps never pair,
        image sizes differ from the intrinsics.
    ConfigError
        A pairing tolerance that is not positive.
    """
    from .io import write_poses_txt

    bag_path, out = Path(bag).expanduser(), Path(out)
    if not options.pair_tolerance_ms > 0:
        raise ConfigError(f"--pair-tolerance-ms must be positive, got {options.pair_tolerance_ms}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise InputError(out, "output folder exists and is not empty; choose another or pass --force")
    with _Bag(bag_path) as opened:
        image_topic = choose_topic(bag_path, opened.topics, (IMAGE_TYPE, COMPRESSED_TYPE), options.image_topic,
                                   "image", "--image-topic")
        points_topic = choose_topic(bag_path, opened.topics, (POINTS_TYPE,), options.points_topic, "point cloud",
                                    "--points-topic")
        camera, camera_model = _bag_camera(opened, image_topic, options)
        tf = read_static_transforms(opened)

        image_stamps = np.asarray(_stamps(opened, image_topic))
        scan_stamps = np.asarray(_stamps(opened, points_topic))
        if not len(image_stamps) or not len(scan_stamps):
            empty = image_topic if not len(image_stamps) else points_topic
            raise InputError(bag_path, f"{empty}: no messages")
        tol = options.pair_tolerance_ms * 1e-3
        pairs = pair_stamps(image_stamps, scan_stamps, tol)
        if not pairs:
            gap = min(float(np.min(np.abs(image_stamps - t))) for t in scan_stamps)
            raise InputError(bag_path, f"{image_topic} and {points_topic} never pair within {options.pair_tolerance_ms:g} ms "
                             f"(the nearest image and scan are {gap * 1e3:.1f} ms apart; see --pair-tolerance-ms)")
        dropped = {"images_unpaired": len(image_stamps) - len(pairs), "scans_unpaired": len(scan_stamps) - len(pairs)}

        # the frames: decode only the paired messages, written at once (memory stays flat)
        image_of_scan = {j: i for i, j in pairs}
        wanted_images = {i for i, _ in pairs}
        with_times: set[int] = set()
        written: set[int] = set()
        lidar_frame = camera_frame = ""
        tmp = Path(tempfile.mkdtemp(prefix=".lsq_calib_bag_", dir=out.parent if out.parent.exists() else None))
        try:
            stage = tmp / "stage"
            for sub in ("images", "scans", "scan_times"):
                (stage / sub).mkdir(parents=True)
            where_img, where_pts = f"{bag_path}: {image_topic}", f"{bag_path}: {points_topic}"
            for k, (conn, raw) in enumerate(opened.raw(image_topic)):
                if k not in wanted_images:
                    continue
                msg = opened.deserialize(raw, conn.msgtype, image_topic)
                camera_frame = camera_frame or _frame(msg.header.frame_id)
                img = (decode_compressed_image(msg, where_img) if conn.msgtype == COMPRESSED_TYPE
                       else decode_image(msg, where_img))
                if img.shape[:2] != camera.shape:
                    raise InputError(where_img, f"image at {image_stamps[k]:.6f} s is {img.shape[1]}x{img.shape[0]} "
                                     f"but the intrinsics say {camera.width}x{camera.height}")
                _write_image(stage / "images" / f"{k}.png", img)
            empty_scans = 0
            for j, (conn, raw) in enumerate(opened.raw(points_topic)):
                if j not in image_of_scan:
                    continue
                msg = opened.deserialize(raw, conn.msgtype, points_topic)
                lidar_frame = lidar_frame or _frame(msg.header.frame_id)
                points, times = decode_pointcloud2(msg, where_pts, scan_stamps[j])
                if not len(points):
                    empty_scans += 1
                    continue
                points.astype(np.float32).tofile(stage / "scans" / f"{j}.bin")
                written.add(j)
                if times is not None:
                    np.save(stage / "scan_times" / f"{j}.npy", times)
                    with_times.add(j)
            if empty_scans:
                dropped["scans_empty"] = empty_scans
            kept = [(i, j) for i, j in pairs if j in written]

            pose_source, T_world_lidar = "none", None
            if options.poses_topic is not None:
                choose_topic(bag_path, opened.topics, (ODOMETRY_TYPE, TF_TYPE), options.poses_topic, "poses",
                             "--poses-topic")
                pose_stamps, T_pose, pose_source = _read_poses(opened, options.poses_topic, lidar_frame, tf)
                inside = [(i, j) for i, j in kept
                          if pose_stamps[0] - 1e-6 <= scan_stamps[j] <= pose_stamps[-1] + 1e-6]
                if len(inside) < len(kept):
                    dropped["scans_outside_poses"] = len(kept) - len(inside)
                kept = inside
                if kept:
                    at = np.clip([scan_stamps[j] for _, j in kept], pose_stamps[0], pose_stamps[-1])
                    T_world_lidar = interpolate_poses(pose_stamps, T_pose, at)
            if not kept:
                raise InputError(bag_path, f"no frame left of {len(pairs)} pairs (dropped "
                                 f"{describe_dropped({'dropped': dropped, 'pair_tolerance_ms': options.pair_tolerance_ms})})")

            for sub in ("images", "scans", "scan_times"):
                (tmp / sub).mkdir()
            for n, (i, j) in enumerate(kept):
                (stage / "images" / f"{i}.png").rename(tmp / "images" / f"{n:06d}.png")
                (stage / "scans" / f"{j}.bin").rename(tmp / "scans" / f"{n:06d}.bin")
                if j in with_times:
                    (stage / "scan_times" / f"{j}.npy").rename(tmp / "scan_times" / f"{n:06d}.npy")
            if not any((tmp / "scan_times").iterdir()):
                (tmp / "scan_times").rmdir()
            frames = kept
            _write_intrinsics(tmp / "intrinsics.yaml", camera)
            np.savetxt(tmp / "timestamps.txt", [scan_stamps[j] for _, j in frames], fmt="%.9f")
            if T_world_lidar is not None:
                write_poses_txt(tmp / "poses.txt", T_world_lidar)
            T_cam_lidar = tf.lookup(camera_frame, lidar_frame) if camera_frame and lidar_frame else None
            if T_cam_lidar is not None and camera_frame != lidar_frame:
                _write_matrix(tmp / "extrinsic_init.yaml", T_cam_lidar,
                              f"T_cam_lidar from /tf_static: {camera_frame} <- {lidar_frame}")
            manifest = {
                "format": EXTRACT_VERSION,
                "bag": str(bag_path.resolve()),
                "image_topic": image_topic,
                "image_type": opened.topics[image_topic].replace("/msg/", "/"),
                "points_topic": points_topic,
                "intrinsics": str(options.intrinsics) if options.intrinsics else options.info_topic or _info_topic_name(opened, image_topic),
                "distortion_model": camera_model,
                "camera_frame": camera_frame,
                "lidar_frame": lidar_frame,
                "pose_source": pose_source,
                "extrinsic_init": "/tf_static" if (tmp / "extrinsic_init.yaml").exists() else None,
                "pair_tolerance_ms": options.pair_tolerance_ms,
                "messages": {"images": len(image_stamps), "scans": len(scan_stamps)},
                "frames": len(frames),
                "dropped": dropped,
                "point_times": (tmp / "scan_times").is_dir(),
                "stamps": [{"image": float(image_stamps[i]), "scan": float(scan_stamps[j])} for i, j in frames],
            }
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
            _replace_folder(tmp, out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    log.info("bag %s: %d frames from %s and %s (%d images, %d scans; dropped: %s)", bag_path, len(frames),
             image_topic, points_topic, len(image_stamps), len(scan_stamps), describe_dropped(manifest))
    return manifest


def describe_dropped(manifest: dict[str, Any]) -> str:
    """The frames a bag's extraction dropped, in words (``"none"`` when it dropped none)."""
    tol = f"{manifest['pair_tolerance_ms']:g} ms"
    words = {"images_unpaired": ("image", f"without a scan within {tol}"),
             "scans_unpaired": ("scan", f"without an image within {tol}"),
             "scans_empty": ("scan", "without a finite point"),
             "scans_outside_poses": ("scan", "outside the poses' time span")}
    parts = [f"{n} {words[k][0]}{'s' if n != 1 else ''} {words[k][1]}" for k, n in manifest["dropped"].items() if n]
    return ", ".join(parts) or "none"


def _info_topic_name(bag: _Bag, image_topic: str) -> str | None:
    """The bag's only CameraInfo topic, else the nearest ``<namespace>/camera_info`` above the
    image topic (``/cam/image_raw/compressed`` -> ``/cam/image_raw/camera_info``, ``/cam/camera_info``)."""
    infos = sorted(t for t, ty in bag.topics.items() if ty == INFO_TYPE)
    if len(infos) == 1:
        return infos[0]
    parts = image_topic.rstrip("/").split("/")
    for end in range(len(parts) - 1, 0, -1):
        beside = "/".join(parts[:end]) + "/camera_info"
        if beside in infos:
            return beside
    return None


def _bag_camera(bag: _Bag, image_topic: str, options: BagOptions) -> tuple[Lens, str | None]:
    """The recorded camera and its CameraInfo distortion model (``None`` from an intrinsics file)."""
    if options.intrinsics is not None:
        return read_lens(options.intrinsics), None
    if options.info_topic is not None:
        topic = choose_topic(bag.path, bag.topics, (INFO_TYPE,), options.info_topic, "camera info", "--info-topic")
    else:
        infos = sorted(t for t, ty in bag.topics.items() if ty == INFO_TYPE)
        if not infos:
            raise InputError(bag.path, "no sensor_msgs/CameraInfo topic: give the intrinsics with --intrinsics FILE")
        found = _info_topic_name(bag, image_topic)
        if found is None:
            raise InputError(bag.path, f"{len(infos)} camera info topics ({', '.join(infos)}): choose one with --info-topic")
        topic = found
    msg = next(bag.messages(topic), None)
    if msg is None:
        raise InputError(bag.path, f"{topic}: no CameraInfo message")
    return lens_from_info(msg, f"{bag.path}: {topic}", rectified=is_rectified_topic(image_topic)), str(msg.distortion_model)


def is_rectified_topic(topic: str) -> bool:
    """The image topic carries rectified images: a name part starts with ``image_rect``
    (``/cam/image_rect``, ``/cam/image_rect_color/compressed``), as ROS ``image_proc`` names them."""
    return any(part.startswith("image_rect") for part in topic.split("/"))


def _write_intrinsics(path: Path, lens: Lens) -> None:
    import yaml

    path.write_text(yaml.safe_dump(lens_to_dict(lens), sort_keys=False))


def _write_matrix(path: Path, T: np.ndarray, comment: str) -> None:
    rows = "\n".join(f"  - [{', '.join(f'{v:.12g}' for v in row)}]" for row in np.asarray(T, float))
    path.write_text(f"# {comment}\nT_cam_lidar:\n{rows}\n")


def _replace_folder(src: Path, out: Path) -> None:
    """Move the files of ``src`` into ``out`` (created), replacing what ``out`` has of them."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("images", "scans", "scan_times", "intrinsics.yaml", "timestamps.txt", "poses.txt",
                 "extrinsic_init.yaml", MANIFEST):
        target = out / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()
        if (src / name).exists():
            shutil.move(str(src / name), str(target))


# ------------------------------------------------------------------------------ the dataset
def rosbag_cache_root() -> Path:
    """``$LSQ_CALIB_CACHE/rosbag`` or ``~/.cache/lsq_calib/rosbag``."""
    base = os.environ.get("LSQ_CALIB_CACHE")
    return (Path(base).expanduser() if base else Path.home() / ".cache" / "lsq_calib") / "rosbag"


def _files(paths: Iterable[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        out.extend(sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p])
    return out


def cache_key(bag: Path, options: BagOptions) -> str:
    """16 hex digits from the bag's files (names, sizes, times), the options and the format."""
    files = [[str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns] for f in _files(_bag_paths(bag))]
    intr = options.intrinsics
    extra = [str(intr.resolve()), intr.stat().st_mtime_ns] if intr is not None and intr.is_file() else None
    opts = {k: str(v) if isinstance(v, Path) else v for k, v in asdict(options).items()}
    text = json.dumps({"format": EXTRACT_VERSION, "files": files, "options": opts, "intrinsics": extra}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _extract_into_cache(bag: Path, folder: Path, options: BagOptions) -> dict[str, Any]:
    """:func:`extract_bag` into a sibling of ``folder``, then renamed to it: a reader never sees
    a half-written extraction, and of two processes extracting the same bag one wins."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        manifest = extract_bag(bag, staging, options, force=True)
        if folder.exists() and not (folder / MANIFEST).is_file():
            shutil.rmtree(folder, ignore_errors=True)  # left by an interrupted older version
        try:
            staging.rename(folder)
        except OSError:  # another process renamed its extraction first: use that one
            if not (folder / MANIFEST).is_file():
                raise
            manifest = json.loads((folder / MANIFEST).read_text())
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return manifest


def load_rosbag(bag: str | Path, options: BagOptions = BagOptions(), frames: slice | str | None = None,
                cache_dir: str | Path | None = None) -> Any:
    """Open a ROS bag as a :class:`~lsq_calib.datasets.base.Sequence` (module docstring).

    The bag is extracted once into ``cache_dir`` (default :func:`rosbag_cache_root`) under a
    key of the bag's files and the options, and read from there with the folder reader. The
    sequence is named ``rosbag/<bag name>``; its poses, when a poses topic is given, come from
    it; ``T_cam_lidar_init`` from ``/tf_static`` when it relates the two frames.

    Raises :class:`InputError` as :func:`extract_bag` does. A distorted camera's frames are
    stored as recorded (with the distortion in ``intrinsics.yaml``) and undistorted as read.
    """
    # the folder reader and the adaptors it imports are not type-checked yet (setup.cfg [mypy]):
    # imported by name, so that checking this module does not check them
    load_folder = importlib.import_module(f"{__package__}.folder").load_folder
    bag = Path(bag).expanduser()
    folder = Path(cache_dir or rosbag_cache_root()) / f"{bag.stem or bag.name}-{cache_key(bag, options)}"
    manifest_path = folder / MANIFEST
    if manifest_path.is_file():
        manifest = json.loads(manifest_path.read_text())
        log.info("bag %s: reusing its extraction in %s", bag, folder)
    else:
        manifest = _extract_into_cache(bag, folder, options)
    if any(manifest["dropped"].values()):
        log.warning("bag %s: %d frames; dropped %s", bag, manifest["frames"], describe_dropped(manifest))
    sequence = load_folder(folder)
    sequence = replace(sequence, name=f"rosbag/{bag.name}", pose_source=manifest["pose_source"])
    if frames is not None:
        sequence = sequence.select(frames)
    return sequence
