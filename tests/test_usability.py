"""The rough edges a new user hits (issue #15): messages, defaults, run folder, eval, timing."""

from __future__ import annotations

import io
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flownorm_vo.cli import RUN_DEFAULTS, preset_names
from flownorm_vo.config import Config, config_reference, load_config


def run_cli(*args: str, env: dict[str, str] | None = None,
            timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flownorm_vo.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


def one_error_line(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines()  # a cold cache's compile notice
             if not ln.startswith("flownorm-vo: compiling the numba kernels")]
    assert len(lines) == 1, res.stderr
    return lines[0]


def test_every_config_key_has_a_meaning() -> None:
    missing = [key for key, _, _, text in config_reference(Config) if not text.strip()]
    assert missing == []


def test_flag_error_names_the_flag_not_set(tmp_path: Path) -> None:
    line = one_error_line(run_cli("run", str(tmp_path), "--skip", "0"))
    assert "(from --skip)" in line and "--set" not in line
    line = one_error_line(run_cli("run", str(tmp_path), "--max-frames", "0"))
    assert "(from --max-frames)" in line


def test_unknown_key_did_you_mean() -> None:
    line = one_error_line(run_cli("config", "--set", "mapping.ba_iteration=3"))
    assert "did you mean 'mapping.ba_iterations'?" in line


def test_exponent_without_dot_is_a_number(tmp_path: Path) -> None:
    cfg = load_config(None, ["mapping.ba_affine_prior_a=1e12"])
    assert cfg.mapping.ba_affine_prior_a == 1e12
    f = tmp_path / "c.yaml"
    f.write_text("mapping:\n  ba_affine_prior_b: 2E5\n")
    assert load_config(f).mapping.ba_affine_prior_b == 2e5


def test_list_key_given_a_scalar_shows_the_list_form() -> None:
    line = one_error_line(run_cli("config", "--set", "tracker.max_iterations=20"))
    assert "list of int" in line and "[20, 20]" in line


def test_yaml_errors_carry_the_line(tmp_path: Path) -> None:
    bad_syntax = tmp_path / "a.yaml"
    bad_syntax.write_text("method: dso\ndataset:\n  skip: [1\n")
    assert f"{bad_syntax}:" in one_error_line(run_cli("config", "--config", str(bad_syntax)))
    bad_value = tmp_path / "b.yaml"
    bad_value.write_text("method: dso\ndataset:\n  start: 0\n  skip: 0\n")
    line = one_error_line(run_cli("config", "--config", str(bad_value)))
    assert f"(from {bad_value}:4)" in line
    unknown = tmp_path / "c.yaml"
    unknown.write_text("method: dso\ntracker:\n  huber_treshold: 3\n")
    line = one_error_line(run_cli("config", "--config", str(unknown)))
    assert f"{unknown}:3" in line and "did you mean 'tracker.huber_threshold'" in line


def test_out_is_not_created_for_a_missing_dataset(tmp_path: Path) -> None:
    out = tmp_path / "out"
    line = one_error_line(run_cli("run", str(tmp_path / "nowhere"), "--out", str(out)))
    assert "nowhere" in line
    assert not out.exists()


def test_run_help_shows_the_defaults() -> None:
    cfg = Config()
    assert RUN_DEFAULTS == {"method": cfg.method, "flow": cfg.flow.source,
                            "out": cfg.output.out_dir}
    text = " ".join(run_cli("run", "--help").stdout.split())
    for value in RUN_DEFAULTS.values():
        assert f"(default: {value}" in text or f", {value})" in text


def test_synth_help_lists_the_presets() -> None:
    names = preset_names()
    assert "handheld_room" in names and "tiny" in names
    text = run_cli("synth", "--help").stdout
    assert "presets: " + ", ".join(names) in " ".join(text.split())


def test_synth_write_depth_makes_oracle_flow_work(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    res = run_cli("synth", "--preset", "tiny", "--frames", "12", "--write-depth",
                  "--out", str(seq))
    assert res.returncode == 0, res.stderr
    assert len(list((seq / "depth").glob("*.npy"))) == 12
    res = run_cli("run", str(seq), "--flow", "oracle", "--out", str(tmp_path / "run"),
                  "--no-progress")
    assert res.returncode == 0, res.stderr


def test_rerun_spawn_without_display_is_one_quick_line(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    t0 = time.monotonic()
    res = run_cli("run", str(tmp_path), "--rerun", "spawn", "--out", str(tmp_path / "o"),
                  env=env)
    line = one_error_line(res)
    assert "needs a display" in line and "save:" in line
    assert time.monotonic() - t0 < 30  # no gRPC retry loop
    assert not (tmp_path / "o").exists()


def test_warnings_go_above_the_progress_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    from flownorm_vo.output.progress import ProgressSink, TqdmLogHandler

    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)
    root.addHandler(handler)
    try:
        sink = ProgressSink(total=3)
        sink.on_start({"frames_total": 3})
        assert handler not in root.handlers
        assert any(isinstance(h, TqdmLogHandler) for h in root.handlers)
        logging.getLogger("flownorm_vo.test").warning("something odd")
        sink.close("finished")
        assert handler in root.handlers
        assert not any(isinstance(h, TqdmLogHandler) for h in root.handlers)
    finally:
        root.removeHandler(handler)
    lines = err.getvalue().replace("\r", "\n").splitlines()
    assert "something odd" in lines  # a line of its own, not glued to the bar


@pytest.fixture(scope="module")
def short_run(small_sequence: Path, tmp_path_factory: pytest.TempPathFactory
              ) -> tuple[Path, subprocess.CompletedProcess[str]]:
    out = tmp_path_factory.mktemp("short") / "run"
    res = run_cli("run", str(small_sequence), "--out", str(out), "--max-frames", "30",
                  "--no-progress")
    assert res.returncode == 0, res.stderr
    return out, res


def test_run_prints_the_timing_table(short_run: tuple[Path, subprocess.CompletedProcess[str]]
                                     ) -> None:
    out, res = short_run
    lines = res.stdout.splitlines()
    header = next(i for i, ln in enumerate(lines) if ln.split()[:2] == ["stage", "ms/frame"])
    stages = {ln.split()[0]: ln.split()[1:] for ln in lines[header + 1:]
              if ln.split() and ln.split()[0] != "results"}
    for stage in ("pyramid", "track", "mapping", "frame"):
        assert stage in stages
    summary = json.loads((out / "summary.json").read_text())
    assert float(stages["frame"][1]) == pytest.approx(
        summary["timing_ms_per_frame"]["frame"], abs=0.06)
    assert int(stages["mapping"][2]) == summary["timing_frames"]["mapping"]


def test_eval_run_without_gt_uses_the_runs_ground_truth(
        short_run: tuple[Path, subprocess.CompletedProcess[str]], small_sequence: Path) -> None:
    out, _ = short_run
    assert (out / "groundtruth.txt").is_file()
    res = run_cli("eval", str(out))
    assert res.returncode == 0, res.stderr
    assert "ate_rmse" in res.stdout
    assert "warning" not in res.stderr


def test_eval_warns_about_another_sequences_ground_truth(
        short_run: tuple[Path, subprocess.CompletedProcess[str]], tmp_path: Path) -> None:
    from flownorm_vo.trajectory import Trajectory, read_tum, write_tum

    out, _ = short_run
    gt = read_tum(out / "groundtruth.txt")
    shifted = tmp_path / "other.txt"  # the same poses 0.7 of the run later: mostly no overlap
    span = gt.timestamps[-1] - gt.timestamps[0]
    write_tum(shifted, Trajectory(gt.timestamps + 0.7 * span, gt.T_world_cam))
    res = run_cli("eval", str(out), "--gt", str(shifted))
    assert "warning" in res.stderr and "ground truth of this sequence" in res.stderr
