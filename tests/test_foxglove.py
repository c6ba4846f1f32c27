"""`robotd foxglove` (robotd/laptop/foxglove.py): a real Zenoh peer on 127.0.0.1 (scouting off) publishing a
robot's keys per robotd/messages.py, the bridge with the SDK's WebSocket server, and a plain WebSocket client
(robotd/bench/foxglove.py: websockets, subprotocol foxglove.sdk.v1, protobuf decoded from the advertised schema
with google.protobuf) that checks serverInfo, the advertise, subscribes and decodes the data back to what was
published. The command itself as a process: port in use, SIGTERM and its summary."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading

import cv2
import foxglove
import numpy as np
import pytest

from robotd.bench.foxglove import FoxgloveClient, _wait_line
from robotd.config import Config
from robotd.estimator.camera_model import Mount, mount_rotation
from robotd.estimator.imu import mount_rotation as imu_rotation
from robotd.estimator.se2 import quaternion_to_yaw
from robotd.laptop.foxglove import Bridge, PathTrace, WallClock, _robot_topics, mounts_from_status, start_server
from robotd.laptop.listen import open_session, zenoh_config
from robotd.loopback import free_port, loopback_config
from robotd.loopback import open_session as open_loopback
from robotd.messages import CameraMount, Health, ImageInfo, Imu, ImuMount, Mounts, Pose, Status, key

ROBOTD = [sys.executable, "-m", "robotd.cli"]
TOPICS = ["pose", "tf", "path", "robotd/pose", "health", "imu", "camera/image", "camera/info"]


def pose(seq: int) -> Pose:
    return Pose(t_ns=5_000_000_000 + seq * 8_333_333, seq=seq, x_m=0.01 * seq, y_m=-0.002 * seq, yaw_rad=0.03 * seq,
                vx_mps=0.12, yaw_rate_rps=0.4, cov=[1e-6, 0, 0, 0, 1e-6, 0, 0, 0, 1e-4], quality=0.8,
                source="fused")  # fmt: skip


def health(state: str = "ok") -> Health:
    return Health(state=state, t_ns=1, fps=120.0, frames_dropped=2, worker_restarts=0, latency_ms_p50=1.0,
                  latency_ms_p99=2.5, led_duty=0.4, encoder_invalid=0, uptime_s=3.0, grey_level=101.5)  # fmt: skip


def preview() -> tuple[bytes, ImageInfo]:
    img = np.tile(np.arange(64, dtype=np.uint8) * 4, (48, 1))
    ok, jpeg = cv2.imencode(".jpg", img)
    assert ok
    return jpeg.tobytes(), ImageInfo(t_ns=5_100_000_000, seq=12, width=64, height=48, grey_level=126.0, led_duty=0.35)


class Running:
    """The bridge as `serve` wires it (server on an ephemeral port, a client-mode session to the robot's peer),
    pumped on a thread."""

    def __init__(self, robot: str, zport: int) -> None:
        self.ctx = foxglove.Context()
        self.bridge = Bridge(robot, self.ctx)
        self.server = start_server(self.ctx, self.bridge, "127.0.0.1", 0)
        self.session = open_session(zenoh_config([f"tcp/127.0.0.1:{zport}"], None))
        self.bridge.attach(self.session)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.bridge.pump(0.02)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.bridge.detach()
        self.session.close()
        self.server.stop()
        self.bridge.close()


def _rotation(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The rotation matrix of a unit quaternion (xyzw)."""
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip


def publish_until(put, done, what: str, limit: int = 1000) -> int:
    """Puts (put(i)) until done() holds: a new subscription takes a moment to reach the publisher."""
    for i in range(limit):
        put(i)
        if done(0.02):
            return i + 1
    pytest.fail(f"{what}: not delivered after {limit} puts")


def test_the_bridge_advertises_a_robot_when_it_appears_and_delivers_its_keys_decoded():
    zport = free_port()
    with open_loopback(loopback_config(listen=zport)) as robot:
        cam_mount = {"x_m": 0.1, "y_m": 0.02, "height_m": 0.25, "pitch_rad": 0.05, "yaw_rad": 0.1}
        imu_mount = {"roll_rad": 0.0, "pitch_rad": 0.0, "yaw_rad": math.pi / 2}
        config = {"camera": {"calibration": {"mount": cam_mount}}, "imu": {"driver": "i2c", "mount": imu_mount}}
        status = Status(robot_id="alpha", version="test", health=None, config=config).model_dump_json()
        queryable = robot.declare_queryable(key("alpha", "status"), lambda q: q.reply(key("alpha", "status"), status))
        run = Running("*", zport)
        try:
            with FoxgloveClient(f"ws://127.0.0.1:{run.server.port}") as fg:
                assert fg.wait_for(lambda c: c.server_info is not None, 10)
                assert fg.subprotocol == "foxglove.sdk.v1" and fg.server_info["name"] == "robotd"
                assert fg.channels == {}
                pose_pub = robot.declare_publisher(key("alpha", "pose"))
                sent: dict[int, Pose] = {}

                def put_pose(_: int) -> None:
                    p = sent[len(sent)] = pose(len(sent))
                    pose_pub.put(p.model_dump_json())

                # Channels appear when the robot first does: its first pose makes all eight.
                wanted = [f"/alpha/{t}" for t in TOPICS]
                publish_until(put_pose, lambda t: fg.wait_for(lambda c: all(w in c.channels for w in wanted), t),
                              "advertise")  # fmt: skip
                assert not any(t.startswith("/beta/") for t in fg.channels)
                ch = fg.channels
                assert ch["/alpha/pose"]["encoding"] == "protobuf"
                assert ch["/alpha/pose"]["schemaName"] == "foxglove.PoseInFrame"
                assert ch["/alpha/tf"]["schemaName"] == "foxglove.FrameTransforms"
                assert ch["/alpha/path"]["schemaName"] == "foxglove.PosesInFrame"
                assert ch["/alpha/camera/image"]["schemaName"] == "foxglove.CompressedImage"
                health_schema = json.loads(ch["/alpha/health"]["schema"])
                assert ch["/alpha/health"]["schemaEncoding"] == "jsonschema"
                assert health_schema["title"] == "robotd.Health"
                assert health_schema["properties"] == Health.model_json_schema()["properties"]
                assert ch["/alpha/imu"]["schemaName"] == "robotd.Imu"

                fg.subscribe([w for w in wanted if not w.endswith("camera/image")])
                # The poses, until the subscription is through and 20 of them arrived.
                publish_until(put_pose, lambda t: fg.wait_for(lambda c: c.count("/alpha/pose") >= 20, t), "poses")
                got = fg.messages("/alpha/pose")
                seqs = [round(m.pose.position.x / 0.01) for m in got]
                assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
                for m, s in zip(got, seqs, strict=True):
                    p = sent[s]
                    assert m.frame_id == "alpha/odom"  # a fleet: each robot's own tree
                    assert (m.pose.position.x, m.pose.position.y, m.pose.position.z) == pytest.approx((p.x_m, p.y_m, 0))
                    o = m.pose.orientation
                    assert quaternion_to_yaw(o.x, o.y, o.z, o.w) == pytest.approx(p.yaw_rad)
                # Stamps keep the robot's own spacing, on this laptop's wall clock.
                stamps = [m.timestamp.seconds * 10**9 + m.timestamp.nanos for m in got]
                assert np.diff(stamps).tolist() == np.diff([sent[s].t_ns for s in seqs]).tolist()
                assert abs(stamps[0] - fg.data["/alpha/pose"][0][1]) < 10**9  # beside the server's log time
                tfs = [t for m in fg.messages("/alpha/tf") for t in m.transforms]
                odom_tfs = [t for t in tfs if t.child_frame_id == "alpha/base_link"]
                assert odom_tfs
                for t in odom_tfs:
                    p = sent[round(t.translation.x / 0.01)]
                    assert (t.parent_frame_id, t.child_frame_id) == ("alpha/odom", "alpha/base_link")
                    assert t.translation.y == pytest.approx(p.y_m)
                    r = t.rotation
                    assert quaternion_to_yaw(r.x, r.y, r.z, r.w) == pytest.approx(p.yaw_rad)
                # base_link → camera and → imu from the mounts in the daemon's status, re-sent once a second.
                assert fg.wait_for(lambda c: len(c.messages("/alpha/tf")) > len(odom_tfs), 10)
                mounts = {t.child_frame_id: t for m in fg.messages("/alpha/tf") for t in m.transforms
                          if t.parent_frame_id == "alpha/base_link"}  # fmt: skip
                assert set(mounts) == {"alpha/camera", "alpha/imu"}
                cam = mounts["alpha/camera"]
                assert (cam.translation.x, cam.translation.y, cam.translation.z) == pytest.approx((0.1, 0.02, 0.25))
                q = cam.rotation
                want = mount_rotation(Mount(0.1, 0.02, 0.25, 0.05, 0.1))
                assert _rotation(q.x, q.y, q.z, q.w) == pytest.approx(want, abs=1e-9)
                q = mounts["alpha/imu"].rotation
                assert _rotation(q.x, q.y, q.z, q.w) == pytest.approx(imu_rotation(0.0, 0.0, math.pi / 2), abs=1e-9)
                raw = fg.messages("/alpha/robotd/pose")
                assert Pose.model_validate(raw[-1]) in sent.values()
                # The path: its last pose is the robot's latest, every kept pose a published one.
                assert fg.wait_for(lambda c: c.count("/alpha/path") >= 1, 10)
                path = fg.messages("/alpha/path")[-1]
                assert path.frame_id == "alpha/odom" and len(path.poses) >= 2
                xs = {round(p.x_m, 9) for p in sent.values()} | {0.0}
                assert all(round(q.position.x, 9) in xs for q in path.poses)

                # health and imu, as published
                h = health("degraded")
                imu = Imu(t_ns=5_050_000_000, gyro_rps=(0.01, -0.02, 0.5), accel_mps2=(0.1, 0.2, 9.81))
                publish_until(lambda i: robot.put(key("alpha", "health"), h.model_dump_json()),
                              lambda t: fg.wait_for(lambda c: c.count("/alpha/health") >= 1, t), "health")  # fmt: skip
                assert Health.model_validate(fg.messages("/alpha/health")[0]) == h
                publish_until(lambda i: robot.put(key("alpha", "imu"), imu.model_dump_json()),
                              lambda t: fg.wait_for(lambda c: c.count("/alpha/imu") >= 1, t), "imu")  # fmt: skip
                m = fg.messages("/alpha/imu")[0]
                assert m["frame_id"] == "alpha/imu" and m["t_ns"] == imu.t_ns
                assert [m["angular_velocity"][a] for a in "xyz"] == list(imu.gyro_rps)
                assert [m["linear_acceleration"][a] for a in "xyz"] == list(imu.accel_mps2)

                # The preview is subscribed on Zenoh only while a Foxglove client subscribes to the camera.
                image_pub = robot.declare_publisher(key("alpha", "image"))
                assert not image_pub.matching_status.matching
                jpeg, info = preview()
                fg.subscribe(["/alpha/camera/image"])
                both = ["/alpha/camera/image", "/alpha/camera/info"]
                publish_until(lambda i: image_pub.put(jpeg, attachment=info.model_dump_json()),
                              lambda t: fg.wait_for(lambda c: all(c.count(b) for b in both), t), "image")  # fmt: skip
                img = fg.messages("/alpha/camera/image")[0]
                assert (img.format, img.data, img.frame_id) == ("jpeg", jpeg, "alpha/camera")
                assert ImageInfo.model_validate(fg.messages("/alpha/camera/info")[0]) == info
                fg.unsubscribe(["/alpha/camera/image"])
                for _ in range(500):
                    if not image_pub.matching_status.matching:
                        break
                    fg.wait_for(lambda c: False, 0.02)
                assert not image_pub.matching_status.matching

                # A second robot gets its own topics; malformed samples are counted, not bridged.
                publish_until(lambda i: robot.put(key("beta", "pose"), pose(0).model_dump_json()),
                              lambda t: fg.wait_for(lambda c: "/beta/pose" in c.channels, t), "beta")  # fmt: skip
                robot.put(key("beta", "pose"), b"{not json")
                robot.put(key("beta", "health"), '{"state": "sleepy"}')
                for _ in range(500):
                    if run.bridge.malformed >= 2:
                        break
                    fg.wait_for(lambda c: False, 0.02)
                assert fg.unexpected == []
        finally:
            run.close()
            queryable.undeclare()
    s = run.bridge.summary(1.0)
    assert s["malformed"] == 2 and s["clients"] == 1
    assert set(s["robots"]) == {"alpha", "beta"}
    a = s["robots"]["alpha"]
    assert len(got) <= a["pose"] <= len(sent) and (a["gaps"], a["restarts"]) == (0, 0)
    assert a["health"] >= 1 and a["imu"] >= 1 and a["image"] >= 1 and a["restarts"] == 0
    assert s["bridged"]["image"] == a["image"]


def test_one_named_robot_has_the_plain_frame_names():
    ctx = foxglove.Context()
    solo = _robot_topics(ctx, "solo", one_robot=True)
    fleet = _robot_topics(ctx, "r2", one_robot=False)
    assert solo.frames == {"odom": "odom", "base_link": "base_link", "imu": "imu", "camera": "camera"}
    assert fleet.frames["base_link"] == "r2/base_link"
    assert solo.channels["pose"].topic() == "/solo/pose" and fleet.channels["imu"].topic() == "/r2/imu"
    solo.close()
    fleet.close()


def test_mounts_come_from_the_daemons_effective_configuration():
    cfg = Config(robot_id="x").model_dump(mode="json")  # what the status queryable carries
    ((child, xyz, q),) = mounts_from_status(Status(robot_id="x", version="v", health=None, config=cfg))  # no IMU
    m = cfg["camera"]["calibration"]["mount"]
    assert child == "camera" and xyz == (m["x_m"], m["y_m"], m["height_m"])
    want = mount_rotation(Mount(m["x_m"], m["y_m"], m["height_m"], m["pitch_rad"], m["yaw_rad"]))
    assert _rotation(*q) == pytest.approx(want, abs=1e-9)
    with pytest.raises(KeyError):  # a configuration without them: the bridge then shows none
        mounts_from_status(Status(robot_id="x", version="v", health=None, config={"robot_id": "x"}))


def test_the_mounts_the_daemon_works_with_win_over_its_configuration():
    # A replay is processed with the recording's calibration, which its /tf carries: so must Foxglove's.
    cfg = Config(robot_id="x").model_dump(mode="json")
    worked = Mounts(camera=CameraMount(x_m=0.05, y_m=0.01, height_m=0.333, pitch_rad=0.2, yaw_rad=0.0),
                    imu=ImuMount(roll_rad=0.0, pitch_rad=0.0, yaw_rad=1.0))  # fmt: skip
    (cam, xyz, q), (imu, imu_xyz, imu_q) = mounts_from_status(
        Status(robot_id="x", version="v", health=None, config=cfg, mounts=worked)
    )
    assert (cam, imu) == ("camera", "imu") and xyz == (0.05, 0.01, 0.333) and imu_xyz == (0.0, 0.0, 0.0)
    assert _rotation(*q) == pytest.approx(mount_rotation(Mount(0.05, 0.01, 0.333, 0.2, 0.0)), abs=1e-9)
    assert _rotation(*imu_q)[:2, :2] == pytest.approx(np.array([[0.5403, -0.8415], [0.8415, 0.5403]]), abs=1e-4)


def test_the_path_stays_bounded_and_spans_the_whole_drive():
    trace = PathTrace(step_m=0.01, max_poses=100)
    n = 0
    for i in range(20_001):  # 20 m in 1 mm steps
        n += trace.add(0.001 * i, 0.0, 0.0)
    assert len(trace.poses) == len(trace.points) <= 100 and n > 100
    assert trace.step_m > 0.01  # thinned, the step doubled
    xs = np.array([p[0] for p in trace.points])
    assert xs[0] == 0.0 and xs[-1] > 20.0 - 2 * trace.step_m  # the whole drive, from its start
    assert np.diff(xs).max() <= 1.1 * trace.step_m  # evenly thinned (each kept pose up to a 1 mm input step late)
    trace.clear()
    assert trace.poses == [] and trace.add(5.0, 0.0, 0.0)
    # A turn on the spot is kept; a tiny one is not.
    assert trace.add(5.0, 0.0, math.radians(3)) and not trace.add(5.0, 0.0, math.radians(3.5))


def test_the_wall_clock_keeps_the_robots_spacing_and_rebases_after_a_reboot():
    c = WallClock()
    assert c.wall_ns(1_000, 10**18) == 10**18
    assert c.wall_ns(1_000 + 8_000_000, 10**18 + 9_500_000) == 10**18 + 8_000_000  # spacing kept, not arrival
    assert c.wall_ns(50, 10**18 + 10**9) == 10**18 + 10**9  # the robot's clock started again: new offset


def test_the_command_stops_on_sigterm_with_its_summary_and_refuses_a_port_in_use():
    zport, wport = free_port(), free_port()
    with open_loopback(loopback_config(listen=zport)):
        proc = subprocess.Popen(ROBOTD + ["foxglove", "--connect", f"tcp/127.0.0.1:{zport}", "--port", str(wport),
                                          "--robot", "solo"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)  # fmt: skip
        try:
            line = _wait_line(proc.stderr, "serving", 30)
            assert f"ws://127.0.0.1:{wport}" in line
            with FoxgloveClient(f"ws://127.0.0.1:{wport}") as fg:
                assert fg.wait_for(lambda c: c.server_info is not None, 10)
            # A second one on the same port: one line, exit 69.
            second = subprocess.run(ROBOTD + ["foxglove", "--port", str(wport), "--connect",
                                              f"tcp/127.0.0.1:{zport}", "--duration", "1"],
                                    capture_output=True, text=True, timeout=60)  # fmt: skip
            assert second.returncode == 69, second.stderr
            assert second.stderr.strip().count("\n") == 0 and "already in use" in second.stderr
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["robots"] == {} and summary["clients"] == 0
    assert set(summary["bridged"]) == {"pose", "health", "imu", "image"}
