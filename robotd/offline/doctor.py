"""`robotd doctor`: every configured device opened in turn through the daemon's own drivers, one line per check.

Each line starts with a mark: ✔ passed, ✘ failed (followed by what to do), ! a warning that does not fail, – not
applicable to the configured drivers (skipped). The exit status is 0 when nothing failed, 69 (EX_UNAVAILABLE:
something needed is not there) when a check failed, 78 for an invalid configuration and 66 for a missing one, as
`check-config`. docs/doctor.md describes each check and what to do about each failure.

The devices come from robotd.daemon.drivers.build_drivers, as `robotd run` gets them; a device that will not build
is reported and replaced by its harmless stand-in (the LED on mock pins, no encoder, no IMU) so that the others are
still checked. The checks themselves are in doctor_camera (camera, LED, focus), doctor_devices (IMU, encoder) and
doctor_system (Zenoh, the control socket, the unit's user and groups).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, TextIO

from robotd.config import Config
from robotd.errors import EXIT_OK, EXIT_UNAVAILABLE, ConfigError, RecordingError
from robotd.offline.doctor_camera import CAMERA_CHECKS, camera_todo, check_camera
from robotd.offline.doctor_devices import Watch, check_encoder, check_imu, check_live_devices
from robotd.offline.doctor_report import FAIL, PASS, SKIP, Report, say
from robotd.offline.doctor_system import Unit, check_control_socket, check_groups, check_zenoh


def _device_of(e: BaseException) -> str | None:
    """Which device a build_drivers error is about, from the config key its sentence starts with."""
    if isinstance(e, RecordingError):
        return "camera"
    text = str(e)
    for device in ("illuminator", "camera", "encoder", "imu"):
        if text.startswith(device):
            return device
    return None


def _with(cfg: Config, section: str, **values: Any) -> Config:
    d = cfg.model_dump()
    d[section].update(values)
    return Config.model_validate(d)


STAND_INS = {  # what replaces a device that will not build, so that the others can still be checked
    "illuminator": ("illuminator", {"mock": True}),
    "encoder": ("encoder", {"driver": "none"}),
    "imu": ("imu", {"driver": "none"}),
}


def build_devices(cfg: Config, report: Report, *, pin_factory: Any = None) -> tuple[Any, set[str]]:
    """build_drivers(cfg), each device that will not build reported (✘) and stood in for; (Drivers or None when
    the camera itself will not build, the devices that failed)."""
    from robotd.daemon.drivers import build_drivers

    failed: set[str] = set()
    names = {"illuminator": "LED opens", "camera": "camera opens", "encoder": "encoder opens",
             "imu": "IMU answers WHO_AM_I"}  # fmt: skip
    for _ in range(len(names)):
        try:
            return build_drivers(cfg, pin_factory=pin_factory), failed
        except Exception as e:
            device = _device_of(e) or "camera"
            # The drivers' sentences say what to do; a replayed camera's names only the path.
            todo = camera_todo(cfg) if device == "camera" and cfg.camera.driver == "replay" else ""
            report.add(names[device], FAIL, say(e), todo)
            failed.add(device)
            if device not in STAND_INS:
                return None, failed
            section, values = STAND_INS[device]
            cfg = _with(cfg, section, **values)
            if device == "encoder" and cfg.imu.driver == "serial":  # its $IMU lines come on the encoder's port
                cfg = _with(cfg, "imu", driver="none")
                failed.add("imu")
    return None, failed


# -- the whole round ----------------------------------------------------------------------------------------------
def run(config: str | Path, seconds: float, out: TextIO, *, unit: Unit | None = None,
        pin_factory: Any = None) -> int:  # fmt: skip
    """Every check in turn, one line each on `out`; the exit status."""
    from robotd.config import load

    report = Report(out)
    try:
        cfg = load(config)
    except ConfigError as e:
        report.add("config valid", FAIL, str(e), "fix it; `robotd check-config` says the same")
        return e.exit_code
    led = "on mock pins" if cfg.illuminator.mock else f"on GPIO {cfg.illuminator.pin}"
    report.add("config valid", PASS, f"{config} (camera {cfg.camera.driver}, encoder {cfg.encoder.driver}, "
               f"imu {cfg.imu.driver}, LED {led})")  # fmt: skip
    drivers, failed = build_devices(cfg, report, pin_factory=pin_factory)
    if "illuminator" not in failed:  # built first, so it opened even when the camera did not
        if not cfg.illuminator.mock:
            report.add("LED opens", PASS, f"GPIO {cfg.illuminator.pin}")
        elif cfg.camera.driver == "sim":  # the simulated floor is lit by the LED on the mock pins
            report.add("LED opens", PASS, f"GPIO {cfg.illuminator.pin} on gpiozero's mock pins")
        else:
            report.add("LED opens", SKIP, "skipped: illuminator.mock: true drives no LED")
    if drivers is None:
        for name in CAMERA_CHECKS:
            report.add(name, SKIP, "skipped: the camera's driver did not build")
        check_live_devices(report, cfg, seconds)
    else:
        with drivers:
            check_camera(report, cfg, drivers, seconds, "illuminator" in failed)
            wheel = Watch(drivers.encoder) if drivers.encoder is not None else None
            feeder = wheel if cfg.imu.driver == "serial" else None  # the IMU's lines come on the encoder's port
            check_imu(report, cfg, drivers.imu, seconds, "imu" in failed, feeder)
            check_encoder(report, cfg, wheel, seconds, "encoder" in failed)
    check_zenoh(report, cfg)
    unit = unit if unit is not None else Unit.read()
    check_control_socket(report, cfg, unit)
    check_groups(report, cfg, unit)
    bad = report.failed
    if bad:
        print(f"doctor: {len(bad)} of {len(report.checks)} checks failed: {', '.join(c.name for c in bad)}", file=out)
        return EXIT_UNAVAILABLE
    print(f"doctor: all {len(report.checks)} checks passed or do not apply; the robot is ready for "
          "`systemctl enable --now robotd`", file=out)  # fmt: skip
    return EXIT_OK


def main(args: Any) -> int:
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        from robotd.errors import UsageError

        raise UsageError(f"--seconds must be a positive number of seconds, not {args.seconds}")
    return run(args.config, args.seconds, sys.stdout)
