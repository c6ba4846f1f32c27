"""Fusion: slip is detected and rejected, a flow dropout falls back to the wheel and returns without a jump,
and a fused replay of a drive with both meets its bound where flow alone does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.estimator.fusion import SteeringMemory
from robotd.estimator.params import KeyframeParams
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


def test_the_return_to_flow_corrects_the_heading_by_little(replays):
    _, _, est, _ = replays
    # The heading carried through the dropout is not rewritten by the first fits of the returning floor
    # (a yaw-rate model once stepped it by 4°, a random-walk steering by 0.2° of noise on a straight).
    assert np.abs(np.diff(np.unwrap(est.yaw))).max() < math.radians(0.2)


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
    off = replay(low_claimed_height, tmp_path / "off.tum", online_scale=False)
    on = replay(low_claimed_height, tmp_path / "on.tum")  # on by default
    assert off["flow_scale"] == pytest.approx(0.21 / 0.20, rel=0.005)  # estimated either way, reported
    assert on["flow_scale"] == pytest.approx(0.21 / 0.20, rel=0.005)
    assert on["end_err_pct"] < 0.5 * off["end_err_pct"]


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


@pytest.fixture(scope="module")
def s_bend_drive(tmp_path_factory):
    """The steering reverses on a 0.6 m featureless stretch, every effect on, a 200 Hz gyro with its bias."""
    from dataclasses import replace

    from robotd.bench.fusion import drive_spec

    out = tmp_path_factory.mktemp("s-bend") / "rec"
    spec = drive_spec("s-curve", "gravel", 44, hard=True).with_rough_effects()  # a tuning floor
    simulate(out, replace(spec, fps=58.9))
    return out


def _worst_and_yaw_sd(rec, use_imu):
    from robotd.offline.evaluate import relative_to_start, truth_at
    from robotd.offline.replay import run_odometry

    _, _, steps = run_odometry(rec, use_imu=use_imu)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    err, yaw_sd, blank = [], [], []
    for i, p, _ in steps:
        err.append(math.hypot(p.x_m - ref.xy[i, 0], p.y_m - ref.xy[i, 1]))
        yaw_sd.append(math.sqrt(p.cov[2, 2]))
        blank.append(p.source.startswith("encoder"))
    path = float(np.sum(np.hypot(*np.diff(ref.xy, axis=0).T)))
    return 100 * max(err) / path, np.array(yaw_sd), np.array(blank)


def test_the_blank_s_bend_is_held_with_the_gyro_and_not_without(s_bend_drive):
    from robotd import recording

    rec = recording.load(s_bend_drive)
    with_gyro, sd_gyro, blank = _worst_and_yaw_sd(rec, True)
    without, sd_none, _ = _worst_and_yaw_sd(rec, False)
    assert blank.sum() > 60  # the featureless stretch really starved the flow
    assert with_gyro <= 0.5  # issue 12's target for this drive
    assert without > 2 * with_gyro  # the held steering cannot know that it reversed
    # And each says how sure it is: the gyro's heading through the stretch within a degree, the held steering's
    # not (relative measurements after it cannot talk that variance down).
    end = int(np.flatnonzero(blank)[-1])
    assert sd_gyro[end] < math.radians(1.0)
    assert sd_none[end] > math.radians(5.0)
    assert sd_none[end:].min() >= 0.95 * sd_none[end]


@pytest.fixture(scope="module")
def fast_rough_drive(tmp_path_factory):
    """The S-curve at 1 m/s, 3 ms exposure, 58.9 fps, chassis bounce and a gyro: where the old EKF lost to the
    flow by ten times (1.94 % against 0.36 % at the end on the tuning drive fast_59)."""
    from dataclasses import replace

    out = tmp_path_factory.mktemp("fast") / "rec"
    spec = SimSpec("s-curve", textures=("chelsea",), seed=1251, speed_scale=4, fps=58.9).with_rough_effects()
    simulate(out, replace(spec, effects=replace(spec.effects, exposure_s=0.003)))
    return out


def _worst_pct(rec, fusion, params=None, fusion_params=None):
    from robotd.offline.evaluate import relative_to_start, truth_at
    from robotd.offline.replay import run_odometry

    _, _, steps = run_odometry(rec, fusion=fusion, params=params, fusion_params=fusion_params)
    ref = relative_to_start(truth_at(rec.truth, rec.t_ns))
    worst = max(math.hypot(p.x_m - ref.xy[i, 0], p.y_m - ref.xy[i, 1]) for i, p, _ in steps)
    return 100 * worst / float(np.sum(np.hypot(*np.diff(ref.xy, axis=0).T)))


# The worst error here is along the track: the chassis pitches as it speeds up and brakes, and the flow's scale
# follows the pitch. Since the wheel carries the distance while the IMU sees the pitch (fusion.py, _with_wheel), the
# fused estimate is ahead of the flow alone (measured: 0.481 % against 0.561 %; before, 0.596 %, behind).
def test_fused_is_never_worse_than_the_flow_on_a_fast_bouncing_drive(fast_rough_drive):
    from robotd import recording

    rec = recording.load(fast_rough_drive)
    fused, flow = _worst_pct(rec, True), _worst_pct(rec, False)
    assert fused <= flow + 0.02  # issue 12: one by one, judged by the worst error along the drive


def test_taking_the_lean_out_of_the_flow_makes_the_fused_estimate_better_on_a_fast_bouncing_drive(fast_rough_drive):
    from robotd import recording

    rec = recording.load(fast_rough_drive)
    off = KeyframeParams(curl_gain_sigma=0.0)
    fused_before, flow_before = _worst_pct(rec, True, off), _worst_pct(rec, False, off)
    fused, flow = _worst_pct(rec, True), _worst_pct(rec, False)
    # Measured: fused 0.897 % → 0.481 %, the flow alone 1.171 % → 0.561 %.
    assert fused < 0.75 * fused_before and flow < 0.75 * flow_before


def test_the_wheel_carries_the_distance_while_the_chassis_pitches_on_a_fast_bouncing_drive(fast_rough_drive):
    from robotd import recording
    from robotd.estimator.params import FusionParams

    rec = recording.load(fast_rough_drive)
    fused = _worst_pct(rec, True)
    flow_only_distance = _worst_pct(rec, True, fusion_params=FusionParams(wheel_under_pitch=False))
    # Measured: 0.481 % against 0.585 % with the flow's distance only. (0.367 % while the wheel's offset from the
    # centre line was taken as zero; the drive starts in a turn, where the offset's prior, ±5 cm, is what the
    # wheel's distance is worth until turns have taught it.)
    assert fused < 0.9 * flow_only_distance
