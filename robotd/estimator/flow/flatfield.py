"""Online flat-field correction: removes the fixed illumination pattern (LED hot spot, vignetting) from frames.

Lucas–Kanade assumes a floor point keeps its brightness. Under a fixed, uneven light a feature that crosses
the image brightens and darkens, and LK mistakes part of that for motion. The pattern is what stays when the
moving floor is averaged: a mean of sub-sampled frames, blurred far beyond the texture's scale. Each frame is
multiplied by the inverse of that pattern, normalised to keep the mean grey level.

Only a floor that moves averages out, so frames are sampled by the floor's travel, not by time: a sample is
taken once the floor has moved `step_px` since the last one and stands for the travel since then (a robot
standing still adds nothing: it would teach the floor under it, not the light). The mean is a plain one over the
first `memory_px` of travel, an exponential one over that much travel after. Nothing is corrected before
`ready_px` of travel (a mean of a few views of the floor is the floor's own texture, and dividing it out would
print a fixed pattern onto every frame, which LK then follows as a floor standing still), and until
`settle_px` the mean is blurred more, so what is left of the texture is too smooth to track.

The gain in use changes only when the caller says so (`commit`, at a keyframe switch), so a keyframe and the
frames tracked against it are always corrected by the same gain.
"""

from __future__ import annotations

import cv2
import numpy as np


class FlatField:
    def __init__(
        self,
        width: int,
        height: int,
        *,
        stride: int = 8,
        blur_frac: float = 0.05,
        refresh_every: int = 64,
        step_px: float = 8.0,
        memory_px: float = 3000.0,
        ready_px: float = 60.0,
        settle_px: float = 1000.0,
        max_blur_factor: float = 4.0,
    ) -> None:
        self.width, self.height = width, height
        self.stride = stride
        self.refresh_every = refresh_every
        self.step_px = step_px
        self.memory_px = memory_px
        self.ready_px = ready_px
        self.settle_px = settle_px
        self.max_blur_factor = max_blur_factor
        small = ((height + stride - 1) // stride, (width + stride - 1) // stride)
        self._sigma = max(1.0, blur_frac * max(small))
        self._mean = np.zeros(small, np.float32)
        self._size = (small[1], small[0])
        self._gain = np.full((height, width), 255, np.uint8)
        self._unit = 255.0
        self._pending: tuple[np.ndarray, float] | None = None
        self.reset()

    def reset(self) -> None:
        self._samples = 0
        self._travel_px = 0.0  # floor travel the mean has seen
        self._moved_px = 0.0  # since the last sample
        self._refreshed_at_px = 0.0
        self._pending = None
        self._gain.fill(255)
        self._unit = 255.0

    @property
    def ready(self) -> bool:
        """Whether enough of the moving floor has been seen for the pattern to be the light's, not the floor's."""
        return self._travel_px >= self.ready_px

    def correct(self, frame: np.ndarray) -> np.ndarray:
        """The frame with the committed illumination pattern divided out (uint8, a new array)."""
        return cv2.multiply(frame, self._gain, scale=1.0 / self._unit)

    def observe(self, frame: np.ndarray, moved_px: float) -> None:
        """Learns from an uncorrected frame whose floor moved moved_px (image pixels) since the previous one."""
        self._moved_px += moved_px
        if self._samples > 0 and self._moved_px < self.step_px:
            return  # the same view of the floor again: it would teach the floor's texture, not the light
        # Each sample stands for the floor travelled since the previous one: a mean over the floor, not over
        # time. A plain mean until memory_px of travel, an exponential one over that much travel after it.
        w = max(self._moved_px, self.step_px)
        self._moved_px = 0.0
        self._travel_px += w
        # Means of four pixels half a block apart, not single pixels: a pixel is the floor's texture, a mean of
        # several much less so (a full block mean costs seven times more). The four sit about the block's centre,
        # where the gain's upsampling puts the block: a pattern shifted by a few pixels leaves a residual
        # gradient that turns the estimate (measured: 0.4 mrad/m on straight drives with the corner samples).
        q = max(1, self.stride // 2)
        small = cv2.resize(
            np.ascontiguousarray(frame[q // 2 :: q, q // 2 :: q]), self._size, interpolation=cv2.INTER_AREA
        )
        small = small.astype(np.float32)
        cv2.accumulateWeighted(small, self._mean, min(1.0, w / min(self._travel_px, self.memory_px)))
        self._samples += 1
        warming = self._travel_px < self.settle_px
        due = self._samples % self.refresh_every == 0 or (warming and self._travel_px >= 2.0 * self._refreshed_at_px)
        if self.ready and (self._refreshed_at_px == 0.0 or due):
            self._refreshed_at_px = self._travel_px
            sigma = self._sigma
            if warming:
                # Fewer views of the floor than it takes to average its texture out: blur the mean more, so
                # what remains of the texture is too smooth to be tracked, while the light's broad pattern stays.
                sigma *= min(self.max_blur_factor, (self.settle_px / self._travel_px) ** 0.5)
            pattern = cv2.GaussianBlur(self._mean, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
            # Gains keep the mean level and are stored as uint8 in steps of 1/unit, the finest steps that
            # still hold the largest gain: a uint8 × uint8 multiply is the cheapest full-frame operation
            # there is, and steps of well under 1 % are below the sensor noise.
            gain = float(pattern.mean()) / np.maximum(pattern, 1.0)
            unit = min(255.0, 255.0 / float(gain.max()))
            gain = cv2.resize(gain, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
            self._pending = (np.clip(gain * unit + 0.5, 1, 255).astype(np.uint8), unit)

    def commit(self) -> bool:
        """Puts the latest learnt pattern in use; False (and nothing changes) when there is none newer."""
        if self._pending is None:
            return False
        self._gain, self._unit = self._pending
        self._pending = None
        return True
