"""Texture library of the renderer: real photographs plus procedural textures, mip-mapped.

Every texture is a square grey image of ``TEX_SIZE`` texels with values in [0, 1], stored with
its full box-filtered mip pyramid in one flat float32 array, so the numba shader can sample any
texture at any level of detail (trilinear filtering, mirrored repeat addressing).

The library content is fixed (its procedural textures use a constant seed); a scene's ``seed``
only chooses which textures go where. Photographs are the ones scikit-image ships offline.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

TEX_SIZE = 512
"""Edge length (texels) of level 0 of every texture; a power of two."""

PHOTO_NAMES: tuple[str, ...] = (
    "camera", "astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel",
    "text", "moon", "page", "coins", "clock", "cell", "hubble_deep_field",
    "immunohistochemistry",
)
"""scikit-image photographs used when present (all exist offline in scikit-image 0.26)."""

PROCEDURAL_NAMES: tuple[str, ...] = (
    "fbm_fine", "fbm_coarse", "fbm_ridged", "checker_fine", "checker_coarse",
    "blobs_small", "blobs_large", "noise_checker",
)

_LIBRARY_SEED = 20240601


@dataclass(frozen=True)
class TextureLibrary:
    """All textures with their mip pyramids.

    Attributes:
        names: (T,) texture names; index = texture id used by scene quads.
        texels: (M,) float32, every level of every texture, row-major, values in [0, 1].
        offsets: (T, L) int64 start index of level l of texture k in ``texels``.
        base_size: edge length of level 0 (level l has ``base_size >> l``).
        n_levels: L = log2(base_size) + 1 (down to 1×1).
    """

    names: tuple[str, ...]
    texels: np.ndarray
    offsets: np.ndarray
    base_size: int
    n_levels: int

    def index(self, name: str) -> int:
        """Texture id of ``name`` (ValueError if unknown)."""
        return self.names.index(name)

    def level(self, k: int, l: int) -> np.ndarray:
        """(N, N) float32 view of level ``l`` of texture ``k``."""
        n = self.base_size >> l
        start = int(self.offsets[k, l])
        return self.texels[start : start + n * n].reshape(n, n)

    @property
    def photo_ids(self) -> np.ndarray:
        """(P,) int32 ids of the photographs."""
        return np.array([i for i, n in enumerate(self.names) if n in PHOTO_NAMES], np.int32)

    @property
    def procedural_ids(self) -> np.ndarray:
        """(P,) int32 ids of the procedural textures."""
        return np.array([i for i, n in enumerate(self.names) if n in PROCEDURAL_NAMES], np.int32)


def _normalise(img: np.ndarray, lo: float = 0.06, hi: float = 0.94) -> np.ndarray:
    """Stretch the 1st..99th percentile of ``img`` to [lo, hi] and clip (float32)."""
    img = img.astype(np.float64)
    p1, p99 = np.percentile(img, [1.0, 99.0])
    scale = (hi - lo) / max(p99 - p1, 1e-9)
    return np.clip(lo + (img - p1) * scale, 0.0, 1.0).astype(np.float32)


def _photo(name: str, size: int) -> np.ndarray | None:
    """Grey, centre-cropped square, resized photograph, or None if not available offline."""
    try:
        import skimage.data as skd

        img = getattr(skd, name)()
    except Exception as exc:  # missing file or function in this scikit-image version
        log.debug("photo %s unavailable: %s", name, exc)
        return None
    img = np.asarray(img)
    if img.ndim == 3:
        rgb = img[..., :3].astype(np.float64)
        img = rgb @ np.array([0.299, 0.587, 0.114])
    img = img.astype(np.float64)
    h, w = img.shape
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    img = img[y0 : y0 + s, x0 : x0 + s]
    interp = cv2.INTER_AREA if s > size else cv2.INTER_CUBIC
    img = cv2.resize(img.astype(np.float32), (size, size), interpolation=interp)
    return _normalise(img)


def _value_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise: a ``cells``² random grid upsampled bicubically to size²."""
    grid = rng.random((cells + 3, cells + 3)).astype(np.float32)
    up = cv2.resize(grid, (size * (cells + 3) // cells,) * 2, interpolation=cv2.INTER_CUBIC)
    o = size // cells
    return up[o : o + size, o : o + size]


def _fbm(rng: np.random.Generator, size: int, base_cells: int, octaves: int,
         persistence: float) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, cells = 1.0, base_cells
    for _ in range(octaves):
        if cells > size:
            break
        out += amp * _value_noise(rng, size, cells)
        amp *= persistence
        cells *= 2
    return out


def _checker(size: int, square: int) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size]
    c = (((x // square) + (y // square)) % 2).astype(np.float32)
    return cv2.GaussianBlur(c, (0, 0), 0.8)


def _blobs(rng: np.random.Generator, size: int, n: int, radius: float) -> np.ndarray:
    img = np.zeros((size, size), np.float32)
    pts = rng.integers(0, size, size=(n, 2))
    vals = rng.uniform(0.3, 1.0, size=n).astype(np.float32)
    img[pts[:, 0], pts[:, 1]] = vals
    img = cv2.GaussianBlur(img, (0, 0), radius, borderType=cv2.BORDER_REFLECT)
    img = img / max(float(img.max()), 1e-9)
    return np.tanh(4.0 * img).astype(np.float32)


def _procedural(name: str, rng: np.random.Generator, size: int) -> np.ndarray:
    if name == "fbm_fine":
        img = _fbm(rng, size, 16, 6, 0.7)
    elif name == "fbm_coarse":
        img = _fbm(rng, size, 2, 9, 0.6)
    elif name == "fbm_ridged":
        img = 1.0 - np.abs(_fbm(rng, size, 4, 7, 0.55) - 0.9)
    elif name == "checker_fine":
        img = _checker(size, 16) + 0.3 * _fbm(rng, size, 8, 6, 0.6)
    elif name == "checker_coarse":
        img = _checker(size, 64) + 0.3 * _fbm(rng, size, 16, 5, 0.6)
    elif name == "blobs_small":
        img = _blobs(rng, size, 900, 3.0) + 0.2 * _fbm(rng, size, 32, 4, 0.6)
    elif name == "blobs_large":
        img = _blobs(rng, size, 60, 14.0) + 0.3 * _fbm(rng, size, 4, 8, 0.6)
    elif name == "noise_checker":
        img = _checker(size, 128) * 0.6 + _fbm(rng, size, 64, 3, 0.7)
    else:  # pragma: no cover - names are a fixed tuple
        raise ValueError(name)
    return _normalise(img)


def build_mip_pyramid(tex: np.ndarray) -> list[np.ndarray]:
    """Box-filtered mip pyramid of a square power-of-two texture, level 0 first (down to 1×1)."""
    levels = [np.ascontiguousarray(tex, np.float32)]
    while levels[-1].shape[0] > 1:
        t = levels[-1]
        levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return levels


def make_library(images: dict[str, np.ndarray]) -> TextureLibrary:
    """Pack square power-of-two float images (same size, values in [0, 1]) into a library."""
    names = tuple(images)
    size = next(iter(images.values())).shape[0]
    if size & (size - 1):
        raise ValueError(f"texture size {size} is not a power of two")
    n_levels = int(np.log2(size)) + 1
    chunks: list[np.ndarray] = []
    offsets = np.zeros((len(names), n_levels), np.int64)
    pos = 0
    for k, name in enumerate(names):
        img = images[name]
        if img.shape != (size, size):
            raise ValueError(f"texture {name} has shape {img.shape}, expected {(size, size)}")
        for l, lev in enumerate(build_mip_pyramid(img)):
            offsets[k, l] = pos
            chunks.append(lev.ravel())
            pos += lev.size
    texels = np.ascontiguousarray(np.concatenate(chunks), np.float32)
    return TextureLibrary(names, texels, offsets, size, n_levels)


@functools.lru_cache(maxsize=2)
def texture_library(size: int = TEX_SIZE) -> TextureLibrary:
    """The renderer's texture library (cached): available photographs + procedural textures."""
    rng = np.random.default_rng(_LIBRARY_SEED)
    images: dict[str, np.ndarray] = {}
    for name in PHOTO_NAMES:
        img = _photo(name, size)
        if img is not None:
            images[name] = img
    for name in PROCEDURAL_NAMES:
        images[name] = _procedural(name, rng, size)
    return make_library(images)
