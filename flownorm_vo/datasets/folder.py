"""Plain image folder + ``calibration.yaml`` (a user's own recording).

Images: every image file in ``images/`` if that folder exists, else in the folder itself,
in natural order (``2.png`` before ``10.png``). Timestamps: ``index / fps`` when ``fps`` is
given, else the frame index. ``calibration.yaml``::

    fx: 458.65          # pixels, DSO convention (pixel (0,0) is the sample at (0,0))
    fy: 457.30
    cx: 367.22
    cy: 248.38
    width: 752          # input image size
    height: 480
    distortion:         # optional
      model: radtan     # pinhole | radtan | fov | kannala_brandt | equidistant
      coefficients: [-0.28, 0.07, 0.0002, 0.00002]
    output: crop        # optional: crop | full | none (default: none without distortion)
    output_width: 640   # optional, default = input size
    output_height: 480
    fps: 20             # optional
    pcalib: pcalib.txt  # optional, relative to the folder
    vignette: vignette.png
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from flownorm_vo.datasets.base import (
    IMAGE_EXTENSIONS,
    FileImages,
    Problems,
    SequenceSpec,
    natural_key,
)
from flownorm_vo.errors import InputError
from flownorm_vo.geometry.camera import CameraCalibration, make_model
from flownorm_vo.yaml_io import yaml_load

CALIBRATION_FILE = "calibration.yaml"
REQUIRED_KEYS = ("fx", "fy", "cx", "cy", "width", "height")
OPTIONAL_KEYS = ("distortion", "output", "output_width", "output_height", "fps", "pcalib",
                 "vignette")


def _load_yaml(path: Path) -> tuple[dict[str, Any], dict[str, int]]:
    """Top-level mapping and the 1-based line of each key."""
    try:
        text = path.read_text(encoding="utf-8")
        node = yaml.compose(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputError(path, f"invalid YAML: {problem}", line=line) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    if node is None or not isinstance(node, yaml.MappingNode):
        raise InputError(path, "expected a mapping of calibration keys")
    lines = {str(k.value): k.start_mark.line + 1 for k, _ in node.value}
    data = yaml_load(text)
    return data, lines


def _number(data: dict[str, Any], key: str, path: Path, lines: dict[str, int],
            positive: bool = False, integer: bool = False) -> float:
    value = data[key]
    line = lines.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{key} must be a number, found {value!r}", line=line)
    if integer and (not float(value).is_integer()):
        raise InputError(path, f"{key} must be an integer, found {value!r}", line=line)
    if not math.isfinite(value) or (positive and value <= 0):
        raise InputError(path, f"{key} must be {'positive' if positive else 'finite'}, "
                         f"found {value!r}", line=line)
    return float(value)


def read_calibration_yaml(path: Path) -> tuple[CameraCalibration, dict[str, Any]]:
    """calibration.yaml → (CameraCalibration, extras {fps, pcalib, vignette})."""
    if not path.is_file():
        raise InputError(path, "calibration file not found")
    data, lines = _load_yaml(path)
    unknown = [k for k in data if k not in REQUIRED_KEYS + OPTIONAL_KEYS]
    if unknown:
        raise InputError(path, f"unknown key {unknown[0]!r} (known: "
                         f"{', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)})", line=lines.get(unknown[0]))
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise InputError(path, f"missing required key(s): {', '.join(missing)}")
    fx = _number(data, "fx", path, lines, positive=True)
    fy = _number(data, "fy", path, lines, positive=True)
    cx = _number(data, "cx", path, lines)
    cy = _number(data, "cy", path, lines)
    w = int(_number(data, "width", path, lines, positive=True, integer=True))
    h = int(_number(data, "height", path, lines, positive=True, integer=True))

    model_name, coeffs = "pinhole", []
    if data.get("distortion") is not None:
        dist = data["distortion"]
        line = lines.get("distortion")
        if not isinstance(dist, dict) or "model" not in dist:
            raise InputError(path, "distortion must be a mapping with 'model' and "
                             "'coefficients'", line=line)
        extra = [k for k in dist if k not in ("model", "coefficients")]
        if extra:
            raise InputError(path, f"unknown distortion key {extra[0]!r}", line=line)
        model_name = str(dist["model"])
        coeffs = dist.get("coefficients", [])
        if not isinstance(coeffs, list) or not all(
            isinstance(c, (int, float)) and not isinstance(c, bool) for c in coeffs
        ):
            raise InputError(path, "distortion coefficients must be a list of numbers",
                             line=line)
    try:
        model = make_model(model_name, fx, fy, cx, cy, coeffs)
    except ValueError as exc:
        raise InputError(path, str(exc), line=lines.get("distortion")) from None

    default_mode = "none" if model_name.lower() == "pinhole" else "crop"
    mode = str(data.get("output", default_mode)).lower()
    if mode not in ("crop", "full", "none"):
        raise InputError(path, f"output must be crop, full or none, found {mode!r}",
                         line=lines.get("output"))
    out_w = int(_number(data, "output_width", path, lines, True, True)) \
        if "output_width" in data else w
    out_h = int(_number(data, "output_height", path, lines, True, True)) \
        if "output_height" in data else h
    if mode == "none" and (out_w, out_h) != (w, h):
        raise InputError(path, f"output 'none' needs output size = input size, found "
                         f"{out_w}x{out_h} vs {w}x{h}", line=lines.get("output"))
    extras: dict[str, Any] = {"fps": None, "pcalib": None, "vignette": None}
    if data.get("fps") is not None:
        extras["fps"] = _number(data, "fps", path, lines, positive=True)
    for key in ("pcalib", "vignette"):
        if data.get(key) is not None:
            if not isinstance(data[key], str):
                raise InputError(path, f"{key} must be a file path", line=lines.get(key))
            p = path.parent / data[key]
            if not p.is_file():
                raise InputError(path, f"{key} file {p} not found", line=lines.get(key))
            extras[key] = p
    calib = CameraCalibration(model, (w, h), mode, (out_w, out_h), None, str(path))
    return calib, extras


def read_folder(root: Path, problems: Problems) -> SequenceSpec:
    """Parse a plain image folder with calibration.yaml into a SequenceSpec."""
    spec = SequenceSpec(root=root, layout="folder")
    cal_path = root / CALIBRATION_FILE
    fps = None
    try:
        spec.camera, extras = read_calibration_yaml(cal_path)
        spec.files["calibration"] = str(cal_path)
        fps = extras["fps"]
        spec.pcalib_path, spec.vignette_path = extras["pcalib"], extras["vignette"]
        for role in ("pcalib", "vignette"):
            if extras[role] is not None:
                spec.files[role] = str(extras[role])
    except InputError as err:
        problems.report(err)
    folder = root / "images" if (root / "images").is_dir() else root
    files = sorted((p for p in folder.iterdir()
                    if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                    and p != spec.vignette_path),
                   key=lambda p: natural_key(p.name))
    if not files:
        problems.report(InputError(folder, "no images found"))
    else:
        spec.images = FileImages(files)
        spec.files["images"] = str(folder)
        n = len(files)
        spec.timestamps = np.arange(n, dtype=np.float64) / (fps if fps else 1.0)
    return spec
