"""Devices that cannot open meet the user as one sentence naming the config key, never a traceback.

gpiozero's own pin factories are used as they are: off a Raspberry Pi, with no factory chosen, gpiozero raises
BadPinFactory, exactly what `robotd run` on a laptop meets.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import yaml
from gpiozero import Device
from gpiozero.pins.mock import MockFactory, MockPWMPin

from robotd.config import parse
from robotd.daemon.drivers import build_drivers
from robotd.daemon.health import Counters, HealthReporter, LatencyWindow
from robotd.errors import EXIT_UNAVAILABLE, DeviceUnavailable

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_gpio(monkeypatch):
    """gpiozero as on a machine without GPIO: no factory chosen, none named in the environment."""
    monkeypatch.delenv("GPIOZERO_PIN_FACTORY", raising=False)
    saved = Device.pin_factory
    Device.pin_factory = None
    yield
    if Device.pin_factory is not None:
        Device.pin_factory.close()
    Device.pin_factory = saved


def one_line(e: pytest.ExceptionInfo) -> str:
    text = str(e.value)
    assert "\n" not in text and "Traceback" not in text
    assert e.value.exit_code == EXIT_UNAVAILABLE
    return text


def test_the_led_without_gpio_names_illuminator_mock(no_gpio, short_drive):
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "encoder": {"driver": "none"}})
    with pytest.raises(DeviceUnavailable) as e:
        build_drivers(cfg)
    text = one_line(e)
    assert text.startswith("illuminator:") and "illuminator.mock: true" in text and "BadPinFactory" in text


def test_the_gpio_encoder_without_gpio_names_encoder_driver_and_leaves_the_led_off(no_gpio, short_drive):
    factory = MockFactory(pin_class=MockPWMPin)
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "encoder": {"driver": "gpio"}})
    with pytest.raises(DeviceUnavailable) as e:
        build_drivers(cfg, pin_factory=factory)
    text = one_line(e)
    assert text.startswith("encoder.driver: gpio") and "serial, sim or none" in text
    pin = factory.pin(cfg.illuminator.pin)
    assert pin.state == 0.0 and pin.function == "input"  # the LED built before it was closed again (released)


def test_picamera2_not_installed_names_camera_driver_and_the_pi_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)  # as on any machine but Raspberry Pi OS
    cfg = parse({"illuminator": {"mock": True}, "encoder": {"driver": "none"}})
    with pytest.raises(DeviceUnavailable) as e:
        build_drivers(cfg)
    text = one_line(e)
    assert text.startswith("camera.driver: picamera2 is not installed") and "`pi` extra" in text


def test_an_absent_serial_port_is_logged_retried_and_degrades_health(short_drive, tmp_path, caplog):
    port = tmp_path / "ttyACM9"  # not there
    cfg = parse({"camera": {"driver": "replay", "recording": str(short_drive)}, "illuminator": {"mock": True},
                 "encoder": {"driver": "serial", "port": str(port)}})  # fmt: skip
    told = threading.Event()

    class Tell(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if "serial port" in record.getMessage():
                told.set()

    tell = Tell()
    logging.getLogger("robotd.hardware.encoder").addHandler(tell)
    try:
        with caplog.at_level(logging.WARNING, logger="robotd"), build_drivers(cfg) as drivers:
            enc = drivers.encoder
            assert enc is not None and drivers.fuse_wheel
            health = HealthReporter(robot_id="r", config={}, counters=Counters(), window=LatencyWindow(),
                                    nominal_fps=0.0, illuminator=drivers.illuminator, encoder=enc)  # fmt: skip
            enc.start(lambda sample: None)
            assert told.wait(30)
            h = health.health()
            assert h.state == "degraded" and h.reason.startswith(f"encoder: serial port {port} is not open")
            assert "No such file" in h.reason
    finally:
        logging.getLogger("robotd.hardware.encoder").removeHandler(tell)
    warnings = [r.getMessage() for r in caplog.records if "serial port" in r.getMessage()]
    assert len(warnings) == 1 and "encoder.port" in warnings[0]


def test_robotd_run_with_the_shipped_config_off_a_pi_is_one_line_and_exit_69(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "GPIOZERO_PIN_FACTORY"}
    out = subprocess.run([sys.executable, "-m", "robotd.cli", "run", "--config", str(REPO / "config.yaml")],
                         capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)  # fmt: skip
    assert out.returncode == EXIT_UNAVAILABLE, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("robotd run: illuminator:"), out.stderr
    assert "illuminator.mock: true" in lines[0]


def test_robotd_run_takes_log_level_after_the_command(tmp_path, short_drive):
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"illuminator": {"mock": True}, "encoder": {"driver": "gpio"},
                                   "camera": {"driver": "replay", "recording": str(short_drive)}}))  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k != "GPIOZERO_PIN_FACTORY"}
    out = subprocess.run([sys.executable, "-m", "robotd.cli", "run", "--log-level", "debug", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert out.returncode == EXIT_UNAVAILABLE, out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("robotd run: encoder.driver: gpio")
    assert "robotd.daemon.drivers DEBUG" in out.stderr  # debug shows the cause's traceback in the log, by choice
