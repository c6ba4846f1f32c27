"""The fusion (robotd/estimator/fusion.py) through Odometry on scripted flow, wheel and gyro: fast and exact.

A scripted flow estimator stands in for KeyframeFlow: it chains keyframe-relative fits of a known drive exactly as
the real one does (pose = keyframe ⊕ rel, a new keyframe every few centimetres), with whatever quality and
dropouts a test asks for. The wheel is an ACE-128 on the 58 mm wheel; the gyro a 200 Hz one with a bias.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.flow import FlowStep
from robotd.estimator.imu import ImuSample
from robotd.estimator.odometry import Odometry
from robotd.estimator.params import FusionParams
from robotd.estimator.se2 import between, compose
from robotd.estimator.wheel import ROBOT_WHEEL

FPS = 120.0
DT_NS = round(1e9 / FPS)
Z3 = np.zeros((3, 3))


class ScriptedFlow:
    """Keyframe-relative fits of a scripted drive: truth(t) → pose; fit(i) → (valid, quality)."""

    name = "keyframe"

    def __init__(self, truth, fit=lambda i: (True, 0.9), renew_m=0.02, noise=0.0, seed=0, yaw_noise=0.0):
        self.truth, self.fit, self.renew_m, self.noise, self.yaw_noise = truth, fit, renew_m, noise, yaw_noise
        self.reset()
        self._rng = np.random.default_rng(seed)

    def reset(self):
        self.i = 0
        self.kf_true = self.kf_est = None
        self.pose = (0.0, 0.0, 0.0)

    def step(self, frame, t_ns):
        i, self.i = self.i, self.i + 1
        true = self.truth(i / FPS)
        if self.kf_true is None:
            self.kf_true, self.kf_est = true, self.pose
            return FlowStep(t_ns, self.pose, Z3, (0, 0, 0), Z3, (0, 0, 0), 0.0, False, keyframe=True)
        valid, quality = self.fit(i)
        if not valid:  # the real estimator renews its keyframe on a frame without a fit
            self.kf_true, self.kf_est = true, self.pose
            return FlowStep(t_ns, self.pose, Z3, (0, 0, 0), Z3, (0, 0, 0), 0.0, False, keyframe=True)
        rel = between(self.kf_true, true)
        rel = (rel[0] + self._rng.normal(0, self.noise), rel[1] + self._rng.normal(0, self.noise), rel[2])
        if self.yaw_noise:
            rel = (rel[0], rel[1], rel[2] + self._rng.normal(0, self.yaw_noise))
        before, self.pose = self.pose, compose(self.kf_est, rel)
        renew = math.hypot(rel[0], rel[1]) > self.renew_m
        if renew:
            self.kf_true, self.kf_est = true, self.pose
        cov = np.diag([1e-8, 1e-8, max(1e-6, self.yaw_noise**2)])
        return FlowStep(t_ns, self.pose, cov, between(before, self.pose), cov, (0.3, 0.0, 0.0), quality, True,
                        keyframe=renew, rel=rel, rel_cov=cov)  # fmt: skip


def camera(pitch_rad=0.0):
    return CameraModel(320, 240, Intrinsics(317.4, 317.4, 159.5, 119.5), Mount(0.12, 0.0, 0.2, pitch_rad, 0.0))


def arc(v=0.3, kappa=0.0, start_s=0.2):
    """Rear-axle pose at t for a drive at speed v on curvature kappa(s), starting at start_s (a numeric path)."""
    n = 20000
    ts = np.linspace(0, 60, n)
    s = np.maximum(ts - start_s, 0.0) * v
    k = np.array([kappa(x) if callable(kappa) else kappa for x in s])
    ds = np.diff(s, prepend=0.0)
    th = np.cumsum(k * ds)
    x = np.cumsum(np.cos(th) * ds)
    y = np.cumsum(np.sin(th) * ds)

    def truth(t):
        return (float(np.interp(t, ts, x)), float(np.interp(t, ts, y)), float(np.interp(t, ts, th)))

    def distance(t):
        return float(np.interp(t, ts, s))

    def yaw_rate(t):
        return float(np.interp(t, ts, np.gradient(th, ts)))

    return truth, distance, yaw_rate


def assert_is_the_flow(poses, distance_m):
    """The fused pose is the flow's: the heading bit for bit, the position within what an applied λ may move it
    (the λ measured against a calibrated camera is applied only as far as the camera may be off: 0.05 % here)."""
    assert all(p.yaw_rad == p.flow.pose[2] for p in poses)
    gap = max(math.hypot(p.x_m - p.flow.pose[0], p.y_m - p.flow.pose[1]) for p in poses)
    assert gap <= 0.0005 * distance_m


def drive(flow, distance, seconds, *, yaw_rate=None, bias=0.0, gyro_scale=1.0, wheel_scale=1.0, imu=True,
          gyro_gap=None, each=None, pitch_rate=None, roll_rate=None, cam=None, gyro_latency=0.0,
          **kw):  # fmt: skip
    """Runs an Odometry over the script; returns (odometry, poses). Encoder at 500 Hz, gyro at 200 Hz (the chassis
    pitching at pitch_rate(t), rolling at roll_rate(t) when given; each sample stamped gyro_latency s after the
    motion it reads), none of its samples in gyro_gap (t0, t1) when given; each(i, pose, odometry) after every
    frame when given."""
    odo = Odometry(cam or camera(), imu_rotation=np.eye(3) if imu else None, **kw)
    odo.estimator = flow
    poses = []
    te_next = 0.0
    tg = 0.0
    for i in range(round(seconds * FPS)):
        t = i / FPS
        enc, gyro = [], []
        while te_next <= t:
            pos = round(distance(te_next) * wheel_scale / ROBOT_WHEEL.metres_per_count) % 128
            enc.append((round(te_next * 1e9), pos))
            te_next += 1 / 500
        while tg <= t:
            if gyro_gap is None or not gyro_gap[0] <= tg < gyro_gap[1]:
                tm = tg - gyro_latency  # when the motion it reads happened
                wz = gyro_scale * (yaw_rate(tm) if yaw_rate else 0.0) + bias
                wx, wy = roll_rate(tm) if roll_rate else 0.0, pitch_rate(tm) if pitch_rate else 0.0
                gyro.append(ImuSample(round(tg * 1e9), (wx, wy, wz), (0.0, 0.0, 9.81)))
            tg += 1 / 200
        poses.append(odo.step(None, i * DT_NS, enc, gyro if imu else ()))
        if each is not None:
            each(i, poses[-1], odo)
    return odo, poses


def test_where_the_floor_is_seen_the_fused_pose_is_the_flow_bit_for_bit():
    # Without a gyro. Every fit weak (0.2–0.5: a bouncing, blurred 1 m/s drive scores so), some keyframes renewed on
    # the weakest: the old filter threw such fits away and ended 5–10× worse than the flow. Now each one is chained.
    truth, distance, _ = arc(kappa=lambda s: 1.5 * math.sin(2 * s))
    rng = np.random.default_rng(1)
    qualities = rng.uniform(0.2, 0.5, 2000)
    flow = ScriptedFlow(truth, fit=lambda i: (True, float(qualities[i])), noise=2e-4)
    _, poses = drive(flow, distance, 10.0, imu=False)
    assert_is_the_flow(poses, distance(10.0))
    assert {p.source for p in poses[30:]} == {"fused"}


def test_with_a_gyro_the_heading_is_better_than_the_flow_s_where_the_fits_turn_noisily():
    # Each renewal's fit 1 mrad off in heading (a fast drive's fits are 0.3–0.5, a bouncing one's 0.7): the
    # chain's heading walks by √N of it. The gyro (0.3 °/s bias, learnt standing at the start; 0.5 % scale error,
    # learnt against the chain in the turn) carries the heading between renewals. Over eight seeds the fused
    # heading's and position's worst errors are smaller on the whole, and on most drives one by one. Not on
    # every one: the scale is learnt only as well as the chain's turns tell it (docs/estimator.md, "The gyro").
    truth, distance, yaw_rate = arc(kappa=lambda s: 1.5 * math.sin(2 * s), start_s=1.0)
    ratios = []
    for seed in range(8):
        worst = {}
        for imu in (False, True):
            flow = ScriptedFlow(truth, yaw_noise=1e-3, seed=seed)
            _, poses = drive(flow, distance, 11.0, yaw_rate=yaw_rate, bias=math.radians(0.3), gyro_scale=1.005,
                             imu=imu)  # fmt: skip
            yaw = max(abs(p.yaw_rad - truth(i / FPS)[2]) for i, p in enumerate(poses))
            pos = max(math.hypot(p.x_m - truth(i / FPS)[0], p.y_m - truth(i / FPS)[1]) for i, p in enumerate(poses))
            worst[imu] = (yaw, pos)
        assert worst[False][0] > 0.008  # the flow's own walk
        ratios.append((worst[True][0] / worst[False][0], worst[True][1] / worst[False][1]))
    yaw_ratio, pos_ratio = np.array(ratios).T
    assert np.median(yaw_ratio) < 0.7 and np.median(pos_ratio) < 0.5
    assert (pos_ratio < 1.0).sum() >= 6


def test_a_gyro_stamped_late_is_learnt_and_the_heading_keeps_up_with_the_turns():
    # An MPU-6050's low-pass filter and a polled sample's age stamp its readings ~5 ms after the motion: the gyro's
    # turn then lags the true one by 5 ms × the rate's change, 7 mrad at 1.5 rad/s, back and forth on an S at
    # 1 m/s. The renewals tell the latency (fusion.py, GyroLatency) and the heading is corrected for it.
    truth, distance, yaw_rate = arc(v=1.0, kappa=lambda s: 1.5 * math.sin(2 * s), start_s=1.0)

    def run(latency, **kw):
        flow = ScriptedFlow(truth, yaw_noise=3e-4, seed=3, renew_m=0.02)
        odo, poses = drive(flow, distance, 8.0, yaw_rate=yaw_rate, bias=math.radians(0.3), gyro_latency=latency,
                           fusion_params=FusionParams(**kw))  # fmt: skip
        late = range(round(4.0 * FPS), len(poses))  # once the first turns have told it
        return odo._fusion.gyro.latency, max(abs(poses[i].yaw_rad - truth(i / FPS)[2]) for i in late)

    learnt, yaw_err = run(0.006)
    held, yaw_err_held = run(0.006, gyro_latency_sigma_s=0.0)
    assert abs(learnt.estimate - 0.006) < 0.001 and 0.003 < learnt.seconds <= learnt.estimate
    assert held.seconds == 0.0
    assert yaw_err < 0.5 * yaw_err_held  # measured: 3.9 mrad against 9.7 (the latency learnt 5.5 ms, used 4.4)
    # Stamped on time, nothing is learnt: the correction stays at the prior, and the heading as without it.
    none, yaw_err_none = run(0.0)
    _, yaw_err_none_held = run(0.0, gyro_latency_sigma_s=0.0)
    assert abs(none.seconds) < 0.0005 and yaw_err_none < 1.1 * yaw_err_none_held


def test_through_a_blank_floor_the_late_gyro_is_corrected_as_on_the_floor():
    # The same S at 1 m/s with the gyro 6 ms late; half a second of blank floor after the latency is learnt, while
    # the turn's rate changes: the dead reckoning takes the gyro's turn with the same correction. Measured: the
    # heading's error moves by 2.2 mrad over the blank (the part of the latency not yet used); 5.3 without it.
    truth, distance, yaw_rate = arc(v=1.0, kappa=lambda s: 1.5 * math.sin(2 * s), start_s=1.0)
    b0, b1 = round(5.0 * FPS), round(5.5 * FPS)
    flow = ScriptedFlow(truth, yaw_noise=3e-4, seed=3, renew_m=0.02, fit=lambda i: (not b0 <= i < b1, 0.9))
    odo, poses = drive(flow, distance, 5.6, yaw_rate=yaw_rate, bias=math.radians(0.3), gyro_latency=0.006)
    assert {p.source for p in poses[b0 + 1 : b1]} == {"encoder+gyro"} and odo._fusion.gyro.latency.seconds > 0.003
    err = [poses[i].yaw_rad - truth(i / FPS)[2] for i in (b0 - 1, b1 - 1)]
    assert abs(err[1] - err[0]) < 0.0035


def test_the_latency_is_its_renewals_slope_and_not_moved_by_a_fit_gone_wrong():
    from robotd.estimator.fusion import GyroLatency

    rng = np.random.default_rng(7)
    lat = GyroLatency(0.0, 0.005)
    for k in range(200):
        dw = 0.08 * math.sin(0.3 * k)  # the rate's change over a renewal: turns beginning and ending
        # The chassis rolls into each turn a little after it begins, and the fit reads 0.12 of the roll's change
        # as a turn: 1.3 ms of latency, were it not fitted beside it.
        roll = 0.01 * math.sin(0.3 * k - 0.5)
        lat.learn(0.004 * dw + 0.12 * roll + rng.normal(0.0, 1e-4), dw, (1e-4) ** 2, (roll, 0.0))
        if k == 100:
            lat.learn(0.05, 0.08, (1e-4) ** 2)  # 0.05 rad off: a fit gone wrong, skipped
    assert abs(lat.estimate - 0.004) < 0.0003
    # The correction used is the estimate less its standard error, towards it from the prior.
    assert 0.0 < lat.seconds < lat.estimate
    # Learnt from what the prior says already, it stays there.
    quiet = GyroLatency(0.002, 0.005)
    for k in range(200):
        dw = 0.08 * math.sin(0.3 * k)
        quiet.learn(0.002 * dw + rng.normal(0.0, 1e-4), dw, (1e-4) ** 2)
    assert abs(quiet.seconds - 0.002) < 1e-4
    off = GyroLatency(0.003, 0.0)  # gyro_latency_sigma_s 0: held as configured
    off.learn(0.01 * 0.08, 0.08, (1e-4) ** 2)
    assert off.seconds == 0.003


def test_a_gyro_that_disagrees_with_the_floor_is_not_trusted_for_the_heading():
    # A wrongly mounted or stuck gyro reads no turn while the floor turns: after a few 5σ disagreements the
    # heading is the flow's own again, exactly, and a blank patch holds the steering instead of the dead gyro.
    truth, distance, _ = arc(kappa=lambda s: 0.8 * math.sin(1.5 * s))
    blank = (round(8.0 * FPS), round(8.5 * FPS))
    flow = ScriptedFlow(truth, fit=lambda i: (not blank[0] <= i < blank[1], 0.9))
    odo, poses = drive(flow, distance, 10.0)  # no yaw_rate: the gyro reads zero
    gyro = odo._fusion.gyro
    assert not gyro.consistent and gyro.rejected >= 2
    apart = [i for i, p in enumerate(poses[: blank[0]]) if abs(p.yaw_rad - p.flow.pose[2]) > 1e-9]
    assert apart and apart[-1] < blank[0] - FPS  # the flow's own heading, exactly, for the last second or more
    assert {p.source for p in poses[blank[0] + 1 : blank[1]]} == {"encoder"}
    end, t = poses[-1], truth(10.0 - 1 / FPS)
    assert abs(end.yaw_rad - t[2]) < 0.05  # (the gyro's zero, believed throughout: 0.65 rad)


def test_a_gyro_that_agrees_again_carries_the_heading_again():
    # Stuck at zero for the first 4 s of a turning drive, then right: after 100 renewals in a row that agree.
    truth, distance, yaw_rate = arc(kappa=lambda s: 0.8 * math.sin(1.5 * s))
    odo, poses = drive(ScriptedFlow(truth), distance, 14.0, yaw_rate=lambda t: yaw_rate(t) if t > 4.0 else 0.0)
    assert odo._fusion.gyro.rejected >= 2 and odo._fusion.gyro.consistent
    end, t = poses[-1], truth(14.0 - 1 / FPS)
    assert abs(end.yaw_rad - t[2]) < 0.01


def test_at_a_renewal_the_heading_s_variance_is_the_gyro_filter_s_and_p_stays_a_covariance():
    truth, distance, yaw_rate = arc(kappa=lambda s: 1.5 * math.sin(2 * s), start_s=1.0)
    checked = []

    def check(i, p, odo):
        g = odo._fusion.gyro
        if p.flow.keyframe and i > 10:
            assert odo._fusion.pose_cov[2, 2] == pytest.approx(g.heading_var, rel=1e-12)
            checked.append(i)
        assert np.allclose(g.P, g.P.T, atol=1e-18)
        assert np.linalg.eigvalsh(g.P).min() > -1e-15

    odo, _ = drive(ScriptedFlow(truth, yaw_noise=4e-4, seed=2), distance, 6.0, yaw_rate=yaw_rate, bias=0.005,
                   gyro_scale=1.005, each=check)  # fmt: skip
    assert len(checked) > 50 and odo._fusion.gyro.renewals > 50


def test_a_gyro_that_drops_samples_in_a_turn_is_no_disagreement():
    # A 0.2 s gap in the IMU's samples in the middle of a turn: that renewal is the fit's alone; no rejection.
    truth, distance, yaw_rate = arc(kappa=1.0)
    odo, poses = drive(ScriptedFlow(truth), distance, 5.0, yaw_rate=yaw_rate, gyro_gap=(3.0, 3.2))
    assert odo._fusion.gyro.rejected == 0 and odo._fusion.gyro.consistent
    end, t = poses[-1], truth(5.0 - 1 / FPS)
    assert abs(end.yaw_rad - t[2]) < 0.002


def test_a_blank_floor_in_a_turn_is_carried_by_the_gyro_and_not_by_the_held_steering():
    # 1 m of arc at κ = 1 seen, then the steering reverses to κ = −1 on 0.6 m of blank floor.
    def kappa(s):
        return 1.0 if s < 1.0 else -1.0

    truth, distance, yaw_rate = arc(kappa=kappa)
    blank = (round((0.2 + 1.0 / 0.3) * FPS), round((0.2 + 1.6 / 0.3) * FPS))

    def fit(i):
        return (not blank[0] <= i < blank[1], 0.9)

    bias = math.radians(0.3)
    end = blank[1] - 1
    errors = {}
    for imu in (True, False):
        _, poses = drive(ScriptedFlow(truth, fit=fit), distance, (end + 1) / FPS, yaw_rate=yaw_rate, bias=bias,
                         gyro_scale=1.005, imu=imu)  # fmt: skip
        p, t = poses[end], truth(end / FPS)
        errors[imu] = (math.hypot(p.x_m - t[0], p.y_m - t[1]), abs(p.yaw_rad - t[2]))
        assert {q.source for q in poses[blank[0] + 1 : end]} == {"encoder+gyro" if imu else "encoder"}
    assert errors[True][0] < 0.005 and errors[True][1] < math.radians(0.5)  # 1.6 m driven
    assert errors[False][1] > math.radians(10)  # the held steering cannot know it reversed


def test_a_wheel_that_spins_is_a_slip_and_moves_nothing():
    truth, distance, _ = arc()

    def spinning(t):  # 5 cm of extra wheel between 1 and 1.5 s
        return distance(t) + 0.05 * min(max((t - 1.0) / 0.5, 0.0), 1.0)

    odo, poses = drive(ScriptedFlow(truth), spinning, 3.0, imu=False)
    assert odo.slip_events == 1
    assert any(p.slip for p in poses) and not poses[-1].slip
    assert_is_the_flow(poses, distance(3.0))  # the slip is kept out of the scale too


def test_a_camera_height_three_per_cent_off_is_learnt_and_the_path_rescaled():
    # The flow reads 3 % short (the camera sits 3 % higher than calibrated); a 0.3 % wheel error is not a reason
    # to touch a calibrated camera, a 3 % disagreement is.
    truth, distance, yaw_rate = arc(kappa=lambda s: 0.8 * math.sin(1.5 * s))

    def short(t):
        x, y, th = truth(t)
        return (x / 1.03, y / 1.03, th)

    odo, poses = drive(ScriptedFlow(short), distance, 10.0, yaw_rate=yaw_rate)
    assert odo.flow_scale == pytest.approx(1.03, abs=0.003)
    end, t = poses[-1], truth(10.0 - 1 / FPS)
    assert math.hypot(end.x_m - t[0], end.y_m - t[1]) < 0.002 * distance(10.0)
    odo, poses = drive(ScriptedFlow(truth), distance, 10.0, wheel_scale=1.003, imu=False)
    assert odo.flow_scale == pytest.approx(1.003, abs=0.002)
    assert_is_the_flow(poses, distance(10.0))  # a wheel within its tolerance does not move a calibrated camera


def test_a_gyro_that_goes_quiet_is_no_gyro():
    # The IMU is configured but its samples stop (a bus gone, a port down) as the floor turns blank: the dead
    # reckoning must hold the steering and say so, not hold a dead gyro's zero turn.
    def kappa(s):
        return 1.0

    truth, distance, yaw_rate = arc(kappa=kappa)
    blank = round((0.2 + 1.0 / 0.3) * FPS)

    def fit(i):
        return (i < blank, 0.9)

    odo = Odometry(camera(), imu_rotation=np.eye(3))
    odo.estimator = ScriptedFlow(truth, fit=fit)
    poses = []
    te = tg = 0.0
    for i in range(blank + 60):
        t = i / FPS
        enc, gyro = [], []
        while te <= t:
            enc.append((round(te * 1e9), round(distance(te) / ROBOT_WHEEL.metres_per_count) % 128))
            te += 1 / 500
        while tg <= t and i < blank - 30:  # the gyro falls silent 0.25 s before the floor goes blank
            gyro.append(ImuSample(round(tg * 1e9), (0.0, 0.0, yaw_rate(tg)), (0.0, 0.0, 9.81)))
            tg += 1 / 200
        poses.append(odo.step(None, i * DT_NS, enc, gyro))
    assert {p.source for p in poses[blank + 1 :]} == {"encoder"}
    end, t = poses[-1], truth((blank + 59) / FPS)
    assert abs(end.yaw_rad - t[2]) < math.radians(1.0)  # the held κ = 1 turn, not a frozen heading


def pitching_drive(pitch_rad=0.035, lean=1.2, shift_m=0.0):
    """A straight run at 0.5 m/s whose chassis pitches by pitch_rad from 1.1 s to 1.9 s (as it would speeding up),
    while the flow reads its distance short by lean × the pitch, as a pitched camera does (fusion.py, _with_wheel),
    and sees its view shifted by shift_m per radian of the pitch. Returns (flow, distance, pitch_rate)."""
    v = 0.5

    def pitch(t):
        return pitch_rad * min(max((t - 1.05) / 0.05, 0.0), 1.0) * min(max((1.95 - t) / 0.05, 0.0), 1.0)

    def pitch_rate(t):
        return (pitch(t + 1e-4) - pitch(t - 1e-4)) / 2e-4

    ts = np.linspace(0.0, 10.0, 20001)
    s = np.maximum(ts - 0.2, 0.0) * v
    seen = np.concatenate([[0.0], np.cumsum(np.diff(s) * (1.0 - lean * np.array([pitch(t) for t in ts[1:]])))])

    def truth(t):
        return (float(np.interp(t, ts, seen)) - shift_m * pitch(t), 0.0, 0.0)

    return ScriptedFlow(truth), (lambda t: float(np.interp(t, ts, s))), pitch_rate


def test_while_the_chassis_pitches_the_wheel_carries_the_distance():
    cam = camera(math.radians(15))  # the robot's camera, 15° forward: its scale moves 1.2 × the pitch
    runs = {}
    for carry in (True, False):
        flow, distance, pitch_rate = pitching_drive()
        _, poses = drive(flow, distance, 3.0, pitch_rate=pitch_rate, cam=cam,
                         fusion_params=FusionParams(wheel_under_pitch=carry))  # fmt: skip
        t = (len(poses) - 1) / FPS
        runs[carry] = (distance(t) - poses[-1].x_m, poses[-1].cov[0, 0])
    # Measured: 8.3 mm short with the wheel, 14.3 mm with the flow's distance only (the fits alone: 17.9 mm; the
    # wheel's scale check takes some of it back).
    assert runs[True][0] < 0.7 * runs[False][0]
    # …and the chain's covariance says the distance is less sure meanwhile than the fits alone would
    assert runs[True][1] > runs[False][1]


def test_without_a_pitch_the_wheel_moves_the_distance_by_next_to_nothing():
    runs = []
    for carry in (True, False):
        flow, distance, _ = pitching_drive(pitch_rad=0.0)
        runs.append(drive(flow, distance, 3.0, fusion_params=FusionParams(wheel_under_pitch=carry))[1])
    # The fits' own variance against the wheel's counts: a weight of 3 % here (real fits are surer: 0.1 %).
    assert max(abs(a.x_m - b.x_m) for a, b in zip(*runs, strict=True)) < 5e-4


def test_a_chassis_that_pitches_hard_is_no_slip():
    # A hard pitch (3°) shifts the 15° camera's view by 12 mm within 50 ms: against the wheel over the slip window
    # that is more than the tolerance (4 mm + 10 %), unless the IMU says the chassis pitched.
    cam = camera(math.radians(15))
    shift = cam.view_shift_per_pitch((0.0, 0.0, 0.2))
    assert shift == pytest.approx(0.25, abs=0.02)
    events = {}
    for imu in (True, False):
        flow, distance, pitch_rate = pitching_drive(pitch_rad=0.05, shift_m=shift)
        odo, _ = drive(flow, distance, 3.0, pitch_rate=pitch_rate, cam=cam, imu=imu)
        events[imu] = odo.slip_events
    assert events == {True: 0, False: 1}


def test_an_encoder_wheel_off_the_centre_line_is_not_taken_for_the_base_in_a_turn():
    # A rear wheel 7 cm left of the centre line rolls 7 % short on a 1 m radius left turn. While the chassis pitches
    # the wheel weighs in, but only as far as its unknown offset (a prior of ±5 cm until turns of both signs teach
    # it) lets it: the naive blend was 17 mm off here.
    cam = camera(math.radians(15))
    _, _, pitch_rate = pitching_drive(pitch_rad=0.035)
    truth, distance, yaw_rate = arc(v=0.5, kappa=1.0)
    _, poses = drive(ScriptedFlow(truth), lambda t: distance(t) * (1.0 - 1.0 * 0.07), 3.0, pitch_rate=pitch_rate,
                     cam=cam, yaw_rate=yaw_rate)  # fmt: skip
    worst = max(math.hypot(p.x_m - truth(i / FPS)[0], p.y_m - truth(i / FPS)[1]) for i, p in enumerate(poses))
    pitched_m = 0.5 * 0.9  # the pitch's stretch: 0.9 s at 0.5 m/s
    assert worst < 0.4 * 0.07 * pitched_m  # measured: 5.4 mm


def test_a_wheel_that_spins_while_the_robot_stands_and_pitches_moves_nothing_sideways():
    cam = camera(math.radians(15))
    _, _, pitch_rate = pitching_drive(pitch_rad=0.035)
    # (The scripted floor does not move with the pitch as a pitched camera's would: the view's correction, which
    # would take that shift out, is off here, so that only the wheel's doing shows.)
    odo, poses = drive(ScriptedFlow(lambda t: (0.0, 0.0, 0.0)), lambda t: 0.5 * min(max(t - 1.0, 0.0), 1.0), 3.0,
                       pitch_rate=pitch_rate, cam=cam, fusion_params=FusionParams(view_from_tilt=False))  # fmt: skip
    assert odo.slip_events == 1
    assert max(abs(p.y_m) for p in poses) == 0.0
    assert max(abs(p.x_m) for p in poses) < 0.001  # measured: 0.23 mm, before Slip saw the spin


def test_the_blend_keeps_the_fit_s_covariance_a_covariance():
    from robotd.estimator.fusion import Fusion, WheelSinceKeyframe

    fu = Fusion(FusionParams())
    fu.pitch_scale = 1.2
    # A weak fit: 1 mm along, its heading 0.9 correlated with it (the case that went negative before)
    sx, syaw = 1e-3, 2e-3
    cov = np.array([[sx * sx, 0.0, 0.9 * sx * syaw], [0.0, 1e-8, 0.0], [0.9 * sx * syaw, 0.0, syaw * syaw]])
    for pitch in (0.0, 0.01, 0.05):
        for lam in (1.0, 1.03):
            moved, out = fu._with_wheel((0.018, 0.0005, 0.01), cov, lam, WheelSinceKeyframe(0.0195, 0.0, 0.05), pitch)
            assert np.linalg.eigvalsh(out).min() > -1e-18
            assert np.allclose(out, out.T)
            assert 0.018 <= moved[0] <= 0.0195  # between the flow's distance (λ applied) and the wheel's
    assert np.allclose(cov[0], [sx * sx, 0.0, 0.9 * sx * syaw])  # the fit's own array is left alone


def test_an_encoder_wheel_off_the_centre_line_is_no_slip_on_a_tight_turn():
    # On a 0.4 m circle a wheel 7 cm inside rolls 17.5 % short of the base: more than Slip's 4 mm + 10 % over its
    # window at 0.5 m/s, unless the wheel's offset (and how little the circle can teach of it) is allowed for.
    truth, distance, _ = arc(v=0.5, kappa=2.5)
    odo, _ = drive(ScriptedFlow(truth), lambda t: distance(t) * (1.0 - 2.5 * 0.07), 3.0, imu=False)
    assert odo.slip_events == 0


def test_a_wheel_that_spins_on_a_tight_turn_is_still_a_slip():
    # The offset's allowance is held to what a rear wheel can be off: 8 cm of spin in half a second (32 %) on the
    # 0.4 m circle is caught (with the offset's 2σ prior alone it took 12 cm; before the allowance, 5 cm).
    truth, distance, _ = arc(v=0.5, kappa=2.5)

    def spinning(t):
        return distance(t) + 0.08 * min(max((t - 1.0) / 0.5, 0.0), 1.0)

    odo, _ = drive(ScriptedFlow(truth), spinning, 3.0, imu=False)
    assert odo.slip_events == 1


def test_through_a_blank_turn_the_wheel_s_offset_is_taken_off_its_distance():
    # An S-curve teaches the scale's fit where the encoder's wheel rolls (7 cm left); then 0.6 m of blank floor in
    # a right turn, carried by the gyro and the wheel, whose distance on that turn is the base's less y·Δθ.
    truth, distance, yaw_rate = arc(kappa=lambda s: 1.5 * math.sin(2 * s) if s < 2.5 else -1.5)
    blank = (round((0.2 + 2.5 / 0.3) * FPS), round((0.2 + 3.1 / 0.3) * FPS))
    end = blank[1] - 1
    odo, poses = drive(ScriptedFlow(truth, fit=lambda i: (not blank[0] <= i < blank[1], 0.9)),
                       lambda t: distance(t) - 0.07 * truth(t)[2], (end + 1) / FPS, yaw_rate=yaw_rate,
                       bias=math.radians(0.3), gyro_scale=1.005)  # fmt: skip
    assert odo._scale.wheel_offset_m == pytest.approx(0.07, abs=0.005)
    p, t = poses[end], truth(end / FPS)
    assert math.hypot(p.x_m - t[0], p.y_m - t[1]) < 0.01  # measured: 2.0 mm; 60 mm with the wheel taken as centred


def test_the_pose_takes_out_the_view_a_pitch_shifts():
    # A 2° pitch held for 0.8 s shifts the 15° camera's view by 8.6 mm: the chain's pose is that far behind until the
    # pitch comes back. With an IMU the published pose takes the shift out, by the pitch as the IMU sees it (a
    # band-pass: most of a held pitch at first, less as it is held, and the other way for a while after it).
    # The shipped settings (the wheel carries the distance while the chassis pitches, too).
    cam = camera(math.radians(15))
    shift = cam.view_shift_per_pitch((0.0, 0.0, 0.2))
    behind = {}
    for correct in (True, False):
        flow, distance, pitch_rate = pitching_drive(lean=0.0, shift_m=shift)
        _, poses = drive(flow, distance, 3.0, pitch_rate=pitch_rate, cam=cam,
                         fusion_params=FusionParams(view_from_tilt=correct))  # fmt: skip
        behind[correct] = np.array([distance(i / FPS) - p.x_m for i, p in enumerate(poses)])
    held, after = slice(round(1.15 * FPS), round(1.9 * FPS)), slice(round(1.95 * FPS), None)
    fixed, chain = behind[True], behind[False]
    assert chain[held].min() > 0.006  # measured: 7.6 mm on average
    assert np.abs(fixed[held]).mean() < 0.5 * chain[held].mean()  # measured: 3.0 mm
    # The worst along the whole drive is less (5.1 and 6.7 mm the other way after it, against 8.6)…
    assert np.abs(fixed).max() < 0.85 * np.abs(chain).max()
    # …but the band-pass's other way is the price: 6.7 mm after the pitch, 2.8 mm a second later (1.4 and 1.1 mm
    # without the correction). With the flow's scale leaning as well (1.2 × the pitch), the worst is 16.7 mm
    # against 17.6, and 13.5 mm at the end against 11.8.
    assert np.abs(fixed[after]).max() < 0.85 * chain[held].max()
    assert abs(fixed[-1]) < 3.5e-3
    # Without an IMU nothing changes.
    flow, distance, _ = pitching_drive(lean=0.0, shift_m=shift)
    _, plain = drive(flow, distance, 3.0, cam=cam, imu=False)
    flow, distance, _ = pitching_drive(lean=0.0, shift_m=shift)
    _, off = drive(flow, distance, 3.0, cam=cam, imu=False, fusion_params=FusionParams(view_from_tilt=False))
    assert [p.x_m for p in plain] == [p.x_m for p in off]


def test_a_chassis_that_pitches_about_the_floor_is_told_so():
    # A chassis that pitches about its tyres' contact carries the camera with the pitch, and the view hardly
    # shifts (0.047 m/rad for this camera, against 0.25 about a point at the camera's height). The pitch's gain
    # is the geometry's, not learnt (its only witness, the wheel, biased it), so the pivot is configured: with it
    # the correction takes off what the view did shift; with the default it would take off 8.6 mm it did not.
    cam = camera(math.radians(15))
    floor_shift = cam.view_shift_per_pitch((0.0, 0.0, 0.0))
    assert floor_shift == pytest.approx(0.047, abs=1e-3)
    held = slice(round(1.2 * FPS), round(1.9 * FPS))
    worst = {}
    for pivot in (0.0, None):
        flow, distance, pitch_rate = pitching_drive(lean=0.0, shift_m=floor_shift)
        _, poses = drive(flow, distance, 3.0, pitch_rate=pitch_rate, cam=cam,
                         fusion_params=FusionParams(tilt_pivot_height_m=pivot))  # fmt: skip
        worst[pivot] = max(abs(distance(i / FPS) - p.x_m) for i, p in list(enumerate(poses))[held])
    assert worst[None] > 0.005 and worst[0.0] < 0.3 * worst[None]  # measured: 1.4 mm against 7 mm


def test_a_dropout_through_a_pitch_leaves_no_view_shift_behind():
    # The floor lost from 0.95 s to 1.25 s, across the pitch's onset: the dead reckoning carries the shift of the
    # last frame seen (none), the returning floor's keyframe is taken at the pitch of then, and the chain keeps
    # the difference for good (7.5 mm; the correction once left 7.7): taken out at the floor's return.
    cam = camera(math.radians(15))
    shift = cam.view_shift_per_pitch((0.0, 0.0, 0.2))
    end = {}
    for correct in (True, False):
        flow, distance, pitch_rate = pitching_drive(lean=0.0, shift_m=shift)
        flow.fit = lambda i: (not 0.95 * FPS <= i < 1.25 * FPS, 0.9)
        _, poses = drive(flow, distance, 6.0, pitch_rate=pitch_rate, cam=cam,
                         fusion_params=FusionParams(view_from_tilt=correct, wheel_under_pitch=False))  # fmt: skip
        assert poses[round(1.1 * FPS)].source != "fused"  # the floor was lost
        end[correct] = distance((len(poses) - 1) / FPS) - poses[-1].x_m
    assert abs(end[False]) > 0.006
    assert abs(end[True]) < 0.25 * abs(end[False])  # measured: 1.1 of 7.5 mm


def test_the_pose_takes_out_the_view_a_roll_shifts():
    # A roll to the right (1.5° for 0.8 s, as in a turn's lean) turns the view left by the camera's height × the
    # roll: 5 mm, which the chain reads as the robot 5 mm left. The published pose takes it out.
    cam = camera(math.radians(15))
    h = cam.view_shift_per_tilt((0.0, 0.0, 0.2))[1, 0]
    assert h == pytest.approx(0.2, abs=1e-3)
    roll_rad, v = math.radians(1.5), 0.5

    def roll(t):
        return roll_rad * min(max((t - 1.05) / 0.05, 0.0), 1.0) * min(max((1.95 - t) / 0.05, 0.0), 1.0)

    def roll_rate(t):
        return (roll(t + 1e-4) - roll(t - 1e-4)) / 2e-4

    def distance(t):
        return max(t - 0.2, 0.0) * v

    left = {}
    for correct in (True, False):
        flow = ScriptedFlow(lambda t: (distance(t), h * roll(t), 0.0))
        _, poses = drive(flow, distance, 3.0, roll_rate=roll_rate, cam=cam,
                         fusion_params=FusionParams(view_from_tilt=correct))  # fmt: skip
        left[correct] = np.array([p.y_m for p in poses])
    first = slice(round(1.15 * FPS), round(1.45 * FPS))
    assert left[False][first].min() > 0.004
    # Measured: 0.5 mm at first, 2.2 mm after 0.3 s (the band-pass fades a held roll as it does a pitch).
    assert np.abs(left[True][first]).max() < 0.5 * left[False][first].min()
    # A chassis said to roll about a point on the floor (which carries the camera sideways with the roll: no view
    # shift) whose view does shift: the flow's sideways steps teach the gain anyway, from the roll's first step.
    flow = ScriptedFlow(lambda t: (distance(t), h * roll(t), 0.0))
    odo, poses = drive(flow, distance, 3.0, roll_rate=roll_rate, cam=cam,
                       fusion_params=FusionParams(tilt_pivot_height_m=0.0))  # fmt: skip
    assert odo._roll_view.prior == pytest.approx(0.0, abs=1e-6) and odo._view_roll_y == pytest.approx(h, abs=0.01)
    assert np.abs(np.array([p.y_m for p in poses])[first]).max() < 0.5 * left[False][first].min()
    # The other way round: the geometry's prior (the camera's height) on a chassis whose view the roll does not
    # shift (it rolls about the floor): the fixed gain would put the pose 5 mm right; the learnt one, next to none.
    flow = ScriptedFlow(lambda t: (distance(t), 0.0, 0.0))
    odo, poses = drive(flow, distance, 3.0, roll_rate=roll_rate, cam=cam)
    assert odo._view_roll_y < 0.02
    assert max(abs(p.y_m) for p in poses[round(1.15 * FPS) :]) < 0.5e-3
    # …and one that is right about it (no shift in the flow): nothing is taken out, the prior stands.
    flow = ScriptedFlow(lambda t: (distance(t), 0.0, 0.0))
    odo, poses = drive(flow, distance, 3.0, roll_rate=roll_rate, cam=cam,
                       fusion_params=FusionParams(tilt_pivot_height_m=0.0))  # fmt: skip
    assert max(abs(p.y_m) for p in poses) < 1e-4


def test_biased_roll_and_pitch_gyros_shift_no_view():
    # A chassis that does not tilt, an IMU whose roll and pitch axes read 0.5 °/s and -0.3 °/s of bias. Learnt by the
    # rates' slow mean alone (2.5 s), the band-passed tilt drifted by up to a bias × 1 s meanwhile, and the pose's
    # view correction moved it by 0.9 mm. Standing at the start, the biases are the rates themselves.
    truth, distance, _ = arc(v=0.5, start_s=0.4)
    bias_r, bias_p = math.radians(0.5), math.radians(-0.3)
    runs = {}
    for corrected in (True, False):
        params = FusionParams(view_from_tilt=corrected)
        odo, runs[corrected] = drive(ScriptedFlow(truth), distance, 3.0, roll_rate=lambda t: bias_r,
                                     pitch_rate=lambda t: bias_p, fusion_params=params)  # fmt: skip
        tilt, _ = odo._tilt_at(runs[corrected][-1].t_ns)
        assert max(abs(a) for a in tilt) < 2e-4  # rad
    shift = max(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) for a, b in zip(runs[True], runs[False], strict=True))
    assert shift < 5e-5  # m


def test_an_uncalibrated_gyro_s_bias_is_learnt_standing_where_the_flow_sees_no_turn():
    # An MEMS gyro's zero-rate output is specified to ±20 °/s before calibration (MPU-6050); the filter's prior is
    # 0.57 °/s. Standing for a second at the start, a 3 °/s bias is 5.2σ of it over a 0.25 s segment: it was taken
    # for a knock and never learnt, and the drive's heading ran off. A reading steady over the segment, with the
    # flow seeing the floor and no turn, is the bias whatever its size.
    truth, distance, yaw_rate = arc(kappa=lambda s: 1.5 * math.sin(2 * s), start_s=1.0)
    bias = math.radians(3.0)
    odo, _ = drive(ScriptedFlow(truth), distance, 1.0, yaw_rate=yaw_rate, bias=bias)
    assert odo._fusion.gyro.bias == pytest.approx(bias, rel=1e-3)
    # Without the floor seen over the standstill, only the prior's 5σ decides: 3 °/s is held off.
    blind = ScriptedFlow(truth, fit=lambda i: (i > FPS, 0.9))
    odo, _ = drive(blind, distance, 1.0, yaw_rate=yaw_rate, bias=bias)
    assert abs(odo._fusion.gyro.bias) < math.radians(0.1)


def test_a_knock_while_standing_is_not_a_bias():
    from robotd.estimator.fusion import _Standstill

    noise = FusionParams().gyro_noise_rps_rthz
    steady, knocked = _Standstill(), _Standstill()
    for i in range(30):
        rate = math.radians(3.0)
        steady.add(rate / FPS, 1 / FPS, 0.0)
        knocked.add((rate + (0.2 if i == 5 else 0.0)) / FPS, 1 / FPS, 0.0)  # one frame's jolt of 0.2 rad/s
    assert steady.steady(noise) and steady.flow_still()
    assert not knocked.steady(noise)
    turned = _Standstill()
    for _ in range(30):
        turned.add(math.radians(3.0) / FPS, 1 / FPS, math.radians(3.0) / FPS)  # the flow saw the chassis turn
    assert not turned.flow_still()


def test_the_gyro_s_first_frame_spans_the_frame_s_interval():
    # The IMU's first sample 5 ms after the first frame: the next frame's turn was integrated from that sample, not
    # from the frame before, and read 40 % short; the first standstill segment's bias 1.6 % low (0.05 °/s of
    # 3 °/s, 3 mrad over a 4 s drive). Held back to the frame before, as the latest is held on to the frame.
    truth, distance, yaw_rate = arc(start_s=1.0)
    bias = math.radians(0.3)
    odo, _ = drive(ScriptedFlow(truth), distance, 0.3, yaw_rate=yaw_rate, bias=bias, gyro_gap=(0.0, 0.004))
    assert odo._fusion.gyro.bias == pytest.approx(bias, rel=2e-3)  # (the prior's pull on one segment: 0.09 %)


def test_a_creep_the_wheel_does_not_count_is_no_bias_once_a_standstill_has_told_it():
    # 3 mm/s on a 1 m radius: the wheel reads a standstill (a count in half a second), the chassis turns 3 mrad/s,
    # under the flow's 1 mrad a segment. Past the 5σ of a bias learnt standing, such a segment was taken as a bias
    # 3 mrad/s off; only the first standstill may tell a bias beyond the gate. (What the gate lets through as the
    # bias's variance grows, 2e-4 rad/s per √s, is under a tenth of a °/s.)
    bias = math.radians(0.3)
    truth, distance, yaw_rate = arc(v=0.003, kappa=1.0, start_s=4.0)
    learnt = []

    def each(i, pose, odo):
        if i >= 5 * FPS:
            learnt.append(odo._fusion.gyro.bias)

    drive(ScriptedFlow(truth), distance, 10.0, yaw_rate=yaw_rate, bias=bias, each=each)
    assert max(abs(b - bias) for b in learnt) < 1e-3  # rad/s


def test_the_gyro_s_turn_spans_the_frame_after_a_gap_and_not_before_the_first_frame():
    # After a gap the first frame's turn started at the resumed sample, not at the frame before (2.8 % of a standstill
    # segment's bias short); and the first frame got every sample queued before it (the daemon's IMU starts before
    # the camera), a turn over dt = 0 that read 30 ms of samples as 11 % more bias.
    truth, distance, yaw_rate = arc(start_s=2.0)
    bias = math.radians(0.3)
    odo, _ = drive(ScriptedFlow(truth), distance, 1.5, yaw_rate=yaw_rate, bias=bias, gyro_gap=(0.1, 0.255))
    assert odo._fusion.gyro.bias == pytest.approx(bias, rel=2e-3)
    odo = Odometry(camera(), imu_rotation=np.eye(3))
    odo.estimator = ScriptedFlow(lambda t: (0.0, 0.0, 0.0))
    t0 = 10**9
    queued = [ImuSample(t0 - k * 5_000_000, (0.0, 0.0, bias), (0.0, 0.0, 9.81)) for k in range(6, -1, -1)]
    first = odo.step(None, t0, [(t0 - 1000, 0)], queued)
    assert first.yaw_rad == 0.0
    for i in range(1, 200):
        t = t0 + i * DT_NS
        since = t0 + 5_000_000 * ((i - 1) * DT_NS // 5_000_000 + 1)
        samples = [ImuSample(k, (0.0, 0.0, bias), (0.0, 0.0, 9.81)) for k in range(since, t + 1, 5_000_000)]
        odo.step(None, t, [(t, 0)], samples)
    assert odo._fusion.gyro.bias == pytest.approx(bias, rel=2e-3)


def test_a_standstill_the_flow_did_not_see_leaves_the_bias_to_one_it_does_see():
    # Before the flow's first fit (or with the robot lifted) a segment under the gate but 1 °/s off the true bias
    # (hands on the chassis) had marked the bias told, and the segments the flow then saw, 1 °/s off that, were
    # shut out by the gate: the bias stayed 1 °/s wrong.
    from robotd.estimator.fusion import GyroCalibration

    p = FusionParams()
    bias = math.radians(1.0)
    gyro = GyroCalibration(p)
    for flow in [None] * 31 + [0.0] * 31 * 8:  # a segment unseen, turning 1 °/s more; then two seconds seen
        gyro.frame((bias + (math.radians(1.0) if flow is None else 0.0)) / FPS, 1 / FPS, True, flow_turn=flow)
    assert gyro.bias == pytest.approx(bias, rel=0.02)


def test_samples_delivered_late_are_not_counted_twice():
    # The IMU's samples stamped over 150 ms arrive together later (a bus held up), the stamps without a gap: the
    # frames meanwhile have no gyro, and the frame they arrive with had been given the whole stretch since the last
    # sample before, of which the frame before the hold-up had counted its share already.
    odo = Odometry(camera(), imu_rotation=np.eye(3))
    odo.estimator = ScriptedFlow(lambda t: (0.0, 0.0, 0.0))
    turns = []
    gyro = odo._fusion.gyro
    frame = gyro.frame
    gyro.frame = lambda turn, dt, *a, **k: (turns.append((turn, dt)), frame(turn, dt, *a, **k))[1]
    rate, held = 0.05, range(205_000_000, 360_000_001, 5_000_000)
    for i in range(1, 60):
        lo, hi = (i - 1) * DT_NS, i * DT_NS
        stamps = [t for t in range(0, 600_000_000, 5_000_000) if lo < t <= hi and t not in held]
        if lo < 360_000_000 <= hi:
            stamps = sorted(stamps + list(held))
        odo.step(None, hi, [(hi, 0)], [ImuSample(t, (0.0, 0.0, rate), (0.0, 0.0, 9.81)) for t in stamps])
    assert all(turn == pytest.approx(rate * dt, rel=1e-6, abs=1e-12) for turn, dt in turns)
