"""rmw_zenoh's names and formats (robotd/ros2/): keys, tokens, attachment, GID, CDR, covariance, stamps.

Where an independent implementation exists it is the reference: zenoh-ext's own serialiser for the attachment,
the system's libxxhash for the GID's hash, zenoh-ros2-sdk's token parser and RIHS01 hashing, rosbags' CDR
deserialiser.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import random

import numpy as np
import pytest

from robotd.estimator.camera_model import Mount as CameraMount
from robotd.estimator.camera_model import mount_rotation
from robotd.messages import Pose
from robotd.ros2 import keys, messages
from robotd.ros2.keys import BEST_EFFORT, TYPE_HASH_UNSUPPORTED, Node, Qos, attachment, gid, xxh3_128
from robotd.ros2.messages import IMU, ODOMETRY, TF_MESSAGE, UNOBSERVED_VARIANCE, Mount, RosMessages, pose_covariance

ZID = "404841a0e80886175b2171aad47200ed"
ODOM_RIHS01 = "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"


def a_pose(**kw) -> Pose:
    base = dict(t_ns=1_234_567_890_123, seq=7, x_m=1.25, y_m=-0.5, yaw_rad=2.5, vx_mps=0.3, yaw_rate_rps=-0.2,
                cov=[1e-4, 2e-6, 3e-7, 2e-6, 4e-4, 5e-7, 3e-7, 5e-7, 6e-5], quality=0.8, source="fused")  # fmt: skip
    return Pose(**{**base, **kw})


# -- keys ------------------------------------------------------------------------------------------------------


def test_jazzy_keys_and_tokens_are_rmw_zenohs():
    node = Node(0, ZID, 0, "robotd", "/")
    pub = node.publisher(1, "/odom", ODOMETRY, ODOM_RIHS01, Qos(depth=10))
    assert node.token() == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/robotd"
    assert pub.key == f"0/odom/nav_msgs::msg::dds_::Odometry_/{ODOM_RIHS01}"
    odom = f"%odom/nav_msgs::msg::dds_::Odometry_/{ODOM_RIHS01}"
    assert pub.token == f"@ros2_lv/0/{ZID}/0/1/MP/%/%/robotd/{odom}/::,10:,:,:,,"
    assert pub.gid == gid(pub.token) and len(pub.gid) == 16


def test_humble_keys_carry_type_hash_not_supported_and_the_namespace():
    node = Node(3, ZID, 0, "robotd", "/robot1")
    pub = node.publisher(2, "tf", TF_MESSAGE, TYPE_HASH_UNSUPPORTED, Qos(depth=100))
    assert node.token() == f"@ros2_lv/3/{ZID}/0/0/NN/%/%robot1/robotd"
    assert pub.topic == "/robot1/tf"  # relative: under the namespace
    assert pub.key == "3/robot1/tf/tf2_msgs::msg::dds_::TFMessage_/TypeHashNotSupported"
    assert pub.token.endswith("/MP/%/%robot1/robotd/%robot1%tf/tf2_msgs::msg::dds_::TFMessage_/TypeHashNotSupported"
                              "/::,100:,:,:,,")  # fmt: skip
    # an absolute topic stays where it is, as rcl resolves it
    assert node.publisher(1, "/odom", ODOMETRY, TYPE_HASH_UNSUPPORTED, Qos()).key.startswith("3/odom/")


def test_names_are_mangled_and_resolved_as_rcl_and_rmw_zenoh_do():
    assert keys.mangle("/") == "%" and keys.mangle("/a/b") == "%a%b"
    assert keys.qualified_topic("/", "odom") == "/odom" and keys.qualified_topic("/r1", "odom") == "/r1/odom"
    assert keys.qualified_topic("/r1", "/odom") == "/odom"
    assert keys.dds_type_name("sensor_msgs/msg/Imu") == "sensor_msgs::msg::dds_::Imu_"


def test_qos_elides_rmw_zenohs_defaults():
    assert Qos(depth=42).token_part() == "::,:,:,:,,"  # reliable, volatile, keep last 42: all defaults
    assert Qos(depth=10).token_part() == "::,10:,:,:,,"
    assert Qos(reliability=BEST_EFFORT, depth=5).token_part() == "2::,5:,:,:,,"


def test_tokens_parse_with_an_independent_parser():
    from zenoh_ros2_sdk.discovery import _parse_liveliness_keyexpr
    from zenoh_ros2_sdk.qos import QosProfile, QosReliability

    node = Node(0, ZID, 0, "robotd", "/robot1")
    pub = node.publisher(3, "imu", IMU, "RIHS01_" + "ab" * 32, Qos(reliability=BEST_EFFORT, depth=5))
    parsed = _parse_liveliness_keyexpr(pub.token)
    assert parsed is not None
    assert (parsed["domain_id"], parsed["session_id"], parsed["node_id"], parsed["entity_id"], parsed["kind"]) == (
        0, ZID, 0, 3, "MP")  # fmt: skip
    assert (parsed["namespace"], parsed["node_name"], parsed["qualified_name"]) == ("/robot1", "robotd", "/robot1/imu")
    assert parsed["dds_type"] == "sensor_msgs::msg::dds_::Imu_" and parsed["type_hash"] == "RIHS01_" + "ab" * 32
    qos = QosProfile.decode(parsed["qos"])
    assert qos.reliability == QosReliability.BEST_EFFORT and qos.history_depth == 5


# -- attachment and GID ----------------------------------------------------------------------------------------


def test_the_attachment_is_what_zenoh_ext_serialises():
    import zenoh.ext as ze

    g = bytes(range(16))
    raw = attachment(42, 1_700_000_000_123_456_789, g)
    assert len(raw) == 33 and raw[16] == 16
    assert raw == ze.z_serialize((ze.Int64(42), ze.Int64(1_700_000_000_123_456_789), g)).to_bytes()
    assert keys.parse_attachment(raw) == (42, 1_700_000_000_123_456_789, g)
    with pytest.raises(ValueError):
        keys.parse_attachment(raw[:-1])


def _libxxhash():
    name = ctypes.util.find_library("xxhash")
    if name is None:
        pytest.skip("libxxhash is not installed here")
    lib = ctypes.CDLL(name)

    class H128(ctypes.Structure):
        _fields_ = [("low64", ctypes.c_uint64), ("high64", ctypes.c_uint64)]

    lib.XXH3_128bits.restype = H128
    lib.XXH3_128bits.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    return lib


def test_xxh3_128_equals_libxxhash_at_every_length_class():
    lib = _libxxhash()
    rng = random.Random(3)
    for n in [*range(0, 260), 1023, 1024, 1025, 2048, 2049, 4100]:  # every branch: 0-16, 17-128, 129-240, long
        data = bytes(rng.randrange(256) for _ in range(n))
        h = lib.XXH3_128bits(data, n)
        assert xxh3_128(data) == (h.low64, h.high64), n


def test_the_gid_is_the_tokens_xxh3_low_half_first():
    lib = _libxxhash()
    token = Node(0, ZID, 0, "robotd").publisher(1, "/odom", ODOMETRY, ODOM_RIHS01, Qos()).token
    h = lib.XXH3_128bits(token.encode(), len(token))
    assert gid(token) == h.low64.to_bytes(8, "little") + h.high64.to_bytes(8, "little")


# -- messages --------------------------------------------------------------------------------------------------


def test_type_hashes_agree_with_an_independent_rihs01_implementation():
    from zenoh_ros2_sdk.utils import compute_type_hash_from_msg

    m = RosMessages("jazzy")
    for ros_type in (ODOMETRY, TF_MESSAGE, IMU):
        text, _ = m.store.generate_msgdef(ros_type, ros_version=2)
        own, *deps = text.split("=" * 80 + "\n")
        dependencies = {}
        for d in deps:
            head, body = d.split("\n", 1)
            pkg, name = head.removeprefix("MSG: ").split("/")
            dependencies[f"{pkg}/msg/{name}"] = body
        assert m.type_hash(ros_type) == compute_type_hash_from_msg(ros_type, own, dependencies)
    assert RosMessages("humble").type_hash(ODOMETRY) == TYPE_HASH_UNSUPPORTED


def test_the_pose_covariance_goes_into_x_y_and_yaw_of_the_6x6():
    cov3 = np.arange(1.0, 10.0)
    c = pose_covariance(cov3).reshape(6, 6)
    assert c[np.ix_((0, 1, 5), (0, 1, 5))].ravel().tolist() == cov3.tolist()
    assert c[2, 2] == c[3, 3] == c[4, 4] == UNOBSERVED_VARIANCE
    rest = c.copy()
    rest[np.ix_((0, 1, 5), (0, 1, 5))] = 0
    rest[2, 2] = rest[3, 3] = rest[4, 4] = 0
    assert not rest.any()


@pytest.mark.parametrize("distro", ["jazzy", "humble"])
def test_odometry_round_trips_through_cdr(distro):
    m = RosMessages(distro, odom="odom", base_link="base_link")
    pose = a_pose()
    raw = m.odometry(pose, stamp_ns=1_700_000_000_250_000_001)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR, little-endian
    msg = m.store.deserialize_cdr(raw, ODOMETRY)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 250_000_001)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.25, -0.5, 0.0)
    assert math.isclose(2 * math.atan2(q.z, q.w), 2.5, abs_tol=1e-12) and q.x == q.y == 0.0
    assert msg.pose.covariance.tolist() == pose_covariance(pose.cov).tolist()
    assert (msg.twist.twist.linear.x, msg.twist.twist.angular.z) == (0.3, -0.2)


def test_tf_carries_the_pose_and_the_mounts():
    m = RosMessages("jazzy", odom="map_odom", base_link="robot")
    pose = a_pose()
    tf = m.store.deserialize_cdr(m.tf_pose(pose, 5), TF_MESSAGE).transforms
    assert len(tf) == 1 and (tf[0].header.frame_id, tf[0].child_frame_id) == ("map_odom", "robot")
    assert (tf[0].transform.translation.x, tf[0].transform.translation.y) == (1.25, -0.5)
    cam = CameraMount(0.12, 0.01, 0.2, 0.1, 0.05)
    mounts = [Mount("robot", "camera_link", (cam.x_m, cam.y_m, cam.height_m), mount_rotation(cam)),
              Mount("robot", "imu_link", (0.0, 0.0, 0.0), np.eye(3))]  # fmt: skip
    tf = m.store.deserialize_cdr(m.tf_mounts(mounts, 9), TF_MESSAGE).transforms
    assert [t.child_frame_id for t in tf] == ["camera_link", "imu_link"]
    r = tf[0].transform.rotation
    assert np.allclose(_rotation(r.x, r.y, r.z, r.w), mount_rotation(cam), atol=1e-12)
    assert (tf[0].transform.translation.x, tf[0].transform.translation.z) == (0.12, 0.2)


def _rotation(x, y, z, w) -> np.ndarray:
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def test_matrix_quaternion_inverts_every_kind_of_rotation():
    rng = np.random.default_rng(4)
    cases = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        cases.append(q * np.sign(np.linalg.det(q)))
    for r in cases:
        q = messages.matrix_quaternion(r)
        assert math.isclose(sum(c * c for c in q), 1.0, abs_tol=1e-12) and q[3] >= 0
        assert np.allclose(_rotation(*q), r, atol=1e-12)


def test_imu_has_no_orientation_and_its_readings_in_its_frame():
    m = RosMessages("jazzy")
    msg = m.store.deserialize_cdr(m.imu((0.1, -0.2, 0.3), (9.8, 0.0, -0.1), 12, "imu_link"), IMU)
    assert msg.header.frame_id == "imu_link" and msg.orientation_covariance[0] == -1.0
    assert (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z) == (0.1, -0.2, 0.3)
    assert (msg.linear_acceleration.x, msg.linear_acceleration.z) == (9.8, -0.1)
    assert not msg.angular_velocity_covariance.any() and not msg.linear_acceleration_covariance.any()


# -- stamps ----------------------------------------------------------------------------------------------------


def test_stamps_keep_the_frames_spacing_and_anchor_a_recordings_clock():
    from robotd.daemon.ros2 import RosClock

    live = RosClock()
    live.first_pose(t_ns=5_000_000_000_000, arrival_ns=5_000_002_000_000)  # a live frame, 2 ms old
    assert live.stamp_ns(5_000_000_000_000) - live.stamp_ns(4_000_000_000_000) == 1_000_000_000_000
    assert live.stamp_ns(0) == live.offset_ns  # CLOCK_REALTIME − CLOCK_MONOTONIC: untouched
    replay = RosClock()
    wall = replay.offset_ns
    replay.first_pose(t_ns=1_000, arrival_ns=7_000_000_000_000)  # a recording's clock, far from this machine's
    assert replay.stamp_ns(1_000) == 7_000_000_000_000 + wall  # the first pose is stamped with when it came
    assert replay.stamp_ns(2_001_000) - replay.stamp_ns(1_000) == 2_000_000


# -- the bench's comparison ------------------------------------------------------------------------------------


def test_the_bench_compares_ros2_on_against_off():
    from robotd.bench.daemon import _after, ros2_comparison

    assert _after([10_000_000, 22_000_000, 31_000_000], [9_000_000, 20_000_000]) == {"p50": 1.5, "p99": 1.99}
    row = {"latency_ms_p50_median": 1.2, "cpu_share_daemon_process": 0.5, "frames_dropped": 0, "frames_published": 10}
    on = {**row, "latency_ms_p50_median": 1.35, "cpu_share_daemon_process": 0.53, "odom_received": 10,
          "odom_after_pose_ms": {"p50": 0.2}}  # fmt: skip
    text = ros2_comparison([row, on, {**on, "preview_hz": 30.0, "previews_received": 40, "frames_dropped": 0}])
    assert "(+0.150 ms; target ≤ +0.2)" in text and "(+3.0 % of a core; target ≤ +5 %)" in text
    assert "40 previews, 0 frames dropped" in text
    assert ros2_comparison([{"error": "x"}, on, on]).startswith("ros2 comparison: a run failed")
