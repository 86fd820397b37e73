"""Sinks the system calls: trajectory files, run summary, point cloud, progress bar."""

from flownorm_vo.output.base import FrameResult, KeyframeRecord, Sink, SinkGroup

__all__ = ["FrameResult", "KeyframeRecord", "Sink", "SinkGroup"]
