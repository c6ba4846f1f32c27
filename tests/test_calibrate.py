"""Calibration recovers a known camera height and mount yaw from a straight drive, and writes them back."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from robotd.config import load
from robotd.errors import ConfigError
from robotd.offline.calibrate import calibrate, write_into_config
from robotd.sim.simulate import SimSpec, simulate

TRUE_HEIGHT, TRUE_YAW_DEG = 0.21, 2.0


@pytest.fixture(scope="module")
def miscalibrated_drive(tmp_path_factory) -> Path:
    """A 3 m straight drive whose recording.yaml claims 0.20 m and 0° while the camera sat at 0.21 m and 2°."""
    out = tmp_path_factory.mktemp("cal") / "rec"
    spec = SimSpec("straight-3m", textures=("brick",), seed=21, speed_scale=1.5, camera_height_m=TRUE_HEIGHT,
                   mount_yaw_deg=TRUE_YAW_DEG).with_all_effects()  # fmt: skip
    simulate(out, spec)
    meta = yaml.safe_load((out / "recording.yaml").read_text())
    meta["camera"]["mount"].update(height_m=0.20, yaw_rad=0.0)
    (out / "recording.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    return out


@pytest.mark.parametrize("reference", ["distance", "encoder"])
def test_calibration_recovers_height_to_1pct_and_yaw_to_0_2_deg(miscalibrated_drive, reference):
    if reference == "distance":
        r = calibrate(miscalibrated_drive, distance_m=3.0)
    else:
        r = calibrate(miscalibrated_drive, use_encoder=True)
    assert r["height_m"] == pytest.approx(TRUE_HEIGHT, rel=0.01)
    assert math.degrees(r["mount_yaw_rad"]) == pytest.approx(TRUE_YAW_DEG, abs=0.2)
    assert 0 < r["height_std_m"] < 0.01 and 0 < r["mount_yaw_std_rad"] < math.radians(0.5)


def test_write_keeps_comments_and_validates(tmp_path):
    repo_cfg = Path(__file__).resolve().parent.parent / "config.yaml"
    cfg = tmp_path / "config.yaml"
    cfg.write_text(repo_cfg.read_text())
    write_into_config(cfg, 0.2137, 0.0123)
    text = cfg.read_text()
    assert "# robotd configuration" in text and "# rolling-shutter readout" in text
    mount = load(cfg).camera.calibration.mount
    assert mount.height_m == pytest.approx(0.2137) and mount.yaw_rad == pytest.approx(0.0123)
    assert text.count("\n") == repo_cfg.read_text().count("\n")  # nothing else moved
    bare = tmp_path / "bare.yaml"
    bare.write_text("robot_id: r\n")
    with pytest.raises(ConfigError, match="no camera section"):
        write_into_config(bare, 0.2, 0.0)


def test_calibrate_cli(miscalibrated_drive, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text((Path(__file__).resolve().parent.parent / "config.yaml").read_text())
    out = subprocess.run([sys.executable, "-m", "robotd.cli", "calibrate", str(miscalibrated_drive), "--encoder",
                          "--write", str(cfg)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert load(cfg).camera.calibration.mount.height_m == pytest.approx(r["height_m"], abs=1e-5)
    both = subprocess.run([sys.executable, "-m", "robotd.cli", "calibrate", str(miscalibrated_drive)],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert both.returncode == 64
