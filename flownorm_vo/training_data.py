"""Rendered training pairs shared by both networks (the flow network, ``flow/train.py``, and
the learned features, ``features/train.py``).

Pairs from :func:`flownorm_vo.synth.make_pair`, generated on the fly in DataLoader worker
processes: a mixture of hand-held 30 fps frame pairs with 1..13-frame skips and random
large view changes, photometric augmentation (exposure, response curve, vignette, noise,
8-bit quantisation) and ground-truth flow with occlusions removed by the renderer's
depth-consistency check. Every pair's seed is derived from ``SeedSequence(seed,
spawn_key=(split, index))`` with split 0 = training, 1 = validation, 2 = test, so the
three sets never share a pair.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from flownorm_vo.config import option

SPLIT_TRAIN, SPLIT_VAL, SPLIT_TEST = 0, 1, 2


@dataclass
class DataConfig:
    """The rendered-pair recipe and the augmentation."""

    trajectory_fraction: float = option(
        0.6, "share of hand-held trajectory pairs (rest: random view changes)", low=0, high=1)
    skip: tuple[int, int] = option((1, 13), "frame skips of trajectory pairs (30 fps)", low=1)
    rotation_deg: tuple[float, float] = option(
        (0.0, 20.0), "rotation range of random view-change pairs", low=0)
    translation_m: tuple[float, float] = option(
        (0.0, 0.4), "translation range of random view-change pairs", low=0)
    min_overlap: float = option(0.3, "minimum share of valid flow pixels", low=0, high=1)
    augment: bool = option(True, "photometric augmentation")
    exposure_log_range: float = option(0.5, "per-image exposure gain exp(U(-r, r))", low=0)
    gamma_range: tuple[float, float] = option((0.6, 1.6), "response curve x^g, one per pair",
                                              low=0.1)
    vignette_max: float = option(0.5, "max radial vignette strength, one per pair", low=0,
                                 high=0.95)
    noise_max: float = option(4.0, "max Gaussian noise std (0..255 scale) per image", low=0)
    flip: bool = option(True, "random horizontal flips of the pair")


def pair_seed(seed: int, split: int, index: int) -> np.random.Generator:
    """Generator of pair ``index`` of ``split`` (0 train, 1 val, 2 test): disjoint streams."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(split, index)))


def augment_photometric(img_a: np.ndarray, img_b: np.ndarray, rng: np.random.Generator,
                        cfg: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """Camera effects on a rendered irradiance pair (H, W) float32 0..255.

    One response curve and vignette per pair (camera properties), exposure and noise per
    image; the result is clipped and quantised to 8 bit like a real camera's output.
    """
    h, w = img_a.shape
    gamma = float(np.exp(rng.uniform(np.log(cfg.gamma_range[0]), np.log(cfg.gamma_range[1]))))
    strength = float(rng.uniform(0.0, cfg.vignette_max))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xs - 0.5 * (w - 1)) ** 2 + (ys - 0.5 * (h - 1)) ** 2) / (0.25 * (w * w + h * h))
    vignette = (1.0 - strength * r2).astype(np.float32)
    out = []
    for img in (img_a, img_b):
        gain = float(np.exp(rng.uniform(-cfg.exposure_log_range, cfg.exposure_log_range)))
        x = np.clip(img * vignette * gain / 255.0, 0.0, 1.0) ** gamma * 255.0
        x = x + rng.normal(0.0, rng.uniform(0.0, cfg.noise_max), size=x.shape)
        out.append(np.clip(np.rint(x), 0, 255).astype(np.float32))
    return out[0], out[1]


def make_sample(rng: np.random.Generator, cfg: DataConfig, augment: bool | None = None
                ) -> dict[str, np.ndarray]:
    """One training sample: images (2, H, W) float32 0..255, flow (2, H, W) in input px
    (u, v), valid (H, W) float32. Convention: flow from image 0 to image 1."""
    from flownorm_vo.synth import make_pair  # heavy import (numba renderer)

    if rng.uniform() < cfg.trajectory_fraction:
        pair = make_pair(rng, mode="trajectory", skip=tuple(cfg.skip),
                         min_overlap=cfg.min_overlap)
    else:
        pair = make_pair(rng, mode="random", rotation_deg=tuple(cfg.rotation_deg),
                         translation_m=tuple(cfg.translation_m), min_overlap=cfg.min_overlap)
    img_a, img_b = pair.image_a.astype(np.float32), pair.image_b.astype(np.float32)
    flow = pair.flow_ab.astype(np.float32).copy()
    valid = pair.valid_ab.astype(np.float32)
    if augment if augment is not None else cfg.augment:
        img_a, img_b = augment_photometric(img_a, img_b, rng, cfg)
        if cfg.flip and rng.uniform() < 0.5:
            img_a, img_b = img_a[:, ::-1], img_b[:, ::-1]
            flow = flow[:, ::-1].copy()
            flow[..., 0] *= -1.0
            valid = valid[:, ::-1]
    return {
        "images": np.ascontiguousarray(np.stack((img_a, img_b))),
        "flow": np.ascontiguousarray(flow.transpose(2, 0, 1)),
        "valid": np.ascontiguousarray(valid),
        "skip": np.int64(pair.skip),
    }


class PairStream(torch.utils.data.IterableDataset):
    """Endless augmented training pairs (split 0) from pair index ``start`` (a resumed run
    continues the stream); DataLoader workers take interleaved indices. ``keys``: the
    sample fields to yield (None: all of :func:`make_sample`'s)."""

    def __init__(self, seed: int, cfg: DataConfig, start: int,
                 keys: Sequence[str] | None = None) -> None:
        super().__init__()
        self.seed, self.cfg, self.start = seed, cfg, start
        self.keys = None if keys is None else tuple(keys)

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        index = self.start + wid
        while True:
            s = make_sample(pair_seed(self.seed, SPLIT_TRAIN, index), self.cfg)
            yield s if self.keys is None else {k: s[k] for k in self.keys}
            index += nw


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def training_loader(seed: int, cfg: DataConfig, start: int, batch_size: int, workers: int,
                    keys: Sequence[str] | None = None) -> torch.utils.data.DataLoader:
    """Batches of the :class:`PairStream`, rendered in ``workers`` processes (one torch
    thread each; 0: in this process)."""
    return torch.utils.data.DataLoader(PairStream(seed, cfg, start, keys), batch_size=batch_size,
                                       num_workers=workers, worker_init_fn=_worker_init,
                                       persistent_workers=workers > 0)


def fixed_set(seed: int, split: int, n: int, cfg: DataConfig) -> list[dict[str, np.ndarray]]:
    """``n`` un-augmented pairs of ``split`` (validation / test); deterministic in seed."""
    return [make_sample(pair_seed(seed, split, i), cfg, augment=False) for i in range(n)]
