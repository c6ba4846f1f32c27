"""A real daemon's ROS 2 topics, received by an independent rmw_zenoh client (zenoh-ros2-sdk) on loopback.

zenoh-ros2-sdk finds message definitions in a folder of .msg files (written here from rosbags' type store) and
would otherwise clone ROS's message repositories: the fixture gives it the folder and makes any clone fail, so
the test never touches the network. It computes the RIHS01 type hashes from those definitions itself, so a
sample arrives only if robotd's key expression is the one an rmw_zenoh subscriber computes.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh

from robotd.estimator.camera_model import mount_rotation
from robotd.messages import Health, Imu, Pose
from robotd.recording import load as read_recording
from robotd.ros2.keys import gid, parse_attachment
from robotd.ros2.messages import UNOBSERVED_VARIANCE, pose_covariance
from tests.e2e.imu_drive import imu_drive_path
from tests.e2e.zenoh_helpers import free_port, loopback_config

pytestmark = pytest.mark.e2e

TYPES = ("nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage", "sensor_msgs/msg/Imu")


@pytest.fixture(scope="session")
def msg_dir(tmp_path_factory) -> Path:
    """<pkg>/msg/<Type>.msg for the three types and everything they contain, from rosbags' Jazzy definitions."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    out = tmp_path_factory.mktemp("msg")
    for ros_type in TYPES:
        text, _ = store.generate_msgdef(ros_type, ros_version=2)
        own, *nested = text.split("=" * 80 + "\n")
        pkg, _, name = ros_type.split("/")
        defs = {(pkg, name): own}
        for d in nested:
            head, body = d.split("\n", 1)
            p, n = head.removeprefix("MSG: ").split("/")
            defs[(p, n)] = body
        for (p, n), body in defs.items():
            (out / p / "msg").mkdir(parents=True, exist_ok=True)
            (out / p / "msg" / f"{n}.msg").write_text(body)
    return out


@pytest.fixture
def ros_sdk(msg_dir, monkeypatch):
    """zenoh-ros2-sdk on a session that listens on a loopback port (returned) for the daemon to connect to."""
    import zenoh_ros2_sdk._cache as cache
    import zenoh_ros2_sdk.message_registry as registry
    from zenoh_ros2_sdk.session import ZenohSession

    def no_network(*args, **kwargs):
        raise AssertionError("zenoh-ros2-sdk tried to fetch message definitions from the network")

    monkeypatch.setattr(registry, "clone_to_cache", no_network)
    monkeypatch.setattr(cache, "clone_to_cache", no_network)
    monkeypatch.setattr(registry, "get_repository_for_package", lambda name: None)
    monkeypatch.setattr(registry, "_registry", registry.MessageRegistry(str(msg_dir)))
    port = free_port()
    # Its own default connects to a router on 7447 and gossips: here it only listens, on 127.0.0.1.
    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", f'listen/endpoints=["tcp/127.0.0.1:{port}"];connect/endpoints=[];'
                       "scouting/gossip/enabled=false;scouting/multicast/enabled=false")  # fmt: skip
    monkeypatch.delenv("ZENOH_SESSION_CONFIG_URI", raising=False)
    ZenohSession._instance = None
    sdk = ZenohSession.get_instance("127.0.0.1", port)
    try:
        yield sdk, port
    finally:
        sdk.close()
        ZenohSession._instance = None


class Received:
    """Every message a callback got (callbacks run on zenoh's threads)."""

    def __init__(self) -> None:
        self.items: list = []
        self._lock = threading.Lock()

    def __call__(self, item) -> None:
        with self._lock:
            self.items.append(item)


def run_daemon(tmp_path: Path, port: int, rec: Path, **sections) -> subprocess.CompletedProcess:
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "e2e", "encoder": {"driver": "none"}, "control": {"socket": None},
                                   "zenoh": loopback_config(connect=port), **sections}))  # fmt: skip
    return subprocess.run([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay", str(rec)],
                          capture_output=True, text=True, timeout=180)  # fmt: skip


def json_keys(session, robot_id: str) -> dict[str, Received]:
    got = {name: Received() for name in ("pose", "health", "imu")}

    def on(sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[1]
        if name in got:
            got[name](json.loads(sample.payload.to_bytes()))

    for name in got:  # each key on its own: a robotd/<id>/** subscriber would also ask for the preview
        session.declare_subscriber(f"robotd/{robot_id}/{name}", on)
    return got


def yaw_of(q) -> float:
    return 2 * math.atan2(q.z, q.w)


def test_rmw_zenoh_subscribers_get_odom_and_tf_equal_to_the_json_poses(ros_sdk, short_drive, tmp_path):
    from zenoh_ros2_sdk import ROS2Subscriber
    from zenoh_ros2_sdk.discovery import _parse_liveliness_keyexpr

    sdk, port = ros_sdk
    odom, tf = Received(), Received()
    subs = [ROS2Subscriber("/odom", "nav_msgs/msg/Odometry", odom), ROS2Subscriber("/tf", "tf2_msgs/msg/TFMessage", tf)]
    raw_odom = Received()  # the samples themselves, for their attachments
    sdk.session.declare_subscriber(subs[0].keyexpr, lambda s: raw_odom((s.attachment.to_bytes(), s.encoding)))
    tokens = Received()
    sdk.session.liveliness().declare_subscriber(
        "@ros2_lv/0/**", lambda s: tokens((str(s.key_expr), s.kind == zenoh.SampleKind.PUT))
    )
    got = json_keys(sdk.session, "e2e")
    done = run_daemon(tmp_path, port, short_drive, ros2={"enabled": True})
    assert done.returncode == 0, done.stderr
    for s in subs:
        s.close()

    poses = [Pose.model_validate(p) for p in got["pose"].items]
    assert len(poses) > 100 and len(odom.items) == len(poses)  # every pose, as Odometry
    offsets = set()
    for p, o in zip(poses, odom.items, strict=True):
        assert (o.header.frame_id, o.child_frame_id) == ("odom", "base_link")
        assert (o.pose.pose.position.x, o.pose.pose.position.y) == (p.x_m, p.y_m)
        assert math.isclose(math.remainder(yaw_of(o.pose.pose.orientation) - p.yaw_rad, math.tau), 0, abs_tol=1e-12)
        assert o.pose.covariance.tolist() == pose_covariance(p.cov).tolist()
        assert o.pose.covariance[14] == UNOBSERVED_VARIANCE
        assert (o.twist.twist.linear.x, o.twist.twist.angular.z) == (p.vx_mps, p.yaw_rate_rps)
        offsets.add(o.header.stamp.sec * 1_000_000_000 + o.header.stamp.nanosec - p.t_ns)
    assert len(offsets) == 1  # stamps are the frames' times, moved by one offset

    # /tf: odom → base_link with every pose, and the camera's mount (from the recording's calibration)
    moving = [t for m in tf.items for t in m.transforms if t.child_frame_id == "base_link"]
    mounts = [t for m in tf.items for t in m.transforms if t.child_frame_id == "camera_link"]
    assert [(t.transform.translation.x, t.transform.translation.y) for t in moving] == [(p.x_m, p.y_m) for p in poses]
    assert mounts and all(t.header.frame_id == "base_link" for t in mounts)
    cam = read_recording(short_drive).camera.mount
    t = mounts[0].transform
    assert (t.translation.x, t.translation.y, t.translation.z) == (cam.x_m, cam.y_m, cam.height_m)
    r = t.rotation
    q = np.array([r.x, r.y, r.z, r.w])
    x, y, z, w = q
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    assert np.allclose(rot, mount_rotation(cam), atol=1e-12)

    # The liveliness tokens: the node and its two publishers, as an rmw_zenoh graph cache parses them
    daemons = [(k, is_put) for k, is_put in tokens.items if k.split("/")[2] != sdk.session_id]  # not the SDK's own
    put = [k for k, is_put in daemons if is_put]
    assert sum(k.split("/")[5] == "NN" for k in put) == 1
    endpoints = {p["qualified_name"]: p for p in map(_parse_liveliness_keyexpr, put) if p is not None}
    assert set(endpoints) == {"/odom", "/tf"}
    assert endpoints["/odom"]["dds_type"] == "nav_msgs::msg::dds_::Odometry_"
    assert endpoints["/odom"]["type_hash"] == subs[0].type_hash  # the hash zenoh-ros2-sdk computed itself
    assert {k for k, is_put in daemons if not is_put} == set(put)  # withdrawn at shutdown

    # Each sample's attachment: sequence numbers from 1, and the GID of the publisher's token
    odom_token = next(k for k in put if "/%odom/" in k)
    seqs = []
    for raw, _ in raw_odom.items:
        seq, _, g = parse_attachment(raw)
        seqs.append(seq)
        assert g == gid(odom_token)
    assert seqs == list(range(1, len(poses) + 1))


def test_humble_mode_publishes_type_hash_not_supported_keys_under_the_namespace(ros_sdk, short_drive, tmp_path):
    from zenoh_ros2_sdk import ROS2Subscriber

    sdk, port = ros_sdk
    odom = Received()
    sub = ROS2Subscriber("/robot1/odom", "nav_msgs/msg/Odometry", odom, type_hash="TypeHashNotSupported")
    assert sub.keyexpr == "0/robot1/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    tokens = Received()
    sdk.session.liveliness().declare_subscriber("@ros2_lv/**", lambda s: tokens(str(s.key_expr)))
    got = json_keys(sdk.session, "e2e")
    done = run_daemon(tmp_path, port, short_drive,
                      ros2={"enabled": True, "distro": "humble", "namespace": "/robot1", "odom_topic": "odom",
                            "tf_topic": "tf"})  # fmt: skip
    assert done.returncode == 0, done.stderr
    sub.close()
    assert "preview: 0 JPEGs sent" in done.stderr  # nobody subscribed to robotd/e2e/image: none made
    assert len(odom.items) == len(got["pose"].items) > 100
    publishers = {k for k in tokens.items if "/MP/" in k and k.split("/")[2] != sdk.session_id}
    assert len(publishers) == 2 and all(k.split("/")[11] == "TypeHashNotSupported" for k in publishers)
    assert all(k.split("/")[7:10] in (["%robot1", "robotd", "%robot1%odom"], ["%robot1", "robotd", "%robot1%tf"])
               for k in publishers)  # fmt: skip


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return imu_drive_path(tmp_path_factory)


def test_each_imu_reading_goes_to_the_imu_key_and_ros(ros_sdk, imu_drive, tmp_path):
    from zenoh_ros2_sdk import ROS2Subscriber

    sdk, port = ros_sdk
    ros_imu, odom = Received(), Received()
    subs = [ROS2Subscriber("/imu", "sensor_msgs/msg/Imu", ros_imu),
            ROS2Subscriber("/odom", "nav_msgs/msg/Odometry", odom)]  # fmt: skip
    got = json_keys(sdk.session, "e2e")
    done = run_daemon(tmp_path, port, imu_drive, ros2={"enabled": True})
    assert done.returncode == 0, done.stderr
    for s in subs:
        s.close()
    rec = read_recording(imu_drive)
    readings = [Imu.model_validate(m) for m in got["imu"].items]
    health = Health.model_validate(got["health"].items[-1])
    # Every reading the daemon had (the recording's up to its last frame), in order, with the recording's values
    n = health.imu_samples
    assert len(readings) == n and 0 < n <= len(rec.imu)
    assert [r.t_ns for r in readings] == rec.imu.t_ns[:n].tolist()
    assert np.array_equal(np.array([r.gyro_rps for r in readings]), rec.imu.gyro[:n])
    # On ROS: those from the first pose on, stamped on the poses' time line, in the IMU's frame
    poses = [Pose.model_validate(p) for p in got["pose"].items]
    offset = odom.items[0].header.stamp.sec * 1_000_000_000 + odom.items[0].header.stamp.nanosec - poses[0].t_ns
    assert 0 < len(ros_imu.items) <= len(readings)
    by_t = {r.t_ns: r for r in readings}
    for m in ros_imu.items:
        r = by_t[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec - offset]
        assert m.header.frame_id == "imu_link" and m.orientation_covariance[0] == -1.0
        assert (m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) == r.gyro_rps
        assert (m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) == r.accel_mps2
