"""Odometry (robotd/estimator/odometry.py) at its contract, on small synthetic drives with a wheel encoder.

These tests hold what any fusion behind it must keep: step() is pure
and deterministic, reset() starts afresh, a robot standing still stays put, a straight drive is measured with
the right sign and scale, a blank floor falls back to the wheel ('encoder'), fusion=False is the flow alone
('flow'), and encoder samples are taken with the frame they arrived before.

Frames come from a seeded random texture seen through robotd.sim.render's floor_under_pixels (no projection
code shared with the estimator's CameraModel), with the simulator's usual pitched, barrel-distorted camera at
160×120 (1.26 mm of floor a pixel at the centre). The encoder reads the robot's distance as the ACE-128 does,
500 times a second.
"""

from __future__ import annotations

import math
from dataclasses import fields

import cv2
import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.odometry import Odometry, OdometryPose
from robotd.estimator.params import KeyframeParams
from robotd.estimator.wheel import ROBOT_WHEEL
from robotd.sim.render import Lens, Placement, floor_under_pixels
from robotd.sim.simulate import TYPICAL_DISTORTION

W, H, F, HEIGHT_M = 160, 120, 150.0, 0.2
TEXEL_M = 0.5e-3
FPS = 120.0
ENCODER_HZ = 500.0
T0 = 1_000_000_000
COUNT_M = ROBOT_WHEEL.metres_per_count  # 1.42 mm

# The fused straight drive: the flow is good to ≤ 0.1 mm per keyframe here (tests/test_keyframe.py), and a
# keyframe lasts ~24 mm, so 0.35 m of drive gathers well under a millimetre; the wheel's distance is
# quantised to a count (1.42 mm). 2 mm is 0.6 % of the drive: a 1 % scale error, or a wheel read in the
# wrong unit, fails it.
FUSED_TOL_M = 2.0e-3
# The wheel alone: a count of quantisation, plus the reading carried forward over the sample's age (20 ms at
# a speed known to ~10 % from a 50 ms window: 0.6 mm at 0.3 m/s).
WHEEL_TOL_M = 2 * COUNT_M


def _camera():
    lens = Lens(W, H, F, F, (W - 1) / 2, (H - 1) / 2, TYPICAL_DISTORTION)
    place = Placement(0.12, 0.0, HEIGHT_M, math.radians(15.0), 0.0)
    mount = Mount(place.x_m, place.y_m, place.height_m, place.pitch_rad, place.yaw_rad)
    return CameraModel(W, H, Intrinsics(F, F, lens.cx, lens.cy), mount, TYPICAL_DISTORTION), floor_under_pixels(
        lens, place
    )


CAMERA, (BX, BY) = _camera()
_rng = np.random.default_rng(7)
_noise = _rng.uniform(0, 255, (round(0.6 / TEXEL_M), round(1.6 / TEXEL_M))).astype(np.float32)
TEXTURE = cv2.normalize(cv2.GaussianBlur(_noise, (0, 0), 3.0), None, 20, 235, cv2.NORM_MINMAX)
ORIGIN = (-0.8, -0.3)  # world position of the texture's corner: drives of ±0.6 m stay on it
BLANK = np.full((H, W), 128, np.uint8)


def view(x: float) -> np.ndarray:
    """The frame seen with the robot at (x, 0) heading along world x."""
    mx = ((x + BX - ORIGIN[0]) / TEXEL_M).astype(np.float32)
    my = ((BY - ORIGIN[1]) / TEXEL_M).astype(np.float32)
    return cv2.convertScaleAbs(cv2.remap(TEXTURE, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))


def profile(v: float, start_s: float = 0.1, accel: float = 2.0, stop_s: float | None = None):
    """Distance along a straight line against time: standing, accelerating to v, cruising (, braking, standing)."""
    dt = 1e-4
    t = np.arange(0.0, 5.0, dt)
    speed = np.clip((t - start_s) * accel, 0.0, abs(v))
    if stop_s is not None:
        speed = np.minimum(speed, np.clip((stop_s - t) * accel, 0.0, abs(v)))
    s = np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)]) * math.copysign(1.0, v)
    return lambda tq: np.interp(tq, t, s)


def drive(
    odo: Odometry,
    distance,
    n_frames: int,
    *,
    blank=lambda i: False,
    delay_s=lambda k: 0.0,
    phase: float = 0.37,
    as_generators: bool = False,
) -> list[OdometryPose]:
    """Runs odo over n_frames at 120 fps; each encoder sample k, stamped at its reading time, arrives delay_s(k)
    later and is handed over with the first frame at or after its arrival."""
    t_e = np.arange(0.0, n_frames / FPS + 0.1, 1.0 / ENCODER_HZ)
    pos = np.floor(distance(t_e) / COUNT_M + phase * 128).astype(np.int64) % 128
    te_ns = T0 + np.round(t_e * 1e9).astype(np.int64)
    arrive_ns = te_ns + np.array([round(delay_s(k) * 1e9) for k in range(len(t_e))], np.int64)
    k = 0
    poses = []
    for i in range(n_frames):
        t_ns = T0 + round(i / FPS * 1e9)
        samples = []
        while k < len(te_ns) and arrive_ns[k] <= t_ns:
            samples.append((int(te_ns[k]), int(pos[k])))
            k += 1
        frame = BLANK if blank(i) else view(float(distance(i / FPS)))
        poses.append(odo.step(frame, t_ns, iter(samples) if as_generators else samples))
    return poses


def truth(distance, i: int) -> float:
    return float(distance(i / FPS))


def assert_identical(a: list[OdometryPose], b: list[OdometryPose]) -> None:
    assert len(a) == len(b)
    for p, q in zip(a, b, strict=True):
        for f in fields(OdometryPose):
            u, v = getattr(p, f.name), getattr(q, f.name)
            if f.name == "cov":
                assert np.array_equal(u, v)
            elif f.name == "flow":
                assert (u.pose, u.delta, u.velocity, u.valid, u.keyframe, u.rel) == (
                    v.pose,
                    v.delta,
                    v.velocity,
                    v.valid,
                    v.keyframe,
                    v.rel,
                )
                assert np.array_equal(u.cov, v.cov)
            else:
                assert u == v, f.name


# ---------------------------------------------------------------------------------------------------------------


def test_pure_deterministic_and_reset_gives_the_same_trajectory_again():
    d = profile(0.3)
    a = Odometry(CAMERA)
    first = drive(a, d, 90)
    # A second object, fed the same samples through one-shot iterators instead of lists.
    second = drive(Odometry(CAMERA), d, 90, as_generators=True)
    assert_identical(first, second)
    a.reset()
    again = drive(a, d, 90)
    assert_identical(first, again)
    assert first[-1].x_m > 0.05  # the trajectory compared is a real one
    assert {p.source for p in first[10:]} == {"fused"}


def test_a_robot_standing_still_stays_at_the_origin():
    still = profile(0.3, start_s=10.0)  # never starts
    poses = drive(Odometry(CAMERA), still, 60)
    for p in poses:
        assert abs(p.x_m) < 1e-4 and abs(p.y_m) < 1e-4
        assert abs(p.yaw_rad) < 1e-4
        assert abs(p.vx_mps) < 1e-3 and abs(p.yaw_rate_rps) < 1e-3
    assert poses[-1].source == "fused"
    assert not any(p.slip for p in poses)
    assert np.all(np.isfinite(poses[-1].cov))


@pytest.mark.parametrize("v", [0.3, -0.3], ids=["forward", "backward"])
def test_a_straight_drive_is_measured_with_its_sign_and_scale(v):
    d = profile(v)
    n = 150  # 1.25 s: 0.1 s standing, 0.15 s accelerating, then 0.3 m/s: about 0.33 m
    poses = drive(Odometry(CAMERA), d, n)
    end = poses[-1]
    expected = truth(d, n - 1)
    assert abs(expected) > 0.3
    assert math.copysign(1.0, end.x_m) == math.copysign(1.0, v)
    assert end.x_m == pytest.approx(expected, abs=FUSED_TOL_M)
    assert abs(end.y_m) < FUSED_TOL_M
    assert abs(end.yaw_rad) < 5e-3
    assert end.vx_mps == pytest.approx(v, rel=0.05)
    assert end.source == "fused"
    assert not any(p.slip for p in poses)
    # Along the way, not only at the end.
    for i in range(20, n, 10):
        assert poses[i].x_m == pytest.approx(truth(d, i), abs=FUSED_TOL_M)
    cov = end.cov
    np.testing.assert_allclose(cov, cov.T, rtol=1e-9, atol=1e-15)
    assert np.linalg.eigvalsh(cov).min() > 0.0


def test_a_blank_floor_is_the_wheel_alone():
    d = profile(0.3)
    n = 150
    poses = drive(Odometry(CAMERA), d, n, blank=lambda i: True)
    assert {p.source for p in poses} == {"encoder"}
    assert all(p.quality == 0.0 and not p.flow.valid for p in poses)
    end = poses[-1]
    assert end.x_m == pytest.approx(truth(d, n - 1), abs=WHEEL_TOL_M)
    assert end.vx_mps == pytest.approx(0.3, rel=0.25)  # a 50 ms window of 1.42 mm counts
    # A chassis with no flow keeps its heading: nothing turns it.
    assert abs(end.y_m) < 1e-9 and abs(end.yaw_rad) < 1e-9
    for i in range(30, n, 10):
        assert poses[i].x_m == pytest.approx(truth(d, i), abs=WHEEL_TOL_M)
    # Less sure than with the floor in view, and saying so.
    assert end.cov[0, 0] > 0.0


def test_without_fusion_it_is_the_flow_alone_and_the_wheel_is_ignored():
    d = profile(0.3)
    n = 90
    with_wheel = drive(Odometry(CAMERA, fusion=False), d, n)
    no_samples = drive(Odometry(CAMERA, fusion=False), d, n, delay_s=lambda k: 1e3)  # none ever arrives
    assert {p.source for p in with_wheel} == {"flow"}
    assert_identical(with_wheel, no_samples)
    for p in with_wheel:
        assert (p.x_m, p.y_m, p.yaw_rad) == p.flow.pose
    assert with_wheel[-1].x_m == pytest.approx(truth(d, n - 1), abs=FUSED_TOL_M)


def test_fusion_off_on_a_blank_floor_says_flow_and_does_not_move():
    poses = drive(Odometry(CAMERA, fusion=False), profile(0.3), 40, blank=lambda i: True)
    assert {p.source for p in poses} == {"flow"}
    assert not any(p.flow.valid for p in poses)
    assert poses[-1].x_m == 0.0  # no flow and no wheel: nothing to move it


def test_samples_given_with_the_frame_they_arrived_before_give_the_same_trajectory():
    # The daemon hands over each sample with the first frame after it arrived, some milliseconds after its
    # time; replay has them all on time. Within the filter's lag the trajectory must be the same, bit for bit.
    d = profile(0.3)
    n = 120
    on_time = drive(Odometry(CAMERA), d, n)
    rng = np.random.default_rng(3)
    delays = rng.uniform(0.0, 0.012, 2000)
    late = drive(Odometry(CAMERA), d, n, delay_s=lambda k: float(delays[k]))
    assert_identical(on_time, late)
    assert {p.source for p in on_time[10:]} == {"fused"}


def test_samples_arriving_late_in_bursts_are_not_lost():
    # A serial reader that hands over 50 ms of samples at a time, on a blank floor where the wheel is all there
    # is: the drive (which ends standing) is still measured in full.
    d = profile(0.3, stop_s=0.9)
    n = 130
    burst = drive(Odometry(CAMERA), d, n, blank=lambda i: True, delay_s=lambda k: 0.05 - (k % 25) / ENCODER_HZ)
    steady = drive(Odometry(CAMERA), d, n, blank=lambda i: True)
    final = truth(d, n - 1)
    assert final > 0.15
    assert steady[-1].x_m == pytest.approx(final, abs=WHEEL_TOL_M)
    assert burst[-1].x_m == pytest.approx(final, abs=WHEEL_TOL_M)


@pytest.mark.parametrize(
    "flat_field",
    [False, True],
    ids=["no-flat-field", "flat-field"],
)
def test_a_featureless_stretch_early_in_a_drive_is_bridged_by_the_wheel(flat_field):
    d = profile(0.3, start_s=0.0)
    n, gap = 70, range(24, 50)  # 0.2 s on the floor, then 0.22 s (6.5 cm) with nothing to see
    poses = drive(Odometry(CAMERA, params=KeyframeParams(flat_field=flat_field)), d, n, blank=lambda i: i in gap)
    assert {poses[i].source for i in gap} == {"encoder"}
    assert not any(p.slip for p in poses)
    for i in (gap[-1], n - 1):
        assert poses[i].x_m == pytest.approx(truth(d, i), abs=WHEEL_TOL_M)
    assert poses[-1].source == "fused"


@pytest.mark.parametrize("newer_samples", [False, True])
def test_the_gyro_turn_of_a_frame_is_over_the_frame_interval_not_its_samples(newer_samples):
    # 200 Hz samples, frames at 120 fps: a frame's latest sample is up to 5 ms older than the frame (replay), or,
    # live, the samples handed over with a frame may be a little newer than it. The turn credited to a frame must
    # be the one over the frames' own interval — the chain's — or a turn at 1 rad/s is 5 mrad off per frame.
    from robotd.estimator.imu import ImuSample

    camera = CameraModel(320, 240, Intrinsics(300, 300, 159.5, 119.5), Mount(0.0, 0.0, 0.2))
    odo = Odometry(camera, imu_rotation=np.eye(3))

    def rate(t_s: float) -> float:
        return 1.0 + 0.5 * t_s  # rad/s, turning faster and faster

    samples = [ImuSample(round(k * 5e6), (0.0, 0.0, rate(k * 5e-3)), (0.0, 0.0, 9.81)) for k in range(400)]
    frames = [round(2.5e6 + i * 1e9 / 120) for i in range(200)]
    j = 0
    prev = None
    for t in frames:
        horizon = t + (4_000_000 if newer_samples else 0)  # live: samples up to 4 ms past the frame came with it
        k = j
        while j < len(samples) and samples[j].t_ns <= horizon:
            j += 1
        turn = odo._integrate_gyro(samples[k:j], t)
        odo._t_ns = t  # as step() keeps it: the integrator holds the first sample back to the last frame
        if prev is not None:
            t0, t1 = prev * 1e-9, t * 1e-9
            true_turn = (t1 - t0) + 0.25 * (t1 * t1 - t0 * t0)
            assert turn == pytest.approx(true_turn, abs=1e-5)  # what holding the rate over ≤ 5 ms leaves (old: 1.7e-3)
        prev = t
