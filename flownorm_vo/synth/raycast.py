"""Numba ray caster of textured planar quads (depth + mip-mapped irradiance).

Each quad is a rectangle ``X(a, b) = origin + a·edge_u + b·edge_v``, a, b ∈ [0, 1], with
``edge_u ⟂ edge_v``. For every pixel the camera ray is intersected with every quad whose
(near-clipped) screen bounding box covers the pixel; the nearest hit wins (a z-buffer). The
shading pass samples the quad's texture trilinearly from its mip pyramid at the level of detail
given by the analytic pixel footprint on the plane (ray differentials), so distant and slanted
textures are low-pass filtered instead of aliasing.

Convention: camera looks along +z, x right, y down; pixel (x, y) is the point sample at integer
coordinates (DSO), ray direction ``d = ((x − cx)/fx, (y − cy)/fy, 1)`` so the ray parameter
equals the depth z. Quads are given in the *camera* frame to the kernels.

The plain-numpy twin (brute force over all quads, same shading) that the tests compare the
kernels against is :func:`flownorm_vo.synth.raycast_reference.render`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

Z_NEAR = 0.01
"""Rays hitting closer than this (metres) are ignored; the trajectories keep ≥ 0.3 m anyway."""


@njit(cache=True, nogil=True)
def _clip_bbox(o, u, v, fx, fy, cx, cy, znear, width, height):
    """Screen bbox (x0, x1, y0, y1, inclusive) of the quad clipped to z ≥ znear; x0 > x1 if none."""
    cs = np.empty((4, 3))
    for k in range(3):
        cs[0, k] = o[k]
        cs[1, k] = o[k] + u[k]
        cs[2, k] = o[k] + u[k] + v[k]
        cs[3, k] = o[k] + v[k]
    xmin = 1e30
    xmax = -1e30
    ymin = 1e30
    ymax = -1e30
    n_in = 0
    for i in range(4):
        j = (i + 1) % 4
        zi = cs[i, 2]
        zj = cs[j, 2]
        if zi >= znear:
            n_in += 1
            px = fx * cs[i, 0] / zi + cx
            py = fy * cs[i, 1] / zi + cy
            xmin = min(xmin, px)
            xmax = max(xmax, px)
            ymin = min(ymin, py)
            ymax = max(ymax, py)
        if (zi >= znear) != (zj >= znear):
            s = (znear - zi) / (zj - zi)
            X = cs[i, 0] + s * (cs[j, 0] - cs[i, 0])
            Y = cs[i, 1] + s * (cs[j, 1] - cs[i, 1])
            px = fx * X / znear + cx
            py = fy * Y / znear + cy
            xmin = min(xmin, px)
            xmax = max(xmax, px)
            ymin = min(ymin, py)
            ymax = max(ymax, py)
            n_in += 1
    if n_in == 0:
        return 1, 0, 1, 0
    x0 = max(0, int(np.floor(max(xmin, -1.0))))
    x1 = min(width - 1, int(np.ceil(min(xmax, width + 1.0))))
    y0 = max(0, int(np.floor(max(ymin, -1.0))))
    y1 = min(height - 1, int(np.ceil(min(ymax, height + 1.0))))
    return x0, x1, y0, y1


@njit(cache=True, nogil=True)
def raster_depth_kernel(origin_c, edge_u_c, edge_v_c, normal_c, fx, fy, cx, cy, znear,
                        row0, row1, depth, quad_id):
    """Nearest quad hit for rows [row0, row1): writes depth (float64) and quad id (int32, −1 none).

    origin_c/edge_u_c/edge_v_c/normal_c: (Q, 3) float64 in the camera frame.
    depth must be pre-filled with +inf and quad_id with −1.
    """
    height, width = depth.shape
    nq = origin_c.shape[0]
    for q in range(nq):
        o = origin_c[q]
        u = edge_u_c[q]
        v = edge_v_c[q]
        x0, x1, y0, y1 = _clip_bbox(o, u, v, fx, fy, cx, cy, znear, width, height)
        y0 = max(y0, row0)
        y1 = min(y1, row1 - 1)
        if x0 > x1 or y0 > y1:
            continue
        nx = normal_c[q, 0]
        ny = normal_c[q, 1]
        nz = normal_c[q, 2]
        c = nx * o[0] + ny * o[1] + nz * o[2]
        inv_uu = 1.0 / (u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        inv_vv = 1.0 / (v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        for y in range(y0, y1 + 1):
            dy = (y - cy) / fy
            for x in range(x0, x1 + 1):
                dx = (x - cx) / fx
                den = nx * dx + ny * dy + nz
                if abs(den) < 1e-12:
                    continue
                t = c / den
                if t <= znear or t >= depth[y, x]:
                    continue
                px = t * dx - o[0]
                py = t * dy - o[1]
                pz = t - o[2]
                a = (px * u[0] + py * u[1] + pz * u[2]) * inv_uu
                if a < 0.0 or a > 1.0:
                    continue
                b = (px * v[0] + py * v[1] + pz * v[2]) * inv_vv
                if b < 0.0 or b > 1.0:
                    continue
                depth[y, x] = t
                quad_id[y, x] = q


@njit(cache=True, nogil=True)
def _mirror(i, n):
    # n is a power of two: the bit mask is the non-negative remainder, also for i < 0
    m = i & (2 * n - 1)
    if m >= n:
        m = 2 * n - 1 - m
    return m


@njit(cache=True, nogil=True)
def _bilinear_level(texels, start, n, s, r):
    """Bilinear sample of an n×n level at level-0 texel coords scaled to this level (s, r)."""
    xs = s - 0.5
    ys = r - 0.5
    ix = int(np.floor(xs))
    iy = int(np.floor(ys))
    ax = xs - ix
    ay = ys - iy
    x0 = _mirror(ix, n)
    x1 = _mirror(ix + 1, n)
    y0 = _mirror(iy, n)
    y1 = _mirror(iy + 1, n)
    v00 = texels[start + y0 * n + x0]
    v01 = texels[start + y0 * n + x1]
    v10 = texels[start + y1 * n + x0]
    v11 = texels[start + y1 * n + x1]
    return (1.0 - ay) * ((1.0 - ax) * v00 + ax * v01) + ay * ((1.0 - ax) * v10 + ax * v11)


@njit(cache=True, nogil=True)
def shade_kernel(depth, quad_id, origin_c, edge_u_c, edge_v_c, normal_c, texel_m, tex_id,
                 gain, bias, fx, fy, cx, cy, texels, offsets, base_size, lod_bias,
                 row0, row1, image):
    """Trilinear mip-mapped texture sample per pixel for rows [row0, row1) → image (float32).

    Irradiance = gain[q]·texture + bias[q]; pixels with no hit get 0. The level of detail is
    log2 of the larger pixel-footprint axis in level-0 texels (plus ``lod_bias``).
    """
    width = depth.shape[1]
    n_levels = offsets.shape[1]
    nq = origin_c.shape[0]
    # per quad: edge directions scaled to level-0 texels per metre (u then v)
    axes = np.empty((nq, 6))
    for q in range(nq):
        lu = np.sqrt(edge_u_c[q, 0] ** 2 + edge_u_c[q, 1] ** 2 + edge_u_c[q, 2] ** 2)
        lv = np.sqrt(edge_v_c[q, 0] ** 2 + edge_v_c[q, 1] ** 2 + edge_v_c[q, 2] ** 2)
        k = 1.0 / texel_m[q]
        for j in range(3):
            axes[q, j] = edge_u_c[q, j] / lu * k
            axes[q, 3 + j] = edge_v_c[q, j] / lv * k
    for y in range(row0, row1):
        dy = (y - cy) / fy
        for x in range(width):
            q = quad_id[y, x]
            if q < 0:
                image[y, x] = 0.0
                continue
            dx = (x - cx) / fx
            t = depth[y, x]
            o = origin_c[q]
            ux = axes[q, 0]
            uy = axes[q, 1]
            uz = axes[q, 2]
            vx = axes[q, 3]
            vy = axes[q, 4]
            vz = axes[q, 5]
            px = t * dx - o[0]
            py = t * dy - o[1]
            pz = t - o[2]
            s = px * ux + py * uy + pz * uz
            r = px * vx + py * vy + pz * vz
            # ray differentials: dX/dx = (t/fx)(e_x − d·n_x/(n·d)), dX/dy likewise
            nx = normal_c[q, 0]
            ny = normal_c[q, 1]
            nz = normal_c[q, 2]
            den = nx * dx + ny * dy + nz
            fa = t / fx
            ax_ = fa * (1.0 - dx * nx / den)
            ay_ = fa * (-dy * nx / den)
            az_ = fa * (-nx / den)
            fb = t / fy
            bx_ = fb * (-dx * ny / den)
            by_ = fb * (1.0 - dy * ny / den)
            bz_ = fb * (-ny / den)
            dsx = ax_ * ux + ay_ * uy + az_ * uz
            drx = ax_ * vx + ay_ * vy + az_ * vz
            dsy = bx_ * ux + by_ * uy + bz_ * uz
            dry = bx_ * vx + by_ * vy + bz_ * vz
            rho2 = max(dsx * dsx + drx * drx, dsy * dsy + dry * dry)
            lod = 0.5 * np.log2(max(rho2, 1e-30)) + lod_bias
            if lod < 0.0:
                lod = 0.0
            if lod > n_levels - 1:
                lod = n_levels - 1.0
            l0 = int(np.floor(lod))
            w1 = lod - l0
            kt = tex_id[q]
            n0 = base_size >> l0
            sc0 = 1.0 / (1 << l0)
            val = _bilinear_level(texels, offsets[kt, l0], n0, s * sc0, r * sc0)
            if w1 > 0.0 and l0 + 1 < n_levels:
                sc1 = 0.5 * sc0
                val1 = _bilinear_level(texels, offsets[kt, l0 + 1], n0 >> 1, s * sc1, r * sc1)
                val = (1.0 - w1) * val + w1 * val1
            image[y, x] = gain[q] * val + bias[q]


# ---------------------------------------------------------------------------------------------
# numpy reference twin (brute force; for tests on small images)


