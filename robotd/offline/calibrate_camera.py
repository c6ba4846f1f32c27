"""`robotd calibrate-camera`: the camera's intrinsics and OpenCV distortion from views of a ChArUco board.

OpenCV does the work: cv2.aruco.CharucoDetector finds the markers and the chessboard corners between them (with
its sub-pixel refinement), cv2.calibrateCameraExtended fits the pinhole model with k1, k2, p1, p2 (and k3 with --k3) and
gives each parameter's standard deviation. What is robotd's own is which views go in (a recording at 60–120 fps holds
hundreds of nearly identical frames; the fit wants a spread of positions, distances and tilts), how much of the
image the corners covered, the refusal of too few views, and scaling the result to the daemon's output size.

A board is named by a SPEC string, `charuco:COLSxROWS:SQUARE:MARKER:DICT[:legacy]`, e.g. the default
`charuco:16x12:12mm:8mm:DICT_4X4_100`: squares across and down, the square's and the marker's side (mm or m),
the ArUco dictionary, and `legacy` for boards drawn by OpenCV before 4.6 (or calib.io) with an even number of rows.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from robotd.errors import EXIT_DATAERR, EXIT_OK, InputMissing, OutputError, RobotdError, Unavailable, UsageError
from robotd.estimator.camera_model import undistort

# Sized for a camera 0.1–0.3 m above the floor (320×240 sees about 0.2 m × 0.15 m of a board 0.2 m away):
# 12 mm squares put up to 165 corners into a view, while a marker (8 mm, 6 cells with its border) keeps about
# 2 px a cell at 0.2 m; 16×12 squares (192 × 144 mm) fill a view at 0.25 m and fit on A4. The 2 mm of white
# around each marker keeps the marker's edges out of the corners' refinement windows (docs/calibration.md).
DEFAULT_BOARD = "charuco:16x12:12mm:8mm:DICT_4X4_100"
MIN_VIEWS = 8  # fewer views than this do not pin down 9 intrinsic parameters with their tilts
MIN_CORNERS = 12  # a view with fewer corners is not used (and its pose is poorly determined)
MAX_VIEWS = 40  # the views the fit takes at most, picked for spread
MAX_CANDIDATES = 400  # frames of a recording that are searched for the board, evenly spaced
COVERAGE_GRID = (8, 6)  # cells across and down in which the corners' coverage of the image is counted
POOR_COVERAGE = 0.75  # a warning below this share of cells
DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")


class CalibrationError(RobotdError, ValueError):
    """The views cannot give a calibration: too few of them, the board not found, sizes that do not agree."""

    exit_code = EXIT_DATAERR


# ---------------------------------------------------------------------------------------------------------------
# The board


@dataclass(frozen=True)
class BoardSpec:
    squares: tuple[int, int]  # columns (across), rows (down)
    square_m: float
    marker_m: float
    dictionary: str
    legacy: bool = False

    @classmethod
    def parse(cls, spec: str) -> BoardSpec:
        """A SPEC string, or UsageError (64) saying what is wrong with it."""
        parts = spec.strip().split(":")
        form = "charuco:COLSxROWS:SQUARE:MARKER:DICT[:legacy], e.g. " + DEFAULT_BOARD
        if len(parts) not in (5, 6) or parts[0].lower() != "charuco" or (len(parts) == 6 and parts[5] != "legacy"):
            raise UsageError(f"--board {spec!r}: expected {form}")
        m = re.fullmatch(r"(\d+)x(\d+)", parts[1].lower())
        if not m or min(int(m[1]), int(m[2])) < 3:
            raise UsageError(f"--board {spec!r}: squares must be COLSxROWS, each at least 3, e.g. 16x12")
        square, marker = (_length(spec, p) for p in parts[2:4])
        if not marker < square:
            raise UsageError(f"--board {spec!r}: the marker ({parts[3]}) must be smaller than the square ({parts[2]})")
        name = parts[4].upper()
        if not name.startswith("DICT_") or not isinstance(getattr(cv2.aruco, name, None), int):
            raise UsageError(f"--board {spec!r}: unknown ArUco dictionary {parts[4]!r} (e.g. DICT_4X4_100, "
                             "DICT_5X5_100)")  # fmt: skip
        board = cls((int(m[1]), int(m[2])), square, marker, name, len(parts) == 6)
        markers = (board.squares[0] * board.squares[1]) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0]
        if markers > size:
            raise UsageError(f"--board {spec!r}: {markers} markers do not fit into {name} ({size} markers)")
        return board

    def __str__(self) -> str:
        mm = [f"{v * 1000:g}mm" for v in (self.square_m, self.marker_m)]
        tail = ":legacy" if self.legacy else ""
        return f"charuco:{self.squares[0]}x{self.squares[1]}:{mm[0]}:{mm[1]}:{self.dictionary}{tail}"

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares[0] * self.square_m, self.squares[1] * self.square_m

    @property
    def corners(self) -> int:
        return (self.squares[0] - 1) * (self.squares[1] - 1)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(self.squares, self.square_m, self.marker_m, d)
        board.setLegacyPattern(self.legacy)
        return board


def _length(spec: str, text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d*)?)\s*(mm|m)", text.strip().lower())
    if not m or float(m[1]) <= 0:
        raise UsageError(f"--board {spec!r}: {text!r} is not a length such as 12mm or 0.012m")
    return float(m[1]) / (1000.0 if m[2] == "mm" else 1.0)


# ---------------------------------------------------------------------------------------------------------------
# Detection


@dataclass(frozen=True)
class Detection:
    """The board's corners found in one image: pixel positions (N, 2) and their ids in the board."""

    index: int  # frame number in a recording, position in the sorted folder
    name: str
    corners: np.ndarray
    ids: np.ndarray


class Detector:
    def __init__(self, board: BoardSpec) -> None:
        self.board = board
        self.cv_board = board.cv_board()
        params = cv2.aruco.DetectorParameters()
        # Refine the markers' corners too, so that the chessboard corners interpolated from them start close to
        # their saddle points: on the rendered views the contour method gave 0.13-0.17 px RMS against 0.17-0.19
        # px for cornerSubPix on the markers (docs/calibration.md).
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
        charuco = cv2.aruco.CharucoParameters()
        charuco.tryRefineMarkers = True
        self._detector = cv2.aruco.CharucoDetector(self.cv_board, charuco, params)
        self._object = self.cv_board.getChessboardCorners().astype(np.float64)

    def detect(self, image: np.ndarray, index: int = 0, name: str = "") -> Detection | None:
        corners, ids, _, _ = self._detector.detectBoard(image)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        return Detection(index, name, corners.reshape(-1, 2).astype(np.float64), ids.ravel().astype(np.int64))

    def object_points(self, det: Detection) -> np.ndarray:
        return self._object[det.ids]


# ---------------------------------------------------------------------------------------------------------------
# The camera model and its comparison


@dataclass(frozen=True)
class CameraIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled_to(self, width: int, height: int) -> CameraIntrinsics:
        """The same camera at another output size of the same aspect ratio (the ISP scales the whole image): pixel
        centres map as u' = (u + 0.5)·s − 0.5; the distortion, in normalised coordinates, does not change."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.5 / max(width, height):
            raise CalibrationError(f"the views are {self.width}×{self.height} but the output is {width}×{height}, "
                                   "another aspect ratio: the sensor crop differs and the intrinsics do not carry "
                                   "over; take the views at the output size")  # fmt: skip
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                                (self.cy + 0.5) * sy - 0.5, self.distortion)  # fmt: skip

    def rays(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (N, 2) of pixels (N, 2), iterated to convergence."""
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        d = np.asarray(self.distortion, dtype=np.float64)
        return undistort(pts, self.matrix, d, None, criteria).reshape(-1, 2)


def mapping_error_px(estimate: CameraIntrinsics, truth: CameraIntrinsics, step: int = 1) -> dict:
    """How far the estimated model puts each pixel's ray from where the true camera puts it, in pixels.

    For every pixel (every `step`-th in each direction) both models give the undistorted normalised ray; their
    difference, times the true focal lengths, is the error in pixels of an ideal camera. The mean difference
    (a common shift of every ray: the principal point against a slight tilt of the camera) is removed first,
    as the mount calibration absorbs it. Returns the largest and the RMS remaining error and the shift."""
    if (estimate.width, estimate.height) != (truth.width, truth.height):
        estimate = estimate.scaled_to(truth.width, truth.height)
    v, u = np.mgrid[0 : truth.height : step, 0 : truth.width : step]
    pixels = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    diff = (estimate.rays(pixels) - truth.rays(pixels)) * (truth.fx, truth.fy)
    shift = diff.mean(axis=0)
    err = np.hypot(*(diff - shift).T)
    return {"max_px": float(err.max()), "rms_px": float(np.sqrt(np.mean(err**2))),
            "shift_px": [float(shift[0]), float(shift[1])]}  # fmt: skip


# ---------------------------------------------------------------------------------------------------------------
# Views: a recording or a folder of images


@dataclass(frozen=True)
class Views:
    """The images a calibration may look at: lazily read, so a long recording never sits in memory."""

    source: Path
    size: tuple[int, int]  # width, height
    names: list[str]
    _read: Callable[[int], np.ndarray]  # index -> grey uint8 image

    def __len__(self) -> int:
        return len(self.names)

    def image(self, i: int) -> np.ndarray:
        return self._read(i)


def open_views(source: Path) -> Views:
    """A robotd-recording/1 directory (with recording.yaml) or a folder of png/jpg images of one size."""
    if not source.exists():
        raise InputMissing(f"{source}: no such recording or folder of images")
    if not source.is_dir():
        raise CalibrationError(f"{source}: is not a directory; give a robotd recording or a folder of images")
    if (source / "recording.yaml").exists():
        from robotd import recording

        rec = recording.load(source, with_truth=False)
        cam = rec.camera
        return Views(source, (cam.width, cam.height), [f"frame {i}" for i in range(len(rec))],
                     lambda i: np.asarray(rec.frames[i]))  # fmt: skip
    files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise CalibrationError(f"{source}: holds neither recording.yaml nor any image ({', '.join(IMAGE_SUFFIXES)})")

    def read(i: int) -> np.ndarray:
        img = cv2.imread(str(files[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{files[i]}: cannot be read as an image")
        if (img.shape[1], img.shape[0]) != size:
            raise CalibrationError(f"{files[i]}: is {img.shape[1]}×{img.shape[0]}, the first image {files[0].name} "
                                   f"{size[0]}×{size[1]}; take every view at one size")  # fmt: skip
        return img

    first = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
    if first is None:
        raise CalibrationError(f"{files[0]}: cannot be read as an image")
    size = (first.shape[1], first.shape[0])
    return Views(source, size, [p.name for p in files], read)


def find_boards(views: Views, detector: Detector, progress=None) -> tuple[list[Detection], int]:
    """The board's corners in up to MAX_CANDIDATES evenly spaced views (at 60-120 fps neighbouring frames are
    the same view); returns the detections and how many views were searched."""
    n = len(views)
    picks = np.unique(np.linspace(0, n - 1, min(n, MAX_CANDIDATES)).round().astype(int)) if n else []
    found = []
    for k, i in enumerate(picks):
        det = detector.detect(views.image(int(i)), int(i), views.names[int(i)])
        if det is not None:
            found.append(det)
        if progress is not None and (k % 25 == 0 or k == len(picks) - 1):
            progress(k + 1, len(picks), len(found))
    return found, len(picks)


# ---------------------------------------------------------------------------------------------------------------
# Which views go in


def _pose_descriptor(det: Detection, object_points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Where the board is in a view, as numbers of similar spread: its corners' centre in the image (0…1), its
    tilt (the board normal's x and y in the camera frame: ±0.7 at 45°) and its distance (log). The pose comes
    from a nominal camera (focal length = image width, about the OV5647's 53°): good enough to tell views apart."""
    w, h = size
    k = np.array([[w, 0.0, (w - 1) / 2.0], [0.0, w, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    ok, rvec, tvec = cv2.solvePnP(object_points, det.corners, k, None, flags=cv2.SOLVEPNP_IPPE)
    centre = det.corners.mean(axis=0) / (w, h)
    if not ok:
        return np.array([*centre, 0.0, 0.0, 0.0])
    normal = cv2.Rodrigues(rvec)[0][:, 2]
    normal = normal if normal[2] > 0 else -normal
    return np.array([centre[0], centre[1], normal[0], normal[1], 0.5 * math.log(max(float(tvec[2, 0]), 1e-3))])


def select_views(dets: list[Detection], detector: Detector, size: tuple[int, int], max_views: int) -> list[Detection]:
    """Up to max_views views spread over positions in the image, tilts and distances: farthest-point sampling on
    _pose_descriptor, starting from the view with the most corners and favouring views with many corners."""
    if len(dets) <= max_views:
        return list(dets)
    desc = np.array([_pose_descriptor(d, detector.object_points(d), size) for d in dets])
    counts = np.array([len(d.ids) for d in dets], dtype=np.float64)
    weight = 0.5 + 0.5 * counts / counts.max()
    chosen = [int(np.argmax(counts))]
    nearest = np.linalg.norm(desc - desc[chosen[0]], axis=1)
    while len(chosen) < max_views:
        score = nearest * weight
        score[chosen] = -1.0
        best = int(np.argmax(score))
        chosen.append(best)
        nearest = np.minimum(nearest, np.linalg.norm(desc - desc[best], axis=1))
    return [dets[i] for i in sorted(chosen)]


def coverage(dets: list[Detection], size: tuple[int, int]) -> tuple[float, list[str]]:
    """The share of COVERAGE_GRID cells with at least one corner, and which of the image's corner cells had none
    (where the distortion is then extrapolated)."""
    w, h = size
    gx, gy = COVERAGE_GRID
    pts = np.vstack([d.corners for d in dets])
    cx = np.clip((pts[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((pts[:, 1] / h * gy).astype(int), 0, gy - 1)
    seen = np.zeros((gy, gx), bool)
    seen[cy, cx] = True
    names = {(0, 0): "top left", (0, gx - 1): "top right", (gy - 1, 0): "bottom left", (gy - 1, gx - 1): "bottom right"}
    return float(seen.mean()), [name for cell, name in names.items() if not seen[cell]]


# ---------------------------------------------------------------------------------------------------------------
# The fit


@dataclass(frozen=True)
class Fit:
    camera: CameraIntrinsics
    std: np.ndarray  # fx, fy, cx, cy, k1, k2, p1, p2, k3 (0 where fixed)
    rms_px: float
    per_view_px: np.ndarray


def fit(dets: list[Detection], detector: Detector, size: tuple[int, int], *, k3: bool) -> Fit:
    obj = [detector.object_points(d).astype(np.float32) for d in dets]
    img = [d.corners.astype(np.float32) for d in dets]
    flags = 0 if k3 else cv2.CALIB_FIX_K3
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, k, d, _, _, std, _, per_view = cv2.calibrateCameraExtended(obj, img, size, None, None, flags=flags,
                                                                        criteria=criteria)  # fmt: skip
    except cv2.error as e:
        raise CalibrationError(f"OpenCV could not fit a camera to the {len(dets)} views ({e.err}); take views with "
                               "the board tilted different ways") from None  # fmt: skip
    d = d.ravel()[:5]
    cam = CameraIntrinsics(size[0], size[1], float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                           tuple(float(v) for v in d))  # fmt: skip
    return Fit(cam, std.ravel()[:9].copy(), float(rms), per_view.ravel().copy())


def calibrate(views: Views, board: BoardSpec, *, k3: bool = False, max_views: int = MAX_VIEWS,
              progress=None) -> dict:  # fmt: skip
    """The calibration at the views' own size, as a dict (see docs/calibration.md), and the Fit behind it."""
    # calibrateCamera sums its views in parallel in an order that changes the last bits; one thread repeats.
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        return _calibrate(views, board, k3=k3, max_views=max_views, progress=progress)
    finally:
        cv2.setNumThreads(threads)


def _calibrate(views: Views, board: BoardSpec, *, k3: bool, max_views: int, progress) -> dict:
    detector = Detector(board)
    found, searched = find_boards(views, detector, progress)
    if len(found) < MIN_VIEWS:
        raise CalibrationError(f"{views.source}: the board {board} is in only {len(found)} of {searched} views "
                               f"searched with at least {MIN_CORNERS} corners; {MIN_VIEWS} are needed (is --board "
                               "the printed board? is it in focus and lit?)")  # fmt: skip
    chosen = select_views(found, detector, views.size, max_views)
    result = fit(chosen, detector, views.size, k3=k3)
    # A view whose corners the model cannot follow (a misread corner, a blurred frame) is dropped, once.
    limit = max(3.0 * float(np.median(result.per_view_px)), 1.0)
    keep = [d for d, e in zip(chosen, result.per_view_px, strict=True) if e <= limit]
    dropped = [d.name for d, e in zip(chosen, result.per_view_px, strict=True) if e > limit]
    if dropped:
        if len(keep) < MIN_VIEWS:
            raise CalibrationError(f"{views.source}: only {len(keep)} views fit one camera model ({len(dropped)} "
                                   f"off by more than {limit:.2f} px RMS); {MIN_VIEWS} are needed")  # fmt: skip
        chosen = keep
        result = fit(chosen, detector, views.size, k3=k3)
    # The other radial model shows how well the corners pin the image down where they did not reach.
    other = fit(chosen, detector, views.size, k3=not k3)
    spread = mapping_error_px(other.camera, result.camera, step=4)["max_px"]
    share, bare = coverage(chosen, views.size)
    warnings = []
    if share < POOR_COVERAGE:
        warnings.append(f"the corners covered only {share:.0%} of the image ({COVERAGE_GRID[0]}×{COVERAGE_GRID[1]} "
                        "cells): move the board into every part of the image")  # fmt: skip
    if bare:
        warnings.append(f"no corner reached the {', '.join(bare)} of the image: the distortion there is "
                        "extrapolated; hold the board so that it fills those corners too")  # fmt: skip
    if spread > 2.0:
        warnings.append(f"the fits with and without k3 differ by up to {spread:.1f} px: parts of the image are not "
                        "pinned down by the views")  # fmt: skip
    if result.rms_px > 0.5:
        warnings.append(f"RMS reprojection error {result.rms_px:.2f} px is high for a printed board: is it flat, "
                        "in focus, its squares the size --board says?")  # fmt: skip
    return {
        "fit": result,
        "views_searched": searched,
        "views_with_board": len(found),
        "views_used": len(chosen),
        "views_dropped": dropped,
        "corners_per_view": round(float(np.mean([len(d.ids) for d in chosen])), 1),
        "coverage": round(share, 3),
        "model_spread_px": round(spread, 3),
        "warnings": warnings,
    }


def summary(source: Path, board: BoardSpec, out: dict, output_size: tuple[int, int], *, k3: bool) -> dict:
    """The JSON summary: the calibration at output_size (scaled from the views' size if they differ)."""
    f: Fit = out["fit"]
    cam = f.camera.scaled_to(*output_size)
    sx, sy = cam.width / f.camera.width, cam.height / f.camera.height
    s = f.std
    names = DISTORTION_NAMES if k3 else DISTORTION_NAMES[:4]
    counts = {k: out[k] for k in ("views_searched", "views_with_board", "views_used", "views_dropped",
                                  "corners_per_view", "coverage", "model_spread_px", "warnings")}  # fmt: skip
    std = {"fx": s[0] * sx, "fy": s[1] * sy, "cx": s[2] * sx, "cy": s[3] * sy}
    return {
        "source": str(source),
        "board": str(board),
        "image_size": [f.camera.width, f.camera.height],
        "output_size": [cam.width, cam.height],
        "rms_px": round(f.rms_px, 4),
        "intrinsics": {k: round(getattr(cam, k), 4) for k in ("fx", "fy", "cx", "cy")},
        "intrinsics_std": {k: round(float(v), 4) for k, v in std.items()},
        "distortion": [round(v, 6) for v in cam.distortion],
        "distortion_std": {n: round(float(s[4 + i]), 6) for i, n in enumerate(names)},
        "model": " ".join(names),
        **counts,
    }


# ---------------------------------------------------------------------------------------------------------------
# The printable board

PRINT_DPI = 600
PAGE_MM = (297.0, 210.0)  # A4 landscape; the default board (192 × 144 mm) also fits US Letter's 279 × 216 mm


def board_sheet(board: BoardSpec, dpi: int = PRINT_DPI) -> np.ndarray:
    """The page to print, grey uint8 at dpi: the board centred, its SPEC, dimensions and a 100 mm scale bar in the
    margin (measure both after printing: a printer that scales the page changes the squares)."""
    px_per_mm = dpi / 25.4
    bw, bh = (v * 1000.0 for v in board.size_m)
    page_w, page_h = (max(p, b + 40.0) for p, b in zip(PAGE_MM, (bw, bh), strict=True))  # a larger board: a larger page
    sheet = np.full((round(page_h * px_per_mm), round(page_w * px_per_mm)), 255, np.uint8)
    img = board.cv_board().generateImage((round(bw * px_per_mm), round(bh * px_per_mm)), marginSize=0, borderBits=1)
    top, left = round((page_h - bh) / 2.0 * px_per_mm), round((page_w - bw) / 2.0 * px_per_mm)
    sheet[top : top + img.shape[0], left : left + img.shape[1]] = img
    mm = lambda v: round(v * px_per_mm)  # noqa: E731 - a unit, read as one
    font, scale, thick = cv2.FONT_HERSHEY_SIMPLEX, 2.6 * mm(1) / 24.0, max(1, mm(0.35))
    lines = [
        f"robotd calibrate-camera --board {board}",
        f"{board.squares[0]} x {board.squares[1]} squares of {board.square_m * 1000:g} mm, markers "
        f"{board.marker_m * 1000:g} mm, board {bw:g} x {bh:g} mm. Print at 100 % ({dpi} dpi); glue flat.",
    ]
    for n, text in enumerate(lines):
        cv2.putText(sheet, text, (left, top - mm(4) - (len(lines) - 1 - n) * mm(5)), font, scale, 0, thick, cv2.LINE_AA)
    # The scale bar under the board, ticked every 10 mm: a square that does not measure the SPEC's size means the
    # printer scaled; then give the measured sizes in --board.
    y = top + img.shape[0] + mm(8)
    cv2.line(sheet, (left, y), (left + mm(100), y), 0, thick)
    for t in range(11):
        cv2.line(sheet, (left + mm(10 * t), y), (left + mm(10 * t), y - mm(3 if t % 5 else 5)), 0, thick)
    cv2.putText(sheet, "100 mm", (left + mm(103), y), font, scale, 0, thick, cv2.LINE_AA)
    return sheet


def make_board(out: Path, board: BoardSpec) -> dict:
    suffix = out.suffix.lower()
    if suffix not in (".png", ".pdf"):
        raise UsageError(f"--make-board {out}: give a .png or a .pdf file")
    sheet = board_sheet(board)
    h, w = sheet.shape
    try:
        if suffix == ".png":
            if not cv2.imwrite(str(out), sheet):
                raise OutputError(f"cannot write {out}")
        else:
            _write_pdf(out, sheet)
    except OSError as e:
        raise OutputError(f"cannot write {out}: {e.strerror or e}") from None
    return {"board": str(board), "out": str(out), "dpi": PRINT_DPI,
            "page_mm": [round(w * 25.4 / PRINT_DPI, 1), round(h * 25.4 / PRINT_DPI, 1)],
            "board_mm": [round(v * 1000, 1) for v in board.size_m], "corners": board.corners}  # fmt: skip


def _write_pdf(out: Path, sheet: np.ndarray) -> None:
    """One page of the sheet's physical size, the sheet as a lossless bilevel (CCITT G4) image, through Pillow
    (matplotlib's dependency, in the laptop extra); a PNG needs nothing more."""
    try:
        from PIL import Image
    except ImportError:
        raise Unavailable("a PDF board needs Pillow: pip install 'robotd[laptop]', or write a .png") from None
    Image.fromarray(sheet > 127).save(out, "PDF", resolution=float(PRINT_DPI))


# ---------------------------------------------------------------------------------------------------------------
# The command


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[x×](\d+)", text.strip().lower())
    if not m or min(int(m[1]), int(m[2])) < 16:
        raise UsageError(f"--size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 320x240")
    return int(m[1]), int(m[2])


def _progress(done: int, total: int, found: int) -> None:
    if sys.stderr.isatty():
        end = "\n" if done == total else ""
        print(f"\rrobotd calibrate-camera: {done}/{total} views searched, board in {found}", end=end,
              file=sys.stderr, flush=True)  # fmt: skip


CALIBRATION_KEYS = ("camera.calibration.intrinsics.fx", "camera.calibration.intrinsics.fy",
                    "camera.calibration.intrinsics.cx", "camera.calibration.intrinsics.cy",
                    "camera.calibration.distortion")  # fmt: skip


# --write refuses a calibration beyond these (a board misread, a wrong --board size, the views in one corner)
WRITE_MAX_RMS_PX = 1.0
WRITE_MIN_COVERAGE = 0.5
WRITE_MAX_SPREAD_PX = 3.0


def doubtful(result: dict) -> list[str]:
    """Why a calibration should not go into a config unasked; empty if it may."""
    why = []
    if result["rms_px"] > WRITE_MAX_RMS_PX:
        why.append(f"RMS reprojection error {result['rms_px']:.2f} px > {WRITE_MAX_RMS_PX} px")
    if result["coverage"] < WRITE_MIN_COVERAGE:
        why.append(f"the corners covered {result['coverage']:.0%} of the image < {WRITE_MIN_COVERAGE:.0%}")
    if result["model_spread_px"] > WRITE_MAX_SPREAD_PX:
        why.append(f"fits with and without k3 differ by {result['model_spread_px']:.1f} px > {WRITE_MAX_SPREAD_PX} px")
    return why


def main(args) -> int:
    board = BoardSpec.parse(args.board or DEFAULT_BOARD)
    if args.make_board:
        if args.source or args.write:
            raise UsageError("--make-board writes a board and exits: give no SOURCE and no --write with it")
        print(json.dumps(make_board(Path(args.make_board), board)))
        return EXIT_OK
    if not args.source:
        raise UsageError("give SOURCE (a recording or a folder of images of the board), or --make-board OUT")
    from robotd.config import load
    from robotd.offline import config_edit

    config_path = args.write or args.config
    if args.write and args.config and Path(args.write) != Path(args.config):
        raise UsageError("--write CONFIG already names the config; give --config only without --write")
    if args.write:
        config_edit.check_can_set(Path(args.write), CALIBRATION_KEYS)  # before the work, not after it
    cfg = load(config_path) if config_path else None
    size = _size(args.size) if args.size else None
    if args.write and size is not None and size != (cfg.camera.width, cfg.camera.height):
        raise UsageError(f"--size {args.size} is not {args.write}'s camera size {cfg.camera.width}x"
                         f"{cfg.camera.height}: --write writes at the size the daemon uses")  # fmt: skip
    views = open_views(Path(args.source))
    if size is not None:
        output_size = size
    elif cfg is not None:
        output_size = (cfg.camera.width, cfg.camera.height)
    else:
        output_size = views.size
    out = calibrate(views, board, k3=args.k3, progress=_progress)
    result = summary(Path(args.source), board, out, output_size, k3=args.k3)
    if cfg is not None:
        c = cfg.camera.calibration
        was = CameraIntrinsics(cfg.camera.width, cfg.camera.height, c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx,
                               c.intrinsics.cy, tuple(c.distortion))  # fmt: skip
        now = out["fit"].camera.scaled_to(*output_size)
        result["was"] = {"intrinsics": c.intrinsics.model_dump(), "distortion": list(c.distortion),
                         "change_max_px": round(mapping_error_px(was, now, step=4)["max_px"], 3)}  # fmt: skip
    for w in result["warnings"]:
        print(f"robotd calibrate-camera: warning: {w}", file=sys.stderr)
    refused = None
    if args.write:
        doubts = doubtful(result)
        if doubts and not args.force:
            refused = CalibrationError(f"not written to {args.write}: {'; '.join(doubts)}; take better views, or "
                                       "give --force")  # fmt: skip
        else:
            i = result["intrinsics"]
            values = (i["fx"], i["fy"], i["cx"], i["cy"], result["distortion"])
            config_edit.set_values(Path(args.write), dict(zip(CALIBRATION_KEYS, values, strict=True)))
            result["written_to"] = args.write
    print(json.dumps(result))  # the numbers, written or not
    if refused is not None:
        raise refused
    return EXIT_OK
