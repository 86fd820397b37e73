"""External baseline ``dso-cpp``: the original DSO binary on the same skipped sequence.

The user supplies DSO's ``dso_dataset`` (``dso_cpp.binary`` in the spec). For a run we
write the skipped sequence as a TUM-MonoVO folder (every k-th image, symlinked or
written, and the matching ``times.txt`` lines, so timestamps stay those of the original
sequence), call::

    dso_dataset files=SEQ/images calib=… [gamma=… vignette=…] nogui=1 preset=P mode=M
                quiet=1 nolog=1 sampleoutput=1

in the run folder and score like with like (reference.md §3.6–3.7):

* ``metrics``: every tracked frame. DSO's result.txt holds the marginalised keyframes only
  (``setting_onlyLogKFPoses``); ``sampleoutput=1`` makes it print each tracked frame's
  camera-to-world pose to stdout (``OUT: Current Frame ID (time T, internal ID J).
  CameraToWorld:`` and three rows of the 3×4 matrix, ``SampleOutputWrapper::publishCamPose``).
  :func:`parse_dso_stdout` reads them; they are written as the run's ``trajectory.txt``
  (TUM) and scored like our trajectory.txt. These are the poses at tracking time, as
  DSO reports them live.
* ``keyframe_metrics``: result.txt, scored like our keyframes.txt.
* Losses: ``LOST!!`` (DSO stops there) and every ``RESETTING!`` (a failed initialisation
  or a requested full reset: DSO starts a new system with a new scale) count as a loss.
  Only the poses printed after the last reset are kept: the earlier ones belong to a
  system DSO threw away, and result.txt holds only the last system's keyframes too.

Both are scored exactly like our runs (:func:`~flownorm_vo.evaluation.metrics.score_trajectory`).
The child's wall time and max RSS (GNU time's, see :func:`run_child`) go into
summary.json, with the ms per frame DSO prints itself.

TUM-MonoVO folders (and our rendered sequences) are passed with their own camera.txt,
pcalib.txt and vignette.png, so DSO undistorts them itself. Other layouts (ICL-NUIM,
plain folders) are exported rectified through our reader, with a pinhole camera.txt
and ``mode=1`` (no photometric calibration).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.experiments.grid import RunTask
from flownorm_vo.trajectory import Trajectory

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
             "quiet=1", "nolog=1", "sampleoutput=1",
             *[str(a) for a in settings.get("extra_args", [])]]
    return args, int(mode)


_FRAME_RE = re.compile(r"^OUT: Current Frame (-?\d+) \(time ([-+0-9.eE]+), internal ID (-?\d+)\)")
_MS_RE = re.compile(r"^([0-9.]+)ms per frame \((single|multi) core\)")


@dataclass
class ChildRun:
    """A finished child process: exit code (None: killed at the timeout), wall seconds, max
    RSS in MB and CPU seconds (user + system; NaN without /usr/bin/time)."""

    rc: int | None
    wall_s: float
    max_rss_mb: float
    cpu_s: float


@dataclass
class DsoLog:
    """What dso_dataset printed: per-frame poses of its last system, resets, LOST, timing.

    frame_ids: (N,) incoming ids (index of the image in the folder DSO read) of the frames
    tracked after the last reset; T_world_cam: (N, 4, 4) their camera-to-world poses;
    reset_after: for each ``RESETTING!``, the incoming id of the last frame printed before
    it (−1: none yet); lost: ``LOST!!`` was printed; dropped_before_reset: poses printed by
    systems DSO reset; ms_per_frame: DSO's own "ms per frame" figures (single/multi core).
    """

    frame_ids: np.ndarray
    T_world_cam: np.ndarray
    reset_after: list[int] = field(default_factory=list)
    lost: bool = False
    dropped_before_reset: int = 0
    ms_per_frame: dict[str, float] = field(default_factory=dict)

    @property
    def losses(self) -> int:
        """A loss for DSO: LOST or any reset (issue #13's definition)."""
        return int(self.lost) + len(self.reset_after)


def parse_dso_stdout(text: str, source: str | Path = "dso_stdout.txt") -> DsoLog:
    """Parse dso_dataset's stdout (run with ``sampleoutput=1``); see :class:`DsoLog`.

    Raises InputError naming ``source`` and the line when a pose header is not followed by
    three rows of four finite numbers (a truncated or garbled log).
    """
    lines = text.splitlines()
    ids: list[int] = []
    poses: list[np.ndarray] = []
    resets: list[int] = []
    lost = False
    dropped = 0
    last_id = -1
    ms: dict[str, float] = {}
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        m = _FRAME_RE.match(line)
        if m:
            rows = []
            for j in range(1, 4):
                vals = lines[i + j].split() if i + j < len(lines) else []
                try:
                    row = [float(v) for v in vals]
                except ValueError:
                    row = []
                if len(row) != 4 or not all(np.isfinite(row)):
                    raise InputError(Path(source), "pose header not followed by three rows of "
                                     "the 3x4 camera-to-world matrix", line=i + j + 1)
                rows.append(row)
            T = np.eye(4)
            T[:3] = np.asarray(rows)
            last_id = int(m.group(1))
            ids.append(last_id)
            poses.append(T)
            i += 4
            continue
        if line.startswith("RESETTING!"):
            resets.append(last_id)
            dropped += len(ids)
            ids, poses = [], []
        elif line.startswith("LOST!!"):
            lost = True
        else:
            mm = _MS_RE.match(line)
            if mm:
                ms[mm.group(2)] = float(mm.group(1))
        i += 1
    T_all = np.stack(poses) if poses else np.zeros((0, 4, 4))
    return DsoLog(np.asarray(ids, np.int64), T_all, resets, lost, dropped, ms)


GNU_TIME = Path("/usr/bin/time")


def run_child(args: list[str], cwd: Path, stdout_path: Path, stderr_path: Path,
              timeout_s: float) -> ChildRun:
    """Run ``args`` with output to files; its exit code, wall time, max RSS and CPU time.

    Max RSS: GNU time's ``%M`` of the command when /usr/bin/time exists. Why not this
    process's ``os.wait4`` rusage alone: on Linux a child's ru_maxrss includes the memory it
    inherited at fork, i.e. this (large, numpy/numba-loaded) process's resident set, so a
    small binary would be reported at our size; GNU time forks the command from a process of
    about 1 MB. Without /usr/bin/time the wait4 figure is returned (an upper bound).
    """
    rss_file = stdout_path.with_name(stdout_path.name + ".maxrss")
    cmd = ([str(GNU_TIME), "-f", "%M %U %S", "-o", str(rss_file), *args] if GNU_TIME.is_file()
           else list(args))
    with open(stdout_path, "wb") as out, open(stderr_path, "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=out, stderr=err, start_new_session=True)
        rc: int | None = None
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                rc = os.waitstatus_to_exitcode(status)
                proc.returncode = rc
                break
            if time.perf_counter() - t0 > timeout_s:
                os.killpg(proc.pid, signal.SIGKILL)  # time and the command it runs
                _, status, usage = os.wait4(proc.pid, 0)
                proc.returncode = -9
                break
            time.sleep(0.02)
        wall = time.perf_counter() - t0
    rss_mb = usage.ru_maxrss / 1024.0  # Linux: kilobytes
    cpu_s = float("nan")
    if rss_file.is_file():
        last = (rss_file.read_text().strip().splitlines() or [""])[-1].split()
        if len(last) == 3 and last[0].isdigit():
            rss_mb, cpu_s = int(last[0]) / 1024.0, float(last[1]) + float(last[2])
        rss_file.unlink()
    return ChildRun(rc, wall, rss_mb, cpu_s)


def frame_trajectory(log: DsoLog, times_path: Path, src: Path) -> Trajectory:
    """The per-frame poses of ``log`` as a Trajectory stamped from the times.txt DSO read."""

    stamps = [float(ln.split()[1]) for ln in times_path.read_text().splitlines() if ln.strip()]
    if len(log.frame_ids) and (log.frame_ids.min() < 0 or log.frame_ids.max() >= len(stamps)):
        raise InputError(src, f"frame id {int(log.frame_ids.max())} outside the "
                         f"{len(stamps)} images DSO was given")
    t = np.asarray(stamps, np.float64)[log.frame_ids]
    order = np.argsort(t, kind="stable")
    return Trajectory(t[order], log.T_world_cam[order])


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
    from flownorm_vo.trajectory import read_tum, write_tum

    settings = task.dso_cpp
    binary = settings.get("binary")
    if not binary:
        raise ConfigError("method dso-cpp needs 'dso_cpp.binary'")
    text = os.path.expandvars(os.path.expanduser(str(binary)))
    if "$" in text:
        raise ConfigError(f"dso_cpp.binary '{text}' names an environment variable that is not "
                          "set (export it, or --set dso_cpp.binary=/path/to/dso_dataset)")
    binary_path = Path(text)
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
    stdout_path, stderr_path = out / "dso_stdout.txt", out / "dso_stderr.txt"
    child = run_child(args, out, stdout_path, stderr_path,
                      float(settings.get("timeout_s", 3600.0)))
    rc, wall = child.rc, child.wall_s
    stdout = stdout_path.read_text(errors="replace")
    stderr = stderr_path.read_text(errors="replace")
    if not result.is_file() or result.stat().st_size == 0:
        why = "timed out" if rc is None else f"exited with code {rc}"
        tail = (stderr or stdout or "").strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"dso_dataset {why} without writing result.txt ({tail[0]})")
    keyframes = read_tum(result, allow_unsorted=True)
    log = parse_dso_stdout(stdout, stdout_path)
    frames = frame_trajectory(log, seq / "times.txt", stdout_path)
    write_tum(out / "trajectory.txt", frames)
    summary: dict[str, Any] = {
        "status": "finished", "error": "" if rc == 0 else
        ("timed out" if rc is None else f"dso_dataset exited with code {rc}"),
        "frames": n_frames, "frames_tracked": len(frames), "keyframes": len(keyframes),
        "losses": log.losses, "lost_tracking": log.lost,
        "resets": [{"frame": int(f), "reason": "dso reset"} for f in log.reset_after],
        "poses_dropped_by_resets": log.dropped_before_reset,
        "fps": n_frames / wall if wall > 0 else None, "wall_time_s": wall,
        "wall_ms_per_frame": 1e3 * wall / max(n_frames, 1), "max_rss_mb": child.max_rss_mb,
        "cpu_s": child.cpu_s,
        "dso_ms_per_frame": log.ms_per_frame, "method": "dso-cpp", "dso_mode": mode,
        "command": " ".join(args),
    }
    if gt is not None:
        if len(frames) == 0:
            raise RuntimeError("dso_dataset printed no frame poses (was sampleoutput=1 "
                               "dropped?); see dso_stdout.txt")
        summary["metrics"] = score_trajectory(frames, gt, cfg.evaluation)
        summary["keyframe_metrics"] = score_trajectory(keyframes, gt, cfg.evaluation)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    return summary
