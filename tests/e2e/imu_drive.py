"""A short simulated drive with an IMU (imu.csv, 200 Hz), shared by the IMU tests in and out of tests/e2e.

Rendered once per test session: each module declares its own session fixture calling imu_drive_path(), and
the first one renders into the session's base temp directory where the others find it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from robotd.sim.imu import ImuSpec
from robotd.sim.simulate import SimSpec, simulate

# 1 m straight at 4.5× the scenario's speed: 1.94 s of drive, 229 frames at 320×240, every effect on.
IMU_DRIVE = SimSpec("straight-1m", textures=("brick",), seed=11, speed_scale=4.5, imu=ImuSpec()).with_all_effects()


def imu_drive_path(factory: pytest.TempPathFactory) -> Path:
    out = factory.getbasetemp() / "imu-drive" / "rec"
    if not (out / "recording.yaml").exists() or not (out / "truth.tum").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        simulate(out, IMU_DRIVE)
    return out
