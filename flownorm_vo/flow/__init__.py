"""Flow sources (oracle, OpenCV DIS, network), flow fields and flow metrics.

See docs/flow.md for the interface and its unit conventions.
"""

from flownorm_vo.flow.base import FlowField, FlowSource, resize_flow
from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.metrics import epe, fl_all, rms_epe
from flownorm_vo.flow.oracle import (
    OracleFlowSource,
    fill_invalid,
    flow_from_depth,
    flow_from_homography,
)

__all__ = [
    "DisFlowSource",
    "FlowField",
    "FlowSource",
    "OracleFlowSource",
    "epe",
    "fill_invalid",
    "fl_all",
    "flow_from_depth",
    "flow_from_homography",
    "resize_flow",
    "rms_epe",
]
