"""How the chassis moves on its suspension and over an uneven floor, for the camera and the IMU alike.

A drive (trajectory.py) gives the rear-axle centre's path; this adds the body's vertical motion and its pitch and
roll (REP-103: x forward, y left, z up; pitch positive nose down, roll positive left side up):

- a bounce of the camera height (±2 mm at 1.3 Hz), a pitch wobble (0.2° at 2.1 Hz) and a roll wobble (0.3° at
  1.7 Hz), all with random phases and faded in with speed (a robot standing still does not bounce);
- pitch that follows forward acceleration (1° per m/s², nose up when accelerating) and roll that follows lateral
  acceleration (0.5° per m/s², leaning out of the turn), both through a second-order suspension (3 Hz, ζ 0.7);
- an uneven floor: a seeded sum of low-frequency bumps (0.4–2 m wavelengths, 0.5 mm rms) under the four wheels,
  which lifts and tilts the body.

Two attitudes come out. The *absolute* one (relative to gravity) is what the IMU feels. The *relative* one is the
camera's pose over the patch of floor it sees, taken locally flat: the absolute attitude less the local floor
slope, the height less the local floor height. The body turns about a pivot `pivot_height_m` above the rear-axle
centre (by default at the camera's height, so 1° of pitch moves the camera's view 3.5 mm as turning the camera
about itself would, and lowers the camera 2 mm by its 12 cm lever); the IMU sits at the pivot, so its
accelerometer sees the rear-axle centre's horizontal acceleration with no lever-arm term. Pivot and floor point
differ by 0.2 m × the floor slope (sub-millimetre), which is neglected. Everything is computed once on a 1 ms grid
and interpolated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robotd.sim.trajectory import Drive

GRID_S = 1e-3


@dataclass(frozen=True)
class ChassisSpec:
    height_amp_m: float = 0.002  # camera height bounce amplitude
    height_hz: float = 1.3
    pitch_per_accel_deg: float = 1.0  # degrees of pitch per m/s² of forward acceleration
    pitch_amp_deg: float = 0.2  # pitch wobble
    pitch_hz: float = 2.1
    roll_amp_deg: float = 0.3  # roll wobble
    roll_hz: float = 1.7
    roll_per_accel_deg: float = 0.5  # degrees of roll per m/s² of lateral acceleration
    suspension_hz: float = 3.0
    suspension_damping: float = 0.7
    floor_bump_rms_m: float = 0.0005  # uneven floor; 0 for a flat one
    wheelbase_m: float = 0.16
    track_m: float = 0.14
    fade_speed_mps: float = 0.05  # the wobbles reach full amplitude at this speed
    pivot_height_m: float = 0.20  # the body turns about this point above the rear-axle centre; the IMU is there


def _bumps(rng: np.random.Generator, rms_m: float, n: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wave vectors (n, 2), amplitudes (n,) and phases (n,) of a floor height field with the given rms."""
    wavelength = np.exp(rng.uniform(math.log(0.4), math.log(2.0), n))
    direction = rng.uniform(0.0, 2 * math.pi, n)
    k = (2 * math.pi / wavelength)[:, None] * np.column_stack([np.cos(direction), np.sin(direction)])
    amp = rng.uniform(0.5, 1.0, n)
    amp *= rms_m / math.sqrt(0.5 * np.sum(amp**2))  # a sine of amplitude a has rms a / √2
    return k, amp, rng.uniform(0.0, 2 * math.pi, n)


class ChassisMotion:
    """The body's motion along one drive; `seed` draws the phases and the floor."""

    def __init__(self, spec: ChassisSpec, drive: Drive, *, mount_x_m: float, mount_y_m: float, seed: int) -> None:
        self.spec = spec
        rng = np.random.default_rng(seed)
        phase = rng.uniform(0.0, 2 * math.pi, 3)
        self.bump_k, self.bump_amp, self.bump_phase = _bumps(rng, spec.floor_bump_rms_m)
        t = np.arange(0.0, drive.duration_s + 2 * GRID_S, GRID_S)
        self.t = t
        v = drive.speed(t)
        yaw_rate = drive.yaw_rate(t)
        x, y, yaw = drive.pose(t)
        self.yaw, self.yaw_rate = yaw, yaw_rate
        self.accel_x = drive.acceleration(t)
        self.accel_y = v * yaw_rate  # centripetal, of the rear-axle centre

        # Suspension: a second-order low-pass of the accelerations; the wobbles fade in with speed.
        w, z = 2 * math.pi * spec.suspension_hz, spec.suspension_damping
        fade_target = np.minimum(1.0, np.abs(v) / max(spec.fade_speed_mps, 1e-9))
        px = pv = rx = rv = fade = 0.0
        filt_x, filt_y, env = np.empty_like(t), np.empty_like(t), np.empty_like(t)
        alpha = GRID_S / 0.3
        for i in range(len(t)):
            pv += GRID_S * (w * w * (self.accel_x[i] - px) - 2 * z * w * pv)
            px += GRID_S * pv
            rv += GRID_S * (w * w * (self.accel_y[i] - rx) - 2 * z * w * rv)
            rx += GRID_S * rv
            fade += alpha * (fade_target[i] - fade)
            filt_x[i], filt_y[i], env[i] = px, rx, fade
        deg = math.pi / 180
        tt = 2 * math.pi * t
        dz = env * spec.height_amp_m * np.sin(spec.height_hz * tt + phase[0])
        pitch = -spec.pitch_per_accel_deg * deg * filt_x + env * spec.pitch_amp_deg * deg * np.sin(
            spec.pitch_hz * tt + phase[1]
        )
        roll = spec.roll_per_accel_deg * deg * filt_y + env * spec.roll_amp_deg * deg * np.sin(
            spec.roll_hz * tt + phase[2]
        )

        # The floor under the wheels lifts and tilts the body; the floor under the camera is what it sees.
        c, s = np.cos(yaw), np.sin(yaw)

        def at(fx: float, fy: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return self.floor_height(x + c * fx - s * fy, y + s * fx + c * fy)

        half, base = spec.track_m / 2, spec.wheelbase_m
        rl, rr, fl, fr = (at(*p)[0] for p in ((0.0, half), (0.0, -half), (base, half), (base, -half)))
        h_cam, gx, gy = at(mount_x_m, mount_y_m)
        floor_pitch = ((rl + rr) - (fl + fr)) / (2 * base)  # front higher: nose up, negative
        floor_roll = ((rl + fl) - (rr + fr)) / (2 * spec.track_m)  # left higher: positive
        self.z = dz + (rl + rr + fl + fr) / 4
        self.pitch = pitch + floor_pitch
        self.roll = roll + floor_roll
        slope_fwd, slope_left = c * gx + s * gy, -s * gx + c * gy
        self.rel_dz = self.z - h_cam
        self.rel_pitch = self.pitch + slope_fwd  # the floor plane rising ahead would pitch the body nose up
        self.rel_roll = self.roll - slope_left
        self.pitch_rate = np.gradient(self.pitch, t)
        self.roll_rate = np.gradient(self.roll, t)
        self.accel_z = np.gradient(np.gradient(self.z, t), t)

    def floor_height(self, wx: np.ndarray, wy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Height of the uneven floor at world points and its gradient (d/dx, d/dy)."""
        arg = self.bump_k[:, 0, None] * wx.ravel() + self.bump_k[:, 1, None] * wy.ravel() + self.bump_phase[:, None]
        h = (self.bump_amp[:, None] * np.sin(arg)).sum(0)
        cos = self.bump_amp[:, None] * np.cos(arg)
        gx, gy = (self.bump_k[:, 0, None] * cos).sum(0), (self.bump_k[:, 1, None] * cos).sum(0)
        return h.reshape(wx.shape), gx.reshape(wx.shape), gy.reshape(wx.shape)

    def camera_attitude(self, t_s: float) -> tuple[float, float, float]:
        """(height change m, roll rad, pitch rad) of the body relative to the floor the camera sees, at t."""
        return (
            float(np.interp(t_s, self.t, self.rel_dz)),
            float(np.interp(t_s, self.t, self.rel_roll)),
            float(np.interp(t_s, self.t, self.rel_pitch)),
        )

    def body_rates(self, t: np.ndarray) -> np.ndarray:
        """Angular velocity of the body in its own axes, (len(t), 3) rad/s, from the ZYX Euler rates."""
        r, p = np.interp(t, self.t, self.roll), np.interp(t, self.t, self.pitch)
        dr, dp = np.interp(t, self.t, self.roll_rate), np.interp(t, self.t, self.pitch_rate)
        dy = np.interp(t, self.t, self.yaw_rate)
        return np.column_stack(
            [
                dr - dy * np.sin(p),
                dp * np.cos(r) + dy * np.cos(p) * np.sin(r),
                dy * np.cos(p) * np.cos(r) - dp * np.sin(r),
            ]
        )

    def specific_force(self, t: np.ndarray, gravity: float) -> np.ndarray:
        """What an accelerometer at the pivot (above the rear-axle centre) reads in body axes, (len(t), 3) m/s²."""
        r, p = np.interp(t, self.t, self.roll), np.interp(t, self.t, self.pitch)
        level = np.column_stack(
            [
                np.interp(t, self.t, self.accel_x),
                np.interp(t, self.t, self.accel_y),
                np.interp(t, self.t, self.accel_z) + gravity,
            ]
        )
        return level_to_body(level, r, p)


def level_to_body(v: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Vectors (M, 3) from the heading-aligned level frame into body axes: Rx(roll)ᵀ Ry(pitch)ᵀ v."""
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    x = cp * v[:, 0] - sp * v[:, 2]
    z1 = sp * v[:, 0] + cp * v[:, 2]
    return np.column_stack([x, cr * v[:, 1] + sr * z1, -sr * v[:, 1] + cr * z1])
