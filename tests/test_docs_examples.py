"""Every command shown in README.md and docs/ runs (issue #15): a documented example cannot
fail again.

Commands are parsed from the fenced and indented code blocks and the README's command
table; placeholders (PATH, OUT, SEQ, GT, …) become a tiny rendered sequence, a run of it
and temporary folders; ``[optional]`` parts are kept, ``a|b`` alternatives take the first.
Quick commands run in the default suite with the renderer's ``tiny`` sequence; experiments,
benchmark scripts and long renders are ``slow``. A command that cannot run on a test
machine (installs, a live viewer connection, overwriting the shipped weights) is listed in
``NOT_RUN`` with the reason, and a test fails when a documented command is neither.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
STARTS = ("flownorm-vo ", "python scripts/", "python -m flownorm_vo")

# substring of a command → why the test does not run it
NOT_RUN = {
    "pip install": "installs packages",
    "python -m pytest": "the test suite itself",
    "--rerun connect": "needs a rerun viewer already listening",
    "--rerun serve": "starts a web server meant to stay up",
    "--export flownorm_vo/flow/weights": "overwrites the shipped network weights",
    "--scheduler tcp://": "needs a running Dask scheduler",
    "train-flow": "trains the flow network (hours)",
    "/work/flow_runs/": "needs a training run's checkpoint",
    "RUN/best.pt": "needs a training run's checkpoint",
    "python -m flownorm_vo.evaluation.pairs": "superseded by `flownorm-vo experiment`",
    "--camera ": "needs a camera device (tests/test_readers.py runs a fake one)",
}
SLOW = ("flownorm-vo experiment", "flownorm-vo report", "python scripts/", "python -m",
        "--frames 120")


@dataclass(frozen=True)
class DocCommand:
    file: str
    line: int
    text: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.text}"


def _strip_comment(line: str) -> str:
    out, quote = [], ""
    for i, ch in enumerate(line):
        if ch in "\"'" and (not quote or quote == ch):
            quote = "" if quote else ch
        if ch == "#" and not quote and (i == 0 or line[i - 1] == " "):
            break
        out.append(ch)
    return "".join(out).strip()


def _block_lines(text: str) -> list[tuple[int, str]]:
    """(line number, text) of every line inside fenced or 4-space indented code blocks."""
    out, fenced, prev_blank = [], False, True
    indented = False
    for n, raw in enumerate(text.splitlines(), 1):
        if raw.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            out.append((n, raw))
        elif raw.startswith("    ") and (prev_blank or indented):
            indented = True
            out.append((n, raw))
        else:
            indented = indented and raw.startswith("    ")
        prev_blank = not raw.strip()
    return out


def collect_commands() -> list[DocCommand]:
    """Every documented command, continuation lines joined, comments dropped."""
    found: list[DocCommand] = []
    for path in DOC_FILES:
        text = path.read_text()
        rel = str(path.relative_to(ROOT))
        lines = _block_lines(text)
        i = 0
        while i < len(lines):
            n, raw = lines[i]
            cmd = _strip_comment(raw.strip())
            while cmd.endswith("\\") and i + 1 < len(lines):
                i += 1
                cmd = cmd[:-1].rstrip() + " " + _strip_comment(lines[i][1].strip())
            i += 1
            if cmd.startswith(STARTS) or cmd.startswith("pip install"):
                found.append(DocCommand(rel, n, cmd))
        if path.name == "README.md":  # the command table: | `flownorm-vo …` | what |
            for n, raw in enumerate(text.splitlines(), 1):
                m = re.match(r"\|\s*`(flownorm-vo [^`]*)`", raw)
                if m:
                    found.append(DocCommand(rel, n, m.group(1).replace("\\|", "|")))
    return found


COMMANDS = collect_commands()


def _reason_not_run(cmd: DocCommand) -> str | None:
    return next((why for key, why in NOT_RUN.items() if key in cmd.text), None)


def _is_slow(cmd: DocCommand) -> bool:
    return any(key in cmd.text for key in SLOW)


def test_docs_show_commands() -> None:
    texts = [c.text for c in COMMANDS]
    assert any(t.startswith("flownorm-vo run ") for t in texts)
    assert any(t.startswith("flownorm-vo eval ") for t in texts)
    assert len(COMMANDS) > 30


def _expand(text: str) -> str:
    """Optional ``[…]`` parts kept, ``a|b|c`` alternatives → ``a``, ``…`` dropped."""
    text = text.replace("...", "").replace("…", "")
    text = text.split(" | ")[0]  # `report DIR | DIR/results.csv`: alternatives of one argument
    text = re.sub(r"\[--scheduler [^\]]*\]", "", text)  # optional, needs a Dask scheduler
    text = re.sub(r"\[(--[^\]]*)\]", r"\1", text)
    text = re.sub(r"\b([\w.:/-]+)(?:\|[\w.:/-]+)+", r"\1", text)
    return " ".join(text.split())


@pytest.fixture(scope="module")
def doc_inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny rendered sequence, a finished run on it, a config file and a scratch folder."""
    from flownorm_vo.synth import load_preset, render_sequence

    base = tmp_path_factory.mktemp("docs")
    seq = base / "seq"
    render_sequence(load_preset("tiny"), seq, frames=24)
    run = base / "run_done"
    res = subprocess.run([sys.executable, "-m", "flownorm_vo.cli", "run", str(seq), "--out",
                          str(run), "--no-progress"], capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    cfg = base / "my.yaml"
    cfg.write_text("dataset:\n  skip: 2\n")
    import cv2

    video = base / "clip.avi"  # the sequence as a video, for the video examples
    frames = [cv2.imread(str(f)) for f in sorted((seq / "images").glob("*.png"))]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0,
                             (frames[0].shape[1], frames[0].shape[0]))
    for f in frames:
        writer.write(f)
    writer.release()
    return {"seq": seq, "run": run, "config": cfg, "scratch": base / "scratch",
            "video": video}


def _substitute(text: str, inp: dict[str, Path], tiny: bool) -> list[str]:
    scratch = inp["scratch"]
    seq, run = str(inp["seq"]), str(inp["run"])
    words = {
        "PATH": seq, "SEQ": seq, "data/sequence_30": seq, "data/living_room_traj2_frei_png": seq,
        "my_recording": seq, "RUN_DIR_OR_TRAJECTORY": run, "RUN_OR_TRAJ": run, "RUN_DIR": run,
        "runs/mine": run, "GROUNDTRUTH": f"{run}/groundtruth.txt", "GT": f"{run}/groundtruth.txt",
        "my_recording/groundtruth.txt": f"{run}/groundtruth.txt", "my.yaml": str(inp["config"]),
        "F": str(inp["config"]), "NAME": "tiny", "M": "dso", "K": "2", "S": "0",
        "N": "12", "metrics.json": str(scratch / "metrics.json"),
        "k=v": "dataset.skip=2", "key=value": "dataset.skip=2",
        "data/MH_01_easy": seq, "data/kitti/dataset/sequences/07": seq,
        "phone.mp4": str(inp["video"]), "calibration.yaml": f"{seq}/camera.txt",
        # `synth --out data/room` writes it; commands that read it get the tiny sequence
        "data/room": str(scratch / "room") if "synth" in text.split() else seq,
        "SPEC": str(ROOT / "configs/experiments/pairs_quick.yaml"),
    }
    args = shlex.split(_expand(text))
    out = []
    for a in args:
        if a in words:
            a = words[a]
        elif re.match(r"^(OUT|DIR|runs|out|/tmp|/shared|RESULTS|PAIRS)(/|$)", a):
            a = str(scratch / a.lstrip("/"))
        elif a.startswith(("configs/", "scripts/")):
            a = str(ROOT / a)
        elif a.startswith("save:"):
            a = "save:" + str(scratch / a[5:].lstrip("/"))
        out.append(a)
    if tiny:  # the quick tier caps lengths; the slow tier runs the numbers as written
        for i, a in enumerate(out[:-1]):
            if a == "--frames":
                out[i + 1] = "12"
    if out[0] == "flownorm-vo":
        return [sys.executable, "-m", "flownorm_vo.cli", *out[1:]]
    if out[0] == "python":
        return [sys.executable, *out[1:]]
    return out


def _params() -> list[object]:
    params = []
    for c in COMMANDS:
        marks = [pytest.mark.slow] if _is_slow(c) else []
        if _reason_not_run(c) is None:
            params.append(pytest.param(c, marks=marks, id=f"{c.file}:{c.line}"))
    return params


def test_every_documented_command_is_run_or_excused() -> None:
    runnable = {str(p.values[0]) for p in _params()}  # type: ignore[attr-defined]
    for c in COMMANDS:
        assert str(c) in runnable or _reason_not_run(c), c


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    cwd.mkdir(parents=True, exist_ok=True)  # relative outputs (runs/latest) land here
    return subprocess.run(argv, capture_output=True, text=True, timeout=3600, cwd=cwd, env=env)


@pytest.mark.parametrize("cmd", _params())
def test_documented_command_runs(cmd: DocCommand, doc_inputs: dict[str, Path]) -> None:
    argv = _substitute(cmd.text, doc_inputs, tiny=not _is_slow(cmd))
    cwd = doc_inputs["scratch"] / "cwd"
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if "spawn" in argv and headless:
        res = _run(argv, cwd)  # headless: the documented one-line refusal, at once
        assert res.returncode == 2 and "needs a display" in res.stderr, res.stderr[-2000:]
        i = argv.index("spawn")
        argv = argv[:i - 1] + argv[i + 1:]  # and the rest of the command without the viewer
    if "report" in argv[:4]:  # a report needs results: make them with the quick spec
        target = Path(argv[argv.index("report") + 1])
        folder = target.parent if target.suffix else target
        if not folder.exists():
            made = _run([sys.executable, "-m", "flownorm_vo.cli", "experiment",
                         str(ROOT / "configs/experiments/pairs_quick.yaml"), "--out",
                         str(folder)], cwd)
            assert made.returncode == 0, made.stderr[-3000:]
    res = _run(argv, cwd)
    assert res.returncode == 0, f"{cmd}\n{' '.join(argv)}\n{res.stderr[-3000:]}"
