"""Shared fixtures: small simulated recordings, rendered once per test session."""

from __future__ import annotations

import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotd import recording
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import ROBOT_WHEEL
from robotd.sim.simulate import SimSpec, simulate

cv2.setNumThreads(1)


def _rendered(factory: pytest.TempPathFactory, name: str, spec: SimSpec) -> Path:
    out = factory.mktemp("rec") / name
    simulate(out, spec.with_all_effects())
    return out


@pytest.fixture(scope="session")
def short_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short, fast straight drive at 320×240 with every effect on."""
    return _rendered(tmp_path_factory, "short", SimSpec("straight-1m", textures=("brick",), seed=5, speed_scale=2.0))


@pytest.fixture(scope="session")
def circle_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper's hard case, a 0.4 m circle, twice as fast, every effect on."""
    return _rendered(tmp_path_factory, "circle", SimSpec("circle", textures=("moon",), seed=6, speed_scale=2.0))


@pytest.fixture
def notify_socket(tmp_path: Path):
    """systemd's end of sd_notify: (path for NOTIFY_SOCKET, the bound datagram socket)."""
    path = str(tmp_path / "notify.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(path)
    yield path, server
    server.close()


@pytest.fixture(scope="session")
def tiny_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six 16×12 frames of noise with an encoder: for the format's and the CLI's error paths."""
    out = tmp_path_factory.mktemp("tiny") / "rec"
    cam = CameraModel(16, 12, Intrinsics(20.0, 20.0, 7.5, 5.5), Mount())
    with recording.RecordingWriter(out, cam, 120.0, encoder=ROBOT_WHEEL) as w:
        rng = np.random.default_rng(0)
        for i in range(6):
            w.add_frame(rng.integers(0, 255, (12, 16), dtype=np.uint8), 1_000_000 + i * 8_333_333)
            w.add_encoder(1_000_000 + i * 8_333_333, i)
    return out
