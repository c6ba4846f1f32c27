"""A MEMS IMU (MPU-6050 / LSM6DS3 class) on the robot's chassis, as robotd-recording/1's imu.csv holds it.

Truth: the yaw rate of the drive (trajectory.py), plus the pitch and roll rates of the chassis motion when there is
one (chassis.py); the specific force of the rear-axle centre (forward acceleration, centripetal acceleration, the
body's vertical motion) plus gravity, in body axes. The IMU sits above the rear-axle centre at the chassis' pivot
(so rotation adds no lever-arm acceleration), its axes turned by `mount_deg`
(roll, pitch, yaw, REP-103) from the base frame.

Errors, per axis and drawn from the seed:
- gyro bias of 0.1–0.5 °/s with a random sign (a cheap MEMS gyro before calibration; datasheets give ±20 °/s
  worst case, parts on a bench sit well inside that);
- gyro white noise 0.005 °/s/√Hz (MPU-6050 datasheet rate noise spectral density; LSM6DS3: 0.007), so a 200 Hz
  sample has σ = 0.005·√200 = 0.071 °/s;
- gyro scale error ±0.5 % (the sign drawn, the size as given);
- accelerometer bias uniform in ±0.1 m/s² (±10 mg, inside the MPU-6050's ±50 mg) and white noise 200 µg/√Hz
  (between the LSM6DS3's 90 and the MPU-6050's 400);
- samples every 1/rate_hz on the IMU's own clock, from a random phase, stamped on the recording's clock with the
  driver's read latency jitter (σ 100 µs, kept in order) and `latency_s` after the motion they describe (a chip's
  low-pass filter and a polled sample's age: an MPU-6050 at 200 Hz about 5 ms; 0 unless given). Quantisation
  (0.0076 °/s at ±250 °/s) is below the noise and left out.
The drawn values are written into recording.yaml's simulation.imu section, so tests can check against them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.recording import ImuInfo
from robotd.sim.chassis import ChassisMotion, level_to_body
from robotd.sim.trajectory import Drive

GRAVITY = 9.80665


@dataclass(frozen=True)
class ImuSpec:
    rate_hz: float = 200.0
    gyro_bias_dps: tuple[float, float] = (0.1, 0.5)  # |bias| drawn uniformly in this range, per axis
    gyro_noise_dps_rthz: float = 0.005
    gyro_scale_error: float = 0.005
    accel_bias_mps2: float = 0.1  # bias drawn uniformly in ±this, per axis
    accel_noise_ug_rthz: float = 200.0
    jitter_s: float = 100e-6  # timestamp jitter of the driver's reads
    latency_s: float = 0.0  # how long after the motion a sample is stamped
    mount_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw of the IMU axes in the base frame

    def info(self) -> ImuInfo:
        r, p, y = (math.radians(a) for a in self.mount_deg)
        return ImuInfo(self.rate_hz, r, p, y)


@dataclass(frozen=True)
class ImuSamples:
    t_s: np.ndarray  # (M,) true sample times on the drive's time line
    stamp_s: np.ndarray  # (M,) the times they are stamped with (jittered, increasing)
    gyro: np.ndarray  # (M, 3) rad/s, IMU axes
    accel: np.ndarray  # (M, 3) m/s², IMU axes
    true_gyro: np.ndarray  # (M, 3) without errors, IMU axes
    gyro_bias: np.ndarray  # (3,) rad/s
    gyro_scale: np.ndarray  # (3,) factor
    accel_bias: np.ndarray  # (3,) m/s²


def sample_imu(drive: Drive, spec: ImuSpec, chassis: ChassisMotion | None, *, seed: int) -> ImuSamples:
    rng = np.random.default_rng(seed)
    lo, hi = spec.gyro_bias_dps
    gyro_bias = np.radians(rng.uniform(lo, hi, 3) * rng.choice([-1.0, 1.0], 3))
    gyro_scale = 1.0 + spec.gyro_scale_error * rng.choice([-1.0, 1.0], 3)
    accel_bias = rng.uniform(-spec.accel_bias_mps2, spec.accel_bias_mps2, 3)

    period = 1.0 / spec.rate_hz
    t = rng.uniform(0.0, period) + np.arange(int(drive.duration_s / period)) * period
    t = t[t <= drive.duration_s]
    stamp = t + spec.latency_s + rng.normal(0.0, spec.jitter_s, len(t))
    stamp = np.maximum.accumulate(stamp)  # a read never overtakes the one before it

    if chassis is not None:
        omega = chassis.body_rates(t)
        force = chassis.specific_force(t, GRAVITY)
    else:
        v = drive.speed(t)
        dyaw = drive.yaw_rate(t)
        accel_x = drive.acceleration(t)
        omega = np.column_stack([np.zeros_like(t), np.zeros_like(t), dyaw])
        level = np.column_stack([accel_x, v * dyaw, np.full_like(t, GRAVITY)])
        force = level_to_body(level, np.zeros_like(t), np.zeros_like(t))
    to_imu = spec.info().rotation().T  # v_imu = Rᵀ v_base
    true_gyro = omega @ to_imu.T
    true_force = force @ to_imu.T

    gyro_sigma = math.radians(spec.gyro_noise_dps_rthz) * math.sqrt(spec.rate_hz)
    accel_sigma = spec.accel_noise_ug_rthz * 1e-6 * GRAVITY * math.sqrt(spec.rate_hz)
    gyro = true_gyro * gyro_scale + gyro_bias + rng.normal(0.0, gyro_sigma, true_gyro.shape)
    accel = true_force + accel_bias + rng.normal(0.0, accel_sigma, true_force.shape)
    return ImuSamples(t, stamp, gyro, accel, true_gyro, gyro_bias, gyro_scale, accel_bias)
