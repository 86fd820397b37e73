"""The motion prior's error in VO runs: prior vs ground-truth flow on rendered sequences.

Renders a short hand-held sequence (depth kept), runs the VO on it (DIS flow, motion prior
on, the default pipeline) at the given frame skips and records every prior the tracker
hands to the flow worker. Each prior is compared with the rendered keyframe→frame flow on
the 320×240 grid; per pair the script keeps what the residual training pairs need
(flownorm_vo.training_layers.StartErrors): the error's mean vector, its affine part
(2×2 gradient over the grid, per 100 px) and the RMS of the rest, plus the median EPE
and the median flow length. The result is written as JSON (the shipped
flownorm_vo/flow/prior_error.json comes from this script; docs/flow_network.md).

    nice -n 19 python scripts/measure_prior_error.py --frames 90 --skips 2 4 6 \
        --out flownorm_vo/flow/prior_error.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flownorm_vo.config import load_config
from flownorm_vo.flow import worker as worker_mod
from flownorm_vo.run import run_sequence
from flownorm_vo.synth import load_preset, render_sequence
from flownorm_vo.synth.flow import flow_from_depth
from flownorm_vo.synth.sequence import setup_sequence

GRID = (320, 240)


def error_stats(err: np.ndarray, valid: np.ndarray) -> dict[str, Any]:
    """Mean vector, affine gradient (per 100 grid px) and rest RMS of an (H, W, 2) error."""
    h, w = valid.shape
    ys, xs = np.mgrid[0:h, 0:w]
    x = (xs[valid] - 0.5 * (w - 1)) / 100.0
    y = (ys[valid] - 0.5 * (h - 1)) / 100.0
    A = np.stack((np.ones_like(x), x, y), 1)
    e = err[valid].astype(np.float64)
    coef, *_ = np.linalg.lstsq(A, e, rcond=None)  # (3, 2): mean, d/dx, d/dy
    rest = e - A @ coef
    return {"mean": coef[0].tolist(), "gradient": coef[1:].T.tolist(),
            "rest_rms": float(np.sqrt(np.mean(np.sum(rest**2, 1)))),
            "epe_median": float(np.median(np.linalg.norm(e, axis=1)))}


def main() -> int:
    """Render, run, compare; print a summary and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="handheld_room")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3])
    ap.add_argument("--skips", type=int, nargs="+", default=[2, 4, 6])
    ap.add_argument("--out", type=Path, default=Path("out/prior_error.json"))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    records: list[dict[str, Any]] = []
    calls: list[tuple[int, int, Any]] = []
    original = worker_mod.FlowWorker.submit

    def recording_submit(self: Any, frame_id: int, image: np.ndarray,
                         reference_id: int | None, prior: Any = None) -> Any:
        if prior is not None and reference_id is not None:
            calls.append((int(reference_id), int(frame_id), prior))
        return original(self, frame_id, image, reference_id, prior)

    worker_mod.FlowWorker.submit = recording_submit  # type: ignore[method-assign]
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            scfg = load_preset(args.preset)
            scfg.output.write_depth = True
            seq = Path(tmp) / f"seq{seed}"
            render_sequence(scfg, seq, frames=args.frames, seed=seed)
            setup = setup_sequence(scfg, args.frames, seed)
            w0, h0 = scfg.camera.width, scfg.camera.height
            sx, sy = GRID[0] / w0, GRID[1] / h0
            Kg = np.array([[setup.K[0, 0] * sx, 0, (setup.K[0, 2] + 0.5) * sx - 0.5],
                           [0, setup.K[1, 1] * sy, (setup.K[1, 2] + 0.5) * sy - 0.5],
                           [0, 0, 1]])

            def depth(i: int, seq: Path = seq) -> np.ndarray:
                d = np.load(seq / "depth" / f"{i:05d}.npy").astype(np.float32)
                return cv2.resize(d, GRID, interpolation=cv2.INTER_NEAREST)

            for skip in args.skips:
                calls.clear()
                cfg = load_config(None, [f"dataset.skip={skip}"])
                summary = run_sequence(seq, cfg, Path(tmp) / f"run{seed}_{skip}", progress=False)
                for host, target, prior in calls:
                    T = np.linalg.inv(setup.T_world_cam[target]) @ setup.T_world_cam[host]
                    gt, valid = flow_from_depth(depth(host), Kg, T, depth(target))
                    if valid.mean() < 0.2:
                        continue
                    err = prior.on_grid(*GRID) - gt
                    rec = {"seed": seed, "skip": skip, "host": host, "target": target,
                           "flow_median": float(np.median(np.linalg.norm(gt[valid], axis=1))),
                           **error_stats(err, valid)}
                    records.append(rec)
                print(f"seed {seed} skip {skip}: {len(calls)} priors, tracked "
                      f"{summary.get('frames_tracked')}/{summary.get('frames')}, "
                      f"{time.monotonic() - t0:.0f} s")
    worker_mod.FlowWorker.submit = original  # type: ignore[method-assign]
    epe = np.array([r["epe_median"] for r in records])
    mag = np.array([r["flow_median"] for r in records])
    print(f"{len(records)} pairs; prior median EPE (320x240 px): median {np.median(epe):.2f}, "
          f"90 % {np.quantile(epe, 0.9):.2f}, max {epe.max():.2f}; flow median "
          f"{np.median(mag):.1f} px")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "what": "motion-prior error (prior - GT flow) per VO keyframe->frame pair, 320x240 px",
        "command": "python scripts/measure_prior_error.py " + " ".join(
            [f"--preset {args.preset}", f"--frames {args.frames}",
             "--seeds " + " ".join(map(str, args.seeds)),
             "--skips " + " ".join(map(str, args.skips))]),
        "date": time.strftime("%Y-%m-%d"),
        "pairs": records}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
