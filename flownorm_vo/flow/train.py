"""Training of the shrunken PWC-Net on rendered pairs (``flownorm-vo train-flow CONFIG``).

Data: pairs from :func:`flownorm_vo.synth.make_pair`, generated on the fly in DataLoader
worker processes: a mixture of hand-held 30 fps frame pairs with 1..13-frame skips and
random large view changes, photometric augmentation (exposure, response curve,
vignette, noise, 8-bit quantisation) and ground truth with occlusions removed by the
renderer's depth-consistency check. Every pair's seed is derived from
``SeedSequence(seed, spawn_key=(split, index))`` with split 0 = training, 1 =
validation, 2 = test, so the three sets never share a pair.

Loss (flownorm.md §5, reference.md §4.2): ``Σ_l α_l Σ_x |w^l(x) − w_GT^l(x)|₂`` over the
valid pixels of levels 5..2 (α = 0.08, 0.02, 0.01, 0.005), GT in input pixels / 20,
downsampled by masked averaging, summed over pixels and averaged over the batch;
γ = 0.0004 as Adam weight decay (Caffe's L2 on the gradient).

Checkpoints (``last.pt`` every few minutes and at each epoch end, ``best.pt`` on a new
best validation EPE) go to ``out_dir``; a rerun with the same out_dir resumes.
"""

from __future__ import annotations

import json
import logging
import math
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from flownorm_vo.checkpoints import lr_at, save_checkpoint
from flownorm_vo.config import dump_config, load_config, option, to_dict
from flownorm_vo.flow.network import FLOW_SCALE, FlowNet, NetworkConfig
from flownorm_vo.flow.network_source import normalise_batch

log = logging.getLogger(__name__)

__all__ = [
    "DataConfig",
    "TrainConfig",
    "augment_photometric",
    "downsample_flow",
    "main",
    "make_sample",
    "multiscale_loss",
    "pair_seed",
    "train",
]

SPLIT_TRAIN, SPLIT_VAL, SPLIT_TEST = 0, 1, 2
LEVELS = (5, 4, 3, 2)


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


@dataclass
class TrainConfig:
    """Everything ``flownorm-vo train-flow`` reads (configs/train_flow.yaml)."""

    out_dir: str = option("runs/train_flow", "checkpoints, log and resolved config")
    seed: int = option(0, "seed of the pair generator and of torch")
    iterations: int = option(100000, "total training iterations", low=1)
    iters_per_epoch: int = option(250, "iterations between validations", low=1)
    batch_size: int = option(4, "pairs per iteration", low=1)
    lr: float = option(4e-4, "Adam learning rate (paper 1e-4; see docs/flow_network.md)", low=0)
    lr_milestones: tuple[int, ...] = option((40000, 70000), "iterations where lr halves")
    warmup: int = option(200, "linear lr warm-up iterations", low=0)
    weight_decay: float = option(4e-4, "γ, Adam weight decay (paper 0.0004)", low=0)
    alphas: tuple[float, ...] = option((0.08, 0.02, 0.01, 0.005),
                                       "loss weights of levels 5, 4, 3, 2", low=0)
    val_pairs: int = option(48, "validation pairs (split 1 seeds)", low=1)
    threads: int = option(1, "torch threads of the training process", low=1)
    workers: int = option(1, "DataLoader worker processes rendering pairs", low=0)
    checkpoint_minutes: float = option(4.0, "wall-clock minutes between last.pt saves", low=0)
    resume: bool = option(True, "resume from out_dir/last.pt when present")
    progress: bool = option(True, "tqdm progress bar")
    init_weights: str = option("", "optional checkpoint to start from (fine-tuning)")
    network: dict = option({}, "NetworkConfig overrides (channel layout)")
    data: DataConfig = option(default_factory=DataConfig)


# ----------------------------------------------------------------------------- data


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


class _PairStream(torch.utils.data.IterableDataset):
    """Endless training pairs; pair indices start at ``start`` (resume continues the stream)."""

    def __init__(self, seed: int, cfg: DataConfig, start: int) -> None:
        super().__init__()
        self.seed, self.cfg, self.start = seed, cfg, start

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        index = self.start + wid
        while True:
            yield make_sample(pair_seed(self.seed, SPLIT_TRAIN, index), self.cfg)
            index += nw


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def fixed_set(seed: int, split: int, n: int, cfg: DataConfig) -> list[dict[str, np.ndarray]]:
    """``n`` un-augmented pairs of ``split`` (validation / test); deterministic in seed."""
    return [make_sample(pair_seed(seed, split, i), cfg, augment=False) for i in range(n)]


# ----------------------------------------------------------------------------- loss


def downsample_flow(flow: torch.Tensor, valid: torch.Tensor, factor: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked average of (B,2,H,W) flow over factor×factor blocks; no value scaling.

    valid: (B,H,W) {0,1}. A block is valid when at least half its pixels are.
    Returns (flow (B,2,H/f,W/f), valid (B,H/f,W/f) float).
    """
    if factor == 1:
        return flow, valid
    v = valid.unsqueeze(1)
    num = F.avg_pool2d(flow * v, factor)
    den = F.avg_pool2d(v, factor)
    out = num / den.clamp_min(1e-6)
    return out, (den[:, 0] >= 0.5).to(flow.dtype)


def multiscale_loss(preds: Sequence[torch.Tensor], flow_px: torch.Tensor, valid: torch.Tensor,
                    alphas: Sequence[float], input_hw: tuple[int, int]
                    ) -> tuple[torch.Tensor, list[float]]:
    """FlowNet/PWC multi-scale loss over levels 5..2 (preds in input px / 20).

    flow_px: (B,2,H,W) GT in input pixels at input resolution, valid: (B,H,W).
    Returns (loss, per-level mean EPE in input pixels, coarsest first).
    """
    h, _ = input_hw
    gt = flow_px / FLOW_SCALE
    b = flow_px.shape[0]
    total = flow_px.new_zeros(())
    epes = []
    for pred, alpha in zip(preds, alphas):
        factor = h // pred.shape[-2]
        gt_l, valid_l = downsample_flow(gt, valid, factor)
        err = torch.linalg.vector_norm(pred - gt_l, dim=1) * valid_l
        total = total + alpha * err.sum() / b
        epes.append(float(err.detach().sum() / valid_l.sum().clamp_min(1.0)) * FLOW_SCALE)
    return total, epes


# ----------------------------------------------------------------------------- loop


def _batch_tensors(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor,
                                                    torch.Tensor, torch.Tensor]:
    images = torch.as_tensor(batch["images"], dtype=torch.float32)
    x1 = normalise_batch(images[:, 0:1])
    x2 = normalise_batch(images[:, 1:2])
    return x1, x2, torch.as_tensor(batch["flow"]), torch.as_tensor(batch["valid"])


def evaluate(model: FlowNet, samples: list[dict[str, np.ndarray]], batch_size: int = 8
             ) -> dict[str, float]:
    """EPE and RMS EPE (σ) of the finest output on ``samples``, in output-grid pixels."""
    model.eval()
    err_sum = sq_sum = count = 0.0
    with torch.inference_mode():
        for i in range(0, len(samples), batch_size):
            chunk = samples[i:i + batch_size]
            batch = {k: np.stack([s[k] for s in chunk]) for k in ("images", "flow", "valid")}
            x1, x2, flow, valid = _batch_tensors(batch)
            pred = model(x1, x2)[-1] * FLOW_SCALE  # input px at the output grid
            factor = x1.shape[-2] // pred.shape[-2]
            gt, vl = downsample_flow(flow, valid, factor)
            err = torch.linalg.vector_norm(pred - gt, dim=1) / factor  # output-grid px
            err_sum += float((err * vl).sum())
            sq_sum += float((err * err * vl).sum())
            count += float(vl.sum())
    model.train()
    n = max(count, 1.0)
    return {"epe": err_sum / n, "sigma": math.sqrt(sq_sum / n)}




def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) training; returns the final state (iteration, best val EPE…)."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    model = FlowNet(NetworkConfig.from_dict(cfg.network) if cfg.network else NetworkConfig())
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    state: dict[str, Any] = {"iteration": 0, "epoch": 0, "best_val_epe": float("inf"),
                             "history": []}
    last = out / "last.pt"
    if cfg.resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model = FlowNet(NetworkConfig.from_dict(ck["network"]))
        model.load_state_dict(ck["model"])
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        opt.load_state_dict(ck["optimizer"])
        state = {k: ck[k] for k in state}
        log.info("resumed from %s at iteration %d", last, state["iteration"])
    elif cfg.init_weights:
        ck = torch.load(cfg.init_weights, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
    model.train()
    val_path = out / "val_set.npz"
    if val_path.is_file():
        z = np.load(val_path)
        val = [{"images": z["images"][i], "flow": z["flow"][i], "valid": z["valid"][i]}
               for i in range(z["images"].shape[0])]
    else:
        val = fixed_set(cfg.seed, SPLIT_VAL, cfg.val_pairs, cfg.data)
        np.savez_compressed(val_path, **{k: np.stack([s[k] for s in val])
                                         for k in ("images", "flow", "valid")})
    it0 = state["iteration"]
    stream = _PairStream(cfg.seed, cfg.data, start=it0 * cfg.batch_size)
    loader = torch.utils.data.DataLoader(stream, batch_size=cfg.batch_size,
                                         num_workers=cfg.workers, worker_init_fn=_worker_init,
                                         persistent_workers=cfg.workers > 0)
    bar = tqdm(total=cfg.iterations, initial=it0, disable=not cfg.progress,
               dynamic_ncols=True, mininterval=5.0, file=sys.stderr)
    last_save = time.monotonic()
    input_hw = model.config.input_size
    running: list[float] = []
    for batch in loader:
        it = state["iteration"]
        if it >= cfg.iterations:
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg.lr, cfg.lr_milestones, cfg.warmup, it)
        x1, x2, flow, valid = _batch_tensors(batch)
        loss, epes = multiscale_loss(model(x1, x2), flow, valid, cfg.alphas, input_hw)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        loss_value = float(loss.detach())
        if not math.isfinite(loss_value):
            raise RuntimeError(f"training diverged at iteration {it} (loss {loss_value})")
        state["iteration"] = it + 1
        running.append(epes[-1])
        bar.update(1)
        bar.set_postfix(loss=f"{loss_value:.2f}", epe=f"{np.mean(running[-50:]):.2f}")
        if state["iteration"] % cfg.iters_per_epoch == 0:
            state["epoch"] += 1
            metrics = evaluate(model, val)
            entry = {"epoch": state["epoch"], "iteration": state["iteration"],
                     "train_epe_input_px": float(np.mean(running)), **{
                         f"val_{k}": v for k, v in metrics.items()},
                     "time": time.strftime("%Y-%m-%d %H:%M:%S")}
            running = []
            state["history"].append(entry)
            log.info("epoch %d: %s", state["epoch"], json.dumps(entry))
            bar.write(json.dumps(entry))
            with open(out / "history.jsonl", "a") as fh:
                fh.write(json.dumps(entry) + "\n")
            if metrics["epe"] < state["best_val_epe"]:
                state["best_val_epe"] = metrics["epe"]
                save_checkpoint(out / "best.pt", model, None, {**state, "val": metrics})
            save_checkpoint(last, model, opt, state)
            last_save = time.monotonic()
        elif time.monotonic() - last_save > 60.0 * cfg.checkpoint_minutes:
            save_checkpoint(last, model, opt, state)
            last_save = time.monotonic()
    save_checkpoint(last, model, opt, state)
    bar.close()
    return state


def main(config_path: str | None, overrides: Sequence[str] = ()) -> int:
    """Entry point of ``flownorm-vo train-flow CONFIG [--set key=value ...]``; returns 0."""
    cfg = load_config(config_path, overrides, cls=TrainConfig)
    state = train(cfg)
    print(json.dumps({"iteration": state["iteration"], "best_val_epe": state["best_val_epe"],
                      "out_dir": cfg.out_dir, "config": to_dict(cfg)["out_dir"]}))
    return 0


if __name__ == "__main__":  # python -m flownorm_vo.flow.train CONFIG [key=value ...]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    raise SystemExit(main(sys.argv[1] if len(sys.argv) > 1 else None, sys.argv[2:]))
