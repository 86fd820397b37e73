"""Ctrl-C is always clean: exit 130, one line "interrupted", status interrupted, outputs kept.

The run is a subprocess with the progress bar drawn (where the SystemError used to
appear); ``FLOWNORM_VO_TEST_SIGINT`` names where SIGINT is sent: between frames, inside
the BA's LM loop, from another thread while the main thread is in ``linearize_window``,
and from the flow worker thread.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flownorm_vo.interrupt import caused_by_interrupt, checkpoint, deferred_interrupts


def test_first_sigint_is_deferred_to_the_checkpoint() -> None:
    with pytest.raises(KeyboardInterrupt), deferred_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        reached = True  # the handler ran (signals are handled between bytecodes) but did not raise
        assert reached
        checkpoint()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    checkpoint()  # the request is cleared on leaving the block


def test_second_sigint_raises_at_once() -> None:
    with pytest.raises(KeyboardInterrupt), deferred_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGINT)
        pytest.fail("the second SIGINT did not raise")


def test_systemerror_from_an_interrupt_counts_as_interrupt() -> None:
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as ki:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") \
                from ki
    except SystemError as exc:
        assert caused_by_interrupt(exc)
    assert not caused_by_interrupt(ValueError("x"))


def _run_and_interrupt(seq: Path, out: Path, point: str, marker: Path) -> subprocess.Popen:
    """Start a run; send SIGINT from here the moment it reaches ``point`` (the marker file)."""
    env = dict(os.environ, FLOWNORM_VO_TEST_SIGINT=point, FLOWNORM_VO_TEST_SIGINT_FILE=str(marker))
    proc = subprocess.Popen(
        [sys.executable, "-m", "flownorm_vo.cli", "run", str(seq), "--out", str(out),
         "--max-frames", "45", "--set", "flow.source=dis"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    deadline = time.monotonic() + 300
    while proc.poll() is None and not marker.exists() and time.monotonic() < deadline:
        time.sleep(0.0005)
    if marker.exists():
        proc.send_signal(signal.SIGINT)
    return proc


@pytest.mark.parametrize("point", ["frame:6", "ba:3", "kernel:3", "kernel:5", "flow:6"])
def test_sigint_anywhere_ends_clean(point: str, small_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = _run_and_interrupt(small_sequence, out, point, tmp_path / "reached")
    _, stderr = proc.communicate(timeout=300)
    assert (tmp_path / "reached").exists(), f"the run never reached {point}"
    assert proc.returncode == 130, stderr[-2000:]
    lines = [ln for ln in stderr.splitlines() if "interrupted" in ln or "error" in ln]
    assert lines == ["flownorm-vo: interrupted"], stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert (out / "config.yaml").is_file() and (out / "trajectory.txt").is_file()
    assert summary["frames"] < 45  # it stopped where the signal came, not at the end
