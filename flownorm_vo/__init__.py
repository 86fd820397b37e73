"""flownorm-vo: monocular direct visual odometry with FlowNorm."""

__version__ = "0.1.0"
