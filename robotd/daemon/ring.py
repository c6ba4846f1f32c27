"""A ring of frames in shared memory between the capture thread and the flow worker process.

Frames are never pickled: the capture thread writes each into the next slot and tells the worker only its
sequence number. The worker copies a frame out and checks, seqlock style, that the slot still held that
frame before and after the copy; a frame the capture thread has overwritten meanwhile (the worker fell a
whole ring behind) is dropped and counted, so the oldest frames are the ones lost.

Slot layout: a header of three int64 (seq, t_ns, arrival_ns; seq = -1 while being written), then the frame.
"""

from __future__ import annotations

import contextlib
from multiprocessing import shared_memory

import numpy as np

HEADER = 3  # int64 fields per slot


class FrameRing:
    """Owns (create=True) or attaches to (create=False) the shared memory; close() is idempotent."""

    def __init__(self, name: str | None, slots: int, height: int, width: int, *, create: bool) -> None:
        self.slots, self.height, self.width = slots, height, width
        self.frame_bytes = height * width
        self.slot_bytes = 8 * HEADER + ((self.frame_bytes + 7) // 8) * 8
        self._owner = create
        self._shm = shared_memory.SharedMemory(name=name, create=create, size=slots * self.slot_bytes)
        self.name = self._shm.name
        buf = self._shm.buf
        self._headers = [np.ndarray((HEADER,), np.int64, buf, i * self.slot_bytes) for i in range(slots)]
        self._frames = [
            np.ndarray((height, width), np.uint8, buf, i * self.slot_bytes + 8 * HEADER) for i in range(slots)
        ]
        if create:
            for h in self._headers:
                h[:] = (-1, 0, 0)
        self.closed = False

    def begin(self, seq: int) -> np.ndarray:
        """The slot for frame seq, marked as being written; fill it, then commit (capture side)."""
        self._headers[seq % self.slots][0] = -1  # a reader copying now will see the slot change
        return self._frames[seq % self.slots]

    def commit(self, seq: int, t_ns: int, arrival_ns: int) -> None:
        h = self._headers[seq % self.slots]
        h[1] = t_ns
        h[2] = arrival_ns
        h[0] = seq

    def write(self, seq: int, frame: np.ndarray, t_ns: int, arrival_ns: int) -> None:
        np.copyto(self.begin(seq), frame)
        self.commit(seq, t_ns, arrival_ns)

    def read(self, seq: int, out: np.ndarray) -> tuple[int, int] | None:
        """Copies frame seq into out and returns (t_ns, arrival_ns), or None if it was overwritten."""
        h = self._headers[seq % self.slots]
        if h[0] != seq:
            return None
        t_ns, arrival_ns = int(h[1]), int(h[2])
        np.copyto(out, self._frames[seq % self.slots])
        if h[0] != seq:  # overwritten while we copied
            return None
        return t_ns, arrival_ns

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        # The numpy views hold exports of the buffer; drop them before closing it.
        self._headers.clear()
        self._frames.clear()
        self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()

    def __enter__(self) -> FrameRing:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
