"""Shared fixtures: small rendered sequences (rendered once per test session)."""

from __future__ import annotations

from pathlib import Path

import pytest

from flownorm_vo.jit_cache import reduce_compile_costs

reduce_compile_costs()  # as the CLI does: a cold test run compiles ~10 s less per process


def render_small_sequence(out: Path, seed: int = 2, frames: int = 90) -> Path:
    """A 320×240 hand-held sequence of the demo preset with depth maps (≈1.5 s)."""
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    cfg = config_from_dict(
        {"camera": {"width": 320, "height": 240}, "frames": frames,
         "output": {"write_depth": True}},
        base=load_preset("handheld_room"),
    )
    render_sequence(cfg, out, seed=seed)
    return out


@pytest.fixture(scope="session")
def small_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return render_small_sequence(tmp_path_factory.mktemp("seq") / "handheld_320", seed=2)
