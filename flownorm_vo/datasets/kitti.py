"""KITTI odometry sequence reader: ``sequences/NN/`` with ``image_0/``, ``calib.txt``, times.

``calib.txt``: lines ``P0: p00 … p23`` (3×4 row-major projection of the rectified left grey
camera; K = P0[:, :3]). ``times.txt``: one time in seconds per image. Ground truth:
``poses/NN.txt`` two levels up (``dataset/poses/NN.txt`` beside ``dataset/sequences/``),
12 numbers per line, the 3×4 camera-to-world pose of frame k (left camera).

The images are already rectified, but 1241×376 (or 1226×370, 1242×375) has odd sides:
DSO's halving rule (halve while both sides are even and w·h > 5000) would build a single
pyramid level. The reader crops centrally to the largest size whose pyramid has the levels
the image area allows (1241×376 → 1232×368, 5 levels), shifting the principal point.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flownorm_vo.datasets.base import FileImages, Problems, SequenceSpec
from flownorm_vo.datasets.tum_mono import list_image_files
from flownorm_vo.errors import InputError
from flownorm_vo.frontend.pyramid import MAX_PYRAMID_LEVELS, pyramid_level_count
from flownorm_vo.geometry.camera import CameraCalibration, make_model
from flownorm_vo.trajectory import Trajectory


def is_kitti(root: Path) -> bool:
    """A KITTI odometry sequence folder: ``image_0/`` with ``calib.txt`` or ``times.txt``."""
    return (root / "image_0").is_dir() and (
        (root / "calib.txt").is_file() or (root / "times.txt").is_file())


def pyramid_crop(width: int, height: int, max_levels: int = MAX_PYRAMID_LEVELS,
                 min_pixels: int = 5000) -> tuple[int, int, int, int]:
    """Central crop ``(x0, y0, w, h)`` that gives DSO's pyramid the levels the area allows.

    Levels wanted: 1 + the halvings ``w·h / 4^k > min_pixels`` allows (at most
    ``max_levels``), i.e. what the size would give if its sides were divisible; the crop
    keeps the largest ``w, h`` divisible by 2^(levels−1). A size that already has them is
    returned unchanged.
    """
    levels, area = 1, width * height
    while area > min_pixels and levels < max_levels:
        area //= 4
        levels += 1
    if pyramid_level_count(width, height, max_levels) >= levels:
        return 0, 0, width, height
    m = 2 ** (levels - 1)
    w, h = width - width % m, height - height % m
    return (width - w) // 2, (height - h) // 2, w, h


def read_calib_p0(path: Path) -> np.ndarray:
    """The 3×4 ``P0`` of a KITTI calib.txt; InputError naming the line when malformed."""
    if not path.is_file():
        raise InputError(path, "calib.txt not found")
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.startswith("P0:"):
            continue
        try:
            vals = [float(x) for x in line[3:].split()]
        except ValueError:
            raise InputError(path, "P0 must hold 12 numbers", line=n) from None
        if len(vals) != 12 or not all(math.isfinite(v) for v in vals):
            raise InputError(path, f"P0 must hold 12 finite numbers, found {len(vals)}", line=n)
        P = np.asarray(vals).reshape(3, 4)
        if P[0, 0] <= 0 or P[1, 1] <= 0:
            raise InputError(path, "P0 has a non-positive focal length", line=n)
        return P
    raise InputError(path, "no 'P0:' line")


def _read_times(path: Path) -> np.ndarray:
    t = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            v = float(line.split()[0])
        except ValueError:
            raise InputError(path, f"expected a time in seconds, found {line.strip()!r}",
                             line=n) from None
        if not math.isfinite(v) or (t and v <= t[-1]):
            raise InputError(path, "times must be finite and increasing", line=n)
        t.append(v)
    return np.asarray(t, dtype=np.float64)


def read_kitti_poses(path: Path, timestamps: np.ndarray) -> Trajectory:
    """poses/NN.txt (12 numbers per line, camera → world) with one row per frame."""
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(x) for x in line.split()]
        except ValueError:
            raise InputError(path, "expected 12 numbers", line=n) from None
        if len(vals) != 12:
            raise InputError(path, f"expected 12 numbers, found {len(vals)}", line=n)
        rows.append(vals)
    if len(rows) != len(timestamps):
        raise InputError(path, f"has {len(rows)} poses but the sequence has "
                         f"{len(timestamps)} frames (one row per frame expected)")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    return Trajectory(timestamps.copy(), T)


def read_kitti(root: Path, problems: Problems) -> SequenceSpec:
    """Parse a KITTI odometry sequence folder into a SequenceSpec (cropped for the pyramid)."""
    spec = SequenceSpec(root=root, layout="kitti")
    files = list_image_files(root / "image_0")
    if not files:
        problems.report(InputError(root / "image_0", "no images found"))
    else:
        spec.images = FileImages(files)
        spec.files["images"] = str(root / "image_0")
    try:
        P = read_calib_p0(root / "calib.txt")
        spec.files["calibration"] = str(root / "calib.txt")
        if files:
            w, h = _image_size(files[0])
            x0, y0, cw, ch = pyramid_crop(w, h)
            model = make_model("pinhole", P[0, 0], P[1, 1], P[0, 2], P[1, 2])
            K_out = model.K.copy()
            K_out[0, 2] -= x0
            K_out[1, 2] -= y0
            mode = "none" if (cw, ch) == (w, h) else "pinhole"
            spec.camera = CameraCalibration(model, (w, h), mode, (cw, ch),
                                            None if mode == "none" else K_out,
                                            str(root / "calib.txt"))
            if mode != "none":
                spec.notes.append(f"cropped {w}x{h} to {cw}x{ch} (offset {x0}, {y0}) so that "
                                  f"the pyramid has {pyramid_level_count(cw, ch)} levels")
    except InputError as err:
        problems.report(err)
    times = root / "times.txt"
    try:
        if not times.is_file():
            raise InputError(times, "times.txt not found")
        t = _read_times(times)
        if files and len(t) != len(files):
            raise InputError(times, f"has {len(t)} times but image_0/ has {len(files)} images")
        spec.timestamps = t
        spec.files["timestamps"] = str(times)
    except InputError as err:
        problems.report(err)
    gt = root.parent.parent / "poses" / f"{root.name}.txt"
    if gt.is_file() and spec.timestamps is not None:
        try:
            spec.ground_truth = read_kitti_poses(gt, spec.timestamps)
            spec.files["groundtruth"] = str(gt)
        except InputError as err:
            problems.report(err)
    return spec


def _image_size(path: Path) -> tuple[int, int]:
    img = FileImages([path]).load(0)
    return img.shape[1], img.shape[0]
