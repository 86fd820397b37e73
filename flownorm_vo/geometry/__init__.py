"""geometry: Lie groups (numba kernels in ``lie``), SE3/Sim3 types and quaternions."""

from flownorm_vo.geometry.lie import (
    se3_adjoint,
    se3_compose,
    se3_exp,
    se3_inverse,
    se3_log,
    se3_transform_points,
    sim3_adjoint,
    sim3_exp,
    sim3_inverse,
    sim3_log,
    so3_exp,
    so3_hat,
    so3_left_jacobian,
    so3_left_jacobian_inverse,
    so3_log,
)
from flownorm_vo.geometry.transforms import SE3, Sim3, quat_to_rot, rot_to_quat

__all__ = [
    "SE3",
    "Sim3",
    "quat_to_rot",
    "rot_to_quat",
    "se3_adjoint",
    "se3_compose",
    "se3_exp",
    "se3_inverse",
    "se3_log",
    "se3_transform_points",
    "sim3_adjoint",
    "sim3_exp",
    "sim3_inverse",
    "sim3_log",
    "so3_exp",
    "so3_hat",
    "so3_left_jacobian",
    "so3_left_jacobian_inverse",
    "so3_log",
]
