import math

import numpy as np
import pytest

from robotd import recording
from robotd.sim.floor import Band, Floor
from robotd.sim.simulate import SimSpec, Slip, simulate, wheel_distance
from robotd.sim.trajectory import SCENARIOS, make_drive


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_drives_are_chassis_like(name):
    d = make_drive(name)
    # Automobile type: the velocity is always along the heading (no sideways motion of the rear-axle centre).
    vx, vy = np.diff(d.x), np.diff(d.y)
    side = -np.sin(d.yaw[1:]) * vx + np.cos(d.yaw[1:]) * vy
    assert np.abs(side).max() < 1e-6
    assert d.x[0] == d.y[0] == d.yaw[0] == 0.0
    assert np.abs(np.diff(d.s) / np.diff(d.t_s)).max() <= 0.3 + 1e-9


def test_scenario_geometry():
    assert make_drive("straight-3m").x[-1] == pytest.approx(3.0, abs=1e-6)
    back = make_drive("there-and-back")
    assert back.path_length() == pytest.approx(5.0, abs=1e-6) and abs(back.x[-1]) < 1e-6
    circle = make_drive("circle")
    assert circle.yaw[-1] == pytest.approx(2 * math.pi, abs=1e-3)
    assert circle.x.max() == pytest.approx(0.4, abs=0.03) and circle.y.max() == pytest.approx(0.8, abs=0.03)


def test_featureless_band_is_plain_and_repetitive_floor_repeats():
    f = Floor(("gravel",), featureless=[Band(1.0, 2.0)])
    x = np.linspace(1.2, 1.8, 200, dtype=np.float64).reshape(1, -1)
    assert f.sample(x, np.zeros_like(x)).std() < 1e-6
    rep = Floor(("gravel",), repetitive=True)
    x = np.linspace(0.01, 0.1, 50).reshape(1, -1)
    assert np.allclose(rep.sample(x, x), rep.sample(x + rep.tile_m, x + 2 * rep.tile_m), atol=1e-5)


def test_slip_adds_wheel_distance_only_inside_the_window():
    d = make_drive("straight-1m")
    t = np.array([0.0, d.duration_s])
    w = wheel_distance(d, t, (Slip(0.2, 0.6, 0.15),))
    assert w[-1] == pytest.approx(1.15)


def test_simulated_recording_is_valid_and_consistent(short_drive):
    rec = recording.load(short_drive)
    assert rec.frames.shape[1:] == (240, 320) and rec.truth is not None and len(rec.truth) == len(rec)
    assert rec.metadata["simulation"]["dropped_frames"] > 0  # the effect is on
    # Encoder distance agrees with truth to within a count (no slip in this drive).
    dist = rec.encoder.distance_m()
    assert dist[-1] == pytest.approx(1.0, abs=rec.encoder.info.metres_per_count)
    assert rec.camera.readout_s > 0 and rec.camera.distorted


def test_simulation_is_deterministic(tmp_path):
    spec = SimSpec("straight-1m", width=64, height=48, seed=9, speed_scale=3.0).with_all_effects()
    simulate(tmp_path / "a", spec)
    simulate(tmp_path / "b", spec)
    assert (tmp_path / "a" / "frames.npy").read_bytes() == (tmp_path / "b" / "frames.npy").read_bytes()


def test_wheel_scale_and_recorded_height_change_only_the_encoder_and_the_calibration(tmp_path):
    from dataclasses import replace

    plain = SimSpec("straight-1m", width=64, height=48, fps=30.0, seed=6, speed_scale=3.0).with_all_effects()
    simulate(tmp_path / "plain", plain)
    simulate(tmp_path / "wheel", replace(plain, wheel_scale=1.01))
    simulate(tmp_path / "height", replace(plain, recorded_camera_height_m=0.194))
    for name in ("frames.npy", "frames.csv", "truth.tum"):
        for other in ("wheel", "height"):
            assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / other / name).read_bytes(), (other, name)
    assert (tmp_path / "plain" / "encoder.csv").read_bytes() == (tmp_path / "height" / "encoder.csv").read_bytes()
    a, w, h = (recording.load(tmp_path / n) for n in ("plain", "wheel", "height"))
    # The true wheel is 1 % larger than the recorded 58 mm: it turns 1 % less for the same floor.
    assert w.encoder.info == a.encoder.info
    assert w.encoder.distance_m()[-1] == pytest.approx(1.0 / 1.01, abs=a.encoder.info.metres_per_count)
    assert w.metadata["simulation"]["wheel_scale"] == 1.01 and "wheel_scale" not in a.metadata["simulation"]
    assert h.camera.mount.height_m == 0.194 and a.camera.mount.height_m == 0.20
    assert h.metadata["simulation"]["true_camera_height_m"] == 0.20


def test_a_wheel_off_the_centre_line_rolls_less_on_the_inside_of_a_turn():
    d = make_drive("circle")  # a full left turn, r = 0.4 m
    t = np.array([0.0, d.duration_s])
    centre = wheel_distance(d, t, ())[-1]
    assert wheel_distance(d, t, (), wheel_y_m=0.07)[-1] == pytest.approx(centre - 0.07 * 2 * math.pi, abs=1e-3)
    assert wheel_distance(d, t, (), wheel_y_m=-0.07)[-1] == pytest.approx(centre + 0.07 * 2 * math.pi, abs=1e-3)
    back = make_drive("there-and-back")  # straight: the offset changes nothing
    tb = np.linspace(0.0, back.duration_s, 50)
    assert np.array_equal(wheel_distance(back, tb, (), wheel_y_m=0.07), wheel_distance(back, tb, ()))
