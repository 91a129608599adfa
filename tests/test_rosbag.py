"""ROS bags: bags written here with rosbags from a simulated recording load to the same cameras and images.

The camera body moves linearly in translation and turns at a constant rate about a fixed axis, so SE(3)
interpolation (linear + slerp) between poses recorded at another rate than the images is exact. Images are
40 x 24 (H != W) with an off-centre principal point and fx != fy.
"""

from __future__ import annotations

import math
import sys

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("rosbags.image")

from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin  # noqa: E402
from rosbags.rosbag2 import Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_types_from_msg, get_typestore  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import peeropt as po  # noqa: E402
from peeropt._io.rosbag import read_rosbag  # noqa: E402
from peeropt._scenes.synthetic import render_plane, smooth_texture  # noqa: E402

W, H = 40, 24
FX, FY, CX, CY = 30.0, 31.5, 21.3, 10.6
DISTANCE = 4.0
T0 = 1_700_000_000 * 10**9 + 123_456_789  # an epoch stamp in ns: precision matters
IMAGE_DT, POSE_DT = 100_000_000, 20_000_000  # 10 Hz images, 50 Hz poses
N_IMAGES = 7
IMAGE_STAMPS = [T0 + 50_000_000 + IMAGE_DT * i + 3_000_000 * (i % 3) for i in range(N_IMAGES)]
POSE_STAMPS = [T0 + POSE_DT * k for k in range(38)]  # T0 to T0 + 0.74 s
AXIS = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
RATE, VELOCITY = 0.25, np.array([0.4, -0.1, 0.05])  # rad/s about AXIS, m/s
TC = T0 + 350_000_000
# ROS camera body (x forward, y left, z up) -> optical (x right, y down, z forward), with an offset.
R_BODY_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BODY_CAMERA = np.eye(4)
T_BODY_CAMERA[:3, :3] = R_BODY_CAMERA @ Rotation.from_euler("xyz", [0.03, -0.02, 0.05]).as_matrix()
T_BODY_CAMERA[:3, 3] = [0.12, -0.03, 0.08]
R_WORLD_CAMERA0 = Rotation.from_euler("xyz", [0.06, -0.05, 0.12]).as_matrix()
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def T_world_body(t_ns: int) -> np.ndarray:
    s = (t_ns - TC) / 1e9
    R0 = R_WORLD_CAMERA0 @ T_BODY_CAMERA[:3, :3].T
    return _T(Rotation.from_rotvec(AXIS * RATE * s).as_matrix() @ R0, np.array([0.1, 0.05, -0.2]) + VELOCITY * s)


def T_world_camera(t_ns: int) -> np.ndarray:
    return T_world_body(t_ns) @ T_BODY_CAMERA


def _rgb_texture(c):
    return lambda x, y: smooth_texture(x + 0.5 * c, y - 0.3 * c)


def _render(T, channels=3):
    planes = [render_plane(T[:3, :3], T[:3, 3], FX, W, H, DISTANCE, _rgb_texture(c), cx=CX, cy=CY, fy=FY)[0]
              for c in range(channels)]
    return np.stack(planes, -1)


@pytest.fixture(scope="module")
def truth():
    Ts = [T_world_camera(t) for t in IMAGE_STAMPS]
    rgb = np.stack([np.clip(np.round(_render(T) * 255), 0, 255).astype(np.uint8) for T in Ts])
    rec = po.Recording(images=rgb, rotation=np.stack([T[:3, :3] for T in Ts]),
                       translation=np.stack([T[:3, 3] for T in Ts]), fx=FX, fy=FY, cx=CX, cy=CY)
    return rec


# ------------------------------------------------------------------------------------------ bag writing


class _Msgs:
    """Message builders for one typestore (ROS 1 or ROS 2 field names)."""

    def __init__(self, ros1: bool):
        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if "tf2_msgs/msg/TFMessage" not in self.ts.types:  # noetic's store lacks tf2_msgs
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                "tf2_msgs/msg/TFMessage"))
        self.T = self.ts.types

    def header(self, t_ns, frame):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def image(self, t_ns, frame, pixels, encoding):
        pixels = np.ascontiguousarray(pixels)
        h, w = pixels.shape[:2]
        data = np.frombuffer(pixels.tobytes(), np.uint8)
        return self.T["sensor_msgs/msg/Image"](header=self.header(t_ns, frame), height=h, width=w,
                                               encoding=encoding, is_bigendian=0, step=data.size // h, data=data)

    def padded_image(self, t_ns, frame, pixels, encoding, pad, bigendian=False):
        """An Image with `pad` bytes after each row, in big-endian byte order if asked."""
        h = pixels.shape[0]
        rows = np.ascontiguousarray(pixels.astype(pixels.dtype.newbyteorder(">" if bigendian else "<")))
        rows = rows.view(np.uint8).reshape(h, -1)
        data = np.concatenate([rows, np.full((h, pad), 77, np.uint8)], 1).ravel()
        return self.T["sensor_msgs/msg/Image"](header=self.header(t_ns, frame), height=h, width=pixels.shape[1],
                                               encoding=encoding, is_bigendian=int(bigendian),
                                               step=data.size // h, data=data)

    def compressed(self, t_ns, frame, pixels):
        ok, buf = cv2.imencode(".png", pixels)
        assert ok
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t_ns, frame), format="png",
                                                         data=buf.ravel())

    def camera_info(self, t_ns, frame, D=(0.0,) * 5, model="plumb_bob", size=(W, H)):
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                         do_rectify=False)
        f = {"K": K.ravel(), "D": np.asarray(D, np.float64), "R": np.eye(3).ravel(),
             "P": np.hstack([K, np.zeros((3, 1))]).ravel()}
        f = f if self.ros1 else {k.lower(): v for k, v in f.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t_ns, frame), width=size[0],
                                                    height=size[1], distortion_model=model, binning_x=0,
                                                    binning_y=0, roi=roi, **f)

    def pose(self, T):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
        P = self.T
        return P["geometry_msgs/msg/Pose"](position=P["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                           orientation=P["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2],
                                                                                         w=q[3]))

    def transform(self, t_ns, parent, child, T):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        P = self.T
        tr = P["geometry_msgs/msg/Transform"](
            translation=P["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=P["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        return P["geometry_msgs/msg/TransformStamped"](header=self.header(t_ns, parent), child_frame_id=child,
                                                       transform=tr)

    def tf(self, transforms):
        return self.T["tf2_msgs/msg/TFMessage"](transforms=transforms)

    def odometry(self, t_ns, parent, child, T):
        P = self.T
        cov = np.zeros(36)
        twist = P["geometry_msgs/msg/TwistWithCovariance"](
            twist=P["geometry_msgs/msg/Twist"](linear=P["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                               angular=P["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
            covariance=cov)
        return P["nav_msgs/msg/Odometry"](header=self.header(t_ns, parent), child_frame_id=child,
                                          pose=P["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(T),
                                                                                         covariance=cov),
                                          twist=twist)

    def pose_stamped(self, t_ns, frame, T):
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns, frame), pose=self.pose(T))


def _write(path, msgs: _Msgs, stream, *, storage=None):
    """Write (topic, msgtype, log time ns, message) tuples to a ROS 1 bag or a ROS 2 bag of `storage`."""
    writer = Writer1(path) if msgs.ros1 else Writer2(path, version=9, storage_plugin=storage)
    conns = {}
    with writer:
        for topic, msgtype, t, msg in sorted(stream, key=lambda x: x[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=msgs.ts)
            data = msgs.ts.serialize_ros1(msg, msgtype) if msgs.ros1 else msgs.ts.serialize_cdr(msg, msgtype)
            writer.write(conns[topic], t, data)
    return path


IMG, CINFO, TFM = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage"
OPTICAL = "camera_optical_frame"


@pytest.fixture(scope="module")
def ros2_bag(truth, tmp_path_factory):
    """ROS 2 sqlite3: bgr8 images, CameraInfo, /odom (body poses), a static TF body -> optical frame, and the
    topics of the error tests."""
    m = _Msgs(ros1=False)
    s = []
    for i, t in enumerate(IMAGE_STAMPS):
        s.append(("/camera/image_raw", IMG, t + 4_000_000, m.image(t, OPTICAL, truth.images[i][..., ::-1], "bgr8")))
        s.append(("/camera/camera_info", CINFO, t + 4_000_000, m.camera_info(t, OPTICAL)))
        s.append(("/camera/bad", IMG, t, m.image(t, OPTICAL, truth.images[i], "rgb9")))
        mixed = truth.images[i] if i != 3 else truth.images[i][:, :-2]
        s.append(("/camera/padded", IMG, t, m.padded_image(t, OPTICAL, truth.images[i], "rgb8", 8)))
        grey16 = truth.images[i][..., 1].astype(np.uint16) * 250
        s.append(("/camera/be16", IMG, t, m.padded_image(t, OPTICAL, grey16, "mono16", 2, bigendian=True)))
        s.append(("/camera/mixed", IMG, t, m.image(t, OPTICAL, mixed, "rgb8")))
    for k, t in enumerate(POSE_STAMPS):
        s.append(("/odom", "nav_msgs/msg/Odometry", t, m.odometry(t, "world", "base_link", T_world_body(t))))
        if k % 10 == 0:  # 5 Hz: gaps of 0.2 s
            s.append(("/odom_sparse", "nav_msgs/msg/Odometry", t, m.odometry(t, "world", "base_link",
                                                                             T_world_body(t))))
        if t >= T0 + 300_000_000:
            s.append(("/odom_late", "nav_msgs/msg/Odometry", t, m.odometry(t, "world", "base_link",
                                                                           T_world_body(t))))
    s.append(("/tf_static", TFM, T0, m.tf([m.transform(T0, "base_link", OPTICAL, T_BODY_CAMERA)])))
    return _write(tmp_path_factory.mktemp("ros2") / "bag", m, s, storage=StoragePlugin.SQLITE3)


def _assert_cameras(rec, truth, indices=None):
    idx = np.arange(len(truth)) if indices is None else np.asarray(indices)
    np.testing.assert_allclose(rec.rotation, truth.rotation[idx], atol=1e-9, rtol=0)
    np.testing.assert_allclose(rec.translation, truth.translation[idx], atol=1e-9, rtol=0)
    for key, v in {"fx": FX, "fy": FY, "cx": CX, "cy": CY}.items():
        np.testing.assert_array_equal(getattr(rec, key), v)


def test_ros2_odometry_with_static_tf_loads_the_simulated_cameras(ros2_bag, truth):
    out = read_rosbag(ros2_bag, image_topic="/camera/image_raw", pose_topic="/odom", camera_frame=OPTICAL)
    rec = out.recording
    assert rec.images.shape == (N_IMAGES, H, W, 3) and rec.images.dtype == np.uint8
    np.testing.assert_array_equal(rec.images, truth.images)  # bgr8 on the wire, RGB in peeropt
    _assert_cameras(rec, truth)
    np.testing.assert_array_equal(out.stamps_ns, IMAGE_STAMPS)
    assert out.world_frame == "world" and out.camera_frame == OPTICAL and out.distortion_model == "plumb_bob"
    with pytest.warns(po.PeeroptWarning, match="poses of /odom are of frame 'base_link' but the images"):
        po.load_rosbag(ros2_bag, image_topic="/camera/image_raw", pose_topic="/odom")  # no extrinsic given
    # It integrates like the simulated truth.
    view = len(truth) // 2
    a = po.integrate(rec, po.Plane.world_z(DISTANCE), view)
    b = po.integrate(truth, po.Plane.world_z(DISTANCE), view)
    np.testing.assert_allclose(np.asarray(a.image), np.asarray(b.image), atol=1e-3)
    np.testing.assert_array_equal(np.asarray(a.weight), np.asarray(b.weight))


def test_convert_bag_writes_a_manifest_that_loads_the_same(ros2_bag, tmp_path, capsys):
    from peeropt._cli.main import main

    out = tmp_path / "rec"
    args = ["convert-bag", str(ros2_bag), "--out", str(out), "--image-topic", "/camera/image_raw",
            "--pose-topic", "/odom", "--camera-frame", OPTICAL, "--every", "2"]
    assert main(args) == 0
    back = po.load_recording(out)
    direct = po.load_rosbag(ros2_bag, image_topic="/camera/image_raw", pose_topic="/odom", camera_frame=OPTICAL,
                            every=2)
    assert len(back) == 4 and back.names == direct.names
    np.testing.assert_array_equal(back.images, direct.images)
    np.testing.assert_array_equal(back.rotation, direct.rotation)
    np.testing.assert_array_equal(back.translation, direct.translation)
    assert "rosbag" in (out / "recording.toml").read_text()
    assert main(args) == 2  # exists: refused without --force
    assert "--force" in capsys.readouterr().err
    assert main(args + ["--force"]) == 0
    assert main(["convert-bag", str(ros2_bag), "--out", str(tmp_path / "x"), "--image-topic", "/nope",
                 "--pose-topic", "/odom"]) == 2
    err = capsys.readouterr().err
    assert "no topic '/nope'" in err and "/camera/image_raw" in err
    assert not (tmp_path / "x").exists()


def test_row_padding_and_big_endian_pixels(ros2_bag, truth):
    kw = {"pose_topic": "/odom", "camera_frame": OPTICAL, "camera_info_topic": "/camera/camera_info"}
    padded = po.load_rosbag(ros2_bag, image_topic="/camera/padded", **kw)
    np.testing.assert_array_equal(padded.images, truth.images)
    be = po.load_rosbag(ros2_bag, image_topic="/camera/be16", **kw)
    assert be.images.dtype == np.uint16
    np.testing.assert_array_equal(be.images[..., 0], truth.images[..., 1].astype(np.uint16) * 250)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"pose_topic": "/odom_late"}, "image 0 of /camera/image_raw (stamp 1700000000.173456789 s) is outside"),
        ({"pose_topic": "/odom_sparse"}, "image 0 of /camera/image_raw (stamp 1700000000.173456789 s) falls in "
                                         "a gap of 0.2 s"),
        ({"pose_topic": "/odom", "image_topic": "/camera/bad"}, "unsupported image encoding 'rgb9'"),
        ({"pose_topic": "/odom", "image_topic": "/camera/mixed"}, "image 3 of /camera/mixed"),
        ({"pose_topic": "/odom", "start": 100.0, "end": 101.0}, "no images of /camera/image_raw in the window"),
        ({"pose_topic": "/nope"}, "no topic '/nope' (the pose topic); the bag has: /camera/bad"),
        ({"pose_topic": "/odom", "camera_frame": "nope_optical_frame"}, "frame 'nope_optical_frame' is not in TF"),
        ({"pose_topic": "/odom", "camera_info_topic": "/odom"}, "topic '/odom' is nav_msgs/msg/Odometry"),
    ],
)
def test_bad_bags_and_options_name_the_problem(ros2_bag, kwargs, message):
    kwargs = {"image_topic": "/camera/image_raw", "camera_frame": OPTICAL} | kwargs
    with pytest.raises(po.RecordingError) as err:
        po.load_rosbag(ros2_bag, **kwargs)
    assert message in str(err.value)


@pytest.fixture(scope="module")
def ros1_bag(truth, tmp_path_factory):
    """ROS 1: mono16 images, CameraInfo, and TF only: odom -> base_link on /tf at 50 Hz; odom -> world,
    base_link -> camera_link -> camera_optical_frame on /tf_static. world is not the root (an inverse edge)."""
    m = _Msgs(ros1=True)
    T_odom_world = _T(Rotation.from_euler("xyz", [0.1, 0.2, -0.3]).as_matrix(), [1.0, -2.0, 0.5])
    T_link_optical = _T(Rotation.from_euler("xyz", [-0.1, 0.05, 0.2]).as_matrix(), [0.01, 0.02, 0.03])
    T_body_link = T_BODY_CAMERA @ np.linalg.inv(T_link_optical)
    s = []
    for i, t in enumerate(IMAGE_STAMPS):
        grey = truth.images[i][..., 0].astype(np.uint16) * 257 + 3
        s.append(("/cam/image", IMG, t + 1_000_000, m.image(t, "/" + OPTICAL, grey, "mono16")))
        s.append(("/cam/camera_info", CINFO, t + 1_000_000, m.camera_info(t, OPTICAL)))
    for t in POSE_STAMPS:
        s.append(("/tf", TFM, t, m.tf([m.transform(t, "odom", "base_link", T_odom_world @ T_world_body(t))])))
    s.append(("/tf_static", TFM, T0, m.tf([m.transform(T0, "odom", "world", T_odom_world),
                                           m.transform(T0, "base_link", "camera_link", T_body_link),
                                           m.transform(T0, "camera_link", OPTICAL, T_link_optical)])))
    return _write(tmp_path_factory.mktemp("ros1") / "run.bag", m, s)


def test_ros1_tf_chain_loads_the_simulated_cameras(ros1_bag, truth):
    out = read_rosbag(ros1_bag, image_topic="/cam/image", world_frame="world")
    rec = out.recording
    assert out.camera_frame == OPTICAL  # from the images' header.frame_id
    assert rec.images.dtype == np.uint16 and rec.images.shape == (N_IMAGES, H, W, 1)
    np.testing.assert_array_equal(rec.images[..., 0], truth.images[..., 0].astype(np.uint16) * 257 + 3)
    _assert_cameras(rec, truth)
    with pytest.raises(po.RecordingError, match="frame 'map' is not in TF; its frames are: base_link"):
        po.load_rosbag(ros1_bag, image_topic="/cam/image", world_frame="map")
    with pytest.warns(po.PeeroptWarning, match="not named \\*_optical_frame"):  # the camera body frame
        po.load_rosbag(ros1_bag, image_topic="/cam/image", world_frame="world", camera_frame="camera_link")


def test_without_rosbags_the_error_names_the_extra(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(po.RecordingError, match=r"pip install peeropt\[ros\]"):
        po.load_rosbag(tmp_path, image_topic="/cam/image", pose_topic="/odom")


@pytest.fixture(scope="module")
def mcap_bag(truth, tmp_path_factory):
    """ROS 2 MCAP: PNG-compressed mono8 images, a PoseStamped of the body; float 32FC1 images with
    plumb_bob distortion beside them."""
    m = _Msgs(ros1=False)
    s = []
    D = (-0.12, 0.03, 0.002, -0.001, 0.0)
    for i, t in enumerate(IMAGE_STAMPS):
        s.append(("/cam/compressed", "sensor_msgs/msg/CompressedImage", t, m.compressed(t, OPTICAL,
                                                                                         truth.images[i][..., 0])))
        s.append(("/cam/distorted", IMG, t, m.image(t, OPTICAL, _distorted(T_world_camera(t), D), "32FC1")))
        s.append(("/cam/distorted_info", CINFO, t, m.camera_info(t, OPTICAL, D=D)))
        s.append(("/cam/fisheye", IMG, t, m.image(t, OPTICAL, _distorted(T_world_camera(t), FISHEYE, True),
                                                  "32FC1")))
        s.append(("/cam/fisheye_info", CINFO, t, m.camera_info(t, OPTICAL, D=FISHEYE, model="equidistant")))
    for t in POSE_STAMPS[::2]:  # 25 Hz
        s.append(("/body_pose", "geometry_msgs/msg/PoseStamped", t, m.pose_stamped(t, "map", T_world_body(t))))
    return _write(tmp_path_factory.mktemp("mcap") / "bag", m, s, storage=StoragePlugin.MCAP), D


FISHEYE = (0.08, -0.02, 0.004, -0.001)


def _distorted(T, D, fisheye=False):
    """The first texture band seen through a plumb_bob (or equidistant) lens, float32: each pixel's ray from
    OpenCV's inverse of the lens model."""
    uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1).reshape(-1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    undistort = cv2.fisheye.undistortPoints if fisheye else cv2.undistortPoints
    xy = undistort(uv[:, None], K, np.asarray(D), criteria=criteria)[:, 0]
    d = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ T[:3, :3].T
    X = T[:3, 3] + d * ((DISTANCE - T[2, 3]) / d[:, 2:3])
    return smooth_texture(X[:, 0], X[:, 1]).reshape(H, W).astype(np.float32)


def test_mcap_compressed_images_posestamped_and_extrinsic(mcap_bag, truth):
    bag, _ = mcap_bag
    q = Rotation.from_matrix(T_BODY_CAMERA[:3, :3]).as_quat()
    seven = [*T_BODY_CAMERA[:3, 3], *q]
    rec = po.load_rosbag(bag, image_topic="/cam/compressed", pose_topic="/body_pose", T_body_camera=seven,
                         intrinsics=(FX, FY, CX, CY), every=2, start=0.1, end=0.7)
    # The window (log time from the bag's first message at T0) holds images 1..6; every 2nd: 1, 3, 5.
    np.testing.assert_array_equal(rec.images[..., 0], truth.images[[1, 3, 5], ..., 0])
    _assert_cameras(rec, truth, [1, 3, 5])
    # The bare .mcap file inside the bag directory reads the same.
    (mcap_file,) = bag.glob("*.mcap")
    again = po.load_rosbag(mcap_file, image_topic="/cam/compressed", pose_topic="/body_pose",
                           T_body_camera=T_BODY_CAMERA, intrinsics=(FX, FY, CX, CY), every=2, start=0.1, end=0.7)
    np.testing.assert_array_equal(again.images, rec.images)
    np.testing.assert_allclose(again.rotation, rec.rotation, atol=1e-12)


def test_a_posestamped_body_needs_its_frame_and_tf(mcap_bag):
    bag, _ = mcap_bag
    kw = {"image_topic": "/cam/compressed", "pose_topic": "/body_pose", "camera_frame": OPTICAL,
          "intrinsics": (FX, FY, CX, CY)}
    with pytest.raises(po.RecordingError, match="name no body frame; give body_frame"):
        po.load_rosbag(bag, **kw)
    with pytest.raises(po.RecordingError, match="no TF topics"):
        po.load_rosbag(bag, body_frame="base_link", **kw)


@pytest.mark.parametrize("topic, D", [("/cam/distorted", None), ("/cam/fisheye", FISHEYE)],
                         ids=["plumb_bob", "equidistant"])
def test_distorted_images_are_undistorted_to_the_pinhole_truth(mcap_bag, topic, D):
    bag, D = mcap_bag[0], D or mcap_bag[1]
    kw = {"image_topic": topic, "pose_topic": "/body_pose", "T_body_camera": T_BODY_CAMERA}
    out = read_rosbag(bag, camera_info_topic=topic + "_info", **kw)
    rec = out.recording
    assert out.distortion == D and rec.images.dtype == np.float32
    np.testing.assert_array_equal(rec.fx, FX)  # K kept
    raw = po.load_rosbag(bag, intrinsics=(FX, FY, CX, CY), **kw)
    inner = (slice(None), slice(3, -3), slice(3, -3))  # near the border undistortion has no source pixels
    pinhole = np.stack([render_plane(T[:3, :3], T[:3, 3], FX, W, H, DISTANCE, smooth_texture, cx=CX, cy=CY,
                                     fy=FY)[0] for T in map(T_world_camera, IMAGE_STAMPS)])
    err = np.abs(rec.images[..., 0] - pinhole)[inner].max()
    err_raw = np.abs(raw.images[..., 0] - pinhole)[inner].max()
    assert err < 8e-3 and err_raw > 10 * err  # bilinear resampling error only; the lens moved pixels far more
    with pytest.raises(po.RecordingError, match=f"declares {out.distortion_model} distortion"):
        po.load_rosbag(bag, camera_info_topic=topic + "_info", undistort=False, **kw)


def test_slerp_is_exact_at_constant_rate_and_takes_the_short_arc():
    from peeropt._io.rosbag import _quat_matrix, _slerp

    axis = np.array([0.0, 0.6, 0.8])
    q = lambda a: np.r_[axis * math.sin(a / 2), math.cos(a / 2)]  # noqa: E731
    for a in (1e-7, 0.3, 2.5):
        got = _quat_matrix(_slerp(q(0.0), q(a), 0.25))
        np.testing.assert_allclose(got, Rotation.from_rotvec(axis * a * 0.25).as_matrix(), atol=1e-14)
    # -q is the same rotation: interpolate the short way.
    got = _quat_matrix(_slerp(q(0.0), -q(0.4), 0.5))
    np.testing.assert_allclose(got, Rotation.from_rotvec(axis * 0.2).as_matrix(), atol=1e-14)


def test_commands_point_a_bag_at_convert_bag(tmp_path, capsys):
    """A bag given where a recording is expected is recognised and answered with the command that converts it."""
    from peeropt._cli.main import main

    bag = tmp_path / "walk.mcap"
    bag.write_bytes(b"\x89MCAP0\r\n")
    rc = main(["integrate", str(bag), "--distance", "3", "--out", str(tmp_path / "x.png")])
    assert rc == 2
    assert "convert-bag" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
