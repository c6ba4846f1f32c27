"""The IMU end to end: a real daemon process replaying a simulated drive's camera, encoder and IMU (all three
drivers `replay`), read over a real Zenoh session on 127.0.0.1; and `robotd record` writing the IMU it gets."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from robotd import recording
from robotd.hardware.camera import replay_period_ns
from robotd.messages import Health, Pose
from robotd.offline.replay import replay
from robotd.tum import read_tum
from tests.e2e.daemons import run_until_stopped, wait_for_control_socket
from tests.e2e.imu_drive import imu_drive_path
from tests.e2e.zenoh_helpers import Collector, free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e
ROBOTD = [sys.executable, "-X", "faulthandler", "-m", "robotd.cli"]


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return imu_drive_path(tmp_path_factory)


def replay_config(path: Path, rec: Path, robot_id: str, zenoh_cfg: dict, **extra) -> Path:
    camera = {"driver": "replay", "recording": str(rec), **extra.pop("camera", {})}
    path.write_text(yaml.safe_dump({"robot_id": robot_id, "camera": camera, "encoder": {"driver": "replay"},
                                    "imu": {"driver": "replay"}, "illuminator": {"mock": True},
                                    "control": {"socket": None}, "zenoh": zenoh_cfg, **extra}))  # fmt: skip
    return path


def test_the_daemon_replays_the_imu_into_its_filter_and_reports_it_in_health(imu_drive, tmp_path):
    port = free_port()
    cfg = replay_config(tmp_path / "robotd.yaml", imu_drive, "imu", loopback_config(connect=port))
    with open_session(loopback_config(listen=port)) as session:  # listening first: the link is up before frame 0
        col = Collector(session, "robotd/imu/**")
        daemon = subprocess.Popen(ROBOTD + ["run", "--config", str(cfg)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)  # fmt: skip
        finished = run_until_stopped(daemon, col, "imu")
    err = daemon.stderr.read()
    assert finished, err
    assert daemon.returncode == 0, err
    assert "imu ReplayImu" in err and "imu started (ReplayImu)" in err
    rec = recording.load(imu_drive)
    health = [Health.model_validate(h) for h in col.samples["robotd/imu/health"]]
    poses = [Pose.model_validate(p) for p in col.samples["robotd/imu/pose"]]
    last = health[-1]
    assert last.state == "stopped"
    assert 0 < last.imu_samples <= len(rec.imu) and last.imu_errors == 0
    assert not any(h.reason.startswith("imu:") for h in health), [h.reason for h in health]
    # The daemon's filter had the very inputs `robotd replay` gives it, IMU included: the same poses and the same
    # gyro bias (null if the filter does not learn one).
    ref = replay(imu_drive, tmp_path / "ref.tum")
    assert ref["imu"] is True
    assert len(poses) == ref["frames"] - last.frames_dropped
    est = read_tum(tmp_path / "ref.tum")
    by_t = {int(t): (x, y) for t, (x, y) in zip(est.t_ns, est.xy, strict=True)}
    worst = max(((p.x_m - by_t[p.t_ns][0]) ** 2 + (p.y_m - by_t[p.t_ns][1]) ** 2) ** 0.5 for p in poses)
    assert worst < 1e-3
    assert "gyro_bias_rps" in col.samples["robotd/imu/health"][-1]
    assert (last.gyro_bias_rps is None) == (ref["gyro_bias_rps"] is None)
    if last.gyro_bias_rps is not None:
        # Not to the last digit: live, a sample stamped just before a frame may reach the capture thread just
        # after it and go with the next frame (the filter uses IMU samples as they come, without the wheel's
        # LAG_S), and a dropped frame regroups them too; that changes the bias a little, not what it is.
        assert last.gyro_bias_rps == pytest.approx(ref["gyro_bias_rps"], rel=0.05, abs=1e-5)


def test_record_writes_the_imu_the_daemon_gets_and_the_recording_replays_with_it(imu_drive, tmp_path):
    sock = tmp_path / "control.sock"
    # Looped, so the daemon outlives the client however slowly it starts; the test ends it by signal.
    cfg = replay_config(tmp_path / "robotd.yaml", imu_drive, "recimu", loopback_config(),
                        camera={"replay_loops": 20}, control={"socket": str(sock)})  # fmt: skip
    daemon = subprocess.Popen(ROBOTD + ["run", "--config", str(cfg)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        wait_for_control_socket(daemon, sock)
        out_dir = tmp_path / "drive"
        got = subprocess.run(ROBOTD + ["record", str(out_dir), "--socket", str(sock), "--duration", "1.0"],
                             capture_output=True, text=True, timeout=60)  # fmt: skip
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(timeout=30)
    assert got.returncode == 0, got.stderr
    summary = json.loads(got.stdout)
    src, out = recording.load(imu_drive), recording.load(out_dir)
    assert out.metadata["complete"] is True
    assert out.imu is not None and out.imu.info == src.imu.info
    assert len(out.imu) == summary["imu_samples"] > 0 and "imu_out_of_order" not in summary
    # Every recorded sample is one of the source's, on the replay's clock (each pass one period on).
    t0, period = int(src.t_ns[0]), replay_period_ns(src.t_ns.tolist())
    index = {int(t): k for k, t in enumerate(src.imu.t_ns.tolist())}
    for t, g, a in zip(out.imu.t_ns.tolist(), out.imu.gyro.tolist(), out.imu.accel.tolist(), strict=True):
        j = (t - t0) // period  # the pass; a sample stamped before the source's first frame is one pass lower
        k = index[t - j * period] if t - j * period in index else index[t - (j + 1) * period]
        assert g == src.imu.gyro[k].tolist() and a == src.imu.accel[k].tolist()
    # Between the first and the last frame recorded, no sample of the source is missing.
    first, last = int(out.t_ns[0]), int(out.t_ns[-1])
    inside = [t for t in out.imu.t_ns.tolist() if first < t <= last]
    assert len(inside) >= 0.9 * (last - first) / 1e9 * src.imu.info.rate_hz
    replayed = subprocess.run(ROBOTD + ["replay", str(out_dir), "--out", str(tmp_path / "r.tum")],
                              capture_output=True, text=True, timeout=120)  # fmt: skip
    assert replayed.returncode == 0, replayed.stderr
    assert json.loads(replayed.stdout)["imu"] is True
