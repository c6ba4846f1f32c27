"""The daemon's devices, chosen and built once from the config: the illuminator, the camera, the encoder, the
IMU.

build_drivers() is the only place that reads the drivers' config keys. A device the daemon cannot run
without and that cannot open here (no GPIO off a Raspberry Pi, picamera2 not installed) is one
DeviceUnavailable sentence naming the key to change; a device that may come back (a serial port that is
absent) is built anyway and reports its problem to health while it retries.
"""

from __future__ import annotations

import contextlib
import logging
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from robotd import recording
from robotd.config import OV5647_640X480_READOUT_S, Config
from robotd.errors import ConfigError, DeviceUnavailable
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.hardware.camera import Camera, Picamera2Camera, ReplayCamera
from robotd.hardware.encoder import Encoder, GpioAce128, ReplayEncoder, SerialAce128
from robotd.hardware.illuminator import PWM_BANDING_WARN, Illuminator, PwmIlluminator, worst_pwm_banding
from robotd.hardware.imu import Imu
from robotd.recording import ImuInfo, Recording

log = logging.getLogger(__name__)

T = TypeVar("T")


def camera_model_from_config(cfg: Config) -> CameraModel:
    c = cfg.camera.calibration
    i, m = c.intrinsics, c.mount
    return CameraModel(
        cfg.camera.width,
        cfg.camera.height,
        Intrinsics(i.fx, i.fy, i.cx, i.cy),
        Mount(m.x_m, m.y_m, m.height_m, m.pitch_rad, m.yaw_rad),
        tuple(c.distortion),
        c.readout_s,
    )


@dataclass
class Drivers:
    """The devices a Service runs, and what the rest of the daemon must know about them.

    camera_model is the calibration the frames need (a recording's or the simulator's own, else the config's);
    nominal_fps the frame rate asked of the camera (picamera2's: camera.fps clamped to its sensor mode's maximum);
    fuse_wheel says whether wheel samples will come, decided before the worker starts; imu_info is the IMU's
    rate and mount (a recording's or the simulator's own, else the config's imu section), None without an IMU.
    close() closes every device, in the reverse of the order they were built (the LED last, so it goes dark
    last of all).
    """

    illuminator: Illuminator
    camera: Camera
    camera_model: CameraModel
    nominal_fps: float
    encoder: Encoder | None = None
    fuse_wheel: bool = False
    pin_factory: Any = None  # the gpiozero pin factory the LED is on (MockFactory when mocked)
    imu: Imu | None = None
    imu_info: ImuInfo | None = None

    def close(self) -> None:
        for close in (self.encoder.close if self.encoder else None, self.imu.close if self.imu else None,
                      self.camera.close, self.illuminator.close):  # fmt: skip
            if close is not None:
                with contextlib.suppress(Exception):
                    close()

    def __enter__(self) -> Drivers:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def _quiet_gpiozero() -> Iterator[None]:
    """gpiozero warns once per pin factory it falls back from; the one sentence we raise says it all."""
    with warnings.catch_warnings():
        with contextlib.suppress(ImportError):
            from gpiozero.exc import PinFactoryFallback

            warnings.simplefilter("ignore", PinFactoryFallback)
        yield


def _open_gpio(what: str, remedy: str, make: Callable[[], T]) -> T:
    """make(), with any failure to reach the pins turned into one DeviceUnavailable sentence."""
    try:
        with _quiet_gpiozero():
            return make()
    except Exception as e:  # gpiozero's BadPinFactory, a pin in use, lgpio's own errors
        log.debug("%s", what, exc_info=True)
        raise DeviceUnavailable(f"{what} ({type(e).__name__}: {e}); {remedy}") from None


def load_replay(cfg: Config, replay: Path | Recording | None) -> Recording | None:
    """The recording --replay names (or camera.driver: replay), loaded once, before anything starts."""
    source = replay if replay is not None else (cfg.camera.recording if cfg.camera.driver == "replay" else None)
    if cfg.camera.driver == "replay" and source is None:
        raise ConfigError("camera.recording: the replay camera driver needs a recording (or use --replay)")
    if source is None or isinstance(source, Recording):
        return source
    return recording.load(source)


def _config_imu_info(cfg: Config) -> ImuInfo:
    m = cfg.imu
    return ImuInfo(m.rate_hz, m.mount.roll_rad, m.mount.pitch_rad, m.mount.yaw_rad)


def _open_i2c_imu(cfg: Config) -> Imu:
    """robotd.hardware.imu_i2c's I2cImu on imu.bus at imu.address (imported here: it needs smbus2). The driver
    names the key itself when the bus or the chip is not there; anything else it raises is put the same way."""
    m = cfg.imu
    where = f"/dev/i2c-{m.bus} at " + ("0x68-0x6B" if m.address is None else f"0x{m.address:02X}")
    try:
        from robotd.hardware.imu_i2c import I2cImu

        return I2cImu(m.bus, m.address, m.rate_hz, m.gyro_range_dps, m.accel_range_g)
    except DeviceUnavailable:
        raise
    except Exception as e:
        log.debug("imu.driver: i2c", exc_info=True)
        raise DeviceUnavailable(f"imu.driver: i2c cannot open an IMU on {where} ({type(e).__name__}: {e}); "
                                "check imu.bus and imu.address, or set imu.driver: none") from None  # fmt: skip


def _serial_imu() -> Imu:
    """The IMU whose $IMU lines come on the serial encoder's port (the encoder's thread feeds it)."""
    try:
        from robotd.hardware.imu import SerialImu  # type: ignore[attr-defined]
    except ImportError:
        try:
            from robotd.hardware.encoder import SerialImu  # type: ignore[attr-defined,no-redef]
        except ImportError:
            raise DeviceUnavailable("imu.driver: serial needs the SerialImu driver, which this robotd does not "
                                    "have; set imu.driver: none") from None  # fmt: skip
    return SerialImu()


def open_live_imu(cfg: Config) -> Imu:
    """The IMU on the robot's own wiring (imu.driver: i2c or serial), which needs no camera."""
    return _open_i2c_imu(cfg) if cfg.imu.driver == "i2c" else _serial_imu()


def open_live_encoder(cfg: Config, imu: Imu | None = None) -> Encoder:
    """The encoder on the robot's own wiring (encoder.driver: gpio or serial), which needs no camera; a serial
    encoder hands the $IMU lines on its port to `imu` (imu.driver: serial)."""
    e = cfg.encoder
    if e.driver == "gpio":
        return _open_gpio(
            "encoder.driver: gpio cannot read the ACE-128's pins",
            "on a machine that is not a Raspberry Pi set encoder.driver to serial, sim or none",
            lambda: GpioAce128(e.pins, poll_hz=e.poll_hz),
        )
    # Opened, and reopened, by its thread; the $IMU lines on the same port go to the IMU.
    if cfg.imu.driver == "serial" and imu is not None:
        return SerialAce128(e.port, baudrate=e.baudrate, imu=imu)  # type: ignore[call-arg]
    return SerialAce128(e.port, baudrate=e.baudrate)


def build_drivers(cfg: Config, *, replay: Path | Recording | None = None, pin_factory: Any = None) -> Drivers:
    """Builds the devices cfg names: the LED first (and off), then the camera, then the encoder and the IMU.

    --replay (replay) plays camera, encoder and IMU from the recording (those it has); camera.driver: replay
    alone plays only the camera, with whatever encoder.driver and imu.driver name (replay: the same
    recording's encoder.csv and imu.csv). pin_factory is gpiozero's for the LED; None takes gpiozero's default,
    or its MockFactory with --replay or illuminator.mock.
    """
    rec = load_replay(cfg, replay)
    wheel_from_recording = rec is not None and (replay is not None or cfg.encoder.driver == "replay")
    imu_from_recording = rec is not None and (replay is not None or cfg.imu.driver == "replay")
    if imu_from_recording and cfg.imu.driver == "replay" and rec is not None and rec.imu is None:
        raise ConfigError(f"imu.driver: 'replay' plays the recording's imu.csv, and {rec.path} has none "
                          "(set imu.driver: none)")  # fmt: skip
    with contextlib.ExitStack() as built:
        i = cfg.illuminator
        if pin_factory is None and (replay is not None or i.mock):
            from gpiozero.pins.mock import MockFactory, MockPWMPin

            pin_factory = MockFactory(pin_class=MockPWMPin)
        factory = pin_factory

        def led() -> PwmIlluminator:
            return PwmIlluminator(i.pin, band=i.band, max_duty=i.max_duty, start_duty=i.start_duty,
                                  frequency_hz=i.frequency_hz, pin_factory=factory)  # fmt: skip

        illuminator = _open_gpio(
            f"illuminator: cannot drive the LED on GPIO {i.pin}",
            "on a machine that is not a Raspberry Pi set illuminator.mock: true",
            led,
        )
        built.callback(illuminator.close)

        c = cfg.camera
        camera_model = camera_model_from_config(cfg)
        nominal_fps = c.fps
        replay_camera: ReplayCamera | None = None
        rig = None
        camera: Camera
        if rec is not None:
            camera_model, nominal_fps = rec.camera, rec.fps  # the recording's calibration, as `robotd replay`'s
            # Beside a live encoder the frames carry CLOCK_MONOTONIC, the clock of its samples.
            camera = replay_camera = ReplayCamera(rec.frames, rec.t_ns, loops=c.replay_loops,
                                                  monotonic=not wheel_from_recording)  # fmt: skip
        elif c.driver == "sim":
            from robotd.hardware.sim import SimRig
            from robotd.sim.simulate import SimSpec

            s = c.sim
            spec = SimSpec(s.scenario, c.width, c.height, c.fps, (s.texture,), s.seed, s.speed_scale)
            if cfg.imu.driver == "sim":  # the simulator's IMU at the config's rate and mount
                from dataclasses import replace

                from robotd.sim.imu import ImuSpec

                im = cfg.imu.mount
                mount_deg = (math.degrees(im.roll_rad), math.degrees(im.pitch_rad), math.degrees(im.yaw_rad))
                spec = replace(spec, imu=ImuSpec(rate_hz=cfg.imu.rate_hz, mount_deg=mount_deg))
            rig = SimRig(spec.with_all_effects() if s.all_effects else spec, faults=s.faults)
            camera_model = rig.camera_model  # the simulator's exact calibration
            camera = rig.camera(duty=lambda: illuminator.duty)  # the floor as bright as the LED makes it
        else:
            if not Picamera2Camera.installed():
                raise DeviceUnavailable(f"camera.driver: {Picamera2Camera.NOT_INSTALLED}")
            banding, duty = worst_pwm_banding(c.exposure_us * 1e-6, i.frequency_hz, i.max_duty)
            if banding > PWM_BANDING_WARN:
                log.warning("camera: camera.exposure_us %d is %.2f periods of the LED's %g Hz PWM: rows will differ "
                            "by up to %.0f %% of their mean brightness at duty %g (moving stripes); make it a whole "
                            "number of periods or raise illuminator.frequency_hz", c.exposure_us,
                            c.exposure_us * 1e-6 * i.frequency_hz, i.frequency_hz, 100 * banding, duty)  # fmt: skip
            # Judged by the value, not by whether the key was written: the shipped config.yaml writes the
            # 640x480 mode's readout, so a user who changes only sensor_size keeps it.
            # With sensor_size null libcamera picks the mode for the output: 640x480 for an output inside it, a
            # larger one (with another readout) for an output beyond it.
            other_mode = (c.sensor_size is not None and tuple(c.sensor_size) != (640, 480)) or (
                c.sensor_size is None and (c.width > 640 or c.height > 480)
            )
            if other_mode and math.isclose(c.calibration.readout_s, OV5647_640X480_READOUT_S, abs_tol=1e-5):
                size = c.sensor_size
                mode = f"{size[0]}x{size[1]}'s" if size else "the one libcamera picks (name it)"
                log.warning("camera: camera.calibration.readout_s is the OV5647 640x480 mode's (%.4f s), not "
                            "sensor_size %s: set it (rows x line length / pixel rate)",
                            c.calibration.readout_s, mode)  # fmt: skip
            camera = Picamera2Camera(c.width, c.height, c.fps, exposure_us=c.exposure_us,
                                     analogue_gain=c.analogue_gain, sensor_size=c.sensor_size,
                                     readout_s=c.calibration.readout_s)  # fmt: skip
            # The rate the camera will be asked, after the clamp to its sensor mode's maximum: what health
            # judges the frames against and a recording states.
            nominal_fps = camera.probe()
        if c.faults:
            from robotd.hardware.faults import FaultyCamera

            camera = FaultyCamera(camera, c.faults)
        built.callback(camera.close)

        m = cfg.imu
        imu: Imu | None = None
        imu_info: ImuInfo | None = None
        if imu_from_recording:
            assert rec is not None and replay_camera is not None
            if rec.imu is not None:
                from robotd.hardware.imu_playback import ReplayImu

                rc, ri = replay_camera, rec.imu
                imu = ReplayImu(ri.t_ns, ri.gyro, ri.accel, rec_t0_ns=int(rec.t_ns[0]), origin=lambda: rc.mono_t0_ns,
                                loops=rc.loops, period_ns=rc.period_ns, monotonic=rc.monotonic)  # fmt: skip
                imu_info = ri.info  # the recording's own mount, as its camera model is
        elif m.driver == "sim":
            if rig is None:
                raise ConfigError("imu.driver: 'sim' needs camera.driver: 'sim' (they share one drive)")
            assert rig.spec.imu is not None
            imu, imu_info = rig.imu(), rig.spec.imu.info()
        elif m.driver in ("i2c", "serial"):  # serial: fed by the serial encoder, built below
            imu, imu_info = open_live_imu(cfg), _config_imu_info(cfg)
        elif m.driver == "replay":
            raise ConfigError("imu.driver: 'replay' needs a recording (camera.driver: replay or --replay)")
        if imu is not None:
            built.callback(imu.close)

        e = cfg.encoder
        encoder: Encoder | None = None
        if wheel_from_recording:
            assert rec is not None and replay_camera is not None
            fuse_wheel = rec.encoder is not None
            if rec.encoder is not None:
                rc = replay_camera
                encoder = ReplayEncoder(rec.encoder.t_ns, rec.encoder.position, rec_t0_ns=int(rec.t_ns[0]),
                                        origin=lambda: rc.mono_t0_ns, loops=rc.loops,
                                        period_ns=rc.period_ns)  # fmt: skip
        else:
            fuse_wheel = e.driver != "none"
            if e.driver == "sim":
                if rig is None:
                    raise ConfigError("encoder.driver: 'sim' needs camera.driver: 'sim' (they share one drive)")
                encoder = rig.encoder(e.poll_hz)
            elif e.driver in ("gpio", "serial"):
                encoder = open_live_encoder(cfg, imu)
            elif e.driver == "replay":
                raise ConfigError("encoder.driver: 'replay' needs a recording (camera.driver: replay or --replay)")
        if encoder is not None:
            built.callback(encoder.close)
        built.pop_all()
    log.info("drivers: camera %s, encoder %s, imu %s, illuminator on GPIO %s%s", type(camera).__name__,
             type(encoder).__name__ if encoder is not None else "none",
             type(imu).__name__ if imu is not None else "none", cfg.illuminator.pin,
             " (mock)" if replay is not None or cfg.illuminator.mock else "")  # fmt: skip
    return Drivers(illuminator, camera, camera_model, nominal_fps, encoder, fuse_wheel, pin_factory, imu, imu_info)
