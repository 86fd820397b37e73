"""Lie-group kernels vs numpy/scipy twins, round trips, identities and Jacobians."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.spatial.transform import Rotation

from flownorm_vo.geometry import lie
from flownorm_vo.geometry.transforms import SE3, Sim3, quat_to_rot, rot_to_quat


def assert_close(actual, desired, atol: float, rtol: float = 0.0) -> None:
    """assert_allclose with rtol 0 by default, so ``atol`` is the real bound."""
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=atol)


# ---------------------------------------------------------------- numpy reference twins


def hat_ref(w: np.ndarray) -> np.ndarray:
    return np.cross(np.eye(3), w)  # row i is e_i × w, which is row i of w^


def se3_generator(xi: np.ndarray) -> np.ndarray:
    G = np.zeros((4, 4))
    G[:3, :3] = hat_ref(xi[3:])
    G[:3, 3] = xi[:3]
    return G


def sim3_generator(zeta: np.ndarray) -> np.ndarray:
    G = se3_generator(zeta[:6])
    G[:3, :3] += zeta[6] * np.eye(3)
    return G


def se3_exp_ref(xi: np.ndarray) -> np.ndarray:
    return sla.expm(se3_generator(xi))


def sim3_exp_ref(zeta: np.ndarray) -> np.ndarray:
    return sla.expm(sim3_generator(zeta))


def se3_log_ref(T: np.ndarray) -> np.ndarray:
    G = np.real(sla.logm(T))
    return np.array([G[0, 3], G[1, 3], G[2, 3], G[2, 1], G[0, 2], G[1, 0]])


def sim3_log_ref(S: np.ndarray) -> np.ndarray:
    G = np.real(sla.logm(S))
    sigma = np.trace(G[:3, :3]) / 3.0
    return np.array([G[0, 3], G[1, 3], G[2, 3], G[2, 1], G[0, 2], G[1, 0], sigma])


def random_rotvec(rng: np.random.Generator, angle: float) -> np.ndarray:
    n = rng.normal(size=3)
    return angle * n / np.linalg.norm(n)


def random_xi(rng: np.random.Generator, angle: float | None = None) -> np.ndarray:
    if angle is None:
        angle = rng.uniform(0.0, 3.0)
    return np.concatenate([rng.normal(size=3), random_rotvec(rng, angle)])


def random_zeta(rng: np.random.Generator, angle: float | None = None, sigma: float | None = None):
    xi = random_xi(rng, angle)
    return np.concatenate([xi, [rng.uniform(-1.5, 1.5) if sigma is None else sigma]])


ANGLES = [0.0, 1e-12, 1e-8, 1e-5, 1e-3, 9.9e-3, 1.01e-2, 0.1, 1.0, 2.0, 2.5, 3.0]
NEAR_PI = [np.pi - 1e-2, np.pi - 1e-5, np.pi - 1e-9, np.pi]


# ---------------------------------------------------------------- SO(3)


def test_hat_matches_cross_product() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        w, x = rng.normal(size=3), rng.normal(size=3)
        assert_close(lie.so3_hat(w) @ x, np.cross(w, x), atol=1e-15)
        assert_close(hat_ref(w), lie.so3_hat(w), atol=0)


@pytest.mark.parametrize("angle", ANGLES + NEAR_PI)
def test_so3_exp_matches_scipy_and_log_round_trips(angle: float) -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        w = random_rotvec(rng, angle)
        R = lie.so3_exp(w)
        assert_close(R, Rotation.from_rotvec(w).as_matrix(), atol=2e-15)
        assert_close(R.T @ R, np.eye(3), atol=2e-15)
        w2 = lie.so3_log(R)
        if angle < np.pi - 1e-6:
            assert_close(w2, w, atol=1e-12 if angle < 3.0 else 1e-10)
        else:  # at π the sign of the axis is ambiguous; the rotation is not
            assert abs(np.linalg.norm(w2) - angle) < 1e-7
        assert_close(lie.so3_exp(w2), R, atol=1e-14)


def test_so3_log_noisy_rotation_near_pi_is_stable() -> None:
    # A slightly non-orthonormal R at exactly π (as read from a file) still gives the axis.
    n = np.array([0.6, 0.0, 0.8])
    R = lie.so3_exp(np.pi * n) + 1e-9 * np.random.default_rng(2).normal(size=(3, 3))
    w = lie.so3_log(R)
    assert abs(abs(np.dot(w / np.linalg.norm(w), n)) - 1.0) < 1e-8
    assert abs(np.linalg.norm(w) - np.pi) < 1e-8


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for k in range(x.size):
        d = np.zeros_like(x)
        d[k] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("angle", [0.0, 1e-4, 5e-3, 0.02, 0.7, 2.0, 3.0])
def test_so3_left_jacobian_vs_central_differences(angle: float) -> None:
    # exp(w + δ) ≈ exp(J_l(w) δ) exp(w)  ⇒  d/dδ log(exp(w + δ) exp(w)ᵀ)|₀ = J_l(w).
    rng = np.random.default_rng(3)
    w = random_rotvec(rng, angle)
    R0 = lie.so3_exp(w)
    J_num = numeric_jacobian(lambda d: lie.so3_log(lie.so3_exp(w + d) @ R0.T), np.zeros(3))
    assert_close(lie.so3_left_jacobian(w), J_num, atol=1e-8)
    # d/dε log(exp(ε) R)|₀ = J_l⁻¹(log R).
    J_inv_num = numeric_jacobian(lambda e: lie.so3_log(lie.so3_exp(e) @ R0), np.zeros(3))
    assert_close(lie.so3_left_jacobian_inverse(w), J_inv_num, atol=1e-7)
    assert_close(
        lie.so3_left_jacobian(w) @ lie.so3_left_jacobian_inverse(w), np.eye(3), atol=1e-12
    )


@pytest.mark.parametrize("angle", [0.0, 1e-6, 5e-3, 9.9e-3, 1.01e-2, 0.3, 2.0, 3.1])
def test_so3_left_jacobian_matches_integral_twin(angle: float) -> None:
    # J_l(w) = ∫₀¹ exp(τ w^) dτ (Gauss-Legendre quadrature of Rodrigues), to machine precision.
    rng = np.random.default_rng(17)
    w = random_rotvec(rng, angle)
    nodes, weights = np.polynomial.legendre.leggauss(30)
    J_ref = sum(
        0.5 * wt * Rotation.from_rotvec(0.5 * (x + 1) * w).as_matrix()
        for x, wt in zip(nodes, weights)
    )
    assert_close(lie.so3_left_jacobian(w), J_ref, atol=2e-15)
    assert_close(lie.so3_left_jacobian_inverse(w), np.linalg.inv(J_ref), atol=1e-13)


# ---------------------------------------------------------------- SE(3)


@pytest.mark.parametrize("angle", ANGLES)
def test_se3_exp_log_match_expm_logm(angle: float) -> None:
    rng = np.random.default_rng(4)
    for _ in range(5):
        xi = random_xi(rng, angle)
        T = lie.se3_exp(xi)
        assert_close(T, se3_exp_ref(xi), atol=1e-13)
        assert_close(lie.se3_log(T), xi, atol=1e-11)
        if angle > 1e-6:  # logm itself is inaccurate at a defective (near-identity) matrix
            assert_close(lie.se3_log(T), se3_log_ref(T), atol=1e-8)


@pytest.mark.parametrize("angle", NEAR_PI)
def test_se3_log_near_pi_round_trips(angle: float) -> None:
    rng = np.random.default_rng(5)
    for _ in range(5):
        T = lie.se3_exp(random_xi(rng, angle))
        assert_close(lie.se3_exp(lie.se3_log(T)), T, atol=1e-9)


def test_se3_group_identities() -> None:
    rng = np.random.default_rng(6)
    for _ in range(10):
        A = lie.se3_exp(random_xi(rng))
        B = lie.se3_exp(random_xi(rng))
        assert_close(lie.se3_compose(A, B), A @ B, atol=1e-14)
        assert_close(lie.se3_compose(A, lie.se3_inverse(A)), np.eye(4), atol=1e-14)
        assert_close(lie.se3_inverse(A), np.linalg.inv(A), atol=1e-13)
        P = rng.normal(size=(7, 3))
        assert_close(
            lie.se3_transform_points(A, P), P @ A[:3, :3].T + A[:3, 3], atol=1e-14
        )
    assert lie.se3_transform_points(np.eye(4), np.zeros((0, 3))).shape == (0, 3)


def test_se3_adjoint_identity_and_derivative() -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        T = lie.se3_exp(random_xi(rng))
        Ad = lie.se3_adjoint(T)
        xi = 0.3 * random_xi(rng, 0.5)
        # T exp(xi) T⁻¹ == exp(Ad xi)
        assert_close(
            T @ lie.se3_exp(xi) @ lie.se3_inverse(T), lie.se3_exp(Ad @ xi), atol=1e-12
        )
        # d/dε log(T exp(ε) T⁻¹)|₀ == Ad_T
        J = numeric_jacobian(
            lambda e, T=T: lie.se3_log(T @ lie.se3_exp(e) @ lie.se3_inverse(T)), np.zeros(6)
        )
        assert_close(J, Ad, atol=1e-7)
        assert_close(lie.se3_adjoint(lie.se3_inverse(T)), np.linalg.inv(Ad),
                                   atol=1e-12)


def test_se3_log_derivative_at_identity_is_identity_and_jl_translation() -> None:
    # d/dε log(exp(ε) T)|₀ at T = exp((0, w)): the rotation block is J_l⁻¹(w).
    rng = np.random.default_rng(8)
    w = random_rotvec(rng, 1.2)
    T = lie.se3_exp(np.concatenate([np.zeros(3), w]))
    J = numeric_jacobian(lambda e: lie.se3_log(lie.se3_exp(e) @ T), np.zeros(6))
    assert_close(J[3:, 3:], lie.so3_left_jacobian_inverse(w), atol=1e-7)
    assert_close(J[3:, :3], 0.0, atol=1e-7)
    # translation of exp((v, w)) is J_l(w) v
    v = rng.normal(size=3)
    assert_close(
        lie.se3_exp(np.concatenate([v, w]))[:3, 3], lie.so3_left_jacobian(w) @ v, atol=1e-14
    )


# ---------------------------------------------------------------- Sim(3)


@pytest.mark.parametrize("angle", ANGLES)
@pytest.mark.parametrize("sigma", [0.0, 1e-12, 1e-9, -1e-6, 1e-3, -0.02, 0.5, -1.5, 2.5, -4.0])
def test_sim3_exp_log_match_expm(angle: float, sigma: float) -> None:
    rng = np.random.default_rng(9)
    zeta = random_zeta(rng, angle, sigma)
    S = lie.sim3_exp(zeta)
    S_ref = sim3_exp_ref(zeta)
    assert_close(S, S_ref, atol=1e-13 * max(1.0, np.abs(S_ref).max()), rtol=1e-12)
    assert_close(lie.sim3_log(S), zeta, atol=1e-10)


def test_sim3_log_matches_logm_and_near_pi_round_trip() -> None:
    rng = np.random.default_rng(10)
    for _ in range(10):
        S = lie.sim3_exp(random_zeta(rng, rng.uniform(0.1, 2.8)))
        assert_close(lie.sim3_log(S), sim3_log_ref(S), atol=1e-8)
    for angle in NEAR_PI:
        S = lie.sim3_exp(random_zeta(rng, angle))
        assert_close(lie.sim3_exp(lie.sim3_log(S)), S, atol=1e-9)


def test_sim3_w_is_the_integral_of_exp() -> None:
    # W = ∫₀¹ exp(τ(σI + ω^)) dτ, checked by Gauss-Legendre quadrature of expm.
    rng = np.random.default_rng(11)
    nodes, weights = np.polynomial.legendre.leggauss(30)
    cases = [(0.0, 0.0), (1e-3, 0.7), (9.9e-3, -0.3), (1.01e-2, 0.0), (0.5, -1e-10), (2.0, 1.3)]
    for angle, sigma in cases:
        w = random_rotvec(rng, angle)
        A = lie.so3_hat(w) + sigma * np.eye(3)
        W_ref = sum(0.5 * wt * sla.expm(0.5 * (x + 1) * A) for x, wt in zip(nodes, weights))
        a0, c1, c2 = lie.sim3_w_coefficients(float(np.linalg.norm(w)), sigma)
        Wh = lie.so3_hat(w)
        assert_close(a0 * np.eye(3) + c1 * Wh + c2 * Wh @ Wh, W_ref, atol=1e-14)


def test_sim3_group_identities_and_adjoint() -> None:
    rng = np.random.default_rng(12)
    for _ in range(5):
        S = lie.sim3_exp(random_zeta(rng))
        assert_close(lie.sim3_inverse(S), np.linalg.inv(S), atol=1e-12)
        assert_close(lie.se3_compose(S, lie.sim3_inverse(S)), np.eye(4),
                                   atol=1e-13)
        Ad = lie.sim3_adjoint(S)
        z = 0.3 * random_zeta(rng, 0.5)
        assert_close(
            S @ lie.sim3_exp(z) @ lie.sim3_inverse(S), lie.sim3_exp(Ad @ z), atol=1e-11
        )
        J = numeric_jacobian(
            lambda e, S=S: lie.sim3_log(S @ lie.sim3_exp(e) @ lie.sim3_inverse(S)), np.zeros(7)
        )
        assert_close(J, Ad, atol=1e-6)


def test_se3_is_sim3_with_zero_sigma() -> None:
    rng = np.random.default_rng(13)
    xi = random_xi(rng)
    assert_close(lie.sim3_exp(np.append(xi, 0.0)), lie.se3_exp(xi), atol=1e-14)
    assert_close(lie.sim3_adjoint(lie.se3_exp(xi))[:6, :6],
                               lie.se3_adjoint(lie.se3_exp(xi)), atol=1e-14)


# ---------------------------------------------------------------- quaternions and types


def test_quaternions_match_scipy_and_are_canonical() -> None:
    rng = np.random.default_rng(14)
    q = rng.normal(size=(200, 4))
    q[:3] = [[1, 0, 0, 0], [0, 0, 0, -1], [0, -1, 0, 0]]  # π rotations and identity sign
    R = quat_to_rot(q)
    assert_close(R, Rotation.from_quat(q).as_matrix(), atol=1e-14)
    q2 = rot_to_quat(R)
    assert np.all(q2[:, 3] >= 0.0)
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    qn = np.where(qn[:, 3:4] < 0, -qn, qn)
    qn[2] = [0, 1, 0, 0]  # qw = 0: first non-zero vector component made positive
    assert_close(q2, qn, atol=1e-14)
    assert_close(quat_to_rot(q2[5]), R[5], atol=1e-14)
    assert_close(rot_to_quat(R[5]), q2[5], atol=0)
    with pytest.raises(ValueError):
        quat_to_rot(np.zeros(4))


def test_se3_type() -> None:
    rng = np.random.default_rng(15)
    xi = random_xi(rng)
    T = SE3.exp(xi)
    assert_close(T.log(), xi, atol=1e-12)
    P = rng.normal(size=(4, 3))
    assert_close(T @ P, P @ T.rotation.T + T.translation, atol=1e-14)
    assert_close(T @ P[0], (T @ P)[0], atol=1e-14)
    assert_close((T @ T.inverse()).matrix, np.eye(4), atol=1e-14)
    T2 = SE3.from_quaternion_translation(T.quaternion_xyzw(), T.translation)
    assert_close(T2.matrix, T.matrix, atol=1e-14)
    assert SE3.from_matrix(T.matrix).matrix is not T.matrix
    with pytest.raises(ValueError):
        T.matrix[0, 0] = 2.0  # read-only
    bad = T.matrix.copy()
    bad[:3, :3] *= 1.01
    with pytest.raises(ValueError, match="orthonormal"):
        SE3.from_matrix(bad)
    assert_close(SE3.identity().matrix, np.eye(4), atol=0)


def test_sim3_type() -> None:
    rng = np.random.default_rng(16)
    zeta = random_zeta(rng)
    S = Sim3.exp(zeta)
    assert S.scale == pytest.approx(np.exp(zeta[6]), rel=1e-13)
    assert_close(S.log(), zeta, atol=1e-11)
    P = rng.normal(size=(3, 3))
    assert_close(S @ P, S.scale * P @ S.rotation.T + S.translation, atol=1e-13)
    assert_close((S @ S.inverse()).matrix, np.eye(4), atol=1e-13)
    T = SE3.exp(random_xi(rng))
    assert isinstance(T @ S, Sim3) and isinstance(S @ T, Sim3)
    assert_close((T @ S).matrix, T.matrix @ S.matrix, atol=1e-13)
    S2 = Sim3.from_rts(S.rotation, S.translation, S.scale)
    assert_close(S2.matrix, S.matrix, atol=1e-13)
    Sim3.from_matrix(S.matrix)
    with pytest.raises(ValueError):
        Sim3.from_matrix(np.diag([1.0, 2.0, 1.0, 1.0]))


def test_kernels_compose_inside_numba() -> None:
    from numba import njit

    @njit(nogil=True)
    def relative_log(A: np.ndarray, B: np.ndarray) -> np.ndarray:
        return lie.se3_log(lie.se3_compose(lie.se3_inverse(A), B))

    rng = np.random.default_rng(18)
    A, B = lie.se3_exp(random_xi(rng)), lie.se3_exp(random_xi(rng))
    assert_close(relative_log(A, B), se3_log_ref(np.linalg.inv(A) @ B), atol=1e-8)
    # Non-contiguous views are accepted too.
    stack = np.stack([A, B], axis=2)
    assert_close(lie.so3_log(stack[:3, :3, 0]), lie.so3_log(A[:3, :3].copy()), atol=0)
