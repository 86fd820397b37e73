"""Seconds per training iteration of the flow network, fp32 against bf16 autocast.

The same pre-drawn batches (train-flow's sample mixture, crop and batch size) go through
``train.train_step`` in each precision, alternating, from the same initial weights; the
median of the timed iterations is printed, with whether oneDNN has native bf16 on this
CPU (AVX512-BF16 / AMX; without it bf16 is emulated and slower).

    nice python scripts/bench_train_flow.py [--iterations 6] [--batch 4] [--crop 160 224]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from flownorm_vo.flow.network import FlowNet
from flownorm_vo.flow.network_source import bf16_supported
from flownorm_vo.flow.train import FlowPairStream, TrainConfig, resolve_device, train_step


def main() -> int:
    """Draw batches, time train steps per precision, print a JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", type=int, nargs=2, default=(160, 224), metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="auto")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    cfg = TrainConfig(batch_size=args.batch, crop=tuple(args.crop))
    stream = iter(torch.utils.data.DataLoader(FlowPairStream(cfg, 0), batch_size=args.batch))
    batches = [next(stream) for _ in range(3)]
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    models = {}
    for prec in times:
        torch.manual_seed(0)
        m = FlowNet().to(device)
        models[prec] = (m, torch.optim.Adam(m.parameters(), lr=1e-4))
    for i in range(args.iterations + 1):
        for prec, (m, opt) in models.items():
            cfg.precision = prec
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            train_step(m, opt, batches[i % len(batches)], cfg, device)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if i > 0:  # the first step of each is warm-up
                times[prec].append(time.perf_counter() - t0)
    res = {f"{p}_s_per_it": statistics.median(t) for p, t in times.items()}
    print(json.dumps({**res, "native_bf16": bf16_supported(), "device": str(device),
                      "batch": args.batch, "crop": list(args.crop),
                      "iterations": args.iterations, "threads": args.threads}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
