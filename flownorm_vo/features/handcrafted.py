"""Descriptor fields (Crivellaro & Lepetit, BMVC 2014): a non-learned feature extractor.

Per pyramid level l the image I_l (the image pyramid's 2×2 means) gives central-difference
gradients (gx, gy); the four channels are their positive and negative parts

    F = [max(gx, 0), max(−gx, 0), max(gy, 0), max(−gy, 0)]

each blurred with a Gaussian of ``blur_sigma`` level pixels. Splitting the signs keeps the
information of an edge's polarity while the blur widens the basin without cancelling opposite
edges (as blurring the signed gradient would). A brightness offset never enters (gradients).

Normalisation (``normalize``), so that the features are of order one and a gain cancels:

- ``"local"`` (default): divide by the local energy ``sqrt(G_s * Σ_c F_c²) + ε·2^l`` (Gaussian
  of ``local_sigma`` level px; ε in intensity-gradient units per level-0 pixel). Two views of
  the same surface get the same normalisation, whatever else each frame shows.
- ``"frame"``: divide each level by its RMS over the frame. Measured to bias the optimum:
  the RMS depends on the frame's whole content, so host and target differ by a few per cent
  and pose errors of ~1° appear at the ground-truth start on 4 of 40 benchmark pairs
  (docs/featuremetric.md). Kept for that comparison.

This is the baseline of the feature-metric aligner and usable without training.
"""

from __future__ import annotations

import cv2
import numpy as np

from flownorm_vo.features.base import FeatureExtractor
from flownorm_vo.kernels import image as kimage


class DescriptorFields(FeatureExtractor):
    """C = 4 descriptor-field channels per level, normalised to order one."""

    channels = 4
    name = "descriptor_fields"

    def __init__(self, blur_sigma: float = 1.0, normalize: str = "local",
                 local_sigma: float = 4.0, epsilon: float = 2.0) -> None:
        """``blur_sigma``: Gaussian blur of each channel (level px, > 0); ``normalize``:
        "local" or "frame" (module docstring); ``local_sigma`` (level px) and ``epsilon``
        (intensity gradient per level-0 pixel) of the local normalisation."""
        if not blur_sigma > 0 or not local_sigma > 0 or not epsilon > 0:
            raise ValueError(f"blur_sigma, local_sigma, epsilon must be > 0, got "
                             f"{blur_sigma}, {local_sigma}, {epsilon}")
        if normalize not in ("local", "frame"):
            raise ValueError(f"normalize must be 'local' or 'frame', got {normalize!r}")
        self.blur_sigma = float(blur_sigma)
        self.normalize = normalize
        self.local_sigma = float(local_sigma)
        self.epsilon = float(epsilon)

    def level_features(self, image: np.ndarray, level: int = 0) -> np.ndarray:
        """(H, W, 4) float32 descriptor fields of the level-``level`` image (H, W) float32."""
        img3, _ = kimage.level_image(np.ascontiguousarray(image, dtype=np.float32))
        gx = img3[..., 1]
        gy = img3[..., 2]
        feat = np.stack([np.maximum(gx, 0), np.maximum(-gx, 0), np.maximum(gy, 0),
                         np.maximum(-gy, 0)], axis=-1).astype(np.float32)
        feat = cv2.GaussianBlur(feat, (0, 0), sigmaX=self.blur_sigma, sigmaY=self.blur_sigma,
                                borderType=cv2.BORDER_REPLICATE)
        if self.normalize == "local":
            energy = cv2.GaussianBlur(np.sum(feat * feat, axis=-1), (0, 0),
                                      sigmaX=self.local_sigma, sigmaY=self.local_sigma,
                                      borderType=cv2.BORDER_REPLICATE)
            denom = np.sqrt(np.maximum(energy, 0.0)) + np.float32(self.epsilon * 2.0**level)
            feat = feat / denom[..., None]
        else:
            rms = float(np.sqrt(np.mean(np.square(feat, dtype=np.float64))))
            if rms > 0:
                feat = feat / np.float32(rms)
        return np.ascontiguousarray(feat, dtype=np.float32)

    def extract(self, image: np.ndarray, n_levels: int) -> list[np.ndarray]:
        """Feature maps of levels 0..n_levels-1 (the image pyramid's downsampling)."""
        level = np.ascontiguousarray(image, dtype=np.float32)
        out = []
        for lvl in range(n_levels):
            if lvl > 0:
                level = kimage.downsample_mean2x2(level)
            out.append(self.level_features(level, lvl))
        return out


class IntensityFeatures(FeatureExtractor):
    """C = 1: the image itself (scaled by ``scale``). The check that feature-metric alignment
    with F = I reduces to the photometric tracker's pose part, and a scale-free reference."""

    channels = 1
    name = "intensity"

    def __init__(self, scale: float = 1.0) -> None:
        """``scale`` multiplies the 0..255 intensities (1: the photometric residual units)."""
        self.scale = float(scale)

    def extract(self, image: np.ndarray, n_levels: int) -> list[np.ndarray]:
        """Level images of the image pyramid, as (H_l, W_l, 1) float32."""
        level = np.ascontiguousarray(image, dtype=np.float32)
        out = []
        for lvl in range(n_levels):
            if lvl > 0:
                level = kimage.downsample_mean2x2(level)
            out.append(np.ascontiguousarray((level * np.float32(self.scale))[..., None]))
        return out
