import subprocess
import sys
from pathlib import Path

import pytest

from robotd.config import load, parse
from robotd.errors import EXIT_CONFIG, ConfigError
from robotd.estimator.params import FusionParams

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


@pytest.mark.parametrize(("n", "ok"), [(3, False), (4, True), (5, True), (6, False), (8, True), (12, True), (14, True)])
def test_distortion_takes_the_lengths_opencv_takes(n, ok):
    doc = {"camera": {"calibration": {"distortion": [0.0] * n}}}
    if ok:
        assert len(parse(doc).camera.calibration.distortion) == n
    else:
        with pytest.raises(ConfigError, match=r"'camera\.calibration\.distortion': OpenCV takes 4, 5, 8, 12 or 14"):
            parse(doc, "cfg.yaml")


def test_the_replay_camera_needs_its_recording():
    with pytest.raises(ConfigError, match=r"camera\.recording"):
        parse({"camera": {"driver": "replay"}})
    assert parse({"camera": {"driver": "replay", "recording": "/rec"}}).camera.recording == "/rec"


def test_a_missing_config_file_is_66_not_78(tmp_path):
    from robotd.errors import EXIT_NOINPUT

    with pytest.raises(ConfigError) as e:
        load(tmp_path / "nope.yaml")
    assert e.value.exit_code == EXIT_NOINPUT and "nope.yaml: no such configuration file" in str(e.value)


def test_loading_the_config_imports_neither_opencv_nor_zenoh():
    code = "import robotd.config, sys; assert not {'cv2', 'zenoh'} & set(sys.modules), sys.modules.keys()"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize(
    ("imu", "extra", "message"),
    [
        ({"driver": "sim"}, {}, "imu.driver 'sim' needs camera.driver 'sim'"),
        ({"driver": "replay"}, {}, "imu.driver 'replay' needs camera.driver 'replay'"),
        ({"driver": "serial"}, {}, "imu.driver 'serial' needs encoder.driver 'serial'"),
        (
            {"driver": "i2c"},
            {"camera": {"driver": "replay", "recording": "r"}, "encoder": {"driver": "replay"}},
            "the recording's clock is not the live IMU's",
        ),
    ],
)
def test_an_imu_driver_needs_the_drivers_it_shares_a_clock_or_a_port_with(imu, extra, message):
    with pytest.raises(ConfigError, match=message):
        parse({"imu": imu, **extra})
    assert parse({"imu": {"driver": "none"}, **extra}).imu.driver == "none"


def test_the_camera_defaults_are_what_the_stock_ov5647_driver_delivers():
    # The 640×480 sensor mode at its maximum: picamera2 reports 58.92 fps for it with the stock kernel.
    assert parse({}).camera.fps == load(REPO / "config.yaml").camera.fps == 58.92
    assert tuple(load(REPO / "config.yaml").camera.sensor_size) == (640, 480)  # the shipped config names the mode
    # ...but a config that does not leaves it to libcamera: an output larger than 640×480 must not be upscaled
    assert parse({}).camera.sensor_size is None


def test_the_gyro_calibration_is_the_fusions_starting_point_and_has_one_home():
    cfg = parse({"imu": {"gyro_bias_rps": -0.004, "gyro_scale": 1.02, "latency_s": 0.005},
                 "estimator": {"fusion": {"flow_walk_m": 0.0002}}})  # fmt: skip
    built = cfg.fusion_params()  # what the daemon and replay build their fusion from
    assert (built.gyro_bias_rps, built.gyro_scale, built.gyro_latency_s, built.flow_walk_m) == (
        -0.004, 1.02, 0.005, 0.0002)  # fmt: skip
    default = parse({}).fusion_params()
    assert (default.gyro_bias_rps, default.gyro_scale, default.gyro_latency_s) == (0.0, 1.0, 0.0)
    dump = cfg.model_dump(mode="json")  # the effective config (check-config, status) names them under imu only
    assert "gyro_scale" not in dump["estimator"]["fusion"] and dump["imu"]["gyro_scale"] == 1.02
    assert "gyro_latency_s" not in dump["estimator"]["fusion"] and dump["imu"]["latency_s"] == 0.005
    assert parse(dump) == cfg
    not_here = r"imu\.gyro_bias_rps, imu\.gyro_scale and imu\.latency_s, not here"
    with pytest.raises(ConfigError, match=not_here):
        parse({"estimator": {"fusion": {"gyro_scale": 1.02}}})
    with pytest.raises(ConfigError, match=not_here):
        parse({"estimator": {"fusion": {"gyro_latency_s": 0.005}}})
    with pytest.raises(ConfigError, match=not_here):
        parse({"estimator": {"fusion": FusionParams(gyro_scale=1.02)}})  # a section built in code, too
    assert parse({"estimator": {"fusion": FusionParams(flow_walk_m=0.0002)}}).fusion_params().flow_walk_m == 0.0002


def test_the_encoder_s_latency_has_one_home_and_reaches_the_fusion():
    cfg = parse({"encoder": {"driver": "serial", "latency_s": 0.012}})
    assert cfg.fusion_params().encoder_latency_s == 0.012 and parse({}).fusion_params().encoder_latency_s == 0.0
    dump = cfg.model_dump(mode="json")
    assert "encoder_latency_s" not in dump["estimator"]["fusion"] and dump["encoder"]["latency_s"] == 0.012
    assert parse(dump) == cfg
    with pytest.raises(ConfigError, match=r"encoder\.latency_s, not here"):
        parse({"estimator": {"fusion": {"encoder_latency_s": 0.012}}})
    with pytest.raises(ConfigError, match="latency_s"):
        parse({"encoder": {"latency_s": 0.2}})  # a fifth of a second is not a link: another clock
    with pytest.raises(ConfigError, match=r"'imu\.gyro_scale'"):
        parse({"imu": {"gyro_scale": 3.0}})


ROS_TOPICS = [("/odom", True), ("odom", True), ("/robot1/odom", True), ("a//b", False), ("odom/", False),
              ("/odom/", False), ("1odom", False), ("", False)]  # fmt: skip


@pytest.mark.parametrize(("topic", "ok"), ROS_TOPICS)
def test_ros2_topics_are_names_rcl_accepts(topic, ok):
    # zenoh refuses a key with an empty chunk at start, so `a//b` would stop the daemon instead of exiting 78
    if ok:
        parse({"ros2": {"odom_topic": topic, "tf_topic": topic, "imu_topic": topic}})
    else:
        with pytest.raises(ConfigError, match=r"ros2\.odom_topic"):
            parse({"ros2": {"odom_topic": topic}})


@pytest.mark.parametrize("estimator", ["ksigma", None, [1], {"fusion": 3}])
def test_a_broken_estimator_section_is_refused_beside_a_gyro_calibration(estimator):
    # imu.gyro_* beside it must not paper over a bad section
    with pytest.raises(ConfigError, match="estimator"):
        parse({"imu": {"gyro_scale": 1.0}, "estimator": estimator})
