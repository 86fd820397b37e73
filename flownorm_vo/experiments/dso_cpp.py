"""External baseline ``dso-cpp``: the original DSO binary on the same skipped sequence.

The user supplies DSO's ``dso_dataset`` (``dso_cpp.binary`` in the spec). For a run we
write the skipped sequence as a TUM-MonoVO folder (every k-th image, symlinked or
written, and the matching ``times.txt`` lines, so timestamps stay those of the original
sequence), call::

    dso_dataset files=SEQ/images calib=… [gamma=… vignette=…] nogui=1 preset=P mode=M quiet=1

in the run folder, read the ``result.txt`` it writes there (TUM format, camera-to-world,
poses of the marginalised keyframes; reference.md §3.6) and score it exactly like our
runs (:func:`~flownorm_vo.evaluation.metrics.score_trajectory`).

TUM-MonoVO folders (and our rendered sequences) are passed with their own camera.txt,
pcalib.txt and vignette.png, so DSO undistorts them itself. Other layouts (ICL-NUIM,
plain folders) are exported rectified through our reader, with a pinhole camera.txt
and ``mode=1`` (no photometric calibration).
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.experiments.grid import RunTask

log = logging.getLogger(__name__)


def _link_or_copy(src: Path, dst: Path, copy: bool) -> None:
    if not copy:
        try:
            os.symlink(src.resolve(), dst)
            return
        except OSError:
            pass
    shutil.copyfile(src, dst)


def write_skipped_sequence(root: Path, indices: np.ndarray, out: Path, copy: bool = False
                           ) -> dict[str, Path | None]:
    """Write the frames ``indices`` of the TUM-MonoVO folder ``root`` as a sequence in ``out``.

    Images keep their original names (so their alphabetical order is kept); times.txt gets
    the lines of those frames. Returns the paths to hand to DSO: images, calib, gamma,
    vignette (None when the sequence has none).
    """
    from flownorm_vo.datasets.base import FileImages
    from flownorm_vo.datasets.tum_mono import find_images

    images = find_images(root)
    times_path = root / "times.txt"
    lines = [ln for ln in times_path.read_text().splitlines() if ln.strip()]
    if len(lines) != len(images):
        raise InputError(times_path, f"{len(lines)} lines for {len(images)} images")
    img_dir = out / "images"
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    for i in indices:
        i = int(i)
        if isinstance(images, FileImages):
            src = images.paths[i]
            _link_or_copy(src, img_dir / src.name, copy)
        else:  # zip archive: decode and write
            name = Path(images.describe(i)).name
            stem = Path(name).stem
            cv2.imwrite(str(img_dir / f"{stem}.png"), images.load(i))
    images.close()
    (out / "times.txt").write_text("\n".join(lines[int(i)] for i in indices) + "\n")
    files: dict[str, Path | None] = {"images": img_dir}
    for key, name in (("calib", "camera.txt"), ("gamma", "pcalib.txt"),
                      ("vignette", "vignette.png")):
        files[key] = root / name if (root / name).is_file() else None
    if files["calib"] is None:
        raise InputError(root / "camera.txt", "DSO needs the sequence's camera.txt")
    return files


def write_rectified_sequence(ds: Any, out: Path) -> dict[str, Path | None]:
    """Export an opened dataset (already skipped) as rectified 8-bit PNGs + pinhole camera.

    Convention: K is in DSO's pixel convention already, so camera.txt gets absolute
    values (DSO treats them as absolute because cx, cy ≥ 1) and output mode ``none``.
    """
    img_dir = out / "images"
    if img_dir.exists():
        shutil.rmtree(img_dir)
    img_dir.mkdir(parents=True)
    lines = []
    for n, rec in enumerate(ds):
        grey = np.clip(np.rint(rec.image), 0, 255).astype(np.uint8)
        cv2.imwrite(str(img_dir / f"{n:05d}.png"), grey)
        lines.append(f"{n:05d} {rec.timestamp:.9f}"
                     + (f" {rec.exposure_ms:.6f}" if rec.exposure_ms is not None else ""))
    (out / "times.txt").write_text("\n".join(lines) + "\n")
    K = np.asarray(ds.K, np.float64)
    (out / "camera.txt").write_text(
        f"Pinhole {K[0, 0]:.9g} {K[1, 1]:.9g} {K[0, 2]:.9g} {K[1, 2]:.9g} 0\n"
        f"{ds.width} {ds.height}\nnone\n{ds.width} {ds.height}\n")
    return {"images": img_dir, "calib": out / "camera.txt", "gamma": None, "vignette": None}


def dso_arguments(binary: str, files: dict[str, Path | None], settings: dict[str, Any]
                  ) -> tuple[list[str], int]:
    """The dso_dataset command line and the mode it uses (auto: 0 with pcalib+vignette)."""
    mode = settings.get("mode")
    have_photo = files.get("gamma") is not None and files.get("vignette") is not None
    if mode is None:
        mode = 0 if have_photo else 1
    if mode == 0 and files.get("gamma") is None:
        raise ConfigError("dso_cpp.mode=0 needs the sequence's pcalib.txt (DSO exits without it)")
    args = [binary, f"files={files['images']}", f"calib={files['calib']}"]
    if files.get("gamma") is not None:
        args.append(f"gamma={files['gamma']}")
    if files.get("vignette") is not None:
        args.append(f"vignette={files['vignette']}")
    args += ["nogui=1", f"preset={int(settings.get('preset', 0))}", f"mode={int(mode)}",
             "quiet=1", *[str(a) for a in settings.get("extra_args", [])]]
    return args, int(mode)


def run_dso_cpp(task: RunTask) -> dict[str, Any]:
    """Run the DSO binary for one task; returns a summary dict like ``run_sequence``'s.

    Raises ConfigError (no binary) / InputError (bad sequence) / RuntimeError (the binary
    failed without a result.txt); :func:`~flownorm_vo.experiments.runner.execute_task`
    records them as a failed run.
    """
    import json

    from flownorm_vo.config import Config, dump_config, from_dict
    from flownorm_vo.datasets import DatasetOptions, open_dataset
    from flownorm_vo.datasets.detect import detect_layout
    from flownorm_vo.evaluation.metrics import score_trajectory
    from flownorm_vo.trajectory import read_tum

    settings = task.dso_cpp
    binary = settings.get("binary")
    if not binary:
        raise ConfigError("method dso-cpp needs 'dso_cpp.binary'")
    binary_path = Path(os.path.expandvars(os.path.expanduser(str(binary))))
    if not (binary_path.is_file() and os.access(binary_path, os.X_OK)):
        raise ConfigError(f"dso_cpp.binary '{binary_path}' is not an executable file")
    cfg = from_dict(Config, task.vo_config, source=f"run {task.run_id}")
    out = Path(task.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / "config.yaml")
    d = cfg.dataset
    root = Path(task.dataset_path)
    opts = DatasetOptions(start=d.start, end=d.end, skip=d.skip, max_frames=d.max_frames,
                          photometric=d.photometric, prefetch=0)
    ds = open_dataset(root, opts)
    gt = ds.ground_truth
    seq = out / "sequence"
    seq.mkdir(exist_ok=True)
    if detect_layout(root) == "tum-mono":
        files = write_skipped_sequence(root, np.asarray(ds.indices), seq,
                                       copy=bool(settings.get("copy_images", False)))
    else:
        files = write_rectified_sequence(open_dataset(root, DatasetOptions(
            start=d.start, end=d.end, skip=d.skip, max_frames=d.max_frames,
            photometric="none", prefetch=0)), seq)
    n_frames = len(ds)
    if hasattr(ds, "close"):
        ds.close()
    args, mode = dso_arguments(str(binary_path), files, settings)
    result = out / "result.txt"
    if result.exists():
        result.unlink()
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(args, cwd=out, capture_output=True, text=True,
                              timeout=float(settings.get("timeout_s", 3600.0)), check=False)
        stdout, stderr, rc = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        stdout = exc.stdout if isinstance(exc.stdout, str) else ""
        stderr = exc.stderr if isinstance(exc.stderr, str) else ""
        rc = None
    wall = time.perf_counter() - t0
    (out / "dso_stdout.txt").write_text(stdout or "")
    (out / "dso_stderr.txt").write_text(stderr or "")
    if not result.is_file() or result.stat().st_size == 0:
        why = "timed out" if rc is None else f"exited with code {rc}"
        tail = (stderr or stdout or "").strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"dso_dataset {why} without writing result.txt ({tail[0]})")
    est = read_tum(result, allow_unsorted=True)
    lost = "LOST" in (stdout or "")
    summary: dict[str, Any] = {
        "status": "finished", "error": "" if rc == 0 else
        ("timed out" if rc is None else f"dso_dataset exited with code {rc}"),
        "frames": n_frames, "frames_tracked": len(est), "keyframes": len(est),
        "losses": int(lost), "resets": [], "fps": n_frames / wall if wall > 0 else None,
        "wall_time_s": wall, "method": "dso-cpp", "dso_mode": mode,
        "command": " ".join(args),
    }
    if gt is not None:
        summary["metrics"] = score_trajectory(est, gt, cfg.evaluation)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
