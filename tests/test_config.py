import subprocess
import sys
from pathlib import Path

import pytest

from robotd.config import load, parse
from robotd.errors import EXIT_CONFIG, ConfigError

REPO = Path(__file__).resolve().parent.parent


def test_repo_config_is_valid():
    cfg = load(REPO / "config.yaml")
    assert cfg.estimator.name == "keyframe"


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"estimator": {"nmae": "keyframe"}}, "unknown key 'estimator.nmae'"),
        ({"estimator": {"keyframe": {"window_px": 2}}}, "'estimator.keyframe.window_px'"),
        ({"robot_id": "bad id"}, "'robot_id'"),
        ([1, 2], "must be a YAML mapping"),
    ],
)
def test_invalid_config_names_the_key(doc, message):
    with pytest.raises(ConfigError) as e:
        parse(doc, "cfg.yaml")
    assert message in str(e.value)


def test_check_config_exits_78_with_one_line(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("estimator:\n  keyframe:\n    max_features: lots\n")
    out = subprocess.run([sys.executable, "-m", "robotd.cli", "check-config", str(bad)], capture_output=True, text=True)
    assert out.returncode == EXIT_CONFIG
    assert "Traceback" not in out.stderr and "max_features" in out.stderr and out.stderr.count("\n") == 1
    good = subprocess.run([sys.executable, "-m", "robotd.cli", "check-config", str(REPO / "config.yaml")],
                          capture_output=True, text=True)  # fmt: skip
    assert good.returncode == 0 and "max_features" in good.stdout
