"""Shared fixtures: small simulated recordings, rendered once per test session."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest

from robotd.sim.simulate import SimSpec, simulate

cv2.setNumThreads(1)


@pytest.fixture(scope="session")
def short_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short, fast straight drive at 320×240 with every effect on."""
    out = tmp_path_factory.mktemp("rec") / "short"
    spec = SimSpec("straight-1m", textures=("brick",), seed=5, speed_scale=2.0)
    simulate(out, spec.with_all_effects())
    return out


@pytest.fixture(scope="session")
def circle_drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "circle"
    spec = SimSpec("circle", textures=("moon",), seed=6, speed_scale=2.0)
    simulate(out, spec.with_all_effects())
    return out
