"""The simulator's rough effects: the IMU, the chassis' bounce over an uneven floor, the long patrol. Tiny images
and low frame rates keep it fast; the frames themselves matter only where the bounce must move them."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robotd import recording
from robotd.cli import main
from robotd.sim.chassis import ChassisMotion, ChassisSpec
from robotd.sim.imu import ImuSpec, sample_imu
from robotd.sim.render import Placement, floor_under_pixels, posed_floor_under_pixels, undistort_grid
from robotd.sim.simulate import SimSpec, simulate
from robotd.sim.trajectory import Drive, Leg, make_drive

TINY = {"width": 64, "height": 48, "fps": 30.0}
FILES = ("frames.npy", "frames.csv", "encoder.csv", "truth.tum")


@pytest.fixture(scope="module")
def rough_circle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rough") / "circle"
    simulate(out, SimSpec("circle", seed=11, speed_scale=2.0, **TINY).with_rough_effects())
    return out


def test_new_effects_are_off_by_default_and_rough_adds_them_to_all_effects():
    spec = SimSpec()
    assert spec.imu is None and spec.chassis is None
    assert spec.with_all_effects().imu is None and spec.with_all_effects().chassis is None
    rough = spec.with_rough_effects()
    assert rough.imu == ImuSpec() and rough.chassis == ChassisSpec()
    assert replace(rough, imu=None, chassis=None) == spec.with_all_effects()


def test_mean_gyro_z_is_the_truth_yaw_rate_through_scale_plus_bias(rough_circle: Path):
    rec = recording.load(rough_circle)
    imu, truth, sim = rec.imu, rec.truth, rec.metadata["simulation"]["imu"]
    assert imu is not None and imu.info.rate_hz == 200.0
    assert 0.9 < len(imu) / (200.0 * (imu.t_ns[-1] - imu.t_ns[0]) / 1e9) < 1.1
    bias, scale = sim["gyro_bias_rps"][2], sim["gyro_scale"][2]
    assert math.radians(0.1) <= abs(bias) <= math.radians(0.5) and abs(scale - 1) == pytest.approx(0.005)
    inside = (imu.t_ns >= truth.t_ns[0]) & (imu.t_ns <= truth.t_ns[-1])
    yaw = np.unwrap(truth.yaw)
    true_rate = (yaw[-1] - yaw[0]) / ((truth.t_ns[-1] - truth.t_ns[0]) / 1e9)
    assert true_rate == pytest.approx(2 * math.pi / ((truth.t_ns[-1] - truth.t_ns[0]) / 1e9), rel=0.01)
    mean = imu.gyro[inside, 2].mean()
    # Noise on the mean ~0.002 °/s; the tolerance is far below the bias (≥ 0.1 °/s) and the scale error (0.13 °/s).
    assert mean == pytest.approx(scale * true_rate + bias, abs=math.radians(0.03))
    assert abs(mean - true_rate) > math.radians(0.05)  # and the errors are really there
    # The accelerometer carries gravity on z (the body tilts by tenths of a degree) and the centripetal force on y.
    assert imu.accel[:, 2].mean() == pytest.approx(9.80665, abs=0.15)
    assert imu.accel[inside, 1].mean() > 0.1  # v²/r towards the centre of a left turn


def test_gyro_bias_is_recoverable_at_standstill():
    drive = Drive.from_legs("still-then-go", [Leg(0.5)], start_pause_s=3.0)
    motion = ChassisMotion(ChassisSpec(), drive, mount_x_m=0.12, mount_y_m=0.0, seed=1)
    s = sample_imu(drive, ImuSpec(), motion, seed=4)
    still = s.t_s < 2.9
    assert np.abs(s.true_gyro[still]).max() < 1e-9  # a robot standing still does not bounce
    sigma_mean = math.radians(0.005) * math.sqrt(200.0) / math.sqrt(still.sum())
    assert np.abs(s.gyro[still].mean(0) - s.gyro_bias).max() < 5 * sigma_mean
    assert np.all(np.abs(np.degrees(s.gyro_bias)) >= 0.1) and np.all(np.abs(np.degrees(s.gyro_bias)) <= 0.5)
    assert np.linalg.norm(s.accel[still].mean(0)) == pytest.approx(9.80665, abs=0.2)


def test_a_late_imu_stamps_each_sample_its_latency_after_the_motion():
    drive = make_drive("s-curve", speed_scale=2.0)
    on_time = sample_imu(drive, ImuSpec(), None, seed=3)
    late = sample_imu(drive, ImuSpec(latency_s=0.005), None, seed=3)
    assert np.array_equal(late.t_s, on_time.t_s) and np.array_equal(late.gyro, on_time.gyro)
    lag = late.stamp_s - late.t_s
    assert np.median(lag) == pytest.approx(0.005, abs=2e-5) and np.all(np.diff(late.stamp_s) > 0)


def test_gyro_feels_the_pitch_the_camera_is_rendered_with():
    drive = make_drive("straight-1m", speed_scale=3.0)  # no yaw: the gyro's y axis is the pitch rate alone
    motion = ChassisMotion(ChassisSpec(floor_bump_rms_m=0.0), drive, mount_x_m=0.12, mount_y_m=0.0, seed=2)
    s = sample_imu(drive, ImuSpec(), motion, seed=3)
    pitch_from_gyro = np.cumsum(s.true_gyro[:, 1]) / 200.0
    pitch_rendered = np.array([motion.camera_attitude(t)[2] for t in s.t_s])
    rendered_change = pitch_rendered - pitch_rendered[0]
    assert np.abs(rendered_change).max() > math.radians(1.0)  # 1° per m/s² at 1.5 m/s²
    assert np.abs(pitch_from_gyro - rendered_change).max() < math.radians(0.05)


def test_lifted_and_pitched_camera_sees_the_floor_moved():
    place = Placement(0.12, 0.0, 0.20, 0.0, 0.0)
    from robotd.sim.render import Lens

    lens = Lens(64, 48, 60.0, 60.0, 31.5, 23.5)
    grid = undistort_grid(lens)
    bx, by = floor_under_pixels(lens, place)
    same = posed_floor_under_pixels(grid, place, 0.0, 0.0, 0.0)
    assert np.allclose(same[0], bx) and np.allclose(same[1], by)
    up_x, _ = posed_floor_under_pixels(grid, place, 0.002, 0.0, 0.0)
    assert np.ptp(up_x) / np.ptp(bx) == pytest.approx(0.202 / 0.200, rel=1e-6)  # 2 mm higher: 1 % more floor
    # Nose down by 1° about a pivot at the camera's height over the rear axle: the camera drops 2.1 mm by its
    # 12 cm lever and looks 3.5 mm backwards.
    th = math.radians(1.0)
    nose_down_x, _ = posed_floor_under_pixels(grid, place, 0.0, 0.0, th, 0.20)
    centre_x = 0.12 * math.cos(th) - (0.20 - 0.12 * math.sin(th)) * math.tan(th)
    assert nose_down_x.mean() - bx.mean() == pytest.approx(centre_x - 0.12, abs=4e-4)
    assert centre_x - 0.12 == pytest.approx(-0.0035, abs=1e-4)


def test_bounce_moves_the_image_but_not_the_truth(tmp_path: Path):
    flat = SimSpec("straight-1m", seed=3, speed_scale=3.0, **TINY).with_all_effects()
    simulate(tmp_path / "flat", flat)
    simulate(tmp_path / "bounce", replace(flat, chassis=ChassisSpec()))
    for name in ("frames.csv", "encoder.csv", "truth.tum"):
        assert (tmp_path / "flat" / name).read_bytes() == (tmp_path / "bounce" / name).read_bytes(), name
    a = recording.load(tmp_path / "flat").frames.astype(np.int16)
    b = recording.load(tmp_path / "bounce").frames.astype(np.int16)
    moving = np.abs(a - b).mean(axis=(1, 2))
    assert moving[len(moving) // 2] > 2.0  # mid-drive the bounced camera sees other pixels


def test_the_imu_changes_nothing_else(tmp_path: Path):
    plain = SimSpec("straight-1m", seed=4, speed_scale=3.0, **TINY).with_all_effects()
    simulate(tmp_path / "plain", plain)
    simulate(tmp_path / "imu", replace(plain, imu=ImuSpec()))
    for name in FILES:
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "imu" / name).read_bytes(), name
    assert not (tmp_path / "plain" / "imu.csv").exists() and recording.load(tmp_path / "plain").imu is None


def test_long_patrol_is_over_15_m_and_closes():
    d = make_drive("patrol-17m")
    assert d.path_length() >= 15.0
    assert abs(d.x[-1]) < 1e-4 and abs(d.y[-1]) < 1e-4
    assert d.yaw[-1] == pytest.approx(3 * 2 * math.pi, abs=1e-3)
    fast = make_drive("patrol-17m", speed_scale=4.0)  # up to 1 m/s, as --speed-scale 4 drives it
    assert np.abs(fast.speed(fast.t_s)).max() == pytest.approx(1.0, abs=1e-6)


def test_same_seed_same_rough_drive(tmp_path: Path):
    spec = SimSpec("square", seed=7, speed_scale=4.0, **TINY).with_rough_effects()
    simulate(tmp_path / "a", spec)
    simulate(tmp_path / "b", spec)
    simulate(tmp_path / "c", replace(spec, seed=8))
    for name in (*FILES, "imu.csv", "recording.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    a, c = recording.load(tmp_path / "a").imu, recording.load(tmp_path / "c").imu
    assert not np.array_equal(a.gyro[: len(c)][:100], c.gyro[:100])


def test_simulate_command_flags(tmp_path: Path, capsys):
    base = ["simulate", "--scenario", "straight-1m", "--width", "64", "--height", "48", "--fps", "20",
            "--speed-scale", "3"]  # fmt: skip
    assert main([*base[:1], str(tmp_path / "imu"), *base[1:], "--imu"]) == 0
    assert main([*base[:1], str(tmp_path / "rough"), *base[1:], "--rough"]) == 0
    assert main([*base[:1], str(tmp_path / "bounce"), *base[1:], "--bounce"]) == 0
    assert main([*base[:1], str(tmp_path / "late"), *base[1:], "--imu-latency-ms", "5"]) == 0  # implies --imu
    capsys.readouterr()
    assert recording.load(tmp_path / "late").metadata["simulation"]["imu"]["latency_s"] == 0.005
    assert main([*base[:1], str(tmp_path / "late-wheel"), *base[1:], "--encoder-latency-ms", "8"]) == 0
    capsys.readouterr()
    on_time, late_wheel = recording.load(tmp_path / "imu"), recording.load(tmp_path / "late-wheel")
    assert late_wheel.metadata["simulation"]["encoder_latency_s"] == 0.008
    # The same wheel read at the same times, each stamped 8 ms later; the frames as they were.
    assert np.array_equal(late_wheel.encoder.t_ns, on_time.encoder.t_ns + 8_000_000)
    assert np.array_equal(late_wheel.encoder.position, on_time.encoder.position)
    assert np.array_equal(late_wheel.t_ns, on_time.t_ns) and "encoder_latency_s" not in on_time.metadata["simulation"]
    imu, rough, bounce = (recording.load(tmp_path / n) for n in ("imu", "rough", "bounce"))
    assert imu.imu is not None and "chassis" not in imu.metadata["simulation"]
    assert rough.imu is not None and "chassis" in rough.metadata["simulation"] and rough.camera.distorted
    assert bounce.imu is None and "chassis" in bounce.metadata["simulation"]
