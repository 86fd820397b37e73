"""σ / EPE / Fl-all of the flow network against OpenCV DIS and zero flow (flownorm.md §3).

The held-out test set is rendered from split-2 seeds (``pair_seed(seed, 2, i)``; training
uses split 0, validation split 1), with the training data recipe and photometric
augmentation (a real camera's effects). Every method is scored on the network's output
grid (120×160 for the 240×320 input): DIS (320×240 working grid) is resized there with
``resize_flow``, the ground truth is block-averaged over valid pixels (a block counts when
at least half its pixels are valid). Rows split the valid pixels by ground-truth
displacement (in 320×240 pixels) and the pairs by kind. σ = RMS end-point error.

    python scripts/eval_flow.py [--weights PATH | --checkpoint CKPT] [--pairs 64]
                                [--seed 0] [--markdown]
    python scripts/eval_flow.py --checkpoint RUN/best.pt --export flownorm_vo/flow/weights
        (writes flownet.pt in fp16 and card.json with the measured σ)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flownorm_vo.checkpoints import weights_card
from flownorm_vo.flow.base import resize_flow
from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.metrics import endpoint_errors
from flownorm_vo.flow.network import FlowNet, NetworkConfig
from flownorm_vo.flow.network_source import DEFAULT_WEIGHTS, NetworkFlowSource
from flownorm_vo.flow.train import downsample_flow
from flownorm_vo.training_data import SPLIT_TEST, DataConfig, make_sample, pair_seed

BINS = ((0.0, 4.0), (4.0, 16.0), (16.0, 48.0), (48.0, np.inf))  # |F_gt| in 320×240 px


def test_set(seed: int, n: int, cfg: DataConfig | None = None) -> list[dict[str, Any]]:
    """``n`` test pairs (split 2), augmented like camera images; deterministic in seed."""
    cfg = cfg or DataConfig()
    return [make_sample(pair_seed(seed, SPLIT_TEST, i), cfg, augment=True) for i in range(n)]


def _gt_on_grid(sample: dict[str, Any], grid_hw: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GT flow (h, w, 2) in grid px, valid (h, w), |F| in input px, by masked averaging."""
    flow = torch.as_tensor(sample["flow"])[None]
    valid = torch.as_tensor(sample["valid"])[None]
    h_in = flow.shape[-2]
    factor = h_in // grid_hw[0]
    gt, vl = downsample_flow(flow, valid, factor)
    gt_in = gt[0].numpy().transpose(1, 2, 0)
    return gt_in / factor, vl[0].numpy() > 0, np.linalg.norm(gt_in, axis=2)


def _kind(sample: dict[str, Any]) -> str:
    k = int(sample["skip"])
    if k == 0:
        return "random view change"
    return "hand-held k=1..4" if k <= 4 else "hand-held k=5..13"


def evaluate(samples: list[dict[str, Any]], sources: dict[str, Any],
             grid_hw: tuple[int, int] = (120, 160)) -> dict[str, dict[str, dict[str, float]]]:
    """Metrics per row (displacement bin, pair kind, "all") per method, in grid pixels.

    sources: name → object with ``predict(host, target) -> FlowField`` or None (zero flow).
    Returns rows[row][method] = {"epe", "sigma", "fl_all", "n"}.
    """
    errs: dict[str, dict[str, list[np.ndarray]]] = {}
    gts: dict[str, list[np.ndarray]] = {}
    times: dict[str, list[float]] = {m: [] for m in sources}
    for s in samples:
        gt, valid, mag_in = _gt_on_grid(s, grid_hw)
        rows = {"all": valid, _kind(s): valid}
        for lo, hi in BINS:
            rows[f"disp {lo:g}-{hi:g}"] = valid & (mag_in >= lo) & (mag_in < hi)
        for method, src in sources.items():
            if src is None:
                pred = np.zeros_like(gt)
            else:
                t0 = time.perf_counter()
                field = src.predict(s["images"][0], s["images"][1])
                times[method].append(time.perf_counter() - t0)
                pred = resize_flow(field.flow, grid_hw[1], grid_hw[0])
            for row, mask in rows.items():
                e, g = endpoint_errors(pred, gt, mask)
                errs.setdefault(row, {}).setdefault(method, []).append(e)
                if method == next(iter(sources)):
                    gts.setdefault(row, []).append(g)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for row, per in errs.items():
        g = np.concatenate(gts[row])
        out[row] = {}
        for method, lst in per.items():
            e = np.concatenate(lst)
            n = int(e.size)
            out[row][method] = {
                "epe": float(e.mean()) if n else float("nan"),
                "sigma": float(np.sqrt(np.mean(e * e))) if n else float("nan"),
                "fl_all": float(np.mean((e > 3.0) & (e > 0.05 * g))) if n else float("nan"),
                "n": n,
            }
    out["_time_ms"] = {m: {"median": 1e3 * float(np.median(t))} for m, t in times.items() if t}
    return out


def format_table(res: dict[str, dict[str, dict[str, float]]], markdown: bool = True) -> str:
    """Markdown table: one row per split, EPE / σ / Fl-all per method."""
    rows = [r for r in res if not r.startswith("_")]
    order = ["all"] + [r for r in rows if r.startswith("disp")] + sorted(
        r for r in rows if r != "all" and not r.startswith("disp"))
    methods = list(res["all"])
    head = "| split | pixels | " + " | ".join(
        f"{m} EPE | {m} σ | {m} Fl-all %" for m in methods) + " |"
    lines = ["(disp = ground-truth displacement in 320x240 pixels; EPE and σ in 120x160 "
             "output-grid pixels; Fl-all = share with EPE > 3 px and > 5 % of |F_gt|)", "",
             head, "|" + "---|" * (2 + 3 * len(methods))]
    for r in order:
        cells = [r, str(res[r][methods[0]]["n"])]
        for m in methods:
            v = res[r][m]
            cells += [f"{v['epe']:.2f}", f"{v['sigma']:.2f}", f"{100 * v['fl_all']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _model_from_checkpoint(path: Path) -> tuple[FlowNet, dict[str, Any]]:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    model = FlowNet(NetworkConfig.from_dict(ck["network"]))
    model.load_state_dict(ck["model"])
    return model.eval(), ck


def _init_weights_info(init: str | None) -> dict[str, Any] | None:
    """What a fine-tuned run started from: the file and, from its card, date and iterations
    (the file itself may be overwritten by this export)."""
    if not init:
        return None
    card = weights_card(Path(init))
    return {"file": str(init), "date": card.get("date"), "iterations": card.get("iterations")}


def export(model: FlowNet, ck: dict[str, Any], res: dict[str, Any], out_dir: Path,
           args: argparse.Namespace, run_config: dict[str, Any] | None) -> Path:
    """Write ``flownet.pt`` (fp16 state dict + layout + σ) and ``card.json`` into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    sigma = res["all"]["network"]["sigma"]
    card = {
        "model": "shrunken PWC-Net (flownorm_vo/flow/network.py), docs/flow_network.md",
        "date": time.strftime("%Y-%m-%d"),
        # weights trained on the residual task take the VO's motion prior (NetworkFlowSource)
        "trained_with_prior": float((run_config or {}).get("start_fraction", 0.0)) > 0.0,
        "trained_on": "CPU (trained on CPU, 1 torch thread, shared 2-core machine)",
        "iterations": int(ck.get("iteration", 0)),
        "epoch": int(ck.get("epoch", 0)),
        # wall time of this run (a resumed run counts every session); a fine-tuned run
        # names the weights it started from
        "wall_time_s": ck.get("wall_s"),
        "init_weights": _init_weights_info((run_config or {}).get("init_weights")),
        "validation": {"epe_out_px": ck.get("best_val_epe"), "pairs": (run_config or {}).get(
            "val_pairs"), "seeds": "pair_seed(seed, split=1, i), i < val_pairs"},
        "sigma": sigma,
        "sigma_units": "RMS end-point error, pixels of the 120x160 output grid (flownorm.md §3)",
        "test": {"pairs": args.pairs, "seed": args.seed,
                 "seeds": f"pair_seed({args.seed}, split=2, i) for i < {args.pairs}",
                 "epe": res["all"]["network"]["epe"], "fl_all": res["all"]["network"]["fl_all"],
                 "dis_sigma": res["all"].get("dis", {}).get("sigma"),
                 "zero_sigma": res["all"].get("zero", {}).get("sigma")},
        "data_recipe": {
            "renderer": "flownorm_vo.synth.make_pair (random textured rooms, 320x240)",
            "train_seeds": "pair_seed(seed, split=0, i), consecutive i",
            "config": run_config,
        },
        "input": "grey 240x320, per-image zero mean / unit std",
        "dtype": "float16 weights (loaded as float32)",
    }
    state = {k: v.half() for k, v in model.state_dict().items()}
    torch.save({"model": state, "network": model.config.to_dict(), "card": card},
               out_dir / "flownet.pt")
    (out_dir / "card.json").write_text(json.dumps(card, indent=2) + "\n")
    return out_dir / "flownet.pt"


def main() -> int:
    """Evaluate network (shipped weights or a checkpoint), DIS and zero flow; print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--checkpoint", type=Path, default=None, help="training checkpoint instead")
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--export", type=Path, default=None, help="write weights + card here")
    ap.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    run_config = None
    if args.checkpoint is not None:
        model, ck = _model_from_checkpoint(args.checkpoint)
        cfg_path = args.checkpoint.with_name("config.yaml")
        if cfg_path.is_file():
            import yaml

            run_config = yaml.safe_load(cfg_path.read_text())
        net = NetworkFlowSource(model=model, sigma=1.0, threads=args.threads)
    else:
        model, ck = None, {}
        net = NetworkFlowSource(args.weights, threads=args.threads)
    data_cfg = DataConfig()
    samples = test_set(args.seed, args.pairs, data_cfg)
    sources = {"network": net, "dis": DisFlowSource("medium", (320, 240)), "zero": None}
    res = evaluate(samples, sources)
    print(format_table(res))
    print("median predict ms:", json.dumps(res["_time_ms"]))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    if args.export is not None:
        if model is None:
            print("--export needs --checkpoint", file=sys.stderr)
            return 2
        path = export(model, ck, res, args.export, args, run_config)
        print(f"wrote {path} (σ = {res['all']['network']['sigma']:.3f} px at 120x160)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
