"""Scene model: textured rectangles (room walls, boxes, slanted boards) and frame rendering.

Convention: world frame has y pointing *down* (floor at y = +room_size[1]/2), like the camera
frame of an upright camera; poses are ``T_world_cam`` (camera → world) 4×4 float64.
"""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import threading
from dataclasses import dataclass, field

import numpy as np

from flownorm_vo.synth import raycast
from flownorm_vo.synth.textures import TextureLibrary, texture_library


@dataclass
class Scene:
    """Structure of arrays of Q textured rectangles in the world frame.

    Attributes:
        origin, edge_u, edge_v: (Q, 3) float64; quad = origin + a·edge_u + b·edge_v, a,b ∈ [0,1],
            edge_u ⟂ edge_v.
        texture: (Q,) int32 texture ids into ``library``.
        texel_m: (Q,) float64 metres per level-0 texel (texture scale on the surface).
        gain, bias: (Q,) float64; irradiance = gain·texture + bias (0..255 scale).
        labels: (Q,) names ("wall", "box3", "plane1" …) for scene.json and tests.
        room_min, room_max: (3,) room bounds (world); camera_min/camera_max: box the camera
            may occupy (obstacles keep clear of it).
    """

    library: TextureLibrary
    origin: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    edge_u: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    edge_v: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    texture: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    texel_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    gain: np.ndarray = field(default_factory=lambda: np.zeros(0))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(0))
    labels: list[str] = field(default_factory=list)
    room_min: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    room_max: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))
    camera_min: np.ndarray = field(default_factory=lambda: np.full(3, -np.inf))
    camera_max: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))

    def __len__(self) -> int:
        return self.origin.shape[0]

    @property
    def normal(self) -> np.ndarray:
        """(Q, 3) unit normals edge_u × edge_v."""
        n = np.cross(self.edge_u, self.edge_v)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def add_quad(self, origin, edge_u, edge_v, texture: int | str, texel_m: float = 0.01,
                 gain: float = 200.0, bias: float = 20.0, label: str = "quad") -> None:
        """Append one rectangle (edges must be orthogonal)."""
        o, u, v = (np.asarray(x, np.float64).reshape(3) for x in (origin, edge_u, edge_v))
        if abs(u @ v) > 1e-9 * np.linalg.norm(u) * np.linalg.norm(v):
            raise ValueError("quad edges must be orthogonal")
        tid = self.library.index(texture) if isinstance(texture, str) else int(texture)
        self.origin = np.vstack([self.origin, o])
        self.edge_u = np.vstack([self.edge_u, u])
        self.edge_v = np.vstack([self.edge_v, v])
        self.texture = np.append(self.texture, np.int32(tid)).astype(np.int32)
        self.texel_m = np.append(self.texel_m, float(texel_m))
        self.gain = np.append(self.gain, float(gain))
        self.bias = np.append(self.bias, float(bias))
        self.labels.append(label)

    def add_box(self, center, size, yaw: float, textures, texel_m, gains, biases,
                label: str = "box") -> None:
        """Append the 6 faces of a box (size (3,) metres) rotated by ``yaw`` (rad) about world y."""
        c = np.asarray(center, np.float64)
        hx, hy, hz = 0.5 * np.asarray(size, np.float64)
        cy_, sy_ = np.cos(yaw), np.sin(yaw)
        ex = np.array([cy_, 0.0, -sy_])
        ey = np.array([0.0, 1.0, 0.0])
        ez = np.array([sy_, 0.0, cy_])
        faces = [  # (origin, u, v)
            (c - hx * ex - hy * ey - hz * ez, 2 * hx * ex, 2 * hy * ey),
            (c - hx * ex - hy * ey + hz * ez, 2 * hx * ex, 2 * hy * ey),
            (c - hx * ex - hy * ey - hz * ez, 2 * hz * ez, 2 * hy * ey),
            (c + hx * ex - hy * ey - hz * ez, 2 * hz * ez, 2 * hy * ey),
            (c - hx * ex - hy * ey - hz * ez, 2 * hx * ex, 2 * hz * ez),
            (c - hx * ex + hy * ey - hz * ez, 2 * hx * ex, 2 * hz * ez),
        ]
        for f, (o, u, v) in enumerate(faces):
            self.add_quad(o, u, v, textures[f % len(textures)], texel_m, gains[f % len(gains)],
                          biases[f % len(biases)], f"{label}")

    def distance_to_surfaces(self, points: np.ndarray) -> np.ndarray:
        """(N,) Euclidean distance from each world point (N, 3) to the nearest quad."""
        p = np.asarray(points, np.float64)[:, None, :] - self.origin[None]
        uu = np.einsum("qk,qk->q", self.edge_u, self.edge_u)
        vv = np.einsum("qk,qk->q", self.edge_v, self.edge_v)
        a = np.clip(np.einsum("nqk,qk->nq", p, self.edge_u) / uu, 0.0, 1.0)
        b = np.clip(np.einsum("nqk,qk->nq", p, self.edge_v) / vv, 0.0, 1.0)
        closest = a[..., None] * self.edge_u[None] + b[..., None] * self.edge_v[None]
        return np.linalg.norm(p - closest, axis=-1).min(axis=1)

    def to_camera(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, ...]:
        """Quad arrays (origin, edge_u, edge_v, normal) in the camera frame, contiguous."""
        T = np.asarray(T_world_cam, np.float64)
        R_cw = T[:3, :3].T
        t_cw = -R_cw @ T[:3, 3]
        o = np.ascontiguousarray(self.origin @ R_cw.T + t_cw)
        u = np.ascontiguousarray(self.edge_u @ R_cw.T)
        v = np.ascontiguousarray(self.edge_v @ R_cw.T)
        n = np.ascontiguousarray(self.normal @ R_cw.T)
        return o, u, v, n

    def to_json(self) -> dict:
        """Plain-data description for scene.json."""
        return {
            "room_min": self.room_min.tolist(), "room_max": self.room_max.tolist(),
            "camera_min": self.camera_min.tolist(), "camera_max": self.camera_max.tolist(),
            "quads": [
                {"label": self.labels[q], "origin": self.origin[q].tolist(),
                 "edge_u": self.edge_u[q].tolist(), "edge_v": self.edge_v[q].tolist(),
                 "texture": self.library.names[self.texture[q]],
                 "texel_m": float(self.texel_m[q]), "gain": float(self.gain[q]),
                 "bias": float(self.bias[q])}
                for q in range(len(self))
            ],
        }


_POOL: cf.ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool(threads: int) -> cf.ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < threads:
            _POOL = cf.ThreadPoolExecutor(max_workers=threads, thread_name_prefix="synth-render")
        return _POOL


def render_view(scene: Scene, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                lod_bias: float = 0.0, threads: int = 1,
                return_ids: bool = False):
    """Render scene irradiance and depth for one camera pose.

    Returns ``(image (H,W) float32 irradiance 0..255 scale, depth (H,W) float32 z in metres)``
    (+ quad ids (H,W) int32 if ``return_ids``). ``threads`` > 1 splits rows over a thread pool
    (the kernels release the GIL).

    Convention: T_world_cam maps camera coordinates to world; K in DSO pixel convention.
    """
    o, u, v, n = scene.to_camera(T_world_cam)
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    depth = np.full((height, width), np.inf)
    qid = np.full((height, width), -1, np.int32)
    image = np.empty((height, width), np.float32)
    lib = scene.library

    def band(r0: int, r1: int) -> None:
        raycast.raster_depth_kernel(o, u, v, n, fx, fy, cx, cy, raycast.Z_NEAR, r0, r1, depth, qid)
        raycast.shade_kernel(depth, qid, o, u, v, n, scene.texel_m, scene.texture, scene.gain,
                             scene.bias, fx, fy, cx, cy, lib.texels, lib.offsets, lib.base_size,
                             float(lod_bias), r0, r1, image)

    if threads <= 1:
        band(0, height)
    else:
        edges = np.linspace(0, height, threads + 1).astype(int)
        futs = [_pool(threads).submit(band, int(a), int(b))
                for a, b in itertools.pairwise(edges)]
        for f in futs:
            f.result()
    depth32 = depth.astype(np.float32)
    depth32[qid < 0] = np.nan
    if return_ids:
        return image, depth32, qid
    return image, depth32


# ---------------------------------------------------------------------------------------------
# random room layouts


def _rand_texture(rng: np.random.Generator, lib: TextureLibrary, photo_fraction: float) -> int:
    ids = lib.photo_ids if (rng.random() < photo_fraction and lib.photo_ids.size) else (
        lib.procedural_ids)
    return int(rng.choice(ids))


def build_room_scene(rng: np.random.Generator, room_size=(8.0, 3.0, 6.0), n_boxes: int = 4,
                     n_planes: int = 2, camera_margin: float = 1.2, clearance_m: float = 0.5,
                     photo_fraction: float = 0.5, texel_range=(0.004, 0.016),
                     library: TextureLibrary | None = None) -> Scene:
    """A closed box room seen from inside, with boxes and slanted boards placed outside the
    camera region (expanded by ``clearance_m``).

    room_size: (3,) extents (x, y, z) in metres, room centred at the origin, y down.
    camera_margin: the camera region is the room shrunk by this (x, z) and by ~0.9 m in y.
    """
    lib = library or texture_library()
    sx, sy, sz = (float(s) for s in room_size)
    lo = np.array([-sx / 2, -sy / 2, -sz / 2])
    hi = -lo
    scene = Scene(lib)
    scene.room_min, scene.room_max = lo.copy(), hi.copy()
    ymarg = min(0.9, 0.3 * sy)
    scene.camera_min = np.array([lo[0] + camera_margin, lo[1] + ymarg, lo[2] + camera_margin])
    scene.camera_max = np.array([hi[0] - camera_margin, hi[1] - ymarg, hi[2] - camera_margin])

    def tex() -> int:
        return _rand_texture(rng, lib, photo_fraction)

    def texel() -> float:
        return float(np.exp(rng.uniform(*np.log(texel_range))))

    def gb() -> tuple[float, float]:
        return float(rng.uniform(150, 215)), float(rng.uniform(12, 35))

    # walls (inside of a box): floor, ceiling, 4 walls
    ex, ey, ez = np.eye(3)
    walls = [
        (lo, sx * ex, sz * ez, "wall_ceiling"),
        (np.array([lo[0], hi[1], lo[2]]), sx * ex, sz * ez, "wall_floor"),
        (lo, sx * ex, sy * ey, "wall_back"),
        (np.array([lo[0], lo[1], hi[2]]), sx * ex, sy * ey, "wall_front"),
        (lo, sz * ez, sy * ey, "wall_left"),
        (np.array([hi[0], lo[1], lo[2]]), sz * ez, sy * ey, "wall_right"),
    ]
    for o, u, v, name in walls:
        g, b = gb()
        scene.add_quad(o, u, v, tex(), texel(), g, b, name)

    keep_lo = scene.camera_min - clearance_m
    keep_hi = scene.camera_max + clearance_m

    def clear_of_camera(cmin: np.ndarray, cmax: np.ndarray) -> bool:
        return bool(np.any(cmax < keep_lo) or np.any(cmin > keep_hi))

    placed = 0
    for _ in range(200 * max(n_boxes, 1)):
        if placed >= n_boxes:
            break
        size = rng.uniform([0.4, 0.3, 0.4], [1.3, 1.4, 1.3])
        yaw = float(rng.uniform(-np.pi, np.pi))
        r = 0.5 * np.hypot(size[0], size[2])
        on_floor = rng.random() < 0.7
        cy_ = hi[1] - size[1] / 2 if on_floor else float(rng.uniform(lo[1] + 0.6, hi[1] - 0.6))
        c = np.array([rng.uniform(lo[0] + r, hi[0] - r), cy_, rng.uniform(lo[2] + r, hi[2] - r)])
        ext = np.array([r, size[1] / 2, r])
        if not clear_of_camera(c - ext, c + ext):
            continue
        if np.any(c - ext < lo - 1e-9) or np.any(c + ext > hi + 1e-9):
            continue
        g1, b1 = gb()
        scene.add_box(c, size, yaw, [tex(), tex()], texel(), [g1, g1 * 0.85, g1 * 0.7],
                      [b1], f"box{placed}")
        placed += 1

    made = 0
    for _ in range(200 * max(n_planes, 1)):
        if made >= n_planes:
            break
        # a board leaning against one of the 4 walls, tilted 20..60 degrees from the wall
        w = float(rng.uniform(0.8, 2.0))
        h = float(rng.uniform(1.0, min(2.2, sy * 0.9)))
        tilt = float(np.deg2rad(rng.uniform(20, 60)))
        side = int(rng.integers(4))
        along = np.array([ex, ex, ez, ez][side])
        inward = np.array([ez, -ez, ex, -ex][side])
        wall_pt = np.array([[0, 0, lo[2]], [0, 0, hi[2]], [lo[0], 0, 0], [hi[0], 0, 0]][side])
        span = (sx if side < 2 else sz) / 2 - w / 2 - 0.05
        foot = wall_pt + along * rng.uniform(-span, span) + ey * hi[1]
        foot = foot + inward * (h * np.sin(tilt))  # bottom edge away from the wall
        up = -ey * np.cos(tilt) - inward * np.sin(tilt)  # from foot toward the wall top
        o = foot - along * w / 2
        u, v = along * w, up * h
        corners = np.array([o, o + u, o + v, o + u + v])
        if not clear_of_camera(corners.min(0), corners.max(0)):
            continue
        g, b = gb()
        scene.add_quad(o, u, v, tex(), texel(), g, b, f"plane{made}")
        made += 1
    return scene
