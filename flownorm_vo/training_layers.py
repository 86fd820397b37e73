"""Training pairs that look like the world, and start flows that err like the motion prior.

Beside the rendered rooms of :mod:`flownorm_vo.training_data`, two things the flow network
needs to transfer to real images and to the VO (issue #14, docs/flow_network.md):

* **Layer pairs** (FlyingChairs-style, Dosovitskiy et al. 2015): a background and 1–4
  foreground layers cut from the scikit-image photographs (``skimage.data``: real camera
  images, no download), each with its own motion (a homography for the background, an
  affine map per layer), composited in depth order in both images, so that layers occlude
  each other and the background. Ground truth: the owning layer's motion at every pixel of
  image A; a pixel is valid when its destination is inside image B and its four bilinear
  neighbours there are owned by the same layer (occlusions and mixed edges removed).
  Camera effects: optical blur per image, a per-layer gain change, then the shared
  photometric augmentation (response curve, vignette, exposure, noise, 8-bit quantisation).
* **Start flows** (:class:`StartErrors`): the network refines a start flow (the motion
  prior) in the VO; its training start is the ground truth, smoothed as the prior's cell
  depth smooths it, plus an error field drawn from the prior's errors measured in VO runs
  (``scripts/measure_prior_error.py`` → ``flow/prior_error.json``): one measured pair's
  mean vector (turned by a random angle), affine part and remaining RMS.

Convention as :func:`flownorm_vo.training_data.make_sample`: flow from image 0 to image 1
in input pixels (u, v).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.config import option
from flownorm_vo.training_data import DataConfig, augment_photometric

__all__ = [
    "PRIOR_ERROR_FILE",
    "LayerConfig",
    "StartErrors",
    "make_layer_sample",
    "photos",
    "smooth_flow",
]

PRIOR_ERROR_FILE = Path(__file__).resolve().parent / "flow" / "prior_error.json"

# scikit-image's bundled photographs (camera images and real textures; no download)
_PHOTOS = ("astronaut", "camera", "coffee", "chelsea", "rocket", "brick", "grass", "gravel",
           "moon", "coins", "hubble_deep_field", "immunohistochemistry", "cat", "clock",
           "page", "text", "retina")


@dataclass
class LayerConfig:
    """The layer-pair recipe (sizes in pixels of the (W, H) output)."""

    size: tuple[int, int] = option((320, 240), "pair size (W, H)", low=16)
    layers: tuple[int, int] = option((1, 4), "foreground layers per pair (min, max)", low=0)
    layer_size: tuple[float, float] = option((40.0, 150.0), "layer diameter range (px)", low=4)
    max_shift: float = option(24.0, "max translation of a layer or the background (px)", low=0)
    max_rotation_deg: float = option(12.0, "max rotation of a layer (degrees)", low=0)
    scale_log_range: float = option(0.12, "layer scale change exp(U(-r, r))", low=0)
    perspective: float = option(3e-4, "max perspective terms of the background homography",
                                low=0)
    blur_max: float = option(1.2, "max Gaussian blur σ per image (px)", low=0)
    layer_gain: float = option(0.1, "per-layer gain change in image B, exp(U(-r, r))", low=0)


@functools.lru_cache(maxsize=1)
def photos() -> tuple[np.ndarray, ...]:
    """The scikit-image photographs as grey float32 0..255 (loaded once per process)."""
    import skimage.data

    out = []
    for name in _PHOTOS:
        img = np.asarray(getattr(skimage.data, name)(), np.float32)
        if img.ndim == 3:
            img = img[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32)
        if img.max() <= 1.0:
            img = img * 255.0
        out.append(np.ascontiguousarray(img))
    return tuple(out)


def _texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A random similarity view (scale, rotation, position, flip) of a random photo, (h, w)."""
    src = photos()[int(rng.integers(len(photos())))]
    sh, sw = src.shape
    scale = float(np.exp(rng.uniform(np.log(0.5), np.log(1.6)))) * max(w / sw, h / sh)
    angle = rng.uniform(-30.0, 30.0)
    M = cv2.getRotationMatrix2D((sw / 2.0, sh / 2.0), angle, scale)
    M[:, 2] += (w / 2.0 - sw / 2.0, h / 2.0 - sh / 2.0)
    M[:, 2] += rng.uniform(-0.3, 0.3, 2) * (sw * scale, sh * scale)
    tex = cv2.warpAffine(src, M, (w, h), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT101)
    return tex[:, ::-1].copy() if rng.uniform() < 0.5 else tex


def _blob(rng: np.random.Generator, w: int, h: int, diameter: float) -> np.ndarray:
    """A random star-shaped polygon mask (h, w) uint8 {0, 1} somewhere in the image."""
    cx, cy = rng.uniform(0.1 * w, 0.9 * w), rng.uniform(0.1 * h, 0.9 * h)
    n = int(rng.integers(5, 13))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = 0.5 * diameter * rng.uniform(0.45, 1.0, n)
    pts = np.stack((cx + rad * np.cos(ang), cy + rad * np.sin(ang)), 1)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.rint(pts).astype(np.int32)], 1)
    return mask


def _layer_motion(rng: np.random.Generator, cfg: LayerConfig, centre: tuple[float, float],
                  shift_scale: float) -> np.ndarray:
    """(3, 3) affine motion of a layer about its centre."""
    ang = np.radians(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
    s = float(np.exp(rng.uniform(-cfg.scale_log_range, cfg.scale_log_range)))
    R = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    c = np.asarray(centre)
    t = rng.uniform(-1.0, 1.0, 2) * cfg.max_shift * shift_scale
    H = np.eye(3)
    H[:2, :2] = R
    H[:2, 2] = c - R @ c + t
    return H


def _background_motion(rng: np.random.Generator, cfg: LayerConfig, w: int, h: int,
                       shift_scale: float) -> np.ndarray:
    """(3, 3) homography of the background: a small similarity plus perspective terms."""
    H = _layer_motion(rng, LayerConfig(max_rotation_deg=0.4 * cfg.max_rotation_deg,
                                       scale_log_range=0.5 * cfg.scale_log_range,
                                       max_shift=cfg.max_shift),
                      (0.5 * (w - 1), 0.5 * (h - 1)), shift_scale)
    P = np.eye(3)
    P[2, :2] = rng.uniform(-cfg.perspective, cfg.perspective, 2)
    C = np.array([[1, 0, 0.5 * (w - 1)], [0, 1, 0.5 * (h - 1)], [0, 0, 1]])
    return H @ C @ P @ np.linalg.inv(C)


def _apply(H: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = H[2, 0] * xs + H[2, 1] * ys + H[2, 2]
    return ((H[0, 0] * xs + H[0, 1] * ys + H[0, 2]) / d,
            (H[1, 0] * xs + H[1, 1] * ys + H[1, 2]) / d)


def make_layer_sample(rng: np.random.Generator, cfg: LayerConfig | None = None,
                      data: DataConfig | None = None, augment: bool = True,
                      shift_scale: float = 1.0) -> dict[str, np.ndarray]:
    """One layer pair as :func:`~flownorm_vo.training_data.make_sample` returns it: images
    (2, H, W) float32 0..255, flow (2, H, W) input px, valid (H, W) float32, skip 0.

    ``shift_scale`` scales the translations (curriculum); ``augment`` False leaves out
    blur, gain change and the photometric augmentation (validation pairs)."""
    cfg = cfg or LayerConfig()
    data = data or DataConfig()
    w, h = cfg.size
    n = int(rng.integers(cfg.layers[0], cfg.layers[1] + 1))
    textures = [_texture(rng, w, h)]
    masks = [np.ones((h, w), np.uint8)]
    motions = [_background_motion(rng, cfg, w, h, shift_scale)]
    for _ in range(n):
        m = _blob(rng, w, h, rng.uniform(*cfg.layer_size))
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        textures.append(_texture(rng, w, h))
        masks.append(m)
        motions.append(_layer_motion(rng, cfg, (float(xs.mean()), float(ys.mean())),
                                     shift_scale))
    gains = [1.0] * len(textures)
    if augment:
        gains = [float(np.exp(rng.uniform(-cfg.layer_gain, cfg.layer_gain))) for _ in textures]
    img_a = np.zeros((h, w), np.float32)
    img_b = np.zeros((h, w), np.float32)
    own_a = np.zeros((h, w), np.int32)
    own_b = np.zeros((h, w), np.int32)
    for k, (tex, mask, H, g) in enumerate(zip(textures, masks, motions, gains)):
        sel = mask > 0
        img_a[sel], own_a[sel] = tex[sel], k
        tex_b = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REFLECT101)
        mask_b = cv2.warpPerspective(mask, H, (w, h), flags=cv2.INTER_NEAREST) > 0
        if k == 0:
            mask_b[:] = True  # the background fills the frame (reflected beyond the photo)
        img_b[mask_b], own_b[mask_b] = tex_b[mask_b] * g, k
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    flow = np.zeros((h, w, 2), np.float32)
    for k, H in enumerate(motions):
        sel = own_a == k
        u, v = _apply(H, xs[sel], ys[sel])
        flow[sel, 0] = u - xs[sel]
        flow[sel, 1] = v - ys[sel]
    ub, vb = xs + flow[..., 0], ys + flow[..., 1]
    inside = (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1)
    valid = inside.copy()
    u0 = np.clip(np.floor(ub), 0, w - 1).astype(np.int64)
    v0 = np.clip(np.floor(vb), 0, h - 1).astype(np.int64)
    for du in (0, 1):  # all four bilinear neighbours in B belong to the same layer
        for dv in (0, 1):
            valid &= own_b[np.minimum(v0 + dv, h - 1), np.minimum(u0 + du, w - 1)] == own_a
    if augment:
        for img in (img_a, img_b):
            s = rng.uniform(0.0, cfg.blur_max)
            if s > 0.3:
                img[:] = cv2.GaussianBlur(img, (0, 0), s)
        img_a, img_b = augment_photometric(np.clip(img_a, 0, 255), np.clip(img_b, 0, 255),
                                           rng, data)
    else:
        img_a = np.clip(np.rint(img_a), 0, 255)
        img_b = np.clip(np.rint(img_b), 0, 255)
    return {
        "images": np.ascontiguousarray(np.stack((img_a, img_b)).astype(np.float32)),
        "flow": np.ascontiguousarray(flow.transpose(2, 0, 1)),
        "valid": np.ascontiguousarray(valid.astype(np.float32)),
        "skip": np.int64(0),
    }


def smooth_flow(flow: np.ndarray, valid: np.ndarray, sigma: float) -> np.ndarray:
    """(2, H, W) flow averaged over valid pixels with a Gaussian of ``sigma`` px
    (normalised convolution: invalid pixels take their neighbours' mean)."""
    v = valid.astype(np.float32)
    den = cv2.GaussianBlur(v, (0, 0), sigma) + 1e-6
    return np.stack([cv2.GaussianBlur(f * v, (0, 0), sigma) / den for f in flow])


class StartErrors:
    """Draws start flows whose error follows the motion prior's measured in VO runs.

    ``path``: JSON of ``scripts/measure_prior_error.py`` (errors in 320×240 px; scaled to
    the sample's width). A start is ``smooth_flow(GT, σ = smooth_px) + e`` with ``e`` one
    measured pair's mean vector (turned by a random angle), its affine part and a smooth
    random field of its remaining RMS, all times ``scale`` (curriculum).
    """

    def __init__(self, path: str | Path = PRIOR_ERROR_FILE, smooth_px: float = 6.0) -> None:
        p = Path(path)
        pairs = json.loads(p.read_text())["pairs"]
        if not pairs:
            raise ValueError(f"{p}: no measured prior errors")
        self.mean = np.array([r["mean"] for r in pairs], np.float64)
        self.gradient = np.array([r["gradient"] for r in pairs], np.float64)
        self.rest = np.array([r["rest_rms"] for r in pairs], np.float64)
        self.epe = np.array([r["epe_median"] for r in pairs], np.float64)
        self.smooth_px = float(smooth_px)

    def error(self, rng: np.random.Generator, h: int, w: int, scale: float = 1.0
              ) -> np.ndarray:
        """(2, h, w) float32 error field of one measured pair (input px of a width-w image)."""
        i = int(rng.integers(len(self.rest)))
        k = w / 320.0
        a = rng.uniform(0, 2 * np.pi)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        mean = rot @ self.mean[i] * k
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        x = (xs - 0.5 * (w - 1)) / (100.0 * k)
        y = (ys - 0.5 * (h - 1)) / (100.0 * k)
        G = rot @ self.gradient[i] @ rot.T * k
        e = np.stack((mean[0] + G[0, 0] * x + G[0, 1] * y,
                      mean[1] + G[1, 0] * x + G[1, 1] * y))
        noise = rng.normal(size=(2, max(2, h // 16), max(2, w // 16))).astype(np.float32)
        noise = np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_CUBIC) for c in noise])
        rms = float(np.sqrt(np.mean(np.sum(noise**2, 0)))) + 1e-6
        e = e + noise * (self.rest[i] * k / rms)
        return (e * scale).astype(np.float32)

    def start(self, rng: np.random.Generator, flow: np.ndarray, valid: np.ndarray,
              scale: float = 1.0) -> np.ndarray:
        """(2, H, W) float32 start flow for a sample's GT ``flow`` (2, H, W) and ``valid``."""
        _, h, w = flow.shape
        base = smooth_flow(flow, valid, self.smooth_px * w / 320.0)
        return (base + self.error(rng, h, w, scale)).astype(np.float32)
