"""Scale through a slow turn (issue #13, docs/precision.md finding 2).

The scripted ``slow_turn`` preset cruises at 0.6 m/s, slows to 0.1 m/s while turning at
30°/s for 3 s (frames 120–210), then speeds up again. Before the DSO window rules, the
keyframes whose view had turned away stayed in the window with no live point, the BA
rested on the two newest keyframes (1–2 cm baseline) and the scale stepped by 4.6 %
across the turn (ratio 1.0459 below); with them it holds to 0.45 % (1.0045), as DSO C++
does on this sequence.

Needs the scripted-trajectory renderer and its ``slow_turn`` preset (branch
``precbench``, issue #13 deliverable 2). The two ratios were measured with that renderer's
sequence (seed 11) and the code before / after the change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

#: frames whose Sim(3) scale against the truth is compared: cruising before the slow
#: turn, and after it once the camera moves again
BEFORE = (60, 150)
AFTER = (215, 260)


def scale_ratio_across_turn(run_dir: Path, seq_dir: Path) -> float:
    """Sim(3) scale of trajectory.txt against the truth on AFTER over that on BEFORE."""
    from flownorm_vo.evaluation.metrics import umeyama
    from flownorm_vo.trajectory import read_tum

    est = read_tum(run_dir / "trajectory.txt")
    gt = read_tum(seq_dir / "groundtruth.txt")
    idx = np.array([int(np.argmin(np.abs(gt.timestamps - t))) for t in est.timestamps])
    p_est, p_gt = est.T_world_cam[:, :3, 3], gt.T_world_cam[idx, :3, 3]

    def scale(lo: int, hi: int) -> float:
        m = (idx >= lo) & (idx <= hi)
        assert m.sum() >= 20, f"only {m.sum()} tracked frames in {lo}..{hi}"
        return float(umeyama(p_est[m], p_gt[m], with_scale=True)[2])

    return scale(*AFTER) / scale(*BEFORE)


@pytest.mark.slow
def test_scale_holds_through_a_slow_turn(tmp_path: Path) -> None:
    """640×480 slow_turn (seed 11), frames 0–259, ``dso``: no loss, the scale after the
    turn within 2 % of the scale before it, and summary.json's BA scale drift within 2 %.
    ~2 min on a loaded 2-core machine (render ~50 s, run ~60 s)."""
    from flownorm_vo.config import load_config
    from flownorm_vo.run import run_sequence
    from flownorm_vo.synth.config import load_preset
    from flownorm_vo.synth.sequence import render_sequence

    seq = tmp_path / "slow_turn"
    render_sequence(load_preset("slow_turn"), seq)
    cfg = load_config(None, ["method=dso", "system.mode=deterministic", "dataset.end=260",
                             "output.save_points=false"])
    summary = run_sequence(seq, cfg, tmp_path / "run", progress=False)
    assert summary["losses"] == 0
    ratio = scale_ratio_across_turn(tmp_path / "run", seq)
    assert abs(ratio - 1.0) < 0.02, ratio
    drift = json.loads((tmp_path / "run" / "summary.json").read_text())["scale_drift"]
    assert 0.98 < drift["cumulative_min"] <= drift["cumulative_max"] < 1.02, drift
