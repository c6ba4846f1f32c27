"""`robotd foxglove` against a real daemon: `robotd run` replaying a drive with an IMU (in real time, its
preview on), the bridge as a process, a zenoh router on 127.0.0.1 between them (scouting off), and a plain
WebSocket client (robotd/bench/foxglove.py's FoxgloveClient: websockets and google.protobuf, not the SDK) that
decodes what Foxglove would show back to the daemon's own robotd/<id>/pose."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.bench.foxglove import FoxgloveClient, _wait_line
from robotd.estimator.se2 import quaternion_to_yaw
from robotd.messages import ImageInfo, Pose
from tests.e2e.imu_drive import imu_drive_path
from tests.e2e.zenoh_helpers import Collector, free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e
ROBOTD = [sys.executable, "-X", "faulthandler", "-m", "robotd.cli"]
LOOPS = 3  # the 2 s drive three times: time for a Foxglove subscription to bring previews


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory: pytest.TempPathFactory):
    return imu_drive_path(tmp_path_factory)


def test_foxglove_shows_a_daemons_poses_imu_mounts_and_preview(imu_drive, tmp_path):
    zport, wport = free_port(), free_port()
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "fgbot", "encoder": {"driver": "replay"}, "imu": {"driver": "replay"},
                                   "camera": {"driver": "replay", "recording": str(imu_drive), "replay_loops": LOOPS,
                                              # not the recording's: the replay is processed with its own
                                              "calibration": {"mount": {"height_m": 0.333, "x_m": 0.05}}},
                                   "illuminator": {"mock": True}, "control": {"socket": None},
                                   "zenoh": loopback_config(mode="client", connect=zport)}))  # fmt: skip
    topics = [f"/fgbot/{t}" for t in ("pose", "tf", "health", "imu", "camera/image", "camera/info")]
    bridge = daemon = client = None
    with open_session(loopback_config(mode="router", listen=zport)) as router:
        col = Collector(router, "robotd/fgbot/pose")
        try:
            bridge = subprocess.Popen(ROBOTD + ["foxglove", "--connect", f"tcp/127.0.0.1:{zport}", "--robot", "fgbot",
                                                "--port", str(wport)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True)  # fmt: skip
            _wait_line(bridge.stderr, "serving", 30)
            client = FoxgloveClient(f"ws://127.0.0.1:{wport}")
            daemon_log = tmp_path / "daemon.log"  # a file, not a pipe nobody reads while it runs
            with open(daemon_log, "w") as log:
                daemon = subprocess.Popen(ROBOTD + ["run", "--config", str(cfg)], stdout=log, stderr=log)
            assert client.wait_for(lambda c: all(t in c.channels for t in topics), 60), client.channels.keys()
            client.subscribe(topics)
            assert daemon.wait(timeout=120) == 0, daemon_log.read_text()[-3000:]
            # Everything the daemon put has reached the router; wait for the last pose to reach Foxglove too.
            last = Pose.model_validate(col.samples["robotd/fgbot/pose"][-1])
            client.wait_for(lambda c: any((m.pose.position.x, m.pose.position.y) == (last.x_m, last.y_m)
                                          for m in c.messages("/fgbot/pose")), 30)  # fmt: skip
            bridge.send_signal(signal.SIGINT)
            out, err = bridge.communicate(timeout=30)
        finally:
            for p in (daemon, bridge):
                if p is not None and p.poll() is None:
                    p.kill()
            if client is not None:
                client.close()
    assert bridge.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    published = [Pose.model_validate(p) for p in col.samples["robotd/fgbot/pose"]]
    got = summary["robots"]["fgbot"]
    assert got["pose"] == len(published) and got["gaps"] == 0  # the bridge kept up with the daemon
    assert got["imu"] > 0 and got["image"] > 0 and got["health"] > 0 and summary["malformed"] == 0

    # Foxglove's poses are the daemon's: every one, in order, from the first after the subscription. (Matched as a
    # run, not pose by pose: two poses in a row may share a position, a frame dead-reckoned with the wheel standing.)
    xy = [(p.x_m, p.y_m) for p in published]
    shown = client.messages("/fgbot/pose")
    assert len(shown) > len(published) // (2 * LOOPS)
    shown_xy = [(m.pose.position.x, m.pose.position.y) for m in shown]
    first = next((i for i, v in enumerate(xy) if xy[i : i + len(shown_xy)] == shown_xy), None)
    assert first is not None, "Foxglove's poses are not a run of the daemon's"
    idx = list(range(first, first + len(shown)))
    for m, i in zip(shown, idx, strict=True):
        o = m.pose.orientation
        assert m.frame_id == "odom" and quaternion_to_yaw(o.x, o.y, o.z, o.w) == pytest.approx(published[i].yaw_rad)

    # The mounts from the daemon's status, the IMU in its frame, the preview as the recording's frames.
    children = {t.child_frame_id: t for m in client.messages("/fgbot/tf") for t in m.transforms}
    assert set(children) == {"base_link", "camera", "imu"}
    rec = recording.load(imu_drive)
    at = children["camera"].translation  # the recording's mount, which the daemon works with, not the config's
    assert (at.x, at.y, at.z) == pytest.approx((rec.camera.mount.x_m, rec.camera.mount.y_m, rec.camera.mount.height_m))
    assert rec.camera.mount.height_m != 0.333
    imu = client.messages("/fgbot/imu")
    assert imu and imu[0]["frame_id"] == "imu" and len(imu[0]["angular_velocity"]) == 3
    images = client.messages("/fgbot/camera/image")
    assert images and all(m.format == "jpeg" and m.frame_id == "camera" for m in images)
    frame = cv2.imdecode(np.frombuffer(images[-1].data, np.uint8), cv2.IMREAD_GRAYSCALE)
    info = ImageInfo.model_validate(client.messages("/fgbot/camera/info")[-1])
    assert frame.shape == (info.height, info.width) == rec.frames.shape[1:]
    assert abs(float(frame.mean()) - info.grey_level) < 3.0  # the info is this picture's (JPEG's rounding aside)
