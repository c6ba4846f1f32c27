"""Bad input, fuzzed with hypothesis: configs, recordings and the serial encoder line never get a traceback out."""

from __future__ import annotations

import contextlib
import io
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robotd import cli, recording
from robotd.errors import RecordingError
from robotd.hardware.encoder import SerialAce128, format_line, parse_line

# Keys people really write, so that the fuzzer reaches the validators rather than stopping at "unknown key".
KEYS = ["robot_id", "camera", "encoder", "illuminator", "worker", "health", "estimator", "zenoh", "control",
        "driver", "width", "height", "fps", "pins", "poll_hz", "port", "band", "max_duty", "ring_slots",
        "period_s", "name", "keyframe", "max_features", "calibration", "intrinsics", "fx", "mount", "height_m",
        "distortion", "sim", "scenario", "socket", "mode", "recording", "replay_loops", "online_scale"]  # fmt: skip
WORDS = ["picamera2", "sim", "gpio", "none", "keyframe", "peer", "stall"]
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                    st.text(max_size=12), st.sampled_from(WORDS))  # fmt: skip
docs = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=8), st.dictionaries(st.one_of(st.sampled_from(KEYS), st.text(max_size=8)), inner,
                                                  max_size=6)), max_leaves=30)  # fmt: skip
# derandomize: the same examples on every run (CI must be deterministic); vary --hypothesis-seed by hand to explore.
FUZZ = settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _run_cli(argv: list[str]) -> tuple[int, str]:
    """main() in-process: an exception escaping it (what would be a traceback in a terminal) fails the test by
    name; anything it did report must be one line naming the command."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(argv)
    except BaseException as e:  # SystemExit and KeyboardInterrupt must not escape main() either
        pytest.fail(f"robotd {' '.join(argv)}: {type(e).__name__} escaped main() (a traceback for the user): {e!r}")
    if code != 0:
        assert err.getvalue().startswith(f"robotd {argv[0]}: ") and err.getvalue().count("\n") == 1, err.getvalue()
    return code, err.getvalue()


@FUZZ
@given(doc=st.one_of(docs, st.dictionaries(st.sampled_from(KEYS), docs, max_size=5)))
def test_any_yaml_config_validates_or_exits_78_with_one_line(doc):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cfg.yaml"
        path.write_text(yaml.safe_dump(doc))
        code, err = _run_cli(["check-config", str(path)])
    assert code in (0, 78)
    if code == 78:
        assert err.startswith("robotd check-config: ") and err.count("\n") == 1


@FUZZ
@given(text=st.text(max_size=200) | st.binary(max_size=200).map(lambda b: b.decode("latin-1")))
def test_any_text_as_a_config_file_validates_or_exits_78(text):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "cfg.yaml"
        path.write_bytes(text.encode("utf-8", errors="replace"))
        code, err = _run_cli(["check-config", str(path)])
    assert code in (0, 78), err


FILES = ["recording.yaml", "frames.npy", "frames.csv", "encoder.csv"]


@FUZZ
@given(which=st.sampled_from(FILES), cut=st.floats(0, 1),
       flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), max_size=4),
       complete=st.sampled_from([None, True, False]))  # fmt: skip
def test_corrupt_or_truncated_recordings_give_a_clear_error(tiny_recording, which, cut, flips, complete):
    with tempfile.TemporaryDirectory() as d:
        rec = Path(d) / "rec"
        shutil.copytree(tiny_recording, rec)
        if complete is not None:
            meta = yaml.safe_load((rec / "recording.yaml").read_text())
            meta["complete"] = complete
            (rec / "recording.yaml").write_text(yaml.safe_dump(meta))
        f = rec / which
        data = bytearray(f.read_bytes())
        data = data[: int(len(data) * cut)] if cut < 0.999 else data
        for pos, value in flips:
            if data:
                data[int(pos * (len(data) - 1))] = value
        f.write_bytes(bytes(data))
        try:
            recording.load(rec)
        except RecordingError as e:
            assert str(e).startswith(str(rec)) and "\n" not in str(e)
        code, err = _run_cli(["replay", str(rec), "--out", str(Path(d) / "out.tum"), "--no-fusion"])
        assert code in (0, 65, 66), err


def test_a_sample_of_bad_inputs_as_real_processes_prints_no_traceback(tiny_recording, tmp_path):
    """The in-process runs above cannot see a traceback printed; real processes can."""
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("camera: {fps: [1, {a: }\nzenoh: 3\n")
    zenoh_bad = tmp_path / "zenoh.yaml"
    zenoh_bad.write_text("zenoh: {mode: peer, scouting: {multicast: {enabled: maybe}}}\n")
    rec = tmp_path / "rec"
    shutil.copytree(tiny_recording, rec)
    (rec / "frames.npy").write_bytes((rec / "frames.npy").read_bytes()[:200])
    for argv, code in [(["check-config", str(bad_yaml)], 78), (["check-config", str(zenoh_bad)], 78),
                       (["replay", str(rec), "--out", str(tmp_path / "o.tum")], 65)]:  # fmt: skip
        proc = subprocess.run([sys.executable, "-m", "robotd.cli", *argv], capture_output=True, text=True, timeout=120)
        assert proc.returncode == code and "Traceback" not in proc.stderr, proc.stderr
        assert proc.stderr.startswith(f"robotd {argv[0]}: ") and proc.stderr.count("\n") == 1, proc.stderr


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=120))
def test_random_bytes_never_raise_out_of_the_line_parser(data):
    assert parse_line(data) is None or isinstance(parse_line(data), tuple)


def test_random_bytes_on_the_serial_line_never_stop_the_poller():
    rng = np.random.default_rng(7)
    enc = SerialAce128("loop://")
    samples = []
    enc.start(samples.append)
    try:
        assert enc.connected.wait(5)
        for k in range(200):
            enc._serial.write(bytes(rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8)))
            if k % 20 == 0:
                enc._serial.write(b"\r\n" + format_line(k, k % 128))
        enc._serial.write(b"\r\n" + format_line(999, 77))
        deadline = time.monotonic() + 10
        while not (samples and samples[-1].position == 77) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert samples and samples[-1].position == 77  # still reading after all that
        assert enc._thread.is_alive() and enc.stats.bad_lines > 0
    finally:
        enc.close()
