"""Component-wise precision diagnosis of the core against a rendered sequence's ground truth.

Runs :class:`~flownorm_vo.system.System` (deterministic) over a rendered sequence and
compares, against the renderer's truth:

* the per-frame trajectory (trajectory.txt's poses) and the keyframes — at insertion
  (tracked pose) and final (after every BA, at marginalisation for those that left) —
  as Sim(3)-aligned ATE;
* the inverse depth of every point when it is activated (immature filter) and after the
  BAs (at the end of the window's life), against the rendered depth at the host pixel:
  relative error after removing the host keyframe's own scale (median ratio), so the
  spread measures depth noise, the per-host scale measures drift;
* the keyframes' absolute brightness (A, B) against the truth (A = log t/t₀, B = 0 for a
  calibrated rendered sequence);
* the scale per keyframe: the ratio of the estimated to the true distance of consecutive
  keyframe centres, normalised by the global Sim(3) scale.

    PYTHONPATH=$PWD python scripts/diagnose_precision.py SEQ [--frames 150] [--skip 1]
        [--method dso] [--set mapping.ba_iterations=10 ...] [--json OUT.json]

The sequence must have ``groundtruth.txt``; point checks need ``depth/`` (render with
``output.write_depth: true``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _percentiles(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    q = np.percentile(x, [10, 50, 90])
    return {"n": int(x.size), "p10": float(q[0]), "median": float(q[1]), "p90": float(q[2]),
            "mad": float(np.median(np.abs(x - q[1])))}


def _errors(est_pos: np.ndarray, gt_pos: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-pose error (m) after the Sim(3) fit and its scale s (gt ≈ s·R·est + t)."""
    from flownorm_vo.evaluation.metrics import umeyama

    R, t, s = umeyama(est_pos, gt_pos, with_scale=True)
    return np.linalg.norm((s * (R @ est_pos.T)).T + t - gt_pos, axis=1), float(s)


def _ate(est_pos: np.ndarray, gt_pos: np.ndarray) -> tuple[float, float]:
    """Sim(3) ATE RMSE (m) and scale s."""
    err, s = _errors(est_pos, gt_pos)
    return float(np.sqrt(np.mean(err**2))), s


class Recorder:
    """Hooks on the mapper: activations, BA before/after; read after the run."""

    def __init__(self, system: Any) -> None:
        self.system = system
        self.activated: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self.ba: list[dict[str, Any]] = []
        self.insert_pose: dict[int, np.ndarray] = {}
        self.last_active: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        mapper = system.mapper
        activate, optimize, add_kf = mapper.activate, mapper.optimize, mapper.add_keyframe

        def rec_activate(newest: Any) -> int:
            before = {kf.frame_index: len(kf.active) for kf in mapper.window}
            n = activate(newest)
            for kf in mapper.window:
                a, n0 = kf.active, before.get(kf.frame_index, 0)
                if len(a) > n0:
                    self.activated.append((kf.frame_index, a.u[n0:].copy(), a.v[n0:].copy(),
                                           a.idepth[n0:].copy()))
            return n

        def rec_optimize(iterations: int | None = None) -> None:
            med = [np.median(kf.active.idepth) for kf in mapper.window if len(kf.active)]
            t0 = time.perf_counter()
            optimize(iterations)
            dt = time.perf_counter() - t0
            med2 = [np.median(kf.active.idepth) for kf in mapper.window if len(kf.active)]
            last = getattr(mapper.ba, "last", None)
            self.ba.append({"newest": mapper.window[-1].frame_index, "ms": dt * 1e3,
                            "its": (last.iterations, last.accepted,
                                    last.energy_start, last.energy_end) if last else None,
                            "window": [[kf.frame_index, len(kf.active), len(kf.immature)]
                                       for kf in mapper.window],
                            "median_idepth_before": float(np.median(med)) if med else math.nan,
                            "median_idepth_after": float(np.median(med2)) if med2 else math.nan})
            for kf in mapper.window:
                a = kf.active
                self.last_active[kf.frame_index] = (a.u.copy(), a.v.copy(), a.idepth.copy())

        def rec_add(kf: Any, exposure: float | None = None) -> list[Any]:
            self.insert_pose[kf.frame_index] = kf.T_world_cam.copy()
            return add_kf(kf, exposure)

        mapper.activate, mapper.optimize, mapper.add_keyframe = rec_activate, rec_optimize, rec_add


def _depth(root: Path, index: int) -> np.ndarray | None:
    p = root / "depth" / f"{index:05d}.npy"
    return np.load(p).astype(np.float64) if p.is_file() else None


def _idepth_errors(root: Path, sets: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]
                   ) -> dict[str, Any]:
    """Relative inverse-depth error per host after removing the host's scale (median)."""
    rel_all, scales = [], []
    for host, u, v, d in sets:
        z = _depth(root, host)
        if z is None or len(u) == 0:
            continue
        iu = np.clip(np.rint(u).astype(int), 0, z.shape[1] - 1)
        iv = np.clip(np.rint(v).astype(int), 0, z.shape[0] - 1)
        d_gt = 1.0 / z[iv, iu]
        ratio = d / d_gt  # = 1/s for a perfect point
        ok = np.isfinite(ratio) & (ratio > 0)
        if ok.sum() < 5:
            continue
        s = float(np.median(ratio[ok]))
        scales.append((host, s))
        rel_all.append(ratio[ok] / s - 1.0)
    if not rel_all:
        return {"n": 0}
    rel = np.concatenate(rel_all)
    out = _percentiles(np.abs(rel))
    out["frac_gt_5pct"] = float(np.mean(np.abs(rel) > 0.05))
    out["frac_gt_20pct"] = float(np.mean(np.abs(rel) > 0.2))
    out["rms_clip50"] = float(np.sqrt(np.mean(np.clip(rel, -0.5, 0.5) ** 2)))
    out["hist_edges"] = [-0.2, -0.1, -0.05, -0.02, -0.01, 0.0, 0.01, 0.02, 0.05, 0.1, 0.2]
    out["hist"] = np.histogram(np.clip(rel, -0.2, 0.2), bins=out["hist_edges"])[0].tolist()
    out["host_scale"] = scales
    return out


def diagnose(seq: Path, frames: int, skip: int, method: str, overrides: list[str],
             start: int = 0) -> dict[str, Any]:
    from flownorm_vo.config import load_config
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.run import make_flow_source
    from flownorm_vo.system import System
    from flownorm_vo.trajectory import read_tum

    cfg = load_config(None, [f"method={method}", "system.mode=deterministic", *overrides])
    ds = open_dataset(seq, DatasetOptions(start=start, skip=skip, max_frames=frames,
                                          prefetch=0))
    gt = read_tum(seq / "groundtruth.txt")
    gt_by_ts = {round(float(t), 6): T for t, T in zip(gt.timestamps, gt.T_world_cam)}
    flow_source = make_flow_source(cfg) if method != "dso" else None
    system = System(cfg, ds.K, ds.width, ds.height, flow_source=flow_source)
    rec = Recorder(system)
    exposure: dict[int, float] = {}
    t_run = time.perf_counter()
    resets = 0
    for r in ds:
        res = system.process(r.index, r.timestamp, r.image, r.exposure_ms)
        if r.exposure_ms is not None:
            exposure[r.index] = r.exposure_ms
        resets += int(res.status == "lost")
    system.finish()
    t_run = time.perf_counter() - t_run

    def gt_pose(ts: float) -> np.ndarray:
        return gt_by_ts[round(float(ts), 6)]

    out: dict[str, Any] = {"seq": str(seq), "frames": len(ds), "skip": skip, "method": method,
                           "overrides": overrides, "seconds": t_run, "losses": system.losses}
    shells = system.shells
    est = np.stack([s.T_world_cam[:3, 3] for s in shells])
    ref = np.stack([gt_pose(s.timestamp)[:3, 3] for s in shells])
    length = float(np.linalg.norm(np.diff(ref, axis=0), axis=1).sum())
    ate, _ = _ate(est, ref)
    err, _ = _errors(est, ref)
    thirds = [float(np.sqrt(np.mean(e**2)) * 1e3) for e in np.array_split(err, 3)]
    out["trajectory"] = {"n": len(shells), "ate_mm": ate * 1e3, "ate_pct": 100 * ate / length,
                         "length_m": length, "rmse_mm_by_third": thirds}
    kfs = system.keyframes_all
    kf_gt = np.stack([gt_pose(k.timestamp)[:3, 3] for k in kfs])
    kf_fin = np.stack([k.T_world_cam[:3, 3] for k in kfs])
    kf_ins = np.stack([rec.insert_pose[k.frame_index][:3, 3] for k in kfs])
    a_fin, s_fin = _ate(kf_fin, kf_gt)
    a_ins, _ = _ate(kf_ins, kf_gt)
    out["keyframes"] = {"n": len(kfs), "ate_final_mm": a_fin * 1e3, "ate_insert_mm": a_ins * 1e3}
    # scale per keyframe: estimated / true distance of consecutive keyframe centres
    d_est = np.linalg.norm(np.diff(kf_fin, axis=0), axis=1) * s_fin
    d_gt = np.linalg.norm(np.diff(kf_gt, axis=0), axis=1)
    ok = d_gt > 0.01
    ratio = np.where(ok, d_est / np.maximum(d_gt, 1e-9), np.nan)
    out["kf_step_scale"] = _percentiles(ratio)
    # windowed scale: 5-keyframe chords
    w = 5
    if len(kfs) > w:
        ce = np.linalg.norm(kf_fin[w:] - kf_fin[:-w], axis=1) * s_fin
        cg = np.linalg.norm(kf_gt[w:] - kf_gt[:-w], axis=1)
        okc = cg > 0.05
        out["kf_chord_scale"] = _percentiles(ce[okc] / cg[okc])
        out["kf_chord_scale_series"] = [
            [kfs[i].frame_index, kfs[i + w].frame_index, round(float(x), 3)]
            for i, x in enumerate(ce / np.maximum(cg, 1e-9))]
    out["ba_depth_ratio"] = [[int(k), round(float(r), 4)] for k, r in
                             getattr(system.mapper, "depth_ratios", [])]
    # tracking scale: estimated / true path length over 10-frame windows
    st = np.linalg.norm(est[10:] - est[:-10], axis=1) * _ate(est, ref)[1]
    gt10 = np.linalg.norm(ref[10:] - ref[:-10], axis=1)
    out["track_scale_series"] = [[shells[i].frame_index, round(float(a / b), 3)]
                                 for i, (a, b) in enumerate(zip(st, gt10)) if b > 0.02][::5]
    # brightness
    if exposure:
        e0 = exposure[kfs[0].frame_index]
        dA = np.array([k.affine[0] - math.log(exposure[k.frame_index] / e0) for k in kfs])
        B = np.array([k.affine[1] for k in kfs])
        out["affine"] = {"A_err": _percentiles(dA), "B": _percentiles(B)}
    out["idepth_at_activation"] = _idepth_errors(seq, rec.activated)
    out["idepth_after_ba"] = _idepth_errors(
        seq, [(h, *rec.last_active[h]) for h in rec.last_active])
    out["ba"] = {"n": len(rec.ba), "ms": _percentiles(np.array([b["ms"] for b in rec.ba])),
                 "median_idepth_ratio": _percentiles(np.array(
                     [b["median_idepth_after"] / b["median_idepth_before"] for b in rec.ba]))}
    out["ba_windows"] = [[b["newest"], b["window"]] for b in rec.ba]
    its = np.array([b["its"][:2] for b in rec.ba if b["its"]])
    if its.size:
        out["ba"]["iterations_mean"] = float(its[:, 0].mean())
        out["ba"]["accepted_mean"] = float(its[:, 1].mean())
        out["ba"]["at_cap"] = float(np.mean(its[:, 0] >= its[:, 0].max()))
    out["activated_per_kf"] = _percentiles(np.array([len(a[1]) for a in rec.activated]))
    return out


def _brief(r: dict[str, Any]) -> str:
    t, k = r["trajectory"], r["keyframes"]
    ia, ib = r["idepth_at_activation"], r["idepth_after_ba"]
    lines = [
        f"{r['method']} skip {r['skip']} frames {r['frames']} ({r['seconds']:.0f} s, "
        f"losses {r['losses']})",
        f"  trajectory ATE {t['ate_mm']:.2f} mm ({t['ate_pct']:.3f} %), n={t['n']}; by third "
        + " / ".join(f"{x:.2f}" for x in t["rmse_mm_by_third"]) + " mm",
        f"  keyframes  ATE final {k['ate_final_mm']:.2f} mm, at insertion "
        f"{k['ate_insert_mm']:.2f} mm, n={k['n']}",
        f"  kf step scale {r['kf_step_scale'].get('p10', 0):.3f}/"
        f"{r['kf_step_scale'].get('median', 0):.3f}/{r['kf_step_scale'].get('p90', 0):.3f}",
    ]
    if "kf_chord_scale" in r:
        c = r["kf_chord_scale"]
        lines.append(f"  kf 5-chord scale p10/med/p90 {c['p10']:.3f}/{c['median']:.3f}/"
                     f"{c['p90']:.3f}")
    if "affine" in r:
        a = r["affine"]
        lines.append(f"  affine A−log(t/t0) med {a['A_err']['median']:.4f} mad "
                     f"{a['A_err']['mad']:.4f}; B med {a['B']['median']:.3f} "
                     f"p10/p90 {a['B']['p10']:.3f}/{a['B']['p90']:.3f}")
    for name, d in (("activation", ia), ("after BA", ib)):
        if d.get("n"):
            lines.append(f"  idepth rel err {name}: |e| med {d['median']:.4f} p90 {d['p90']:.4f}"
                         f" >5% {d['frac_gt_5pct']:.3f} >20% {d['frac_gt_20pct']:.3f} "
                         f"rms(clip) {d['rms_clip50']:.4f} n={d['n']}")
    if "iterations_mean" in r["ba"]:
        lines.append(f"  BA iterations mean {r['ba']['iterations_mean']:.2f}, accepted "
                     f"{r['ba']['accepted_mean']:.2f}, at the cap {r['ba']['at_cap']:.2f}")
    lines.append(f"  BA n={r['ba']['n']} median {r['ba']['ms'].get('median', 0):.0f} ms; "
                 f"activated/kf median {r['activated_per_kf'].get('median', 0):.0f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seq", type=Path)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--skip", type=int, default=1)
    ap.add_argument("--method", default="dso")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    r = diagnose(a.seq, a.frames, a.skip, a.method, a.overrides, a.start)
    print(_brief(r))
    if a.json:
        a.json.write_text(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
