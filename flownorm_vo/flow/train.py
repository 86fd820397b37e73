"""Training of the shrunken PWC-Net on rendered pairs (``flownorm-vo train-flow CONFIG``).

Data: the rendered pairs of :mod:`flownorm_vo.training_data` (shared with the feature
training): hand-held and random view-change pairs, photometric augmentation, ground-truth
flow with occlusions removed; split 0 training, 1 validation, 2 test (disjoint seeds).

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
from collections.abc import Sequence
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
from flownorm_vo.training_data import SPLIT_VAL, DataConfig, fixed_set, training_loader

log = logging.getLogger(__name__)

__all__ = [
    "TrainConfig",
    "downsample_flow",
    "main",
    "multiscale_loss",
    "train",
]

LEVELS = (5, 4, 3, 2)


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
    loader = training_loader(cfg.seed, cfg.data, it0 * cfg.batch_size, cfg.batch_size,
                             cfg.workers)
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
