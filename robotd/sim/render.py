"""Renders what the downward camera sees of the floor, with the effects a real robot meets.

This module deliberately shares no projection code with robotd.estimator.camera_model: it builds the
camera's basis vectors from pitch and yaw directly and inverts the OpenCV distortion model with its own Newton
iteration, so a bug in the estimator's camera model cannot be hidden by the same bug here. tests/test_geometry.py checks
that the two agree.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from robotd.sim.floor import Floor
from robotd.sim.trajectory import Drive


@dataclass(frozen=True)
class Lens:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Placement:
    x_m: float
    y_m: float
    height_m: float
    pitch_rad: float
    yaw_rad: float


@dataclass(frozen=True)
class Effects:
    """Each effect is off at its zero value."""

    noise_sigma: float = 0.0  # grey levels of read noise; shot noise scales with it
    exposure_s: float = 0.0  # motion blur over this exposure
    vignetting: float = 0.0  # 0 … 1: darkening at the image corners, with an off-centre LED hot spot
    gain_jitter: float = 0.0  # relative std of a frame-to-frame gain change
    readout_s: float = 0.0  # rolling shutter: top row to bottom row


def _distort(xn: np.ndarray, yn: np.ndarray, d: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = d
    r2 = xn * xn + yn * yn
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = xn * radial + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn)
    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn
    return xd, yd


def undistort_points(lens: Lens, u: np.ndarray, v: np.ndarray, *,
                     tol_px: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Ideal normalised coordinates of distorted pixel positions (u, v), by Newton's method on the distortion
    model; ValueError if it does not converge to within tol_px everywhere."""
    xd = (u - lens.cx) / lens.fx
    yd = (v - lens.cy) / lens.fy
    x, y = xd.copy(), yd.copy()
    if not any(lens.distortion):
        return x, y
    eps = 1e-7
    for _ in range(40):
        fx, fy = _distort(x, y, lens.distortion)
        ex, ey = fx - xd, fy - yd
        # Numerical 2×2 Jacobian of the distortion map.
        ax, ay = _distort(x + eps, y, lens.distortion)
        bx, by = _distort(x, y + eps, lens.distortion)
        j11, j21 = (ax - fx) / eps, (ay - fy) / eps
        j12, j22 = (bx - fx) / eps, (by - fy) / eps
        det = j11 * j22 - j12 * j21
        x -= (j22 * ex - j12 * ey) / det
        y -= (-j21 * ex + j11 * ey) / det
    fx, fy = _distort(x, y, lens.distortion)
    worst = max(np.abs(fx - xd).max() * lens.fx, np.abs(fy - yd).max() * lens.fy)
    if worst > tol_px:
        raise ValueError(f"lens distortion cannot be inverted across the sensor (residual {worst:.3g} px)")
    return x, y


def undistort_grid(lens: Lens) -> tuple[np.ndarray, np.ndarray]:
    """Ideal normalised coordinates of every sensor pixel centre."""
    v, u = np.mgrid[0 : lens.height, 0 : lens.width].astype(np.float64)
    return undistort_points(lens, u, v)


def camera_axes(p: Placement) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors of the camera's x (image right), y (image down) and z (optical axis) in the base frame."""
    cp, sp, cy, sy = math.cos(p.pitch_rad), math.sin(p.pitch_rad), math.cos(p.yaw_rad), math.sin(p.yaw_rad)
    axis = np.array([sp * cy, sp * sy, -cp])  # tilted forward from straight down by the pitch
    image_up = np.array([cp * cy, cp * sy, sp])  # the top of the image looks forward
    y_cam = -image_up
    x_cam = np.cross(y_cam, axis)
    return x_cam, y_cam, axis


def floor_under_pixels(lens: Lens, place: Placement) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame floor coordinates (bx, by), (H, W) each, seen by every pixel; the floor is flat and the
    camera rigid, so they do not change while the robot drives."""
    xn, yn = undistort_grid(lens)
    ex, ey, ez = camera_axes(place)
    rays = xn[..., None] * ex + yn[..., None] * ey + ez
    if np.any(rays[..., 2] >= -1e-6):
        raise ValueError("part of the image sees above the horizon; reduce the pitch")
    scale = place.height_m / -rays[..., 2]
    return place.x_m + scale * rays[..., 0], place.y_m + scale * rays[..., 1]


def posed_floor_under_pixels(
    grid: tuple[np.ndarray, np.ndarray],
    place: Placement,
    dz_m: float,
    roll_rad: float,
    pitch_rad: float,
    pivot_z_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """floor_under_pixels for a body lifted by dz_m and turned by roll and pitch (REP-103: pitch positive nose
    down, roll positive left side up) about the point pivot_z_m above the rear-axle centre's floor point;
    `grid` is undistort_grid(lens)."""
    cp, sp, cr, sr = math.cos(pitch_rad), math.sin(pitch_rad), math.cos(roll_rad), math.sin(roll_rad)
    rot = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]]
    )
    ex, ey, ez = (rot @ a for a in camera_axes(place))
    pivot = np.array([0.0, 0.0, pivot_z_m])
    centre = rot @ (np.array([place.x_m, place.y_m, place.height_m]) - pivot) + pivot + np.array([0.0, 0.0, dz_m])
    xn, yn = grid
    rays = xn[..., None] * ex + yn[..., None] * ey + ez
    if np.any(rays[..., 2] >= -1e-6) or centre[2] <= 0:
        raise ValueError("the tilted camera sees above the horizon or sits below the floor")
    scale = centre[2] / -rays[..., 2]
    return centre[0] + scale * rays[..., 0], centre[1] + scale * rays[..., 1]


def illumination(lens: Lens, strength: float) -> np.ndarray:
    """A fixed brightness pattern: cos⁴-like falloff plus an LED hot spot left of and above the centre."""
    v, u = np.mgrid[0 : lens.height, 0 : lens.width].astype(np.float32)
    r2 = ((u - lens.cx) / lens.width) ** 2 + ((v - lens.cy) / lens.height) ** 2
    falloff = 1.0 / (1.0 + 2.0 * r2) ** 2
    hx, hy = lens.cx - 0.15 * lens.width, lens.cy - 0.1 * lens.height
    hot = np.exp(-(((u - hx) / (0.25 * lens.width)) ** 2 + ((v - hy) / (0.25 * lens.height)) ** 2))
    pattern = falloff * (1.0 + 0.6 * hot)
    pattern /= pattern.mean()
    return (1.0 - strength) + strength * pattern


class Renderer:
    """Frames of a drive over a floor: render(t) gives the uint8 image whose middle row is captured at t.

    `chassis(t)` (optional) gives the body's (height change m, roll rad, pitch rad) relative to the floor the
    camera sees at t; the camera's pose then follows it frame by frame (one pose per frame, rolling shutter and
    exposure included), the body turning about the point `pivot_z_m` above the rear-axle centre."""

    def __init__(
        self,
        lens: Lens,
        place: Placement,
        floor: Floor,
        drive: Drive,
        effects: Effects,
        *,
        brightness: float = 150.0,
        seed: int = 0,
        chassis: Callable[[float], tuple[float, float, float]] | None = None,
        pivot_z_m: float = 0.0,
    ) -> None:
        self.lens = lens
        self.floor = floor
        self.drive = drive
        self.effects = effects
        self.brightness = brightness
        self.place = place
        self.chassis = chassis
        self.pivot_z_m = pivot_z_m
        self.bx, self.by = floor_under_pixels(lens, place)
        self.grid = undistort_grid(lens) if chassis is not None else None
        self.light = illumination(lens, effects.vignetting) * brightness if effects.vignetting else None
        rows = np.arange(lens.height, dtype=np.float64)
        self.row_offset_s = (rows / max(lens.height - 1, 1) - 0.5) * effects.readout_s
        self.rng = np.random.default_rng(seed)
        # The footprint of a pixel on the floor, for deciding how many sub-exposures blur needs.
        self.pixel_m = place.height_m / lens.fx

    def _sample_at(self, t_rows: np.ndarray, footprint: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        bx, by = footprint
        x, y, yaw = self.drive.pose(t_rows)
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        wx = x[:, None] + c * bx - s * by
        wy = y[:, None] + s * bx + c * by
        return self.floor.sample(wx, wy)

    def render(self, t_s: float, light: float = 1.0) -> np.ndarray:
        """The frame captured at t_s; `light` scales the light on the floor (1: `brightness`, as `robotd simulate`
        renders; the live simulated camera follows the LED's duty with it), before noise, as a real sensor sees
        more or less light."""
        e = self.effects
        if self.chassis is None:
            footprint = (self.bx, self.by)
        else:
            footprint = posed_floor_under_pixels(self.grid, self.place, *self.chassis(t_s), self.pivot_z_m)
        t_rows = t_s + self.row_offset_s
        if e.exposure_s > 0:
            blur_px = abs(float(self.drive.speed(np.array([t_s]))[0])) * e.exposure_s / self.pixel_m
            k = int(min(9, max(1, math.ceil(blur_px / 0.4) + 1)))
            offsets = (np.arange(k) + 0.5) / k - 0.5 if k > 1 else np.zeros(1)
            img = np.zeros((self.lens.height, self.lens.width), np.float32)
            for o in offsets:
                img += self._sample_at(t_rows + o * e.exposure_s, footprint)
            img /= k
        else:
            img = self._sample_at(t_rows, footprint)
        img = img * ((self.light if self.light is not None else self.brightness) * light)
        if e.gain_jitter:
            img *= float(1.0 + self.rng.normal(0.0, e.gain_jitter))
        if e.noise_sigma:
            # Read noise plus shot noise that grows with the signal (σ² ∝ level).
            sigma = np.sqrt(e.noise_sigma**2 + (e.noise_sigma**2 / 128.0) * np.maximum(img, 0.0))
            img = img + sigma * self.rng.standard_normal(img.shape, dtype=np.float32)
        return cv2.convertScaleAbs(np.clip(img, 0, 255))
