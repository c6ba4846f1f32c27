"""Fusion: slip is detected and rejected, a flow dropout falls back to the wheel and returns without a jump,
and a fused replay of a drive with both meets its bound where flow alone does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.estimator.fusion import Ekf, K, S, SteeringMemory, V
from robotd.offline.replay import replay
from robotd.sim.floor import Band
from robotd.sim.simulate import SimSpec, Slip, simulate
from robotd.tum import read_tum


@pytest.fixture(scope="module")
def hard_drive(tmp_path_factory):
    """3 m straight over grass with a 0.6 m featureless stretch and a 12 cm wheel slip, every effect on."""
    out = tmp_path_factory.mktemp("fusion") / "rec"
    spec = SimSpec("straight-3m", textures=("grass",), seed=31, featureless=(Band(1.0, 1.6),),
                   slips=(Slip(2.0, 2.4, 0.12),)).with_all_effects()  # fmt: skip
    simulate(out, spec)
    return out


@pytest.fixture(scope="module")
def replays(hard_drive, tmp_path_factory):
    d = tmp_path_factory.mktemp("est")
    fused = replay(hard_drive, d / "fused.tum")
    flow = replay(hard_drive, d / "flow.tum", fusion=False)
    return fused, flow, read_tum(d / "fused.tum"), read_tum(hard_drive / "truth.tum")


def test_fused_replay_holds_where_flow_alone_cannot(replays):
    fused, flow, _, _ = replays
    assert fused["fusion"] and not flow["fusion"]
    # Issue 4's target is 0.5 % of the path on such a drive (this one ends 0.08 % off); the benchmark in the
    # docs/benchmarks.md has the spread over more drives.
    assert fused["end_err_pct"] < 0.5
    assert flow["end_err_pct"] > 2 * fused["end_err_pct"]


def test_slip_is_detected_and_kept_out_of_the_estimate(replays):
    fused, _, est, truth = replays
    assert fused["slip_events"] >= 1
    # The wheel claims 12 cm more than the floor moved; the fused path may not take more than a fraction.
    along = est.xy[-1, 0] - truth.xy[-1, 0]
    assert abs(along) < 0.02


def test_dropout_falls_back_to_the_wheel_and_returns_without_a_jump(replays):
    fused, _, est, truth = replays
    assert fused["frames_without_flow"] > 60  # the featureless stretch really starved the flow
    err = np.linalg.norm(est.xy - truth.xy, axis=1)
    inside = (truth.xy[:, 0] > 1.1) & (truth.xy[:, 0] < 1.5)
    assert err[inside].max() < 0.01  # carried on by the wheel and the last yaw rate
    steps = np.linalg.norm(np.diff(est.xy, axis=0), axis=1)
    dt = np.diff(est.t_ns) / 1e9
    assert np.all(steps <= 0.6 * dt + 0.002)  # no jump at the return to flow (0.3 m/s drive)


def test_ekf_rejects_a_wheel_that_spins():
    ekf = Ekf()
    dt, v = 1 / 120, 0.3
    ekf.x[3] = v
    for k in range(1, 400):
        ekf.predict(dt)
        # Flow says: 0.3 m/s straight ahead (against a keyframe cloned every frame).
        ekf.update_flow((v * dt, 0.0, 0.0), np.diag([1e-10, 1e-10, 1e-8]))
        ekf.clone()
        # The wheel spins 50 % faster between frames 150 and 250, then rolls true again (with the offset).
        wheel = v * dt * (k + 0.5 * min(max(k - 150, 0), 100))
        ekf.update_encoder(wheel, 0.0, k * dt, floor_path_m=v * dt * k)
    assert ekf.slip_events == 1
    assert not ekf.slip  # it rolls true again and is believed again
    assert ekf.x[0] == pytest.approx(v * dt * 399, rel=0.002)  # the extra 12.5 cm of wheel did not get in
    assert math.isfinite(ekf.P.trace())


def test_the_return_to_flow_corrects_the_heading_by_little(replays):
    _, _, est, _ = replays
    # The heading carried through the dropout is not rewritten by the first fits of the returning floor
    # (a yaw-rate model once stepped it by 4°, a random-walk steering by 0.2° of noise on a straight).
    assert np.abs(np.diff(np.unwrap(est.yaw))).max() < math.radians(0.2)


def test_a_robot_standing_still_on_a_blank_floor_keeps_its_heading():
    # An automobile-type chassis turns at v·κ: with the wheel at rest the heading cannot change, whatever the
    # steering was when the flow went away.
    ekf = Ekf()
    dt, v, kappa = 1 / 120, 0.2, 2.0
    ekf.x[3] = v
    for _ in range(240):  # on a 0.5 m radius turn, seen by the flow
        ekf.flow_seen()
        ekf.predict(dt)
        ekf.update_flow((v * dt, 0.0, v * kappa * dt), np.diag([1e-10, 1e-10, 1e-8]))
        ekf.clone()
    assert ekf.yaw_rate == pytest.approx(v * kappa, rel=0.05)
    ekf.x[3] = 0.0  # stopped: the wheel says so below
    yaw = ekf.pose[2]
    for k in range(240):  # two seconds standing on a featureless floor
        ekf.flow_lost()
        ekf.predict(dt)
        ekf.update_encoder(1.0, 0.0, 2.0 + k * dt)
    assert ekf.pose[2] == pytest.approx(yaw, abs=1e-6)
    assert ekf.yaw_rate == pytest.approx(0.0, abs=1e-6)


@pytest.fixture(scope="module")
def low_claimed_height(tmp_path_factory):
    """3 m straight with the camera at 0.21 m while the recording claims 0.20 m: the flow is 5 % short."""
    import yaml

    out = tmp_path_factory.mktemp("scale") / "rec"
    simulate(out, SimSpec("straight-3m", textures=("gravel",), seed=41, speed_scale=2.0,
                          camera_height_m=0.21).with_all_effects())  # fmt: skip
    meta = yaml.safe_load((out / "recording.yaml").read_text())
    meta["camera"]["mount"]["height_m"] = 0.20
    (out / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return out


def test_online_scale_finds_the_flow_scale_and_corrects_it(low_claimed_height, tmp_path):
    off = replay(low_claimed_height, tmp_path / "off.tum")
    on = replay(low_claimed_height, tmp_path / "on.tum", online_scale=True)
    assert off["flow_scale"] == pytest.approx(0.21 / 0.20, rel=0.005)  # estimated either way, reported
    assert on["flow_scale"] == pytest.approx(0.21 / 0.20, rel=0.005)
    assert on["end_err_pct"] < 0.5 * off["end_err_pct"]


def test_a_wheel_that_rolled_further_never_slows_the_estimate():
    # The reading is 20 ms old. Measured as s - v·age, a reading further along than predicted could be
    # explained by a *slower* robot whenever v was less certain than s — as right after the flow, which
    # pins the pose, is gated for a few weak fits: on a slip that drove v to -0.2 m/s at 0.3 m/s.
    ekf = Ekf()
    dt, v, age = 1 / 120, 0.3, 0.02
    ekf.x[V] = v
    for k in range(1, 120):  # a second seen by the flow, the wheel rolling true
        ekf.flow_seen()
        ekf.predict(dt)
        ekf.update_flow((v * dt, 0.0, 0.0), np.diag([1e-10, 1e-10, 1e-8]))
        ekf.clone()
        ekf.update_encoder(v * (k * dt - age), age, k * dt, wheel_speed=v, speed_sigma=0.03)
    for j in range(1, 4):  # no flow for three frames; the wheel creeps ahead by 2 mm a frame
        ekf.predict(dt)
        before = ekf.x.copy()
        k = 119 + j
        ekf.update_encoder(v * (k * dt - age) + 0.002 * j, age, k * dt, wheel_speed=v, speed_sigma=0.03)
        assert ekf.x[S] > before[S]
        assert ekf.x[V] > before[V]  # the old measurement took 0.1 m/s off at each


def test_the_held_steering_is_the_recent_strong_fits_line_and_says_whether_it_was_changing():
    rng = np.random.default_rng(3)
    arc = SteeringMemory()
    for i in range(200):  # 0.5 m of an arc of κ = 0.8 /m, heading noise 0.3 mrad
        s = i * 0.0025
        arc.add(s, 0.8 * s + rng.normal(0, 3e-4), 0.9)
    arc.add(0.5025, 0.8 * 0.5025 + 0.01, 0.3)  # a weak last fit at the edge of the blank floor: not used
    k, var, rate = arc.held()
    assert k == pytest.approx(0.8, abs=0.01)
    assert 0 < var < 0.01**2
    assert rate == 0.0  # steady: hold it tightly
    bend = SteeringMemory()
    for i in range(200):  # κ growing at 4 /m²
        s = i * 0.0025
        bend.add(s, 2.0 * s * s + rng.normal(0, 3e-4), 0.9)
    assert bend.held()[2] == pytest.approx(4.0, rel=0.1)  # changing: the held steering may wander
    assert SteeringMemory().held() is None


def test_a_dropout_holds_the_memory_unless_a_turn_has_just_begun():
    straight = SteeringMemory()
    for i in range(120):  # 0.3 m straight ahead
        straight.add(i * 0.0025, 0.0, 0.9)
    ekf = Ekf()
    ekf.x[V], ekf.x[K], ekf.P[K, K] = 0.25, 0.03, 0.05**2  # the last weak fits jolted κ, within its σ
    ekf.flow_lost(straight.held())
    assert ekf.x[K] == pytest.approx(0.0, abs=1e-6)  # the steady line wins
    ekf = Ekf()
    ekf.x[V], ekf.x[K], ekf.P[K, K] = 0.25, 2.4, 0.08**2  # the fits say a turn began 2 cm ago
    ekf.flow_lost(straight.held())
    assert ekf.x[K] == pytest.approx(2.4)  # the line over the window lags it: the filter's κ is kept


@pytest.fixture(scope="module")
def s_bend_drive(tmp_path_factory):
    """The steering reverses on a 0.6 m featureless stretch: where the dropout left the robot is not knowable."""
    from robotd.bench.fusion import drive_spec

    out = tmp_path_factory.mktemp("s-bend") / "rec"
    simulate(out, drive_spec("s-curve", "gravel", 44, hard=True))  # bench --fusion's hard drive, a tuning floor
    return out


def test_the_returning_floor_does_not_talk_the_heading_variance_down(s_bend_drive):
    from robotd import recording
    from robotd.bench.fusion import NEES_BAND, pose_nees
    from robotd.offline.evaluate import relative_to_start, truth_at
    from robotd.offline.replay import run_odometry

    rec = recording.load(s_bend_drive)
    _, _, steps = run_odometry(rec)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    yaw_sd, blank, inside = [], [], []
    for i, p, _ in steps:
        yaw_sd.append(math.sqrt(p.cov[2, 2]))
        blank.append(p.source == "encoder")
        if i > 10:  # the start is exact: its covariance is singular
            inside.append(NEES_BAND[0] <= pose_nees(p, ref, i) <= NEES_BAND[1])
    blank_runs = np.flatnonzero(np.diff(np.r_[0, np.array(blank, int), 0]))
    runs = zip(blank_runs[::2], blank_runs[1::2], strict=True)
    start, end = max(runs, key=lambda r: r[1] - r[0])  # the featureless stretch
    assert end - start > 60
    # Relative measurements (flow against its keyframes, the wheel's distance) cannot say where the dropout
    # left the robot; an EKF linearised about so uncertain a heading believed they could (43° cut to 9°).
    assert min(yaw_sd[end:]) >= 0.95 * yaw_sd[end - 1]
    assert yaw_sd[end - 1] > math.radians(5)
    assert np.mean(inside) >= 0.9  # issue 4's consistency target, on this drive
