"""The CLI as a user meets it: instant help, one-line errors, exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flownorm_vo.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "flownorm_vo.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_help_lists_commands() -> None:
    res = run_cli("--help")
    assert res.returncode == 0
    for command in ("demo", "synth", "info", "eval", "config"):
        assert command in res.stdout


def test_parser_imports_only_the_standard_library() -> None:
    code = (
        "import sys; import flownorm_vo.cli as c; c.build_parser(); "
        "heavy = [m for m in ('numpy', 'numba', 'torch', 'cv2', 'yaml') if m in sys.modules]; "
        "print(','.join(heavy))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    assert res.stdout.strip() == ""


def test_bad_override_is_one_line_exit_2() -> None:
    res = run_cli("config", "--set", "dataset.skip=fast")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1
    assert "dataset.skip" in lines[0] and "Traceback" not in res.stderr


def test_unknown_config_key_in_file(tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("datasett:\n  skip: 2\n")
    res = run_cli("config", "--config", str(cfg))
    assert res.returncode == 2
    assert str(cfg) in res.stderr and "datasett" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_config_prints_resolved_yaml(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "--set", "dataset.skip=5"]) == 0
    out = capsys.readouterr().out
    assert "skip: 5" in out


def test_config_reference_is_markdown(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "--reference"]) == 0
    out = capsys.readouterr().out
    assert "| `dataset.skip` | int | `1` |" in out


def test_flow_command_writes_flo_at_full_resolution(tmp_path: Path) -> None:
    import cv2
    import numpy as np

    from flownorm_vo.flow.flo import read_flo

    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.float32), (0, 0), 2)
    b = np.roll(a, 3, axis=1)  # content moves 3 px to the right
    cv2.imwrite(str(tmp_path / "a.png"), np.clip(a * 3 - 250, 0, 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), np.clip(b * 3 - 250, 0, 255).astype(np.uint8))
    out, png = tmp_path / "f.flo", tmp_path / "f.png"
    res = run_cli("flow", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", str(out),
                  "--source", "dis", "--png", str(png))
    assert res.returncode == 0, res.stderr
    flow = read_flo(out)
    assert flow.shape == (120, 160, 2)
    assert abs(float(np.median(flow[20:-20, 20:-20, 0])) - 3.0) < 0.5
    assert png.is_file()
    bad = run_cli("flow", str(tmp_path / "a.png"), str(tmp_path / "nope.png"), "--out", str(out))
    assert bad.returncode == 2 and "nope.png" in bad.stderr
