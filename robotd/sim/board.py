"""Renders a printed ChArUco board as the camera sees it, for testing `robotd calibrate-camera`.

The render is an inverse mapping, as robotd/sim/render.py renders the floor: every output pixel is split into
sub-pixels, each sub-pixel is undistorted with the TRUE lens (a Newton iteration on the OpenCV distortion model,
not OpenCV's own undistortion) and its ray meets the board's plane at the view's pose; the board image is sampled
there and the sub-pixels are averaged (the sensor integrates over the pixel). Lens blur, motion blur and the
simulator's read and shot noise follow. Nothing projects the board's corners with cv2.projectPoints, so the
calibration that reads these images has to find and refine the corners itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from robotd.offline.calibrate_camera import BoardSpec
from robotd.sim.render import Lens, illumination, undistort_points

# Board image resolution for sampling: 0.05 mm a texel, finer than a sub-pixel's footprint at 0.1 m.
TEXELS_PER_M = 20_000
PAPER_MARGIN_M = 0.01  # white paper around the printed board
BEHIND_LEVEL = 0.35  # what lies beyond the paper (a table, the floor), relative to white


@dataclass(frozen=True)
class View:
    """Where the board is in one view: board-to-camera rotation (Rodrigues) and translation in metres (OpenCV's
    rvec/tvec: a board point X appears at R·X + t in the camera frame), and the view's motion blur."""

    rvec: tuple[float, float, float]
    tvec: tuple[float, float, float]
    blur_px: float = 0.0  # length of a straight motion-blur streak
    blur_angle_rad: float = 0.0


@dataclass(frozen=True)
class Look:
    """The photometric side of a render: paper and ink levels, lens blur and noise as the simulator makes them."""

    white: float = 200.0
    black: float = 30.0
    lens_blur_sigma_px: float = 0.6
    vignetting: float = 0.5  # 0 … 1: the simulator's corner falloff and LED hot spot (sim/render.py), as --all-effects
    noise_sigma: float = 2.0  # grey levels of read noise; shot noise grows with the level, as in sim/render.py
    supersample: int = 4


def _undistort(lens: Lens, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ideal normalised coordinates of distorted pixel positions (u, v), converged far below the corners'
    sub-pixel accuracy that the calibration is judged by."""
    return undistort_points(lens, u, v, tol_px=1e-6)


@lru_cache(maxsize=4)
def _rays(lens: Lens, supersample: int) -> np.ndarray:
    """Unit-z rays (H·S, W·S, 3) of every sub-pixel: the same for every view of one lens, so computed once."""
    s = supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5  # sub-pixel centres around the pixel centre
    u = (np.arange(lens.width)[:, None] + offsets[None, :]).ravel()
    v = (np.arange(lens.height)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    x, y = _undistort(lens, uu, vv)
    rays = np.stack([x, y, np.ones_like(x)], axis=-1)
    rays.setflags(write=False)
    return rays


@lru_cache(maxsize=4)
def board_texture(board: BoardSpec) -> np.ndarray:
    """The board as printed, on its paper, at TEXELS_PER_M: float32 0 (ink) … 1 (paper)."""
    cols, rows = board.squares
    margin = round(PAPER_MARGIN_M * TEXELS_PER_M)
    size = (round(cols * board.square_m * TEXELS_PER_M) + 2 * margin,
            round(rows * board.square_m * TEXELS_PER_M) + 2 * margin)  # fmt: skip
    img = board.cv_board().generateImage(size, marginSize=margin, borderBits=1)
    tex = img.astype(np.float32) / 255.0
    tex.setflags(write=False)
    return tex


def render_view(board: BoardSpec, lens: Lens, view: View, look: Look = Look(), *, seed: int = 0) -> np.ndarray:
    """The grey uint8 image (lens.height, lens.width) of the board at `view`, through `lens`."""
    rays = _rays(lens, look.supersample)
    r, _ = cv2.Rodrigues(np.asarray(view.rvec, dtype=np.float64))
    t = np.asarray(view.tvec, dtype=np.float64)
    # In board coordinates the camera centre is c = -Rᵀt and a ray d runs along Rᵀd; it meets z = 0 at
    # c + s·Rᵀd with s = -c_z / (Rᵀd)_z.
    c = -r.T @ t
    d = rays @ r  # rows: (Rᵀ d)ᵀ
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -c[2] / d[..., 2]
    bx = c[0] + s * d[..., 0]
    by = c[1] + s * d[..., 1]
    hit = s > 0  # a ray that meets the plane behind the camera sees no board
    margin = PAPER_MARGIN_M * TEXELS_PER_M
    # Texel centres sit at half-texel offsets (the board's corner (0, 0) is the texture's top-left edge).
    map_x = np.where(hit, bx * TEXELS_PER_M + margin - 0.5, -1e6).astype(np.float32)
    map_y = np.where(hit, by * TEXELS_PER_M + margin - 0.5, -1e6).astype(np.float32)
    tex = board_texture(board)
    sub = cv2.remap(tex, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=BEHIND_LEVEL)
    ss = look.supersample
    img = sub.reshape(lens.height, ss, lens.width, ss).mean(axis=(1, 3))  # the pixel integrates its area
    img = look.black + (look.white - look.black) * img
    if look.vignetting:
        img = img * illumination(lens, look.vignetting)
    if view.blur_px > 0:
        img = _motion_blur(img, view.blur_px, view.blur_angle_rad)
    if look.lens_blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), look.lens_blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
    if look.noise_sigma:
        rng = np.random.default_rng(seed)
        sigma = np.sqrt(look.noise_sigma**2 + (look.noise_sigma**2 / 128.0) * np.maximum(img, 0.0))
        img = img + sigma * rng.standard_normal(img.shape).astype(np.float32)
    return cv2.convertScaleAbs(np.clip(img, 0, 255))


def _motion_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """A straight streak of `length_px`, as a hand moving the board during the exposure makes."""
    n = max(3, 2 * math.ceil(length_px) + 1)
    kernel = np.zeros((n, n), np.float32)
    half = length_px / 2.0
    for a in np.linspace(-half, half, 4 * n):
        x, y = (n - 1) / 2 + a * math.cos(angle_rad), (n - 1) / 2 + a * math.sin(angle_rad)
        cv2.circle(kernel, (round(x * 16), round(y * 16)), 0, 1.0, -1, shift=4)
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE)


def calibration_views(
    board: BoardSpec,
    lens: Lens,
    n: int,
    *,
    seed: int = 0,
    max_tilt_deg: float = 45.0,
    distance_m: tuple[float, float] = (0.12, 0.24),
    max_blur_px: float = 1.0,
) -> list[View]:
    """n views of the board as someone moving it under the camera takes them: its centre over a spread of
    points of the image (corners included), at a spread of distances, tilted up to max_tilt_deg about a random
    axis and turned in its plane."""
    rng = np.random.default_rng(seed)
    cols, rows = board.squares
    centre_b = np.array([cols * board.square_m / 2.0, rows * board.square_m / 2.0, 0.0])
    views = []
    # Aim points from a stratified grid over the image so that the views cover it, corners included.
    grid = [(gx, gy) for gy in range(3) for gx in range(3)]
    for i in range(n):
        gx, gy = grid[i % len(grid)]
        u = (gx + rng.uniform(0.1, 0.9)) / 3.0 * lens.width
        v = (gy + rng.uniform(0.1, 0.9)) / 3.0 * lens.height
        x, y = _undistort(lens, np.array([u]), np.array([v]))
        ray = np.array([x[0], y[0], 1.0])
        ray /= np.linalg.norm(ray)
        dist = rng.uniform(*distance_m)
        # Facing the camera (board z away from it), then tilted and turned.
        tilt = math.radians(max_tilt_deg) * math.sqrt(rng.uniform(0.05, 1.0))
        axis_angle = rng.uniform(0, 2 * math.pi)
        spin = rng.uniform(-math.pi, math.pi)
        r_spin, _ = cv2.Rodrigues(np.array([0.0, 0.0, spin]))
        r_tilt, _ = cv2.Rodrigues(tilt * np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0]))
        r = r_tilt @ r_spin
        t = dist * ray - r @ centre_b
        rvec, _ = cv2.Rodrigues(r)
        blur = rng.uniform(0.0, max_blur_px)
        views.append(View(tuple(float(a) for a in rvec.ravel()), tuple(float(a) for a in t), blur,
                          float(rng.uniform(0, math.pi))))  # fmt: skip
    return views


# ---------------------------------------------------------------------------------------------------------------
# Trials: views rendered through a known camera, calibrated, compared with the truth


def true_lens() -> Lens:
    """The camera the trials render through: 320×240, focal lengths 0.5 % apart, the principal point off the
    centre, the simulator's barrel distortion (~10 % in the corners)."""
    from robotd.sim.simulate import TYPICAL_DISTORTION

    return Lens(320, 240, 318.6, 317.1, 162.3, 117.8, TYPICAL_DISTORTION)


def write_views(folder, board: BoardSpec, lens: Lens, n: int, *, seed: int = 0, look: Look = Look()) -> list[View]:
    """n rendered views as view000.png … in folder (created); returns their poses."""
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    views = calibration_views(board, lens, n, seed=seed)
    for i, v in enumerate(views):
        cv2.imwrite(str(folder / f"view{i:03d}.png"), render_view(board, lens, v, look, seed=seed * 1000 + i))
    return views


def compare(result: dict, lens: Lens) -> dict:
    """A calibration summary (calibrate_camera.summary) against the lens it was rendered through: the errors the
    issue's targets are stated in (fx, fy in %, cx, cy in px, the whole model's mapping in px, RMS reprojection)."""
    from robotd.offline.calibrate_camera import CameraIntrinsics, mapping_error_px

    i = result["intrinsics"]
    w, h = result["output_size"]
    est = CameraIntrinsics(w, h, i["fx"], i["fy"], i["cx"], i["cy"], tuple(result["distortion"]))
    truth = CameraIntrinsics(lens.width, lens.height, lens.fx, lens.fy, lens.cx, lens.cy, lens.distortion)
    if (w, h) != (lens.width, lens.height):
        truth = truth.scaled_to(w, h)
    mapping = mapping_error_px(est, truth)
    return {
        "fx_err_pct": 100.0 * (est.fx / truth.fx - 1.0),
        "fy_err_pct": 100.0 * (est.fy / truth.fy - 1.0),
        "cx_err_px": est.cx - truth.cx,
        "cy_err_px": est.cy - truth.cy,
        "map_max_px": mapping["max_px"],
        "map_rms_px": mapping["rms_px"],
        "rms_px": result["rms_px"],
    }
