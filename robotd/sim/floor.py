"""A floor tiled from real photographs, sampled by world coordinates.

The floor is an endless grid of square tiles. Each tile shows one of several photographs (from skimage.data),
turned and flipped by a hash of the tile's index, so the floor does not repeat; `repetitive=True` lays one
photograph in the same orientation everywhere instead, like a tiled floor. Featureless bands replace the floor
with plain grey. All tiles live in one atlas image so one cv2.remap call renders a frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

# Photographs in skimage.data that look like, or stand in for, a textured floor seen from 20 cm.
TEXTURES = (
    *("gravel", "brick", "grass", "moon", "coffee", "astronaut"),
    *("rocket", "camera", "hubble_deep_field", "chelsea", "coins"),
    *("immunohistochemistry", "page"),
)
PAD = 2  # replicated border around each atlas tile, so bilinear sampling never bleeds into a neighbour


def load_photo(name: str) -> np.ndarray:
    """A grey uint8 photograph from skimage.data."""
    try:
        from skimage import data
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RuntimeError("the simulator needs scikit-image: pip install 'robotd[sim]'") from e
    if name not in TEXTURES:
        raise ValueError(f"unknown texture {name!r}; choose from {', '.join(TEXTURES)}")
    img = getattr(data, name)()
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img, dtype=np.uint8)


@dataclass(frozen=True)
class Band:
    """A featureless stretch of floor: world x between x0_m and x1_m."""

    x0_m: float
    x1_m: float


class Floor:
    """Floor brightness (0…255 float) at world points, via texture-atlas coordinates for cv2.remap."""

    def __init__(
        self,
        textures: Sequence[str] = ("gravel",),
        *,
        tile_m: float = 0.12,
        texel_m: float = 0.25e-3,
        repetitive: bool = False,
        featureless: Sequence[Band] = (),
        contrast: float = 0.7,
        mean_level: float = 0.5,
        pixel_m: float | None = None,
        seed: int = 0,
    ) -> None:
        self.tile_m = tile_m
        self.texel_m = texel_m
        self.repetitive = repetitive
        self.featureless = tuple(featureless)
        self.seed = seed
        n = round(tile_m / texel_m)
        self.tile_px = n
        tiles = []
        for name in textures:
            photo = load_photo(name).astype(np.float32)
            side = min(photo.shape)
            crop = photo[:side, :side]
            tile = cv2.resize(crop, (n, n), interpolation=cv2.INTER_AREA)
            # Photos have very different brightness and contrast; normalise so that every tile reads as floor.
            tile = (tile - tile.mean()) / (tile.std() + 1e-6)
            tiles.append(tile)
        # The last atlas tile is the featureless one: plain grey.
        tiles.append(np.zeros((n, n), np.float32))
        self.variants = len(tiles) - 1
        cell = n + 2 * PAD
        atlas = np.zeros((cell, cell * len(tiles)), np.float32)
        for k, tile in enumerate(tiles):
            atlas[:, k * cell : (k + 1) * cell] = cv2.copyMakeBorder(tile, PAD, PAD, PAD, PAD, cv2.BORDER_REPLICATE)
        self.cell = cell
        if pixel_m is not None and pixel_m > texel_m:
            # A camera pixel integrates light over its footprint; without this the renderer would alias.
            sigma = 0.45 * pixel_m / texel_m
            atlas = cv2.GaussianBlur(atlas, (0, 0), sigma)
        # Albedo in [0, 1]; contrast is the standard deviation of the texture around the mean level.
        self.atlas = np.clip(mean_level + contrast * 0.25 * atlas, 0.0, 1.0).astype(np.float32)

    def atlas_coordinates(self, wx: np.ndarray, wy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Float32 atlas (map_x, map_y) for world points wx, wy (metres), for cv2.remap."""
        ts = self.tile_m
        fi = np.floor(wx / ts)
        fj = np.floor(wy / ts)
        lx = (wx - fi * ts) / self.texel_m  # 0 … tile_px along world x
        ly = (wy - fj * ts) / self.texel_m
        n = self.tile_px
        if self.repetitive:
            k = np.zeros(wx.shape, np.int64)
            u, v = lx, ly
        else:
            i = fi.astype(np.int64)
            j = fj.astype(np.int64)
            h = (i * 73856093) ^ (j * 19349663) ^ (self.seed * 83492791)
            h = (h ^ (h >> 13)) * 1274126177
            h = h ^ (h >> 16)
            k = np.abs(h) % self.variants
            d = (np.abs(h) // self.variants) % 8  # one of the 8 turns and flips of a square
            swap = (d & 1).astype(bool)
            u = np.where(swap, ly, lx)
            v = np.where(swap, lx, ly)
            u = np.where(d & 2, n - u, u)
            v = np.where(d & 4, n - v, v)
        for band in self.featureless:
            k = np.where((wx >= band.x0_m) & (wx <= band.x1_m), self.variants, k)
        map_x = (k * self.cell + PAD + u).astype(np.float32)
        map_y = (PAD + v).astype(np.float32)
        return map_x, map_y

    def sample(self, wx: np.ndarray, wy: np.ndarray) -> np.ndarray:
        """Albedo (float32, 0…1) at world points."""
        mx, my = self.atlas_coordinates(wx, wy)
        return cv2.remap(self.atlas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
