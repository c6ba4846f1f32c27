"""The camera preview, robotd/<id>/image: JPEGs of the ring's newest frame with their ImageInfo, only while
someone subscribes; on real Zenoh sessions on loopback, and from a real daemon."""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import yaml

from robotd import recording
from robotd.daemon.preview import Preview
from robotd.daemon.publisher import Publisher
from robotd.daemon.ring import FrameRing
from robotd.messages import ImageInfo, Pose
from tests.e2e.zenoh_helpers import Collector, free_port, loopback_config, open_session

pytestmark = pytest.mark.e2e


class Images:
    """JPEGs and their ImageInfo as a subscriber gets them (on zenoh's threads)."""

    def __init__(self, session, robot_id: str) -> None:
        self.got: list[tuple[np.ndarray, ImageInfo, str]] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(f"robotd/{robot_id}/image", self._on)

    def _on(self, sample) -> None:
        jpeg = np.frombuffer(sample.payload.to_bytes(), np.uint8)
        info = ImageInfo.model_validate_json(sample.attachment.to_bytes())
        with self._cond:
            self.got.append((cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED), info, str(sample.encoding)))
            self._cond.notify_all()

    def wait(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.got) >= n, timeout)

    def close(self) -> None:
        self._sub.undeclare()


class Led:
    duty = 0.375


def wait_until(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


def test_frames_are_encoded_only_while_someone_subscribes(tmp_path):
    port = free_port()
    rng = np.random.default_rng(1)
    with (Publisher("pv", loopback_config(listen=port)) as pub, FrameRing(None, 4, 240, 320, create=True) as ring,
          open_session(loopback_config(connect=port)) as viewer):  # fmt: skip
        preview = Preview(ring, pub, Led(), hz=2.0, jpeg_quality=95)
        frames = {}

        def capture(seq: int) -> None:
            frames[seq] = rng.integers(40, 200, (240, 320), np.uint8)
            ring.write(seq, frames[seq], 1_000 + seq, 0)
            preview.frame_captured(seq)

        try:
            for seq in range(3):  # nobody subscribes: ticks encode nothing
                capture(seq)
                assert asyncio.run(preview.tick()) is False
            assert preview.encoded == 0
            images = Images(viewer, "pv")
            assert wait_until(pub.has_image_subscribers, 10)
            capture(3)
            assert asyncio.run(preview.tick()) is True
            assert asyncio.run(preview.tick()) is False  # no new frame since: nothing again
            assert images.wait(1, 10)
            picture, info, encoding = images.got[0]
            assert encoding == "image/jpeg" and picture.shape == (240, 320)
            assert (info.seq, info.t_ns, info.width, info.height, info.led_duty) == (3, 1_003, 320, 240, 0.375)
            assert info.grey_level == pytest.approx(frames[3].mean(), abs=0.01)
            assert np.abs(picture.astype(int) - frames[3]).mean() < 8  # the frame, through a quality-95 JPEG
            images.close()
            assert wait_until(lambda: not pub.has_image_subscribers(), 10)
            capture(4)
            assert asyncio.run(preview.tick()) is False and preview.encoded == 1
        finally:
            preview.close()


def test_a_daemon_sends_previews_of_its_frames_to_a_subscriber(short_drive, tmp_path):
    port = free_port()
    cfg = tmp_path / "robotd.yaml"
    cfg.write_text(yaml.safe_dump({"robot_id": "pv", "encoder": {"driver": "none"}, "control": {"socket": None},
                                   "preview": {"hz": 10.0}, "zenoh": loopback_config(connect=port)}))  # fmt: skip
    with open_session(loopback_config(listen=port)) as session:
        poses = Collector(session, "robotd/pv/pose")
        images = Images(session, "pv")
        done = subprocess.run([sys.executable, "-m", "robotd.cli", "run", "--config", str(cfg), "--replay",
                               str(short_drive)], capture_output=True, text=True, timeout=180)  # fmt: skip
        assert done.returncode == 0, done.stderr
        sent = int(re.search(r"preview: (\d+) JPEGs sent", done.stderr).group(1))
        assert images.wait(sent, 10) and len(images.got) == sent > 3  # the last may still be on its way: wait
    by_seq = {p.seq: p for p in (Pose.model_validate(p) for p in poses.samples["robotd/pv/pose"])}
    frame_times = set(recording.load(short_drive).t_ns.tolist())  # replayed frames keep the recording's clock
    seqs = [info.seq for _, info, _ in images.got]
    assert seqs == sorted(set(seqs))  # each a newer frame
    for picture, info, _ in images.got:
        assert picture.shape == (240, 320) == (info.height, info.width)
        assert info.t_ns in frame_times  # a frame of the drive...
        if info.seq in by_seq:  # ...and of its pose (unless the worker, busy, dropped that frame)
            assert info.t_ns == by_seq[info.seq].t_ns
        assert abs(float(picture.mean()) - info.grey_level) < 3  # JPEG at quality 80 keeps the mean
        assert 0.0 < info.led_duty <= 1.0
