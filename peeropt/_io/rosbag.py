"""Recordings from ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and MCAP files, through `rosbags`.

An image topic (`sensor_msgs/Image` or `sensor_msgs/CompressedImage`) gives the images and their stamps
(`header.stamp`); the camera poses come from a pose topic (`geometry_msgs/PoseStamped`,
`PoseWithCovarianceStamped`, `TransformStamped` or `nav_msgs/Odometry`) or from TF (`/tf`, `/tf_static`), and
are interpolated in SE(3) (linear translation, quaternion slerp) to each image's stamp; the intrinsics come from
`sensor_msgs/CameraInfo` (images with lens distortion are undistorted on load, keeping K).

Frames (docs/ros_bags.md): ROS's camera *optical* frame (REP 103: x right, y down, z forward, the frame
`*_optical_frame` a camera driver stamps its images with) is peeropt's OpenCV camera frame, so a TF transform
from the world frame to the optical frame is `T_world_camera` as it is. A ROS transform from `parent` to
`child` (`header.frame_id`, `child_frame_id`) maps child coordinates to parent coordinates: `T_parent_child`.
A pose message is `T_frame_body`: frame is its `header.frame_id`, body its `child_frame_id` (Odometry,
TransformStamped) or the frame the user names. Stamps are integer nanoseconds; the time window is in seconds
from the bag's first message (its log time).

`rosbags` and `rosbags-image` are the `ros` extra (`pip install peeropt[ros]`), imported inside the functions.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from .._errors import PeeroptWarning, RecordingError
from .._geometry.cameras import check_rotation
from .distortion import Distortion, undistort_images
from .recordings import Recording

__all__ = ["load_rosbag", "read_rosbag", "BagRecording", "DEFAULT_MAX_GAP_S"]

DEFAULT_MAX_GAP_S = 0.1  # the longest gap between the two poses that bracket an image (seconds)

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped",
              "geometry_msgs/msg/TransformStamped", "nav_msgs/msg/Odometry")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
TF_TOPICS = {"/tf": False, "tf": False, "/tf_static": True, "tf_static": True}  # topic -> static
RADTAN_MODELS = ("plumb_bob", "rational_polynomial")
FISHEYE_MODELS = ("equidistant",)
_NS = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class _Options:
    """What `load_rosbag` reads; see its docstring. Checked on construction."""

    image_topic: str
    pose_topic: str | None = None
    world_frame: str | None = None
    camera_frame: str | None = None
    body_frame: str | None = None
    T_body_camera: object = None  # (4, 4) matrix or 7 numbers; a (4, 4) float64 array after __post_init__
    camera_info_topic: str | None = None
    intrinsics: tuple[float, float, float, float] | None = None
    fov_deg: float | None = None
    every: int = 1
    start: float | None = None
    end: float | None = None
    max_gap: float = DEFAULT_MAX_GAP_S
    undistort: bool = True

    def __post_init__(self):
        if not self.image_topic:
            raise RecordingError("image_topic: give the image topic (sensor_msgs/Image or CompressedImage)")
        if self.pose_topic is None and self.world_frame is None:
            raise RecordingError("give the poses: pose_topic=... (--pose-topic), or TF with world_frame=... "
                                 "(--world-frame) and camera_frame=... (--camera-frame)")
        if self.pose_topic is not None and self.T_body_camera is not None and self.camera_frame is not None:
            raise RecordingError("give the body -> camera extrinsic once: T_body_camera or camera_frame (TF)")
        if self.pose_topic is None and self.T_body_camera is not None:
            raise RecordingError("T_body_camera applies to a pose topic's body poses; with TF name the "
                                 "camera's optical frame (camera_frame=...)")
        if self.intrinsics is not None and self.fov_deg is not None:
            raise RecordingError("give intrinsics=(fx, fy, cx, cy) or fov_deg, not both")
        if self.fov_deg is not None and not 0.0 < float(self.fov_deg) < 180.0:
            raise RecordingError(f"fov_deg {self.fov_deg}: must be in (0, 180) degrees")
        if self.intrinsics is not None:
            k = tuple(float(v) for v in self.intrinsics)
            if len(k) != 4 or not all(math.isfinite(v) for v in k) or k[0] <= 0 or k[1] <= 0:
                raise RecordingError(f"intrinsics {self.intrinsics}: expected (fx, fy, cx, cy), fx and fy > 0")
        if int(self.every) != self.every or self.every < 1:
            raise RecordingError(f"every {self.every}: must be a positive integer")
        for name in ("start", "end"):
            v = getattr(self, name)
            if v is not None and (not math.isfinite(v) or v < 0):
                raise RecordingError(f"{name} {v}: must be a number of seconds >= 0 from the bag's start")
        if self.start is not None and self.end is not None and not self.start < self.end:
            raise RecordingError(f"start {self.start} s must be before end {self.end} s")
        if not (math.isfinite(self.max_gap) and self.max_gap > 0):
            raise RecordingError(f"max_gap {self.max_gap}: must be a positive number of seconds")
        if self.T_body_camera is not None:
            object.__setattr__(self, "T_body_camera", _matrix_from_pose(self.T_body_camera, "T_body_camera"))


class BagRecording(NamedTuple):
    """A recording read from a bag, with what the manifest keeps about where it came from.

    Attributes:
        recording: the images (undistorted where the camera declares distortion) and `T_world_camera` poses.
        stamps_ns: (N,) int64 image stamps (`header.stamp`) in nanoseconds.
        distortion_model: the CameraInfo's `distortion_model` ("" without CameraInfo).
        distortion: its coefficients D (empty without); the images were undistorted with them when nonzero.
        camera_frame: the frame the poses were taken to (the images' `header.frame_id` when not named).
        world_frame: the frame the poses are in.
    """

    recording: Recording
    stamps_ns: np.ndarray
    distortion_model: str
    distortion: tuple[float, ...]
    camera_frame: str
    world_frame: str


def load_rosbag(
    path: str | os.PathLike,
    *,
    image_topic: str,
    pose_topic: str | None = None,
    world_frame: str | None = None,
    camera_frame: str | None = None,
    body_frame: str | None = None,
    T_body_camera=None,
    camera_info_topic: str | None = None,
    intrinsics: Sequence[float] | None = None,
    fov_deg: float | None = None,
    every: int = 1,
    start: float | None = None,
    end: float | None = None,
    max_gap: float = DEFAULT_MAX_GAP_S,
    undistort: bool = True,
    progress: bool = False,
) -> Recording:
    """Load a recording from a ROS 1 bag (`.bag`), a ROS 2 bag (its directory, sqlite3 or MCAP), or an `.mcap`.

    Poses, one of:
      - TF: `world_frame` and `camera_frame` (default: the images' `header.frame_id`), chained through `/tf`
        (interpolated) and `/tf_static`. `camera_frame` must be the camera's optical frame (x right, y down,
        z forward; `*_optical_frame` by REP 103), not the camera body frame (`camera_link`, x forward).
      - a pose topic whose poses are of the camera's optical frame; or of a body, with the extrinsic
        `T_body_camera` (a (4, 4) matrix or 7 numbers x, y, z, qx, qy, qz, qw in metres, ROS order), or from TF
        when `camera_frame` is given: from `body_frame` (default: the Odometry / TransformStamped
        `child_frame_id`) to `camera_frame`. `world_frame`, if given, must be the poses' `header.frame_id`.

    Args:
        path: the bag.
        image_topic: a `sensor_msgs/Image` (mono8/16, rgb8/16, bgr8/16, rgba, bgra, bayer, yuv, 32FC1, ...)
            or `sensor_msgs/CompressedImage` topic; colour images become RGB.
        camera_info_topic: a `sensor_msgs/CameraInfo` topic for K, size and distortion (plumb_bob,
            rational_polynomial, equidistant). Default: `camera_info` beside the image topic. Each image takes
            the latest CameraInfo at or before its stamp (else the first).
        intrinsics, fov_deg: instead of CameraInfo: (fx, fy, cx, cy) in pixels, or a horizontal field of view
            in degrees of a centred square-pixel camera.
        every: keep every N-th image of the window.
        start, end: the time window in seconds from the bag's first message (log time), end inclusive.
        max_gap: the longest gap in seconds between the two poses (or TF transforms) that bracket an image.
        undistort: undistort images with nonzero distortion (OpenCV, new K = K); False refuses them instead.
        progress: show a progress bar while decoding images.

    Raises:
        RecordingError: naming the bag, the topic or frame, the image index and stamp, and the problem: a
            topic or frame not in the bag (the message lists those there), an image outside the pose stream or
            in a gap longer than `max_gap`, an unsupported encoding, images of different sizes, an empty window;
            or `rosbags` missing (`pip install peeropt[ros]`).
    """
    return read_rosbag(path, image_topic=image_topic, pose_topic=pose_topic, world_frame=world_frame,
                       camera_frame=camera_frame, body_frame=body_frame, T_body_camera=T_body_camera,
                       camera_info_topic=camera_info_topic, intrinsics=intrinsics, fov_deg=fov_deg, every=every,
                       start=start, end=end, max_gap=max_gap, undistort=undistort, progress=progress).recording


def read_rosbag(path: str | os.PathLike, *, progress: bool = False, **options) -> BagRecording:
    """`load_rosbag` with the stamps, distortion and frames it used (the options are `load_rosbag`'s)."""
    if options.get("intrinsics") is not None:
        options["intrinsics"] = tuple(options["intrinsics"])
    opts = _Options(**options)
    path = Path(path)
    with _open_bag(path) as reader:
        bag = _Bag(path, reader)
        # Topics, frames and the window are checked before any image is decoded.
        raw = _select_images(bag, opts)
        first = reader.deserialize(raw[0][1], raw[0][0].msgtype)
        camera_frame = _frame(opts.camera_frame or first.header.frame_id)
        pose_of = _pose_source(bag, opts, camera_frame, _frame(first.header.frame_id))
        info_topic = _info_topic(bag, opts)
        images = _decode_images(bag, opts, raw, progress)
        rot, trans = [], []
        for i, t in enumerate(images.stamps):
            T = pose_of.at(int(t), _where_image(bag, opts, i, int(t)))
            rot.append(T[:3, :3])
            trans.append(T[:3, 3])
        K, info = _intrinsics(bag, opts, images, info_topic)
    pixels = images.pixels
    if info.distorted:
        if not opts.undistort:
            raise RecordingError(f"{path}: {info.topic} declares {info.model} distortion {list(info.D)}; "
                                 "pass undistort=True to undistort the images")
        pixels = _undistort_all(pixels, K, info)
    names = tuple(f"t{t // _NS}_{t % _NS:09d}" for t in images.stamps.tolist())
    rec = Recording(images=pixels, rotation=np.stack(rot), translation=np.stack(trans), fx=K[:, 0, 0],
                    fy=K[:, 1, 1], cx=K[:, 0, 2], cy=K[:, 1, 2], names=names,
                    source=f"{path} {opts.image_topic}")
    return BagRecording(rec, images.stamps, info.model, tuple(float(d) for d in info.D), camera_frame,
                        pose_of.world_frame)


def _where_image(bag, opts: _Options, i: int, t: int) -> str:
    return f"{bag.path}: image {i} of {opts.image_topic} (stamp {_fmt(t)} s)"


def _fmt(t_ns: int) -> str:
    return f"{t_ns // _NS}.{t_ns % _NS:09d}"


# ---------------------------------------------------------------------------------------------- the bag


def _rosbags():
    """The `rosbags` modules used here, or an error naming the extra to install."""
    try:
        from rosbags import highlevel, typesys
        from rosbags.image import image
    except ImportError as exc:
        raise RecordingError(f"reading ROS bags needs the 'ros' extra (rosbags, rosbags-image): "
                             f"pip install peeropt[ros] ({exc})") from None
    return highlevel, typesys, image


class _open_bag:
    """Open a bag with `rosbags.highlevel.AnyReader` (ROS 2 default types for bags without definitions)."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        highlevel, typesys, _ = _rosbags()
        if not self.path.exists():
            raise RecordingError(f"{self.path}: no such file or directory")
        store = typesys.get_typestore(typesys.Stores.ROS2_HUMBLE)
        try:
            self.reader = highlevel.AnyReader([self.path], default_typestore=store)
            self.reader.open()
        except (highlevel.AnyReaderError, FileNotFoundError, OSError, ValueError, KeyError) as exc:
            raise RecordingError(f"{self.path}: not a readable ROS bag (a ROS 1 .bag, a ROS 2 bag directory "
                                 f"with metadata.yaml, a .db3 or an .mcap file): {exc}") from None
        return self.reader

    def __exit__(self, *exc):
        self.reader.close()
        return False


class _Bag:
    """An open bag: its path, reader, and topic look-ups that name what is there when a topic is missing."""

    def __init__(self, path: Path, reader):
        self.path = path
        self.reader = reader

    def listing(self, types: Sequence[str] = ()) -> str:
        topics = sorted((c.topic, c.msgtype) for c in self.reader.connections)
        topics = sorted(set(topics))
        shown = [f"{t} ({m})" for t, m in topics if not types or m in types]
        return ", ".join(shown) or "none"

    def connections(self, topic: str, types: Sequence[str], what: str):
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            raise RecordingError(f"{self.path}: no topic '{topic}' ({what}); the bag has: {self.listing()}")
        bad = sorted({c.msgtype for c in conns} - set(types))
        if bad:
            raise RecordingError(f"{self.path}: topic '{topic}' is {', '.join(bad)}, but {what} must be one of "
                                 f"{', '.join(types)}")
        return conns

    def has(self, topic: str) -> bool:
        return any(c.topic == topic for c in self.reader.connections)

    def messages(self, conns, start=None, stop=None):
        """(log time ns, message) for every message of `conns` in log-time order."""
        for conn, t, raw in self.reader.messages(connections=conns, start=start, stop=stop):
            yield t, self.reader.deserialize(raw, conn.msgtype)


def _stamp(header) -> int:
    return int(header.stamp.sec) * _NS + int(header.stamp.nanosec)


def _frame(name: str) -> str:
    return name[1:] if name.startswith("/") else name


# ------------------------------------------------------------------------------------------------ images


class _Images(NamedTuple):
    pixels: np.ndarray  # (N, H, W, C)
    stamps: np.ndarray  # (N,) int64 ns


def _select_images(bag: _Bag, opts: _Options) -> list:
    """The (connection, raw message) of the images of the window, every `opts.every`-th, in log-time order."""
    conns = bag.connections(opts.image_topic, IMAGE_TYPES, "the image topic")
    t0 = bag.reader.start_time
    lo = None if opts.start is None else t0 + round(opts.start * _NS)
    hi = None if opts.end is None else t0 + round(opts.end * _NS) + 1
    picked = (m for k, m in enumerate(bag.reader.messages(connections=conns, start=lo, stop=hi))
              if k % int(opts.every) == 0)
    raw = [(conn, data) for conn, _, data in picked]
    if not raw:
        count = sum(c.msgcount for c in conns)
        raise RecordingError(
            f"{bag.path}: no images of {opts.image_topic} in the window start={opts.start} end={opts.end} s "
            f"(the bag spans 0 to {(bag.reader.end_time - t0) / _NS:.3f} s from its start, with {count} images)")
    return raw


def _decode_images(bag: _Bag, opts: _Options, raw: list, progress: bool) -> _Images:
    """Decode the selected image messages; all must have one size, band count and pixel type."""
    items = enumerate(raw)
    if progress and len(raw) > 1:
        from tqdm import tqdm

        items = tqdm(items, total=len(raw), desc="decoding images", unit="img")
    pixels, stamps = [], []
    for i, (conn, data) in items:
        msg = bag.reader.deserialize(data, conn.msgtype)
        t = _stamp(msg.header)
        where = _where_image(bag, opts, i, t)
        img = _decode(msg, where)
        if pixels and img.shape != pixels[0].shape:
            raise RecordingError(f"{where}: size {img.shape[1]}x{img.shape[0]} with {img.shape[2]} channel(s), "
                                 f"but image 0 is {pixels[0].shape[1]}x{pixels[0].shape[0]} with "
                                 f"{pixels[0].shape[2]}")
        if pixels and img.dtype != pixels[0].dtype:
            raise RecordingError(f"{where}: pixels of type {img.dtype}, but image 0 has {pixels[0].dtype}")
        pixels.append(img)
        stamps.append(t)
    return _Images(np.stack(pixels), np.asarray(stamps, np.int64))


def _decode(msg, where: str) -> np.ndarray:
    """One image message as (H, W, C) pixels, colour in RGB(A) order, 8/16-bit or float kept."""
    if hasattr(msg, "format"):
        img = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordingError(f"{where}: compressed image (format '{msg.format}') could not be decoded")
        if img.ndim == 3 and img.shape[2] in (3, 4):
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGBA)
    else:
        img = _raw_image(msg, where)
    img = np.ascontiguousarray(img)
    return img[..., None] if img.ndim == 2 else img


def _raw_image(msg, where: str) -> np.ndarray:
    """A `sensor_msgs/Image` as an array; colour encodings converted with rosbags-image to RGB(A)."""
    _, _, image = _rosbags()
    try:
        depth, fmt, typestr, nchan = image.to_cvtype(msg.encoding)
    except image.ImageError:
        raise RecordingError(f"{where}: unsupported image encoding '{msg.encoding}'") from None
    F = image.Format
    h, w = int(msg.height), int(msg.width)
    planes = h * 3 // 2 if fmt in (F.YUV_NV12, F.YUV_NV21) else h  # semi-planar: Y rows, then UV rows
    dtype = np.dtype(typestr).newbyteorder(">" if msg.is_bigendian else "<")
    row = w * nchan * dtype.itemsize
    data = np.asarray(msg.data, np.uint8)
    if h == 0 or w == 0 or msg.step < row or data.size < planes * msg.step:
        raise RecordingError(f"{where}: {data.size} bytes for {w}x{h} '{msg.encoding}' pixels with row step "
                             f"{msg.step} (expected at least {planes * row})")
    rows = data[: planes * msg.step].reshape(planes, msg.step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape((planes, w, nchan)).astype(dtype.newbyteorder("="))
    if fmt in (F.GRAY, F.GENERIC):
        return img[..., 0] if nchan == 1 else img
    alpha = fmt in (F.RGBA, F.BGRA)
    target = ("rgba" if alpha else "rgb") + ("16" if depth == 16 else "8")
    try:
        return image.convert_color(img[..., 0] if nchan == 1 else img, msg.encoding, target)
    except image.ImageError as exc:
        raise RecordingError(f"{where}: image encoding '{msg.encoding}' cannot be converted to {target}: "
                             f"{exc}") from None


# ------------------------------------------------------------------------------------------------- poses


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion (x, y, z, w), ROS order."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (the shorter arc), `a` in [0, 1]."""
    d = float(q0 @ q1)
    if d < 0.0:
        q1, d = -q1, -d
    s = float(np.linalg.norm(q1 - d * q0))  # sin of the angle between them, accurate for small angles
    theta = math.atan2(s, d)
    if theta < 1e-9:
        q = q0 + a * (q1 - q0)
    else:
        q = (math.sin((1.0 - a) * theta) * q0 + math.sin(a * theta) * q1) / math.sin(theta)
    return q / np.linalg.norm(q)


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _matrix_from_pose(value, name: str) -> np.ndarray:
    """A (4, 4) rigid transform from a (4, 4) / (3, 4) matrix or 7 numbers (x, y, z, qx, qy, qz, qw)."""
    a = np.asarray(value, np.float64)
    if a.shape == (7,):
        q = a[3:]
        n = float(np.linalg.norm(q))
        if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
            raise RecordingError(f"{name}: quaternion (qx, qy, qz, qw) {list(q)} has norm {n:.6g}, expected 1")
        a = _transform(_quat_matrix(q / n), a[:3])
    if a.shape == (3, 4):
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise RecordingError(f"{name}: expected a (4, 4) matrix or 7 numbers x, y, z, qx, qy, qz, qw")
    why = check_rotation(a[:3, :3])
    if why or np.any(a[3] != [0.0, 0.0, 0.0, 1.0]):
        raise RecordingError(f"{name}: not a rigid transform: {why or 'last row is not 0 0 0 1'}")
    return a


class _Series:
    """A stamped pose stream `T_parent_child(t)`, interpolated in SE(3) between bracketing samples."""

    def __init__(self, name: str, stamps, translations, quaternions, max_gap: float, where: str):
        stamps = np.asarray(stamps, np.int64)
        order = np.argsort(stamps, kind="stable")
        stamps, keep = np.unique(stamps[order], return_index=True)
        self.name = name
        self.stamps = stamps
        self.t = np.asarray(translations, np.float64)[order][keep]
        q = np.asarray(quaternions, np.float64)[order][keep]
        n = np.linalg.norm(q, axis=1)
        bad = ~np.isfinite(n) | (np.abs(n - 1.0) > 1e-3) | ~np.all(np.isfinite(self.t), axis=1)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise RecordingError(f"{where}: {name} at stamp {_fmt(int(stamps[k]))} s has a non-finite "
                                 f"translation or a quaternion of norm {n[k]:.6g} (expected 1)")
        self.q = q / n[:, None]
        self.max_gap_ns = max_gap * _NS

    def at(self, t: int, where: str) -> np.ndarray:
        """(4, 4) `T_parent_child` at stamp `t` (ns)."""
        s = self.stamps
        if t < s[0] or t > s[-1]:
            raise RecordingError(f"{where} is outside the {_span(self)}")
        k = int(np.searchsorted(s, t, side="right")) - 1
        if s[k] == t:
            return _transform(_quat_matrix(self.q[k]), self.t[k])
        gap = int(s[k + 1] - s[k])
        if gap > self.max_gap_ns:
            raise RecordingError(f"{where} falls in a gap of {gap / _NS:.6g} s of the {self.name} (from "
                                 f"{_fmt(int(s[k]))} to {_fmt(int(s[k + 1]))} s), longer than max_gap "
                                 f"{self.max_gap_ns / _NS:g} s")
        a = (t - int(s[k])) / gap
        trans = (1.0 - a) * self.t[k] + a * self.t[k + 1]
        return _transform(_quat_matrix(_slerp(self.q[k], self.q[k + 1], a)), trans)


def _span(series: _Series) -> str:
    s = series.stamps
    return f"{series.name} ({len(s)} poses from {_fmt(int(s[0]))} to {_fmt(int(s[-1]))} s)"


class _Fixed:
    """A transform that does not change in time."""

    def __init__(self, T: np.ndarray):
        self.T = T

    def at(self, t: int, where: str) -> np.ndarray:
        return self.T


class _PoseSource:
    """`T_world_camera(t)` as a product of time-dependent factors."""

    def __init__(self, world_frame: str, factors: list):
        self.world_frame = world_frame
        self.factors = factors

    def at(self, t: int, where: str) -> np.ndarray:
        T = np.eye(4)
        for f in self.factors:
            T = T @ f.at(t, where)
        return T


def _pose_source(bag: _Bag, opts: _Options, camera_frame: str, image_frame: str) -> _PoseSource:
    """Where each image's `T_world_camera` comes from: TF alone, or a pose topic times an extrinsic."""
    if opts.pose_topic is None:
        if not camera_frame:
            raise RecordingError(f"{bag.path}: the images of {opts.image_topic} name no frame (header.frame_id); "
                                 "give the camera's optical frame (camera_frame=... / --camera-frame)")
        _warn_optical(camera_frame)
        tree = _TfTree.read(bag, opts.max_gap)
        return _PoseSource(_frame(opts.world_frame), [tree.chain(_frame(opts.world_frame), camera_frame)])
    series, world, child = _read_pose_topic(bag, opts)
    if opts.world_frame is not None and world and _frame(opts.world_frame) != world:
        raise RecordingError(f"{bag.path}: the poses of {opts.pose_topic} are in frame '{world}', not "
                             f"world_frame '{opts.world_frame}'")
    if opts.T_body_camera is not None:
        return _PoseSource(world, [series, _Fixed(opts.T_body_camera)])
    if opts.camera_frame is None:
        if child and image_frame and child != image_frame:
            warnings.warn(f"{bag.path}: the poses of {opts.pose_topic} are of frame '{child}' but the images "
                          f"are stamped in '{image_frame}'; they are taken as the camera's poses. Give "
                          "camera_frame=... (--camera-frame) or T_body_camera=... (--T-body-camera) for the "
                          "extrinsic", PeeroptWarning, stacklevel=3)
        return _PoseSource(world, [series])
    body = _frame(opts.body_frame) if opts.body_frame else child
    if not body:
        raise RecordingError(f"{bag.path}: the poses of {opts.pose_topic} name no body frame; give "
                             "body_frame=... (--body-frame) to look up its transform to camera_frame in TF")
    _warn_optical(camera_frame)
    tree = _TfTree.read(bag, opts.max_gap)
    return _PoseSource(world, [series, tree.chain(body, _frame(camera_frame))])


def _warn_optical(frame: str) -> None:
    if "optical" not in frame:
        warnings.warn(f"camera frame '{frame}' is not named *_optical_frame: peeropt takes it to have the "
                      "optical axes (x right, y down, z forward); a camera body frame (x forward) gives wrong "
                      "poses", PeeroptWarning, stacklevel=4)


def _pose_fields(msg) -> tuple[np.ndarray, np.ndarray, str]:
    """(translation, quaternion xyzw, child frame) of a pose-like message."""
    if hasattr(msg, "transform"):
        tr, ro = msg.transform.translation, msg.transform.rotation
        return np.array([tr.x, tr.y, tr.z]), np.array([ro.x, ro.y, ro.z, ro.w]), _frame(msg.child_frame_id)
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    p, o = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w]), _frame(getattr(msg, "child_frame_id", ""))


def _read_pose_topic(bag: _Bag, opts: _Options) -> tuple[_Series, str, str]:
    """The pose stream of `opts.pose_topic`, its frame (header.frame_id) and child (body) frame."""
    conns = bag.connections(opts.pose_topic, POSE_TYPES, "the pose topic")
    stamps, ts, qs, world, child = [], [], [], "", ""
    for _, msg in bag.messages(conns):
        t, q, c = _pose_fields(msg)
        stamps.append(_stamp(msg.header))
        ts.append(t)
        qs.append(q)
        world, child = world or _frame(msg.header.frame_id), child or c
    if not stamps:
        raise RecordingError(f"{bag.path}: the pose topic {opts.pose_topic} has no messages")
    name = f"pose stream {opts.pose_topic}"
    return _Series(name, stamps, ts, qs, opts.max_gap, f"{bag.path}: {opts.pose_topic}"), world, child


class _TfTree:
    """The TF tree of a bag: child -> (parent, static transform or stamped series)."""

    def __init__(self, path: Path, edges: dict):
        self.path = path
        self.edges = edges

    @classmethod
    def read(cls, bag: _Bag, max_gap: float) -> _TfTree:
        conns = [c for c in bag.reader.connections if c.topic in TF_TOPICS and c.msgtype in TF_TYPES]
        if not conns:
            raise RecordingError(f"{bag.path}: no TF topics (/tf, /tf_static of tf2_msgs/TFMessage) for the "
                                 f"camera frame; the bag has: {bag.listing()}")
        static_topics = {c.topic for c in conns if TF_TOPICS[c.topic]}
        raw: dict[str, dict] = {}
        for conn, _, data in bag.reader.messages(connections=conns):
            msg = bag.reader.deserialize(data, conn.msgtype)
            static = conn.topic in static_topics
            for tf in msg.transforms:
                parent, child = _frame(tf.header.frame_id), _frame(tf.child_frame_id)
                t, q, _ = _pose_fields(tf)
                e = raw.setdefault(child, {"parent": parent, "static": static, "samples": []})
                if e["parent"] != parent or e["static"] != static:
                    raise RecordingError(
                        f"{bag.path}: TF frame '{child}' has two parents or is both static and dynamic "
                        f"('{e['parent']}', {'static' if e['static'] else 'dynamic'}; then '{parent}', "
                        f"{'static' if static else 'dynamic'})")
                e["samples"].append((_stamp(tf.header), t, q))
        return cls(bag.path, {child: cls._edge(bag.path, child, e, max_gap) for child, e in raw.items()})

    @staticmethod
    def _edge(path: Path, child: str, e: dict, max_gap: float):
        stamps, ts, qs = zip(*e["samples"], strict=True)
        name = f"TF {e['parent']} -> {child}"
        series = _Series(name, stamps, ts, qs, max_gap, f"{path}: {name}")
        if e["static"]:  # the latest static transform holds at every time
            return e["parent"], _Fixed(_transform(_quat_matrix(series.q[-1]), series.t[-1]))
        return e["parent"], series

    def _up(self, frame: str) -> list[str]:
        """`frame` and its ancestors up to the root."""
        known = set(self.edges) | {p for p, _ in self.edges.values()}
        if frame not in known:
            raise RecordingError(f"{self.path}: frame '{frame}' is not in TF; its frames are: "
                                 f"{', '.join(sorted(known))}")
        chain = [frame]
        while chain[-1] in self.edges and len(chain) <= len(self.edges):
            chain.append(self.edges[chain[-1]][0])
        return chain

    def chain(self, target: str, source: str) -> _PoseSource:
        """`T_target_source(t)` through the tree (source and target frame names without a leading '/')."""
        up_s, up_t = self._up(source), self._up(target)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            raise RecordingError(f"{self.path}: TF frames '{target}' and '{source}' are not connected (their "
                                 f"roots are '{up_t[-1]}' and '{up_s[-1]}')")
        to_target = [self.edges[f][1] for f in up_t[: up_t.index(common)]]
        to_source = [self.edges[f][1] for f in up_s[: up_s.index(common)]]
        return _PoseSource(target, [_Inverse(e) for e in to_target] + to_source[::-1])


class _Inverse:
    def __init__(self, factor):
        self.factor = factor

    def at(self, t: int, where: str) -> np.ndarray:
        T = self.factor.at(t, where)
        R = T[:3, :3].T
        return _transform(R, -R @ T[:3, 3])


# -------------------------------------------------------------------------------------------- intrinsics


@dataclasses.dataclass(frozen=True)
class _Info:
    """The distortion of the images' camera (one model for the recording)."""

    topic: str = ""
    model: str = ""
    D: tuple[float, ...] = ()
    per_image_D: tuple[tuple[float, ...], ...] = ()

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for Ds in self.per_image_D for d in Ds)


def _info_topic(bag: _Bag, opts: _Options) -> str | None:
    """The CameraInfo topic to read (checked to exist), or None when the intrinsics are given."""
    if opts.intrinsics is not None or opts.fov_deg is not None:
        return None
    topic = opts.camera_info_topic or _sibling_info_topic(bag, opts.image_topic)
    bag.connections(topic, INFO_TYPES, "the camera info topic")
    return topic


def _intrinsics(bag: _Bag, opts: _Options, images: _Images, topic: str | None) -> tuple[np.ndarray, _Info]:
    """(N, 3, 3) K per image and the distortion, from the overrides or CameraInfo."""
    n, h, w = images.pixels.shape[:3]
    if topic is None:
        if opts.intrinsics is not None:
            fx, fy, cx, cy = (float(v) for v in opts.intrinsics)
        else:
            fx = fy = (w / 2.0) / math.tan(math.radians(float(opts.fov_deg)) / 2.0)
            cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return np.broadcast_to(K, (n, 3, 3)).copy(), _Info()
    conns = bag.connections(topic, INFO_TYPES, "the camera info topic")
    infos = sorted(((_stamp(m.header), k, m) for k, (_, m) in enumerate(bag.messages(conns))),
                   key=lambda x: (x[0], x[1]))
    if not infos:
        raise RecordingError(f"{bag.path}: the camera info topic {topic} has no messages")
    stamps = np.array([s for s, _, _ in infos], np.int64)
    Ks, Ds, models = [], [], []
    for i, t in enumerate(images.stamps):
        k = max(int(np.searchsorted(stamps, t, side="right")) - 1, 0)
        where = f"{_where_image(bag, opts, i, int(t))}: CameraInfo of {topic} at {_fmt(int(stamps[k]))} s"
        K, D, model = _camera_info(infos[k][2], (w, h), where)
        Ks.append(K)
        Ds.append(D)
        models.append(model)
    distorted = sorted({m for m, D in zip(models, Ds, strict=True) if any(D)})
    if len(distorted) > 1:
        raise RecordingError(f"{bag.path}: {topic} changes its distortion model ({', '.join(distorted)})")
    model = distorted[0] if distorted else models[0]
    return np.stack(Ks), _Info(topic, model, Ds[0], tuple(Ds))


def _sibling_info_topic(bag: _Bag, image_topic: str) -> str:
    """`camera_info` beside the image topic or one level up (/cam/image_raw/compressed -> /cam/camera_info)."""
    parts = image_topic.rstrip("/").split("/")
    for up in range(1, min(3, len(parts))):
        candidate = "/".join(parts[:-up] + ["camera_info"])
        if bag.has(candidate):
            return candidate
    raise RecordingError(f"{bag.path}: no camera_info topic beside {image_topic}; give camera_info_topic=... "
                         f"(--camera-info-topic; CameraInfo topics in the bag: {bag.listing(INFO_TYPES)}) or "
                         "the intrinsics (intrinsics=... / fov_deg=..., --intrinsics / --fov)")


def _camera_info(msg, size: tuple[int, int], where: str) -> tuple[np.ndarray, tuple[float, ...], str]:
    """(K, D, distortion model) of a CameraInfo, checked against the image size (width, height)."""
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, np.float64)  # ROS 2 / ROS 1 field names
    D = tuple(float(d) for d in (msg.d if hasattr(msg, "d") else msg.D))
    K = k.reshape(3, 3)
    w, h = size
    if (msg.width, msg.height) not in ((w, h), (0, 0)):
        raise RecordingError(f"{where} is for {msg.width}x{msg.height} images, but the images are {w}x{h}")
    if max(msg.binning_x, msg.binning_y) > 1 or (msg.roi.width and (msg.roi.width, msg.roi.height) != (w, h)):
        raise RecordingError(f"{where}: binning ({msg.binning_x}, {msg.binning_y}) and regions of interest "
                             "are not supported")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or np.any(K[2] != [0, 0, 1]):
        raise RecordingError(f"{where}: K {k.tolist()} is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1] with "
                             "fx, fy > 0")
    model = str(msg.distortion_model)
    if any(D) and model not in RADTAN_MODELS + FISHEYE_MODELS:
        raise RecordingError(f"{where}: distortion model '{model}' is not supported (supported: "
                             f"{', '.join(RADTAN_MODELS + FISHEYE_MODELS)})")
    if any(D) and model in FISHEYE_MODELS and len(D) < 4:
        raise RecordingError(f"{where}: equidistant distortion needs 4 coefficients, got {len(D)}")
    return K, D, model


def _undistort_all(pixels: np.ndarray, K: np.ndarray, info: _Info) -> np.ndarray:
    """Undistort each image with its K and D (`distortion.undistort_images`: same K kept, bilinear, 0 where no
    source pixel)."""
    if info.model in FISHEYE_MODELS:
        dists = [Distortion("fisheye", tuple(D[:4]) if any(D) else (0.0,) * 4) for D in info.per_image_D]
    else:
        dists = [Distortion("radtan", tuple(D) if any(D) else (0.0,) * 4) for D in info.per_image_D]
    intrinsics = np.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], axis=1)
    return undistort_images(pixels, None, intrinsics, dists)[0]
