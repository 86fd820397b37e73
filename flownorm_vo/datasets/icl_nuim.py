"""ICL-NUIM reader for the "TUM RGB-D compatible" download (``*_frei_png``).

Layout: ``rgb/`` (``0.png, 1.png, …``; 640×480 colour, converted to grey), ``depth/``
(unused), ``associations.txt`` (``t_a file_a t_b file_b``, in either column order: the
column pair whose file lies in ``rgb/`` is used) or ``rgb.txt`` (``timestamp filename``), and
ground truth ``*.gt.freiburg`` or ``groundtruth.txt`` (TUM format, camera-to-world).

Intrinsics: fx = 481.20, fy = +480.00, cx = 319.5, cy = 239.5 (pinhole, no distortion, no
photometric calibration). The site lists fy = −480 for its native POV-Ray renders; the
TUM-compatible PNGs are already flipped, so the positive value is the right one here.

Convention (frame ↔ GT): frames are taken in the order of associations.txt / rgb.txt (or
numeric file order without either); their timestamps are the values in those files (frame
indices). Ground-truth row k ↔ frame k whenever the GT has one row per frame — whether the
GT's own stamps start at 0 or 1 — and the returned GT carries the frame timestamps. With a
different row count the GT is associated by timestamp (within 0.5 index units) instead.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from flownorm_vo.datasets.base import (
    IMAGE_EXTENSIONS,
    FileImages,
    Problems,
    SequenceSpec,
    gt_by_index,
    gt_by_time,
    natural_key,
)
from flownorm_vo.errors import InputError
from flownorm_vo.geometry.camera import CameraCalibration, PinholeModel
from flownorm_vo.trajectory import read_tum

ICL_FX, ICL_FY, ICL_CX, ICL_CY = 481.20, 480.00, 319.5, 239.5
ICL_SIZE = (640, 480)


def icl_calibration() -> CameraCalibration:
    """The official ICL-NUIM pinhole (TUM-compatible sign: fy = +480), 640×480, 'none'."""
    model = PinholeModel(ICL_FX, ICL_FY, ICL_CX, ICL_CY)
    return CameraCalibration(model, ICL_SIZE, "none", ICL_SIZE, None, None)


def _read_list(path: Path, root: Path) -> tuple[list[float], list[Path]]:
    """associations.txt (4 columns) or rgb.txt (2 columns) → (timestamps, rgb paths)."""
    stamps: list[float] = []
    files: list[Path] = []
    for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        toks = raw.split()
        if not toks or toks[0].startswith("#"):
            continue
        if len(toks) == 4:
            pairs = [(toks[0], toks[1]), (toks[2], toks[3])]
            rgb = [p for p in pairs if Path(p[1]).parts[:1] == ("rgb",)]
            if len(rgb) != 1:
                raise InputError(path, "no column pair names a file in rgb/", line=lineno)
            t_tok, f_tok = rgb[0]
        elif len(toks) == 2:
            t_tok, f_tok = toks
        else:
            raise InputError(path, f"expected 2 or 4 columns, found {len(toks)}", line=lineno)
        try:
            t = float(t_tok)
        except ValueError:
            raise InputError(path, f"timestamp is not a number: {t_tok!r}",
                             line=lineno) from None
        if not math.isfinite(t):
            raise InputError(path, f"timestamp is not finite: {t_tok!r}", line=lineno)
        if stamps and t <= stamps[-1]:
            raise InputError(path, f"timestamps must increase: {t_tok} after {stamps[-1]!r}",
                             line=lineno)
        stamps.append(t)
        files.append(root / f_tok)
    if not stamps:
        raise InputError(path, "lists no images")
    return stamps, files


def find_gt_file(root: Path) -> Path | None:
    """``*.gt.freiburg`` (first alphabetically) or ``groundtruth.txt``, else None."""
    cands = sorted(root.glob("*.gt.freiburg"))
    if cands:
        return cands[0]
    p = root / "groundtruth.txt"
    return p if p.is_file() else None


def read_icl_nuim(root: Path, problems: Problems) -> SequenceSpec:
    """Parse an ICL-NUIM (TUM-compatible) folder into a SequenceSpec."""
    spec = SequenceSpec(root=root, layout="icl-nuim")
    spec.camera = icl_calibration()
    rgb_dir = root / "rgb"
    assoc, rgb_txt = root / "associations.txt", root / "rgb.txt"
    list_path = assoc if assoc.is_file() else rgb_txt if rgb_txt.is_file() else None
    try:
        if list_path is not None:
            stamps, files = _read_list(list_path, root)
            spec.files["frames"] = str(list_path)
            missing = [f for f in files if not f.is_file()]
            if missing:
                raise InputError(list_path, f"{len(missing)} listed images are missing, "
                                 f"first {missing[0]}")
        else:
            if not rgb_dir.is_dir():
                raise InputError(rgb_dir, "folder not found")
            files = sorted((p for p in rgb_dir.iterdir()
                            if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
                           key=lambda p: natural_key(p.name))
            if not files:
                raise InputError(rgb_dir, "image folder is empty")
            stamps = [float(i) for i in range(len(files))]
        spec.images = FileImages(files)
        spec.timestamps = np.array(stamps, dtype=np.float64)
        spec.files["images"] = str(rgb_dir)
    except InputError as err:
        problems.report(err)

    gt_path = find_gt_file(root)
    if gt_path is not None:
        spec.files["ground_truth"] = str(gt_path)
        try:
            gt = read_tum(gt_path)
            if spec.timestamps is not None:
                if len(gt) == len(spec.timestamps):
                    spec.ground_truth = gt_by_index(gt, spec.timestamps, gt_path)
                else:
                    spec.notes.append(f"{gt_path.name} has {len(gt)} rows for "
                                      f"{len(spec.timestamps)} frames: associated by timestamp")
                    spec.ground_truth = gt_by_time(gt, spec.timestamps, 0.5)
        except InputError as err:
            problems.report(err)
    return spec
