"""Textured planes with exact geometry: tracker and back-end tests, benchmarks, warm-up.

Two views: the host image is smoothed multi-scale noise; the target is the host warped
through a known plane ``n·X = d`` (host frame) and pose ``T_target_host`` with bilinear
sampling (cv2.remap). A keyframe window: frames looking at the world plane ``Z = z`` with
an analytic texture (:func:`plane_keyframes`), the back end's test and warm-up scene.
"""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np

from flownorm_vo.geometry.lie import se3_exp, se3_inverse

K640 = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])


def texture(width: int, height: int, seed: int) -> np.ndarray:
    """(H, W) float32 smoothed noise on roughly 0..255 (several blur scales, fixed seed)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width), np.float64)
    for sigma, amp in ((2.0, 0.6), (5.0, 1.0), (12.0, 1.4)):
        n = rng.standard_normal((height, width))
        n = cv2.GaussianBlur(n, (0, 0), sigma)
        img += amp * n / n.std()
    img = 128.0 + 30.0 * img
    return np.clip(img, 0, 255).astype(np.float32)


def plane_idepth(K: np.ndarray, n: np.ndarray, d: float, u: np.ndarray, v: np.ndarray):
    """Host inverse depth of pixels (u, v) on the plane n·X = d (host frame)."""
    rx = (u - K[0, 2]) / K[0, 0]
    ry = (v - K[1, 2]) / K[1, 1]
    return (n[0] * rx + n[1] * ry + n[2]) / d


def warp_plane(host: np.ndarray, K: np.ndarray, n: np.ndarray, d: float,
               T_target_host: np.ndarray) -> np.ndarray:
    """Target image (H, W) float32 of the textured plane seen from T_target_host."""
    h, w = host.shape
    T_ht = se3_inverse(np.ascontiguousarray(T_target_host))
    R, t = T_ht[:3, :3], T_ht[:3, 3]
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    rh = rays @ R.T
    lam = (d - n @ t) / (rh @ n)
    X = lam[..., None] * rh + t
    mx = (K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]).astype(np.float32)
    my = (K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]).astype(np.float32)
    return cv2.remap(host, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def select_points(grad_sq: np.ndarray, block: int = 12, margin: int = 8):
    """One point per block at its largest gradient (a crude stand-in for DSO's selector)."""
    h, w = grad_sq.shape
    us, vs = [], []
    for y0 in range(margin, h - margin - block + 1, block):
        for x0 in range(margin, w - margin - block + 1, block):
            patch = grad_sq[y0:y0 + block, x0:x0 + block]
            k = int(np.argmax(patch))
            us.append(x0 + k % block)
            vs.append(y0 + k // block)
    return np.array(us, float), np.array(vs, float)


def pose(v: tuple[float, float, float], w_deg: tuple[float, float, float]) -> np.ndarray:
    """T (4,4) = exp((v, ω)) with ω given in degrees."""
    xi = np.array([*v, *np.deg2rad(w_deg)], float)
    return se3_exp(xi)


class OracleFlow:
    """Ground-truth flow positions of host pixels under a known pose and plane (tests and
    benchmarks; implements the tracker's FlowPositions protocol)."""

    def __init__(self, K: np.ndarray, n: np.ndarray, d: float, T_target_host: np.ndarray,
                 sigma: float = 0.5, bias: tuple[float, float] = (0.0, 0.0)) -> None:
        self.K, self.n, self.d, self.T = K, n, d, T_target_host
        self.sigma, self.bias = sigma, bias

    def positions_at_level(self, u, v, level, image_size):
        s = 0.5**level
        u0 = (u + 0.5) / s - 0.5
        v0 = (v + 0.5) / s - 0.5
        idp = plane_idepth(self.K, self.n, self.d, u0, v0)
        rays = np.stack([(u0 - self.K[0, 2]) / self.K[0, 0], (v0 - self.K[1, 2]) / self.K[1, 1],
                         np.ones_like(u0)])
        q = self.T[:3, :3] @ rays + self.T[:3, 3:4] * idp
        pu = self.K[0, 0] * q[0] / q[2] + self.K[0, 2] + self.bias[0]
        pv = self.K[1, 1] * q[1] / q[2] + self.K[1, 2] + self.bias[1]
        return (pu + 0.5) * s - 0.5, (pv + 0.5) * s - 0.5

    def sigma_at_level(self, level, image_size):
        return self.sigma * 0.5**level


def world_plane_texture(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Intensity (0..255) of the world plane at (X, Y): smooth sinusoids, rich gradients."""
    return (120 + 50 * np.sin(3.1 * X + 0.4) * np.cos(2.7 * Y - 0.3)
            + 30 * np.sin(9.0 * X - 6.0 * Y) + 20 * np.cos(7.0 * Y + 5.0 * X))


def _rays_world(T_world_cam: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray
                ) -> np.ndarray:
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return d @ T_world_cam[:3, :3].T


def render_world_plane(T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                       plane_z: float = 3.0) -> np.ndarray:
    """(height, width) float32 image of the plane ``Z = plane_z`` seen from T_world_cam."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    dw = _rays_world(T_world_cam, K, x, y)
    o = T_world_cam[:3, 3]
    s = (plane_z - o[2]) / dw[..., 2]
    return world_plane_texture(o[0] + s * dw[..., 0], o[1] + s * dw[..., 1]).astype(np.float32)


def world_plane_idepth(T_world_cam: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray,
                       plane_z: float = 3.0) -> np.ndarray:
    """True inverse depth (1 / z_cam) of pixels (u, v) on the plane ``Z = plane_z``."""
    return _rays_world(T_world_cam, K, u, v)[:, 2] / (plane_z - T_world_cam[2, 3])


def plane_keyframes(rng: np.random.Generator, K: np.ndarray, width: int, height: int,
                    n_frames: int = 3, n_per: int = 25, plane_z: float = 3.0,
                    margin: int = 20) -> list[SimpleNamespace]:
    """A keyframe window (``state.Keyframe``-like) on the world plane with true inverse
    depths: frame 0 at the origin, the others perturbed (se(3) translation part σ 0.08,
    rotation σ 0.02 rad); ``n_per`` random points per keyframe ``margin`` px inside the image."""
    from flownorm_vo.frontend.pyramid import Pyramid
    from flownorm_vo.state import ActivePoints

    kfs = []
    for f in range(n_frames):
        xi = np.zeros(6)
        if f:
            xi[:3] = rng.normal(0, 0.08, 3)
            xi[3:] = rng.normal(0, 0.02, 3)
        T = se3_exp(xi)
        u = rng.integers(margin, width - margin, n_per).astype(np.float64)
        v = rng.integers(margin, height - margin, n_per).astype(np.float64)
        pts = ActivePoints(u, v, world_plane_idepth(T, K, u, v, plane_z))
        img = render_world_plane(T, K, width, height, plane_z)
        kfs.append(SimpleNamespace(frame_index=10 * f, T_world_cam=T, affine=np.zeros(2),
                                   pyramid=Pyramid(img, K), active=pts, points_out=0))
    return kfs
