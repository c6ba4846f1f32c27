"""`robotd calibrate`: camera height and mount yaw from a straight drive.

The floor points the camera model produces scale with the camera height, so on a straight drive the flow's
path length is wrong by exactly the height's ratio; a mount yaw error turns the flow's direction of travel away
from the base frame's x axis by the same angle. Given the true length (`--distance`) or the wheel's
(`--encoder`), both follow, and a second pass with the corrected model refines them (pitch couples the two a
little).

Uncertainty: with the encoder, the drive is cut into segments and the spread of the per-segment estimates
gives the standard error; with a known distance, the estimator's own end-point covariance and the stated
accuracy of the distance do.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from robotd import recording
from robotd.errors import ConfigError, ConfigMissing, OutputError, RecordingError
from robotd.estimator.camera_model import CameraModel
from robotd.estimator.flow import KeyframeFlow, KeyframeParams

SEGMENTS = 8


def _flow_track(rec: recording.Recording, camera: CameraModel, params: KeyframeParams | None):
    est = KeyframeFlow(camera, params)
    xy = np.empty((len(rec), 2))
    cov = np.zeros((3, 3))
    for i in range(len(rec)):
        s = est.step(np.array(rec.frames[i]), int(rec.t_ns[i]))
        xy[i] = s.pose[:2]
        cov = s.cov
    return xy, cov


def _encoder_distance_at(rec: recording.Recording) -> np.ndarray:
    enc = rec.encoder
    if enc is None:
        raise RecordingError(f"{rec.path}: has no encoder.csv; use --distance instead of --encoder")
    return np.interp(rec.t_ns.astype(np.float64), enc.t_ns.astype(np.float64), enc.distance_m())


def _with(camera: CameraModel, height_m: float, yaw_rad: float) -> CameraModel:
    return replace(camera, mount=replace(camera.mount, height_m=height_m, yaw_rad=yaw_rad))


def calibrate(
    rec_path: Path,
    *,
    distance_m: float | None = None,
    distance_std_m: float = 0.002,
    use_encoder: bool = False,
    params: KeyframeParams | None = None,
) -> dict:
    rec = recording.load(rec_path, with_truth=False)
    cam0 = rec.camera
    height, yaw = cam0.mount.height_m, cam0.mount.yaw_rad
    wheel = _encoder_distance_at(rec) if use_encoder else None
    if wheel is not None:
        distance_m = float(wheel[-1] - wheel[0])
    if distance_m is None or distance_m <= 0.2:
        raise RecordingError(f"{rec_path}: a straight drive of at least 0.2 m is needed (got {distance_m} m)")
    for _ in range(2):
        xy, cov = _flow_track(rec, _with(cam0, height, yaw), params)
        d = xy[-1] - xy[0]
        flow_len = float(np.hypot(*d))
        if flow_len < 1e-3:
            raise RecordingError(f"{rec_path}: the flow saw no motion; is this a drive?")
        height *= distance_m / flow_len
        # The flow says the robot went off at this angle; it drove straight ahead, so the camera is turned.
        yaw -= math.atan2(d[1], d[0])
    if wheel is not None:
        # Per-segment estimates against the wheel: their spread is the honest uncertainty.
        cut = np.linspace(0, len(rec) - 1, SEGMENTS + 1).round().astype(int)
        ratios, angles = [], []
        for a, b in itertools.pairwise(cut):
            seg = xy[b] - xy[a]
            ref = wheel[b] - wheel[a]
            if np.hypot(*seg) > 0.02 and ref > 0.02:
                ratios.append(ref / np.hypot(*seg))
                angles.append(math.atan2(seg[1], seg[0]))
        n = len(ratios)
        height_std = height * float(np.std(ratios, ddof=1)) / math.sqrt(n) if n > 2 else float("nan")
        yaw_std = float(np.std(angles, ddof=1)) / math.sqrt(n) if n > 2 else float("nan")
    else:
        along = math.sqrt(max(cov[0, 0], 0.0))
        height_std = height * math.hypot(along, distance_std_m) / distance_m
        yaw_std = math.sqrt(max(cov[1, 1], 0.0)) / distance_m
    return {
        "recording": str(rec_path),
        "reference": "encoder" if wheel is not None else "distance",
        "distance_m": round(distance_m, 4),
        "height_m": round(height, 5),
        "height_std_m": round(height_std, 5),
        "mount_yaw_rad": round(yaw, 5),
        "mount_yaw_std_rad": round(yaw_std, 5),
        "mount_yaw_deg": round(math.degrees(yaw), 3),
        "was": {"height_m": cam0.mount.height_m, "mount_yaw_rad": cam0.mount.yaw_rad},
    }


_NUMBER = r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?"


def _updated_config(path: Path, height_m: float, yaw_rad: float) -> str:
    """The config file's text with camera.calibration.mount height_m and yaw_rad set, everything else (comments
    included) as it was; validated. ConfigMissing (66) if there is no such file, ConfigError (78) otherwise."""
    import yaml

    from robotd.config import parse

    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigMissing(f"{path}: no such config file to write the calibration into; give an existing "
                            "config.yaml (copy the one in the checkout)") from None  # fmt: skip
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read it ({e})") from None
    lines = text.splitlines(keepends=True)
    # The camera section runs from its top-level key to the next top-level key.
    start = next((i for i, ln in enumerate(lines) if re.match(r"camera\s*:", ln)), None)
    if start is None:
        raise ConfigError(f"{path}: has no camera section to write the calibration into")
    end = next((i for i in range(start + 1, len(lines)) if re.match(r"[A-Za-z_]", lines[i])), len(lines))
    done = set()
    for i in range(start, end):
        for key, value in (("height_m", height_m), ("yaw_rad", yaw_rad)):
            new, n = re.subn(rf"(\b{key}\s*:\s*){_NUMBER}", rf"\g<1>{value:.5f}", lines[i])
            if n:
                lines[i] = new
                done.add(key)
    if done != {"height_m", "yaw_rad"}:
        raise ConfigError(f"{path}: camera.calibration.mount must spell out height_m and yaw_rad to be updated")
    updated = "".join(lines)
    try:
        doc = yaml.safe_load(updated)
    except yaml.YAMLError:
        raise ConfigError(f"{path}: is not valid YAML; fix it before writing the calibration into it") from None
    parse(doc, str(path))
    return updated


def check_config_to_write(path: Path) -> None:
    """Everything write_into_config needs, checked before a calibration runs: the file exists, can be updated
    (it spells out the keys and stays valid) and may be written (OutputError, 73)."""
    _updated_config(path, 0.2, 0.0)
    try:
        with open(path, "a", encoding="utf-8"):
            pass
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None


def write_into_config(path: Path, height_m: float, yaw_rad: float) -> None:
    """Sets camera.calibration.mount height_m and yaw_rad in a config file, keeping everything else (comments
    included) as it was; the result is validated before it replaces the file."""
    updated = _updated_config(path, height_m, yaw_rad)
    try:
        path.write_text(updated, encoding="utf-8")
    except OSError as e:
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
