"""Photometric camera model of the renderer: I = G(t/t_ref · V · B) (+ noise), 8-bit.

B is scene irradiance on the 0..255 scale, t the exposure time, t_ref the preset's nominal
exposure, V the vignette (1 at the centre), G the response mapping energy 0..255 → 0..255
(clipped). ``inverse_response_table`` is what pcalib.txt stores: G⁻¹ at the 256 grey levels.
"""

from __future__ import annotations

import numpy as np

from flownorm_vo.synth.config import PhotometricSpec


def response(energy: np.ndarray, spec: PhotometricSpec) -> np.ndarray:
    """G: energy (0..255 scale, clipped) → grey value in 0..255 (float)."""
    e = np.clip(np.asarray(energy, np.float64) / 255.0, 0.0, 1.0)
    if spec.response == "linear":
        g = e
    elif spec.response == "gamma":
        g = e ** (1.0 / spec.gamma)
    elif spec.response == "filmic":
        a = spec.filmic_a
        g = (1.0 - np.exp(-a * e)) / (1.0 - np.exp(-a))
    else:
        raise ValueError(spec.response)
    return 255.0 * g


def inverse_response(grey: np.ndarray, spec: PhotometricSpec) -> np.ndarray:
    """G⁻¹: grey value 0..255 → energy 0..255 (exact inverse of ``response`` on [0, 255])."""
    g = np.clip(np.asarray(grey, np.float64) / 255.0, 0.0, 1.0)
    if spec.response == "linear":
        e = g
    elif spec.response == "gamma":
        e = g**spec.gamma
    elif spec.response == "filmic":
        a = spec.filmic_a
        e = -np.log1p(-g * (1.0 - np.exp(-a))) / a
    else:
        raise ValueError(spec.response)
    return 255.0 * e


def inverse_response_table(spec: PhotometricSpec) -> np.ndarray:
    """(256,) float64 strictly increasing G⁻¹(0..255), the content of pcalib.txt."""
    return inverse_response(np.arange(256, dtype=np.float64), spec)


def vignette_map(width: int, height: int, strength: float) -> np.ndarray:
    """(H, W) float32 V(x) = 1 − strength·(r²·0.6 + r⁴·0.4), r = radius / corner radius.

    V = 1 at the principal point, 1 − strength at the corners (monotone radial fall-off).
    """
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    cx, cy = (width - 1) / 2, (height - 1) / 2
    r2 = ((xs - cx) ** 2 + (ys - cy) ** 2) / (cx**2 + cy**2)
    return (1.0 - strength * (0.6 * r2 + 0.4 * r2 * r2)).astype(np.float32)


def exposure_schedule(times: np.ndarray, spec: PhotometricSpec, rng: np.random.Generator
                      ) -> np.ndarray:
    """(N,) exposure times (ms): exposure_ms · 2^(stops·s(t)), s a smooth signal in [−1, 1]."""
    t = np.asarray(times, np.float64)
    if spec.exposure_stops == 0.0:
        return np.full(t.shape, spec.exposure_ms)
    f = 1.0 / spec.exposure_period_s
    ph = rng.uniform(0, 2 * np.pi, 2)
    s = 0.7 * np.sin(2 * np.pi * f * t + ph[0]) + 0.3 * np.sin(2 * np.pi * 2.7 * f * t + ph[1])
    return spec.exposure_ms * 2.0 ** (spec.exposure_stops * s)


def apply_camera(irradiance: np.ndarray, exposure_ms: float, vignette: np.ndarray | None,
                 spec: PhotometricSpec, rng: np.random.Generator | None = None) -> np.ndarray:
    """(H, W) uint8 image = quantise(G(t/t_ref · V · B + noise)).

    Noise (if configured) is added to the energy: N(0, noise_std² + shot_noise·energy).
    """
    energy = irradiance.astype(np.float64) * (exposure_ms / spec.exposure_ms)
    if vignette is not None:
        energy = energy * vignette
    if (spec.noise_std > 0 or spec.shot_noise > 0) and rng is not None:
        var = spec.noise_std**2 + spec.shot_noise * np.maximum(energy, 0.0)
        energy = energy + rng.standard_normal(energy.shape) * np.sqrt(var)
    grey = response(energy, spec)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)
