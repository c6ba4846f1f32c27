"""Reading robotd-recording/1: every file validated before the first frame is used; one sentence per problem."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import yaml

from robotd.config import DISTORTION_LENGTHS
from robotd.errors import RecordingError, RecordingMissing
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.estimator.wheel import WheelEncoder
from robotd.recording.model import (
    FORMAT,
    IMU_HEADER,
    IMU_MOUNT_KEYS,
    MOUNT_KEYS,
    NPY_HEADER_BYTES,
    EncoderStream,
    ImuInfo,
    ImuStream,
    Recording,
)
from robotd.tum import read_tum


def _fail(path: Path, problem: str) -> RecordingError:
    return RecordingError(f"{path}: {problem}")


def _number(path: Path, section: dict, key: str, where: str, default: float | None = None) -> float:
    if key not in section:
        if default is not None:
            return default
        raise _fail(path, f"{where}.{key} is missing")
    value = section[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _fail(path, f"{where}.{key} must be a finite number, not {value!r}")
    return float(value)


def _mapping(path: Path, doc: dict, key: str, where: str) -> dict:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise _fail(path, f"{where}{key} must be a mapping" if key in doc else f"{where}{key} is missing")
    return value


def camera_from_yaml(path: Path, cam: dict) -> tuple[CameraModel, float]:
    """The CameraModel and nominal fps of a recording.yaml `camera:` section."""
    width = _number(path, cam, "width", "camera")
    height = _number(path, cam, "height", "camera")
    if width != int(width) or height != int(height) or width < 8 or height < 8:
        raise _fail(path, f"camera.width and camera.height must be whole numbers ≥ 8, not {width} × {height}")
    fps = _number(path, cam, "fps", "camera")
    readout = _number(path, cam, "readout_s", "camera", default=0.0)
    if fps <= 0 or readout < 0:
        raise _fail(path, "camera.fps must be > 0 and camera.readout_s ≥ 0")
    intr = _mapping(path, cam, "intrinsics", "camera.")
    fx, fy, cx, cy = (_number(path, intr, k, "camera.intrinsics") for k in ("fx", "fy", "cx", "cy"))
    if fx <= 0 or fy <= 0:
        raise _fail(path, "camera.intrinsics fx and fy must be > 0")
    dist = cam.get("distortion", [0.0] * 5)
    if (
        not isinstance(dist, list)
        or len(dist) not in DISTORTION_LENGTHS
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in dist)
    ):
        raise _fail(path, f"camera.distortion must be a list of 4, 5, 8, 12 or 14 numbers (k1, k2, p1, p2[, k3…]), "
                          f"not {dist}")  # fmt: skip
    # The mount is the calibration the floor's scale and direction come from: every key is required (the
    # writer always writes all five), never guessed.
    m = _mapping(path, cam, "mount", "camera.")
    mount = Mount(**{k: _number(path, m, k, "camera.mount") for k in MOUNT_KEYS})
    if mount.height_m <= 0 or abs(mount.pitch_rad) >= math.radians(80):
        raise _fail(path, "camera.mount.height_m must be > 0 and |pitch_rad| < 80°")
    model = CameraModel(
        width=int(width),
        height=int(height),
        intrinsics=Intrinsics(fx, fy, cx, cy),
        mount=mount,
        distortion=tuple(float(v) for v in dist),
        readout_s=readout,
    )
    return model, fps


def _csv_lines(path: Path, header: list[str], interrupted: bool) -> list[str]:
    """The lines of a CSV file after checking its exact header."""
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise _fail(path, "is not UTF-8 text") from None
    except OSError as e:
        raise _fail(path, f"cannot read it ({e.strerror or e})") from None
    if interrupted and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    lines = text.splitlines()
    if not lines or [h.strip() for h in lines[0].split(",")] != header:
        got = lines[0] if lines else "nothing"
        raise _fail(path, f"the header must be '{','.join(header)}', found {got!r}")
    return lines


def _read_int_csv(path: Path, header: list[str], *, interrupted: bool = False) -> np.ndarray:
    """Integer CSV with an exact header; (rows, len(header)) int64. In an interrupted recording a last line
    without its newline was cut off mid-write and is not read."""
    lines = _csv_lines(path, header, interrupted)
    rows = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(header):
            raise _fail(path, f"line {lineno} has {len(fields)} fields, expected {len(header)}: {line!r}")
        try:
            rows.append([int(f) for f in fields])
        except ValueError:
            raise _fail(path, f"line {lineno} is not whole numbers: {line!r}") from None
    return np.array(rows, dtype=np.int64).reshape(-1, len(header))


def _read_imu_csv(path: Path, *, interrupted: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """imu.csv: whole-number t_ns (M,) int64 and six finite numbers per row, (M, 6) float64."""
    lines = _csv_lines(path, IMU_HEADER, interrupted)
    times, values = [], []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        if len(fields) != len(IMU_HEADER):
            raise _fail(path, f"line {lineno} has {len(fields)} fields, expected {len(IMU_HEADER)}: {line!r}")
        try:
            times.append(int(fields[0]))
        except ValueError:
            raise _fail(path, f"line {lineno}: t_ns is not a whole number: {line!r}") from None
        try:
            row = [float(f) for f in fields[1:]]
        except ValueError:
            raise _fail(path, f"line {lineno} is not numbers: {line!r}") from None
        bad = [name for name, v in zip(IMU_HEADER[1:], row, strict=True) if not math.isfinite(v)]
        if bad:
            raise _fail(path, f"line {lineno}: {bad[0]} is not finite: {line!r}")
        values.append(row)
    return np.array(times, dtype=np.int64), np.array(values, dtype=np.float64).reshape(-1, 6)


def imu_from_yaml(path: Path, doc: dict) -> ImuInfo:
    """The ImuInfo of a recording.yaml `imu:` section; every key is required."""
    section = _mapping(path, doc, "imu", "")
    rate = _number(path, section, "rate_hz", "imu")
    if rate <= 0:
        raise _fail(path, f"imu.rate_hz must be > 0, not {rate}")
    m = _mapping(path, section, "mount", "imu.")
    return ImuInfo(rate, *(_number(path, m, k, "imu.mount") for k in IMU_MOUNT_KEYS))


def _strictly_increasing(path: Path, t: np.ndarray, what: str) -> None:
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0])
        raise _fail(path, f"{what} must be strictly increasing, but row {i + 2} ({t[i + 1]}) follows {t[i]}")


def load(path: str | os.PathLike, *, with_truth: bool = True) -> Recording:
    """Opens and validates a recording; frames stay memory-mapped. Raises RecordingError."""
    root = Path(path)
    try:
        found = root.is_dir()
    except OSError:  # a name too long to exist
        found = False
    if not found:
        raise RecordingMissing(f"{root}: no such recording directory")
    meta_path = root / "recording.yaml"
    if not meta_path.is_file():
        raise RecordingMissing(f"{meta_path}: missing; a recording needs recording.yaml, frames.npy and frames.csv")
    try:
        doc = yaml.safe_load(meta_path.read_text(encoding="utf-8"))
    except OSError as e:
        raise _fail(meta_path, f"cannot read it ({e.strerror or e})") from None
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        where = getattr(e, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise _fail(meta_path, f"is not valid YAML{at}") from None
    if not isinstance(doc, dict):
        raise _fail(meta_path, "must be a YAML mapping")
    if doc.get("format") != FORMAT:
        raise _fail(meta_path, f"format must be '{FORMAT}', found {doc.get('format')!r}")
    camera, fps = camera_from_yaml(meta_path, _mapping(meta_path, doc, "camera", ""))

    # A recording being written (or cut off by a crash or power loss) says `complete: false`: it is read up to
    # its last complete frame. Every other recording must be exactly consistent.
    interrupted = doc.get("complete", True) is False
    frames_path = root / "frames.npy"
    if not frames_path.is_file():
        raise RecordingMissing(f"{frames_path}: missing")
    try:
        frames = np.load(frames_path, mmap_mode="r", allow_pickle=False)
    except Exception as e:  # numpy's header parser raises ValueError, SyntaxError, TokenError... on garbage
        if not interrupted:
            why = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise _fail(frames_path, f"is not a readable .npy array, truncated or corrupt ({why})") from None
        frames = None
    if frames is not None and (frames.dtype != np.uint8 or frames.ndim != 3):
        raise _fail(frames_path, f"must be uint8 of shape (N, height, width), is {frames.dtype} {frames.shape}")
    if frames is not None and frames.shape[1:] != (camera.height, camera.width):
        raise _fail(
            frames_path,
            f"frames are {frames.shape[2]}×{frames.shape[1]} but recording.yaml says {camera.width}×{camera.height}",
        )

    times_path = root / "frames.csv"
    if not times_path.is_file():
        raise RecordingMissing(f"{times_path}: missing")
    t_ns = _read_int_csv(times_path, ["t_ns"], interrupted=interrupted)[:, 0]
    if interrupted:
        frames, t_ns = _complete_frames(frames_path, camera, t_ns)
    if len(t_ns) != len(frames):
        raise _fail(times_path, f"has {len(t_ns)} timestamps but frames.npy holds {len(frames)} frames")
    if len(t_ns) == 0:
        raise _fail(frames_path, "holds no frames")
    _strictly_increasing(times_path, t_ns, "t_ns")

    encoder = None
    enc_path = root / "encoder.csv"
    if enc_path.exists():
        # The wheel's geometry turns counts into metres: with encoder.csv it must be stated (the writer does).
        e = _mapping(meta_path, doc, "encoder", "")
        cpr = _number(meta_path, e, "counts_per_rev", "encoder")
        diameter = _number(meta_path, e, "wheel_diameter_m", "encoder")
        if cpr != int(cpr) or cpr < 2 or diameter <= 0:
            raise _fail(meta_path, "encoder.counts_per_rev must be a whole number ≥ 2 and wheel_diameter_m > 0")
        info = WheelEncoder(int(cpr), diameter)
        rows = _read_int_csv(enc_path, ["t_ns", "position"], interrupted=interrupted)
        _strictly_increasing(enc_path, rows[:, 0], "t_ns")
        bad = np.flatnonzero((rows[:, 1] < 0) | (rows[:, 1] >= info.counts_per_rev))
        if bad.size:
            i = int(bad[0])
            raise _fail(enc_path, f"row {i + 2}: position {rows[i, 1]} is outside 0…{info.counts_per_rev - 1}")
        encoder = EncoderStream(rows[:, 0].copy(), rows[:, 1].copy(), info)

    imu = None
    imu_path = root / "imu.csv"
    if imu_path.exists():
        # The IMU's axes turn its readings into the base frame: with imu.csv they must be stated (the writer does).
        imu_info = imu_from_yaml(meta_path, doc)
        imu_t, imu_v = _read_imu_csv(imu_path, interrupted=interrupted)
        _strictly_increasing(imu_path, imu_t, "t_ns")
        imu = ImuStream(imu_t, imu_v[:, :3].copy(), imu_v[:, 3:].copy(), imu_info)
    elif "imu" in doc:
        raise _fail(meta_path, f"has an imu: section but {imu_path.name} is missing")

    truth = None
    truth_path = root / "truth.tum"
    if with_truth and truth_path.exists():
        truth = read_tum(truth_path)
    return Recording(root, camera, fps, frames, t_ns, encoder, truth, doc, imu)


def _complete_frames(frames_path: Path, camera: CameraModel, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An interrupted recording's frames: as many as both frames.npy's bytes and frames.csv's rows hold whole,
    whatever the (possibly stale) frame count in the .npy header says."""
    frame_bytes = camera.height * camera.width
    whole = max(0, (frames_path.stat().st_size - NPY_HEADER_BYTES) // frame_bytes)
    n = min(whole, len(t_ns))
    if n == 0:
        return np.zeros((0, camera.height, camera.width), np.uint8), t_ns[:0]
    frames = np.memmap(frames_path, np.uint8, "r", offset=NPY_HEADER_BYTES, shape=(n, camera.height, camera.width))
    return frames, t_ns[:n]


# ---------------------------------------------------------------------------------------------------------------
# Writing
