"""simulate → replay end to end, through the real command line, and the accuracy it must reach."""

import json
import subprocess
import sys

import pytest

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
