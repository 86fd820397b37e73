"""Video files and live cameras (OpenCV capture) with a calibration file.

``flownorm-vo run VIDEO --calib FILE`` and ``flownorm-vo run --camera N --calib FILE``;
FILE is a DSO ``camera.txt`` or a ``calibration.yaml`` (docs/own_camera.md). Video
timestamps are the decoder's frame times in seconds from the start of the file
(``CAP_PROP_POS_MSEC``, ``index / fps`` where the container gives none); the camera's are
seconds since the capture opened. Frames are decoded in order: the video is scanned once
for its frame count and times, then read forward (a backward seek reopens the file).

The camera is a plain frame source (``CameraFrames``: iterate to get ``FrameRecord`` s until
the device stops), so a pacing wrapper can sit around it like around any dataset.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from flownorm_vo.datasets.base import (
    DatasetOptions,
    FrameRecord,
    ImageSource,
    Problems,
    SequenceSpec,
    decode_grey_u8,
)
from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.geometry.camera import CameraCalibration, Undistorter, read_camera_txt

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


def is_video(path: Path) -> bool:
    """A file whose extension is a video container OpenCV usually decodes."""
    return path.is_file() and path.suffix.lower() in VIDEO_EXTENSIONS


def read_calibration_file(path: str | Path) -> tuple[CameraCalibration, dict[str, Any]]:
    """A DSO camera.txt or a calibration.yaml → (calibration, extras {fps, pcalib, vignette})."""
    from flownorm_vo.datasets.folder import read_calibration_yaml

    p = Path(path)
    if not p.is_file():
        raise InputError(p, "calibration file not found")
    if p.suffix.lower() in (".yaml", ".yml"):
        return read_calibration_yaml(p)
    return read_camera_txt(p), {"fps": None, "pcalib": None, "vignette": None}


class VideoImages(ImageSource):
    """Frames of a video file, decoded forward under a lock (one capture)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()
        self._cap: Any = None
        self._next = 0
        self.times_s = self._scan()

    def _open(self) -> Any:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise InputError(self.path, "OpenCV cannot open this video (unsupported codec?)")
        return cap

    def _scan(self) -> np.ndarray:
        cap = self._open()
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        times = []
        try:
            while cap.grab():
                ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                times.append(ms / 1e3 if ms > 0 or not times else np.nan)
        finally:
            cap.release()
        if not times:
            raise InputError(self.path, "no decodable frames")
        t = np.asarray(times, dtype=np.float64)
        idx = np.arange(len(t), dtype=np.float64)
        bad = ~np.isfinite(t) | (np.diff(t, prepend=-np.inf) <= 0)
        if bad[1:].any():  # the container gives no usable times: index / fps
            t = idx / fps if fps > 0 else idx
        return t - t[0]

    def __len__(self) -> int:
        return len(self.times_s)

    def load(self, i: int) -> np.ndarray:
        with self._lock:
            if self._cap is None or i < self._next:
                if self._cap is not None:
                    self._cap.release()
                self._cap = self._open()
                self._next = 0
            while self._next < i:
                if not self._cap.grab():
                    raise InputError(self.describe(i), "video ended early")
                self._next += 1
            ok, frame = self._cap.read()
            self._next += 1
        if not ok:
            raise InputError(self.describe(i), "cannot decode frame")
        return decode_grey_u8(frame, self.describe(i))

    def describe(self, i: int) -> str:
        return f"{self.path}#frame{i}"

    def close(self) -> None:
        with self._lock:
            if self._cap is not None:
                self._cap.release()
                self._cap = None


def read_video(path: Path, calib: str | Path | None, problems: Problems) -> SequenceSpec:
    """Parse a video file and its calibration into a SequenceSpec."""
    spec = SequenceSpec(root=path, layout="video")
    if calib is None:
        problems.report(InputError(path, "a video needs --calib FILE (camera.txt or "
                                   "calibration.yaml)"))
    else:
        try:
            spec.camera, extras = read_calibration_file(calib)
            spec.files["calibration"] = str(calib)
            spec.pcalib_path, spec.vignette_path = extras["pcalib"], extras["vignette"]
        except InputError as err:
            problems.report(err)
    try:
        images = VideoImages(path)
        spec.images = images
        spec.timestamps = images.times_s
        spec.files["video"] = str(path)
    except InputError as err:
        problems.report(err)
    return spec


class CameraFrames:
    """Live frames of an OpenCV capture device as ``FrameRecord`` s (a plain frame source).

    Attributes like a ``Dataset``: ``name``, ``layout`` ("camera"), ``K``, ``width``,
    ``height``, ``ground_truth`` (None), ``indices`` (frames delivered so far).
    ``capture``: a ``cv2.VideoCapture``-like object (``read``, ``isOpened``, ``release``);
    the default opens ``cv2.VideoCapture(device)``. ``options``: ``skip`` keeps every k-th
    frame, ``start`` drops the first ones, ``end`` / ``max_frames`` stop the stream.
    """

    layout = "camera"
    ground_truth = None
    #: frames arrive in real time: the pacing (:mod:`flownorm_vo.pacing`) hands the newest
    #: one to the tracker and drops older waiting ones, whatever ``system.playback_speed``
    live = True

    def __init__(self, device: int, calib: str | Path, options: DatasetOptions | None = None,
                 capture: Any = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.options = options or DatasetOptions()
        self.options.validate()
        self.name = f"camera{device}"
        self.camera, _ = read_calibration_file(calib)
        self.undistorter = Undistorter(self.camera)
        self.K = self.undistorter.K
        self.width, self.height = self.undistorter.width, self.undistorter.height
        self._cap = capture if capture is not None else cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise InputError(f"camera {device}", "cannot open the capture device")
        self._clock = clock
        self.indices: list[int] = []
        self.photometric_mode = "none"

    def __iter__(self) -> Iterator[FrameRecord]:
        o = self.options
        t0 = self._clock()
        k = -1
        while True:
            ok, frame = self._cap.read()
            t = self._clock() - t0
            if not ok:
                return
            k += 1
            if o.end is not None and k >= o.end:
                return
            if k < o.start or (k - o.start) % o.skip:
                continue
            if o.max_frames is not None and len(self.indices) >= o.max_frames:
                return
            raw = decode_grey_u8(frame, f"{self.name}#frame{k}")
            w_in, h_in = self.camera.input_size
            if raw.shape != (h_in, w_in):
                raise InputError(f"{self.name}#frame{k}", f"frame is {raw.shape[1]}x"
                                 f"{raw.shape[0]} but the calibration input size is "
                                 f"{w_in}x{h_in}")
            self.indices.append(k)
            image = self.undistorter.undistort(raw.astype(np.float32))
            yield FrameRecord(k, float(t), None, image, f"{self.name}#frame{k}")

    def close(self) -> None:
        """Release the device."""
        self._cap.release()


def open_camera(device: int, calib: str | Path | None,
                options: DatasetOptions | None = None, capture: Any = None) -> CameraFrames:
    """A live camera frame source; ``--calib`` is required."""
    if calib is None:
        raise ConfigError("--camera needs --calib FILE (camera.txt or calibration.yaml)")
    return CameraFrames(device, calib, options, capture)
