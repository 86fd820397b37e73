"""Numpy twin of the renderer's raster + shade kernels (:mod:`flownorm_vo.synth.raycast`):
brute force over all quads, same shading; the tests compare the kernels against it."""

from __future__ import annotations

import numpy as np

from flownorm_vo.synth.raycast import Z_NEAR


def render(origin_c: np.ndarray, edge_u_c: np.ndarray, edge_v_c: np.ndarray,
           normal_c: np.ndarray, texel_m: np.ndarray, tex_id: np.ndarray,
           gain: np.ndarray, bias: np.ndarray, K: np.ndarray, width: int, height: int,
           levels: list[list[np.ndarray]], lod_bias: float = 0.0,
           znear: float = Z_NEAR) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numpy twin of raster + shade: (image (H,W) float32, depth (H,W) float64, quad id int32).

    ``levels[k][l]`` is level l of texture k. Brute force: every ray against every quad.
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(xs - cx) / fx, (ys - cy) / fy, np.ones_like(xs)], -1)
    depth = np.full((height, width), np.inf)
    qid = np.full((height, width), -1, np.int32)
    for q in range(origin_c.shape[0]):
        n = normal_c[q]
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(den) < 1e-12, np.inf, (n @ origin_c[q]) / den)
        p = t[..., None] * d - origin_c[q]
        a = p @ edge_u_c[q] / (edge_u_c[q] @ edge_u_c[q])
        b = p @ edge_v_c[q] / (edge_v_c[q] @ edge_v_c[q])
        hit = (t > znear) & (t < depth) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        depth[hit] = t[hit]
        qid[hit] = q
    image = np.zeros((height, width), np.float64)
    for q in np.unique(qid[qid >= 0]):
        m = qid == q
        dm = d[m]
        t = depth[m]
        u, v, n = edge_u_c[q], edge_v_c[q], normal_c[q]
        uh = u / np.linalg.norm(u) / texel_m[q]
        vh = v / np.linalg.norm(v) / texel_m[q]
        p = t[:, None] * dm - origin_c[q]
        s, r = p @ uh, p @ vh
        den = dm @ n
        dXx = (t / fx)[:, None] * (np.array([1.0, 0, 0]) - dm * (n[0] / den)[:, None])
        dXy = (t / fy)[:, None] * (np.array([0, 1.0, 0]) - dm * (n[1] / den)[:, None])
        rho2 = np.maximum((dXx @ uh) ** 2 + (dXx @ vh) ** 2, (dXy @ uh) ** 2 + (dXy @ vh) ** 2)
        nl = len(levels[tex_id[q]])
        lod = np.clip(0.5 * np.log2(np.maximum(rho2, 1e-30)) + lod_bias, 0.0, nl - 1.0)
        l0 = np.floor(lod).astype(np.int64)
        w1 = lod - l0
        val = np.zeros_like(t)
        for l in np.unique(l0):
            ml = l0 == l
            sc = 1.0 / (1 << int(l))
            v0 = bilinear_level(levels[tex_id[q]][l], s[ml] * sc, r[ml] * sc)
            if l + 1 < nl:
                v1 = bilinear_level(levels[tex_id[q]][l + 1], s[ml] * sc / 2, r[ml] * sc / 2)
            else:
                v1 = v0
            val[ml] = (1 - w1[ml]) * v0 + w1[ml] * v1
        image[m] = gain[q] * val + bias[q]
    return image.astype(np.float32), depth, qid


def bilinear_level(tex: np.ndarray, s: np.ndarray, r: np.ndarray) -> np.ndarray:
    n = tex.shape[0]
    xs, ys = s - 0.5, r - 0.5
    ix, iy = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
    ax, ay = xs - ix, ys - iy
    x0, x1 = mirror(ix, n), mirror(ix + 1, n)
    y0, y1 = mirror(iy, n), mirror(iy + 1, n)
    top = (1 - ax) * tex[y0, x0] + ax * tex[y0, x1]
    bot = (1 - ax) * tex[y1, x0] + ax * tex[y1, x1]
    return (1 - ay) * top + ay * bot


def mirror(i: np.ndarray, n: int) -> np.ndarray:
    m = np.mod(i, 2 * n)
    return np.where(m >= n, 2 * n - 1 - m, m)
