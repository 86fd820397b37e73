"""The built-in demo: render a sequence with ground truth, run the VO on it, score it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flownorm_vo.config import Config


def run_demo(
    out: Path,
    cfg: Config,
    preset: str = "handheld_room",
    frames: int | None = None,
    seed: int = 0,
    progress: bool = True,
    extra_sinks: list[Any] | None = None,
) -> dict[str, Any]:
    """Render ``preset`` into ``out/sequence`` (reused when already there), run into
    ``out/run`` and return the headline numbers."""
    from flownorm_vo.backend.warmup import start_backend_warmup
    from flownorm_vo.run import run_sequence
    from flownorm_vo.synth import load_preset, render_sequence

    start_backend_warmup(cfg)  # cold cache: BA kernels compile while the demo renders
    seq = out / "sequence"
    marker = seq / "info.json"
    if not marker.is_file():
        render_sequence(load_preset(preset), seq, frames=frames, seed=seed)
    summary = run_sequence(seq, cfg, out / "run", progress=progress, extra_sinks=extra_sinks)
    metrics = summary.get("metrics", {})
    return {
        "sequence": str(seq),
        "results": str(out / "run"),
        "method": cfg.method,
        "frames": summary.get("frames"),
        "frames_tracked": summary.get("frames_tracked"),
        "keyframes": summary.get("keyframes"),
        "losses": summary.get("losses"),
        "fps": summary.get("fps"),
        "ate_rmse": metrics.get("ate_rmse"),
        "ate_percent_of_length": metrics.get("ate_percent"),
        "e_align": metrics.get("e_align"),
    }
