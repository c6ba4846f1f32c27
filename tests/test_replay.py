"""simulate → replay end to end, through the real command line, and the accuracy it must reach."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.offline.replay import replay
from robotd.tum import read_tum


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "robotd.cli", *args], capture_output=True, text=True, timeout=300)


def test_simulate_then_replay_through_the_cli(tmp_path):
    rec = tmp_path / "rec"
    sim = run_cli("simulate", str(rec), "--scenario", "straight-1m", "--width", "320", "--height", "240",
                  "--speed-scale", "2", "--all-effects", "--texture", "coffee", "--seed", "3")  # fmt: skip
    assert sim.returncode == 0, sim.stderr
    est = tmp_path / "est.tum"
    out = run_cli("replay", str(rec), "--out", str(est), "--no-fusion")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 1
    summary = json.loads(lines[0])
    for key in ("frames", "ms_per_frame", "quality_mean", "end_err_pct", "rms_m", "yaw_err_deg"):
        assert key in summary
    traj = read_tum(est)
    assert len(traj) == summary["frames"] == len(recording.load(rec))
    assert traj.xy[0].tolist() == [0.0, 0.0] and traj.yaw[0] == 0.0
    assert traj.t_ns.tolist() == recording.load(rec).t_ns.tolist()  # nanoseconds survive the TUM round trip
    assert summary["end_err_pct"] < 0.5 and abs(summary["yaw_err_deg"]) < 0.5


def test_replay_takes_the_estimator_section_of_a_config(short_drive, tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("estimator:\n  name: ksigma\n")
    out = run_cli("replay", str(short_drive), "--out", str(tmp_path / "e.tum"), "--config", str(cfg))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["estimator"] == "ksigma"
    cfg.write_text("estimator:\n  keyframe:\n    window: 9\n")
    bad = run_cli("replay", str(short_drive), "--out", str(tmp_path / "e.tum"), "--config", str(cfg))
    assert bad.returncode == 78 and "estimator.keyframe.window" in bad.stderr


def test_replay_does_not_import_hardware_or_network_modules(short_drive, tmp_path):
    code = (
        "import sys, robotd.cli as c; c.main(['replay', sys.argv[1], '--out', sys.argv[2]]);"
        "bad = [m for m in ('zenoh', 'gpiozero', 'serial') if m in sys.modules]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code, str(short_drive), str(tmp_path / "e.tum")],
                         capture_output=True, text=True)  # fmt: skip
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_keyframe_beats_the_papers_method_on_a_circle(circle_drive, tmp_path):
    ours = replay(circle_drive, tmp_path / "k.tum")
    paper = replay(circle_drive, tmp_path / "s.tum", estimator="ksigma")
    assert ours["end_err_pct"] < 0.5 and abs(ours["yaw_err_deg"]) < 1.0
    assert paper["end_err_pct"] > 10 * ours["end_err_pct"]  # no rotation: it cannot follow a circle


def test_replay_is_deterministic(short_drive, tmp_path):
    replay(short_drive, tmp_path / "a.tum")
    replay(short_drive, tmp_path / "b.tum")
    assert (tmp_path / "a.tum").read_text() == (tmp_path / "b.tum").read_text()


@pytest.mark.parametrize("estimator", ["ksigma", "baseline"])
def test_comparison_estimators_run(short_drive, tmp_path, estimator):
    s = replay(short_drive, tmp_path / "e.tum", estimator=estimator)
    assert s["estimator"] == estimator and s["frames"] > 100 and s["end_err_pct"] < 50


@pytest.fixture(scope="session")
def imu_drive(tmp_path_factory):
    from tests.e2e.imu_drive import imu_drive_path

    return imu_drive_path(tmp_path_factory)


def test_run_odometry_feeds_the_recordings_imu_by_frame_with_its_mount(imu_drive, monkeypatch):
    from robotd.estimator.odometry import Odometry
    from robotd.offline import replay as replay_module
    from robotd.offline.replay import run_odometry

    made: list = []

    class Spy(Odometry):
        def __init__(self, *a, **k) -> None:
            super().__init__(*a, **k)
            self.imu_given: list = []
            made.append(self)

        def step(self, frame, t_ns, encoder_samples=(), imu_samples=()):
            self.imu_given.append(list(imu_samples))
            return super().step(frame, t_ns, encoder_samples, imu_samples)

    monkeypatch.setattr(replay_module, "Odometry", Spy)
    rec = recording.load(imu_drive)
    n = 20
    for use_imu in (True, False):
        _, odo, steps = run_odometry(rec, use_imu=use_imu)
        for _ in zip(range(n), steps, strict=False):
            pass
        if use_imu:
            assert np.array_equal(odo.imu_rotation, rec.imu.info.rotation())
            assert odo.imu_given == list(rec.imu_by_frame())[:n] and sum(map(len, odo.imu_given)) > n
        else:
            assert odo.imu_rotation is None and odo.imu_given == [[]] * n
    assert len(made) == 2


def test_replay_says_whether_it_used_the_imu_and_no_imu_keeps_the_old_behaviour(imu_drive, short_drive, tmp_path):
    with_imu = run_cli("replay", str(imu_drive), "--out", str(tmp_path / "a.tum"))
    without = run_cli("replay", str(imu_drive), "--out", str(tmp_path / "b.tum"), "--no-imu")
    assert with_imu.returncode == 0 and without.returncode == 0, with_imu.stderr + without.stderr
    a, b = json.loads(with_imu.stdout), json.loads(without.stdout)
    assert a["imu"] is True and b["imu"] is False and b["gyro_bias_rps"] is None and b["gyro_latency_s"] is None
    assert isinstance(a["gyro_latency_s"], float)  # what the turns told of the stamps' latency (0 without turns)
    assert a["gyro_bias_rps"] is None or isinstance(a["gyro_bias_rps"], float)  # null until the filter learns one
    assert a["frames"] == b["frames"] == len(recording.load(imu_drive))
    # --no-imu is the replay of the same recording without its imu.csv.
    plain = tmp_path / "plain"
    shutil.copytree(imu_drive, plain)
    (plain / "imu.csv").unlink()
    meta = yaml.safe_load((plain / "recording.yaml").read_text())
    del meta["imu"]
    (plain / "recording.yaml").write_text(yaml.safe_dump(meta))
    c = replay(plain, tmp_path / "c.tum")
    assert c["imu"] is False
    assert (tmp_path / "c.tum").read_text() == (tmp_path / "b.tum").read_text()
    assert replay(short_drive, tmp_path / "d.tum")["imu"] is False


def test_a_late_encoder_with_its_latency_configured_replays_as_one_on_time(short_drive):
    # A serial microcontroller's lines are stamped on arrival, 10 ms after the wheel was read here. Told so
    # (encoder.latency_s, which Config.fusion_params() hands the fusion), the odometry moves each stamp back and
    # uses the same samples at the same frames as on time: the same poses to the last bit.
    from robotd.bench.fusion import with_latency
    from robotd.estimator.params import FusionParams
    from robotd.offline.replay import run_odometry

    rec = recording.load(short_drive)
    late = with_latency(rec, encoder_s=0.010)
    assert np.array_equal(late.encoder.t_ns, rec.encoder.t_ns + 10_000_000)

    def poses(r, **fusion):
        fused, _, steps = run_odometry(r, fusion_params=FusionParams(**fusion))
        assert fused
        return np.array([(p.x_m, p.y_m, p.yaw_rad, p.cov[0, 0]) for _, p, _ in steps])

    on_time = poses(rec)
    assert np.array_equal(poses(late, encoder_latency_s=0.010), on_time)
    assert not np.array_equal(poses(late), on_time)  # untold, the late wheel changes the estimate
