"""Texture bank: procedural patterns and real photographs (scikit-image's bundled samples).

Photographs give the renders the texture statistics that make feature matching behave as on real
images; procedural patterns (wood, tiles, brick, noise, printed labels) give variety. Textures are
float32 RGB in [0, 1].
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "page", "text",
               "moon", "brick", "gravel", "grass", "horse", "clock", "hubble_deep_field",
               "immunohistochemistry", "retina", "colorwheel", "logo", "motorcycle_left")


@functools.lru_cache(maxsize=1)
def photographs(max_side: int = 384) -> tuple[np.ndarray, ...]:
    """The sample photographs scikit-image ships (those present offline), as RGB float32."""
    import skimage.data

    out = []
    for name in PHOTO_NAMES:
        try:
            img = getattr(skimage.data, name)()
        except Exception:  # images that need a download are skipped: no network at run time
            continue
        img = np.asarray(img)
        if img.dtype == bool:
            img = img.astype(np.uint8) * 255
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, 2)
        img = img[..., :3].astype(np.float32)
        img /= 255.0 if img.max() > 1.5 else 1.0
        s = max_side / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        out.append(np.ascontiguousarray(img))
    return tuple(out)


def _noise(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    """Fractal value noise in [0, 1], tileable (built by wrapping resizes of random grids)."""
    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells)).astype(np.float32)
        tiled = np.tile(grid, (3, 3))
        up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)[size:2 * size, size:2 * size]
        acc += amp * up
        total += amp
        amp *= 0.55
    acc /= total
    return (acc - acc.min()) / max(np.ptp(acc), 1e-6)


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    hsv = np.stack([rng.integers(0, 180, n), rng.integers(60, 230, n), rng.integers(90, 255, n)], 1)
    return cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255


def wood(rng, size=256):
    n = _noise(rng, size, 4)
    y = np.linspace(0, 1, size, dtype=np.float32)[:, None]
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(6, 14) * y + 3.0 * n))
    base = np.array([rng.uniform(0.45, 0.7), rng.uniform(0.28, 0.42), rng.uniform(0.12, 0.22)], np.float32)
    return np.clip(base * (0.65 + 0.35 * rings[..., None] + 0.1 * n[..., None]), 0, 1)


def tiles(rng, size=256):
    k = int(rng.integers(2, 6))
    cell = size // k
    cols = _palette(rng, 2) if rng.random() < 0.5 else np.repeat(_palette(rng, 1), 2, 0) * [[1.0], [0.8]]
    idx = (np.arange(size)[:, None] // cell + np.arange(size)[None, :] // cell) % 2
    img = cols[idx] * (0.85 + 0.15 * _noise(rng, size, 3)[..., None])
    grout = (np.arange(size) % cell < max(2, cell // 16))
    img[grout, :] = 0.25
    img[:, grout] = 0.25
    return img.astype(np.float32)


def brick(rng, size=256):
    rows = int(rng.integers(4, 9))
    h = size // rows
    img = np.empty((size, size, 3), np.float32)
    base = _palette(rng, 1)[0] * 0.6 + np.array([0.35, 0.12, 0.08], np.float32)
    for r in range(rows + 1):
        shift = (h if r % 2 else 0)
        for c in range(-1, size // (2 * h) + 2):
            x0 = c * 2 * h + shift
            img[r * h:(r + 1) * h, max(x0, 0):max(x0 + 2 * h, 0)] = np.clip(base * rng.uniform(0.75, 1.15), 0, 1)
    img *= 0.8 + 0.2 * _noise(rng, size, 4)[..., None]
    img[np.arange(size) % h < 3] = 0.75
    return img


def plaster(rng, size=256):
    base = np.clip(_palette(rng, 1)[0] * 0.35 + 0.6, 0, 1)
    return (base * (0.8 + 0.2 * _noise(rng, size, 6)[..., None])).astype(np.float32)


def label(rng, width=256, height=192):
    """A printed package label: coloured ground, stripes, blobs and text (strong local features)."""
    cols = (_palette(rng, 4) * 255).astype(np.uint8)
    img = np.empty((height, width, 3), np.uint8)
    img[:] = cols[0]
    for _ in range(int(rng.integers(1, 4))):
        y0 = int(rng.integers(0, height))
        img[y0:y0 + int(rng.integers(8, 40))] = cols[int(rng.integers(1, 4))]
    for _ in range(int(rng.integers(2, 6))):
        c = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(img, c, int(rng.integers(6, 40)), tuple(int(x) for x in cols[int(rng.integers(0, 4))]), -1)
    for _ in range(int(rng.integers(2, 5))):
        text = "".join(rng.choice(list("ABCDEFGHKMNPRSTUVXYZ0123456789"), int(rng.integers(3, 8))))
        org = (int(rng.integers(0, width // 2)), int(rng.integers(20, height)))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.6, 1.6)),
                    tuple(int(x) // 3 for x in cols[int(rng.integers(0, 4))]), int(rng.integers(1, 4)), cv2.LINE_AA)
    return img.astype(np.float32) / 255


def photo_crop(rng, min_side=96):
    """A random crop of a bundled photograph."""
    photo = photographs()[int(rng.integers(len(photographs())))]
    h, w = photo.shape[:2]
    ch, cw = int(rng.integers(min(min_side, h), h + 1)), int(rng.integers(min(min_side, w), w + 1))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    return np.ascontiguousarray(photo[y0:y0 + ch, x0:x0 + cw])


class TextureBank:
    """Textures of one room; faces refer to them by index."""

    def __init__(self) -> None:
        self.images: list[np.ndarray] = []
        self._photo_ids: dict[int, int] = {}
        self._atlas = None

    def add(self, image: np.ndarray) -> int:
        self.images.append(np.ascontiguousarray(image, dtype=np.float32))
        self._atlas = None
        return len(self.images) - 1

    def photo(self, index: int) -> int:
        """The id of bundled photograph ``index`` (added once, however often it is used)."""
        if index not in self._photo_ids:
            self._photo_ids[index] = self.add(photographs()[index])
        return self._photo_ids[index]

    def atlas(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """All texels in one (N, 3) array, with each texture's first row index, width and height:
        lets the renderer sample every pixel of a view in one gather."""
        if self._atlas is None:
            sizes = np.array([im.shape[:2] for im in self.images], np.int64)
            start = np.concatenate([[0], np.cumsum(sizes[:, 0] * sizes[:, 1])[:-1]])
            flat = np.concatenate([im.reshape(-1, 3) for im in self.images])
            self._atlas = (flat, start, sizes[:, 1], sizes[:, 0])
        return self._atlas

    def size(self, index: int) -> tuple[int, int]:
        h, w = self.images[index].shape[:2]
        return w, h
