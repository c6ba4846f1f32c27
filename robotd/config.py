"""config.yaml: pydantic models (frozen, unknown keys rejected) and load() → Config or ConfigError."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from robotd.errors import ConfigError, ConfigMissing
from robotd.estimator.params import EstimatorName, FusionParams, KeyframeParams
from robotd.estimator.wheel import COUNTS_PER_REV, WHEEL_DIAMETER_M, WheelEncoder

# The numbers of distortion coefficients OpenCV's camera model takes: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [τx τy]]]].
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class EstimatorSection(_Strict):
    name: EstimatorName = "keyframe"
    keyframe: KeyframeParams = KeyframeParams()
    fusion: FusionParams = FusionParams()
    # Multiply the flow's distances by the wheel's view of their scale (robotd/estimator/scale.py) once it
    # differs from one by more than its dead band; always estimated and reported in health as flow_scale.
    online_scale: bool = True

    @field_validator("fusion", mode="before")
    @classmethod
    def _no_gyro_calibration_here(cls, value: Any) -> Any:
        # A section built in code counts its explicitly set fields, as a mapping its keys.
        given = value.model_fields_set if isinstance(value, FusionParams) else value if isinstance(value, dict) else {}
        if set(GYRO_CALIBRATION_KEYS.values()) & set(given):
            raise ValueError("the gyro's calibration is set as imu.gyro_bias_rps, imu.gyro_scale and imu.latency_s, "
                             "not here")  # fmt: skip
        if set(ENCODER_CALIBRATION_KEYS.values()) & set(given):
            raise ValueError("the encoder's latency is set as encoder.latency_s, not here")
        return value


class Intrinsics(_Strict):
    fx: float = Field(317.4, gt=0)
    fy: float = Field(317.4, gt=0)
    cx: float = 159.5
    cy: float = 119.5


class Mount(_Strict):
    x_m: float = 0.12
    y_m: float = 0.0
    height_m: float = Field(0.20, gt=0)
    pitch_rad: float = Field(0.0, ge=-1.3, le=1.3)
    yaw_rad: float = 0.0


# The stock OV5647 driver's 640×480 mode reads its rows one line time apart: 480 rows of 1852 pixels at 55 MHz
# (the kernel's ov5647.c mode table: hts 1852, pixel rate 55 MHz; its vts of 504 lines gives the mode's 58.92 fps,
# which checks it). Whatever the output size the ISP scales to, the top row is read 16.2 ms before the bottom one:
# at 1 m/s a 16 mm skew across the image, which the flow's model must know (unmodelled, simulated drives at the
# stock rate went 3-10 % wrong: docs/benchmarks.md, "2026-12-17 (7)"). Another sensor mode reads differently.
OV5647_640X480_READOUT_S = 480 * 1852 / 55e6


class Calibration(_Strict):
    """The camera model at the configured output size (`robotd calibrate` refines height and mount yaw)."""

    intrinsics: Intrinsics = Intrinsics()
    distortion: list[float] = Field(default_factory=lambda: [0.0] * 5)
    mount: Mount = Mount()
    readout_s: float = Field(round(OV5647_640X480_READOUT_S, 5), ge=0, lt=0.1)

    @field_validator("distortion")
    @classmethod
    def _opencv_takes_it(cls, v: list[float]) -> list[float]:
        if len(v) not in DISTORTION_LENGTHS:
            raise ValueError(f"OpenCV takes 4, 5, 8, 12 or 14 distortion coefficients (k1, k2, p1, p2[, k3…]), "
                             f"not {len(v)}")  # fmt: skip
        return v


class SimSection(_Strict):
    """The simulated drive behind the `sim` camera and encoder drivers."""

    scenario: str = "patrol"
    texture: str = "gravel"
    seed: int = 0
    speed_scale: float = Field(1.0, gt=0)
    all_effects: bool = True
    # Drills (docs/doctor.md): dead_led — the floor's light does not follow the LED's duty; stuck_encoder — the
    # wheel's position never changes.
    faults: list[Literal["dead_led", "stuck_encoder"]] = Field(default_factory=list)


class CameraFault(_Strict):
    """A fault the camera driver plays on purpose (robotd/hardware/faults.py), for drills and tests."""

    at_s: float = Field(ge=0, description="seconds after the camera first opened")
    kind: Literal["stall", "fail"]
    duration_s: float = Field(gt=0, description="stall: how long no frame comes; fail: how long it will not open")


class CameraSection(_Strict):
    driver: Literal["picamera2", "replay", "sim"] = "picamera2"
    width: int = Field(320, ge=16, le=4056)
    height: int = Field(240, ge=16, le=3040)
    # What the stock OV5647 driver delivers in its fastest sensor mode, 640×480 (picamera2 reports 58.92 fps for
    # it; 90 fps needs a patched kernel). A higher rate than the mode's is asked at the mode's maximum, with a log
    # line (robotd/hardware/camera.py), and health judges the frame rate against what was asked.
    fps: float = Field(58.92, gt=0, le=240)
    # The sensor mode to scale from (the OV5647's: 640×480 at 58.92 fps, 1296×972 at 43–46, 1920×1080 at
    # 31–33, 2592×1944 at 15.6, as libcamera's versions report them); null: libcamera picks one for the output
    # (and the rate is clamped to the fastest mode's). The shipped config.yaml names 640×480.
    sensor_size: tuple[int, int] | None = None
    exposure_us: int = Field(2000, ge=10, le=1_000_000)
    analogue_gain: float = Field(2.0, ge=1.0, le=16.0)
    recording: str | None = Field(None, description="for the replay driver")
    replay_loops: int = Field(1, ge=1, description="the replay driver plays the recording this many times (soak)")
    stall_timeout_s: float = Field(0.25, gt=0, le=10, description="no frame this long: the camera is restarted")
    faults: list[CameraFault] = Field(default_factory=list, description="drills and tests: misbehave on purpose")
    sim: SimSection = SimSection()
    calibration: Calibration = Calibration()


class EncoderSection(_Strict):
    driver: Literal["gpio", "serial", "replay", "sim", "none"] = "gpio"
    pins: list[int] = Field(default_factory=lambda: [5, 6, 12, 13, 16, 19, 20, 26], min_length=8, max_length=8)
    poll_hz: float = Field(500.0, gt=0, le=5000)
    port: str = "/dev/ttyACM0"
    baudrate: int = Field(115200, gt=0)
    counts_per_rev: int = Field(COUNTS_PER_REV, ge=2)
    wheel_diameter_m: float = Field(WHEEL_DIAMETER_M, gt=0)
    # How long after the wheel was read a sample is stamped (positive: late). The GPIO poller stamps its own read
    # of an absolute position: 0. A serial microcontroller's lines are stamped on arrival: its read, the line's
    # transmission and the USB adapter's latency timer (an FTDI's is 16 ms unless lowered) before that;
    # `robotd calibrate` measures it from a mount calibration (--distance or --encoder) of a recording with
    # encoder.csv. The fusion moves the stamps back by it (docs/estimator.md).
    latency_s: float = Field(0.0, ge=-0.05, le=0.05, description="s the samples are stamped after the wheel turned")

    @property
    def wheel(self) -> WheelEncoder:
        return WheelEncoder(self.counts_per_rev, self.wheel_diameter_m)


class ImuMount(_Strict):
    """The IMU's axes relative to the base frame (REP-103), as ZYX Euler angles."""

    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0


class ImuSection(_Strict):
    """The gyro and accelerometer (robotd/hardware/imu*.py). Off unless configured."""

    # none | i2c (smbus2: MPU-6050/6500/9250, LSM6DS3/LSM6DSOX, told apart by WHO_AM_I) | serial ($IMU lines on
    # the encoder's microcontroller port) | replay (the camera's recording's imu.csv) | sim (the simulated drive's)
    driver: Literal["none", "i2c", "serial", "replay", "sim"] = "none"
    bus: int = Field(1, ge=0, description="i2c: /dev/i2c-<bus>")
    address: int | None = Field(None, ge=0x03, le=0x77, description="i2c: null tries 0x68, 0x69, 0x6A, 0x6B")
    rate_hz: float = Field(200.0, gt=0, le=1000)
    gyro_range_dps: Literal[125, 250, 500, 1000, 2000] = 500
    accel_range_g: Literal[2, 4, 8, 16] = 4
    mount: ImuMount = ImuMount()
    # The gyro's calibration (`robotd calibrate --imu`): measured yaw rate = gyro_scale · true + gyro_bias_rps, about
    # the base frame's z axis. The fusion starts from them and goes on learning both (a power-on bias differs).
    gyro_bias_rps: float = Field(0.0, ge=-0.5, le=0.5, description="rad/s the gyro reads about z standing still")
    gyro_scale: float = Field(1.0, ge=0.5, le=1.5, description="the gyro's turn over the true turn")
    # How long after the motion a sample is stamped (the chip's low-pass filter, a polled sample's age; positive:
    # late). The fusion starts from it and goes on learning it from the turns (docs/estimator.md, "The gyro").
    latency_s: float = Field(0.0, ge=-0.05, le=0.05, description="s the samples are stamped after the motion")


# The imu section's keys the fusion starts from, and their names in estimator.fusion (FusionParams), where they
# are not set: their one home is the imu section.
GYRO_CALIBRATION_KEYS = {"gyro_bias_rps": "gyro_bias_rps", "gyro_scale": "gyro_scale", "latency_s": "gyro_latency_s"}
# …and the encoder section's.
ENCODER_CALIBRATION_KEYS = {"latency_s": "encoder_latency_s"}


class IlluminatorSection(_Strict):
    pin: int = Field(18, ge=0, le=40, description="BCM number of the MOSFET's gate (hardware PWM on 12, 13, 18, 19)")
    band: tuple[float, float] = (100.0, 140.0)
    max_duty: float = Field(0.8, gt=0, le=1)
    start_duty: float = Field(0.5, ge=0, le=1)
    frequency_hz: float = Field(1000.0, gt=0)
    mock: bool = Field(False, description="drive gpiozero's MockFactory instead of a real pin")


class WorkerSection(_Strict):
    # 32 frames that the worker may fall behind (a scheduling hiccup) before frames are lost: 0.54 s at the stock
    # camera's 58.9 fps, 0.27 s at a patched kernel's 120.
    ring_slots: int = Field(32, ge=3, le=256)
    # A worker that dies is restarted after 0.1 s, doubling with each death in the window; this many deaths
    # within failure_window_s and it is left down: health says "failed" with the reason.
    max_failures: int = Field(5, ge=1, le=1000)
    failure_window_s: float = Field(60.0, gt=0, le=86400)


class HealthSection(_Strict):
    period_s: float = Field(1.0, gt=0, le=60)


class ControlSection(_Strict):
    # A local Unix socket (never the network) through which `robotd record` asks the daemon to record.
    # systemd's RuntimeDirectory=robotd makes /run/robotd; null turns the socket off.
    socket: str | None = "/run/robotd/control.sock"


# A ROS 2 topic name as rcl accepts it: absolute or relative, tokens of letters, digits and underscores not
# starting with a digit, no empty token (`a//b` and `odom/` are not names, and zenoh refuses their keys).
ROS_NAME = r"^/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*$"


class Ros2Frames(_Strict):
    odom: str = "odom"
    base_link: str = "base_link"
    camera: str = "camera_link"
    imu: str = "imu_link"


class Ros2Section(_Strict):
    """ROS 2 topics in rmw_zenoh's wire format, from the daemon itself (robotd/daemon/ros2.py); off by default."""

    enabled: bool = False
    domain_id: int = Field(0, ge=0, le=232)
    namespace: str = Field("", pattern=r"^(/[A-Za-z][A-Za-z0-9_]*)*$", description="e.g. /robot1; empty: none")
    node_name: str = Field("robotd", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    # jazzy: RIHS01 type hashes in the keys (Jazzy and later); humble: TypeHashNotSupported
    distro: Literal["jazzy", "humble"] = "jazzy"
    odom_topic: str = Field("/odom", pattern=ROS_NAME)
    tf_topic: str = Field("/tf", pattern=ROS_NAME)
    imu_topic: str = Field("/imu", pattern=ROS_NAME)
    frames: Ros2Frames = Ros2Frames()


class PreviewSection(_Strict):
    """robotd/<id>/image: the latest frame as JPEG while someone subscribes, for focus and illumination."""

    hz: float = Field(2.0, gt=0, le=30, description="at most this many previews a second")
    jpeg_quality: int = Field(80, ge=10, le=100)


class Config(_Strict):
    robot_id: str = Field("robot1", pattern=r"^[A-Za-z0-9_-]+$", description="used in the Zenoh key robotd/<id>/…")
    camera: CameraSection = CameraSection()
    encoder: EncoderSection = EncoderSection()
    illuminator: IlluminatorSection = IlluminatorSection()
    imu: ImuSection = ImuSection()
    worker: WorkerSection = WorkerSection()
    health: HealthSection = HealthSection()
    estimator: EstimatorSection = EstimatorSection()
    control: ControlSection = ControlSection()
    ros2: Ros2Section = Ros2Section()
    preview: PreviewSection = PreviewSection()
    # Passed to zenoh unchanged as its own configuration (peer/client mode, endpoints, TLS, access control).
    zenoh: dict[str, Any] = Field(default_factory=dict)

    def fusion_params(self) -> FusionParams:
        """What the daemon's and replay's fusion are built from: estimator.fusion, starting from the gyro's
        calibration (imu.gyro_bias_rps, imu.gyro_scale, imu.latency_s: their one home is the imu section) and the
        encoder's latency (encoder.latency_s)."""
        update = {fusion_key: getattr(self.imu, k) for k, fusion_key in GYRO_CALIBRATION_KEYS.items()}
        update |= {fusion_key: getattr(self.encoder, k) for k, fusion_key in ENCODER_CALIBRATION_KEYS.items()}
        return self.estimator.fusion.model_copy(update=update)

    @model_validator(mode="after")
    def _drivers_have_what_they_need(self) -> Config:
        if self.encoder.driver == "sim" and self.camera.driver != "sim":
            raise ValueError("encoder.driver 'sim' needs camera.driver 'sim': they share one simulated drive")
        if self.imu.driver == "sim" and self.camera.driver != "sim":
            raise ValueError("imu.driver 'sim' needs camera.driver 'sim': they share one simulated drive")
        if self.imu.driver == "replay" and self.camera.driver != "replay":
            raise ValueError("imu.driver 'replay' needs camera.driver 'replay': it plays the recording's imu.csv")
        if self.imu.driver == "i2c" and self.camera.driver == "replay" and self.encoder.driver == "replay":
            raise ValueError("imu.driver 'i2c' beside a replayed camera and encoder: the recording's clock is not "
                             "the live IMU's; use imu.driver 'replay' (or 'none')")  # fmt: skip
        if self.imu.driver == "serial" and self.encoder.driver != "serial":
            raise ValueError("imu.driver 'serial' needs encoder.driver 'serial': $IMU lines share its port")
        if self.camera.driver == "replay" and self.camera.recording is None:
            raise ValueError("camera.driver 'replay' needs camera.recording: the recording to play")
        return self


def _where(loc: tuple) -> str:
    # Keys may hold anything YAML allows, newlines included: escaped, so that the error stays one line.
    return ".".join(str(p) for p in loc).encode("unicode_escape").decode("ascii") or "(top level)"


def parse(doc: Any, source: str = "config") -> Config:
    """A Config from a parsed YAML document; ConfigError names the first offending key and why."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: must be a YAML mapping of sections, not {type(doc).__name__}")
    try:
        return Config.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        if not err["loc"]:  # a rule across sections
            raise ConfigError(f"{source}: {err['msg'].removeprefix('Value error, ')}") from None
        key = _where(err["loc"])
        if err["type"] == "extra_forbidden":
            raise ConfigError(f"{source}: unknown key '{key}'; check its spelling against config.yaml") from None
        msg = err["msg"].removeprefix("Value error, ")
        raise ConfigError(f"{source}: '{key}': {msg} (got {err.get('input')!r})") from None


def load(path: str | Path) -> Config:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigMissing(f"{path}: no such configuration file; give the path of an existing config.yaml") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read it ({e})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: is not valid YAML{at}") from None
    return parse(doc, str(path))
