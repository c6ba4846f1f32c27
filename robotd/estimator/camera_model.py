"""The camera model that turns a pixel into a point on the floor.

Frames (see docs/estimator.md): the base frame has x forward, y left, z up, origin at the rear-axle centre on the
floor. The camera frame is OpenCV's: x to the right of the image, y down the image, z along the optical axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

# ---------------------------------------------------------------------------------------------------------------
# Camera

# Iterate the undistortion to convergence: OpenCV's default of 5 fixed iterations leaves errors in the corners.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)


if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x

    def undistort(pts: np.ndarray, k: np.ndarray, d: np.ndarray, r: np.ndarray | None,
                  criteria: tuple = _UNDISTORT_CRITERIA) -> np.ndarray:  # fmt: skip
        """Undistorted normalised points, mapped through r (any 3×3, with the perspective division) if given."""
        return cv2.undistortPointsIter(pts, k, d, r, None, criteria)

else:  # OpenCV 5.x folded the iterative variant into undistortPoints

    def undistort(pts: np.ndarray, k: np.ndarray, d: np.ndarray, r: np.ndarray | None,
                  criteria: tuple = _UNDISTORT_CRITERIA) -> np.ndarray:  # fmt: skip
        """Undistorted normalised points, mapped through r (any 3×3, with the perspective division) if given."""
        return cv2.undistortPoints(pts, k, d, None, r, None, criteria)


def _image_border(width: int, height: int, step: int = 8) -> np.ndarray:
    """Pixels along the edge of the image, where a tilted camera first sees above the horizon."""
    u = np.arange(0, width, step, dtype=np.float64)
    v = np.arange(0, height, step, dtype=np.float64)
    top = np.column_stack([u, np.zeros_like(u)])
    bottom = np.column_stack([u, np.full_like(u, height - 1)])
    left = np.column_stack([np.zeros_like(v), v])
    right = np.column_stack([np.full_like(v, width - 1), v])
    return np.vstack([top, bottom, left, right, [[width - 1, height - 1]]])


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class Mount:
    """Where the camera sits on the base: optical centre and orientation (the conventions of docs/estimator.md)."""

    x_m: float = 0.0
    y_m: float = 0.0
    height_m: float = 0.2
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0


def mount_rotation(mount: Mount) -> np.ndarray:
    """R such that a direction in the camera frame d_cam maps to R @ d_cam in the base frame."""
    # Looking straight down, top of the image forward, right of the image to the robot's right:
    # x_cam = -y_base, y_cam = -x_base, z_cam = -z_base.
    down = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    # Positive pitch tilts the optical axis forward: a rotation about base y by -pitch.
    cp, sp = math.cos(-mount.pitch_rad), math.sin(-mount.pitch_rad)
    pitch = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    cy, sy = math.cos(mount.yaw_rad), math.sin(mount.yaw_rad)
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return yaw @ pitch @ down


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with OpenCV distortion on a known mount above a flat floor."""

    width: int
    height: int
    intrinsics: Intrinsics
    mount: Mount
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    readout_s: float = 0.0
    _k: np.ndarray = field(init=False, repr=False, compare=False)
    _d: np.ndarray = field(init=False, repr=False, compare=False)
    _r: np.ndarray = field(init=False, repr=False, compare=False)
    _has_distortion: bool = field(init=False, repr=False, compare=False)
    _floor_h: np.ndarray = field(init=False, repr=False, compare=False)
    _floor_h_pix: np.ndarray = field(init=False, repr=False, compare=False)
    _whole_image_sees_floor: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        i = self.intrinsics
        object.__setattr__(self, "_k", np.array([[i.fx, 0.0, i.cx], [0.0, i.fy, i.cy], [0.0, 0.0, 1.0]]))
        object.__setattr__(self, "_d", np.asarray(self.distortion, dtype=np.float64))
        object.__setattr__(self, "_r", mount_rotation(self.mount))
        object.__setattr__(self, "_has_distortion", bool(np.any(self._d != 0.0)))
        h = self._floor_homography()
        object.__setattr__(self, "_floor_h", h)
        object.__setattr__(self, "_floor_h_pix", h @ np.linalg.inv(self._k))
        object.__setattr__(self, "_whole_image_sees_floor", True)
        border = _image_border(self.width, self.height)
        dz = self._r[2] @ np.column_stack([self.normalized(border), np.ones(len(border))]).T
        object.__setattr__(self, "_whole_image_sees_floor", bool(np.all(dz < -1e-6)))

    @property
    def camera_matrix(self) -> np.ndarray:
        return self._k

    @property
    def distorted(self) -> bool:
        return self._has_distortion

    def normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (N, 2) of pixels (N, 2)."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self._has_distortion:
            i = self.intrinsics
            return (pts.reshape(-1, 2) - (i.cx, i.cy)) / (i.fx, i.fy)
        return undistort(pts, self._k, self._d, None).reshape(-1, 2)

    def pixel_to_floor(self, pixels: np.ndarray) -> np.ndarray:
        """Floor points (N, 2) in the base frame seen at pixels (N, 2); NaN where a ray misses the floor."""
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        # One OpenCV call: undistort, then the homography from the normalised image plane to the floor.
        if self._has_distortion:
            out = undistort(pts, self._k, self._d, self._floor_h).reshape(-1, 2)
        else:
            out = cv2.perspectiveTransform(pts, self._floor_h_pix).reshape(-1, 2)
        if not self._whole_image_sees_floor:
            r = self._r
            n = self.normalized(pts)
            dz = r[2, 0] * n[:, 0] + r[2, 1] * n[:, 1] + r[2, 2]
            out[dz >= -1e-9] = np.nan
        return out

    def _floor_homography(self) -> np.ndarray:
        """H with floor ∝ H·(xn, yn, 1): the ray c + s·R·(xn, yn, 1) meets z = 0 where s = -height / d_z."""
        r, m = self._r, self.mount
        return np.array(
            [
                m.x_m * r[2] - m.height_m * r[0],
                m.y_m * r[2] - m.height_m * r[1],
                r[2],
            ]
        )

    def floor_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) at which floor points (N, 2) of the base frame appear (distortion applied)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        world = np.column_stack([p, np.zeros(len(p))])
        centre = np.array([self.mount.x_m, self.mount.y_m, self.mount.height_m])
        cam = (world - centre) @ self._r  # R^T (p - c), row-wise
        rvec = np.zeros(3)
        pix, _ = cv2.projectPoints(cam.reshape(-1, 1, 3), rvec, rvec, self._k, self._d)
        return pix.reshape(-1, 2)

    def tilted_floor(self, floor: np.ndarray, roll: float, pitch: float,
                     pivot: tuple[float, float, float]) -> np.ndarray:  # fmt: skip
        """Where the rays that the mount maps to the floor points (N, 2) meet the floor when the base is rolled and
        pitched by small angles (rad, REP-103: right-handed about x and y, pitch nose down) about `pivot`, a point
        of the base frame (x, y, z m): first order in the angles, exact in the perspective of each ray."""
        m = self.mount
        cx, cy, cz = m.x_m, m.y_m, m.height_m
        ax, ay, az = cx - pivot[0], cy - pivot[1], cz - pivot[2]
        # The camera's centre moves by ω × (centre − pivot), ω = (roll, pitch, 0); each ray r turns by ω × r.
        c1x, c1y, c1z = cx + pitch * az, cy - roll * az, cz + roll * ay - pitch * ax
        rx, ry = floor[:, 0] - cx, floor[:, 1] - cy
        rz = -cz
        r1x, r1y, r1z = rx + pitch * rz, ry - roll * rz, rz + roll * ry - pitch * rx
        s = c1z / -r1z
        return np.column_stack([c1x + s * r1x, c1y + s * r1y])

    _PITCH_STEP_RAD = 1e-3  # the ± pitch of the central differences below…
    _PITCH_BASE_M = 0.01  # …and the floor step along x whose length they follow

    def _centre_floor(self) -> np.ndarray | None:
        """The floor point (1, 2) seen at the image centre; None where the centre does not see the floor."""
        centre = self.pixel_to_floor(np.array([[self.intrinsics.cx, self.intrinsics.cy]]))
        return centre if np.isfinite(centre).all() else None

    def _pitched_centre(self, pivot: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray] | None:
        """The floor point seen at the image centre and one _PITCH_BASE_M ahead of it, as tilted_floor moves them
        with the base pitched by ±_PITCH_STEP_RAD about `pivot`; None where the centre does not see the floor."""
        centre = self._centre_floor()
        if centre is None:
            return None
        pts, d = np.vstack([centre, centre + (self._PITCH_BASE_M, 0.0)]), self._PITCH_STEP_RAD
        return self.tilted_floor(pts, 0.0, d, pivot), self.tilted_floor(pts, 0.0, -d, pivot)

    def scale_per_pitch(self, pivot: tuple[float, float, float]) -> float:
        """How much the floor's scale along x at the image centre changes per radian of the base's pitch about
        `pivot` (a share per rad, magnitude; 0 where the centre does not see the floor)."""
        pitched = self._pitched_centre(pivot)
        if pitched is None:
            return 0.0
        a, b = pitched
        span = float(np.linalg.norm(a[1] - a[0]) - np.linalg.norm(b[1] - b[0]))
        return abs(span) / (2 * self._PITCH_STEP_RAD * self._PITCH_BASE_M)

    def view_shift_per_tilt(self, pivot: tuple[float, float, float]) -> np.ndarray:
        """How the floor point seen at the image centre moves (x, y m in the base frame) per radian of the base's
        roll and of its pitch about `pivot`: a 2×2 (columns roll, pitch; zeros where the centre does not see the
        floor). A nose-down pitch turns a downward camera's view back, a roll to the right turns it left."""
        centre = self._centre_floor()
        if centre is None:
            return np.zeros((2, 2))
        d = self._PITCH_STEP_RAD
        cols = [self.tilted_floor(centre, r, p, pivot)[0] - self.tilted_floor(centre, -r, -p, pivot)[0]
                for r, p in ((d, 0.0), (0.0, d))]  # fmt: skip
        return np.column_stack(cols) / (2 * d)

    def view_shift_per_pitch(self, pivot: tuple[float, float, float]) -> float:
        """How far the floor point seen at the image centre moves per radian of the base's pitch about `pivot`
        (m/rad, magnitude; 0 where the centre does not see the floor)."""
        return float(np.linalg.norm(self.view_shift_per_tilt(pivot)[:, 1]))

    def metres_per_pixel(self, pixel: tuple[float, float] | None = None) -> float:
        """Floor distance covered by one pixel step at a pixel (default: the principal point)."""
        i = self.intrinsics
        u, v = pixel if pixel is not None else (i.cx, i.cy)
        p = self.pixel_to_floor(np.array([[u, v], [u + 1.0, v], [u, v + 1.0]]))
        return float(0.5 * (np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[2] - p[0])))

    def row_time_offsets_s(self, rows: np.ndarray) -> np.ndarray:
        """Capture time of image rows relative to the frame's timestamp (the middle row), in seconds."""
        if self.readout_s == 0.0 or self.height < 2:
            return np.zeros(np.shape(rows))
        return (np.asarray(rows, dtype=np.float64) / (self.height - 1) - 0.5) * self.readout_s
