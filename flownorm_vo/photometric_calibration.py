"""Photometric calibration of TUM-MonoVO: inverse response G⁻¹ (pcalib.txt) and vignette V.

Image model: ``I(x) = G(t · V(x) · B(x))`` with exposure t, vignette V ∈ (0, 1] and scene
irradiance B. The correction hands the VO ``G⁻¹(I(x)) / V(x)`` (= t·B) on the 0..255 scale.

Convention: exposure stays separate (as DSO keeps it); ``to_irradiance`` never divides by t.
G⁻¹ is rescaled to 0..255 on reading, via (G − min) / (max − min) · 255, as DSO does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.errors import InputError

PHOTOMETRIC_MODES = ("full", "response", "none")


def gamma_inv_response(gamma: float = 2.2) -> np.ndarray:
    """Gamma-like inverse response ``G⁻¹(I) = 255 · (I/255)^γ`` as (256,) float32.

    γ > 1 darkens mid-tones on the way back, i.e. the forward response G brightens them,
    like a camera's gamma encoding.
    """
    if gamma <= 0:
        raise ValueError(f"gamma must be positive, got {gamma}")
    levels = np.arange(256, dtype=np.float64) / 255.0
    return (255.0 * levels**gamma).astype(np.float32)


def radial_vignette(size: tuple[int, int], strength: float = 0.4) -> np.ndarray:
    """Smooth test vignette of ``size`` (w, h): ``1 − strength·(r/r_max)²``, (h, w) float32."""
    w, h = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    r2 = (u - (w - 1) / 2) ** 2 + (v - (h - 1) / 2) ** 2
    r2 /= r2.max() if r2.max() > 0 else 1.0
    return (1.0 - strength * r2).astype(np.float32)


def _normalise_inv_response(g: np.ndarray) -> np.ndarray:
    g = np.asarray(g, dtype=np.float64)
    return ((g - g.min()) / (g.max() - g.min()) * 255.0).astype(np.float32)


@dataclass
class PhotometricCalibration:
    """Inverse response (256,) float32 on 0..255 (None = linear) and vignette (H, W) float32
    normalised to max 1 at the *input* image size (None = flat)."""

    inv_response: np.ndarray | None = None
    vignette: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.inv_response is not None:
            g = np.asarray(self.inv_response, dtype=np.float32)
            if g.shape != (256,):
                raise ValueError(f"inv_response must have shape (256,), got {g.shape}")
            if not np.all(np.diff(g) > 0):
                raise ValueError("inv_response must be strictly increasing")
            self.inv_response = g
        if self.vignette is not None:
            v = np.asarray(self.vignette, dtype=np.float32)
            if v.ndim != 2:
                raise ValueError(f"vignette must be 2-D, got shape {v.shape}")
            self.vignette = np.ascontiguousarray(v)

    @classmethod
    def from_files(
        cls,
        pcalib_path: str | Path | None,
        vignette_path: str | Path | None,
        image_size: tuple[int, int],
    ) -> PhotometricCalibration:
        """Read pcalib.txt and/or vignette.png; ``image_size`` = (w, h) of the *input* images.

        Raises InputError naming the file (and line) on any malformed content.
        """
        inv = read_pcalib(pcalib_path) if pcalib_path is not None else None
        vig = read_vignette(vignette_path, image_size) if vignette_path is not None else None
        return cls(inv, vig)

    def to_irradiance(self, image_u8: np.ndarray, mode: str = "full") -> np.ndarray:
        """(H, W) uint8 image → (H, W) float32 ``G⁻¹(I)/V`` (0..255 scale).

        mode: "full" (G⁻¹ and V where present), "response" (G⁻¹ only), "none" (image as
        float). Pixels with V ≤ 1e-6 (never lit) become 0.
        """
        if mode not in PHOTOMETRIC_MODES:
            raise ValueError(f"mode must be one of {PHOTOMETRIC_MODES}, got {mode!r}")
        if image_u8.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image, got {image_u8.dtype}")
        if mode == "none" or self.inv_response is None:
            out = image_u8.astype(np.float32)
        else:
            out = self.inv_response[image_u8]
        if mode == "full" and self.vignette is not None:
            if self.vignette.shape != image_u8.shape:
                raise ValueError(
                    f"vignette shape {self.vignette.shape} != image shape {image_u8.shape}"
                )
            lit = self.vignette > 1e-6
            out = np.divide(out, self.vignette, out=np.zeros_like(out), where=lit)
        return out

    def apply_forward(self, irradiance: np.ndarray, exposure: float = 1.0) -> np.ndarray:
        """Forward image model: (H, W) irradiance B → uint8 ``I = round(G(t·V·B))``, clipped.

        G is the inverse of ``inv_response`` by linear interpolation (linear when None);
        values beyond G⁻¹(255) clip to 255.
        """
        e = np.asarray(irradiance, dtype=np.float64) * float(exposure)
        if self.vignette is not None:
            e = e * self.vignette
        if self.inv_response is not None:
            g = self.inv_response.astype(np.float64)
            e = np.interp(e, g, np.arange(256, dtype=np.float64))
        return np.clip(np.rint(e), 0, 255).astype(np.uint8)


def read_pcalib(path: str | Path) -> np.ndarray:
    """pcalib.txt (first line: 256 strictly increasing floats) → (256,) float32 on 0..255."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "photometric calibration file not found")
    try:
        with path.open(encoding="utf-8") as fh:
            first = fh.readline()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    tokens = first.split()
    if len(tokens) != 256:
        raise InputError(path, f"expected 256 values, found {len(tokens)}", line=1)
    values = np.empty(256, dtype=np.float64)
    for i, tok in enumerate(tokens):
        try:
            values[i] = float(tok)
        except ValueError:
            raise InputError(path, f"value {i} is not a number: {tok!r}", line=1) from None
        if not math.isfinite(values[i]):
            raise InputError(path, f"value {i} is not finite: {tok!r}", line=1)
    steps = np.diff(values)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise InputError(path, f"values must be strictly increasing: value {i} ({values[i]:g}) "
                         f"<= value {i - 1} ({values[i - 1]:g})", line=1)
    return _normalise_inv_response(values)


def read_vignette(path: str | Path, image_size: tuple[int, int]) -> np.ndarray:
    """8- or 16-bit mono PNG → (h, w) float32 normalised by its max; must be ``image_size``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "vignette file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot decode vignette image")
    if img.ndim != 2:
        raise InputError(path, f"vignette must be a single-channel image, found {img.shape[2]} "
                         "channels")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(path, f"vignette must be 8- or 16-bit, found {img.dtype}")
    h, w = img.shape
    if (w, h) != tuple(image_size):
        raise InputError(path, f"vignette is {w}x{h} but images are "
                         f"{image_size[0]}x{image_size[1]}")
    vmax = float(img.max())
    if vmax <= 0:
        raise InputError(path, "vignette is all zero")
    return (img.astype(np.float32) / vmax).astype(np.float32)


def write_pcalib(path: str | Path, inv_response: np.ndarray) -> None:
    """Write (256,) inverse response as one line of 256 floats (pcalib.txt)."""
    g = np.asarray(inv_response, dtype=np.float64)
    if g.shape != (256,):
        raise ValueError(f"inv_response must have shape (256,), got {g.shape}")
    Path(path).write_text(" ".join(f"{v:.9g}" for v in g) + "\n", encoding="utf-8")


def write_vignette(path: str | Path, vignette: np.ndarray) -> None:
    """Write (H, W) vignette as a 16-bit PNG scaled so that its max is 65535."""
    v = np.asarray(vignette, dtype=np.float64)
    if v.ndim != 2 or v.max() <= 0 or v.min() < 0:
        raise ValueError("vignette must be 2-D, non-negative and not all zero")
    img = np.clip(np.rint(v / v.max() * 65535.0), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
