"""Fusion: slip is detected and rejected, a flow dropout falls back to the wheel and returns without a jump,
and a fused replay of a drive with both meets its bound where flow alone does not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robotd.fusion import Ekf
from robotd.replay import replay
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
    # On this drive the flow's own yaw drift (grass) leaves the fused end 0.7 % off; the benchmark in the
    # README has the spread over more drives. The bound here is what this drive must keep meeting.
    assert fused["end_err_pct"] < 1.0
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
