"""TUM-MonoVO sequence folder reader (also the layout our renderer writes).

Layout: ``images/`` or ``images.zip`` (entries sorted alphabetically; the zip is used when the
folder is absent or empty), ``times.txt`` (``id timestamp exposure_ms`` or ``id timestamp``),
``camera.txt``, optional ``pcalib.txt`` and ``vignette.png``, optional ground truth
``groundtruthSync.txt`` (one row per image, NaN rows between the segments; row k ↔ image k)
or ``groundtruth.txt`` (associated by timestamp within 1 ms).

Convention: image k (0-based, alphabetical) ↔ line k of times.txt ↔ row k of
groundtruthSync.txt. Unlike DSO, a times.txt whose line count differs from the image count
is an error (DSO silently zeroes all timestamps).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flownorm_vo.datasets.base import (
    IMAGE_EXTENSIONS,
    FileImages,
    ImageSource,
    Problems,
    SequenceSpec,
    ZipImages,
    gt_by_index,
    gt_by_time,
)
from flownorm_vo.errors import InputError
from flownorm_vo.geometry.camera import read_camera_txt
from flownorm_vo.trajectory import read_tum

GT_MAX_DIFF_S = 1e-3


def list_image_files(folder: Path) -> list[Path]:
    """Image files directly inside ``folder``, sorted alphabetically by name."""
    return sorted((p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
                  key=lambda p: p.name)


def find_images(root: Path) -> ImageSource:
    """``images/`` if it holds images, else ``images.zip``; InputError if neither does."""
    folder, archive = root / "images", root / "images.zip"
    if folder.is_dir():
        files = list_image_files(folder)
        if files:
            return FileImages(files)
    if archive.is_file():
        names = ZipImages.list_images(archive)
        if not names:
            raise InputError(archive, "zip archive contains no images")
        return ZipImages(archive, names)
    if folder.is_dir():
        raise InputError(folder, "image folder is empty (and no images.zip)")
    raise InputError(root, "no images/ folder or images.zip")


def read_times(path: Path, n_images: int | None
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """times.txt → (timestamps (N,) float64 s, exposures_ms (N,) | None).

    Every line ``id timestamp [exposure_ms]`` with one column count throughout; timestamps
    finite and strictly increasing; exposures ≥ 0 (a 0 exposure is replaced by the mean of
    its non-zero neighbours, as DSO does; if any stays 0 all exposures are dropped).
    ``n_images``: required line count (None = no check).
    """
    if not path.is_file():
        raise InputError(path, "timestamps file not found")
    stamps: list[float] = []
    exposures: list[float] = []
    ncols: int | None = None
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        toks = raw.split()
        if not toks or toks[0].startswith("#"):
            continue
        if len(toks) not in (2, 3):
            raise InputError(path, f"expected 'id timestamp [exposure_ms]', found {len(toks)} "
                             "columns", line=lineno)
        if ncols is None:
            ncols = len(toks)
        elif len(toks) != ncols:
            raise InputError(path, f"found {len(toks)} columns but earlier lines have {ncols}",
                             line=lineno)
        try:
            int(toks[0])
        except ValueError:
            raise InputError(path, f"frame id is not an integer: {toks[0]!r}",
                             line=lineno) from None
        try:
            values = [float(t) for t in toks[1:]]
        except ValueError:
            raise InputError(path, f"not a number in {raw.strip()!r}", line=lineno) from None
        t = values[0]
        if not math.isfinite(t):
            raise InputError(path, f"timestamp is not finite: {toks[1]!r}", line=lineno)
        if stamps and t <= stamps[-1]:
            raise InputError(path, f"timestamps must increase: {toks[1]} after {stamps[-1]!r}",
                             line=lineno)
        stamps.append(t)
        if ncols == 3:
            e = values[1]
            if not math.isfinite(e) or e < 0:
                raise InputError(path, f"exposure must be finite and >= 0, found {toks[2]!r}",
                                 line=lineno)
            exposures.append(e)
    if not stamps:
        raise InputError(path, "no timestamps")
    if n_images is not None and len(stamps) != n_images:
        raise InputError(path, f"has {len(stamps)} timestamps but there are {n_images} images")
    ts = np.array(stamps, dtype=np.float64)
    if ncols != 3:
        return ts, None
    exp = np.array(exposures, dtype=np.float64)
    zero = exp == 0
    if np.any(zero):  # DSO: fill a 0 exposure with the mean of its non-zero neighbours
        filled = exp.copy()
        for i in np.flatnonzero(zero):
            nb = [exp[j] for j in (i - 1, i + 1) if 0 <= j < exp.size and exp[j] > 0]
            filled[i] = float(np.mean(nb)) if nb else 0.0
        if np.any(filled == 0):
            return ts, None
        exp = filled
    return ts, exp


def read_tum_mono(root: Path, problems: Problems) -> SequenceSpec:
    """Parse a TUM-MonoVO folder into a SequenceSpec, reporting every problem to ``problems``."""
    spec = SequenceSpec(root=root, layout="tum-mono")
    try:
        spec.images = find_images(root)
        spec.files["images"] = str(spec.images.zip_path if isinstance(spec.images, ZipImages)
                                   else root / "images")
    except InputError as err:
        problems.report(err)
    n_images = len(spec.images) if spec.images is not None else None

    cam_path = root / "camera.txt"
    try:
        spec.camera = read_camera_txt(cam_path)
        spec.files["camera"] = str(cam_path)
    except InputError as err:
        problems.report(err)

    times_path = root / "times.txt"
    try:
        spec.timestamps, spec.exposures_ms = read_times(times_path, n_images)
        spec.files["times"] = str(times_path)
    except InputError as err:
        problems.report(err)

    for role, name in (("pcalib", "pcalib.txt"), ("vignette", "vignette.png")):
        p = root / name
        if p.exists():
            setattr(spec, f"{role}_path", p)
            spec.files[role] = str(p)

    sync, plain = root / "groundtruthSync.txt", root / "groundtruth.txt"
    gt_path = sync if sync.is_file() else plain if plain.is_file() else None
    if gt_path is not None:
        spec.files["ground_truth"] = str(gt_path)
        try:
            gt = read_tum(gt_path)
            if spec.timestamps is not None:
                if gt_path == sync:
                    spec.ground_truth = gt_by_index(gt, spec.timestamps, gt_path)
                else:
                    spec.ground_truth = gt_by_time(gt, spec.timestamps, GT_MAX_DIFF_S)
        except InputError as err:
            problems.report(err)
    return spec
