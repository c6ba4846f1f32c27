"""Online flat-field correction: removes the fixed illumination pattern (LED hot spot, vignetting) from frames.

Lucas–Kanade assumes a floor point keeps its brightness. Under a fixed, uneven light a feature that crosses
the image brightens and darkens, and LK mistakes part of that for motion. The pattern is what stays when the
moving floor is averaged: an exponential mean of sub-sampled frames, blurred far beyond the texture's scale. Each
frame is multiplied by the inverse of that pattern, normalised to keep the mean grey level.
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
        rate: float = 0.03,
        blur_frac: float = 0.05,
        refresh_every: int = 16,
    ) -> None:
        self.width, self.height = width, height
        self.stride = stride
        self.rate = rate
        self.refresh_every = refresh_every
        small = ((height + stride - 1) // stride, (width + stride - 1) // stride)
        self._sigma = max(1.0, blur_frac * max(small))
        self._mean = np.zeros(small, np.float32)
        self._gain = np.full((height, width), 255, np.uint8)
        self._unit = 255.0
        self._frames = 0
        self.level = 0.0  # mean grey level of the latest frame (uncorrected)

    def reset(self) -> None:
        self._frames = 0
        self._gain.fill(255)
        self._unit = 255.0

    def correct(self, frame: np.ndarray) -> np.ndarray:
        """The frame with the illumination pattern divided out (uint8, a new array)."""
        small = np.ascontiguousarray(frame[:: self.stride, :: self.stride], dtype=np.float32)
        if self._frames == 0:
            self._mean[...] = small
        else:
            cv2.accumulateWeighted(small, self._mean, self.rate)
        self.level = cv2.mean(small)[0]
        if self._frames % self.refresh_every == 0:
            pattern = cv2.GaussianBlur(self._mean, (0, 0), self._sigma, borderType=cv2.BORDER_REFLECT)
            # Gains keep the mean level and are stored as uint8 in steps of 1/unit, the finest steps that
            # still hold the largest gain: a uint8 × uint8 multiply is the cheapest full-frame operation
            # there is, and steps of well under 1 % are below the sensor noise.
            gain = float(pattern.mean()) / np.maximum(pattern, 1.0)
            self._unit = min(255.0, 255.0 / float(gain.max()))
            gain = cv2.resize(gain, (self.width, self.height), interpolation=cv2.INTER_LINEAR)
            self._gain = np.clip(gain * self._unit + 0.5, 1, 255).astype(np.uint8)
        self._frames += 1
        return cv2.multiply(frame, self._gain, scale=1.0 / self._unit)
