"""EPE of flow weights on a training run's validation sets (``RUN/val_sets.npz``).

Scores the shipped weights (or ``--checkpoint``) on exactly the pairs train-flow validates
on: rendered (no start; the shipped card's validation recipe), rendered with a start flow,
photo layers, photo layers with a start; output-grid (120×160) pixels; and, as baselines,
zero flow and the start flow alone. Used to decide
whether a run's best.pt beats the shipped weights (docs/flow_network.md).

    python scripts/eval_flow_val.py --run /tmp/flowjobs/run1 [--checkpoint RUN/best.pt]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from flownorm_vo.flow.network import FlowNet, NetworkConfig
from flownorm_vo.flow.network_source import DEFAULT_WEIGHTS, load_network
from flownorm_vo.flow.train import downsample_flow, evaluate


def main() -> int:
    """Load the model and the run's validation sets, print EPE per set and their mean."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--checkpoint", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.checkpoint:
        ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
        model = FlowNet(NetworkConfig.from_dict(ck["network"]))
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
        origin = str(args.checkpoint)
    else:
        model, _ = load_network(args.weights)
        origin = str(args.weights)
    z = np.load(args.run / "val_sets.npz")
    keys = ("images", "flow", "valid", "start")
    names = sorted({k.split("/")[0] for k in z.files})
    res = {}
    res_base: dict[str, float] = {}
    for n in names:
        samples = [{k: z[f"{n}/{k}"][i] for k in keys} for i in range(z[f"{n}/flow"].shape[0])]
        res[n] = evaluate(model, samples)
    for n in names:  # the baselines: zero flow, and the start flow alone
        flow = torch.as_tensor(z[f"{n}/flow"])
        valid = torch.as_tensor(z[f"{n}/valid"])
        start = torch.as_tensor(z[f"{n}/start"])
        gt, vl = downsample_flow(flow, valid, 2)
        st, _ = downsample_flow(start, torch.ones_like(valid), 2)
        for what, f in (("zero", torch.zeros_like(gt)), ("start", st)):
            err = torch.linalg.vector_norm(f - gt, dim=1) / 2 * vl
            res_base[f"{what}_{n}_epe"] = float(err.sum() / vl.sum())
    mean = float(np.mean([m["epe"] for m in res.values()]))
    print(json.dumps({"model": origin, "val_mean_epe": mean,
                      **{f"val_{n}_epe": m["epe"] for n, m in res.items()},
                      **{f"val_{n}_sigma": m["sigma"] for n, m in res.items()}}))
    print(json.dumps(res_base))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
