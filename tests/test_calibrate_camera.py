"""`robotd calibrate-camera` recovers a known camera from ChArUco boards rendered through it (robotd/sim/board.py:
an inverse-mapping render, so the corners are found and refined from pixels), reads a folder of images and a
recording, refuses too few views, draws a board it can find again, and writes the result into a config."""

from __future__ import annotations

import json
import re
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from robotd import recording
from robotd.config import load
from robotd.errors import EXIT_CONFIG, EXIT_DATAERR, EXIT_NOINPUT, EXIT_USAGE, UsageError
from robotd.estimator.camera_model import CameraModel, Intrinsics, Mount
from robotd.offline import config_edit
from robotd.offline.calibrate_camera import (
    DEFAULT_BOARD,
    MAX_VIEWS,
    MIN_VIEWS,
    BoardSpec,
    CalibrationError,
    CameraIntrinsics,
    Detector,
    board_sheet,
    calibrate,
    mapping_error_px,
    open_views,
    select_views,
    summary,
)
from robotd.sim.board import calibration_views, compare, render_view, true_lens, write_views

REPO_CONFIG = Path(__file__).resolve().parent.parent / "config.yaml"
BOARD = BoardSpec.parse(DEFAULT_BOARD)
N_VIEWS = 20


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "robotd.cli", "calibrate-camera", *map(str, args)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def _config(tmp_path: Path) -> Path:
    cfg = tmp_path / "config.yaml"
    cfg.write_text(REPO_CONFIG.read_text())
    return cfg


@pytest.fixture(scope="session")
def views_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """20 views of the default board through true_lens(), tilted up to 45°, blurred and noisy, as PNGs."""
    folder = tmp_path_factory.mktemp("charuco") / "views"
    write_views(folder, BOARD, true_lens(), N_VIEWS, seed=11)
    return folder


def _truth() -> CameraIntrinsics:
    lens = true_lens()
    return CameraIntrinsics(lens.width, lens.height, lens.fx, lens.fy, lens.cx, lens.cy, lens.distortion)


# ---------------------------------------------------------------------------------------------------------------
# The targets of issue 14


def test_rendered_views_recover_the_true_camera(views_folder: Path) -> None:
    views = open_views(views_folder)
    out = calibrate(views, BOARD)
    result = summary(views_folder, BOARD, out, views.size, k3=False)
    err = compare(result, true_lens())
    assert abs(err["fx_err_pct"]) < 0.5 and abs(err["fy_err_pct"]) < 0.5, err
    assert abs(err["cx_err_px"]) < 2.0 and abs(err["cy_err_px"]) < 2.0, err
    assert err["map_max_px"] < 1.0 and err["map_rms_px"] < 0.3, err  # every pixel, a common shift aside
    assert result["rms_px"] < 0.3, result
    assert result["coverage"] >= 0.9 and result["warnings"] == [], result
    assert result["views_used"] >= 15
    # The standard deviations are those of a well-determined fit, and the truth lies within a few of them.
    std = result["intrinsics_std"]
    assert 0 < std["fx"] < 0.005 * result["intrinsics"]["fx"] and 0 < std["cx"] < 1.0
    assert abs(result["intrinsics"]["fx"] - true_lens().fx) < 6 * std["fx"]


def test_the_renderer_puts_the_corners_where_the_true_camera_projects_them() -> None:
    """The render is the truth of every test here: what the detector finds must be where OpenCV's projection of
    the board's corners through the same camera and pose says (the render itself never uses that projection)."""
    lens, truth = true_lens(), _truth()
    det = Detector(BOARD)
    errors = []
    for i, view in enumerate(calibration_views(BOARD, lens, 6, seed=3)):
        found = det.detect(render_view(BOARD, lens, view, seed=i), i)
        assert found is not None
        projected, _ = cv2.projectPoints(det.object_points(found), np.array(view.rvec), np.array(view.tvec),
                                         truth.matrix, np.array(truth.distortion))  # fmt: skip
        errors.append(projected.reshape(-1, 2) - found.corners)
    e = np.vstack(errors)
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.3
    assert np.all(np.abs(e.mean(axis=0)) < 0.05)  # no bias: pixel centres and the board's origin agree


def test_mapping_error_removes_a_common_shift_and_sees_a_focal_length_error() -> None:
    truth = CameraIntrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    same = mapping_error_px(truth, truth)
    assert same["max_px"] < 1e-9
    shifted = mapping_error_px(CameraIntrinsics(320, 240, 300.0, 300.0, 160.5, 119.5), truth)
    assert shifted["max_px"] < 1e-6 and shifted["shift_px"][0] == pytest.approx(-1.0)
    longer = mapping_error_px(CameraIntrinsics(320, 240, 303.0, 303.0, 159.5, 119.5), truth)
    # Rays 1 % shorter: at the image's corners, 199.3 px from the centre, 1.97 px.
    assert longer["max_px"] == pytest.approx(np.hypot(159.5, 119.5) * (1 - 1 / 1.01), rel=1e-3)


def test_intrinsics_scale_to_the_output_size_and_refuse_another_aspect_ratio() -> None:
    cam = CameraIntrinsics(320, 240, 317.0, 316.0, 159.5, 119.5, (-0.2, 0.05, 0.0, 0.0, 0.0))
    big = cam.scaled_to(640, 480)
    assert (big.fx, big.fy, big.cx, big.cy) == (634.0, 632.0, 319.5, 239.5)  # pixel centres stay centred
    assert big.distortion == cam.distortion
    assert mapping_error_px(big, cam.scaled_to(640, 480))["max_px"] < 1e-9
    with pytest.raises(CalibrationError, match="aspect ratio"):
        cam.scaled_to(320, 180)


def test_views_are_picked_for_spread_not_taken_in_order(views_folder: Path) -> None:
    """A recording at 60-120 fps holds each pose for many frames: asked for as many views as there are poses,
    the selection takes one of each, not the first frames."""
    views = open_views(views_folder)
    det = Detector(BOARD)
    found = [d for d in (det.detect(views.image(i), i, views.names[i]) for i in range(len(views))) if d]
    held = [d for d in found for _ in range(4)]  # each pose held for four frames
    chosen = select_views(held, det, views.size, len(found))
    assert sorted(d.index for d in chosen) == sorted(d.index for d in found)


# ---------------------------------------------------------------------------------------------------------------
# Sources and the command line


def test_folder_source_reported_at_the_configs_output_size(views_folder: Path, tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    config_edit.set_values(cfg, {"camera.width": 640, "camera.height": 480})
    done = _cli(views_folder, "--config", cfg)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["image_size"] == [320, 240] and result["output_size"] == [640, 480]
    err = compare(result, true_lens())  # against the true camera scaled to 640×480
    assert abs(err["fx_err_pct"]) < 0.5 and abs(err["cx_err_px"]) < 4.0 and err["map_max_px"] < 2.0, err
    assert result["was"]["intrinsics"]["fx"] == load(REPO_CONFIG).camera.calibration.intrinsics.fx
    assert result["was"]["change_max_px"] > 1.0  # the config's nominal camera has no distortion
    assert set(result["distortion_std"]) == {"k1", "k2", "p1", "p2"} and result["distortion"][4] == 0.0


def test_recording_source(views_folder: Path, tmp_path: Path) -> None:
    """`robotd record` while the board moves under the camera: each pose held for a few frames, with frames
    between in which the board is out of view."""
    rec_path = tmp_path / "rec"
    lens = true_lens()
    nominal = CameraModel(320, 240, Intrinsics(317.4, 317.4, 159.5, 119.5), Mount())
    blank = np.full((240, 320), 70, np.uint8)
    t = 1_000_000
    with recording.RecordingWriter(rec_path, nominal, 60.0) as w:
        for name in sorted(p.name for p in views_folder.iterdir()):
            frame = cv2.imread(str(views_folder / name), cv2.IMREAD_GRAYSCALE)
            for f in (frame, frame, frame, blank):
                w.add_frame(f, t)
                t += 16_666_667
    done = _cli(rec_path)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["views_searched"] == 4 * N_VIEWS and 3 * 15 <= result["views_with_board"] <= 3 * N_VIEWS
    assert result["views_used"] <= MAX_VIEWS
    err = compare(result, lens)
    assert abs(err["fx_err_pct"]) < 0.5 and abs(err["cy_err_px"]) < 2.0 and err["map_max_px"] < 1.0, err


def test_k3_is_fitted_when_asked(views_folder: Path) -> None:
    views = open_views(views_folder)
    result = summary(views_folder, BOARD, calibrate(views, BOARD, k3=True), views.size, k3=True)
    assert result["model"] == "k1 k2 p1 p2 k3" and result["distortion"][4] != 0.0
    assert result["distortion_std"]["k3"] > 0
    err = compare(result, true_lens())
    assert abs(err["fx_err_pct"]) < 0.5 and abs(err["cx_err_px"]) < 2.0 and err["map_rms_px"] < 0.3, err


def test_too_few_views_are_refused(views_folder: Path, tmp_path: Path) -> None:
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(views_folder.iterdir())[: MIN_VIEWS - 1]:
        shutil.copy(p, few / p.name)
    done = _cli(few)
    assert done.returncode == EXIT_DATAERR
    assert done.stdout == "" and len(done.stderr.strip().splitlines()) == 1
    assert f"in only {MIN_VIEWS - 1} of {MIN_VIEWS - 1} views" in done.stderr


@pytest.mark.parametrize(
    ("args", "code", "says"),
    [
        (["{missing}"], EXIT_NOINPUT, "no such recording or folder"),
        (["{empty}"], EXIT_DATAERR, "neither recording.yaml nor any image"),
        (["{views}", "--board", "charuco:16x12:12mm:14mm:DICT_4X4_100"], EXIT_USAGE, "must be smaller"),
        (["{views}", "--size", "320x180"], EXIT_DATAERR, "another aspect ratio"),
        (["{views}", "--config", "{missing}"], EXIT_NOINPUT, "no such configuration file"),
        ([], EXIT_USAGE, "give SOURCE"),
        (["{views}", "--make-board", "{out}.png"], EXIT_USAGE, "no SOURCE"),
        (["--make-board", "{out}.svg"], EXIT_USAGE, ".png or a .pdf"),
    ],
)
def test_errors_are_one_line_with_the_exit_code(views_folder, tmp_path, args, code, says) -> None:
    (tmp_path / "empty").mkdir()
    names = {"missing": tmp_path / "missing", "empty": tmp_path / "empty", "views": views_folder,
             "out": tmp_path / "board"}  # fmt: skip
    done = _cli(*(a.format(**names) for a in args))
    assert done.returncode == code, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and says in done.stderr, done.stderr


def test_board_spec_round_trips_and_says_what_is_wrong() -> None:
    b = BoardSpec.parse("CharUco:10x7:15mm:0.011m:dict_5x5_100:legacy")
    assert (b.squares, b.square_m, b.marker_m, b.dictionary, b.legacy) == ((10, 7), 0.015, 0.011, "DICT_5X5_100", True)
    assert BoardSpec.parse(str(b)) == b and str(BOARD) == DEFAULT_BOARD
    for bad, why in [("charuco:16x12:12mm:8mm", "expected"), ("charuco:2x12:12mm:8mm:DICT_4X4_100", "at least 3"),
                     ("charuco:16x12:12in:8mm:DICT_4X4_100", "not a length"),
                     ("charuco:16x12:12mm:8mm:DICT_9X9_1", "unknown ArUco dictionary"),
                     ("charuco:16x12:12mm:8mm:DICT_4X4_50", "do not fit")]:  # fmt: skip
        with pytest.raises(UsageError, match=why):
            BoardSpec.parse(bad)


# ---------------------------------------------------------------------------------------------------------------
# The printable board


def _found_corners(sheet: np.ndarray, board: BoardSpec) -> int:
    """Corners the detector finds in the printed sheet seen at about a camera's resolution."""
    small = cv2.resize(sheet, None, fx=0.15, fy=0.15, interpolation=cv2.INTER_AREA)
    det = Detector(board).detect(small)
    return 0 if det is None else len(det.ids)


def test_make_board_png_is_found_whole_and_says_its_spec(tmp_path: Path) -> None:
    out = tmp_path / "board.png"
    done = _cli("--make-board", out)
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["board"] == DEFAULT_BOARD and info["page_mm"] == [297.0, 210.0] and info["board_mm"] == [192, 144]
    sheet = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert sheet.shape == (round(210 / 25.4 * 600), round(297 / 25.4 * 600))
    assert _found_corners(sheet, BOARD) == BOARD.corners == 165
    # A board of another SPEC is drawn as that board: the default detector does not read it as its own.
    other = BoardSpec.parse("charuco:9x7:20mm:15mm:DICT_5X5_100")
    drawn = board_sheet(other)
    assert _found_corners(drawn, other) == other.corners and _found_corners(drawn, BOARD) == 0


def _pdf_image(path: Path) -> tuple[tuple[float, ...], np.ndarray]:
    """The page size (points) and the one CCITT G4 image of a PDF the board writes, decoded through a TIFF
    wrapper (no PDF renderer is installed): what a printer gets."""
    from PIL import Image

    data = path.read_bytes()
    box = tuple(float(v) for v in re.search(rb"/MediaBox \[ ([\d. ]+) \]", data)[1].split())
    w = int(re.search(rb"/Width (\d+)", data)[1])
    h = int(re.search(rb"/Height (\d+)", data)[1])
    assert b"/CCITTFaxDecode" in data
    start = data.index(b"stream", data.index(b"/CCITTFaxDecode")) + len(b"stream")
    start += 2 if data[start : start + 2] == b"\r\n" else 1
    end = data.index(b"endstream", start)
    strip = data[start:end].rstrip(b"\r\n")
    tags = [(256, 4, w), (257, 4, h), (258, 3, 1), (259, 3, 4), (262, 3, 1), (273, 4, 8 + 2 + 8 * 12 + 4),
            (277, 3, 1), (279, 4, len(strip))]  # fmt: skip
    ifd = struct.pack("<H", len(tags)) + b"".join(
        struct.pack("<HHI", tag, typ, 1) + (struct.pack("<HH", v, 0) if typ == 3 else struct.pack("<I", v))
        for tag, typ, v in tags
    )
    tiff = b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0) + strip
    wrapped = path.with_suffix(".tif")
    wrapped.write_bytes(tiff)
    img = np.array(Image.open(wrapped).convert("L"))
    return box, img


def test_make_board_pdf_is_a4_and_its_image_is_found_whole(tmp_path: Path) -> None:
    pytest.importorskip("PIL")
    out = tmp_path / "board.pdf"
    done = _cli("--make-board", out)
    assert done.returncode == 0, done.stderr
    box, img = _pdf_image(out)
    assert box[2:] == pytest.approx((297 / 25.4 * 72, 210 / 25.4 * 72), abs=0.5)  # A4 landscape at 100 %
    assert _found_corners(img, BOARD) == BOARD.corners
    assert zlib.crc32(img.tobytes()) == zlib.crc32(((board_sheet(BOARD) > 127) * 255).astype(np.uint8).tobytes())


# ---------------------------------------------------------------------------------------------------------------
# --write


def test_write_puts_the_result_into_the_config_keeping_its_comments(views_folder: Path, tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    before = cfg.read_text()
    done = _cli(views_folder, "--write", cfg)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["written_to"] == str(cfg)
    c = load(cfg).camera.calibration
    assert c.intrinsics.fx == pytest.approx(result["intrinsics"]["fx"], abs=1e-3)
    assert c.intrinsics.cy == pytest.approx(result["intrinsics"]["cy"], abs=1e-3)
    assert c.distortion == pytest.approx(result["distortion"], abs=1e-6)
    after = cfg.read_text()
    changed = [(a, b) for a, b in zip(before.splitlines(), after.splitlines(), strict=True) if a != b]
    assert [a.split(":")[0].strip() for a, _ in changed] == ["intrinsics", "distortion"]
    assert all(b.split("#")[1:] == a.split("#")[1:] for a, b in changed)  # trailing comments kept
    assert "# at the output size; OV5647 with the 3.6 mm lens" in after


def test_write_refuses_before_the_work_and_leaves_the_file(views_folder: Path, tmp_path: Path) -> None:
    cfg = _config(tmp_path)
    cfg.write_text(cfg.read_text().replace("robot_id:", "robot_idd:"))
    before = cfg.read_text()
    done = _cli(views_folder, "--write", cfg)
    assert done.returncode == EXIT_CONFIG and cfg.read_text() == before
    few = tmp_path / "few"
    few.mkdir()
    for p in sorted(views_folder.iterdir())[:3]:
        shutil.copy(p, few / p.name)
    (tmp_path / "second").mkdir()
    good = _config(tmp_path / "second")
    before = good.read_text()
    assert _cli(few, "--write", good).returncode == EXIT_DATAERR and good.read_text() == before
    # --write writes at the config's own size: another --size would write intrinsics for another image
    done = _cli(views_folder, "--write", good, "--size", "640x480")
    assert done.returncode == EXIT_USAGE and "320x240" in done.stderr and good.read_text() == before


def test_write_refuses_views_that_saw_part_of_the_image_unless_forced(views_folder: Path, tmp_path: Path) -> None:
    left = tmp_path / "left"
    left.mkdir()
    for p in sorted(views_folder.iterdir()):
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        img[:, 120:] = 70  # the board only ever seen in the left 3/8 of the image
        cv2.imwrite(str(left / p.name), img)
    cfg = _config(tmp_path)
    before = cfg.read_text()
    done = _cli(left, "--write", cfg)
    assert done.returncode == EXIT_DATAERR and cfg.read_text() == before
    assert json.loads(done.stdout)["coverage"] < 0.5  # the numbers are shown, only not written
    assert "not written" in done.stderr and "covered" in done.stderr and "warning" in done.stderr
    forced = _cli(left, "--write", cfg, "--force")
    assert forced.returncode == 0 and json.loads(forced.stdout)["written_to"] == str(cfg)
    assert load(cfg).camera.calibration.intrinsics.fx != load(REPO_CONFIG).camera.calibration.intrinsics.fx
