"""imu.csv and the imu: section of robotd-recording/1: written, read back exactly, and every corruption rejected
with one sentence naming the file (exit 65), while a recording without an IMU reads as before."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.cli import main
from robotd.errors import EXIT_DATAERR, RecordingError
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import WheelEncoder
from robotd.recording import IMU_HEADER, ImuInfo, RecordingWriter

CAM = CameraModel(32, 24, Intrinsics(30.0, 30.0, 15.5, 11.5), Mount(0.1, 0.0, 0.2, 0.0, 0.0), readout_s=0.001)
INFO = ImuInfo(200.0, 0.01, -0.02, math.pi / 2)
FRAME_T = [1_000_000, 1_010_000, 1_020_000, 1_030_000, 1_040_000]
IMU_T = [995_000, 1_000_000, 1_005_000, 1_012_000, 1_017_000, 1_022_000, 1_027_000, 1_045_000]


def _gyro(i: int) -> tuple[float, float, float]:
    return (0.001 * i, -0.002 * i, 0.1 + 1e-7 / 3 * i)


def _accel(i: int) -> tuple[float, float, float]:
    return (0.05 * i, -0.01, 9.80665 + i / 7)


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    out = tmp_path / "rec"
    with RecordingWriter(out, CAM, 100.0, encoder=WheelEncoder(), imu=INFO) as w:
        for i, t in enumerate(FRAME_T):
            w.add_frame(np.full((24, 32), i, np.uint8), t)
        for i, t in enumerate(FRAME_T):
            w.add_encoder(t - 100, i)
        for i, t in enumerate(IMU_T):
            w.add_imu(t, _gyro(i), _accel(i))
    return out


def test_round_trip_is_exact(rec: Path):
    r = recording.load(rec)
    assert r.imu is not None and len(r.imu) == len(IMU_T)
    assert r.imu.info == INFO
    assert r.imu.t_ns.dtype == np.int64 and r.imu.t_ns.tolist() == IMU_T
    assert r.imu.gyro.shape == r.imu.accel.shape == (len(IMU_T), 3)
    assert r.imu.gyro.tolist() == [list(_gyro(i)) for i in range(len(IMU_T))]  # repr round-trips floats exactly
    assert r.imu.accel.tolist() == [list(_accel(i)) for i in range(len(IMU_T))]
    doc = yaml.safe_load((rec / "recording.yaml").read_text())
    assert doc["imu"] == {"rate_hz": 200.0, "mount": {"roll_rad": 0.01, "pitch_rad": -0.02, "yaw_rad": math.pi / 2}}
    assert (rec / "imu.csv").read_text().splitlines()[0] == "t_ns,gx,gy,gz,ax,ay,az"
    # The mount: v_base = R @ v_imu, here mostly a quarter turn about z.
    assert INFO.rotation() @ np.array([1.0, 0.0, 0.0]) == pytest.approx([0.0, 1.0, 0.02], abs=1e-3)


def test_imu_by_frame_hands_each_frame_the_samples_up_to_it(rec: Path):
    r = recording.load(rec)
    per_frame = list(r.imu_by_frame())
    assert [[s.t_ns for s in f] for f in per_frame] == [
        [995_000, 1_000_000],
        [1_005_000],
        [1_012_000, 1_017_000],
        [1_022_000, 1_027_000],
        [],
    ]  # the sample after the last frame belongs to no frame yet
    assert per_frame[2][0].gyro == _gyro(3) and per_frame[2][0].accel == _accel(3)
    assert len(per_frame) == len(list(r.wheel_by_frame())) == len(r)


def test_a_recording_without_imu_is_unchanged(tmp_path: Path):
    out = tmp_path / "r"
    with RecordingWriter(out, CAM, 60.0, encoder=WheelEncoder()) as w:
        w.add_frame(np.zeros((24, 32), np.uint8), 1)
        w.add_encoder(1, 0)
        assert not w.has_imu
        with pytest.raises(ValueError, match="without an imu"):
            w.add_imu(2, (0, 0, 0), (0, 0, 9.8))
    assert sorted(p.name for p in out.iterdir()) == ["encoder.csv", "frames.csv", "frames.npy", "recording.yaml"]
    assert "imu" not in yaml.safe_load((out / "recording.yaml").read_text())
    r = recording.load(out)
    assert r.imu is None and list(r.imu_by_frame()) == [[]]


def test_writer_refuses_bad_samples(tmp_path: Path):
    with RecordingWriter(tmp_path / "r", CAM, 60.0, imu=ImuInfo()) as w:
        w.add_imu(10, (0, 0, 0), (0, 0, 9.8))
        with pytest.raises(ValueError, match="must increase"):
            w.add_imu(10, (0, 0, 0), (0, 0, 9.8))
        with pytest.raises(ValueError, match="finite"):
            w.add_imu(11, (0, float("nan"), 0), (0, 0, 9.8))
        with pytest.raises(ValueError, match="three"):
            w.add_imu(12, (0, 0), (0, 0, 9.8))
        w.add_frame(np.zeros((24, 32), np.uint8), 1)


def test_flushed_imu_of_an_interrupted_recording_is_readable(tmp_path: Path):
    w = RecordingWriter(tmp_path / "r", CAM, 60.0, imu=ImuInfo())
    w.add_frame(np.zeros((24, 32), np.uint8), 1)
    w.add_imu(1, (0.1, 0.2, 0.3), (0, 0, 9.8))
    w.flush()
    with open(tmp_path / "r" / "imu.csv", "a") as f:
        f.write("2,0.1,0.2")  # cut off mid-write
    r = recording.load(tmp_path / "r")
    assert r.imu.t_ns.tolist() == [1]
    w.close()


def _edit_yaml(rec: Path, change) -> None:
    doc = yaml.safe_load((rec / "recording.yaml").read_text())
    change(doc)
    (rec / "recording.yaml").write_text(yaml.safe_dump(doc))


def _imu_rows(*rows: str) -> callable:
    return lambda r: (r / "imu.csv").write_text(",".join(IMU_HEADER) + "\n" + "".join(f"{x}\n" for x in rows))


GOOD = "1000,0.1,0.2,0.3,0.0,0.0,9.8"
BREAKAGES = {
    "bad header": (
        lambda r: (r / "imu.csv").write_text("t,gx,gy,gz,ax,ay,az\n1,0,0,0,0,0,9.8\n"),
        "imu.csv",
        "the header must be 't_ns,gx,gy,gz,ax,ay,az'",
    ),
    "empty file": (lambda r: (r / "imu.csv").write_text(""), "imu.csv", "the header must be"),
    "too few fields": (_imu_rows(GOOD, "2000,0.1,0.2,0.3,0.0,9.8"), "imu.csv", "line 3 has 6 fields, expected 7"),
    "too many fields": (_imu_rows(GOOD, "2000,0,0,0,0,0,9.8,1"), "imu.csv", "line 3 has 8 fields, expected 7"),
    "text value": (_imu_rows(GOOD, "2000,0.1,fast,0.3,0,0,9.8"), "imu.csv", "line 3 is not numbers"),
    "fractional t_ns": (_imu_rows(GOOD, "2000.5,0.1,0.2,0.3,0,0,9.8"), "imu.csv", "line 3: t_ns is not a whole"),
    "nan": (_imu_rows(GOOD, "2000,0.1,0.2,nan,0,0,9.8"), "imu.csv", "line 3: gz is not finite"),
    "inf": (_imu_rows(GOOD, "2000,0.1,0.2,0.3,0,-inf,9.8"), "imu.csv", "line 3: ay is not finite"),
    "t_ns repeated": (
        _imu_rows(GOOD, "3000,0,0,0,0,0,9.8", "3000,0,0,0,0,0,9.8"),
        "imu.csv",
        "strictly increasing, but row 3 (3000) follows 3000",
    ),
    "t_ns backwards": (_imu_rows(GOOD, "500,0,0,0,0,0,9.8"), "imu.csv", "row 2 (500) follows 1000"),
    "imu.csv without imu section": (
        lambda r: _edit_yaml(r, lambda d: d.pop("imu")),
        "recording.yaml",
        "imu is missing",
    ),
    "imu section not a mapping": (
        lambda r: _edit_yaml(r, lambda d: d.update(imu=[200])),
        "recording.yaml",
        "imu must be a mapping",
    ),
    "rate missing": (
        lambda r: _edit_yaml(r, lambda d: d["imu"].pop("rate_hz")),
        "recording.yaml",
        "imu.rate_hz is missing",
    ),
    "rate text": (
        lambda r: _edit_yaml(r, lambda d: d["imu"].update(rate_hz="fast")),
        "recording.yaml",
        "imu.rate_hz must be a finite number",
    ),
    "rate zero": (
        lambda r: _edit_yaml(r, lambda d: d["imu"].update(rate_hz=0)),
        "recording.yaml",
        "imu.rate_hz must be > 0",
    ),
    "mount missing": (
        lambda r: _edit_yaml(r, lambda d: d["imu"].pop("mount")),
        "recording.yaml",
        "imu.mount is missing",
    ),
    **{
        f"mount without {k}": (
            lambda r, k=k: _edit_yaml(r, lambda d: d["imu"]["mount"].pop(k)),
            "recording.yaml",
            f"imu.mount.{k} is missing",
        )
        for k in ("roll_rad", "pitch_rad", "yaw_rad")
    },
    "mount angle nan": (
        lambda r: _edit_yaml(r, lambda d: d["imu"]["mount"].update(yaw_rad=float("nan"))),
        "recording.yaml",
        "imu.mount.yaw_rad must be a finite number",
    ),
    "imu section without imu.csv": (
        lambda r: (r / "imu.csv").unlink(),
        "recording.yaml",
        "has an imu: section but imu.csv is missing",
    ),
}


@pytest.mark.parametrize("name", list(BREAKAGES))
def test_reader_rejects(rec: Path, name: str):
    breakage, file, message = BREAKAGES[name]
    breakage(rec)
    with pytest.raises(RecordingError) as err:
        recording.load(rec)
    assert message in str(err.value)
    assert str(rec / file) in str(err.value)
    assert err.value.exit_code == EXIT_DATAERR


@pytest.mark.parametrize("name", list(BREAKAGES))
def test_replay_exits_65_with_one_line(rec: Path, tmp_path: Path, name: str, capsys):
    breakage, file, message = BREAKAGES[name]
    breakage(rec)
    code = main(["replay", str(rec), "--out", str(tmp_path / "e.tum")])
    err = capsys.readouterr().err
    assert code == EXIT_DATAERR
    assert err.count("\n") == 1 and message in err and str(rec / file) in err
    assert not (tmp_path / "e.tum").exists()


def test_replay_as_a_process_exits_65_with_one_line(rec: Path, tmp_path: Path):
    BREAKAGES["nan"][0](rec)
    proc = subprocess.run(
        [sys.executable, "-m", "robotd.cli", "replay", str(rec), "--out", str(tmp_path / "e.tum")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == EXIT_DATAERR
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and "imu.csv: line 3: gz is not finite" in proc.stderr
