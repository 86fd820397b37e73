"""FlowRequests: what the tracker asks the flow worker for, and the one-frame lookahead.

Each new frame is submitted to the :class:`~flownorm_vo.flow.worker.FlowWorker`: with
``method: flownorm`` / ``flowinit`` for reference→frame flow (with the motion prior of the
constant-motion pose when ``flow.motion_prior`` is on), otherwise only to be encoded in
case it becomes a keyframe.

Lookahead (deterministic runs of recorded frames): once frame N is tracked and is not a
keyframe, the reference keyframe and the poses frame N+1's prediction is made from are
final, so N+1's flow can be asked for then, and DIS (or the network) runs while frame N
is mapped and N+1 is read, instead of while the tracker waits. The request is the one
frame N+1 would make itself (same host, prior and image), so the flow and the results
are identical; a prefetched request that does not match the frame then processed (the
reference changed, another image) is dropped.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flownorm_vo.config import FlowConfig
from flownorm_vo.flow.prior import MotionPrior
from flownorm_vo.frontend.reference_keyframe import TrackingReference


class FlowRequests:
    """Submits each frame's flow request; holds at most one prefetched request."""

    def __init__(self, worker: Any, method: str, cfg: FlowConfig, K: np.ndarray,
                 size: tuple[int, int]) -> None:
        self.worker = worker
        self.wants_flow = method in ("flownorm", "flowinit")
        self.cfg, self.K, self.size = cfg, K, size
        self._ahead: tuple[int, int, np.ndarray, Any] | None = None
        self.prefetched = 0  # requests made ahead and then used

    def request(self, index: int, image: np.ndarray, ref: TrackingReference,
                T_pred: np.ndarray, flow_given: bool = False) -> Any:
        """The future of reference→frame flow (None without a flow method or when the flow
        is given by the caller: the frame is then only encoded)."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and not flow_given and ahead[:2] == (index, ref.frame_index) \
                and ahead[2] is image:
            self.prefetched += 1
            return ahead[3]
        if flow_given or not self.wants_flow:
            self.worker.submit(index, image, None)
            return None
        return self.worker.submit(index, image, ref.frame_index, self._prior(ref, T_pred))

    def prefetch(self, index: int, image: np.ndarray, ref: TrackingReference,
                 T_pred: np.ndarray) -> None:
        """Ask now for the flow frame ``index`` will request against ``ref`` (see the
        module docstring); nothing without a flow method."""
        if self.wants_flow:
            fut = self.worker.submit(index, image, ref.frame_index, self._prior(ref, T_pred))
            self._ahead = (index, ref.frame_index, image, fut)

    def _prior(self, ref: TrackingReference, T_pred: np.ndarray) -> MotionPrior | None:
        """The flow the constant-motion prediction implies, when the prior is on."""
        if not self.cfg.motion_prior:
            return None
        return MotionPrior.from_points(ref.tracker.points[0], T_pred, self.K, self.size,
                                       self.cfg.prior_cell_px)
