"""robotd/offline/config_edit.py: values set by dotted key, everything else in the file kept byte for byte."""

import os
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from robotd.config import load
from robotd.errors import ConfigError, ConfigMissing, OutputError
from robotd.offline.config_edit import check_can_set, set_values, updated_text

REPO_CONFIG = Path(__file__).resolve().parent.parent / "config.yaml"


def _changed_lines(before: str, after: str) -> list[tuple[str, str]]:
    a, b = before.splitlines(), after.splitlines()
    assert len(a) == len(b), "no line may be added or lost when every key exists"
    return [(x, y) for x, y in zip(a, b, strict=True) if x != y]


def test_the_shipped_config_keeps_every_comment_and_only_the_values_change(tmp_path):
    path = tmp_path / "config.yaml"
    path.write_text(REPO_CONFIG.read_text())
    distortion = [-0.3, 0.1, 0.0, 0.0, 1e-5]
    set_values(path, {"camera.calibration.intrinsics.fx": 318.25, "camera.calibration.distortion": distortion,
                      "encoder.wheel_diameter_m": 0.05813, "camera.calibration.mount.height_m": 0.1987})  # fmt: skip
    changed = _changed_lines(REPO_CONFIG.read_text(), path.read_text())
    assert len(changed) == 4  # intrinsics, distortion and mount are flow mappings on one line each
    for old, new in changed:
        if "#" in old:  # the comment is still there, in its column
            assert new[new.index("#") :] == old[old.index("#") :]
            assert new.index("#") == old.index("#")
    cfg = load(path)
    assert cfg.camera.calibration.intrinsics.fx == 318.25
    assert cfg.camera.calibration.intrinsics.fy == 317.4  # its neighbour in the flow mapping untouched
    assert cfg.camera.calibration.distortion == distortion  # 1e-05 read back as a number
    assert cfg.encoder.wheel_diameter_m == 0.05813
    assert cfg.camera.calibration.mount.height_m == 0.1987


def test_missing_keys_and_sections_are_added_block_or_flow():
    text = "robot_id: r   # name\ncamera:\n  fps: 50.0  # slow\nimu: {driver: none}\n"
    out = updated_text(text, {"camera.calibration.mount.height_m": 0.19, "imu.rate_hz": 100.0,
                              "encoder.wheel_diameter_m": 0.06})  # fmt: skip
    doc = yaml.safe_load(out)
    assert doc["camera"] == {"fps": 50.0, "calibration": {"mount": {"height_m": 0.19}}}
    assert doc["imu"] == {"driver": "none", "rate_hz": 100.0}
    assert doc["encoder"] == {"wheel_diameter_m": 0.06}
    assert out.startswith("robot_id: r   # name\ncamera:\n  fps: 50.0  # slow\n")
    assert updated_text("", {"camera.fps": 30.0}) == "camera:\n  fps: 30.0\n"


def test_a_result_that_is_not_a_valid_config_is_refused_and_nothing_is_written(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("camera:\n  fps: 50.0\n")
    with pytest.raises(ConfigError, match=r"camera\.fps"):
        set_values(path, {"camera.fps": -1.0})
    with pytest.raises(ConfigError, match="unknown key"):
        set_values(path, {"camera.no_such_key": 1.0})
    with pytest.raises(ConfigError, match="not a mapping"):
        set_values(path, {"camera.fps.x": 1.0})
    assert path.read_text() == "camera:\n  fps: 50.0\n"


def test_check_can_set_fails_before_long_work(tmp_path):
    with pytest.raises(ConfigMissing):
        check_can_set(tmp_path / "absent.yaml", ["camera.fps"])
    path = tmp_path / "c.yaml"
    path.write_text("camera:\n  fps: 50.0\n")
    check_can_set(path, ["camera.fps", "encoder.wheel_diameter_m"])  # the second is not in the file: added
    with pytest.raises(ConfigError, match="no such setting"):
        check_can_set(path, ["camera.warp_drive"])
    if os.geteuid() != 0:  # root may write anything
        path.chmod(0o444)
        with pytest.raises(OutputError):
            check_can_set(path, ["camera.fps"])


def test_the_file_keeps_its_permissions(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("camera:\n  fps: 50.0\n")
    path.chmod(0o640)
    set_values(path, {"camera.fps": 58.9})
    assert path.stat().st_mode & 0o777 == 0o640
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


@settings(max_examples=60, deadline=None)
@given(st.floats(min_value=1e-9, max_value=1e4, allow_nan=False), st.booleans())
def test_any_positive_float_reads_back_as_written_to_seven_digits(v, flow):
    text = "camera:\n  calibration: {mount: {height_m: 0.2}}\n" if flow else "camera:\n  calibration:\n" \
        "    mount:\n      height_m: 0.2   # metres\n"  # fmt: skip
    out = updated_text(text, {"camera.calibration.mount.height_m": v})
    got = yaml.safe_load(out)["camera"]["calibration"]["mount"]["height_m"]
    assert got == pytest.approx(v, rel=1e-6)


def test_block_sequences_empty_values_and_trailing_comments():
    text = ("camera:\n  calibration:\n    distortion:\n      - 0.1\n      - 0.0\n      - 0.0\n      - 0.0\n"
            "    # the readout, measured\n    readout_s: 0.0\nimu:\n  gyro_scale:\n")  # fmt: skip
    out = updated_text(text, {"camera.calibration.distortion": [0.2, 0.1, 0.0, 0.0, 0.0], "imu.gyro_scale": 1.01})
    assert "    # the readout, measured\n    readout_s: 0.0\n" in out  # the comment after the list stays, on its line
    doc = yaml.safe_load(out)
    assert doc["camera"]["calibration"]["distortion"] == [0.2, 0.1, 0.0, 0.0, 0.0]
    assert doc["imu"]["gyro_scale"] == 1.01
