"""The sliding window's state: what is kept of every frame, the keyframes and their points.

Shared by the front end (which fills immature points and tracks against the newest
keyframe), the back end (the mapper and the bundle adjustment, which activate, refine and
marginalise) and the frame loop (:mod:`flownorm_vo.system`). Plain records, no behaviour
beyond bookkeeping, so every layer can import them without importing each other.

Conventions: ``T_world_cam`` is camera-to-world; ``affine`` is the absolute brightness
``(A, B)`` with ``I_frame ≈ exp(A)·I_first + B`` (exposure folded in); point pixels are
level-0 host pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flownorm_vo.frontend.immature import ImmaturePoints
from flownorm_vo.frontend.pyramid import Pyramid


@dataclass
class ActivePoints:
    """Active points of one host keyframe (structure of arrays, level-0 host pixels)."""

    u: np.ndarray
    v: np.ndarray
    idepth: np.ndarray

    @classmethod
    def empty(cls) -> ActivePoints:
        z = np.zeros(0, np.float64)
        return cls(z.copy(), z.copy(), z.copy())

    def __len__(self) -> int:
        return int(self.u.shape[0])

    def append(self, u: np.ndarray, v: np.ndarray, idepth: np.ndarray) -> None:
        self.u = np.concatenate([self.u, np.asarray(u, np.float64)])
        self.v = np.concatenate([self.v, np.asarray(v, np.float64)])
        self.idepth = np.concatenate([self.idepth, np.asarray(idepth, np.float64)])

    def subset(self, idx: np.ndarray) -> ActivePoints:
        """The points ``idx`` (indices or a boolean mask), as copies."""
        return ActivePoints(self.u[idx].copy(), self.v[idx].copy(), self.idepth[idx].copy())


@dataclass
class Keyframe:
    """A keyframe of the window: its image pyramid, pose, brightness and points."""

    frame_index: int
    timestamp: float
    pyramid: Pyramid
    T_world_cam: np.ndarray
    affine: np.ndarray  # absolute (A, B)
    immature: ImmaturePoints
    active: ActivePoints = field(default_factory=ActivePoints.empty)
    #: (A, B) the BA pulls towards when exposures are known: (log t/t₀, 0) with t₀ the
    #: exposure of the map's first keyframe (DSO's photometric mode 0); None: the tracked one
    affine_prior: np.ndarray | None = None
    #: active points that left (marginalised or dropped): DSO's points-remaining rule
    points_out: int = 0

    def release(self) -> None:
        """Drop the image data of a keyframe that left the window (memory stays flat)."""
        self.pyramid = None  # type: ignore[assignment]
        self.immature = self.immature.subset(np.zeros(len(self.immature), bool))
        self.active = ActivePoints.empty()


@dataclass
class FrameShell:
    """What is kept of every tracked frame (DSO's FrameShell): pose and brightness."""

    frame_index: int
    timestamp: float
    T_world_cam: np.ndarray
    affine: np.ndarray
    exposure: float | None
