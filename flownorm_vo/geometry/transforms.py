"""Thin Python types over the Lie-group kernels, and quaternion ↔ rotation conversions.

Convention:
    Quaternions are ``(qx, qy, qz, qw)`` (scalar last, as in TUM files), Hamilton
    product, unit norm; ``rot_to_quat`` returns the canonical sign ``qw ≥ 0``.
    se(3) tangents are ``(v, ω)``; sim(3) tangents are ``(v, ω, σ)`` with ``s = e^σ``.
    ``A @ B`` composes (apply B first), ``T @ points`` maps (N,3) or (3,) points.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flownorm_vo.geometry import lie

_ORTHO_ATOL = 1e-6


def _as_float64(a: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def quat_to_rot(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions: (4,) → (3,3) or (N,4) → (N,3,3), float64.

    The quaternions are normalised first; a (near) zero quaternion raises ValueError.
    Convention: ``q = (qx, qy, qz, qw)``.
    """
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape[-1:] != (4,) or q.ndim not in (1, 2):
        raise ValueError(f"quat_to_rot: expected (4,) or (N,4), got {q.shape}")
    single = q.ndim == 1
    q = np.atleast_2d(q)
    norm = np.linalg.norm(q, axis=1)
    if np.any(~(norm > 1e-12)):
        raise ValueError("quat_to_rot: zero or non-finite quaternion")
    x, y, z, w = (q / norm[:, None]).T
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[:, 0, 1] = 2.0 * (x * y - z * w)
    R[:, 0, 2] = 2.0 * (x * z + y * w)
    R[:, 1, 0] = 2.0 * (x * y + z * w)
    R[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[:, 1, 2] = 2.0 * (y * z - x * w)
    R[:, 2, 0] = 2.0 * (x * z - y * w)
    R[:, 2, 1] = 2.0 * (y * z + x * w)
    R[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R[0] if single else R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(qx, qy, qz, qw)`` of rotation matrices: (3,3) → (4,), (N,3,3) → (N,4).

    Shepperd's method (largest of 1 + tr, 1 + 2R_ii − tr picks the stable formula), then
    normalised and made canonical: qw ≥ 0, and for qw = 0 the first non-zero of
    (qx, qy, qz) is positive. Non-finite rotations give NaN quaternions.
    """
    M = np.asarray(R, dtype=np.float64)
    if M.shape[-2:] != (3, 3) or M.ndim not in (2, 3):
        raise ValueError(f"rot_to_quat: expected (3,3) or (N,3,3), got {M.shape}")
    single = M.ndim == 2
    M = M.reshape(-1, 3, 3)
    m00, m11, m22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    tr = m00 + m11 + m22
    # Candidates ∝ 4·q_k · q for the four choices of the dominant component k.
    cand = np.empty((M.shape[0], 4, 4))  # [n, choice, xyzw]
    cand[:, 0] = np.stack(
        [M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1], 1.0 + tr], -1
    )
    cand[:, 1] = np.stack(
        [1.0 + m00 - m11 - m22, M[:, 0, 1] + M[:, 1, 0], M[:, 0, 2] + M[:, 2, 0],
         M[:, 2, 1] - M[:, 1, 2]], -1
    )
    cand[:, 2] = np.stack(
        [M[:, 0, 1] + M[:, 1, 0], 1.0 - m00 + m11 - m22, M[:, 1, 2] + M[:, 2, 1],
         M[:, 0, 2] - M[:, 2, 0]], -1
    )
    cand[:, 3] = np.stack(
        [M[:, 0, 2] + M[:, 2, 0], M[:, 1, 2] + M[:, 2, 1], 1.0 - m00 - m11 + m22,
         M[:, 1, 0] - M[:, 0, 1]], -1
    )
    key = np.stack([tr, m00, m11, m22], -1)
    finite = np.all(np.isfinite(key), axis=1)
    choice = np.argmax(np.where(finite[:, None], key, 0.0), axis=1)
    q = cand[np.arange(M.shape[0]), choice]
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    # Canonical sign: qw > 0, or (qw == 0 and first non-zero vector component > 0).
    first_nz = np.argmax(q[:, :3] != 0.0, axis=1)
    lead = np.where(q[:, 3] != 0.0, q[:, 3], q[np.arange(q.shape[0]), first_nz])
    q = np.where((lead < 0.0)[:, None], -q, q)
    q[~finite] = np.nan
    return q[0] if single else q


def _apply(M: np.ndarray, other: np.ndarray) -> np.ndarray:
    pts = np.asarray(other, dtype=np.float64)
    if pts.shape == (3,):
        return M[:3, :3] @ pts + M[:3, 3]
    if pts.ndim == 2 and pts.shape[1] == 3:
        return lie.se3_transform_points(M, np.ascontiguousarray(pts))
    raise ValueError(f"can only apply to (3,) or (N,3) points, got {pts.shape}")


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=np.float64, order="C", copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class SE3:
    """Rigid transform held as a read-only (4,4) float64 matrix ``[[R, t], [0, 1]]``.

    Build with ``SE3.from_matrix`` (validated), ``SE3.from_rt``, ``SE3.exp`` or
    ``SE3.from_quaternion_translation``; ``SE3(matrix)`` trusts its argument.
    """

    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _frozen(_as_float64(self.matrix, (4, 4), "SE3")))

    @staticmethod
    def identity() -> SE3:
        return SE3(np.eye(4))

    @staticmethod
    def exp(xi: np.ndarray) -> SE3:
        """SE(3) element of the tangent xi = (v, ω) (6,)."""
        return SE3(lie.se3_exp(_as_float64(xi, (6,), "SE3.exp")))

    @staticmethod
    def from_rt(R: np.ndarray, t: np.ndarray) -> SE3:
        M = np.eye(4)
        M[:3, :3] = _as_float64(R, (3, 3), "R")
        M[:3, 3] = _as_float64(t, (3,), "t")
        return SE3(M)

    @staticmethod
    def from_matrix(M: np.ndarray, atol: float = _ORTHO_ATOL) -> SE3:
        """Validated construction: R orthonormal with det +1 and last row [0, 0, 0, 1]."""
        A = _as_float64(M, (4, 4), "SE3.from_matrix")
        R = A[:3, :3]
        if not np.all(np.isfinite(A)):
            raise ValueError("SE3.from_matrix: matrix has non-finite entries")
        if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) <= 0.0:
            raise ValueError("SE3.from_matrix: rotation block is not orthonormal with det +1")
        if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
            raise ValueError("SE3.from_matrix: last row is not [0, 0, 0, 1]")
        return SE3(A)

    @staticmethod
    def from_quaternion_translation(q_xyzw: np.ndarray, t: np.ndarray) -> SE3:
        """Transform from a quaternion ``(qx, qy, qz, qw)`` (normalised here) and t (3,)."""
        return SE3.from_rt(quat_to_rot(_as_float64(q_xyzw, (4,), "q_xyzw")), t)

    def log(self) -> np.ndarray:
        """Tangent (6,) = (v, ω)."""
        return lie.se3_log(self.matrix)

    def inverse(self) -> SE3:
        return SE3(lie.se3_inverse(self.matrix))

    def adjoint(self) -> np.ndarray:
        """(6,6) adjoint for (v, ω): ``T exp(xi) T⁻¹ = exp(Ad xi)``."""
        return lie.se3_adjoint(self.matrix)

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3].copy()

    @property
    def translation(self) -> np.ndarray:
        return self.matrix[:3, 3].copy()

    def quaternion_xyzw(self) -> np.ndarray:
        """Canonical (qw ≥ 0) unit quaternion (4,) of the rotation."""
        return rot_to_quat(self.matrix[:3, :3])

    def __matmul__(self, other: SE3 | np.ndarray) -> SE3 | np.ndarray:
        if isinstance(other, SE3):
            return SE3(lie.se3_compose(self.matrix, other.matrix))
        if isinstance(other, Sim3):
            return NotImplemented
        return _apply(self.matrix, other)

    def __repr__(self) -> str:
        return f"SE3(t={self.translation.tolist()}, q_xyzw={self.quaternion_xyzw().tolist()})"


@dataclass(frozen=True, eq=False)
class Sim3:
    """Similarity transform held as a read-only (4,4) matrix ``[[s·R, t], [0, 1]]``, s > 0."""

    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _frozen(_as_float64(self.matrix, (4, 4), "Sim3")))

    @staticmethod
    def identity() -> Sim3:
        return Sim3(np.eye(4))

    @staticmethod
    def exp(zeta: np.ndarray) -> Sim3:
        """Sim(3) element of the tangent zeta = (v, ω, σ) (7,), scale e^σ."""
        return Sim3(lie.sim3_exp(_as_float64(zeta, (7,), "Sim3.exp")))

    @staticmethod
    def from_rts(R: np.ndarray, t: np.ndarray, s: float) -> Sim3:
        """``p ↦ s·R·p + t``."""
        if not s > 0.0:
            raise ValueError(f"Sim3: scale must be > 0, got {s}")
        M = np.eye(4)
        M[:3, :3] = float(s) * _as_float64(R, (3, 3), "R")
        M[:3, 3] = _as_float64(t, (3,), "t")
        return Sim3(M)

    @staticmethod
    def from_se3(T: SE3, s: float = 1.0) -> Sim3:
        return Sim3.from_rts(T.rotation, T.translation, s)

    @staticmethod
    def from_matrix(M: np.ndarray, atol: float = _ORTHO_ATOL) -> Sim3:
        """Validated construction: top-left block = s·R with s > 0, R orthonormal, det +1."""
        A = _as_float64(M, (4, 4), "Sim3.from_matrix")
        if not np.all(np.isfinite(A)):
            raise ValueError("Sim3.from_matrix: matrix has non-finite entries")
        s = lie.sim3_scale(A)
        if not s > 0.0:
            raise ValueError("Sim3.from_matrix: scale (cube root of det) is not positive")
        R = A[:3, :3] / s
        if not np.allclose(R.T @ R, np.eye(3), atol=atol):
            raise ValueError("Sim3.from_matrix: rotation block is not s·(orthonormal)")
        if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
            raise ValueError("Sim3.from_matrix: last row is not [0, 0, 0, 1]")
        return Sim3(A)

    def log(self) -> np.ndarray:
        """Tangent (7,) = (v, ω, σ)."""
        return lie.sim3_log(self.matrix)

    def inverse(self) -> Sim3:
        return Sim3(lie.sim3_inverse(self.matrix))

    def adjoint(self) -> np.ndarray:
        """(7,7) adjoint for (v, ω, σ): ``S exp(zeta) S⁻¹ = exp(Ad zeta)``."""
        return lie.sim3_adjoint(self.matrix)

    @property
    def scale(self) -> float:
        return float(lie.sim3_scale(self.matrix))

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3] / self.scale

    @property
    def translation(self) -> np.ndarray:
        return self.matrix[:3, 3].copy()

    def quaternion_xyzw(self) -> np.ndarray:
        return rot_to_quat(self.rotation)

    def __matmul__(self, other: Sim3 | SE3 | np.ndarray) -> Sim3 | np.ndarray:
        if isinstance(other, (Sim3, SE3)):
            return Sim3(lie.se3_compose(self.matrix, other.matrix))
        return _apply(self.matrix, other)

    def __rmatmul__(self, other: SE3) -> Sim3:
        if isinstance(other, SE3):
            return Sim3(lie.se3_compose(other.matrix, self.matrix))
        return NotImplemented

    def __repr__(self) -> str:
        q = self.quaternion_xyzw().tolist()
        return f"Sim3(s={self.scale}, t={self.translation.tolist()}, q_xyzw={q})"


def reproject(
    Kinv: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, idepth: np.ndarray,
    T_target_host: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Host pixels with inverse depth → target pixels and inverse depth (−1 behind)."""
    rays = Kinv @ np.stack([u, v, np.ones_like(u)])
    R, t = T_target_host[:3, :3], T_target_host[:3, 3:4]
    p = R @ rays + t * idepth[None, :]  # homogeneous point scaled by idepth
    with np.errstate(divide="ignore", invalid="ignore"):
        z = p[2]
        uu = K[0, 0] * p[0] / z + K[0, 2]
        vv = K[1, 1] * p[1] / z + K[1, 2]
        d = idepth / z
    return uu, vv, np.where(z > 0, d, -1.0)
