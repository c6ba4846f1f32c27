"""The camera preview, robotd/<id>/image: the newest frame as a JPEG, at most preview.hz a second and only while
someone subscribes, so that a person can focus the lens and check the light from a laptop.

The capture thread only notes the number of each frame it commits (one integer store); the event loop ticks at
preview.hz, asks zenoh whether anyone subscribes and, if so, has a thread of its own copy that frame out of
the shared-memory ring (checked against being overwritten, as the worker's copies are) and encode it, so that
neither the capture nor the loop waits on the encoder. Nothing is encoded while nobody subscribes.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import cv2
import numpy as np

from robotd.daemon.ring import FrameRing
from robotd.hardware.illuminator import Illuminator
from robotd.messages import ImageInfo

log = logging.getLogger(__name__)


class ImageSink(Protocol):
    def publish_image(self, jpeg: bytes, info: str) -> None: ...

    def has_image_subscribers(self) -> bool: ...


class Preview:
    """Args:
    ring: the frame ring the capture thread fills.
    sink: where previews go (the Publisher).
    illuminator: whose duty goes beside each frame.
    hz, jpeg_quality: the config's preview section.
    """

    def __init__(self, ring: FrameRing, sink: ImageSink, illuminator: Illuminator, *, hz: float,
                 jpeg_quality: int) -> None:  # fmt: skip
        self.ring, self.sink, self.illuminator = ring, sink, illuminator
        self.period_s = 1.0 / hz
        self._params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
        self.latest_seq = -1  # set by the capture thread
        self._sent_seq = -1
        self._buf = np.empty((ring.height, ring.width), np.uint8)
        self._encoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="robotd-preview")
        self.encoded = 0  # JPEGs made (and sent): none while nobody subscribes
        self.closed = False

    def frame_captured(self, seq: int) -> None:
        """Capture thread: frame seq is committed to the ring."""
        self.latest_seq = seq

    def _encode(self, seq: int) -> tuple[bytes, ImageInfo] | None:
        """Preview thread: frame seq (or a newer one, if the ring overwrote it meanwhile) as a JPEG."""
        for _ in range(3):  # a frame overwritten while copied: take the newest instead, a few times at most
            got = self.ring.read(seq, self._buf)
            if got is not None:
                break
            seq = self.latest_seq
        else:
            return None
        ok, jpeg = cv2.imencode(".jpg", self._buf, self._params)
        if not ok:
            return None
        info = ImageInfo(t_ns=got[0], seq=seq, width=self.ring.width, height=self.ring.height,
                         grey_level=round(float(cv2.mean(self._buf)[0]), 2),
                         led_duty=min(1.0, max(0.0, round(self.illuminator.duty, 4))))  # fmt: skip
        return jpeg.tobytes(), info

    async def tick(self) -> bool:
        """One preview if someone subscribes and a new frame has come since the last; True if one was sent."""
        seq = self.latest_seq
        if self.closed or seq < 0 or seq == self._sent_seq or not self.sink.has_image_subscribers():
            return False
        got = await asyncio.get_running_loop().run_in_executor(self._encoder, self._encode, seq)
        if got is None or self.closed:
            return False
        jpeg, info = got
        self.sink.publish_image(jpeg, info.model_dump_json())
        self._sent_seq = info.seq
        self.encoded += 1
        return True

    async def run(self) -> None:
        failed = False
        while True:
            await asyncio.sleep(self.period_s)
            try:
                await self.tick()
            except Exception:  # one bad frame or put must not end the previews for the rest of the run
                if not failed:
                    failed = True
                    log.exception("preview failed (logged once; previews go on)")

    def close(self) -> None:
        """Waits for a JPEG being made (the ring must outlive it); idempotent."""
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(Exception):
            self._encoder.shutdown(wait=True, cancel_futures=True)
        log.info("preview: %d JPEGs sent", self.encoded)
