"""Affine Lucas-Kanade refinement of tracks against each track's own template (numba).

Frame-to-frame translational KLT follows the gradient-weighted centroid of its window, not the
window's centre: where the patch expands or shears between frames (ground ahead of a rover, seen at a
grazing angle, grows several-fold over a track's life) the tracked pixel slides over the surface
by (expansion - 1) x (centroid offset) every frame, and the slide adds up. Here every track keeps
the patch it was detected with (``template``) and the affine warp ``x_cur = A x_tpl + uv`` that
maps it into the current frame; the inverse-compositional solve (Baker & Matthews 2004) with an
additive brightness offset refines ``A`` and ``uv`` so that the template's centre, a fixed surface
point, stays where it is. The warp is re-anchored (a new template from the current frame at the
refined position, ``A = I``) when ``A`` strays far from a similarity with scale 1, so the
template's resolution never falls far behind the current image's.

Conventions: pixels (u, v) with integer pixel centres, templates ``[N, P, P]`` float32 sampled on
the grid ``x_tpl in {-h .. h}^2`` (``P = 2 h + 1``) around each track's anchor position.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, inline="always")
def _bilinear(img: NDArray, u: float, v: float) -> float:
    H, W = img.shape
    if u < 0.0:
        u = 0.0
    if v < 0.0:
        v = 0.0
    if u > W - 1.001:
        u = W - 1.001
    if v > H - 1.001:
        v = H - 1.001
    i, j = int(v), int(u)
    a, b = v - i, u - j
    return ((1 - a) * ((1 - b) * img[i, j] + b * img[i, j + 1])
            + a * ((1 - b) * img[i + 1, j] + b * img[i + 1, j + 1]))


@njit(cache=True)
def sample_templates(img: NDArray, uv_px: NDArray, half_px: int) -> NDArray:
    """Patches ``[N, P, P]`` (float32) of ``img`` centred on ``uv_px`` ``[N, 2]``, bilinear, ``P = 2 half_px + 1``."""
    n = uv_px.shape[0]
    P = 2 * half_px + 1
    out = np.empty((n, P, P), dtype=np.float32)
    for k in range(n):
        for r in range(P):
            for c in range(P):
                out[k, r, c] = _bilinear(img, uv_px[k, 0] + c - half_px, uv_px[k, 1] + r - half_px)
    return out


@njit(cache=True)
def refine_affine(img: NDArray, templates: NDArray, A: NDArray, uv_px: NDArray, max_iterations: int,
                  eps_px: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Inverse-compositional affine LK of every template into ``img`` (float32 ``[H, W]``).

    ``A`` ``[N, 2, 2]`` and ``uv_px`` ``[N, 2]`` are the initial warps (template centre -> pixel);
    iterates until an update moves the centre less than ``eps_px``. Returns the refined ``A``,
    ``uv_px``, the rms photometric residual ``[N]`` [grey levels] after removing the mean offset, and
    the centre's move in the last iteration ``[N]`` [px] (both inf where the warp became singular,
    the template's Hessian is singular or the centre left the image).
    """
    n, P = templates.shape[0], templates.shape[1]
    h = (P - 1) // 2
    Hh, Ww = img.shape
    A_out = A.copy()
    uv_out = uv_px.copy()
    rms = np.full(n, np.inf)
    last_step = np.full(n, np.inf)
    npx = (P - 2) * (P - 2)
    sd = np.empty((npx, 7))
    for k in range(n):
        T = templates[k]
        # steepest-descent images over the interior (central-difference gradients): a11 a12 a21 a22 du dv offset
        q = 0
        for r in range(1, P - 1):
            for c in range(1, P - 1):
                gx = 0.5 * (T[r, c + 1] - T[r, c - 1])
                gy = 0.5 * (T[r + 1, c] - T[r - 1, c])
                x, y = c - h, r - h
                sd[q, 0] = gx * x
                sd[q, 1] = gx * y
                sd[q, 2] = gy * x
                sd[q, 3] = gy * y
                sd[q, 4] = gx
                sd[q, 5] = gy
                sd[q, 6] = 1.0
                q += 1
        Hs = sd.T @ sd
        ev = np.linalg.eigvalsh(Hs)
        if not ev[0] > 1e-9 * ev[-1]:  # textureless or degenerate template
            continue
        Hinv = np.linalg.inv(Hs)
        a11, a12, a21, a22 = A_out[k, 0, 0], A_out[k, 0, 1], A_out[k, 1, 0], A_out[k, 1, 1]
        pu, pv = uv_out[k, 0], uv_out[k, 1]
        step = np.inf
        inside = True
        for _ in range(max_iterations):
            b0 = b1 = b2 = b3 = b4 = b5 = b6 = 0.0
            q = 0
            for r in range(1, P - 1):
                for c in range(1, P - 1):
                    x, y = c - h, r - h
                    e = _bilinear(img, a11 * x + a12 * y + pu, a21 * x + a22 * y + pv) - T[r, c]
                    b0 += sd[q, 0] * e
                    b1 += sd[q, 1] * e
                    b2 += sd[q, 2] * e
                    b3 += sd[q, 3] * e
                    b4 += sd[q, 4] * e
                    b5 += sd[q, 5] * e
                    b6 += sd[q, 6] * e
                    q += 1
            d = Hinv @ np.array([b0, b1, b2, b3, b4, b5, b6])
            # W <- W o W_d^-1, W_d(x) = (I + dA) x + dp
            m11, m12, m21, m22 = 1.0 + d[0], d[1], d[2], 1.0 + d[3]
            det = m11 * m22 - m12 * m21
            if abs(det) < 1e-6:
                inside = False
                break
            i11, i12, i21, i22 = m22 / det, -m12 / det, -m21 / det, m11 / det
            n11 = a11 * i11 + a12 * i21
            n12 = a11 * i12 + a12 * i22
            n21 = a21 * i11 + a22 * i21
            n22 = a21 * i12 + a22 * i22
            du = -(n11 * d[4] + n12 * d[5])
            dv = -(n21 * d[4] + n22 * d[5])
            a11, a12, a21, a22 = n11, n12, n21, n22
            pu += du
            pv += dv
            if not (0.0 <= pu <= Ww - 1.0 and 0.0 <= pv <= Hh - 1.0):
                inside = False
                break
            step = math.sqrt(du * du + dv * dv)
            if step < eps_px:
                break
        if not inside:
            continue
        # rms residual after removing the mean offset
        s, s2 = 0.0, 0.0
        for r in range(1, P - 1):
            for c in range(1, P - 1):
                x, y = c - h, r - h
                e = _bilinear(img, a11 * x + a12 * y + pu, a21 * x + a22 * y + pv) - T[r, c]
                s += e
                s2 += e * e
        mean = s / npx
        rms[k] = math.sqrt(max(s2 / npx - mean * mean, 0.0))
        A_out[k, 0, 0], A_out[k, 0, 1], A_out[k, 1, 0], A_out[k, 1, 1] = a11, a12, a21, a22
        uv_out[k, 0], uv_out[k, 1] = pu, pv
        last_step[k] = step
    return A_out, uv_out, rms, last_step
