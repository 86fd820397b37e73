"""The first frames after initialisation (issue #13, docs/precision.md finding 5).

The initialiser's second keyframe carries its photometric refinement's pose (levels 2–0,
8 iterations each); the frames tracked against it, until the third keyframe's BA, kept
its error. On p2-sideways of the precision sweep (640×480, 0.25 m/s, 8 mm per frame)
that was 5 mm on frame 11 and the first 34 tracked frames had an RMSE of 2.41 mm against
the truth. The window BA over the two keyframes before the first frame is tracked (DSO
does it too) takes them to 0.96 mm.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

SPEC = Path(__file__).resolve().parents[1] / "configs" / "experiments" / "precision_sweep.yaml"


def render_sweep_start(out: Path, name: str, frames: int) -> Path:
    """The first ``frames`` frames of a precision-sweep sequence, rendered as the sweep
    renders it (same images), into ``out/datasets``."""
    from flownorm_vo.experiments.grid import _render_dataset
    from flownorm_vo.experiments.spec import load_spec

    entry = next(d for d in load_spec(SPEC).spec.datasets if d.name == name)
    return _render_dataset(dataclasses.replace(entry, frames=frames), out, False).path


def early_rmse(seq: Path, overrides: list[str]) -> tuple[float, int]:
    """Sim(3) ATE RMSE (m) of every tracked frame's pose against the truth, and their count."""
    from flownorm_vo.config import load_config
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.evaluation.metrics import ate
    from flownorm_vo.system import System
    from flownorm_vo.trajectory import Trajectory, read_tum

    cfg = load_config(None, ["method=dso", "system.mode=deterministic", *overrides])
    ds = open_dataset(seq, DatasetOptions(prefetch=0))
    system = System(cfg, ds.K, ds.width, ds.height)
    stamps, poses = [], []
    for r in ds:
        res = system.process(r.index, r.timestamp, r.image, r.exposure_ms)
        if system.initialized and res.T_world_cam is not None:
            stamps.append(r.timestamp)
            poses.append(res.T_world_cam)
    system.finish()
    result = ate(Trajectory(np.array(stamps), np.array(poses)), read_tum(seq / "groundtruth.txt"))
    return result.rmse, result.n


def test_initial_window_ba_sharpens_the_first_frames(tmp_path: Path) -> None:
    """p2-sideways, frames 0–44, ``dso``: RMSE of the tracked frames below 1.5 mm
    (2.41 mm without the BA over the initialiser's keyframes). ~10 s."""
    seq = render_sweep_start(tmp_path / "p2", "p2-sideways", 45)
    rmse, n = early_rmse(seq, [])
    assert n >= 30
    assert rmse < 1.5e-3, f"RMSE of the first {n} tracked frames {rmse * 1e3:.2f} mm"
