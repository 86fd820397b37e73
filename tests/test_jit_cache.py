"""First run: the compile notice, the per-user cache folder, the cheaper slice error path."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.jit_cache import (
    CompileNotice,
    configure_cache_dir,
    reduce_compile_costs,
    user_cache_dir,
)

ROOT = Path(__file__).resolve().parents[1]


def test_cache_dir_beside_the_sources_when_writable(tmp_path: Path) -> None:
    env: dict[str, str] = {}
    assert configure_cache_dir(env, package_dir=tmp_path) is None
    assert "NUMBA_CACHE_DIR" not in env


def test_per_user_cache_when_the_package_folder_is_read_only(tmp_path: Path) -> None:
    pkg = tmp_path / "site" / "flownorm_vo"
    pkg.mkdir(parents=True)
    (pkg / "__pycache__").write_text("")  # not a folder: nothing can be written there
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    folder = configure_cache_dir(env, package_dir=pkg)
    assert folder == str(tmp_path / "xdg" / "flownorm-vo" / "numba") == env["NUMBA_CACHE_DIR"]
    assert Path(folder).is_dir()
    assert user_cache_dir({}) == Path.home() / ".cache" / "flownorm-vo" / "numba"
    env = {"NUMBA_CACHE_DIR": "/somewhere"}  # the user's choice wins
    assert configure_cache_dir(env, package_dir=pkg) == "/somewhere"


def test_compile_notice_once_and_the_total() -> None:
    from numba import njit

    out = io.StringIO()
    notice = CompileNotice(stream=out).install()
    try:
        @njit
        def fresh(a: np.ndarray) -> float:
            return float(a.sum())

        fresh(np.ones(3))
        fresh(np.ones(3, np.int32))  # a second compile: no second notice
    finally:
        notice.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert "compiling the numba kernels on first use" in lines[0]
    assert lines[1].startswith("flownorm-vo: compiled 2 kernels in")


def test_cheap_slice_error_still_raises() -> None:
    from numba import njit

    assert reduce_compile_costs()

    @njit
    def put(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a[1:3, :2] = b
        return a

    assert put(np.zeros((4, 4)), np.ones((2, 2)))[2, 1] == 1.0
    with pytest.raises(ValueError, match="cannot assign slice"):
        put(np.zeros((4, 4)), np.ones((3, 2)))


@pytest.mark.slow
def test_non_editable_install_keeps_its_cache(tmp_path: Path) -> None:
    site = tmp_path / "site"
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet",
                          "--no-build-isolation", "--target", str(site), str(ROOT)],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    code = ("import numpy as np; from flownorm_vo.kernels.image import downsample_mean2x2 as f; "
            "import flownorm_vo; assert flownorm_vo.__file__.startswith(SITE), "
            "flownorm_vo.__file__; f(np.ones((8, 8), np.float32)); "
            "print(sum(f.stats.cache_hits.values()))").replace("SITE", repr(str(site)))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = str(site)
    hits = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, cwd=tmp_path, timeout=300) for _ in range(2)]
    for h in hits:
        assert h.returncode == 0, h.stderr[-2000:]
    assert hits[0].stdout.strip() == "0" and hits[1].stdout.strip() == "1"
    assert list((site / "flownorm_vo" / "kernels" / "__pycache__").glob("image.*.nbi"))


@pytest.mark.slow
def test_backend_warmup_fills_an_empty_cache(tmp_path: Path) -> None:
    """The helper a cold first run starts compiles the BA kernels into the cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    probe = ("from flownorm_vo.backend.warmup import backend_cache_is_cold; "
             "print(backend_cache_is_cold())")
    before = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            env=env, timeout=120)
    assert before.stdout.strip() == "True", before.stderr
    res = subprocess.run([sys.executable, "-m", "flownorm_vo.backend.warmup_job"],
                         capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-2000:]
    after = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                           env=env, timeout=120)
    assert after.stdout.strip() == "False", after.stderr


def test_no_warmup_with_a_warm_cache_or_when_disabled(monkeypatch: pytest.MonkeyPatch) -> None:
    from flownorm_vo.backend import warmup
    from flownorm_vo.config import Config

    monkeypatch.setattr(warmup, "backend_cache_is_cold", lambda: False)
    assert not warmup.start_backend_warmup(Config())
    monkeypatch.setattr(warmup, "backend_cache_is_cold", lambda: True)
    monkeypatch.setenv("FLOWNORM_VO_NO_WARMUP", "1")
    assert not warmup.start_backend_warmup(Config())
    warmup.wait_for_backend_warmup()  # nothing started: returns at once
