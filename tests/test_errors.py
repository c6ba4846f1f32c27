"""Every error the README promises: one line on stderr, `robotd <command>: ...`, and the exit code of its table;
never a traceback. Most cases run the CLI in-process (an exception escaping main() fails the test); a sample
runs as real processes, where a traceback would show on stderr."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import cli
from robotd.errors import (
    EXIT_CANTCREAT,
    EXIT_CONFIG,
    EXIT_NOINPUT,
    EXIT_OK,
    EXIT_UNAVAILABLE,
    EXIT_USAGE,
    ConfigError,
    Unavailable,
)
from robotd.loopback import free_port, loopback_config, open_session
from robotd.messages import Status, key
from robotd.tum import write_tum
from robotd.zenoh_config import describe

LONG_NAME = "x" * 300 + ".tum"  # longer than any file system allows: unwritable, whoever runs the test (root too)


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = cli.main(argv)
    except BaseException as e:
        pytest.fail(f"robotd {' '.join(argv)}: {type(e).__name__} escaped main(): {e}")
    return code, out.getvalue(), err.getvalue()


def one_line(err: str, command: str) -> str:
    assert err.count("\n") == 1 and err.startswith(f"robotd {command}: "), err
    assert ".rs:" not in err and "Json5Err" not in err and "Traceback" not in err, err
    return err


@pytest.fixture
def tum(tmp_path: Path) -> Path:
    path = tmp_path / "est.tum"
    write_tum(path, [0, 10**8, 2 * 10**8], np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.01]]), np.zeros(3))
    return path


def _config(tmp_path: Path, doc: dict) -> Path:
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# ---------------------------------------------------------------------------------------------------------------
# check-config validates what run validates


@pytest.mark.parametrize(
    ("doc", "says"),
    [
        ({"zenoh": {"mode": "bogus"}}, "unknown variant `bogus`"),
        ({"zenoh": {"listen": {"endpoints": ["bogus"]}}}, "Endpoints must be of the form"),
        ({"zenoh": {"no_such_key": 1}}, "unknown field `no_such_key`"),
        ({"camera": {"driver": "replay"}}, "camera.recording"),
        ({"camera": {"calibration": {"distortion": [0.0] * 6}}}, "camera.calibration.distortion"),
    ],
)
def test_check_config_refuses_what_run_would(tmp_path, doc, says):
    code, out, err = run_cli(["check-config", str(_config(tmp_path, doc))])
    assert code == EXIT_CONFIG and out == ""
    assert says in one_line(err, "check-config") and "cfg.yaml" in err


@pytest.mark.parametrize("n", [4, 5, 8, 12, 14])
def test_check_config_takes_every_distortion_length_opencv_takes(tmp_path, n):
    code, _, err = run_cli(
        ["check-config", str(_config(tmp_path, {"camera": {"calibration": {"distortion": [0.0] * n}}}))]
    )
    assert code == EXIT_OK, err


def test_check_config_passes_a_zenoh_section_zenoh_takes(tmp_path):
    code, out, err = run_cli(["check-config", str(_config(tmp_path, {"zenoh": loopback_config(listen=7447)}))])
    assert code == EXIT_OK and "tcp/127.0.0.1:7447" in out, err


def test_check_config_of_a_missing_file_is_66(tmp_path):
    code, _, err = run_cli(["check-config", str(tmp_path / "nope.yaml")])
    assert code == EXIT_NOINPUT and "nope.yaml" in one_line(err, "check-config")


def test_a_distortion_opencv_refuses_never_reaches_opencv(tmp_path):
    """The 6-coefficient distortion that used to pass check-config and crash run with cv2.error."""
    from robotd.config import parse

    with pytest.raises(ConfigError, match="4, 5, 8, 12 or 14"):
        parse({"camera": {"calibration": {"distortion": [0.01] * 6}}})


# ---------------------------------------------------------------------------------------------------------------
# zenoh's errors in plain words


def test_zenoh_errors_lose_rust_paths_and_debug_dumps():
    import zenoh

    conf = zenoh.Config()
    with pytest.raises(zenoh.ZError) as raw:
        conf.insert_json5("connect/endpoints", '["bogus"]')
    assert "Json5Err" in str(raw.value) and ".rs:" in str(raw.value)  # what zenoh says, so the test means something
    clean = describe(raw.value)
    assert clean == "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: bogus"


def test_the_publisher_reports_zenoh_in_plain_words():
    from robotd.daemon.publisher import Publisher

    with pytest.raises(ConfigError) as bad:
        Publisher("p", {"mode": "bogus"})
    assert "unknown variant `bogus`" in str(bad.value) and ".rs:" not in str(bad.value)
    # Nobody at the endpoint: the daemon cannot run now, but may later (69, which systemd retries; not 78).
    with pytest.raises(Unavailable) as absent:
        Publisher("p", loopback_config(mode="client", connect=free_port()))
    assert "Unable to connect" in str(absent.value) and ".rs:" not in str(absent.value)


# ---------------------------------------------------------------------------------------------------------------
# the status query always answers a Status


def test_the_status_query_answers_a_valid_status_before_the_first_health():
    from robotd.daemon.publisher import Publisher

    port = free_port()
    cfg = {"robot_id": "st", "camera": {"fps": 120.0}}
    with Publisher("st", loopback_config(listen=port), config=cfg), open_session(loopback_config(connect=port)) as s:
        replies: list = []
        for _ in range(100):  # until the queryable's declaration has reached this session
            replies = list(s.get(key("st", "status"), timeout=5.0))
            if replies:
                break
            threading.Event().wait(0.05)
    assert len(replies) == 1 and replies[0].ok is not None
    status = Status.model_validate_json(replies[0].ok.payload.to_bytes())
    assert status.robot_id == "st" and status.health is None and status.config == cfg


# ---------------------------------------------------------------------------------------------------------------
# outputs that cannot be written: 73, before the work


@pytest.mark.parametrize("where", ["a directory", "a name too long", "a missing directory"])
def test_replay_out_that_cannot_be_written_is_73_before_the_replay(tmp_path, tiny_recording, where):
    out = {
        "a directory": tmp_path,
        "a name too long": tmp_path / LONG_NAME,
        "a missing directory": tmp_path / "no" / "e.tum",
    }
    # A recording that does not exist: had the replay run first, this would be its 66.
    code, _, err = run_cli(["replay", str(tmp_path / "no-such-recording"), "--out", str(out[where]), "--no-fusion"])
    assert code == EXIT_CANTCREAT and "cannot write" in one_line(err, "replay")
    assert sorted(p.name for p in tmp_path.iterdir()) == [], "the check left something behind"


def test_replay_writes_where_it_may(tmp_path, tiny_recording):
    code, _, err = run_cli(["replay", str(tiny_recording), "--out", str(tmp_path / "e.tum"), "--no-fusion"])
    assert code == EXIT_OK and (tmp_path / "e.tum").read_text().count("\n") == 6, err


def test_replay_out_in_a_read_only_directory_is_73(tmp_path, tiny_recording):
    import os

    if os.geteuid() == 0:
        pytest.skip("root writes anywhere; the name-too-long case covers root")
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    code, _, err = run_cli(["replay", str(tiny_recording), "--out", str(ro / "e.tum")])
    assert code == EXIT_CANTCREAT and "cannot write" in one_line(err, "replay")


def test_plot_out_naming_a_directory_is_73_and_leaves_no_temporary_file(tmp_path, tum):
    pytest.importorskip("matplotlib")
    target = tmp_path / "pictures"
    target.mkdir()
    code, _, err = run_cli(["plot", str(tum), "-o", str(target)])
    assert code == EXIT_CANTCREAT and "is a directory" in one_line(err, "plot")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.tum", "pictures"] and not any(target.iterdir())


def test_plot_that_cannot_be_written_removes_its_temporary_file(tmp_path, tum):
    """The same at the drawing itself (listen --plot calls it without the CLI's check)."""
    pytest.importorskip("matplotlib")
    from robotd.errors import OutputError
    from robotd.laptop.plot import plot
    from robotd.tum import read_tum

    target = tmp_path / "pictures"
    target.mkdir()
    with pytest.raises(OutputError, match="cannot write"):
        plot(target, {"est": read_tum(tum)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["est.tum", "pictures"]


def test_calibrate_write_to_a_missing_config_is_66_before_the_calibration(tmp_path):
    # No recording either: had the calibration run first, its error would name the recording instead.
    code, _, err = run_cli(
        ["calibrate", str(tmp_path / "no-rec"), "--distance", "1", "--write", str(tmp_path / "c.yaml")]
    )
    assert code == EXIT_NOINPUT and "c.yaml" in one_line(err, "calibrate") and "no-rec" not in err


def test_calibrate_write_to_an_invalid_config_is_78_before_the_calibration(tmp_path):
    cfg = _config(tmp_path, {"camera": {"fps": -1}})
    code, _, err = run_cli(["calibrate", str(tmp_path / "no-rec"), "--distance", "1", "--write", str(cfg)])
    assert code == EXIT_CONFIG and "camera.fps" in one_line(err, "calibrate") and "no-rec" not in err


def test_calibrate_write_checks_keep_the_file_as_it_was(tmp_path):
    from robotd.offline.calibrate import check_config_to_write, write_results

    cfg = tmp_path / "c.yaml"
    text = "# mine\ncamera:\n  calibration:\n    mount: {height_m: 0.2, yaw_rad: 0.0}  # measured\n"
    cfg.write_text(text)
    check_config_to_write(cfg)
    assert cfg.read_text() == text
    passed = {"passed": True, "reasons": []}
    write_results(cfg, {"height_m": 0.21, "mount_yaw_rad": 0.03, "check": passed})
    assert cfg.read_text() == text.replace("0.2,", "0.21,").replace("0.0}", "0.03}")


# ---------------------------------------------------------------------------------------------------------------
# inputs that do not exist: 66


def test_plot_of_a_missing_file_is_66(tmp_path, tum):
    code, _, err = run_cli(["plot", str(tmp_path / "nope.tum")])
    assert code == EXIT_NOINPUT and "nope.tum" in one_line(err, "plot")
    code, _, err = run_cli(["plot", str(tum), "--truth", str(tmp_path / "truth.tum")])
    assert code == EXIT_NOINPUT and "truth.tum" in one_line(err, "plot")
    assert not tum.with_suffix(".png").exists()


def test_plot_of_a_malformed_file_is_65(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("not a pose\n")
    code, _, err = run_cli(["plot", str(bad)])
    assert code == 65 and "bad.tum" in one_line(err, "plot")


# ---------------------------------------------------------------------------------------------------------------
# listen


def test_listen_to_a_peer_that_is_not_there_is_69():
    code, _, err = run_cli(["listen", "--connect", f"tcp/127.0.0.1:{free_port()}", "--duration", "1"])
    assert code == EXIT_UNAVAILABLE and "Unable to connect" in one_line(err, "listen")


def test_listen_connect_to_a_malformed_endpoint_is_64():
    code, _, err = run_cli(["listen", "--connect", "bogus", "--duration", "1"])
    assert code == EXIT_USAGE and "--connect bogus" in one_line(err, "listen")


def test_listen_zenoh_file_missing_is_66_and_invalid_is_78(tmp_path):
    code, _, err = run_cli(["listen", "--zenoh", str(tmp_path / "z.json5"), "--duration", "1"])
    assert code == EXIT_NOINPUT and "z.json5" in one_line(err, "listen")
    (tmp_path / "z.json5").write_text('{mode: "bogus"}')
    code, _, err = run_cli(["listen", "--zenoh", str(tmp_path / "z.json5"), "--duration", "1"])
    assert code == EXIT_CONFIG and "bogus" in one_line(err, "listen")


# ---------------------------------------------------------------------------------------------------------------
# the same as real processes: here a traceback would be seen


def test_a_sample_as_real_processes(tmp_path, tum):
    bogus = _config(tmp_path, {"zenoh": {"mode": "bogus"}})
    (tmp_path / "pictures").mkdir()
    cases = [
        (["check-config", str(bogus)], EXIT_CONFIG),
        (["check-config", str(tmp_path / "nope.yaml")], EXIT_NOINPUT),
        (["plot", str(tum), "-o", str(tmp_path / "pictures")], EXIT_CANTCREAT),
        (["replay", str(tmp_path / "no-rec"), "--out", str(tmp_path / LONG_NAME)], EXIT_CANTCREAT),
        (["listen", "--connect", "bogus"], EXIT_USAGE),
    ]
    for argv, code in cases:
        proc = subprocess.run([sys.executable, "-m", "robotd.cli", *argv], capture_output=True, text=True, timeout=120)
        assert proc.returncode == code, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr
        one_line(proc.stderr, argv[0])
