"""EPE by displacement bin on a real stereo pair and on rendered VO pairs with the prior.

Sources: network, network + prior, DIS, DIS + prior, zero flow, all on the VO's 320×240
grid (the network's 160×120 output resized to it). Pairs:

* real: scikit-image's Middlebury motorcycle stereo pair (``skimage.data.stereo_motorcycle``,
  ground-truth disparity d): the left→right flow is (−d, 0) (the right image at x − d shows
  the left image's x; the script checks the sign by warping). Whole image resized to
  320×240 plus ``--crops`` native-resolution 320×240 crops (disparities up to ~ 80 px).
  No pose, hence no prior rows.
* rendered: keyframe→frame pairs of a rendered hand-held sequence at the given skips; the
  prior is the constant-motion prediction from the two previous frames' ground-truth poses
  over ground-truth depth at 2000 random pixels (scripts/measure_flow_prior.py's recipe).

    python scripts/eval_flow_bins.py [--weights flownet.pt | --checkpoint best.pt]
        [--skips 4 8] [--frames 120] [--crops 4]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import torch

from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.network import FlowNet, NetworkConfig
from flownorm_vo.flow.network_source import DEFAULT_WEIGHTS, NetworkFlowSource
from flownorm_vo.flow.prior import MotionPrior

GRID = (320, 240)
BINS = (0.0, 2.0, 5.0, 10.0, 20.0, 40.0, np.inf)
METHODS = ("network", "network+prior", "dis", "dis+prior", "zero")


def stereo_pairs(crops: int) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, left, right, flow (240, 320, 2), valid) of the Middlebury motorcycle pair."""
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    grey = np.array([0.299, 0.587, 0.114], np.float32)
    a = left.astype(np.float32) @ grey
    b = right.astype(np.float32) @ grey
    d = disp.astype(np.float32)
    valid = np.isfinite(d) & (d > 0)
    d[~valid] = 0.0
    h, w = a.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    warped = cv2.remap(b, xs - d, ys, cv2.INTER_LINEAR)
    e_minus = float(np.median(np.abs(warped - a)[valid]))
    e_plus = float(np.median(np.abs(cv2.remap(b, xs + d, ys, cv2.INTER_LINEAR) - a)[valid]))
    if not e_minus < 0.5 * e_plus:
        raise RuntimeError(f"stereo sign check failed: |L - R(x-d)| {e_minus:.1f}, "
                           f"|L - R(x+d)| {e_plus:.1f}")
    print(f"stereo sign check: median |L(x) - R(x - d)| = {e_minus:.1f}, "
          f"|L(x) - R(x + d)| = {e_plus:.1f} grey levels: flow = (-d, 0)")
    flow = np.stack((-d, np.zeros_like(d)), -1)
    out = []
    sx, sy = GRID[0] / w, GRID[1] / h
    f = cv2.resize(flow * valid[..., None], GRID, interpolation=cv2.INTER_AREA)
    cnt = cv2.resize(valid.astype(np.float32), GRID, interpolation=cv2.INTER_AREA)
    f = f / np.maximum(cnt, 1e-6)[..., None]
    f[..., 0] *= sx
    f[..., 1] *= sy
    out.append(("stereo-resized", cv2.resize(a, GRID, interpolation=cv2.INTER_AREA),
                cv2.resize(b, GRID, interpolation=cv2.INTER_AREA), f, cnt > 0.99))
    rng = np.random.default_rng(0)
    for i in range(crops):
        y = int(rng.integers(0, h - GRID[1] + 1))
        x = int(rng.integers(100, w - GRID[0] + 1))  # the right image must see the crop
        sl = (slice(y, y + GRID[1]), slice(x, x + GRID[0]))
        fl = flow[sl].copy()
        v = valid[sl] & (xs[sl] - x + fl[..., 0] >= 0)
        out.append((f"stereo-crop{i}", a[sl], b[sl], fl, v))
    return out


def rendered_pairs(skips: list[int], frames: int, seed: int
                   ) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                   MotionPrior]]:
    """(name, host, target, flow on 320×240, valid, prior) of a rendered sequence."""
    from flownorm_vo.geometry.camera import scale_intrinsics
    from flownorm_vo.synth.config import load_preset
    from flownorm_vo.synth.flow import flow_from_depth
    from flownorm_vo.synth.sequence import FrameCache, setup_sequence

    cfg = load_preset("handheld_room")
    setup = setup_sequence(cfg, frames=frames, seed=seed)
    K = setup.K
    w0, h0 = cfg.camera.width, cfg.camera.height
    Kg = scale_intrinsics(K, (w0, h0), GRID)
    frame = FrameCache(setup, cfg)
    rel = frame.T_b_a

    rng = np.random.default_rng(0)
    out = []
    for k in skips:
        for j in range(3 * k, frames, 3 * k):
            h = j - k
            T_pred = rel(j - 2 * k, j - k) @ rel(h, j - k)
            img_h, dep_h = frame(h)
            img_t, dep_t = frame(j)
            small = [cv2.resize(x, GRID, interpolation=cv2.INTER_NEAREST) for x in (dep_h, dep_t)]
            gt, valid = flow_from_depth(small[0], Kg, rel(h, j), small[1])
            u, v = rng.uniform(0, w0 - 1, 2000), rng.uniform(0, h0 - 1, 2000)
            z = dep_h[np.rint(v).astype(int), np.rint(u).astype(int)]
            prior = MotionPrior(u, v, 1.0 / z, T_pred, K, (w0, h0))
            out.append((f"skip{k}-{h}-{j}", img_h, img_t, gt, valid, prior))
    return out


def load_source(args: argparse.Namespace) -> NetworkFlowSource:
    """The network from shipped weights or a training checkpoint (best.pt / last.pt)."""
    if args.checkpoint:
        ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
        model = FlowNet(NetworkConfig.from_dict(ck["network"]))
        model.load_state_dict({k: v.float() for k, v in ck["model"].items()})
        return NetworkFlowSource(model=model.eval(), sigma=1.0, precision=args.precision)
    # the prior path is measured whatever the card says (NetworkFlowSource.use_prior)
    return NetworkFlowSource(args.weights, precision=args.precision, use_prior=True)


def main() -> int:
    """Predict every pair with every source and print EPE per displacement bin."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--precision", default="auto", choices=("auto", "fp32", "bf16"))
    ap.add_argument("--skips", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--crops", type=int, default=4)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    net = load_source(args)
    dis = DisFlowSource(working_size=GRID, shift_search=True)
    # per set: method -> bin -> (sum EPE, count); and per-pair mean EPE
    sums: dict[str, dict[str, np.ndarray]] = defaultdict(
        lambda: defaultdict(lambda: np.zeros((2, len(BINS) - 1))))
    pair_means: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))

    def score(kind: str, method: str, flow: np.ndarray, gt: np.ndarray, valid: np.ndarray
              ) -> None:
        err = np.linalg.norm(flow - gt, axis=2)[valid]
        mag = np.linalg.norm(gt, axis=2)[valid]
        idx = np.digitize(mag, BINS[1:-1])
        acc = sums[kind][method]
        acc[0] += np.bincount(idx, err, len(BINS) - 1)
        acc[1] += np.bincount(idx, None, len(BINS) - 1)
        pair_means[kind][method].append(float(err.mean()))

    def network(a: np.ndarray, b: np.ndarray, prior: MotionPrior | None) -> np.ndarray:
        return net.decode(net.encode(a), net.encode(b), prior).resized(*GRID).flow

    for name, a, b, gt, valid in stereo_pairs(args.crops):
        score("real", "network", network(a, b, None), gt, valid)
        score("real", "dis", dis.predict(a, b).flow, gt, valid)
        score("real", "zero", np.zeros_like(gt), gt, valid)
        print(f"{name}: " + ", ".join(f"{m} {pair_means['real'][m][-1]:.2f}"
                                      for m in ("network", "dis", "zero")))
    for name, a, b, gt, valid, prior in rendered_pairs(args.skips, args.frames, args.seed):
        flows = {"network": network(a, b, None), "network+prior": network(a, b, prior),
                 "dis": dis.predict(a, b).flow, "dis+prior": dis.predict(a, b, prior).flow,
                 "zero": np.zeros_like(gt)}
        for m, f in flows.items():
            score("rendered", m, f, gt, valid)
        print(f"{name}: " + ", ".join(f"{m} {pair_means['rendered'][m][-1]:.2f}"
                                      for m in flows))
    result = {}
    for kind, per in sums.items():
        print(f"\n{kind} pairs ({len(next(iter(pair_means[kind].values())))}): mean EPE "
              "(320x240 px) by ground-truth displacement bin; 'mean' = mean over pairs")
        heads = [f"{BINS[i]:g}-{BINS[i + 1]:g}" for i in range(len(BINS) - 1)]
        print("| source | " + " | ".join(heads) + " | mean |")
        print("|---|" + "---:|" * (len(heads) + 1))
        count = next(iter(per.values()))[1]
        print("| pixels | " + " | ".join(f"{int(c)}" for c in count) + " | |")
        result[kind] = {}
        for m in METHODS:
            if m not in per:
                continue
            s, c = per[m]
            cells = [f"{x:.2f}" if n > 0 else "–" for x, n in zip(s / np.maximum(c, 1), c)]
            mean = float(np.mean(pair_means[kind][m]))
            print(f"| {m} | " + " | ".join(cells) + f" | {mean:.2f} |")
            result[kind][m] = {"bins": (s / np.maximum(c, 1)).tolist(), "mean": mean}
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
