"""Ground-truth ("oracle") flow: from depth and pose, from a homography, and as a flow source.

The oracle source hands back the flow it was given, optionally corrupted by a per-pair
bias and per-pixel noise, so experiments can dial the flow quality (flownorm.md §2's
"biased and noisy coarse flow").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flownorm_vo.errors import InputError
from flownorm_vo.flow.base import FlowField, sample_flow_bilinear

__all__ = [
    "OracleFlowSource",
    "fill_invalid",
    "flow_from_depth",
    "flow_from_homography",
]


def _pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(
        np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64), indexing="xy"
    )
    return u, v


def flow_from_depth(
    depth_host: np.ndarray,
    K: np.ndarray,
    T_target_host: np.ndarray,
    depth_target: np.ndarray | None = None,
    rel_tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow host → target from the host depth map and the relative pose.

    depth_host: (H, W) z-depth (not ray length) of the host camera; ≤ 0 or non-finite =
    no depth. K: (3, 3) pinhole in DSO pixel convention. T_target_host: (4, 4) maps
    host-camera to target-camera coordinates. depth_target: optional (H, W) target
    z-depth for the occlusion check: a pixel stays valid only if the target depth,
    bilinearly sampled at its projection, agrees with its transformed depth within
    ``rel_tol`` (relative). Sampling across a depth edge mixes depths and fails the test,
    which errs on the side of invalid.

    Returns flow (H, W, 2) float32 (zeros where invalid) and valid (H, W) bool (has depth,
    in front of the target camera, projects inside [−0.5, W−0.5) × [−0.5, H−0.5), and
    passes the occlusion check).
    """
    depth_host = np.asarray(depth_host, dtype=np.float64)
    if depth_host.ndim != 2:
        raise ValueError(f"depth_host must be (H, W), got {depth_host.shape}")
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_target_host, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_target_host (4, 4), got {K.shape}, {T.shape}")
    h, w = depth_host.shape
    u, v = _pixel_grid(w, h)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    has_depth = np.isfinite(depth_host) & (depth_host > 0.0)
    z = np.where(has_depth, depth_host, 1.0)
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    pt = pts @ T[:3, :3].T + T[:3, 3]
    zt = pt[..., 2]
    front = zt > 1e-9
    zt_safe = np.where(front, zt, 1.0)
    ut = fx * pt[..., 0] / zt_safe + cx
    vt = fy * pt[..., 1] / zt_safe + cy
    inside = (ut >= -0.5) & (ut < w - 0.5) & (vt >= -0.5) & (vt < h - 0.5)
    valid = has_depth & front & inside
    if depth_target is not None:
        depth_target = np.asarray(depth_target, dtype=np.float64)
        if depth_target.shape != depth_host.shape:
            raise ValueError(
                f"depth_target must match depth_host {depth_host.shape}, got {depth_target.shape}"
            )
        dt = np.where(np.isfinite(depth_target) & (depth_target > 0.0), depth_target, np.nan)
        grid = np.ascontiguousarray(np.stack([dt, dt], axis=-1), dtype=np.float32)
        idx = np.flatnonzero(valid)
        sampled = sample_flow_bilinear(grid, ut.ravel()[idx], vt.ravel()[idx])[:, 0]
        zt_v = zt.ravel()[idx]
        ok = np.isfinite(sampled) & (np.abs(sampled - zt_v) <= rel_tol * zt_v)
        valid_flat = valid.ravel().copy()
        valid_flat[idx[~ok]] = False
        valid = valid_flat.reshape(h, w)
    flow = np.stack([ut - u, vt - v], axis=-1)
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def flow_from_homography(H: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Flow of the homography ``p_b ~ H p_a`` over an (height, width) image.

    Pairs made with ``cv2.warpPerspective(image_a, H, (width, height))`` have exactly this
    flow (OpenCV and DSO share the pixel-centre-at-integer convention). Returns flow
    (H, W, 2) float32 and valid (H, W) bool (maps in front and inside the image).
    """
    H = np.asarray(H, dtype=np.float64)
    u, v = _pixel_grid(width, height)
    x = H[0, 0] * u + H[0, 1] * v + H[0, 2]
    y = H[1, 0] * u + H[1, 1] * v + H[1, 2]
    s = H[2, 0] * u + H[2, 1] * v + H[2, 2]
    front = s > 1e-12
    s = np.where(front, s, 1.0)
    ub, vb = x / s, y / s
    valid = front & (ub >= -0.5) & (ub < width - 0.5) & (vb >= -0.5) & (vb < height - 0.5)
    flow = np.stack([ub - u, vb - v], axis=-1)
    flow[~valid] = 0.0
    return flow.astype(np.float32), valid


def fill_invalid(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Copy of flow (H, W, 2) with every invalid pixel set to its nearest valid neighbour's
    vector (Euclidean distance transform); all zeros if nothing is valid."""
    flow = np.array(flow, dtype=np.float32, copy=True)
    valid = np.asarray(valid, dtype=bool)
    if valid.all():
        return flow
    if not valid.any():
        return np.zeros_like(flow)
    from scipy import ndimage  # here: keeps it out of every run's start-up (10 MB)

    _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
    return np.ascontiguousarray(flow[iy, ix])


class OracleFlowSource:
    """Ground-truth flow as a :class:`~flownorm_vo.flow.base.FlowSource`, for experiments.

    sigma: the σ it reports (px of the flow grid; default 0.5, flownorm.md §3).
    noise_px: per-pixel noise, each component N(0, noise_px²).
    bias_px: per-pair constant offset, each component N(0, bias_px²), drawn at every
        :meth:`predict`.
    seed: seed of the corruption generator.
    The ground truth is set before each prediction (:meth:`set_ground_truth` or
    :meth:`set_from_depth`); invalid pixels are filled with the nearest valid vector and
    marked False in the returned field's ``valid``.
    """

    def __init__(
        self,
        sigma: float = 0.5,
        noise_px: float = 0.0,
        bias_px: float = 0.0,
        seed: int = 0,
        name: str = "oracle",
    ) -> None:
        if not (sigma > 0.0) or noise_px < 0.0 or bias_px < 0.0:
            raise ValueError("sigma must be > 0 and noise_px, bias_px >= 0")
        self.name = name
        self.sigma = float(sigma)
        self.noise_px = float(noise_px)
        self.bias_px = float(bias_px)
        self._rng = np.random.default_rng(seed)
        self._flow: np.ndarray | None = None
        self._valid: np.ndarray | None = None

    def set_ground_truth(self, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Set the host → target flow (H, W, 2) (and its validity mask) for the next predict."""
        flow = np.asarray(flow, dtype=np.float32)
        if flow.ndim != 3 or flow.shape[2] != 2:
            raise ValueError(f"flow must be (H, W, 2), got {flow.shape}")
        valid = (
            np.isfinite(flow).all(axis=2)
            if valid is None
            else np.asarray(valid, dtype=bool) & np.isfinite(flow).all(axis=2)
        )
        if valid.shape != flow.shape[:2]:
            raise ValueError(f"valid must be {flow.shape[:2]}, got {valid.shape}")
        self._flow = fill_invalid(np.where(valid[..., None], flow, 0.0), valid)
        self._valid = valid

    def set_from_depth(
        self,
        depth_host: np.ndarray,
        K: np.ndarray,
        T_target_host: np.ndarray,
        depth_target: np.ndarray | None = None,
    ) -> None:
        """Set the ground truth from depth and pose (see :func:`flow_from_depth`)."""
        flow, valid = flow_from_depth(depth_host, K, T_target_host, depth_target)
        self.set_ground_truth(flow, valid)

    def predict(self, host_image: np.ndarray, target_image: np.ndarray) -> FlowField:
        """The (corrupted) ground truth at its own resolution; the images are not used."""
        if self._flow is None or self._valid is None:
            raise RuntimeError("OracleFlowSource.predict called before set_ground_truth")
        flow = self._flow.copy()
        if self.bias_px > 0.0:
            flow += self._rng.normal(0.0, self.bias_px, size=2).astype(np.float32)
        if self.noise_px > 0.0:
            flow += self._rng.normal(0.0, self.noise_px, size=flow.shape).astype(np.float32)
        return FlowField(flow=flow, sigma=self.sigma, source=self.name, valid=self._valid.copy())


class SequenceOracleFlow:
    """Ground-truth keyframe→frame flow of a rendered sequence (depth maps + GT poses)."""

    def __init__(self, root: Path, K: np.ndarray, T_world_cam: np.ndarray, sigma: float) -> None:
        self.root = root
        self.K = K
        self.T_world_cam = T_world_cam
        self.sigma = sigma
        self._depth_cache: dict[int, np.ndarray] = {}

    def depth(self, index: int) -> np.ndarray:
        """The rendered depth map of frame ``index`` (the newest one is cached)."""
        if index not in self._depth_cache:
            path = self.root / "depth" / f"{index:05d}.npy"
            if not path.is_file():
                raise InputError(path, "oracle flow needs the rendered depth maps "
                                 "(render with depth output enabled)")
            self._depth_cache = {index: np.load(path).astype(np.float32)}
        return self._depth_cache[index]

    def flow(self, host_index: int, target_index: int) -> FlowField:
        """The ground-truth flow from frame ``host_index`` to ``target_index``."""
        T = np.linalg.inv(self.T_world_cam[target_index]) @ self.T_world_cam[host_index]
        flow, valid = flow_from_depth(self.depth(host_index), self.K, T)
        return FlowField(flow=fill_invalid(flow, valid), sigma=self.sigma, source="oracle",
                         valid=valid)
