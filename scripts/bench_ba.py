"""Benchmark the window BA: kernel timings on a synthetic window, and ATE with / without BA.

    python scripts/bench_ba.py kernels [--frames 7 --points 2000]
    python scripts/bench_ba.py ate SEQ [SEQ ...] [--skip 1 4] [--method dso]
    python scripts/bench_ba.py ablate SEQ [SEQ ...] [--skip 1 4] [--method dso]

``kernels`` renders a textured plane from F keyframes (640×480), perturbs poses and inverse
depths and times one LM iteration (linearise + Schur + solve + back-substitution) and a
whole per-keyframe optimisation (``WindowBA.optimize``: build, thresholds, ≤ 6 iterations,
outliers, write-back) after a warm-up call. ``ate`` runs the VO on rendered sequences with
``mapping.bundle_adjustment`` on and off and prints ATE (Sim3, % of length) and the BA time
per keyframe measured in the run. ``ablate`` runs them with the BA on and point
marginalisation (``mapping.ba_marginalize_points``) / first-estimate Jacobians
(``mapping.ba_fej``) on and off. ``kernels`` also times a window with a marginalisation
prior (FEJ on and off) and one ``marginalize_points`` call.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from types import SimpleNamespace

import numpy as np

from flownorm_vo.backend.optimizer import WindowBA, apply_step, solve_step
from flownorm_vo.backend.window import BASettings, build_window, linearize
from flownorm_vo.config import MappingConfig
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.geometry.lie import se3_exp

W, H = 640, 480
K = np.array([[480.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])


def _render(T_world_cam: np.ndarray) -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones_like(x)], -1)
    dw = d @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    s = (3.0 - o[2]) / dw[..., 2]
    X, Y = o[0] + s * dw[..., 0], o[1] + s * dw[..., 1]
    img = (120 + 50 * np.sin(9.1 * X + 0.4) * np.cos(8.7 * Y - 0.3)
           + 30 * np.sin(23.0 * X - 17.0 * Y) + 20 * np.cos(19.0 * Y + 13.0 * X))
    return img.astype(np.float32)


def make_window(F: int, n_points: int, seed: int = 0) -> list[SimpleNamespace]:
    from flownorm_vo.state import ActivePoints

    rng = np.random.default_rng(seed)
    kfs = []
    per = n_points // F
    for f in range(F):
        xi = np.zeros(6)
        xi[0] = 0.05 * f
        xi[3:] = rng.normal(0, 0.01, 3)
        T = se3_exp(xi)
        u = rng.integers(40, W - 40, per).astype(np.float64)
        v = rng.integers(40, H - 40, per).astype(np.float64)
        d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        idepth = (d @ T[:3, :3].T)[:, 2] / (3.0 - T[2, 3])
        idepth *= rng.uniform(0.97, 1.03, per)
        kfs.append(SimpleNamespace(frame_index=f, T_world_cam=T, affine=np.zeros(2),
                                   pyramid=Pyramid(_render(T), K),
                                   active=ActivePoints(u, v, idepth)))
    for kf in kfs[1:]:
        kf.T_world_cam = kf.T_world_cam @ se3_exp(rng.normal(0, 0.002, 6))
    return kfs


def bench_kernels(F: int, n_points: int, repeat: int) -> None:
    s = BASettings()
    prior = (s.affine_prior_a, s.affine_prior_b)
    kfs = make_window(F, n_points)
    prob, _ = build_window(kfs, K)
    lin = linearize(prob, s.huber, True, affine_prior=prior)  # warm-up (numba cache)
    x_F, x_d = solve_step(prob, lin, 1e-2, prior)
    t_lin, t_solve = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        lin = linearize(prob, s.huber, True, affine_prior=prior)
        t1 = time.perf_counter()
        x_F, x_d = solve_step(prob, lin, 1e-2, prior)
        apply_step(prob, x_F, x_d)
        t2 = time.perf_counter()
        t_lin.append(t1 - t0)
        t_solve.append(t2 - t1)
    n_res = int((lin.state == 3).sum())
    print(f"window {F} KFs x {prob.n_points} points, {n_res} IN residuals "
          f"({8 * n_res} pattern pixels)")
    print(f"one iteration: {1e3 * np.median(np.add(t_lin, t_solve)):.1f} ms "
          f"(linearise {1e3 * np.median(t_lin):.1f}, Schur+solve+backsub "
          f"{1e3 * np.median(t_solve):.1f}; median of {repeat})")
    totals, its = [], []
    for r in range(max(3, repeat // 3)):
        kfs = make_window(F, n_points, seed=r)
        ba = WindowBA(MappingConfig(), K)
        t0 = time.perf_counter()
        res = ba.optimize(kfs)
        totals.append(time.perf_counter() - t0)
        its.append(res.iterations)
    print(f"whole optimisation per keyframe: {1e3 * np.median(totals):.1f} ms median "
          f"(max {1e3 * np.max(totals):.1f}), iterations {its}; last rmse "
          f"{res.rmse_start:.2f} -> {res.rmse_end:.2f}")
    bench_with_prior(F, n_points, repeat)


def bench_with_prior(F: int, n_points: int, repeat: int) -> None:
    """The same window with a marginalisation prior: F + 1 keyframes optimised, the first
    marginalised, a quarter of the points of the next leaving (``marginalize_points``), the
    frames moved a little, then the F-keyframe window optimised (FEJ on and off)."""
    per = n_points // F
    for fej in (True, False):
        totals, its, t_pts, n_pts = [], [], [], []
        for r in range(max(3, repeat // 3)):
            kfs = make_window(F + 1, per * (F + 1), seed=100 + r)
            ba = WindowBA(MappingConfig(ba_fej=fej), K)
            ba.optimize(kfs)
            ba.marginalize_frame(kfs, kfs[0])
            window = kfs[1:]
            host = window[0]
            mask = np.zeros(len(host.active), bool)
            mask[: len(mask) // 4] = True
            t0 = time.perf_counter()
            out = ba.marginalize_points(window, {host.frame_index: mask})
            t_pts.append(time.perf_counter() - t0)
            n_pts.append(int(out[host.frame_index].sum()))
            keep = ~mask
            a = host.active
            a.u, a.v, a.idepth = a.u[keep], a.v[keep], a.idepth[keep]
            rng = np.random.default_rng(r)
            for kf in window[1:]:
                kf.T_world_cam = kf.T_world_cam @ se3_exp(rng.normal(0, 0.002, 6))
            t0 = time.perf_counter()
            res = ba.optimize(window)
            totals.append(time.perf_counter() - t0)
            its.append(res.iterations)
        print(f"with prior on {ba.prior.n_frames} frames, ba_fej={fej}: whole optimisation "
              f"{1e3 * np.median(totals):.1f} ms median (max {1e3 * np.max(totals):.1f}), "
              f"iterations {its}; marginalize_points of {n_pts} points "
              f"{1e3 * np.median(t_pts):.1f} ms median")


def bench_ate(seqs: list[str], skips: list[int], method: str) -> None:
    from flownorm_vo.backend import optimizer as opt
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence

    times: list[float] = []
    orig = opt.WindowBA.optimize

    def timed(self, window):
        t0 = time.perf_counter()
        out = orig(self, window)
        times.append(time.perf_counter() - t0)
        return out

    opt.WindowBA.optimize = timed
    print(f"{'sequence':28s} skip  ATE% noBA   ATE% BA   change   BA ms/KF (median, max)")
    for seq in seqs:
        for skip in skips:
            row = []
            for ba in (False, True):
                times.clear()
                cfg = load_config(None, [f"method={method}", f"dataset.skip={skip}",
                                         f"mapping.bundle_adjustment={str(ba).lower()}"])
                with tempfile.TemporaryDirectory() as out:
                    summ = run_sequence(seq, cfg, out, progress=False)
                m = summ.get("metrics", {})
                row.append(float(m.get("ate_percent", float("nan"))))
            t = np.array(times[1:] or [np.nan]) * 1e3  # first call includes numba load
            print(f"{seq[-28:]:28s} {skip:4d}  {row[0]:8.2f}  {row[1]:8.2f}  "
                  f"{100 * (row[1] / row[0] - 1):+6.0f} %   {np.median(t):6.1f}, {t.max():6.1f}")
    opt.WindowBA.optimize = orig


#: ``ablate`` variants: (label, mapping overrides)
VARIANTS = [
    ("points+fej", []),
    ("points", ["mapping.ba_fej=false"]),
    ("fej", ["mapping.ba_marginalize_points=false"]),
    ("neither", ["mapping.ba_marginalize_points=false", "mapping.ba_fej=false"]),
]


def bench_ablate(seqs: list[str], skips: list[int], method: str) -> None:
    """ATE and BA ms per keyframe with point marginalisation / FEJ on and off (BA on)."""
    from flownorm_vo.backend import optimizer as opt
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence

    times: dict[str, list[float]] = {"optimize": [], "marginalize_points": []}
    origs = {name: getattr(opt.WindowBA, name) for name in times}

    def wrap(name):
        def timed(self, *a, **k):
            t0 = time.perf_counter()
            out = origs[name](self, *a, **k)
            times[name].append(time.perf_counter() - t0)
            return out
        return timed

    for name in times:
        setattr(opt.WindowBA, name, wrap(name))
    print(f"{'sequence':24s} skip  {'variant':11s} ATE %   losses  BA ms/KF (median, max)  "
          f"pt-marg ms (median)")
    try:
        for seq in seqs:
            for skip in skips:
                for label, ov in VARIANTS:
                    for v in times.values():
                        v.clear()
                    cfg = load_config(None, [f"method={method}", f"dataset.skip={skip}", *ov])
                    with tempfile.TemporaryDirectory() as out:
                        summ = run_sequence(seq, cfg, out, progress=False)
                    ate = float(summ.get("metrics", {}).get("ate_percent", float("nan")))
                    t = np.array(times["optimize"][1:] or [np.nan]) * 1e3
                    tm = np.array(times["marginalize_points"][1:] or [np.nan]) * 1e3
                    print(f"{seq[-24:]:24s} {skip:4d}  {label:11s} {ate:6.3f}  "
                          f"{summ.get('losses', 0):6d}  {np.median(t):7.1f}, {t.max():7.1f}"
                          f"        {np.median(tm):6.1f}")
    finally:
        for name, f in origs.items():
            setattr(opt.WindowBA, name, f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("kernels")
    k.add_argument("--frames", type=int, default=7)
    k.add_argument("--points", type=int, default=2000)
    k.add_argument("--repeat", type=int, default=9)
    a = sub.add_parser("ate")
    a.add_argument("seqs", nargs="+")
    a.add_argument("--skip", type=int, nargs="+", default=[1, 4])
    a.add_argument("--method", default="dso")
    b = sub.add_parser("ablate")
    b.add_argument("seqs", nargs="+")
    b.add_argument("--skip", type=int, nargs="+", default=[1, 4])
    b.add_argument("--method", default="dso")
    args = ap.parse_args()
    if args.cmd == "kernels":
        bench_kernels(args.frames, args.points, args.repeat)
    elif args.cmd == "ablate":
        bench_ablate(args.seqs, args.skip, args.method)
    else:
        bench_ate(args.seqs, args.skip, args.method)


if __name__ == "__main__":
    main()
