"""Dataset core: frame records, options, image sources, the prefetching ``Dataset``.

A layout reader (tum_mono, icl_nuim, folder) parses its files into a ``SequenceSpec``; the
``Dataset`` applies the frame selection of ``DatasetOptions`` and loads frames as
``FrameRecord`` s: photometric correction on the raw input image first, rectification after
it (DSO's order: G⁻¹/V at the input size, then remap).
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import zipfile
import zlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.geometry.camera import CameraCalibration, Undistorter
from flownorm_vo.photometric_calibration import PhotometricCalibration
from flownorm_vo.trajectory import Trajectory, associate

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")
PHOTOMETRIC_OPTIONS = ("auto", "full", "response", "none")


@dataclass
class FrameRecord:
    """One loaded frame.

    index: frame index in the *full* sequence (0-based; = line of times.txt / GT row).
    timestamp: seconds (TUM-MonoVO), frame index units (ICL-NUIM), index/fps (folder).
    exposure_ms: exposure time in milliseconds, None when the dataset has none.
    image: (H, W) float32 irradiance ``G⁻¹(I)/V`` (0..255 scale), rectified to the output K.
    path: where the image came from (a file, or ``archive.zip/entry``).
    """

    index: int
    timestamp: float
    exposure_ms: float | None
    image: np.ndarray
    path: str


@dataclass
class DatasetOptions:
    """Frame selection and loading options.

    Keeps frames ``start, start+skip, …`` before ``end`` (exclusive, full-sequence indices),
    at most ``max_frames`` of them. photometric: "auto" (full correction with whatever
    pcalib/vignette exist), "full", "response" (G⁻¹ only) or "none" (raw image as float).
    prefetch: frames loaded ahead in a background thread (0 = load in the caller).
    """

    start: int = 0
    end: int | None = None
    skip: int = 1
    max_frames: int | None = None
    photometric: str = "auto"
    prefetch: int = 4

    def validate(self) -> None:
        """Raise ConfigError for out-of-range values."""
        if self.start < 0:
            raise ConfigError(f"dataset start must be >= 0, got {self.start}")
        if self.end is not None and self.end <= self.start:
            raise ConfigError(f"dataset end ({self.end}) must be > start ({self.start})")
        if self.skip < 1:
            raise ConfigError(f"dataset skip must be >= 1, got {self.skip}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"dataset max_frames must be >= 1, got {self.max_frames}")
        if self.photometric not in PHOTOMETRIC_OPTIONS:
            raise ConfigError(f"dataset photometric must be one of {PHOTOMETRIC_OPTIONS}, "
                              f"got {self.photometric!r}")
        if self.prefetch < 0:
            raise ConfigError(f"dataset prefetch must be >= 0, got {self.prefetch}")

    def select(self, n_frames: int) -> np.ndarray:
        """Full-sequence indices kept by these options, (M,) int64."""
        stop = n_frames if self.end is None else min(self.end, n_frames)
        idx = np.arange(self.start, stop, self.skip, dtype=np.int64)
        if self.max_frames is not None:
            idx = idx[: self.max_frames]
        return idx


def natural_key(name: str) -> list[object]:
    """Sort key that orders ``2.png`` before ``10.png``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def decode_grey_u8(data: np.ndarray | None, where: str) -> np.ndarray:
    """Decoded cv2 image (grey, BGR or BGRA, 8-bit) → (H, W) uint8 grey; InputError if not."""
    if data is None:
        raise InputError(where, "cannot decode image (corrupt or unsupported)")
    if data.dtype != np.uint8:
        raise InputError(where, f"expected an 8-bit image, found {data.dtype}")
    if data.ndim == 3:
        if data.shape[2] == 1:
            data = data[:, :, 0]
        elif data.shape[2] == 3:
            data = cv2.cvtColor(data, cv2.COLOR_BGR2GRAY)
        elif data.shape[2] == 4:
            data = cv2.cvtColor(data, cv2.COLOR_BGRA2GRAY)
        else:
            raise InputError(where, f"unsupported channel count {data.shape[2]}")
    return np.ascontiguousarray(data)


class ImageSource(ABC):
    """Ordered list of images; ``load(i)`` → (H, W) uint8 grey, ``describe(i)`` → its path."""

    @abstractmethod
    def __len__(self) -> int:
        """Number of images."""

    @abstractmethod
    def load(self, i: int) -> np.ndarray:
        """Image ``i`` as (H, W) uint8 grey; InputError naming it when it cannot be read."""

    @abstractmethod
    def describe(self, i: int) -> str:
        """Where image ``i`` comes from (a path, or archive:member)."""

    def close(self) -> None:  # noqa: B027 - optional hook, most sources hold no files
        """Release open files (zip archives)."""


class FileImages(ImageSource):
    """Images stored as separate files."""

    def __init__(self, paths: list[Path]) -> None:
        self.paths = list(paths)

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, i: int) -> np.ndarray:
        p = self.paths[i]
        if not p.is_file():
            raise InputError(p, "image file not found")
        buf = np.fromfile(str(p), dtype=np.uint8)
        data = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        return decode_grey_u8(data, str(p))

    def describe(self, i: int) -> str:
        return str(self.paths[i])


class ZipImages(ImageSource):
    """Images inside a zip archive (TUM-MonoVO ``images.zip``), read under a lock."""

    def __init__(self, zip_path: Path, names: list[str]) -> None:
        self.zip_path = zip_path
        self.names = list(names)
        self._lock = threading.Lock()
        self._zip: zipfile.ZipFile | None = None

    @staticmethod
    def list_images(zip_path: Path) -> list[str]:
        """Image entries of the archive, sorted alphabetically; InputError if corrupt."""
        try:
            with zipfile.ZipFile(zip_path) as zf:
                names = [n for n in zf.namelist()
                         if not n.endswith("/") and n.lower().endswith(IMAGE_EXTENSIONS)]
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise InputError(zip_path, f"corrupt or truncated zip archive ({exc})") from None
        return sorted(names)

    def __len__(self) -> int:
        return len(self.names)

    def load(self, i: int) -> np.ndarray:
        name = self.names[i]
        with self._lock:
            try:
                if self._zip is None:
                    self._zip = zipfile.ZipFile(self.zip_path)
                raw = self._zip.read(name)
            except (zipfile.BadZipFile, zlib.error, OSError, EOFError, KeyError) as exc:
                raise InputError(self.describe(i), f"cannot read zip entry ({exc})") from None
        data = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_UNCHANGED) \
            if raw else None
        return decode_grey_u8(data, self.describe(i))

    def describe(self, i: int) -> str:
        return f"{self.zip_path}/{self.names[i]}"

    def close(self) -> None:
        with self._lock:
            if self._zip is not None:
                self._zip.close()
                self._zip = None


@dataclass
class SequenceSpec:
    """Everything a layout reader found; fields are None where absent or broken."""

    root: Path
    layout: str
    images: ImageSource | None = None
    timestamps: np.ndarray | None = None  # (N,) float64
    exposures_ms: np.ndarray | None = None  # (N,) float64
    camera: CameraCalibration | None = None
    pcalib_path: Path | None = None
    vignette_path: Path | None = None
    ground_truth: Trajectory | None = None  # one row per frame of the full sequence
    files: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


class Problems:
    """Collects InputErrors (inspect mode) or raises the first one (open mode)."""

    def __init__(self, collect: bool) -> None:
        self.collect = collect
        self.items: list[str] = []

    def report(self, err: InputError) -> None:
        if not self.collect:
            raise err
        self.items.append(str(err))


def nan_pose_trajectory(timestamps: np.ndarray) -> Trajectory:
    """Trajectory of NaN poses (bottom row 0 0 0 1) at ``timestamps``."""
    n = len(timestamps)
    T = np.full((n, 4, 4), np.nan)
    T[:, 3] = (0.0, 0.0, 0.0, 1.0)
    return Trajectory(np.asarray(timestamps, dtype=np.float64).copy(), T)


def gt_by_index(gt: Trajectory, frame_timestamps: np.ndarray, gt_path: Path) -> Trajectory:
    """Row k of ``gt`` ↔ frame k; the result carries the frame timestamps.

    Convention: used for TUM-MonoVO ``groundtruthSync.txt`` and ICL-NUIM GT files with one
    row per frame. Raises InputError when the row count differs from the frame count.
    """
    if len(gt) != len(frame_timestamps):
        raise InputError(gt_path, f"has {len(gt)} poses but the sequence has "
                         f"{len(frame_timestamps)} frames (one row per frame expected)")
    return Trajectory(np.asarray(frame_timestamps, dtype=np.float64).copy(), gt.T_world_cam.copy())


def gt_by_time(gt: Trajectory, frame_timestamps: np.ndarray, max_diff: float) -> Trajectory:
    """Nearest GT pose within ``max_diff`` for every frame (NaN pose where none); frame stamps."""
    out = nan_pose_trajectory(frame_timestamps)
    valid = gt.valid_mask()
    idx_valid = np.flatnonzero(valid)
    ia, ib = associate(np.asarray(frame_timestamps), gt.timestamps[idx_valid], max_diff)
    out.T_world_cam[ia] = gt.T_world_cam[idx_valid[ib]]
    return out


class Dataset:
    """A selected, loadable image sequence.

    Attributes: ``name``, ``layout`` ("tum-mono" | "icl-nuim" | "folder"), ``K`` (3, 3) of the
    output (rectified) images, ``width``, ``height``, ``timestamps`` (M,) and ``exposures_ms``
    (M,) | None of the selected frames, ``indices`` (M,) their full-sequence indices,
    ``ground_truth`` (Trajectory with one row per selected frame, NaN rows where unknown) |
    None, ``calibration_files`` (role → path), ``photometric_mode`` (resolved mode),
    ``camera`` (CameraCalibration), ``photometric`` (PhotometricCalibration).
    Iterating yields ``FrameRecord`` s (prefetched in a thread when ``options.prefetch`` > 0).
    """

    def __init__(self, spec: SequenceSpec, options: DatasetOptions | None = None) -> None:
        options = options or DatasetOptions()
        options.validate()
        assert spec.images is not None and spec.camera is not None
        assert spec.timestamps is not None
        self.spec = spec
        self.options = options
        self.name = spec.root.name
        self.layout = spec.layout
        self.camera = spec.camera
        self.undistorter = Undistorter(spec.camera)
        self.K = self.undistorter.K
        self.width = self.undistorter.width
        self.height = self.undistorter.height
        self.calibration_files = dict(spec.files)
        self.photometric, self.photometric_mode = resolve_photometric(spec, options.photometric)
        n = len(spec.images)
        self.indices = options.select(n)
        if self.indices.size == 0:
            raise ConfigError(f"frame selection is empty: start={options.start}, "
                              f"end={options.end}, but {spec.root} has {n} frames")
        self.timestamps = spec.timestamps[self.indices].copy()
        self.exposures_ms = (None if spec.exposures_ms is None
                             else spec.exposures_ms[self.indices].copy())
        self.ground_truth = (None if spec.ground_truth is None
                             else spec.ground_truth.subset(self.indices))

    def __len__(self) -> int:
        return int(self.indices.size)

    def load(self, i: int) -> FrameRecord:
        """Load selected frame ``i`` (0 ≤ i < len): decode, check size, correct, rectify."""
        k = int(self.indices[i])
        images = self.spec.images
        assert images is not None
        raw = images.load(k)
        w_in, h_in = self.camera.input_size
        if raw.shape != (h_in, w_in):
            raise InputError(images.describe(k), f"image is {raw.shape[1]}x{raw.shape[0]} but "
                             f"the calibration input size is {w_in}x{h_in}")
        irr = self.photometric.to_irradiance(raw, self.photometric_mode)
        image = self.undistorter.undistort(irr)
        exposure = None if self.exposures_ms is None else float(self.exposures_ms[i])
        return FrameRecord(k, float(self.timestamps[i]), exposure, image, images.describe(k))

    def __iter__(self) -> Iterator[FrameRecord]:
        if self.options.prefetch == 0:
            for i in range(len(self)):
                yield self.load(i)
            return
        yield from _prefetch(self.load, len(self), self.options.prefetch)

    def close(self) -> None:
        """Release open files."""
        if self.spec.images is not None:
            self.spec.images.close()

    def __repr__(self) -> str:
        return (f"Dataset({self.name!r}, layout={self.layout}, frames={len(self)}, "
                f"{self.width}x{self.height}, photometric={self.photometric_mode})")


def resolve_photometric(spec: SequenceSpec, option: str
                        ) -> tuple[PhotometricCalibration, str]:
    """Read the photometric files the option asks for; return (calibration, mode)."""
    assert spec.camera is not None
    size = spec.camera.input_size
    if option == "none":
        return PhotometricCalibration(), "none"
    if spec.pcalib_path is None:
        if option in ("full", "response"):
            raise ConfigError(f"photometric={option!r} needs a pcalib.txt, but {spec.root} "
                              "has none (use photometric='none' or 'auto')")
        if spec.vignette_path is not None:
            logger.warning("%s: vignette without pcalib.txt is ignored (DSO needs both)",
                           spec.vignette_path)
        return PhotometricCalibration(), "none"
    if option == "response":
        return PhotometricCalibration.from_files(spec.pcalib_path, None, size), "response"
    calib = PhotometricCalibration.from_files(spec.pcalib_path, spec.vignette_path, size)
    return calib, "full" if calib.vignette is not None else "response"


_DONE = object()


def _prefetch(load: object, n: int, depth: int) -> Iterator[FrameRecord]:
    """Yield ``load(0..n-1)`` computed ahead by a worker thread (bounded queue of ``depth``).

    An exception in the worker is re-raised in the consumer at that frame; stopping the
    iteration early stops the worker.
    """
    q: queue.Queue[object] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def worker() -> None:
        for i in range(n):
            if stop.is_set():
                return
            try:
                item: object = load(i)  # type: ignore[operator]
            except BaseException as exc:
                item = _Failure(exc)
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if isinstance(item, _Failure):
                return
        while not stop.is_set():
            try:
                q.put(_DONE, timeout=0.1)
                return
            except queue.Full:
                continue

    thread = threading.Thread(target=worker, name="dataset-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        thread.join(timeout=5.0)


@dataclass
class _Failure:
    exc: BaseException
