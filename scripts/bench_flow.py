"""Median CPU time of the flow network: encode (per frame) and decode (per keyframe→frame).

One prediction in the VO costs one encode of the new frame plus one decode against the
cached keyframe features; the target is ≤ 30 ms together (docs/flow_network.md). Also
timed, interleaved in the same loop: the prediction without the keyframe cache (host
encoded again: what the cache saves), with a motion prior, and OpenCV DIS (320×240,
with and without the prior) beside it.

    python scripts/bench_flow.py [--weights PATH] [--threads 1] [--repeats 30]
                                 [--size 640 480] [--precision auto|fp32|bf16]
                                 [--channels-last]

Without shipped weights a randomly initialised network of the default layout is timed
(the time does not depend on the weight values). Times include preprocessing (grey,
resize, normalisation) and postprocessing (vector scaling).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.network import FlowNet, count_flops
from flownorm_vo.flow.network_source import DEFAULT_WEIGHTS, NetworkFlowSource, load_network
from flownorm_vo.flow.prior import MotionPrior


def _prior(w: int, h: int) -> MotionPrior:
    """A constant-motion prior over random depths (its flow moves pixels by ~10 px)."""
    rng = np.random.default_rng(1)
    K = np.array([[0.75 * w, 0, 0.5 * w - 0.5], [0, 0.75 * w, 0.5 * h - 0.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = (0.05, -0.02, 0.03)
    u, v = rng.uniform(0, w - 1, 2000), rng.uniform(0, h - 1, 2000)
    return MotionPrior(u, v, rng.uniform(0.2, 0.6, 2000), T, K, (w, h))


def main() -> int:
    """Parse arguments, time encode/decode, print a table and a JSON line."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--channels-last", action="store_true",
                    help="convert the model to channels-last memory format")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    if args.weights.is_file():
        model, card = load_network(args.weights)
        origin = str(args.weights)
    else:
        model, card = FlowNet().eval(), {"sigma": 1.0}
        origin = "random init (no weights file)"
    if args.channels_last:
        model = model.to(memory_format=torch.channels_last)
    src = NetworkFlowSource(model=model, sigma=float(card["sigma"]), threads=args.threads,
                            use_prior=True,
                            precision=args.precision)
    rng = np.random.default_rng(0)
    w, h = args.size
    frames = [rng.uniform(0, 255, (h, w)).astype(np.float32) for _ in range(2)]
    host = src.encode(frames[0])
    for _ in range(3):  # warm-up (allocator, oneDNN primitive cache)
        src.decode(host, src.encode(frames[1]))
    prior = _prior(w, h)
    dis = DisFlowSource(working_size=(320, 240), shift_search=True)
    t_enc, t_dec, t_uncached, t_prior, t_dis, t_dis_prior = [], [], [], [], [], []
    for i in range(args.repeats):  # interleaved: every variant sees the same load
        t0 = time.perf_counter()
        feats = src.encode(frames[i % 2])
        t1 = time.perf_counter()
        src.decode(host, feats)
        t2 = time.perf_counter()
        t_enc.append((t1 - t0) * 1e3)
        t_dec.append((t2 - t1) * 1e3)
        t0 = time.perf_counter()
        src.decode(src.encode(frames[0]), src.encode(frames[i % 2]))  # no keyframe cache
        t_uncached.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        src.decode(host, src.encode(frames[i % 2]), prior)
        t_prior.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        dis.predict(frames[0], frames[1])
        t_dis.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        dis.predict(frames[0], frames[1], prior)
        t_dis_prior.append((time.perf_counter() - t0) * 1e3)
    flops = count_flops(model)
    enc, dec = statistics.median(t_enc), statistics.median(t_dec)
    tot = statistics.median([a + b for a, b in zip(t_enc, t_dec)])
    print(f"model: {origin}; threads {args.threads}; caller image {w}x{h}; "
          f"channels-last {args.channels_last}; precision {src.precision}")
    print(f"params {flops['params'] / 1e3:.0f} k; GFLOPs encoder {flops['encoder'] / 1e9:.3f}, "
          f"decoder {flops['decoder'] / 1e9:.3f}")
    print(f"encode  median {enc:7.2f} ms")
    print(f"decode  median {dec:7.2f} ms")
    unc = statistics.median(t_uncached)
    print(f"predict median {tot:7.2f} ms (encode + decode, keyframe features cached)")
    print(f"uncached median {unc:7.2f} ms (host encoded again): the cache saves "
          f"{unc - tot:.2f} ms, {100 * (1 - tot / unc):.0f} % per prediction")
    med = statistics.median
    print(f"predict+prior median {med(t_prior):7.2f} ms (cached, prior warps + start search)")
    print(f"DIS 320x240 median {med(t_dis):7.2f} ms, DIS+prior {med(t_dis_prior):7.2f} ms "
          "(shift search on)")
    print(json.dumps({"encode_ms": enc, "decode_ms": dec, "predict_ms": tot,
                      "uncached_ms": unc, "prior_ms": med(t_prior), "dis_ms": med(t_dis),
                      "dis_prior_ms": med(t_dis_prior),
                      "threads": args.threads, "repeats": args.repeats,
                      "precision": src.precision}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
