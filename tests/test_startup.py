"""The first frames after initialisation (issue #13, docs/precision.md finding 5).

The initialiser's second keyframe carries its photometric refinement's pose (levels 2–0,
8 iterations each); the frames tracked against it, until the third keyframe's BA, kept
its error. On p2-sideways of the precision sweep (640×480, 0.25 m/s, 8 mm per frame)
that was 5 mm on frame 11 and the first 34 tracked frames had an RMSE of 2.41 mm against
the truth. The window BA over the two keyframes before the first frame is tracked (DSO
does it too) takes them to 0.96 mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

SPEC = Path(__file__).resolve().parents[1] / "configs" / "experiments" / "precision_sweep.yaml"


def render_sweep_start(out: Path, name: str, frames: int) -> Path:
    """The first ``frames`` frames of a precision-sweep sequence (same images)."""
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    spec = yaml.safe_load(SPEC.read_text())
    ds = next(d for d in spec["datasets"] if d["name"] == name)
    cfg = config_from_dict({**ds["render"], "frames": frames}, base=load_preset(ds["preset"]))
    render_sequence(cfg, out, seed=ds["seed"])
    return out


def early_rmse(seq: Path, overrides: list[str]) -> tuple[float, int]:
    """Sim(3) RMSE (m) of every tracked frame's pose against the truth, and their count."""
    from flownorm_vo.config import load_config
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.evaluation.metrics import umeyama
    from flownorm_vo.system import System
    from flownorm_vo.trajectory import read_tum

    gt = read_tum(seq / "groundtruth.txt")
    cfg = load_config(None, ["method=dso", "system.mode=deterministic", *overrides])
    ds = open_dataset(seq, DatasetOptions(prefetch=0))
    system = System(cfg, ds.K, ds.width, ds.height)
    est, truth = [], []
    for r in ds:
        res = system.process(r.index, r.timestamp, r.image, r.exposure_ms)
        if system.initialized and res.T_world_cam is not None:
            est.append(res.T_world_cam[:3, 3])
            truth.append(gt.T_world_cam[r.index, :3, 3])
    system.finish()
    p, g = np.array(est), np.array(truth)
    R, t, s = umeyama(p, g, with_scale=True)
    return float(np.sqrt(np.mean(np.sum((s * p @ R.T + t - g) ** 2, axis=1)))), len(p)


def test_initial_window_ba_sharpens_the_first_frames(tmp_path: Path) -> None:
    """p2-sideways, frames 0–44, ``dso``: RMSE of the tracked frames below 1.5 mm
    (2.41 mm without the BA over the initialiser's keyframes). ~10 s."""
    seq = render_sweep_start(tmp_path / "p2", "p2-sideways", 45)
    rmse, n = early_rmse(seq, [])
    assert n >= 30
    assert rmse < 1.5e-3, f"RMSE of the first {n} tracked frames {rmse * 1e3:.2f} mm"
