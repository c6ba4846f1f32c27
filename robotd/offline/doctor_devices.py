"""`robotd doctor`'s IMU and encoder checks: the chip answers, readings come, the gyro's bias at rest, the
encoder's codes are valid and change when the wheel turns."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from robotd.config import Config
from robotd.offline.doctor_report import FAIL, PASS, SKIP, WARN, Report, say

BIAS_WARN_DPS = 3.0  # a MEMS gyro's typical bias at power-on is 0.1-3 °/s
BIAS_MIN_SAMPLES = 100
INVALID_SHARE_MAX = 0.01  # invalid encoder codes tolerated (a contact bouncing between two codes)


class Watch:
    """A device's readings from start() on (once: a driver's thread starts only once), each kept with the time it
    arrived, so that one window of a device that runs longer (a serial encoder feeding the IMU) can be taken."""

    def __init__(self, device: Any) -> None:
        self.device = device
        self._got: list[tuple[float, Any]] = []
        self._lock = threading.Lock()
        self._started = False

    def start(self) -> None:
        if not self._started:
            self._started = True
            self.device.start(self._keep)

    def _keep(self, sample: Any) -> None:
        with self._lock:
            self._got.append((time.monotonic(), sample))

    def window(self, seconds: float) -> list[Any]:
        """The readings that arrive over the next `seconds`."""
        t0 = time.monotonic()
        self.start()
        time.sleep(seconds)
        with self._lock:
            return [s for t, s in self._got if t >= t0]

    def close(self) -> None:
        self.device.close()


def check_imu(report: Report, cfg: Config, imu: Any, seconds: float, failed: bool,
              feeder: Watch | None = None) -> None:  # fmt: skip
    """`feeder`: the serial encoder whose port carries the IMU's lines, started with it."""
    driver = cfg.imu.driver
    names = ("IMU answers WHO_AM_I", "IMU readings", "IMU bias at rest")
    if failed or imu is None:
        why = "the IMU did not open" if failed else (
            "imu.driver: none" if driver == "none" else "the recording has no imu.csv")  # fmt: skip
        for name in names[1:] if failed else names:
            report.add(name, SKIP, f"skipped: {why}")
        return
    chip = getattr(imu, "chip", None)
    if chip is not None:
        report.add(names[0], PASS, f"{chip} at 0x{imu.address:02X} on {imu.device}")
    else:
        report.add(names[0], SKIP, f"skipped: imu.driver: {driver} has no chip to ask")
    live = driver in ("i2c", "serial")
    if live:
        report.ask(f"keep the robot still for {seconds:g} s (the gyro's bias at rest)")
    try:
        if feeder is not None:
            feeder.start()
        samples = Watch(imu).window(seconds)
        problem = imu.problem
    except Exception as e:
        report.add(names[1], FAIL, say(e))
        report.add(names[2], SKIP, "skipped: no readings")
        return
    finally:
        report.release("IMU", imu.close)
    if not samples:
        report.add(names[1], FAIL, f"no readings in {seconds:g} s" + (f": {problem}" if problem else ""),
                   "check the IMU's wiring and power (docs/imu.md)")  # fmt: skip
        report.add(names[2], SKIP, "skipped: no readings")
        return
    span_s = (samples[-1].t_ns - samples[0].t_ns) / 1e9
    rate = (len(samples) - 1) / span_s if span_s > 0 else float("nan")
    report.add(names[1], PASS if problem is None else FAIL, f"{len(samples)}, {rate:.0f}/s by their timestamps"
               + (f"; {problem}" if problem else ""), "" if problem is None else "docs/imu.md, faults")  # fmt: skip
    mean_dps = np.degrees(np.mean(np.array([s.gyro for s in samples], dtype=np.float64), axis=0))
    axes = f"x {mean_dps[0]:+.2f}, y {mean_dps[1]:+.2f}, z {mean_dps[2]:+.2f} °/s over {len(samples)} readings"
    if not live:
        report.add(names[2], SKIP, f"skipped: the {driver} robot is driving (mean rate {axes})")
    elif len(samples) < BIAS_MIN_SAMPLES:
        report.add(names[2], WARN, f"only {len(samples)} readings ({axes})", "run doctor with a longer --seconds")
    elif np.max(np.abs(mean_dps)) > BIAS_WARN_DPS:
        report.add(names[2], WARN, f"{axes}: over the typical {BIAS_WARN_DPS:g} °/s",
                   "the robot moved, or the chip is poor: keep it still and run again; the daemon learns the "
                   "bias at standstill, `robotd calibrate --imu` measures it")  # fmt: skip
    else:
        report.add(names[2], PASS, axes)


def check_encoder_stamps(report: Report, cfg: Config, device: Any) -> None:
    """How late the encoder's samples are stamped, as configured: a serial line's are stamped on arrival, after its
    transmission and the USB adapter's buffering, and a latency left at 0 lets the flow's scale learn wrong
    (docs/calibration.md, "The encoder's latency")."""
    e, name = cfg.encoder, "encoder stamps"
    if e.driver == "gpio":
        report.add(name, PASS, "read and stamped by robotd itself")
        return
    if e.driver != "serial":
        report.add(name, SKIP, f"skipped: encoder.driver: {e.driver}")
        return
    low_latency = getattr(device, "low_latency", False)
    mode = ("the port did not open" if low_latency is None else "low-latency mode on" if low_latency
            else "the port has no low-latency mode (a USB adapter may hold lines up to 16 ms)")  # fmt: skip
    if e.latency_s == 0.0:
        report.add(name, WARN, f"encoder.latency_s is 0 ({mode})",
                   "record a straight drive and run `robotd calibrate REC --distance M --write CONFIG`: it measures "
                   "the line's latency")  # fmt: skip
    else:
        report.add(name, PASS, f"encoder.latency_s {1e3 * e.latency_s:.1f} ms ({mode})")


def check_encoder(report: Report, cfg: Config, encoder: Watch | None, seconds: float, failed: bool) -> None:
    e = cfg.encoder
    names = ("encoder codes valid", "encoder turns")
    if failed or encoder is None:
        why = "the encoder did not open" if failed else (
            "encoder.driver: none" if e.driver == "none" else "the recording has no encoder.csv")  # fmt: skip
        for name in (*names, "encoder stamps"):
            report.add(name, SKIP, f"skipped: {why}")
        return
    try:
        _check_encoder_readings(report, cfg, encoder, seconds, names)
    finally:
        check_encoder_stamps(report, cfg, encoder.device)


def _check_encoder_readings(report: Report, cfg: Config, encoder: Watch, seconds: float,
                            names: tuple[str, str]) -> None:  # fmt: skip
    e = cfg.encoder
    live = e.driver in ("gpio", "serial")
    if live:
        report.ask(f"turn the wheel by hand now, for {seconds:g} s")
    try:
        stats = encoder.device.stats
        bad_before = stats.invalid + stats.bad_lines
        samples = encoder.window(seconds)
        bad, problem = stats.invalid + stats.bad_lines - bad_before, encoder.device.problem
    except Exception as ex:
        report.add(names[0], FAIL, say(ex))
        report.add(names[1], SKIP, "skipped: no readings")
        return
    finally:
        report.release("encoder", encoder.close)
    where = {"gpio": f"the 8 wires on encoder.pins {e.pins}",
             "serial": f"the microcontroller on {e.port}"}.get(e.driver, "the recording")  # fmt: skip
    if not samples:
        report.add(names[0], FAIL, f"no readings in {seconds:g} s" + (f": {problem}" if problem else ""),
                   f"check {where}")  # fmt: skip
        report.add(names[1], SKIP, "skipped: no readings")
        return
    if bad > INVALID_SHARE_MAX * (len(samples) + bad):
        report.add(names[0], FAIL, f"{bad} invalid of {len(samples) + bad} readings",
                   f"check {where}: a wire off or in the wrong order reads codes the ACE-128 never gives")  # fmt: skip
    else:
        report.add(names[0], PASS, f"{len(samples)} readings, {bad} invalid")
    from robotd.estimator.wheel import WheelOdometer

    odo = WheelOdometer(e.wheel)
    counts = 0
    for s in samples:
        before = odo.count
        counts += abs(odo.update(s.position) - before)
    if counts > 0:
        report.add(names[1], PASS, f"{counts} counts ({counts * e.wheel.metres_per_count * 100:.1f} cm of wheel) "
                   f"in {seconds:g} s")  # fmt: skip
    else:
        report.add(names[1], FAIL, f"stayed at position {samples[0].position} for {seconds:g} s",
                   ("turn the wheel by hand while doctor watches; if it turned, " if live else "")
                   + "the encoder is stuck or its shaft coupling loose")  # fmt: skip


def check_live_devices(report: Report, cfg: Config, seconds: float) -> None:
    """The IMU and the encoder on the robot's own wiring, opened apart from a camera that did not build; the
    simulated and replayed ones share the camera's drive or recording, and wait for it."""
    from robotd.daemon.drivers import open_live_encoder, open_live_imu

    imu = encoder = None
    imu_failed = encoder_failed = False
    if cfg.imu.driver in ("i2c", "serial"):
        try:
            imu = open_live_imu(cfg)
        except Exception as e:
            report.add("IMU answers WHO_AM_I", FAIL, say(e))
            imu_failed = True
    if cfg.encoder.driver in ("gpio", "serial"):
        try:
            encoder = open_live_encoder(cfg, imu)
        except Exception as e:
            report.add("encoder opens", FAIL, say(e))
            encoder_failed = True
    watch = Watch(encoder) if encoder is not None else None
    try:
        if imu is not None or imu_failed or cfg.imu.driver == "none":
            check_imu(report, cfg, imu, seconds, imu_failed, feeder=watch if cfg.imu.driver == "serial" else None)
        else:
            for name in ("IMU answers WHO_AM_I", "IMU readings", "IMU bias at rest"):
                report.add(name, SKIP, f"skipped: imu.driver: {cfg.imu.driver} waits for the camera")
        if encoder is not None or encoder_failed or cfg.encoder.driver == "none":
            check_encoder(report, cfg, watch, seconds, encoder_failed)
        else:
            for name in ("encoder codes valid", "encoder turns", "encoder stamps"):
                report.add(name, SKIP, f"skipped: encoder.driver: {cfg.encoder.driver} waits for the camera")
    finally:
        for what, device in (("encoder", encoder), ("IMU", imu)):
            if device is not None:
                report.release(what, device.close)
