"""Evaluation plots: Sim(3) alignment for plotting, PNGs written and non-trivial, the
``eval --plots`` CLI path, and height-coloured points.ply."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.evaluation.plots import (
    ERROR_PNG,
    TRAJECTORY_PNG,
    align_trajectories,
    plot_run,
    write_eval_plots,
)
from flownorm_vo.geometry.lie import so3_exp
from flownorm_vo.output.files import height_colors, read_ply, write_ply
from flownorm_vo.trajectory import Trajectory, write_tum

pytest.importorskip("matplotlib")


def _gt_and_estimate(seed: int = 0, n: int = 60) -> tuple[Trajectory, Trajectory, float]:
    """A curved GT path and an estimate = a known similarity of it plus small noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    pos = np.stack([np.cos(t), 0.2 * np.sin(2 * t), np.sin(t) * 1.5], axis=1)
    T_gt = np.tile(np.eye(4), (n, 1, 1))
    T_gt[:, :3, 3] = pos
    s_true = 0.37
    R = so3_exp(np.array([0.3, -0.5, 0.2]))
    T_est = T_gt.copy()
    # est = S⁻¹(gt) so that the fit est → gt recovers scale s_true
    T_est[:, :3, 3] = ((pos - np.array([1.0, 2.0, -0.5])) @ R) / s_true
    T_est[:, :3, 3] += rng.normal(0.0, 1e-3, size=(n, 3))
    return Trajectory(t.copy(), T_gt), Trajectory(t.copy(), T_est), s_true


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_alignment_recovers_the_similarity() -> None:
    gt, est, s_true = _gt_and_estimate()
    a = align_trajectories(est, gt, align="sim3", max_diff=1e-3)
    assert a.s == pytest.approx(s_true, rel=1e-2)
    assert len(a.errors) == len(gt)
    assert a.rmse < 5e-3
    np.testing.assert_allclose(a.p_est, a.p_gt, atol=2e-2)
    # without scale the fit cannot close the gap
    assert align_trajectories(est, gt, align="se3").rmse > 0.1


def test_alignment_needs_three_associated_poses() -> None:
    gt, est, _ = _gt_and_estimate(n=10)
    shifted = Trajectory(est.timestamps + 100.0, est.T_world_cam)
    with pytest.raises(ValueError, match="associate"):
        align_trajectories(shifted, gt)


def test_eval_plots_are_written_and_non_trivial(tmp_path: Path) -> None:
    gt, est, _ = _gt_and_estimate()
    paths = write_eval_plots(est, gt, tmp_path / "plots", title="synthetic")
    assert [p.name for p in paths] == [TRAJECTORY_PNG, ERROR_PNG]
    import matplotlib.image as mpimg

    for p in paths:
        w, h = _png_size(p)
        assert w >= 600 and h >= 300
        img = mpimg.imread(p)[..., :3]
        # drawn content: many distinct colours and a good share of non-white pixels
        assert np.mean(np.any(img < 0.9, axis=2)) > 0.02
        assert len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)) > 50
    # the estimate colour (#1f6fd1) is drawn in the trajectory figure
    img = (mpimg.imread(paths[0])[..., :3] * 255).astype(int)
    blue = np.all(np.abs(img - np.array([0x1F, 0x6F, 0xD1])) < 30, axis=2)
    assert blue.sum() > 200


def test_eval_cli_writes_plots(tmp_path: Path) -> None:
    gt, est, _ = _gt_and_estimate()
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "trajectory.txt", est)
    write_tum(tmp_path / "gt.txt", gt)
    res = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "eval", str(run), "--gt",
                          str(tmp_path / "gt.txt")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (run / TRAJECTORY_PNG).stat().st_size > 10_000
    assert (run / ERROR_PNG).stat().st_size > 5_000
    other = tmp_path / "elsewhere"
    res = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "eval",
                          str(run / "trajectory.txt"), "--gt", str(tmp_path / "gt.txt"),
                          "--plots", str(other)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in other.iterdir()) == sorted([ERROR_PNG, TRAJECTORY_PNG])


def test_height_colours_span_the_palette() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(500, 3))
    pts[:, 1] = np.linspace(2.0, -2.0, 500)  # y down: the last point is the highest
    c = height_colors(pts)
    assert c.shape == (500, 3) and c.dtype == np.uint8
    assert c[0, 2] > c[0, 0]  # low → blue
    assert c[-1, 0] > c[-1, 2]  # high → red
    assert height_colors(np.zeros((0, 3))).shape == (0, 3)


def test_ply_roundtrip_with_colours(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    write_ply(tmp_path / "p.ply", pts, height_colors(pts))
    back, cols = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(cols, height_colors(pts))
    header = (tmp_path / "p.ply").read_bytes().split(b"end_header")[0].decode()
    assert "property uchar red" in header


def test_run_folder_points_are_coloured_and_plotted(tmp_path: Path) -> None:
    from flownorm_vo.output.base import KeyframeRecord
    from flownorm_vo.output.files import RunFolderSink

    gt, est, _ = _gt_and_estimate(n=20)
    sink = RunFolderSink(tmp_path)
    kfs = [KeyframeRecord(i, float(est.timestamps[i]), est.T_world_cam[i]) for i in (0, 10)]
    pts = np.random.default_rng(3).normal(size=(300, 3))
    pts[5] = np.nan  # a non-finite point is dropped, not written
    sink.on_keyframes(kfs, pts, final=True)
    sink.close("finished")
    write_tum(tmp_path / "trajectory.txt", est)
    back, cols = read_ply(tmp_path / "points.ply")
    assert back.shape == (299, 3) and cols is not None
    assert len(np.unique(cols, axis=0)) > 10
    out = plot_run(tmp_path, gt=gt)
    assert out.name == "run_overview.png" and out.stat().st_size > 10_000


_NO_MATPLOTLIB = (
    "import sys; sys.modules['matplotlib'] = None; "
    "from flownorm_vo.cli import main; sys.exit(main(sys.argv[1:]))"
)


def test_missing_matplotlib_is_one_line_or_a_warning(tmp_path: Path) -> None:
    gt, est, _ = _gt_and_estimate()
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "trajectory.txt", est)
    write_tum(tmp_path / "gt.txt", gt)
    base = [sys.executable, "-c", _NO_MATPLOTLIB, "eval", str(run), "--gt",
            str(tmp_path / "gt.txt")]
    res = subprocess.run([*base, "--plots", str(tmp_path / "p")], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "matplotlib" in lines[0] and "Traceback" not in res.stderr
    res = subprocess.run(base, capture_output=True, text=True, timeout=120)  # default: warn
    assert res.returncode == 0
    assert "warning" in res.stderr and "matplotlib" in res.stderr
    assert "ate_rmse" in res.stdout
