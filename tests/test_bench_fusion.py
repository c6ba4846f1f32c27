"""The drive catalogue (robotd/bench/drives.py) and bench --fusion's table logic, on a tiny drive."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from robotd import recording
from robotd.bench import drives
from robotd.bench.drives import FPS, FRESH, HELD_OUT, KINDS, TUNING, CatalogueDrive, by_name
from robotd.bench.fusion import TARGETS, main, table, verdict
from robotd.sim.chassis import ChassisSpec
from robotd.sim.imu import ImuSpec
from robotd.sim.simulate import SimSpec, simulate


def test_tuning_and_held_out_are_disjoint_in_seeds_and_floors():
    tuning_floors = {t for d in TUNING for t in d.spec.textures}
    held_floors = {t for d in HELD_OUT for t in d.spec.textures}
    assert tuning_floors <= set(drives.TUNING_TEXTURES) and held_floors <= set(drives.HELD_OUT_TEXTURES)
    assert not tuning_floors & held_floors
    assert not {d.spec.seed for d in TUNING} & {d.spec.seed for d in HELD_OUT}
    for s in (TUNING, HELD_OUT):
        assert len({d.name for d in s}) == len(s) and len({d.spec.seed for d in s}) == len(s)


@pytest.mark.parametrize("drive", TUNING + HELD_OUT + FRESH, ids=lambda d: f"{d.set}/{d.name}")
def test_every_drive_has_every_effect_and_the_imu(drive: CatalogueDrive):
    s = drive.spec
    assert s.imu is not None and s.imu == ImuSpec(mount_deg=s.imu.mount_deg)
    assert s.pitch_deg == 15.0 or (drive.set == "fresh" and s.pitch_deg in drives.FRESH_PITCHES_DEG)
    assert s.drop_rate == 0.02 and s.effects.noise_sigma > 0 and s.effects.readout_s > 0 and s.distortion[0] != 0
    assert 0.001 - 1e-9 <= abs(s.wheel_scale - 1.0) <= 0.002 + 1e-9
    assert abs(s.wheel_y_m) == pytest.approx(0.07)  # a rear wheel carries the encoder
    assert (s.chassis is not None) == (drive.kind in ("bounce", "circle", "fast-bounce"))
    assert drive.floor_seen == (not drive.kind.startswith("blank"))
    assert drive.worst_target_pct == (0.5 if drive.kind == "blank-sbend" else 0.3)


def test_the_fresh_set_has_new_seeds_new_floors_and_a_varied_chassis():
    used = {d.spec.seed for d in TUNING + HELD_OUT}
    assert not used & {d.spec.seed for d in FRESH} and len({d.spec.seed for d in FRESH}) == len(FRESH)
    floors = {t for d in FRESH for t in d.spec.textures}
    assert set(drives.FRESH_ONLY_TEXTURES) <= floors and not floors & set(drives.TUNING_TEXTURES)
    assert {d.spec.pitch_deg for d in FRESH} == set(drives.FRESH_PITCHES_DEG)  # straight down among them
    default = ChassisSpec()
    for d in FRESH:
        s = d.spec
        assert s.imu is not None and s.drop_rate == 0.02 and s.effects.readout_s > 0 and abs(s.wheel_y_m) > 0
        if s.chassis is None:
            continue
        ratios = [getattr(s.chassis, n) / getattr(default, n) for n in drives._VARIED_CHASSIS]
        assert all(0.7 - 1e-9 <= r <= 1.3 + 1e-9 for r in ratios) and max(abs(r - 1) for r in ratios) > 0.05
        assert s.chassis.pivot_height_m == default.pivot_height_m  # (the filter's documented assumption)


def test_the_kinds_are_what_the_issue_asks():
    for set_name in ("tuning", "heldout", "fresh"):
        names = {d.name for d in drives.catalogue(set_name) if not d.mc}
        assert names == {f"{k}_{f}" for k in KINDS for f in FPS}
        fast = by_name(set_name, "fast_120").spec
        assert fast.speed_scale == 4.0 and fast.effects.exposure_s == 0.003
        rough = by_name(set_name, "fast-bounce_59").spec
        assert rough.speed_scale == 4.0 and rough.effects.exposure_s == 0.003 and rough.chassis is not None
        h3 = by_name(set_name, "height3_59").spec
        assert abs(h3.recorded_camera_height_m / h3.camera_height_m - 1.0) == pytest.approx(0.03)
        assert by_name(set_name, "long_59").spec.scenario == "patrol-17m"
        assert by_name(set_name, "blank-slip_120").spec.slips and by_name(set_name, "blank-sbend_59").spec.featureless
        assert by_name(set_name, "circle_59").spec.scenario == "circle"  # the ARES paper's 0.4 m circle


def _row(**kw) -> dict:
    row = {"drive": "x", "kind": "clean", "mc": 0, "fps": 58.9, "gyro": True, "floor_seen": True, "path_m": 3.0,
           "flow_end_pct": 0.1, "flow_worst_pct": 0.12, "fused_end_pct": 0.1, "fused_worst_pct": 0.13,
           "over_flow_pp": 0.01, "yaw_worst_deg": 0.2, "flow_yaw_worst_deg": 0.2, "nees_steps": 100,
           "nees_inside": 95, "nees_below": 2, "nees_in_band": 0.95, "slip_events": 0, "frames_without_flow": 0,
           "flow_ms": 0.3,
           "filter_ms": 0.1, "total_ms": 0.4, "fused": True, "imu": True}  # fmt: skip
    row.update(kw)
    return row


def test_verdict_names_each_missed_target():
    assert verdict(_row()) == []
    assert verdict(_row(fused_worst_pct=0.31)) == ["worst>0.3"]
    assert verdict(_row(kind="blank-sbend", floor_seen=False, fused_worst_pct=0.45, over_flow_pp=-5.0)) == []
    assert verdict(_row(over_flow_pp=0.03)) == ["fused>flow"]
    assert verdict(_row(floor_seen=False, over_flow_pp=0.03)) == []  # only where the floor is seen throughout
    assert verdict(_row(kind="fast", flow_worst_pct=0.16, fused_worst_pct=0.16, over_flow_pp=0.0)) == ["flow>0.15"]
    assert verdict(_row(nees_in_band=0.89)) == ["NEES"]
    assert verdict(_row(total_ms=TARGETS.total_ms + 0.01)) == ["cost"]
    assert verdict(_row(gyro=False, fused_worst_pct=9.0)) == []  # without the gyro: shown, not judged


def test_table_pools_nees_per_kind_and_over_monte_carlo_runs():
    rows = [_row(drive="fast_59", kind="fast", nees_inside=80, nees_in_band=0.8),
            _row(drive="fast_59_mc1", kind="fast", mc=1),
            _row(drive="clean_59"), _row(drive="blank-sbend_59", kind="blank-sbend", floor_seen=False),
            _row(drive="blank-sbend_59 (no gyro)", kind="blank-sbend", floor_seen=False, gyro=False,
                 fused_worst_pct=5.0)]  # fmt: skip
    text = table(rows)
    assert "| fast | 2 | 88 % |" in text  # (80 + 95) / 200
    assert "FAIL: NEES" in text and "| blank-sbend_59 (no gyro) |" in text
    assert "of the 200 steps of the kinds with Monte-Carlo repeats (fast: 2 runs)" in text
    # Of the 400 judged steps 365 are inside: 8 below (2 a drive), 27 above.
    assert "on 91.2 % of all 400 steps (2.0 % below it, the covariance too cautious; 6.8 % above, too sure)" in text
    assert "blank-sbend_59 5.000 % without the gyro, 0.130 % with it" in text
    assert "3 of 4 meet every target, 3 every one but the cost" in text


def test_bench_renders_a_tiny_drive_once_and_tables_it(tmp_path: Path):
    spec = replace(by_name("tuning", "clean_59").spec, scenario="straight-1m", width=160, height=120, fps=30.0)
    tiny = CatalogueDrive("tiny_30", "clean", "test", spec)
    text = main(tmp_path, [tiny], jobs=1)
    assert "| tiny_30 | 1.00 |" in text and "Held-out drives:" in text
    stamp = (tmp_path / "tiny_30" / "frames.npy").stat().st_mtime_ns
    assert "| tiny_30 | 1.00 |" in main(tmp_path, [tiny], jobs=1)
    assert (tmp_path / "tiny_30" / "frames.npy").stat().st_mtime_ns == stamp  # reused, not rendered again


def test_fingerprint_ignores_fields_at_their_default_and_sees_any_other_change():
    d = by_name("tuning", "long_59")
    same = replace(d, spec=replace(d.spec, slips=(), recorded_camera_height_m=None))
    assert same.fingerprint() == d.fingerprint()
    other_side = replace(d.spec, wheel_y_m=-d.spec.wheel_y_m)
    for changed in (other_side, replace(d.spec, seed=1), replace(d.spec, imu=ImuSpec())):
        assert replace(d, spec=changed).fingerprint() != d.fingerprint()


def test_robotd_bench_fusion_set_fresh_benches_the_second_held_out_set(monkeypatch, tmp_path: Path):
    from robotd import cli
    from robotd.bench import estimators, fusion

    seen = {}

    def main(workdir, drives, latency_ms=None, encoder_latency_ms=None):
        seen.update(workdir=workdir, drives=drives, latency_ms=latency_ms, encoder_latency_ms=encoder_latency_ms)
        return ""

    monkeypatch.setattr(fusion, "main", main)
    for argv, expected in ((["--set", "fresh"], FRESH), ([], HELD_OUT)):
        args = cli.build_parser().parse_args(["bench", "--fusion", "--workdir", str(tmp_path), *argv])
        assert estimators.main(args) == 0
        assert seen["workdir"] == tmp_path and [d.name for d in seen["drives"]] == [d.name for d in expected]
        assert {d.set for d in seen["drives"]} == {expected[0].set} and seen["latency_ms"] is None
    args = cli.build_parser().parse_args(["bench", "--fusion", "--workdir", str(tmp_path), "--imu-latency-ms=-2:10"])
    assert estimators.main(args) == 0 and seen["latency_ms"] == (-2.0, 10.0)
    args = cli.build_parser().parse_args(["bench", "--fusion", "--workdir", str(tmp_path), "--imu-latency-ms", "5"])
    assert estimators.main(args) == 64  # EX_USAGE, with one line saying how to write it
    args = cli.build_parser().parse_args(["bench", "--fusion", "--workdir", str(tmp_path), "--encoder-latency-ms",
                                          "0:20"])  # fmt: skip
    assert estimators.main(args) == 0 and seen["encoder_latency_ms"] == (0.0, 20.0) and seen["latency_ms"] is None
    args = cli.build_parser().parse_args(["bench", "--fusion", "--workdir", str(tmp_path), "--encoder-latency-ms",
                                          "20:0"])  # fmt: skip
    assert estimators.main(args) == 64


def test_a_late_imu_is_its_recording_with_the_stamps_moved_and_drawn_the_same_every_time(tmp_path: Path):
    from robotd.bench.fusion import drawn_latency_s, with_latency

    simulate(tmp_path / "rec", SimSpec("straight-1m", width=64, height=48, fps=20.0, speed_scale=3.0, imu=ImuSpec()))
    rec = recording.load(tmp_path / "rec")
    late = with_latency(rec, imu_s=0.005)
    assert np.array_equal(late.imu.t_ns, rec.imu.t_ns + 5_000_000) and np.array_equal(late.imu.gyro, rec.imu.gyro)
    assert np.array_equal(late.t_ns, rec.t_ns) and late.encoder is rec.encoder
    late_wheel = with_latency(rec, encoder_s=0.012)
    assert np.array_equal(late_wheel.encoder.t_ns, rec.encoder.t_ns + 12_000_000) and late_wheel.imu is rec.imu
    assert np.array_equal(late_wheel.encoder.position, rec.encoder.position)
    drive = by_name("heldout", "fast_59")
    drawn = drawn_latency_s(drive, (-2.0, 10.0))
    assert -0.002 <= drawn <= 0.010 and drawn == drawn_latency_s(drive, (-2.0, 10.0))
    assert drawn != drawn_latency_s(by_name("heldout", "fast_120"), (-2.0, 10.0))
    wheel = drawn_latency_s(drive, (-2.0, 10.0), "encoder")  # its own draw, not the IMU's again
    assert -0.002 <= wheel <= 0.010 and wheel != drawn and wheel == drawn_latency_s(drive, (-2.0, 10.0), "encoder")
