"""What robotd publishes over Zenoh: the message models that the daemon and every subscriber share.

Keys (<id> is the config's robot_id), JSON payloads in UTF-8 with encoding application/json:
- robotd/<id>/pose    one Pose per processed frame
- robotd/<id>/health  one Health a second, and a last one with state "stopped" on shutdown
- robotd/<id>/status  a queryable answering with Status: the latest health and the effective configuration
- robotd/<id>/alive   a liveliness token, present while the daemon runs
- robotd/<id>/imu     one Imu per IMU reading (200 a second), only with an IMU, dropped under congestion
- robotd/<id>/image   the camera preview, only while someone subscribes, at most preview.hz a second: the payload
                      is the frame as JPEG (encoding image/jpeg), the attachment an ImageInfo as JSON
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

KEY_PREFIX = "robotd"


def key(robot_id: str, topic: str) -> str:
    return f"{KEY_PREFIX}/{robot_id}/{topic}"


class _Message(BaseModel):
    # Subscribers must accept fields that later versions add, so unknown keys are ignored, not errors.
    model_config = ConfigDict(frozen=True, extra="ignore")


class Pose(_Message):
    t_ns: int = Field(description="capture time of the frame, CLOCK_MONOTONIC nanoseconds")
    seq: int = Field(ge=0, description="frame sequence number since the daemon started")
    x_m: float
    y_m: float
    yaw_rad: float
    vx_mps: float
    yaw_rate_rps: float
    cov: list[float] = Field(min_length=9, max_length=9, description="row-major 3×3 covariance of x, y, yaw")
    quality: float = Field(ge=0.0, le=1.0)
    source: Literal["flow", "fused", "encoder", "encoder+gyro"] = Field(
        description="what carried this pose: the floor's flow alone, flow and wheel fused, the wheel alone (the "
        "floor unseen), or the wheel with the gyro carrying the heading (the floor unseen)"
    )
    slip: bool = Field(False, description="the wheel disagrees with the floor and is not believed")


class Health(_Message):
    state: Literal["ok", "degraded", "failed", "stopped"]
    t_ns: int
    fps: float
    frames_dropped: int
    worker_restarts: int
    latency_ms_p50: float
    latency_ms_p99: float
    led_duty: float
    encoder_invalid: int = Field(description="invalid ACE-128 codes and serial lines that did not parse")
    uptime_s: float
    frames: int = 0
    encoder_samples: int = 0
    encoder_bad_lines: int = 0
    encoder_lost_lines: int = 0
    encoder_reconnects: int = 0
    imu_samples: int = 0
    imu_errors: int = Field(0, description="IMU readings the driver rejected (bus errors, bad lines)")
    gyro_bias_rps: float | None = Field(
        None, description="the gyro's yaw-rate bias as the filter has learnt it; null without an IMU"
    )
    slip_events: int = 0
    camera_restarts: int = 0
    grey_level: float = 0.0
    flow_scale: float = Field(1.0, description="the flow's scale error as the wheel sees it (robotd/scale.py)")
    reason: str = ""


class Imu(_Message):
    """One IMU reading, in the IMU's own axes (as imu.csv; config imu.mount turns them into the base frame)."""

    t_ns: int = Field(description="CLOCK_MONOTONIC nanoseconds, the frames' clock")
    gyro_rps: tuple[float, float, float] = Field(description="angular rate about the IMU's x, y, z, rad/s")
    accel_mps2: tuple[float, float, float] = Field(description="specific force along the IMU's x, y, z, m/s²")


class ImageInfo(_Message):
    """What travels beside a preview JPEG, as the sample's attachment."""

    t_ns: int = Field(description="capture time of the frame, CLOCK_MONOTONIC nanoseconds")
    seq: int = Field(ge=0, description="the frame's sequence number, as in its Pose")
    width: int
    height: int
    grey_level: float = Field(description="the frame's mean grey level, 0–255 (what the illuminator holds)")
    led_duty: float = Field(ge=0.0, le=1.0, description="the illuminator's PWM duty when it was taken")


class CameraMount(_Message):
    """Where the camera sits on the base (REP-103), as config camera.calibration.mount."""

    x_m: float
    y_m: float
    height_m: float
    pitch_rad: float
    yaw_rad: float


class ImuMount(_Message):
    """The IMU's axes in the base frame (ZYX Euler angles), as config imu.mount."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float


class Mounts(_Message):
    """The mounts the daemon works with — a replay's or a simulated drive's own calibration, not always the
    config file's: what base_link → camera (and → imu) are."""

    camera: CameraMount
    imu: ImuMount | None = Field(None, description="null without an IMU")


class Status(_Message):
    robot_id: str
    version: str
    health: Health | None
    config: dict[str, Any]
    mounts: Mounts | None = Field(None, description="null from daemons older than the field")
