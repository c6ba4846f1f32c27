"""The reader rejects every malformed recording with one sentence naming the file, and never a traceback."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.errors import EXIT_DATAERR, EXIT_NOINPUT, RecordingError
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import WheelEncoder
from robotd.recording import MOUNT_KEYS, RecordingWriter

CAM = CameraModel(32, 24, Intrinsics(30.0, 30.0, 15.5, 11.5), Mount(0.1, 0.0, 0.2, 0.0, 0.0), readout_s=0.001)


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    out = tmp_path / "rec"
    with RecordingWriter(out, CAM, 120.0, encoder=WheelEncoder()) as w:
        for i in range(5):
            w.add_frame(np.full((24, 32), i, np.uint8), 1_000 + i * 100)
        for i, p in enumerate([126, 127, 0, 1, 3]):
            w.add_encoder(1_000 + i * 50, p)
    return out


def test_round_trip(rec: Path):
    r = recording.load(rec)
    assert len(r) == 5 and r.frames.shape == (5, 24, 32) and int(r.frames[3, 0, 0]) == 3
    assert r.camera == CAM and r.fps == 120.0
    assert r.t_ns.tolist() == [1000, 1100, 1200, 1300, 1400]
    # The reader unwraps across 127 → 0; increasing positions mean forward.
    assert r.encoder.unwrapped_counts().tolist() == [0, 1, 2, 3, 5]
    assert r.encoder.distance_m()[-1] == pytest.approx(5 * np.pi * 0.058 / 128)


def test_flush_makes_a_partial_recording_valid(tmp_path: Path):
    w = RecordingWriter(tmp_path / "r", CAM, 60.0)
    w.add_frame(np.zeros((24, 32), np.uint8), 1)
    w.add_frame(np.zeros((24, 32), np.uint8), 2)
    w.flush()
    assert len(recording.load(tmp_path / "r")) == 2
    w.close()
    w.close()  # idempotent


def _edit_yaml(rec: Path, change) -> None:
    doc = yaml.safe_load((rec / "recording.yaml").read_text())
    change(doc)
    (rec / "recording.yaml").write_text(yaml.safe_dump(doc))


def _without(*keys: str):
    """A breakage that deletes recording.yaml's key at this path."""

    def remove(doc: dict) -> None:
        for k in keys[:-1]:
            doc = doc[k]
        doc.pop(keys[-1])

    return lambda r: _edit_yaml(r, remove)


def _truncate(path: Path, keep: int) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:keep])


BREAKAGES = {
    "missing directory": (lambda r: shutil.rmtree(r), "no such recording directory"),
    "missing yaml": (lambda r: (r / "recording.yaml").unlink(), "recording.yaml: missing"),
    "missing frames": (lambda r: (r / "frames.npy").unlink(), "frames.npy: missing"),
    "missing times": (lambda r: (r / "frames.csv").unlink(), "frames.csv: missing"),
    "unparsable yaml": (lambda r: (r / "recording.yaml").write_text("camera: [unclosed\n"), "not valid YAML"),
    "unknown format": (lambda r: _edit_yaml(r, lambda d: d.update(format="robotd-recording/9")), "format must be"),
    "missing intrinsics": (lambda r: _edit_yaml(r, lambda d: d["camera"].pop("intrinsics")), "intrinsics is missing"),
    "bad number": (lambda r: _edit_yaml(r, lambda d: d["camera"]["intrinsics"].update(fx="wide")), "finite number"),
    "wrong frame shape": (lambda r: _edit_yaml(r, lambda d: d["camera"].update(width=40)), "but recording.yaml says"),
    "truncated frames": (lambda r: _truncate(r / "frames.npy", 128 + 24 * 32 * 3 + 7), "truncated or corrupt"),
    "wrong dtype": (lambda r: np.save(r / "frames.npy", np.zeros((5, 24, 32), np.float32)), "must be uint8"),
    "count mismatch": (lambda r: _truncate(r / "frames.csv", len("t_ns\n1000\n1100\n")), "has 2 timestamps"),
    "not increasing": (lambda r: (r / "frames.csv").write_text("t_ns\n1\n2\n2\n3\n4\n"), "strictly increasing"),
    "bad csv": (lambda r: (r / "frames.csv").write_text("t_ns\n1\n2\nthree\n4\n5\n"), "line 4 is not whole numbers"),
    "bad header": (lambda r: (r / "frames.csv").write_text("time\n1\n2\n3\n4\n5\n"), "the header must be"),
    "encoder out of range": (lambda r: (r / "encoder.csv").write_text("t_ns,position\n1,5\n2,128\n"), "outside 0…127"),
    "encoder bad fields": (lambda r: (r / "encoder.csv").write_text("t_ns,position\n1,5,6\n"), "has 3 fields"),
    # Missing calibration is rejected, never read as zeros (the writer always writes every key).
    **{f"mount without {k}": (_without("camera", "mount", k), f"camera.mount.{k} is missing") for k in MOUNT_KEYS},
    "encoder.csv without its geometry": (_without("encoder"), "encoder is missing"),
    "encoder without its diameter": (_without("encoder", "wheel_diameter_m"), "encoder.wheel_diameter_m is missing"),
    "distortion of 6": (lambda r: _edit_yaml(r, lambda d: d["camera"].update(distortion=[0] * 6)), "4, 5, 8, 12 or 14"),
}


def test_the_writer_writes_every_key_the_reader_requires(rec: Path):
    doc = yaml.safe_load((rec / "recording.yaml").read_text())
    assert set(doc["camera"]["mount"]) == set(MOUNT_KEYS)
    assert set(doc["encoder"]) == {"counts_per_rev", "wheel_diameter_m"}


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_every_distortion_length_opencv_takes_round_trips(tmp_path: Path, n: int):
    from dataclasses import replace

    cam = replace(CAM, distortion=tuple(0.001 * i for i in range(n)))
    with RecordingWriter(tmp_path / "r", cam, 60.0) as w:
        w.add_frame(np.zeros((24, 32), np.uint8), 1)
    assert recording.load(tmp_path / "r").camera == cam


def test_a_recording_without_an_encoder_needs_no_encoder_section(tmp_path: Path):
    with RecordingWriter(tmp_path / "r", CAM, 60.0) as w:
        w.add_frame(np.zeros((24, 32), np.uint8), 1)
    assert "encoder" not in yaml.safe_load((tmp_path / "r" / "recording.yaml").read_text())
    assert recording.load(tmp_path / "r").encoder is None


@pytest.mark.parametrize("name", list(BREAKAGES))
def test_reader_rejects(rec: Path, name: str):
    breakage, message = BREAKAGES[name]
    breakage(rec)
    with pytest.raises(RecordingError) as err:
        recording.load(rec)
    assert message in str(err.value)
    assert str(rec) in str(err.value)


@pytest.mark.parametrize(("name", "code"), [("truncated frames", EXIT_DATAERR), ("missing yaml", EXIT_NOINPUT),
                                           ("mount without x_m", EXIT_DATAERR)])  # fmt: skip
def test_replay_exits_with_one_sentence(rec: Path, tmp_path: Path, name: str, code: int):
    BREAKAGES[name][0](rec)
    proc = subprocess.run([sys.executable, "-m", "robotd.cli", "replay", str(rec), "--out", str(tmp_path / "e.tum")],
                          capture_output=True, text=True)  # fmt: skip
    assert proc.returncode == code
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and str(rec) in proc.stderr
