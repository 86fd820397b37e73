"""Training of the shrunken PWC-Net on rendered pairs (``flownorm-vo train-flow CONFIG``).

Data (:class:`FlowPairStream`): a mixture of the rendered pairs of
:mod:`flownorm_vo.training_data` (shared with the feature training) and the photo layer
pairs of :mod:`flownorm_vo.training_layers`, cut to small random crops; a share of them
carries a start flow whose error follows the motion prior's measured in VO runs (the
residual task: the network refines the prior in the VO). A curriculum grows the layer
motions and the start errors over the first ``curriculum_iterations``. Split 0 training,
1 validation, 2 test (disjoint seeds).

Loss (flownorm.md §5, reference.md §4.2): ``Σ_l α_l Σ_x |w^l(x) − w_GT^l(x)|₂`` over the
valid pixels of levels 5..2 (α = 0.08, 0.02, 0.01, 0.005), GT in input pixels / 20,
downsampled by masked averaging, summed over pixels and averaged over the batch;
γ = 0.0004 as Adam weight decay (Caffe's L2 on the gradient).

Checkpoints (``last.pt`` every few minutes and at each epoch end, ``best.pt`` on a new
best validation EPE) go to ``out_dir``; a rerun with the same out_dir resumes. Device:
``auto`` trains on CUDA when torch sees a GPU (the same code), else on the CPU;
``precision: bf16`` runs the forward pass under bf16 autocast (only worth it where the
hardware has bf16: AVX512-BF16/AMX CPUs, GPUs).
"""

from __future__ import annotations

import contextlib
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
from flownorm_vo.training_data import (
    SPLIT_TRAIN,
    SPLIT_VAL,
    DataConfig,
    make_sample,
    pair_seed,
)
from flownorm_vo.training_layers import (
    PRIOR_ERROR_FILE,
    LayerConfig,
    StartErrors,
    make_layer_sample,
)

log = logging.getLogger(__name__)

__all__ = [
    "FlowPairStream",
    "TrainConfig",
    "curriculum",
    "downsample_flow",
    "main",
    "make_flow_sample",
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
    device: str = option("auto", "auto (cuda when available), cpu or cuda",
                         choices=("auto", "cpu", "cuda"))
    precision: str = option("fp32", "fp32 or bf16 (forward under bf16 autocast)",
                            choices=("fp32", "bf16"))
    crop: tuple[int, int] = option((160, 224), "training crop (H, W), multiples of 16", low=16)
    layer_fraction: float = option(0.5, "share of photo layer pairs (rest: rendered rooms)",
                                   low=0, high=1)
    start_fraction: float = option(0.6, "share of pairs with a start flow (residual task)",
                                   low=0, high=1)
    prior_errors: str = option("", "prior-error JSON of scripts/measure_prior_error.py "
                               "(default: the shipped flow/prior_error.json)")
    curriculum_iterations: int = option(4000, "iterations over which layer motions and "
                                        "start errors grow from 30 % to full", low=0)
    data: DataConfig = option(default_factory=DataConfig)
    layers: LayerConfig = option(default_factory=LayerConfig)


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


# ----------------------------------------------------------------------------- data


def curriculum(iteration: int, iterations: int) -> float:
    """Scale of layer motions and start errors: 0.3 at the start, 1 after ``iterations``."""
    if iterations <= 0:
        return 1.0
    return min(1.0, 0.3 + 0.7 * iteration / iterations)


def _crop(sample: dict[str, np.ndarray], rng: np.random.Generator, hw: tuple[int, int]
          ) -> dict[str, np.ndarray]:
    h, w = hw
    H, W = sample["valid"].shape
    if (h, w) == (H, W):
        return sample
    if h > H or w > W:
        raise ValueError(f"crop {hw} larger than the {H}x{W} pairs")
    y, x = int(rng.integers(H - h + 1)), int(rng.integers(W - w + 1))
    return {k: (np.ascontiguousarray(v[..., y:y + h, x:x + w]) if np.ndim(v) >= 2 else v)
            for k, v in sample.items()}


def make_flow_sample(rng: np.random.Generator, cfg: TrainConfig, scale: float,
                     starts: StartErrors | None, augment: bool = True,
                     crop: bool = True) -> dict[str, np.ndarray]:
    """One training sample: a layer or rendered pair (``layer_fraction``), cropped, with a
    start flow (2, H, W) in input px (zero and ``has_start`` 0 without one)."""
    if rng.uniform() < cfg.layer_fraction:
        s = make_layer_sample(rng, cfg.layers, cfg.data, augment=augment, shift_scale=scale)
    else:
        s = make_sample(rng, cfg.data, augment=augment)
    s = {k: s[k] for k in ("images", "flow", "valid")}
    if starts is not None and rng.uniform() < cfg.start_fraction:
        # on the whole pair: its errors are in pixels of the 320-wide image, not the crop
        s["start"] = starts.start(rng, s["flow"], s["valid"], scale)
        s["has_start"] = np.float32(1.0)
    else:
        s["start"] = np.zeros_like(s["flow"])
        s["has_start"] = np.float32(0.0)
    return _crop(s, rng, tuple(cfg.crop)) if crop else s


class FlowPairStream(torch.utils.data.IterableDataset):
    """Endless training samples (split 0) from pair index ``start`` (a resumed run continues
    the stream); the curriculum scale follows the pair's iteration (index // batch)."""

    def __init__(self, cfg: TrainConfig, start: int) -> None:
        super().__init__()
        self.cfg, self.start = cfg, start

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        cfg = self.cfg
        starts = _start_errors(cfg)
        index = self.start + wid
        while True:
            scale = curriculum(index // cfg.batch_size, cfg.curriculum_iterations)
            yield make_flow_sample(pair_seed(cfg.seed, SPLIT_TRAIN, index), cfg, scale, starts)
            index += nw


def _start_errors(cfg: TrainConfig) -> StartErrors | None:
    if cfg.start_fraction <= 0:
        return None
    return StartErrors(cfg.prior_errors or PRIOR_ERROR_FILE)


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)


def val_sets(cfg: TrainConfig) -> dict[str, list[dict[str, np.ndarray]]]:
    """Un-augmented full-size validation pairs (split 1): ``rendered`` (the pairs the shipped
    weights were validated on, no start), ``rendered_start`` (the same with a start flow),
    ``layers`` and ``layers_start``."""
    starts = StartErrors(cfg.prior_errors or PRIOR_ERROR_FILE)
    out: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in (
        "rendered", "rendered_start", "layers", "layers_start")}
    for i in range(cfg.val_pairs):
        r = make_sample(pair_seed(cfg.seed, SPLIT_VAL, i), cfg.data, augment=False)
        r = {k: r[k] for k in ("images", "flow", "valid")}
        rng = pair_seed(cfg.seed + 1, SPLIT_VAL, i)
        out["rendered"].append({**r, "start": np.zeros_like(r["flow"])})
        out["rendered_start"].append({**r, "start": starts.start(rng, r["flow"], r["valid"])})
        g = make_layer_sample(rng, cfg.layers, cfg.data, augment=False)
        g = {k: g[k] for k in ("images", "flow", "valid")}
        out["layers"].append({**g, "start": np.zeros_like(g["flow"])})
        out["layers_start"].append({**g, "start": starts.start(rng, g["flow"], g["valid"])})
    return out


# ----------------------------------------------------------------------------- loop


def _batch_tensors(batch: dict[str, Any], device: torch.device | str = "cpu"
                   ) -> tuple[torch.Tensor, ...]:
    """(x1, x2, flow, valid, start) on ``device``; start (B,2,H/2,W/2) in input px / 20."""
    images = torch.as_tensor(batch["images"], dtype=torch.float32).to(device)
    x1 = normalise_batch(images[:, 0:1])
    x2 = normalise_batch(images[:, 1:2])
    start = torch.as_tensor(batch["start"], dtype=torch.float32).to(device)
    start = F.avg_pool2d(start, 2) / FLOW_SCALE
    return (x1, x2, torch.as_tensor(batch["flow"]).to(device),
            torch.as_tensor(batch["valid"]).to(device), start)


def train_step(model: FlowNet, opt: torch.optim.Optimizer, batch: dict[str, Any],
               cfg: TrainConfig, device: torch.device | str = "cpu"
               ) -> tuple[float, list[float]]:
    """One Adam step on a batch; returns (loss, per-level EPE in input px)."""
    x1, x2, flow, valid, start = _batch_tensors(batch, device)
    ctx = (torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
           if cfg.precision == "bf16" else contextlib.nullcontext())
    with ctx:
        preds = model(x1, x2, start)
    preds = [p.float() for p in preds]
    loss, epes = multiscale_loss(preds, flow, valid, cfg.alphas, tuple(x1.shape[-2:]))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach()), epes


def resolve_device(name: str) -> torch.device:
    """``auto`` → cuda when torch sees a GPU, else cpu."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


def evaluate(model: FlowNet, samples: list[dict[str, np.ndarray]], batch_size: int = 8,
             device: torch.device | str = "cpu") -> dict[str, float]:
    """EPE and RMS EPE (σ) of the finest output on ``samples`` (each with its ``start``),
    in output-grid pixels."""
    model.eval()
    err_sum = sq_sum = count = 0.0
    with torch.inference_mode():
        for i in range(0, len(samples), batch_size):
            chunk = samples[i:i + batch_size]
            batch = {k: np.stack([s[k] for s in chunk])
                     for k in ("images", "flow", "valid", "start")}
            x1, x2, flow, valid, start = _batch_tensors(batch, device)
            pred = model(x1, x2, start if bool(start.any()) else None)[-1] * FLOW_SCALE
            factor = x1.shape[-2] // pred.shape[-2]
            gt, vl = downsample_flow(flow, valid, factor)
            err = torch.linalg.vector_norm(pred - gt, dim=1) / factor  # output-grid px
            err_sum += float((err * vl).sum())
            sq_sum += float((err * err * vl).sum())
            count += float(vl.sum())
    model.train()
    n = max(count, 1.0)
    return {"epe": err_sum / n, "sigma": math.sqrt(sq_sum / n)}


def _load_val(path: Path, cfg: TrainConfig) -> dict[str, list[dict[str, np.ndarray]]]:
    """The validation sets, cached in ``out_dir/val_sets.npz`` (built once per run)."""
    keys = ("images", "flow", "valid", "start")
    if path.is_file():
        z = np.load(path)
        names = sorted({k.split("/")[0] for k in z.files})
        return {n: [{k: z[f"{n}/{k}"][i] for k in keys} for i in range(z[f"{n}/flow"].shape[0])]
                for n in names}
    val = val_sets(cfg)
    np.savez_compressed(path, **{f"{n}/{k}": np.stack([s[k] for s in v])
                                 for n, v in val.items() for k in keys})
    return val


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Run (or resume) training; returns the final state (iteration, best val EPE…).

    ``best_val_epe`` (what picks ``best.pt``) is the mean EPE over the validation sets."""
    from tqdm import tqdm

    for n in cfg.crop:
        if n % 16:
            raise ValueError(f"crop must be multiples of 16, got {tuple(cfg.crop)}")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = resolve_device(cfg.device)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    model = FlowNet(NetworkConfig.from_dict(cfg.network) if cfg.network else NetworkConfig())
    state: dict[str, Any] = {"iteration": 0, "epoch": 0, "best_val_epe": float("inf"),
                             "history": [], "wall_s": 0.0}
    last = out / "last.pt"
    ck = None
    if cfg.resume and last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=False)
        model = FlowNet(NetworkConfig.from_dict(ck["network"]))
        model.load_state_dict(ck["model"])
        state = {k: ck.get(k, v) for k, v in state.items()}
        log.info("resumed from %s at iteration %d", last, state["iteration"])
    elif cfg.init_weights:
        init = torch.load(cfg.init_weights, map_location="cpu", weights_only=False)
        model.load_state_dict({k: v.float() for k, v in init["model"].items()})
    model.to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if ck is not None:
        opt.load_state_dict(ck["optimizer"])
    val = _load_val(out / "val_sets.npz", cfg)
    it0 = state["iteration"]
    loader = torch.utils.data.DataLoader(
        FlowPairStream(cfg, it0 * cfg.batch_size), batch_size=cfg.batch_size,
        num_workers=cfg.workers, worker_init_fn=_worker_init,
        persistent_workers=cfg.workers > 0)
    bar = tqdm(total=cfg.iterations, initial=it0, disable=not cfg.progress,
               dynamic_ncols=True, mininterval=5.0, file=sys.stderr)
    last_save = t_mark = time.monotonic()
    running: list[float] = []
    for batch in loader:
        it = state["iteration"]
        if it >= cfg.iterations:
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg.lr, cfg.lr_milestones, cfg.warmup, it)
        loss_value, epes = train_step(model, opt, batch, cfg, device)
        if not math.isfinite(loss_value):
            raise RuntimeError(f"training diverged at iteration {it} (loss {loss_value})")
        state["iteration"] = it + 1
        now = time.monotonic()
        state["wall_s"] += now - t_mark
        t_mark = now
        running.append(epes[-1])
        bar.update(1)
        bar.set_postfix(loss=f"{loss_value:.2f}", epe=f"{np.mean(running[-50:]):.2f}")
        if state["iteration"] % cfg.iters_per_epoch == 0:
            state["epoch"] += 1
            metrics = {n: evaluate(model, v, device=device) for n, v in val.items()}
            mean_epe = float(np.mean([m["epe"] for m in metrics.values()]))
            entry = {"epoch": state["epoch"], "iteration": state["iteration"],
                     "train_epe_input_px": float(np.mean(running)),
                     "curriculum": curriculum(state["iteration"], cfg.curriculum_iterations),
                     "val_epe": metrics["rendered"]["epe"],
                     "val_sigma": metrics["rendered"]["sigma"], "val_mean_epe": mean_epe,
                     **{f"val_{n}_epe": m["epe"] for n, m in metrics.items()},
                     "wall_s": round(state["wall_s"], 1),
                     "time": time.strftime("%Y-%m-%d %H:%M:%S")}
            running = []
            state["history"].append(entry)
            log.info("epoch %d: %s", state["epoch"], json.dumps(entry))
            bar.write(json.dumps(entry))
            with open(out / "history.jsonl", "a") as fh:
                fh.write(json.dumps(entry) + "\n")
            if mean_epe < state["best_val_epe"]:
                state["best_val_epe"] = mean_epe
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
