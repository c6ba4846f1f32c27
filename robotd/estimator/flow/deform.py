"""The bias a deformed template gives Lucas–Kanade, to first order, and its correction.

LK moves a keyframe feature's window by a translation only. Between the keyframe and a later frame the floor's
image around the feature is also stretched, sheared and turned: by the perspective of a pitched camera and the
lens' distortion as the feature crosses the image (5–10 % over a keyframe's travel), and by the robot's turn.
Translation-only LK then lands off the true point by an amount that depends on the template's texture:
0.1–0.2 px, the same on every frame tracked against the keyframe, so no averaging over frames removes it; over a
keyframe's 128 tracks it leaves a fraction of a mrad of heading in every renewal, the chain's largest error at
speed (docs/research/flow-at-speed.md).

To first order it is known in advance. If the current frame J sees the keyframe I through the local affine map A
(J(q + A·u) = I(p + u)), LK minimising Σₓ [J(q + d + x) − I(p + x)]² over its window finds, with g = ∇I,

    d = G⁻¹ Σₓ g gᵀ D x,    G = Σₓ g gᵀ,    D = 1 − A⁻¹,

so the tracked point less d is the true one; and a window (1 + α) times as bright lands off by −α G⁻¹ Σₓ g I
(in OpenCV's Scharr units, 32 × the slope, −32 α G⁻¹ Σₓ g I). Σₓ g gᵀ ⊗ x, Σₓ g I and G come from the keyframe's
template once (`Templates`); A from the camera model at both ends and the motion between (`FloorJacobians`,
`deformation`). On a floor texture warped by a known affine map the error falls 2.5–4× (tests/test_deform.py).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from robotd.estimator.camera_model import CameraModel

_EYE = np.eye(2)
SCHARR_SCALE = 32.0  # a unit ramp's Scharr response: OpenCV's LK works in these units, brightness × 32

Pose2 = tuple[float, float, float]


def inverse2(m: np.ndarray) -> np.ndarray:
    """The inverses of 2×2 matrices (n, 2, 2); zeros for a singular one (or one with a NaN)."""
    a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    det = a * d - b * c
    ok = np.isfinite(det) & (det != 0.0)
    k = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    out = np.empty_like(m)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = d * k, -b * k, -c * k, a * k
    out[~ok] = 0.0
    return out


@lru_cache(maxsize=4)
def _window(half: int, width: int, extra: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A window's pixels, row by row: their offsets about its centre and 1 ((3, k²): x, y, 1); as flat offsets in an
    image width pixels wide (k², 1); and so with a pixel's border (and `extra` pixels more to the right and below)."""
    off = np.arange(-half, half + 1)
    oy, ox = (a.ravel() for a in np.meshgrid(off, off, indexing="ij"))
    ring = np.arange(-half - 1, half + 2 + extra)
    weights = np.stack([ox, oy, np.ones_like(ox)]).astype(np.float32)
    return weights, (oy * width + ox).reshape(-1, 1), (ring[:, None] * width + ring[None, :]).reshape(-1, 1)


class Templates:
    """What the keyframe's templates tell of their tracks' biases, once per keyframe (window_px square windows about
    the points, interpolated between pixels; Scharr derivatives, as OpenCV's LK reads them).

    deform (n, 2, 4): a track under the deformation D lands off by deform[i] @ D.ravel();
    gain (n, 2): a window (1 + α) times as bright lands off by −α gain[i];
    sums (n,), slopes (n, 2): the window's brightness sum and its derivative, to tell α from the current frame.
    A window without texture, or off the image, gets zeros (and is not corrected)."""

    def __init__(self, image: np.ndarray, pts: np.ndarray, window_px: int) -> None:
        n = len(pts)
        self.half = half = (window_px - 1) // 2
        self.deform, self.gain = np.zeros((n, 2, 4)), np.zeros((n, 2))
        self.sums, self.slopes = np.ones(n), np.zeros((n, 2))
        if n == 0:
            return
        h, w = image.shape[:2]
        corner = np.floor(pts).astype(np.intp)
        frac = (pts - corner).astype(np.float32)  # features found on a half-size image sit between pixels
        between = bool(frac.any())
        inside = ((corner > half) & (corner < (w - half - 2, h - half - 2))).all(axis=1)
        if not inside.any():
            return
        c, f = corner[inside], frac[inside]
        m, k = len(c), window_px + 2
        weights, _, ring = _window(half, w, int(between))
        # Each window with a pixel's border, gathered pixel-major ((k, k, m): the windows innermost, which numpy
        # runs fastest), and its Scharr derivatives (a central difference smoothed 3, 10, 3 across it) on those
        # pixels only: most of the image is in no window. Between pixels, the window is interpolated as LK does.
        patch = np.ascontiguousarray(image).ravel()[ring + (c[:, 1] * w + c[:, 0])]
        patch = patch.reshape(k + between, k + between, m).astype(np.float32)
        if between:
            fx, fy = f[:, 0], f[:, 1]
            top = patch[:-1, :-1] * (1 - fx) + patch[:-1, 1:] * fx
            patch = (top * (1 - fy) + (patch[1:, :-1] * (1 - fx) + patch[1:, 1:] * fx) * fy).astype(np.float32)
        q = np.empty((8, window_px, window_px, m), np.float32)  # g_x², g_x g_y, g_y², g_x I, g_y I, g_x, g_y, I
        gx, gy, bright = q[5], q[6], q[7]
        d = patch[:, 2:] - patch[:, :-2]
        np.multiply(d[1:-1], 10.0, out=gx)
        gx += 3.0 * (d[:-2] + d[2:])
        d = patch[2:] - patch[:-2]
        np.multiply(d[:, 1:-1], 10.0, out=gy)
        gy += 3.0 * (d[:, :-2] + d[:, 2:])
        bright[...] = patch[1:-1, 1:-1]
        np.multiply(gx, gx, out=q[0])
        np.multiply(gx, gy, out=q[1])
        np.multiply(gy, gy, out=q[2])
        np.multiply(gx, bright, out=q[3])
        np.multiply(gy, bright, out=q[4])
        # Σₓ of each over its window, and of g_a g_b times the window's offsets x, y: (8, 3, m) in one product.
        sums = (weights @ q.reshape(8, -1, m)).astype(np.float64)
        total, first = sums[:, 2], sums[:3, :2]
        gram = np.empty((m, 2, 2))
        gram[:, 0, 0], gram[:, 1, 1], gram[:, 0, 1], gram[:, 1, 0] = total[0], total[2], total[1], total[1]
        inv = inverse2(gram)
        # A window along one edge has no point to it (and LK none to track): not corrected.
        inv[total[0] * total[2] - total[1] ** 2 <= 1e-9 * (total[0] + total[2]) ** 2] = 0.0
        moments = np.empty((m, 2, 4))  # Σₓ g_a g_b x_c as (a, b·2 + c)
        moments[:, 0, :2], moments[:, 0, 2:] = first[0].T, first[1].T
        moments[:, 1, :2], moments[:, 1, 2:] = first[1].T, first[2].T
        self.deform[inside] = inv @ moments
        self.gain[inside] = SCHARR_SCALE * (inv @ total[3:5].T[:, :, None])[:, :, 0]
        self.slopes[inside] = total[5:7].T / SCHARR_SCALE
        self.sums[inside] = np.maximum(total[7], 1.0)

    def brightening(self, idx: np.ndarray, frame: np.ndarray, px: np.ndarray) -> np.ndarray:
        """α (m,) of tracks idx found at px in frame: how much brighter their windows are there than in the
        keyframe. The window is summed at the nearest pixel and moved on to px by the template's slope (a window's
        sum changes by its edges' contrast per pixel: a percent of it over half a pixel)."""
        h, w = frame.shape[:2]
        half = self.half
        r = np.clip(np.rint(px).astype(np.intp), half + 1, (w - half - 2, h - half - 2))
        window = _window(half, w)[1]
        s = np.ascontiguousarray(frame).ravel()[window + (r[:, 1] * w + r[:, 0])].sum(axis=0)
        return (s + ((px - r) * self.slopes[idx]).sum(axis=1)) / self.sums[idx] - 1.0


class FloorJacobians:
    """d floor / d pixel (n, 2, 2) of a camera's pixel-to-floor map, rolling shutter included: the lens and the
    perspective from a table of every pixel's (central differences, computed once; the map bends by a thousandth
    over a pixel), the shutter's part (each row's floor moved on by the motion over its time offset) per call."""

    def __init__(self, camera: CameraModel, floor_lut: np.ndarray | None = None) -> None:
        self.camera = camera
        if floor_lut is None:
            v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
            floor_lut = camera.pixel_to_floor(np.column_stack([u.ravel(), v.ravel()]))
        lut = floor_lut.reshape(camera.height, camera.width, 2)
        d_dv, d_du = np.gradient(lut, axis=(0, 1))
        self._table = np.stack([d_du, d_dv], axis=-1).astype(np.float32)  # (h, w, 2 floor, 2 pixel)
        self._row_rate = camera.readout_s / (camera.height - 1) if camera.height > 1 else 0.0  # s per row

    def at(self, px: np.ndarray, floor: np.ndarray, vel: Pose2) -> np.ndarray:
        """At pixels px whose floor points (before the shutter's correction) are floor, the robot moving at vel."""
        cam = self.camera
        u = np.clip(np.rint(px[:, 0]).astype(np.intp), 0, cam.width - 1)
        v = np.clip(np.rint(px[:, 1]).astype(np.intp), 0, cam.height - 1)
        jac = self._table[v, u].astype(np.float64)
        if self._row_rate == 0.0:
            return jac
        vx, vy, w = vel
        # f' = f + dt(row)·(vx − w·f_y, vy + w·f_x): its derivative is (1 + dt·W)·J, W the turn's generator, plus the
        # motion times the row's time step along the rows.
        dt = cam.row_time_offsets_s(px[:, 1])[:, None]
        turned = np.empty_like(jac)
        turned[:, 0, :], turned[:, 1, :] = -w * jac[:, 1, :], w * jac[:, 0, :]
        jac += dt[:, :, None] * turned
        jac[:, 0, 1] += self._row_rate * (vx - w * floor[:, 1])
        jac[:, 1, 1] += self._row_rate * (vy + w * floor[:, 0])
        return jac


def deformation(kf_jac_inv: np.ndarray, cur_jac: np.ndarray, yaw: float) -> np.ndarray:
    """D = 1 − A⁻¹ (n, 2, 2) for each track, A the local map from keyframe pixels to current ones.

    A keyframe floor point f maps to Rᵀ(f − t) in the current body frame (R the turn by yaw since the keyframe),
    so dp/dq = (dF/dp)⁻¹ R dF/dq, F the camera's pixel-to-floor map at each end. A track whose keyframe end has
    no Jacobian (inverse2's zeros: a pixel that does not see the floor) gets no deformation, not D = 1."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    d = _EYE - kf_jac_inv @ rot @ cur_jac
    d[~kf_jac_inv.any(axis=(1, 2))] = 0.0
    d[~np.isfinite(d).all(axis=(1, 2))] = 0.0
    return d


def bias(templates: Templates, idx: np.ndarray, deform: np.ndarray, brightening: np.ndarray) -> np.ndarray:
    """The first-order bias (m, 2) of tracks idx, pixels, under their deformations and brightenings: what to take
    off each tracked position."""
    d = (templates.deform[idx] @ deform.reshape(-1, 4, 1))[:, :, 0]
    return d - brightening[:, None] * templates.gain[idx]
