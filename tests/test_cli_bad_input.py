"""Bad input end to end: every case is one clear line on stderr, exit code 2, no traceback.

The matrix runs the installed CLI (``python -m flownorm_vo.cli``) in a subprocess on
datasets broken in one way each, all derived from one small rendered sequence (320×240,
16 frames, rendered once per session). A corrupt image in the middle must stop the run at
that frame and leave the run folder usable: trajectory.txt up to that frame and a
summary.json saying status "failed", where (``stopped_at_frame``) and why (``error``).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

N_FRAMES = 16
BAD_FRAME = 10  # the corrupt image of the mid-run case


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``python -m flownorm_vo.cli ARGS`` with captured output."""
    return subprocess.run([sys.executable, "-m", "flownorm_vo.cli", *args], capture_output=True,
                          text=True, timeout=120)


COMPILE_NOTICE = "flownorm-vo: compiling the numba kernels on first use"


def assert_one_line_error(res: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit 2, exactly one stderr line starting ``flownorm-vo: error:`` holding every needle
    (besides the notice a cold numba cache prints when compiling starts)."""
    lines = [ln for ln in res.stderr.strip().splitlines()
             if not ln.startswith(COMPILE_NOTICE)]
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith("flownorm-vo: error: "), line
    for n in needles:
        assert n in line, (n, line)
    return line


@pytest.fixture(scope="session")
def base_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A healthy 320×240 rendered TUM-MonoVO sequence (with pcalib, vignette, exposures)."""
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    cfg = config_from_dict(
        {"camera": {"width": 320, "height": 240}, "frames": N_FRAMES,
         "output": {"write_depth": False, "flow_pairs": []}},
        base=load_preset("tiny"),
    )
    out = tmp_path_factory.mktemp("bad_input") / "base"
    render_sequence(cfg, out, seed=3)
    return out


def broken_copy(base: Path, tmp_path: Path, breaker: Callable[[Path], None]) -> Path:
    """Copy of ``base`` in tmp_path with ``breaker(root)`` applied."""
    root = tmp_path / "seq"
    shutil.copytree(base, root)
    breaker(root)
    return root


def _camera_bad_number(root: Path) -> None:
    lines = (root / "camera.txt").read_text().splitlines()
    lines[0] = "Pinhole 0.75 abc 0.5 0.5 0"
    (root / "camera.txt").write_text("\n".join(lines) + "\n")


def _pcalib_255(root: Path) -> None:
    (root / "pcalib.txt").write_text(" ".join(f"{v:.3f}" for v in np.linspace(0, 255, 255)))


def _vignette_wrong_size(root: Path) -> None:
    import cv2

    assert cv2.imwrite(str(root / "vignette.png"), np.full((60, 80), 255, np.uint8))


def _times_backwards(root: Path) -> None:
    lines = (root / "times.txt").read_text().splitlines()
    fid, _, exposure = lines[4].split()
    lines[4] = f"{fid} 0.010000 {exposure}"  # frame 4 before frame 3 (t = 0.1)
    (root / "times.txt").write_text("\n".join(lines) + "\n")


def _times_short(root: Path) -> None:
    lines = (root / "times.txt").read_text().splitlines()
    (root / "times.txt").write_text("\n".join(lines[:-2]) + "\n")


def _truncated_zip(root: Path) -> None:
    import zipfile

    archive = root / "images.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for p in sorted((root / "images").iterdir()):
            zf.write(p, f"images/{p.name}")
    shutil.rmtree(root / "images")
    data = archive.read_bytes()
    archive.write_bytes(data[: len(data) // 2])  # the central directory is gone


def _wrong_size_first_image(root: Path) -> None:
    import cv2

    assert cv2.imwrite(str(root / "images" / "00000.png"), np.zeros((100, 100), np.uint8))


# (case id, breaker, strings the error line must contain; "{root}" = the dataset folder)
DATASET_CASES: list[tuple[str, Callable[[Path], None], tuple[str, ...]]] = [
    ("camera-missing", lambda r: (r / "camera.txt").unlink(), ("camera.txt", "not found")),
    ("camera-garbled", lambda r: (r / "camera.txt").write_text("Pinhole 0.75\n"),
     ("camera.txt",)),
    ("camera-bad-number", _camera_bad_number, ("camera.txt", "abc")),
    ("pcalib-255-values", _pcalib_255, ("pcalib.txt:1", "256", "255")),
    ("vignette-wrong-size", _vignette_wrong_size, ("vignette.png", "80x60", "320x240")),
    ("times-backwards", _times_backwards, ("times.txt:5", "increase")),
    ("times-too-few-lines", _times_short, ("times.txt", "14 timestamps", "16 images")),
    ("zip-truncated", _truncated_zip, ("images.zip", "truncated")),
    ("first-image-wrong-size", _wrong_size_first_image, ("00000.png", "100x100", "320x240")),
]


@pytest.mark.parametrize(("breaker", "needles"), [c[1:] for c in DATASET_CASES],
                         ids=[c[0] for c in DATASET_CASES])
def test_broken_dataset_is_one_line(base_sequence: Path, tmp_path: Path,
                                    breaker: Callable[[Path], None],
                                    needles: tuple[str, ...]) -> None:
    root = broken_copy(base_sequence, tmp_path, breaker)
    res = run_cli("run", str(root), "--out", str(tmp_path / "out"), "--no-progress")
    assert_one_line_error(res, *needles)


def test_missing_folder(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_sequence"
    res = run_cli("run", str(missing), "--out", str(tmp_path / "out"), "--no-progress")
    assert_one_line_error(res, str(missing), "not found")


def test_empty_folder(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    res = run_cli("run", str(empty), "--out", str(tmp_path / "out"), "--no-progress")
    assert_one_line_error(res, str(empty), "unrecognised dataset layout")


def test_corrupt_image_mid_run_stops_there(base_sequence: Path, tmp_path: Path) -> None:
    """The run fails at the corrupt frame and keeps what it computed before it."""
    bad = f"{BAD_FRAME:05d}.png"

    def corrupt(root: Path) -> None:
        p = root / "images" / bad
        p.write_bytes(p.read_bytes()[:200])  # a truncated PNG

    root = broken_copy(base_sequence, tmp_path, corrupt)
    out = tmp_path / "out"
    res = run_cli("run", str(root), "--out", str(out), "--no-progress", "--method", "dso")
    assert_one_line_error(res, bad, "cannot decode")

    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert summary["stopped_at_frame"] == BAD_FRAME
    assert bad in summary["error"]
    assert summary["last_frame"] == BAD_FRAME - 1
    assert summary["frames"] == BAD_FRAME

    stamps = np.loadtxt(root / "times.txt")[:, 1]
    rows = np.loadtxt(out / "trajectory.txt", ndmin=2)
    assert rows.shape[0] >= 2, "frames before the corrupt one were tracked and kept"
    assert rows.shape[1] == 8
    assert np.all(rows[:, 0] < stamps[BAD_FRAME])
    assert np.isclose(rows[-1, 0], stamps[BAD_FRAME - 1])  # tracked right up to it


@pytest.mark.parametrize(
    ("override", "needles"),
    [
        ("tracker.no_such_key=1", ("tracker.no_such_key",)),
        ("dataset.skip=fast", ("dataset.skip", "fast")),
    ],
    ids=["unknown-key", "wrong-type"],
)
def test_bad_override_on_run(base_sequence: Path, tmp_path: Path, override: str,
                             needles: tuple[str, ...]) -> None:
    res = run_cli("run", str(base_sequence), "--out", str(tmp_path / "out"), "--no-progress",
                  "--set", override)
    assert_one_line_error(res, *needles)


def test_unknown_key_in_config_file(base_sequence: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "run.yaml"
    cfg.write_text("tracker:\n  iterations_max: 3\n")
    res = run_cli("run", str(base_sequence), "--out", str(tmp_path / "out"), "--no-progress",
                  "--config", str(cfg))
    assert_one_line_error(res, str(cfg), "iterations_max")


@pytest.mark.parametrize("kind", ["missing", "corrupt"])
def test_flow_weights_missing_or_corrupt(base_sequence: Path, tmp_path: Path,
                                         kind: str) -> None:
    """``--flow network`` with absent or garbage weights (``flow.weights``)."""
    weights = tmp_path / "weights" / "flownet.pt"
    if kind == "corrupt":
        weights.parent.mkdir()
        weights.write_bytes(b"PK\x03\x04 this is not a torch checkpoint" * 10)
    res = run_cli("run", str(base_sequence), "--out", str(tmp_path / "out"),
                  "--no-progress", "--method", "flownorm", "--flow", "network",
                  "--set", f"flow.weights={weights}")
    word = "not found" if kind == "missing" else "cannot load"
    assert_one_line_error(res, str(weights), word, "--flow dis")


def test_eval_bad_inputs(base_sequence: Path, tmp_path: Path) -> None:
    """eval: a missing trajectory and a malformed one name the file (and the line)."""
    gt = base_sequence / "groundtruth.txt"
    missing = tmp_path / "nope.txt"
    assert_one_line_error(run_cli("eval", str(missing), "--gt", str(gt)), str(missing))
    bad = tmp_path / "traj.txt"
    rows = gt.read_text().splitlines()
    rows = [r for r in rows if r and not r.startswith("#")][:5]
    rows[2] = "0.5 1 2 3"
    bad.write_text("\n".join(rows) + "\n")
    assert_one_line_error(run_cli("eval", str(bad), "--gt", str(gt)), f"{bad}:3")


def test_eval_without_common_timestamps(base_sequence: Path, tmp_path: Path) -> None:
    """An estimate from another clock cannot be scored: one line, not an internal error."""
    gt = base_sequence / "groundtruth.txt"
    rows = np.loadtxt(gt, ndmin=2)
    rows[:, 0] += 1000.0
    shifted = tmp_path / "other_clock.txt"
    np.savetxt(shifted, rows, fmt="%.6f")
    assert_one_line_error(run_cli("eval", str(shifted), "--gt", str(gt)), str(shifted),
                          "associate")
