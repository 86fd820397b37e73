"""Layout detection, ``open_dataset`` and ``inspect_dataset`` (the ``info`` command's report)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flownorm_vo.datasets.base import Dataset, DatasetOptions, Problems, SequenceSpec
from flownorm_vo.datasets.euroc import euroc_root, read_euroc
from flownorm_vo.datasets.folder import CALIBRATION_FILE, read_folder
from flownorm_vo.datasets.icl_nuim import find_gt_file, read_icl_nuim
from flownorm_vo.datasets.kitti import is_kitti, read_kitti
from flownorm_vo.datasets.tum_mono import read_tum_mono
from flownorm_vo.datasets.video import VIDEO_EXTENSIONS, is_video, read_video
from flownorm_vo.errors import FlownormError, InputError
from flownorm_vo.geometry.camera import Undistorter
from flownorm_vo.photometric_calibration import PhotometricCalibration

LAYOUTS = ("tum-mono", "icl-nuim", "folder", "euroc", "kitti", "video")
MAX_IMAGE_PROBLEMS = 20  # listed one by one; the rest are counted


def detect_layout(root: Path) -> str:
    """Which layout ``root`` holds: a video file → video; calibration.yaml → folder;
    mav0/cam0 → euroc; image_0/ + calib.txt → kitti; camera.txt / times.txt / images[.zip]
    → tum-mono; rgb/ with associations.txt, rgb.txt or GT → icl-nuim."""
    if not root.exists():
        raise InputError(root, "dataset folder not found (nor a video file)")
    if is_video(root):
        return "video"
    if not root.is_dir():
        raise InputError(root, "not a folder nor a video file (" + ", ".join(VIDEO_EXTENSIONS)
                         + ")")
    if (root / CALIBRATION_FILE).is_file():
        return "folder"
    if euroc_root(root) is not None:
        return "euroc"
    if is_kitti(root):
        return "kitti"
    if any((root / n).exists() for n in ("camera.txt", "times.txt", "images", "images.zip")):
        return "tum-mono"
    if (root / "rgb").is_dir() and (
        (root / "associations.txt").is_file() or (root / "rgb.txt").is_file()
        or find_gt_file(root) is not None
    ):
        return "icl-nuim"
    raise InputError(root, "unrecognised dataset layout: expected camera.txt + images/ "
                     "(TUM-MonoVO), rgb/ + associations.txt (ICL-NUIM), mav0/cam0/ (EuRoC), "
                     "image_0/ + calib.txt (KITTI), calibration.yaml (plain folder) or a "
                     "video file with --calib")


def _read_spec(root: Path, problems: Problems, calib: str | Path | None = None) -> SequenceSpec:
    layout = detect_layout(root)
    if layout == "video":
        return read_video(root, calib, problems)
    if calib is not None:
        raise InputError(calib, f"--calib is for videos and cameras; {root} ({layout}) has its "
                         "own calibration")
    reader = {"tum-mono": read_tum_mono, "icl-nuim": read_icl_nuim, "folder": read_folder,
              "euroc": read_euroc, "kitti": read_kitti}[layout]
    return reader(root, problems)


def open_dataset(path: str | Path, options: DatasetOptions | None = None,
                 calib: str | Path | None = None) -> Dataset:
    """Open the sequence at ``path`` (layout auto-detected) with frame selection ``options``.

    Raises InputError (first problem found, naming file and line) or ConfigError (options).
    Frame images are decoded lazily: a corrupt image raises when that frame is read.
    ``calib``: the calibration file of a video (camera.txt or calibration.yaml).
    """
    root = Path(path)
    spec = _read_spec(root, Problems(collect=False), calib)
    ds = Dataset(spec, options)
    # check the first frame now so that a size mismatch fails before any processing
    ds.load(0)
    return ds


@dataclass
class DatasetReport:
    """What ``inspect_dataset`` found; ``problems`` lists every problem, one line each."""

    path: str
    layout: str | None = None
    frames: int | None = None
    input_size: tuple[int, int] | None = None
    camera_model: str | None = None
    output_mode: str | None = None
    output_size: tuple[int, int] | None = None
    output_K: np.ndarray | None = None
    exposures: bool = False
    duration_s: float | None = None
    photometric_files: dict[str, str] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)
    ground_truth_rows: int | None = None
    ground_truth_valid: int | None = None
    images_checked: int = 0
    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems

    def format(self) -> str:
        """Human-readable multi-line summary (the ``info`` command's output)."""
        def size(s: tuple[int, int] | None) -> str:
            return "?" if s is None else f"{s[0]}x{s[1]}"

        out = [f"dataset:      {self.path}", f"layout:       {self.layout or '?'}",
               f"frames:       {self.frames if self.frames is not None else '?'}"]
        if self.duration_s is not None:
            out.append(f"duration:     {self.duration_s:.3f} (timestamp units)")
        out.append(f"exposures:    {'yes' if self.exposures else 'no'}")
        out.append(f"camera:       {self.camera_model or '?'}, input {size(self.input_size)}")
        out.append(f"output:       {self.output_mode or '?'} {size(self.output_size)}")
        if self.output_K is not None:
            k = self.output_K
            out.append(f"output K:     fx={k[0, 0]:.3f} fy={k[1, 1]:.3f} cx={k[0, 2]:.3f} "
                       f"cy={k[1, 2]:.3f}")
        phot = ", ".join(f"{k}={v}" for k, v in self.photometric_files.items()) or "none"
        out.append(f"photometric:  {phot}")
        if self.ground_truth_rows is None:
            out.append("ground truth: none")
        else:
            out.append(f"ground truth: {self.ground_truth_valid} of {self.ground_truth_rows} "
                       "frames with a pose")
        out.append(f"images read:  {self.images_checked}")
        out.extend(f"note:         {n}" for n in self.notes)
        if self.ok:
            out.append("status:       OK")
        else:
            out.append(f"status:       {len(self.problems)} problem(s)")
            out.extend(f"  - {p}" for p in self.problems)
        return "\n".join(out)


def inspect_dataset(path: str | Path, check_images: bool = True,
                    calib: str | Path | None = None) -> DatasetReport:
    """Check a sequence and collect every problem instead of stopping at the first.

    ``check_images``: decode every image (size, corruption); False checks only the first.
    """
    root = Path(path)
    report = DatasetReport(path=str(root))
    problems = Problems(collect=True)
    try:
        spec = _read_spec(root, problems, calib)
    except InputError as err:
        report.problems.append(str(err))
        return report
    report.layout = spec.layout
    report.files = dict(spec.files)
    report.notes.extend(spec.notes)
    report.photometric_files = {k: v for k, v in spec.files.items()
                                if k in ("pcalib", "vignette")}
    if spec.images is not None:
        report.frames = len(spec.images)
    if spec.timestamps is not None:
        report.exposures = spec.exposures_ms is not None
        report.duration_s = float(spec.timestamps[-1] - spec.timestamps[0])
    if spec.ground_truth is not None:
        report.ground_truth_rows = len(spec.ground_truth)
        report.ground_truth_valid = int(spec.ground_truth.valid_mask().sum())

    cam = spec.camera
    if cam is not None:
        report.camera_model = cam.model.name
        report.input_size = cam.input_size
        report.output_mode = cam.output_mode
        report.output_size = cam.output_size
        try:
            report.output_K = Undistorter(cam).K
        except FlownormError as err:
            problems.report(err if isinstance(err, InputError) else InputError(root, str(err)))
        if spec.pcalib_path is not None or spec.vignette_path is not None:
            try:
                PhotometricCalibration.from_files(spec.pcalib_path, spec.vignette_path,
                                                  cam.input_size)
            except InputError as err:
                problems.report(err)
            if spec.pcalib_path is None:
                report.notes.append("vignette without pcalib.txt is ignored")

    if spec.images is not None:
        n_check = len(spec.images) if check_images else min(1, len(spec.images))
        image_problems = 0
        for i in range(n_check):
            try:
                img = spec.images.load(i)
                if cam is not None and img.shape != (cam.input_size[1], cam.input_size[0]):
                    raise InputError(spec.images.describe(i),
                                     f"image is {img.shape[1]}x{img.shape[0]} but the "
                                     f"calibration input size is "
                                     f"{cam.input_size[0]}x{cam.input_size[1]}")
            except InputError as err:
                image_problems += 1
                if image_problems <= MAX_IMAGE_PROBLEMS:
                    problems.report(err)
            report.images_checked += 1
        if image_problems > MAX_IMAGE_PROBLEMS:
            problems.report(InputError(root, f"... and {image_problems - MAX_IMAGE_PROBLEMS} "
                                       "more unreadable or mis-sized images"))
        spec.images.close()
    report.problems.extend(problems.items)
    return report
