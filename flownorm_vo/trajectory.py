"""Trajectories: the in-memory type, TUM-format reading/writing, and timestamp association.

TUM trajectory format: one pose per line, ``timestamp tx ty tz qx qy qz qw``, the pose
being camera-to-world (``T_world_cam``); ``#`` starts a comment line. TUM-MonoVO's
``groundtruthSync.txt`` has one line per image with NaN poses between its start and end
segments; those rows are kept (as NaN poses) because the benchmark associates against
them (see ``evaluation.metrics.alignment_error``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TextIO

import numpy as np

from flownorm_vo.errors import InputError
from flownorm_vo.geometry.transforms import quat_to_rot, rot_to_quat

_NAN_POSE = np.full((4, 4), np.nan)
_NAN_POSE[3] = (0.0, 0.0, 0.0, 1.0)


@dataclass
class Trajectory:
    """Timestamped camera poses.

    timestamps: (N,) float64 seconds (or frame indices), increasing.
    T_world_cam: (N,4,4) float64; Convention: camera-to-world. Rows with NaN are
    "no pose" (e.g. gaps in TUM-MonoVO ground truth).
    """

    timestamps: np.ndarray
    T_world_cam: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.ascontiguousarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.T_world_cam = np.ascontiguousarray(self.T_world_cam, dtype=np.float64)
        n = self.timestamps.shape[0]
        if self.T_world_cam.shape != (n, 4, 4):
            raise ValueError(
                f"Trajectory: T_world_cam must be ({n}, 4, 4) to match the timestamps, "
                f"got {self.T_world_cam.shape}"
            )

    @property
    def positions(self) -> np.ndarray:
        """(N,3) camera centres in world coordinates (a copy)."""
        return self.T_world_cam[:, :3, 3].copy()

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    def subset(self, idx: np.ndarray | slice) -> Trajectory:
        """Trajectory of the rows ``idx`` (integer indices, boolean mask or slice)."""
        return Trajectory(self.timestamps[idx].copy(), self.T_world_cam[idx].copy())

    def valid_mask(self) -> np.ndarray:
        """(N,) bool: rows whose timestamp and pose are all finite."""
        finite = np.all(np.isfinite(self.T_world_cam.reshape(len(self), 16)), axis=1)
        return finite & np.isfinite(self.timestamps)

    @staticmethod
    def from_positions_quaternions(
        timestamps: np.ndarray, positions: np.ndarray, q_xyzw: np.ndarray
    ) -> Trajectory:
        """Build from (N,) stamps, (N,3) positions and (N,4) quaternions (qx, qy, qz, qw)."""
        stamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        n = stamps.shape[0]
        T = np.tile(np.eye(4), (n, 1, 1))
        if n:
            T[:, :3, :3] = quat_to_rot(np.asarray(q_xyzw, dtype=np.float64).reshape(n, 4))
            T[:, :3, 3] = np.asarray(positions, dtype=np.float64).reshape(n, 3)
        return Trajectory(stamps, T)


def read_tum(path: str | Path, allow_unsorted: bool = False) -> Trajectory:
    """Read a TUM trajectory file (8 columns ``t tx ty tz qx qy qz qw``, camera-to-world).

    ``#`` comment lines and blank lines are skipped. Rows with any NaN become NaN poses.
    Timestamps must increase strictly; with ``allow_unsorted=True`` the rows are instead
    sorted by time (stable). Raises InputError naming the file and line for a missing file,
    a wrong column count, an unparsable or infinite number, a zero quaternion or
    non-increasing timestamps.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(path, f"cannot read trajectory: {exc.strerror or exc}") from exc
    stamps: list[float] = []
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 8:
            raise InputError(
                path, f"expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(fields)}",
                line=lineno,
            )
        try:
            values = [float(f) for f in fields]
        except ValueError as exc:
            raise InputError(path, f"unparsable number ({exc})", line=lineno) from exc
        if any(math.isinf(v) for v in values) or math.isnan(values[0]):
            raise InputError(path, "infinite value or NaN timestamp", line=lineno)
        if stamps and values[0] <= stamps[-1] and not allow_unsorted:
            raise InputError(
                path,
                f"timestamp {fields[0]} does not increase (previous {stamps[-1]!r}); "
                "pass allow_unsorted=True to sort",
                line=lineno,
            )
        stamps.append(values[0])
        rows.append(values[1:])
        line_numbers.append(lineno)

    n = len(stamps)
    t = np.array(stamps, dtype=np.float64)
    data = np.array(rows, dtype=np.float64).reshape(n, 7)
    T = np.tile(np.eye(4), (n, 1, 1))
    finite = np.all(np.isfinite(data), axis=1)
    q = data[finite, 3:]
    qnorm = np.linalg.norm(q, axis=1)
    if np.any(qnorm < 1e-12):
        bad = int(np.flatnonzero(finite)[np.argmax(qnorm < 1e-12)])
        raise InputError(path, "zero quaternion", line=line_numbers[bad])
    if q.shape[0]:
        T[finite, :3, :3] = quat_to_rot(q)
    T[finite, :3, 3] = data[finite, :3]
    T[~finite] = _NAN_POSE
    if allow_unsorted:
        order = np.argsort(t, kind="stable")
        t, T = t[order], T[order]
    return Trajectory(t, T)


def _format_float(x: float) -> str:
    # repr is the shortest string that parses back to the same double (round-trip exact).
    return repr(float(x))


def _format_lines(timestamps: np.ndarray, T_world_cam: np.ndarray) -> list[str]:
    """TUM lines of (N,) timestamps and (N, 4, 4) poses; the quaternions in one batch."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_cam must be (N,4,4), got {T.shape}")
    finite = np.all(np.isfinite(T[:, :3]), axis=(1, 2))
    values = np.full((T.shape[0], 7), math.nan)
    if finite.any():
        values[finite, :3] = T[finite, :3, 3]
        values[finite, 3:] = rot_to_quat(T[finite, :3, :3]).reshape(-1, 4)
    return [" ".join(_format_float(v) for v in (t, *row))
            for t, row in zip(timestamps, values)]


def _format_line(timestamp: float, T_world_cam: np.ndarray) -> str:
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_cam must be (4,4), got {T.shape}")
    return _format_lines(np.array([timestamp], np.float64), T[None])[0]


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write ``traj`` as a TUM file: 8 columns, round-trip-exact floats, no trailing space.

    Quaternions are written canonical (qw ≥ 0); NaN poses are written as 7 ``nan``.
    """
    lines = _format_lines(traj.timestamps, traj.T_world_cam) if len(traj.timestamps) else []
    Path(path).write_text("".join(line + "\n" for line in lines))


class TrajectoryWriter:
    """Streams poses to a TUM file, one flushed line per ``append`` (a crash keeps them).

    Use as a context manager or call ``close()``.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: TextIO | None = self.path.open("w")

    def append(self, timestamp: float, T_world_cam: np.ndarray) -> None:
        """Write the pose (4,4) camera-to-world at ``timestamp`` and flush it."""
        if self._file is None:
            raise ValueError(f"TrajectoryWriter({self.path}) is closed")
        self._file.write(_format_line(timestamp, T_world_cam) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def associate(
    t_a: np.ndarray, t_b: np.ndarray, max_diff: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-timestamp one-to-one association of two sets of stamps.

    Each a is paired with its nearest b; pairs with ``|t_a − t_b| > max_diff`` are dropped,
    and where several a pick the same b only the closest a keeps it (ties: the earlier).
    t_b need not be sorted. Returns (idx_a, idx_b), int64 arrays sorted by idx_a.
    """
    a = np.asarray(t_a, dtype=np.float64).reshape(-1)
    b = np.asarray(t_b, dtype=np.float64).reshape(-1)
    empty = np.zeros(0, dtype=np.int64)
    if a.size == 0 or b.size == 0:
        return empty, empty.copy()
    order_b = np.argsort(b, kind="stable")
    b_sorted = b[order_b]
    hi = np.clip(np.searchsorted(b_sorted, a, side="left"), 0, b.size - 1)
    lo = np.clip(hi - 1, 0, b.size - 1)
    d_hi = np.abs(b_sorted[hi] - a)
    d_lo = np.abs(b_sorted[lo] - a)
    pick = np.where(d_lo <= d_hi, lo, hi)
    diff = np.minimum(d_lo, d_hi)
    ok = diff <= max_diff  # NaN stamps fail this comparison and drop out
    idx_a = np.flatnonzero(ok)
    idx_b_sorted = pick[ok]
    diff = diff[ok]
    # One-to-one: for each b keep the a with the smallest difference (earliest on ties).
    order = np.lexsort((idx_a, diff, idx_b_sorted))
    first = np.ones(order.size, dtype=bool)
    first[1:] = idx_b_sorted[order][1:] != idx_b_sorted[order][:-1]
    keep = np.sort(order[first])
    return idx_a[keep].astype(np.int64), order_b[idx_b_sorted[keep]].astype(np.int64)
