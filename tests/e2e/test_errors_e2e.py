"""The daemon's own start-up errors as a person meets them: `robotd run` as a real process, one line on stderr
and the exit code of the README's table; check-config says the same about the same file."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import ROBOT_WHEEL
from robotd.loopback import free_port, loopback_config

pytestmark = pytest.mark.e2e
ROBOTD = [sys.executable, "-m", "robotd.cli", "--log-level", "warning"]  # lifecycle lines off: only the error


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "rec"
    cam = CameraModel(16, 12, Intrinsics(20.0, 20.0, 7.5, 5.5), Mount())
    with recording.RecordingWriter(out, cam, 120.0, encoder=ROBOT_WHEEL) as w:
        for i in range(6):
            w.add_frame(np.full((12, 16), 10 * i, np.uint8), 1_000_000 + i * 8_333_333)
            w.add_encoder(1_000_000 + i * 8_333_333, i)
    return out


def _run(tmp_path: Path, rec: Path, zenoh: dict) -> tuple[subprocess.CompletedProcess, subprocess.CompletedProcess]:
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "e", "encoder": {"driver": "replay"}, "control": {"socket": None},
                                   "zenoh": zenoh}))  # fmt: skip
    run = subprocess.run([*ROBOTD, "run", "--config", str(cfg), "--replay", str(rec)], capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    check = subprocess.run([*ROBOTD, "check-config", str(cfg)], capture_output=True, text=True, timeout=120)
    return run, check


def _one_line(stderr: str, command: str) -> None:
    assert stderr.count("\n") == 1 and stderr.startswith(f"robotd {command}: "), stderr
    assert "Traceback" not in stderr and ".rs:" not in stderr and "Json5Err" not in stderr, stderr


def test_a_zenoh_section_zenoh_refuses_is_78_for_run_and_check_config_alike(tmp_path, tiny_recording):
    run, check = _run(tmp_path, tiny_recording, {"mode": "bogus"})
    assert run.returncode == check.returncode == 78
    _one_line(run.stderr, "run")
    _one_line(check.stderr, "check-config")
    assert "unknown variant `bogus`" in run.stderr and "unknown variant `bogus`" in check.stderr


def test_a_router_that_is_not_there_is_69_not_a_config_error(tmp_path, tiny_recording):
    """69 is retried by the unit (Restart=on-failure); 78 would not be (RestartPreventExitStatus=78)."""
    run, check = _run(tmp_path, tiny_recording, loopback_config(mode="client", connect=free_port()))
    assert check.returncode == 0, check.stderr  # the section is valid: nobody is listening, that is all
    assert run.returncode == 69
    _one_line(run.stderr, "run")
    assert "Unable to connect" in run.stderr
