"""Calibration recovers a known camera height, mount yaw, wheel diameter and gyro bias and scale from simulated
drives, refuses to write nonsense, and writes what it finds back into a config."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.config import load
from robotd.errors import EXIT_DATAERR, EXIT_USAGE
from robotd.estimator.fusion import Fusion
from robotd.offline.calibrate import (
    LATENCY_SEARCH_S,
    CalibrationRejected,
    FlowTrack,
    _best_lag,
    _encoder_latency,
    calibrate,
    write_results,
)
from robotd.sim.floor import Band
from robotd.sim.imu import ImuSpec
from robotd.sim.simulate import SimSpec, simulate

REPO_CONFIG = Path(__file__).resolve().parent.parent / "config.yaml"
TRUE_HEIGHT, TRUE_YAW_DEG = 0.21, 2.0
WHEEL_SCALE = 1.03  # the true wheel is 3 % larger than the 58 mm the recording states
STOCK_FPS = 58.92


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robotd.cli", "calibrate", *args], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "config.yaml"
    cfg.write_text(REPO_CONFIG.read_text())
    return cfg


def _relabelled(src: Path, dst: Path, edit) -> Path:
    """A recording sharing src's files, with its recording.yaml edited: another calibration claimed, same drive."""
    dst.mkdir()
    for f in src.iterdir():
        if f.name != "recording.yaml":
            (dst / f.name).symlink_to(f)
    meta = yaml.safe_load((src / "recording.yaml").read_text())
    edit(meta)
    (dst / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return dst


@pytest.fixture(scope="module")
def miscalibrated_drive(tmp_path_factory) -> Path:
    """A 3 m straight drive at the stock camera's rate whose recording.yaml claims 0.20 m and 0° while the camera
    sat at 0.21 m and 2°, and a 58 mm wheel that is 3 % larger."""
    out = tmp_path_factory.mktemp("cal") / "rec"
    spec = SimSpec("straight-3m", fps=STOCK_FPS, textures=("brick",), seed=21, speed_scale=1.5,
                   camera_height_m=TRUE_HEIGHT, mount_yaw_deg=TRUE_YAW_DEG, wheel_scale=WHEEL_SCALE,
                   recorded_camera_height_m=0.20).with_all_effects()  # fmt: skip
    simulate(out, spec)
    return _relabelled(out, out.parent / "claimed", lambda m: m["camera"]["mount"].update(height_m=0.20, yaw_rad=0.0))


@pytest.fixture(scope="module")
def calibrated_wheel_drive(miscalibrated_drive) -> Path:
    """The same drive once the wheel is calibrated: its recording states the true diameter."""

    def true_wheel(meta):
        meta["encoder"]["wheel_diameter_m"] = 0.058 * WHEEL_SCALE

    return _relabelled(miscalibrated_drive, miscalibrated_drive.parent / "wheel-known", true_wheel)


@pytest.fixture(scope="module")
def blank_drive(tmp_path_factory) -> Path:
    """The issue's example: a straight metre where most frames see a blank floor and give no flow."""
    out = tmp_path_factory.mktemp("blank") / "rec"
    simulate(out, SimSpec("straight-1m", fps=STOCK_FPS, textures=("brick",), seed=5,
                          featureless=(Band(0.1, 0.95),)).with_all_effects())  # fmt: skip
    return out


@pytest.fixture(scope="module")
def turns_drive(tmp_path_factory) -> Path:
    """Standing still, two full turns, standing still, with a gyro whose z scale is 3 % off and a bias."""
    out = tmp_path_factory.mktemp("turns") / "rec"
    simulate(out, SimSpec("two-turns", fps=STOCK_FPS, textures=("brick",), seed=7, speed_scale=1.5,
                          imu=ImuSpec(gyro_scale_error=0.03)).with_all_effects())  # fmt: skip
    return out


# -- mount ------------------------------------------------------------------------------------------------------
def test_calibration_from_a_known_distance_recovers_height_yaw_and_the_wheel(miscalibrated_drive):
    r = calibrate(miscalibrated_drive, distance_m=3.0)
    assert r["height_m"] == pytest.approx(TRUE_HEIGHT, rel=0.01)
    assert math.degrees(r["mount_yaw_rad"]) == pytest.approx(TRUE_YAW_DEG, abs=0.2)
    assert 0 < r["height_std_m"] < 0.01 and 0 < r["mount_yaw_std_rad"] < math.radians(0.5)
    w = r["wheel"]
    assert w["wheel_diameter_m"] == pytest.approx(0.058 * WHEEL_SCALE, rel=0.003)  # the target: 0.3 % from 3 m
    assert 0 < w["wheel_diameter_std_m"] < 0.003 * w["wheel_diameter_m"] and w["was"]["wheel_diameter_m"] == 0.058
    assert r["check"] == {"passed": True, "reasons": [], "checks": r["check"]["checks"]}
    names = {
        "frames_with_flow",
        "segments_straight",
        "segments_agree_with_wheel",
        "height_plausible",
        "wheel_plausible",
    }
    assert names <= r["check"]["checks"].keys()


def test_calibration_against_a_calibrated_wheel_recovers_height_and_yaw(calibrated_wheel_drive):
    r = calibrate(calibrated_wheel_drive, use_encoder=True)
    assert r["reference"] == "encoder" and "wheel" not in r  # the wheel is the reference, not calibrated
    assert r["height_m"] == pytest.approx(TRUE_HEIGHT, rel=0.01)
    assert math.degrees(r["mount_yaw_rad"]) == pytest.approx(TRUE_YAW_DEG, abs=0.2)
    assert 0 < r["height_std_m"] < 0.01 and 0 < r["mount_yaw_std_rad"] < math.radians(0.5)
    assert r["check"]["passed"] and r["segment_scale_spread"] < 0.05


def test_the_encoder_s_latency_from_the_drive_s_start_and_stop(calibrated_wheel_drive, tmp_path):
    # A serial microcontroller's lines stamped 8 ms after the wheel was read, and -3 ms (a camera stamped late).
    r = calibrate(calibrated_wheel_drive, use_encoder=True)
    assert abs(r["encoder_latency_s"]) < 0.0015 and 0 < r["encoder_latency_std_s"] < 0.002  # stamped on time
    assert r["check"]["checks"]["encoder_latency_plausible"]
    for lag in (0.008, -0.003):
        late = _late_copy(calibrated_wheel_drive, tmp_path / f"late{lag}", lag, "encoder.csv")
        got = calibrate(late, use_encoder=True)
        assert got["encoder_latency_s"] == pytest.approx(lag, abs=0.0015), got["encoder_latency_s"]
        assert got["height_m"] == pytest.approx(r["height_m"], rel=1e-3)  # the mount is not moved by it
    far = calibrate(_late_copy(calibrated_wheel_drive, tmp_path / "far", 0.045, "encoder.csv"), use_encoder=True)
    assert not far["check"]["checks"]["encoder_latency_plausible"]  # measured, but more than 30 ms: refused
    assert far["encoder_latency_s"] == pytest.approx(0.045, abs=0.0015) and not far["check"]["passed"]
    assert any("encoder's samples are stamped 4" in reason for reason in far["check"]["reasons"])
    # Beyond the ±50 ms searched: not a value, but a failed check all the same (another clock).
    beyond = calibrate(_late_copy(calibrated_wheel_drive, tmp_path / "beyond", 0.08, "encoder.csv"), use_encoder=True)
    assert beyond["encoder_latency_s"] is None and not beyond["check"]["checks"]["encoder_latency_plausible"]
    assert any("stamped more than 50 ms" in reason for reason in beyond["check"]["reasons"])


def _rewritten_encoder(rec: Path, out: Path, edit) -> Path:
    """The recording with its encoder.csv's rows (t_ns, position) passed through edit(rows) -> rows."""
    shutil.copytree(rec, out)
    lines = (out / "encoder.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    (out / "encoder.csv").unlink()
    (out / "encoder.csv").write_text("\n".join([lines[0], *(",".join(r) for r in edit(rows))]) + "\n")
    return out


def test_the_encoder_s_latency_from_a_slow_microcontroller_and_from_none(calibrated_wheel_drive, tmp_path):
    # A microcontroller sending 100 lines a second, 8 ms late: the wheel moves up to several counts between
    # lines, and those edges are spread over the interval (at the interval's middle they read 3.4 ms for 8).
    slow = _rewritten_encoder(_late_copy(calibrated_wheel_drive, tmp_path / "late", 0.008, "encoder.csv"),
                              tmp_path / "slow", lambda rows: rows[::5])  # fmt: skip
    got = calibrate(slow, use_encoder=False, distance_m=3.0)
    assert got["encoder_latency_s"] == pytest.approx(0.008, abs=0.0015), got["encoder_latency_measured_s"]
    # An encoder stuck at one position, or one that counted three times: nothing to tell, and no crash.
    rec = recording.load(calibrated_wheel_drive, with_truth=False)
    n = len(rec)
    moving = FlowTrack(np.column_stack([np.linspace(0.0, 3.0, n), np.zeros(n)]), np.zeros(n), np.ones(n, bool),
                       np.zeros(n), np.zeros((3, 3)))  # fmt: skip
    first = int(rec.encoder.position[0])

    def counted(most):  # the wheel's position: `first`, then a count more every 50 samples, `most` counts at most
        return lambda rows: [[t, str((first + min(most, i // 50)) % 128)] for i, (t, _) in enumerate(rows)]

    for name, edit in (("stuck", counted(0)), ("three", counted(3))):
        odd = recording.load(_rewritten_encoder(calibrated_wheel_drive, tmp_path / name, edit), with_truth=False)
        assert _encoder_latency(odd, moving) == (0.0, math.inf)


def test_the_lag_search_tells_a_lag_beyond_it_from_a_drive_that_tells_none():
    rng = np.random.default_rng(5)
    noise = 0.01 * rng.standard_normal(200)
    ramp = np.linspace(-1.0, 1.0, 200)  # the regressor: what a lag changes in each window
    noise -= ramp * (noise @ ramp) / (ramp @ ramp)  # none of it along the regressor: the least cost at the true lag

    def misfit(true_lag):
        return lambda lag: (lag - true_lag) * ramp + noise

    lag, se = _best_lag(misfit(0.012), 2)
    assert lag == pytest.approx(0.012, abs=5e-4) and 0 < se < 0.005
    for beyond in (0.08, -0.08):  # further off than the search: at its edge, no standard error
        lag, se = _best_lag(misfit(beyond), 2)
        assert lag == pytest.approx(math.copysign(LATENCY_SEARCH_S, beyond)) and math.isnan(se)
    # A cost that does not depend on the lag (a steady drive), or hardly, tells no lag: not one beyond the search.
    assert _best_lag(lambda lag: noise, 2) == (0.0, math.inf)
    assert _best_lag(lambda lag: noise * (1.0 + 0.1 * lag), 2) == (0.0, math.inf)  # least at an edge, by 1 %


def test_a_drive_that_mostly_saw_no_floor_fails_its_check_and_is_not_written(blank_drive, tmp_path):
    r = calibrate(blank_drive, distance_m=1.0)
    assert not r["check"]["passed"]
    assert r["encoder_latency_s"] is None  # a drive that hardly saw the floor tells no latency worth writing
    assert r["frames_with_flow"] < 0.8 * r["frames"] and not r["check"]["checks"]["frames_with_flow"]
    assert any("gave a flow fit" in reason for reason in r["check"]["reasons"])
    cfg = _config(tmp_path)
    before = cfg.read_text()
    with pytest.raises(CalibrationRejected, match="fails its check"):
        write_results(cfg, r)
    assert cfg.read_text() == before
    out = _cli(str(blank_drive), "--distance", "1.0", "--write", str(cfg))
    assert out.returncode == EXIT_DATAERR and cfg.read_text() == before
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith(f"robotd calibrate: not writing {cfg}: the result fails its check (only ")
    assert json.loads(out.stdout)["written"] == []  # the result is still shown
    forced = _cli(str(blank_drive), "--distance", "1.0", "--write", str(cfg), "--force")
    assert forced.returncode == 0 and "written anyway" in forced.stderr
    assert load(cfg).camera.calibration.mount.height_m == pytest.approx(json.loads(forced.stdout)["height_m"])


def test_write_keeps_comments_and_adds_what_a_config_lacks(tmp_path):
    cfg = _config(tmp_path)
    result = {"height_m": 0.2137, "mount_yaw_rad": 0.0123, "wheel": {"wheel_diameter_m": 0.05912},
              "gyro": {"gyro_bias_rps": -0.0021, "gyro_scale": 1.0123},
              "check": {"passed": True, "reasons": []}}  # fmt: skip
    written = write_results(cfg, result)
    assert set(written) == {"camera.calibration.mount.height_m", "camera.calibration.mount.yaw_rad",
                            "encoder.wheel_diameter_m", "imu.gyro_bias_rps", "imu.gyro_scale"}  # fmt: skip
    text = cfg.read_text()
    assert "# robotd configuration" in text and "# rolling-shutter readout" in text
    assert text.count("\n") == REPO_CONFIG.read_text().count("\n")  # nothing else moved
    c = load(cfg)
    assert c.camera.calibration.mount.height_m == pytest.approx(0.2137)
    assert c.camera.calibration.mount.yaw_rad == pytest.approx(0.0123)
    assert c.encoder.wheel_diameter_m == pytest.approx(0.05912)
    assert (c.imu.gyro_bias_rps, c.imu.gyro_scale) == pytest.approx((-0.0021, 1.0123))
    bare = tmp_path / "bare.yaml"
    bare.write_text("robot_id: r\n")
    write_results(bare, {"height_m": 0.2, "mount_yaw_rad": 0.01, "check": {"passed": True, "reasons": []}})
    assert load(bare).camera.calibration.mount.yaw_rad == pytest.approx(0.01)


def test_calibrate_cli(miscalibrated_drive, calibrated_wheel_drive, tmp_path):
    cfg = _config(tmp_path)
    out = _cli(str(miscalibrated_drive), "--distance", "3.0", "--write", str(cfg))
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["against"] == str(cfg) and r["written_to"] == str(cfg)
    c = load(cfg)
    assert c.camera.calibration.mount.height_m == pytest.approx(r["height_m"], abs=1e-5)
    assert c.encoder.wheel_diameter_m == pytest.approx(r["wheel"]["wheel_diameter_m"], abs=1e-7)
    assert "encoder.latency_s" in r["written"] and c.encoder.latency_s == pytest.approx(r["encoder_latency_s"])
    neither = _cli(str(miscalibrated_drive))
    assert neither.returncode == EXIT_USAGE and "--imu" in neither.stderr
    both = _cli(str(miscalibrated_drive), "--distance", "3", "--encoder")
    assert both.returncode == EXIT_USAGE


# -- gyro -------------------------------------------------------------------------------------------------------
def _true_gyro(rec: Path) -> tuple[float, float]:
    sim = yaml.safe_load((rec / "recording.yaml").read_text())["simulation"]["imu"]
    return sim["gyro_bias_rps"][2], sim["gyro_scale"][2]  # the IMU is mounted level: its z is the base's


def test_gyro_bias_from_standstill_and_scale_from_two_turns(turns_drive):
    bias, scale = _true_gyro(turns_drive)
    assert abs(scale - 1.0) == pytest.approx(0.03)  # far enough off one that recovering it means something
    g = calibrate(turns_drive, imu=True)["gyro"]
    assert g["gyro_scale"] == pytest.approx(scale, rel=0.005)  # the target: 0.5 % from two turns
    assert 0 < g["gyro_scale_std"] < 0.005
    assert g["gyro_bias_rps"] == pytest.approx(bias, abs=math.radians(0.02))
    assert 0 < g["gyro_bias_std_rps"] < math.radians(0.05) and g["standstill_s"] >= 2.0
    assert g["turned_rad"] == pytest.approx(4 * math.pi, rel=0.01)
    assert abs(g["latency_s"]) < 0.001 and 0 < g["latency_std_s"] < 0.001  # stamped on time


def _late_copy(rec: Path, out: Path, latency_s: float, name: str = "imu.csv") -> Path:
    """The recording with its imu.csv's (or encoder.csv's) stamps latency_s later (a chip's filter, a polled
    reading's age; a serial line's delay)."""
    shutil.copytree(rec, out)
    target = out / name
    lines = target.read_text().splitlines()
    shift = round(latency_s * 1e9)
    moved = [f"{int(line.split(',', 1)[0]) + shift},{line.split(',', 1)[1]}" for line in lines[1:]]
    target.unlink()  # a link into the recording copied, perhaps: replaced, not written through
    target.write_text("\n".join([lines[0], *moved]) + "\n")
    return out


def test_the_gyro_s_latency_from_the_turns_onsets(turns_drive, tmp_path):
    # An MPU-6050 polled at 200 Hz stamps its readings about 5 ms after the motion; 6 ms here, and -3 (a camera
    # whose frames are stamped late instead). Measured: 6.06 and -2.94 ms, ± 0.27.
    for lag in (0.006, -0.003):
        g = calibrate(_late_copy(turns_drive, tmp_path / f"late{lag}", lag), imu=True)["gyro"]
        assert g["latency_s"] == pytest.approx(lag, abs=0.0005) and g["latency_std_s"] < 0.001


def test_an_imu_on_another_clock_fails_the_latency_check(turns_drive, tmp_path):
    # 80 ms late: beyond the ±50 ms searched. Not a latency to write, and not one to pass over either.
    g = calibrate(_late_copy(turns_drive, tmp_path / "far", 0.08), imu=True)
    assert g["gyro"]["latency_s"] is None and not g["check"]["checks"]["gyro_latency_plausible"]
    assert any("stamped more than 50 ms" in reason for reason in g["check"]["reasons"])


def test_gyro_calibration_is_refused_without_turns_or_an_imu(miscalibrated_drive, turns_drive, tmp_path):
    # The turns drive cut off after its first standstill (a recording that ended early: complete: false).
    still = _relabelled(turns_drive, tmp_path / "still", lambda m: m.update(complete=False))
    stamps = (turns_drive / "frames.csv").read_text().splitlines()
    (still / "frames.csv").unlink()
    (still / "frames.csv").write_text("\n".join(stamps[: 1 + int(2.5 * STOCK_FPS)]) + "\n")
    r = calibrate(still, imu=True)
    assert r["check"]["checks"]["standstill"] and not r["check"]["checks"]["turns"]
    assert r["gyro"]["gyro_bias_rps"] is not None and r["gyro"]["gyro_scale"] is None
    assert _cli(str(still), "--imu", "--write", str(_config(tmp_path))).returncode == EXIT_DATAERR
    # Judged against a config whose gyro scale is far from what the drive shows.
    cfg = _config(tmp_path)
    cfg.write_text(cfg.read_text().replace("gyro_scale: 1.0 ", "gyro_scale: 1.3 "))
    assert load(cfg).imu.gyro_scale == 1.3
    judged = calibrate(turns_drive, imu=True, against=cfg)
    assert not judged["check"]["checks"]["gyro_scale_plausible"]
    assert any("gyro scale" in reason for reason in judged["check"]["reasons"])
    # A recording without imu.csv.
    out = _cli(str(miscalibrated_drive), "--imu")
    assert out.returncode == EXIT_DATAERR and "imu.csv" in out.stderr


def test_imu_alone_writes_the_gyro_keys_and_the_fusion_starts_from_them(turns_drive, tmp_path):
    cfg = _config(tmp_path)
    out = _cli(str(turns_drive), "--imu", "--write", str(cfg))
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert set(r["written"]) == {"imu.gyro_bias_rps", "imu.gyro_scale", "imu.latency_s"} and "height_m" not in r
    c = load(cfg)
    assert c.imu.gyro_bias_rps == pytest.approx(r["gyro"]["gyro_bias_rps"], abs=1e-9)
    assert c.imu.gyro_scale == pytest.approx(r["gyro"]["gyro_scale"], abs=1e-9)
    assert c.imu.latency_s == pytest.approx(r["gyro"]["latency_s"], abs=1e-9)
    assert c.fusion_params().gyro_latency_s == c.imu.latency_s  # where the fusion's latency starts
    # The daemon and replay build their fusion from Config.fusion_params(): the calibration is its starting point.
    gyro = Fusion(c.fusion_params(), gyro=True).gyro
    assert gyro is not None
    assert (gyro.bias, gyro.scale) == pytest.approx((r["gyro"]["gyro_bias_rps"], r["gyro"]["gyro_scale"]))
    plain = Fusion(load(REPO_CONFIG).fusion_params(), gyro=True).gyro
    assert plain is not None and (plain.bias, plain.scale) == (0.0, 1.0)


def test_replay_starts_from_the_configured_gyro_calibration_and_goes_on_learning(turns_drive, tmp_path):
    from robotd import recording
    from robotd.offline.replay import run_odometry

    bias, scale = _true_gyro(turns_drive)
    off = bias + math.radians(0.3)  # a bias from another day: the filter starts there and learns today's
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"imu: {{gyro_bias_rps: {off}, gyro_scale: {scale}}}\n")
    rec = recording.load(turns_drive)
    fused, odo, steps = run_odometry(rec, fusion_params=load(cfg).fusion_params())
    assert fused and odo.gyro_bias_rps == pytest.approx(off)
    for _ in steps:
        pass
    assert abs(odo.gyro_bias_rps - bias) < 0.2 * abs(off - bias)
