"""Dataset readers: TUM-MonoVO, ICL-NUIM (TUM RGB-D compatible) and plain folders.

``open_dataset(path, options)`` auto-detects the layout and returns a ``Dataset`` whose
frames are ``FrameRecord`` s of rectified float32 irradiance; ``inspect_dataset(path)``
collects every problem of a sequence for ``flownorm-vo info``.
"""

from flownorm_vo.datasets.base import Dataset, DatasetOptions, FrameRecord
from flownorm_vo.datasets.detect import DatasetReport, detect_layout, inspect_dataset, open_dataset

__all__ = [
    "Dataset",
    "DatasetOptions",
    "DatasetReport",
    "FrameRecord",
    "detect_layout",
    "inspect_dataset",
    "open_dataset",
]
