"""The first frames after initialisation (issue #13, docs/precision.md finding 5).

The initialiser's second keyframe carries its photometric refinement's pose (levels 2–0,
8 iterations each); the frames tracked against it, until the third keyframe's BA, kept
its error. On p2-sideways of the precision sweep (640×480, 0.25 m/s, 8 mm per frame)
that was 5 mm on frame 11 and the first 35 tracked frames had an RMSE of 2.76 mm against
the truth. The window BA over the two keyframes before the first frame is tracked (DSO
does it too) takes them to 0.89 mm (both through `run_sequence`, the CLI's path).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

SPEC = Path(__file__).resolve().parents[1] / "configs" / "experiments" / "precision_sweep.yaml"


def render_sweep_start(out: Path, name: str, frames: int) -> Path:
    """The first ``frames`` frames of a precision-sweep sequence, rendered as the sweep
    renders it (same images), into ``out/datasets``."""
    from flownorm_vo.experiments.grid import _render_dataset
    from flownorm_vo.experiments.spec import load_spec

    entry = next(d for d in load_spec(SPEC).spec.datasets if d.name == name)
    return _render_dataset(dataclasses.replace(entry, frames=frames), out, False).path


def early_rmse(seq: Path, out: Path, overrides: list[str]) -> tuple[float, int]:
    """Sim(3) ATE RMSE (m) of every tracked frame's pose against the truth, and their
    count: a deterministic ``dso`` run through :func:`~flownorm_vo.run.run_sequence`."""
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence

    cfg = load_config(None, ["method=dso", "system.mode=deterministic", *overrides])
    metrics = run_sequence(seq, cfg, out, progress=False)["metrics"]
    return metrics["ate_rmse"], metrics["ate_matched"]


def test_initial_window_ba_sharpens_the_first_frames(tmp_path: Path) -> None:
    """p2-sideways, frames 0–44, ``dso``: RMSE of the tracked frames below 1.5 mm
    (2.76 mm without the BA over the initialiser's keyframes). ~10 s."""
    seq = render_sweep_start(tmp_path / "p2", "p2-sideways", 45)
    rmse, n = early_rmse(seq, tmp_path / "run", [])
    assert n >= 30
    assert rmse < 1.5e-3, f"RMSE of the first {n} tracked frames {rmse * 1e3:.2f} mm"
