"""Training of the learned feature pyramid (``python -m flownorm_vo.features.train CONFIG``).

Data: the flow network's rendered pairs (:mod:`flownorm_vo.training_data`: random textured
rooms, hand-held and random view-change pairs, photometric augmentation, ground-truth flow
with occlusions removed), seeds from :func:`~flownorm_vo.training_data.pair_seed` (split 0
training, 1 validation, 2 test: disjoint).

Loss (GN-Net, von Stumberg et al. 2020), at every pyramid level l (host points on the
integer grid of level l, ground truth = the block-averaged flow / 2^l):

* Gauss-Newton loss: start at the true target position plus a random offset of up to
  ``offsets[l]`` level pixels, take one 2-D Gauss-Newton step on the feature residual
  r = F_t(x) − F_h(u) with the target's feature gradients J (central differences, sampled
  bilinearly like the aligner does), x_gn = x − H⁻¹Jᵀr, H = JᵀJ + εI, and score the true
  position v by the Gaussian negative log-likelihood under N(x_gn, H⁻¹):
  ½ (v − x_gn)ᵀ H (v − x_gn) − ½ log det H.
  It rewards features whose one GN step lands on the truth from ``offsets[l]`` away (a wide
  basin, growing with the level) and whose Hessian is confident where that is earned.
* Pixel-wise contrastive loss (weight ``contrastive``): ‖F_t(v) − F_h(u)‖² for the true
  correspondence plus max(0, M − ‖F_t(w) − F_h(u)‖)² for random target pixels w at least
  ``negative_min_px`` level pixels from v (discriminative features; fixes their scale).

Sampling is differentiable (``grid_sample``, ``align_corners=True``: pixel x ↔ 2x/(W−1)−1,
DSO's integer-sample convention). Checkpoints (``last.pt``, ``best.pt`` by the validation
convergence share) go to ``out_dir``; a rerun with the same out_dir resumes.

:func:`gn_convergence` is the 2-D Gauss-Newton convergence test of the validation, of
``scripts/eval_features.py`` and of the tests.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from flownorm_vo.checkpoints import lr_at, save_checkpoint
from flownorm_vo.config import dump_config, load_config, option, to_dict
from flownorm_vo.features.network import N_LEVELS, FeatureNet, FeatureNetConfig
from flownorm_vo.flow.train import downsample_flow
from flownorm_vo.training_data import SPLIT_VAL, DataConfig, fixed_set, training_loader

log = logging.getLogger(__name__)

__all__ = [
    "PATTERN",
    "FeatureTrainConfig",
    "central_gradients",
    "eval_points",
    "evaluate_pairs",
    "export_main",
    "export_weights",
    "gn_convergence",
    "gn_loss",
    "intensity_levels",
    "level_targets",
    "main",
    "model_levels",
    "sample_maps",
    "sample_points",
    "ship_card",
    "train",
]

#: DSO's 8-pixel residual pattern (frontend/pattern.py), used by the convergence test
PATTERN = ((0, -2), (-1, -1), (1, -1), (-2, 0), (0, 0), (2, 0), (-1, 1), (0, 2))


@dataclass
class FeatureTrainConfig:
    """Everything ``python -m flownorm_vo.features.train`` reads (configs/train_features.yaml)."""

    out_dir: str = option("/work/flow_runs/train_features", "checkpoints, log, config")
    seed: int = option(0, "seed of the pair generator and of torch")
    iterations: int = option(4500, "total training iterations", low=1)
    time_limit_minutes: float = option(0.0, "stop after this wall time (0: no limit)", low=0)
    iters_per_epoch: int = option(250, "iterations between validations", low=1)
    batch_size: int = option(2, "pairs per iteration", low=1)
    lr: float = option(1e-3, "Adam learning rate", low=0)
    lr_milestones: tuple[int, ...] = option((3000, 4000), "iterations where lr halves")
    warmup: int = option(100, "linear lr warm-up iterations", low=0)
    weight_decay: float = option(0.0, "Adam weight decay", low=0)
    points: int = option(512, "host points per pair and level", low=1)
    offsets: tuple[float, ...] = option((2.0, 2.5, 3.0, 4.0),
                                        "max GN start offset of levels 0..3 (level px)", low=0)
    level_weights: tuple[float, ...] = option((1.0, 1.0, 1.0, 1.0), "loss weight per level",
                                              low=0)
    hessian_eps: float = option(1e-3, "ε of H = JᵀJ + εI (feature units²)", low=0)
    contrastive: float = option(1.0, "weight of the pixel-wise contrastive term", low=0)
    margin: float = option(1.0, "contrastive margin M (feature units)", low=0)
    negative_min_px: float = option(3.0, "negatives at least this far from v (level px)",
                                    low=0)
    val_pairs: int = option(8, "validation pairs (split 1 seeds)", low=1)
    val_points: int = option(400, "host points per validation pair", low=1)
    threads: int = option(1, "torch threads of the training process", low=1)
    workers: int = option(1, "DataLoader worker processes rendering pairs", low=0)
    checkpoint_minutes: float = option(3.0, "wall-clock minutes between last.pt saves", low=0)
    resume: bool = option(True, "resume from out_dir/last.pt when present")
    progress: bool = option(True, "tqdm progress bar")
    network: dict = option({}, "FeatureNetConfig overrides (channels, encoder widths)")
    data: DataConfig = option(default_factory=DataConfig)


# ----------------------------------------------------------------------------- geometry


def central_gradients(f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """d/dx, d/dy of (B, C, H, W) maps by central differences, zero on the border
    (the twin of ``kernels.image_reference.level_image`` per channel)."""
    gx = torch.zeros_like(f)
    gy = torch.zeros_like(f)
    gx[..., 1:-1, 1:-1] = 0.5 * (f[..., 1:-1, 2:] - f[..., 1:-1, :-2])
    gy[..., 1:-1, 1:-1] = 0.5 * (f[..., 2:, 1:-1] - f[..., :-2, 1:-1])
    return gx, gy


def sample_maps(maps: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of (B, C, H, W) maps at pixel positions (B, N, 2) → (B, N, C).

    Pixel x maps to 2x/(W−1)−1 with ``align_corners=True``: integer x is the sample x.
    """
    h, w = maps.shape[-2:]
    g = torch.stack((2.0 * xy[..., 0] / (w - 1) - 1.0, 2.0 * xy[..., 1] / (h - 1) - 1.0), -1)
    out = F.grid_sample(maps, g[:, None], mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out[:, :, 0].transpose(1, 2)


def level_targets(flow: torch.Tensor, valid: torch.Tensor, level: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth of level ``level``: flow (B, 2, H_l, W_l) in level pixels and a strict
    mask (B, H_l, W_l) of blocks whose 2^l×2^l level-0 pixels are all valid.

    The block average of the flow is the flow of the block centre (exact for locally affine
    flow), which is the level-l pixel in DSO's convention.
    """
    f = 2**level
    flow_l, _ = downsample_flow(flow, valid, f)
    strict = valid if f == 1 else F.avg_pool2d(valid[:, None], f)[:, 0]
    return flow_l / f, (strict > 0.999).to(flow.dtype)


def sample_points(mask: torch.Tensor, flow_l: torch.Tensor, n: int, border: float,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` host pixels per image (with replacement) among valid ones whose target lies at
    least ``border`` pixels inside the image.

    Returns host (B, n, 2), target (B, n, 2) in level pixels and weights (B, n) (0 for an
    image with no usable pixel).
    """
    b, h, w = mask.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=flow_l.dtype),
                            torch.arange(w, dtype=flow_l.dtype), indexing="ij")
    tx, ty = xs + flow_l[:, 0], ys + flow_l[:, 1]
    ok = (mask > 0) & (tx >= border) & (tx <= w - 1 - border) & (ty >= border) \
        & (ty <= h - 1 - border) & (xs >= border) & (xs <= w - 1 - border) \
        & (ys >= border) & (ys <= h - 1 - border)
    weights = ok.reshape(b, -1).to(flow_l.dtype)
    has = weights.sum(1) > 0
    probs = torch.where(has[:, None], weights, torch.ones_like(weights))
    idx = torch.multinomial(probs, n, replacement=True, generator=generator)
    host = torch.stack(((idx % w).to(flow_l.dtype), (idx // w).to(flow_l.dtype)), -1)
    tgt = torch.stack((tx.reshape(b, -1).gather(1, idx), ty.reshape(b, -1).gather(1, idx)), -1)
    return host, tgt, has[:, None].to(flow_l.dtype).expand(b, n)


# ----------------------------------------------------------------------------- loss


def gn_loss(feat_h: torch.Tensor, feat_t: torch.Tensor, host: torch.Tensor, tgt: torch.Tensor,
            weights: torch.Tensor, max_offset: float, cfg: FeatureTrainConfig,
            generator: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
    """GN-Net loss of one level: Gauss-Newton NLL + pixel-wise contrastive (module doc).

    feat_h, feat_t: (B, C, H, W) host and target maps; host/tgt (B, N, 2) level pixels
    (host on the integer grid), weights (B, N). Returns (loss, diagnostics).
    """
    b, n, _ = host.shape
    c = feat_h.shape[1]
    h, w = feat_t.shape[-2:]
    gx, gy = central_gradients(feat_t)
    target3 = torch.cat((feat_t, gx, gy), 1)
    ref = sample_maps(feat_h, host)                                         # (B, N, C)
    angle = 2.0 * math.pi * torch.rand(b, n, generator=generator)
    radius = max_offset * torch.rand(b, n, generator=generator)
    start = tgt + radius[..., None] * torch.stack((torch.cos(angle), torch.sin(angle)), -1)
    start = torch.stack((start[..., 0].clamp(1.0, w - 2.0), start[..., 1].clamp(1.0, h - 2.0)),
                        -1)
    s = sample_maps(target3, start)
    r, jx, jy = s[..., :c] - ref, s[..., c:2 * c], s[..., 2 * c:]
    eps = cfg.hessian_eps
    h00 = (jx * jx).sum(-1) + eps
    h01 = (jx * jy).sum(-1)
    h11 = (jy * jy).sum(-1) + eps
    b0, b1 = (jx * r).sum(-1), (jy * r).sum(-1)
    det = h00 * h11 - h01 * h01
    step = torch.stack(((h11 * b0 - h01 * b1) / det, (h00 * b1 - h01 * b0) / det), -1)
    e = start - step - tgt                                                   # x_gn − v
    maha = h00 * e[..., 0] ** 2 + 2.0 * h01 * e[..., 0] * e[..., 1] + h11 * e[..., 1] ** 2
    nll = 0.5 * maha - 0.5 * torch.log(det)
    wsum = weights.sum().clamp_min(1.0)
    loss_gn = (nll * weights).sum() / wsum
    # contrastive: positives at v, negatives at random pixels away from v
    pos = sample_maps(feat_t, tgt)
    d_pos = ((pos - ref) ** 2).sum(-1)
    neg_xy = torch.stack((torch.rand(b, n, generator=generator) * (w - 1),
                          torch.rand(b, n, generator=generator) * (h - 1)), -1)
    far = (torch.linalg.vector_norm(neg_xy - tgt, dim=-1) >= cfg.negative_min_px).to(r.dtype)
    neg = sample_maps(feat_t, neg_xy)
    d_neg = torch.sqrt(((neg - ref) ** 2).sum(-1) + 1e-8)
    hinge = F.relu(cfg.margin - d_neg) ** 2
    loss_c = (d_pos * weights).sum() / wsum + (hinge * far * weights).sum() / (
        (far * weights).sum().clamp_min(1.0))
    with torch.no_grad():
        err = torch.linalg.vector_norm(e, dim=-1)
        err0 = torch.linalg.vector_norm(start - tgt, dim=-1)
        diag = {"gn": float(loss_gn), "contrastive": float(loss_c),
                "gn_err": float((err * weights).sum() / wsum),
                "start_err": float((err0 * weights).sum() / wsum)}
    return loss_gn + cfg.contrastive * loss_c, diag


def batch_loss(model: FeatureNet, images: torch.Tensor, flow: torch.Tensor, valid: torch.Tensor,
               cfg: FeatureTrainConfig, generator: torch.Generator
               ) -> tuple[torch.Tensor, list[dict[str, float]]]:
    """Sum over levels of the weighted GN-Net loss of a batch.

    images (B, 2, H, W) 0..255 (host, target), flow (B, 2, H, W) host→target in px,
    valid (B, H, W). Returns (loss, per-level diagnostics finest first).
    """
    b = images.shape[0]
    feats = model(torch.cat((images[:, 0:1], images[:, 1:2]), 0))
    total = images.new_zeros(())
    diags = []
    for lvl in range(N_LEVELS):
        fh, ft = feats[lvl][:b], feats[lvl][b:]
        flow_l, mask = level_targets(flow, valid, lvl)
        host, tgt, wts = sample_points(mask, flow_l, cfg.points, 1.0, generator)
        loss, diag = gn_loss(fh, ft, host, tgt, wts, cfg.offsets[lvl], cfg, generator)
        total = total + cfg.level_weights[lvl] * loss
        diags.append(diag)
    return total, diags


# ----------------------------------------------------------------------------- evaluation


def _gn_iterate(ref: torch.Tensor, target3: torch.Tensor, pos: torch.Tensor,
                pattern: torch.Tensor, iterations: int, damping: float = 1e-6
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Plain 2-D Gauss-Newton on one level: residuals of the pattern points under a shared
    translation. ref (N, P, C) host samples, target3 (1, 3C, H, W) [F, Fx, Fy], pos (N, 2).

    Returns (final position (N, 2), alive (N,) bool: stayed inside the image and had a
    usable Hessian).
    """
    c = ref.shape[-1]
    h, w = target3.shape[-2:]
    alive = torch.ones(pos.shape[0], dtype=torch.bool)
    n, p = ref.shape[:2]
    for _ in range(iterations):
        pts = (pos[:, None, :] + pattern[None]).reshape(1, n * p, 2)
        s = sample_maps(target3, pts)[0].reshape(n, p, 3 * c)
        r, jx, jy = s[..., :c] - ref, s[..., c:2 * c], s[..., 2 * c:]
        h00, h01, h11 = (jx * jx).sum((1, 2)), (jx * jy).sum((1, 2)), (jy * jy).sum((1, 2))
        b0, b1 = (jx * r).sum((1, 2)), (jy * r).sum((1, 2))
        lam = damping * (h00 + h11)
        h00, h11 = h00 + lam, h11 + lam
        det = h00 * h11 - h01 * h01
        ok = det > 1e-20 * (h00 + h11).clamp_min(1e-30) ** 2
        det = torch.where(ok, det, torch.ones_like(det))
        step = torch.stack(((h11 * b0 - h01 * b1) / det, (h00 * b1 - h01 * b0) / det), -1)
        pos = pos - torch.where(ok[:, None], step, torch.zeros_like(step))
        inside = (pos[:, 0] >= 2) & (pos[:, 0] <= w - 3) & (pos[:, 1] >= 2) & (pos[:, 1] <= h - 3)
        alive &= ok & inside
        pos = torch.stack((pos[:, 0].clamp(2.0, w - 3.0), pos[:, 1].clamp(2.0, h - 3.0)), -1)
    return pos, alive


def _to_level(x0: torch.Tensor, level: int) -> torch.Tensor:
    return (x0 + 0.5) / 2**level - 0.5


def _from_level(xl: torch.Tensor, level: int) -> torch.Tensor:
    return (xl + 0.5) * 2**level - 0.5


def gn_convergence(host_levels: Sequence[np.ndarray], target_levels: Sequence[np.ndarray],
                   host0: np.ndarray, target0: np.ndarray, offsets: Sequence[float],
                   rng: np.random.Generator, iterations: int = 10,
                   c2f_iterations: int = 5, pattern: Sequence[tuple[int, int]] = PATTERN
                   ) -> dict[str, list[float]]:
    """2-D Gauss-Newton convergence test of one map pyramid (features or intensity).

    host_levels/target_levels: per level (H_l, W_l, C) float32 (DSO level geometry);
    host0 (N, 2) integer host pixels of level 0 with ground-truth targets target0 (N, 2).
    For each offset d (level-0 px, random direction per point) GN starts at target + d and
    iterates on ``pattern`` (default DSO's 8 pixels; ``((0, 0),)`` is the feature aligner's
    one residual vector per point) with a shared translation:

    * ``single``: ``iterations`` steps on level l = min(floor(log2 d), L−1) only; converged
      when within 1 level-l pixel of the truth (what coarse-to-fine needs to hand over);
    * ``c2f``: ``c2f_iterations`` steps on every level from the coarsest to level 0;
      converged when within 1 level-0 pixel.

    A point that leaves the image (pattern border) on its last level, or whose Hessian is
    singular there, counts as not converged; on the coarser levels of ``c2f`` it is clamped
    inside and handed down.

    Returns {"level": [...], "single": [...], "c2f": [...]} shares per offset.
    """
    n_levels = len(host_levels)
    pat = torch.tensor(pattern, dtype=torch.float32).reshape(-1, 2)
    h0 = torch.as_tensor(host0, dtype=torch.float32)
    v0 = torch.as_tensor(target0, dtype=torch.float32)
    refs, maps = [], []
    for lvl in range(n_levels):
        fh = torch.from_numpy(np.ascontiguousarray(host_levels[lvl])).permute(2, 0, 1)[None]
        ft = torch.from_numpy(np.ascontiguousarray(target_levels[lvl])).permute(2, 0, 1)[None]
        gx, gy = central_gradients(ft)
        maps.append(torch.cat((ft, gx, gy), 1))
        hp = (_to_level(h0, lvl)[:, None, :] + pat[None]).reshape(1, -1, 2)
        refs.append(sample_maps(fh, hp)[0].reshape(h0.shape[0], pat.shape[0], -1))
    out: dict[str, list[float]] = {"level": [], "single": [], "c2f": []}
    n = h0.shape[0]
    for d in offsets:
        ang = torch.from_numpy(rng.uniform(0.0, 2.0 * np.pi, n).astype(np.float32))
        start0 = v0 + float(d) * torch.stack((torch.cos(ang), torch.sin(ang)), -1)
        lvl = min(int(np.floor(np.log2(max(d, 1.0)))), n_levels - 1)
        pos, alive = _gn_iterate(refs[lvl], maps[lvl], _to_level(start0, lvl), pat,
                                 iterations)
        err = torch.linalg.vector_norm(pos - _to_level(v0, lvl), dim=-1)
        out["level"].append(float(lvl))
        out["single"].append(float(((err < 1.0) & alive).float().mean()))
        pos0 = start0
        for lv in range(n_levels - 1, -1, -1):  # a coarse level may err; the finer ones fix
            pos_l, alive = _gn_iterate(refs[lv], maps[lv], _to_level(pos0, lv), pat,
                                       c2f_iterations)
            pos0 = _from_level(pos_l, lv)
        err0 = torch.linalg.vector_norm(pos0 - v0, dim=-1)
        out["c2f"].append(float(((err0 < 1.0) & alive).float().mean()))
    return out


def eval_points(valid: np.ndarray, flow: np.ndarray, n: int, rng: np.random.Generator,
                border: int = 8 * 3, image: np.ndarray | None = None,
                grad_quantile: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random level-0 host pixels with valid flow whose host and target lie ``border``
    px inside the image (so every level's pattern stays inside). flow (2, H, W).

    ``grad_quantile`` > 0 keeps only pixels whose |∇I| of the host ``image`` is above that
    quantile of the candidates (DSO-like gradient-rich points)."""
    h, w = valid.shape
    ys, xs = np.mgrid[0:h, 0:w]
    tx, ty = xs + flow[0], ys + flow[1]
    ok = (valid > 0) & (xs >= border) & (xs < w - border) & (ys >= border) & (ys < h - border) \
        & (tx >= border) & (tx < w - border) & (ty >= border) & (ty < h - border)
    if grad_quantile > 0 and image is not None and ok.any():
        from flownorm_vo.kernels.image_reference import level_image

        g2 = level_image(np.asarray(image, dtype=np.float32))[1]
        ok &= g2 >= np.quantile(g2[ok], grad_quantile)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    pick = rng.choice(idx, size=min(n, idx.size), replace=False)
    host = np.stack((xs.ravel()[pick], ys.ravel()[pick]), -1).astype(np.float32)
    tgt = np.stack((tx.ravel()[pick], ty.ravel()[pick]), -1).astype(np.float32)
    return host, tgt


def intensity_levels(image: np.ndarray, n_levels: int) -> list[np.ndarray]:
    """The image pyramid's intensities (DSO 2×2 means, the kernel ``Pyramid`` uses) as
    1-channel (H_l, W_l, 1) maps; any level count (``Pyramid`` stops 320×240 at 3)."""
    from flownorm_vo.kernels.image import downsample_mean2x2

    levels = [np.ascontiguousarray(image, dtype=np.float32)]
    for _ in range(1, n_levels):
        levels.append(downsample_mean2x2(levels[-1]))
    return [np.ascontiguousarray(im[..., None]) for im in levels]


def model_levels(model: FeatureNet, image: np.ndarray) -> list[np.ndarray]:
    """Feature levels (H_l, W_l, C) float32 of one image, no gradients."""
    with torch.inference_mode():
        outs = model(torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))[None, None])
    return [np.ascontiguousarray(o[0].permute(1, 2, 0).numpy()) for o in outs]


def evaluate_pairs(extractors: Mapping[str, Callable[[np.ndarray], list[np.ndarray]]],
                   samples: Sequence[dict[str, np.ndarray]], points: int,
                   offsets: Sequence[float], seed: int,
                   patterns: Mapping[str, Sequence[tuple[int, int]]] | None = None,
                   grad_quantile: float = 0.0) -> dict[str, dict[str, list[float]]]:
    """Convergence shares of every map pyramid in ``extractors`` (name → image → levels)
    over ``samples``, pooled over all points; ``patterns`` (name → residual pattern,
    default DSO's 8 pixels). The same host points and start directions are used for every
    entry; entries sharing one extractor function share its maps; ``grad_quantile``: see
    :func:`eval_points`. Returns
    name → {"level", "points", "single", "c2f"}."""
    rng = np.random.default_rng(seed)
    acc = {name: {"single": np.zeros(len(offsets)), "c2f": np.zeros(len(offsets))}
           for name in extractors}
    counts = 0
    level: list[float] = []
    for s in samples:
        host0, tgt0 = eval_points(s["valid"], s["flow"], points, rng, image=s["images"][0],
                                  grad_quantile=grad_quantile)
        seed_pair = int(rng.integers(2**31))
        if host0.shape[0] == 0:
            continue
        cache: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] = {}
        for name, extract in extractors.items():
            if id(extract) not in cache:
                cache[id(extract)] = (extract(s["images"][0]), extract(s["images"][1]))
            mh, mt = cache[id(extract)]
            pattern = (patterns or {}).get(name, PATTERN)
            r = gn_convergence(mh, mt, host0, tgt0, offsets, np.random.default_rng(seed_pair),
                               pattern=pattern)
            acc[name]["single"] += np.asarray(r["single"]) * host0.shape[0]
            acc[name]["c2f"] += np.asarray(r["c2f"]) * host0.shape[0]
            level = r["level"]
        counts += host0.shape[0]
    return {name: {"level": level, "points": [float(counts)] * len(offsets),
                   **{k: list(v / max(counts, 1)) for k, v in a.items()}}
            for name, a in acc.items()}


# ----------------------------------------------------------------------------- loop


VAL_OFFSETS = (1.0, 2.0, 4.0, 8.0, 16.0)


def train(cfg: FeatureTrainConfig) -> dict[str, Any]:
    """Run (or resume) training; returns the final state (iteration, best validation…)."""
    from tqdm import tqdm

    if len(cfg.offsets) != N_LEVELS or len(cfg.level_weights) != N_LEVELS:
        raise ValueError(f"offsets and level_weights need {N_LEVELS} entries")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    net_cfg = FeatureNetConfig.from_dict(cfg.network) if cfg.network else FeatureNetConfig()
    model = FeatureNet(net_cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state: dict[str, Any] = {"iteration": 0, "epoch": 0, "best_val": -1.0, "history": [],
                             "train_seconds": 0.0}
    last = out / "last.pt"
    if cfg.resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model = FeatureNet(FeatureNetConfig.from_dict(ck["network"]))
        model.load_state_dict(ck["model"])
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        opt.load_state_dict(ck["optimizer"])
        state = {k: ck[k] for k in state}
        log.info("resumed from %s at iteration %d", last, state["iteration"])
    model.to(memory_format=torch.channels_last)  # ~30 % faster oneDNN convolutions on CPU
    model.train()
    val = fixed_set(cfg.seed, SPLIT_VAL, cfg.val_pairs, cfg.data)
    it0 = state["iteration"]
    loader = training_loader(cfg.seed, cfg.data, it0 * cfg.batch_size, cfg.batch_size,
                             cfg.workers, keys=("images", "flow", "valid"))
    bar = tqdm(total=cfg.iterations, initial=it0, disable=not cfg.progress,
               dynamic_ncols=True, mininterval=10.0, file=sys.stderr)
    t_start = time.monotonic()
    sec0 = state["train_seconds"]
    last_save = t_start
    running: list[list[dict[str, float]]] = []
    for batch in loader:
        it = state["iteration"]
        elapsed = sec0 + time.monotonic() - t_start
        if it >= cfg.iterations or (cfg.time_limit_minutes and
                                    elapsed > 60.0 * cfg.time_limit_minutes):
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg.lr, cfg.lr_milestones, cfg.warmup, it)
        images = torch.as_tensor(batch["images"], dtype=torch.float32)
        loss, diags = batch_loss(model, images, torch.as_tensor(batch["flow"]),
                                 torch.as_tensor(batch["valid"]), cfg, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise RuntimeError(f"training diverged at iteration {it} (loss {loss_value})")
        state["iteration"] = it + 1
        state["train_seconds"] = sec0 + time.monotonic() - t_start
        running.append(diags)
        bar.update(1)
        bar.set_postfix(loss=f"{loss_value:.3f}")
        if state["iteration"] % cfg.iters_per_epoch == 0:
            state["epoch"] += 1
            entry = _epoch_entry(model, val, cfg, state, running)
            running = []
            state["history"].append(entry)
            bar.write(json.dumps(entry))
            with open(out / "history.jsonl", "a") as fh:
                fh.write(json.dumps(entry) + "\n")
            if entry["val_features_c2f_mean"] > state["best_val"]:
                state["best_val"] = entry["val_features_c2f_mean"]
                save_checkpoint(out / "best.pt", model, None, state)
            save_checkpoint(last, model, opt, state)
            last_save = time.monotonic()
        elif time.monotonic() - last_save > 60.0 * cfg.checkpoint_minutes:
            save_checkpoint(last, model, opt, state)
            last_save = time.monotonic()
    save_checkpoint(last, model, opt, state)
    bar.close()
    return state


def _epoch_entry(model: FeatureNet, val: list[dict[str, np.ndarray]], cfg: FeatureTrainConfig,
                 state: dict[str, Any], running: list[list[dict[str, float]]]
                 ) -> dict[str, Any]:
    model.eval()
    res = evaluate_pairs({"features": lambda im: model_levels(model, im)}, val,
                         cfg.val_points, VAL_OFFSETS, seed=cfg.seed)
    model.train()
    feat = res["features"]
    entry: dict[str, Any] = {
        "epoch": state["epoch"], "iteration": state["iteration"],
        "train_seconds": round(state["train_seconds"], 1),
        "train_gn": [float(np.mean([d[lv]["gn"] for d in running])) for lv in range(N_LEVELS)],
        "train_contrastive": [float(np.mean([d[lv]["contrastive"] for d in running]))
                              for lv in range(N_LEVELS)],
        "train_gn_err": [float(np.mean([d[lv]["gn_err"] for d in running]))
                         for lv in range(N_LEVELS)],
        "val_features_single": [round(x, 4) for x in feat["single"]],
        "val_features_c2f": [round(x, 4) for x in feat["c2f"]],
        "val_features_c2f_mean": float(np.mean(feat["c2f"])),
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    return entry


def export_weights(checkpoint: str | Path, out_path: str | Path, cfg: FeatureTrainConfig,
                   card: dict[str, Any] | None = None, scale_pairs: int = 8) -> dict[str, Any]:
    """Ship a checkpoint: fold a per-level scale into the heads so every level's features
    have unit RMS per channel on ``scale_pairs`` validation pairs (order one, as
    ``FeatureExtractor`` asks; GN steps are unchanged by it), store fp16 weights with the
    layout and write ``card.json`` beside ``out_path``. Returns the card."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = FeatureNet(FeatureNetConfig.from_dict(ck["network"]))
    model.load_state_dict(ck["model"])
    model.eval()
    val = fixed_set(cfg.seed, SPLIT_VAL, scale_pairs, cfg.data)
    sq = np.zeros(N_LEVELS)
    for s in val:
        for im in s["images"]:
            for lvl, f in enumerate(model_levels(model, im)):
                sq[lvl] += float(np.mean(f.astype(np.float64) ** 2))
    scales = [float(1.0 / np.sqrt(v / (2 * len(val)))) for v in sq]
    model.fold_scale(scales)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    card_all = {"iteration": int(ck["iteration"]), "train_seconds": ck.get("train_seconds"),
                "folded_scales": scales, **(card or {})}
    torch.save({"model": {k: v.half() for k, v in model.state_dict().items()},
                "network": model.config.to_dict(), "card": card_all}, out)
    out.with_name("card.json").write_text(json.dumps(card_all, indent=2) + "\n")
    return card_all


def main(config_path: str | None, overrides: Sequence[str] = ()) -> int:
    """Entry point of ``python -m flownorm_vo.features.train CONFIG [key=value ...]``."""
    cfg = load_config(config_path, overrides, cls=FeatureTrainConfig)
    state = train(cfg)
    print(json.dumps({"iteration": state["iteration"], "best_val": state["best_val"],
                      "out_dir": cfg.out_dir, "config": to_dict(cfg)["out_dir"]}))
    return 0


def _last_iteration(out_dir: Path) -> int | None:
    last = out_dir / "last.pt"
    if not last.is_file():
        return None
    return int(torch.load(last, map_location="cpu", weights_only=False)["iteration"])


def ship_card(cfg: FeatureTrainConfig, checkpoint: Path, evals: Sequence[str | Path] = ()
              ) -> dict[str, Any]:
    """The weights card: recipe (resolved config), seeds, training curve, the checkpoint's
    validation numbers and the ``scripts/eval_features.py --json`` results in ``evals``."""
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    hist = [json.loads(line) for line in open(Path(cfg.out_dir) / "history.jsonl")]
    entry = next((e for e in hist if e["iteration"] == ck["iteration"]), {})
    net = FeatureNetConfig.from_dict(ck["network"])
    return {
        "model": "FeatureNet (flownorm_vo/features/network.py), docs/featuremetric.md "
                 "'Learned features'",
        "date": time.strftime("%Y-%m-%d"),
        "trained_on": "CPU, 1 torch thread + 1 rendering worker, shared 2-core machine",
        "channels": net.channels, "network": net.to_dict(),
        "params": sum(p.numel() for p in FeatureNet(net).parameters()),
        "recipe": {"loss": "GN-Net: one-step Gauss-Newton NLL + pixel-wise contrastive, "
                           "all 4 levels",
                   "renderer": "flownorm_vo.training_data.make_sample (synth.make_pair, "
                               "320x240, augmented)",
                   "train_seeds": "pair_seed(seed, split=0, i), consecutive i",
                   "config": to_dict(cfg)},
        "iterations_run": _last_iteration(Path(cfg.out_dir)),
        "stop_rule": f"{cfg.iterations} iterations or {cfg.time_limit_minutes} min wall time",
        "selection": "best.pt: highest validation mean c2f convergence share",
        "validation": {"pairs": cfg.val_pairs, "points_per_pair": cfg.val_points,
                       "seeds": "pair_seed(seed, split=1, i), i < val_pairs",
                       "offsets_px": list(VAL_OFFSETS),
                       "single": entry.get("val_features_single"),
                       "c2f": entry.get("val_features_c2f")},
        "history": [{k: e[k] for k in ("iteration", "train_seconds", "train_gn",
                                       "train_gn_err", "val_features_c2f_mean")}
                    for e in hist],
        "test": {Path(p).stem: json.loads(Path(p).read_text()) for p in evals},
    }


def export_main(argv: Sequence[str]) -> int:
    """``python -m flownorm_vo.features.train export CONFIG [--checkpoint P] [--out P]
    [--eval RESULT.json ...]``: ship a checkpoint (default out_dir/best.pt) as weights."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m flownorm_vo.features.train export")
    ap.add_argument("config")
    ap.add_argument("--checkpoint", default="", help="default: out_dir/best.pt")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "weights"
                                         / "features.pt"))
    ap.add_argument("--eval", nargs="*", default=[], help="eval_features.py --json files")
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = ap.parse_args(list(argv))
    cfg = load_config(args.config, args.overrides, cls=FeatureTrainConfig)
    checkpoint = Path(args.checkpoint or Path(cfg.out_dir) / "best.pt")
    card = export_weights(checkpoint, args.out, cfg, ship_card(cfg, checkpoint, args.eval))
    print(json.dumps({k: card[k] for k in ("iteration", "folded_scales", "params")}))
    return 0


if __name__ == "__main__":  # python -m flownorm_vo.features.train [export] CONFIG [key=value]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if len(sys.argv) > 1 and sys.argv[1] == "export":
        raise SystemExit(export_main(sys.argv[2:]))
    raise SystemExit(main(sys.argv[1] if len(sys.argv) > 1 else None, sys.argv[2:]))
