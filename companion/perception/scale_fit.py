"""Robust fit of the affine map from a network's relative inverse depth to metric inverse depth.

Model (inverse-depth space, where monocular networks are affine-ambiguous)::

    1 / z_i  =  s * r_i + t   (+ noise)          [1/m]

with ``r_i`` the relative inverse depth sampled bilinearly at sparse point ``i`` and ``z_i`` its
metric z-depth from VIO. ``scale_only`` fixes ``t = 0``.

Steps: (1) sample ``r`` at the points' pixels, dropping points whose 2x2 bilinear support touches an
invalid/edge pixel or leaves the image, and points outside the usable depth range; (2) RANSAC with
2-point (1-point) minimal samples scored by MSAC on sigma-normalised residuals; (3) iteratively
reweighted least squares (Huber or Tukey) started from the RANSAC inliers; (4) the covariance of
(s, t) from the inliers' residuals: ``cov = sigma_hat^2 (A^T W A)^-1`` with ``sigma_hat^2`` the
weighted residual variance (so it follows the real spread even when the points' sigmas are off).

A scale-and-shift fit needs points at different depths. When they all lie at about one depth (a
hovering copter facing a trunk) the two are not separable: the fit's scale is uncertain beyond
``max_scale_sigma_rel`` or the spread is degenerate, though ``s r + t`` at that depth is well pinned.
Given ``shift_prior`` (the temporal filter's shift), the fit then holds the shift there and fits the
scale alone (``shift_held=True``; the shift's variance is returned as ``HELD_SHIFT_VAR``, so a
filter learns nothing about it from this fit) instead of reporting no scale: without it a vehicle
that stopped in front of one surface could never get a scale back, since only moving gives
points at other depths.

The same holds when the points pin the shift poorly (its 1-sigma above ``max_shift_sigma``, e.g. a
rover's points all within a few metres): the fitted shift would set the depth of everything
farther away, so the shift is held (at ``shift_prior``, or 0 before there is one) and the scale
fitted alone. On rendered rover drives this halved the median depth error from 3 to 8 m and
brought it from 18 % to 7 % beyond 8 m against fitting the scale alone, and, against a free shift,
removed the frames whose shift bent the ground into phantom slopes.

Failure is reported, never raised, for data problems: the returned :class:`ScaleEstimate` is
``healthy=False`` with reasons (too few points, too few inliers, degenerate spread, large residual,
uncertain scale). Contract violations (shapes) raise :class:`ContractError`.
"""

from __future__ import annotations

import logging
import math
from functools import lru_cache
from typing import Callable

import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.perception.config import ScaleFitConfig
from companion.types import RelativeDepth, ScaleEstimate, SparsePoints

log = logging.getLogger(__name__)

NAN_COV = ((math.nan, math.nan), (math.nan, math.nan))
HELD_SHIFT_VAR = 1.0  # variance of a held shift [1/m^2]: orders above any fitted one (1e-4 to 1e-2)


@numba.njit(cache=True, nogil=True)
def _sample_kernel(im, vm, use_mask, us, vs, val, ok):  # pragma: no cover - numba
    H, W = im.shape
    for k in range(us.size):
        u, v = us[k], vs[k]
        val[k] = math.nan
        ok[k] = False
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        u0, v0 = int(math.floor(u)), int(math.floor(v))
        if not (u0 >= 0 and v0 >= 0 and u0 + 1 < W and v0 + 1 < H):
            # pixels exactly on the last row/column: a degenerate support on the border
            if not (u >= 0 and v >= 0 and u <= W - 1 and v <= H - 1):
                continue
            u0, v0 = min(u0, W - 2), min(v0, H - 2)
        fu, fv = u - u0, v - v0
        a, b = np.float64(im[v0, u0]), np.float64(im[v0, u0 + 1])
        c, d = np.float64(im[v0 + 1, u0]), np.float64(im[v0 + 1, u0 + 1])
        if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c) and math.isfinite(d)):
            continue
        if use_mask and not (vm[v0, u0] and vm[v0, u0 + 1] and vm[v0 + 1, u0] and vm[v0 + 1, u0 + 1]):
            continue
        val[k] = (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv
        ok[k] = True


def sample_bilinear(
    img: NDArray, uv_px: NDArray, valid: NDArray | None = None
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Bilinear samples of ``img [H, W]`` at pixels ``uv_px [N, 2]`` (u = column, v = row).

    Returns (values ``[N]``, ok ``[N]``). ``ok`` is False where the 2x2 support leaves the image, holds
    a non-finite value, or touches a pixel where ``valid`` is False; values there are NaN. Pixels
    exactly on the last row or column use the support just inside.
    """
    im = np.asarray(img)
    if im.ndim != 2:
        raise ContractError(f"image to sample must be [H, W], got {im.shape}")
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if valid is not None:
        vm = np.asarray(valid, dtype=bool)
        if vm.shape != im.shape:
            raise ContractError(f"valid mask must be {im.shape}, got {vm.shape}")
    else:
        vm = np.ones((1, 1), bool)
    n = uv.shape[0]
    val = np.empty(n, np.float64)
    ok = np.empty(n, np.bool_)
    if min(im.shape) >= 2:
        _sample_kernel(np.ascontiguousarray(im), np.ascontiguousarray(vm), valid is not None,
                       np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]), val, ok)
    else:
        val[:], ok[:] = math.nan, False
    return val, ok


def _wls(x: NDArray, y: NDArray, w: NDArray, scale_only: bool) -> tuple[float, float, NDArray]:
    """Weighted least squares of y = s x + t. Returns (s, t, (A^T W A)^-1 as 2x2)."""
    if scale_only:
        sxx = float(np.sum(w * x * x))
        if sxx <= 0:
            return math.nan, 0.0, np.full((2, 2), np.nan)
        s = float(np.sum(w * x * y)) / sxx
        inv = np.array([[1.0 / sxx, 0.0], [0.0, 0.0]])
        return s, 0.0, inv
    sw = float(np.sum(w))
    sx = float(np.sum(w * x))
    sxx = float(np.sum(w * x * x))
    sy = float(np.sum(w * y))
    sxy = float(np.sum(w * x * y))
    # normal equations [[sxx, sx], [sx, sw]] [s, t]^T = [sxy, sy]^T
    det = sxx * sw - sx * sx
    if not det > 1e-300:
        return math.nan, math.nan, np.full((2, 2), np.nan)
    s = (sw * sxy - sx * sy) / det
    t = (sxx * sy - sx * sxy) / det
    inv = np.array([[sw, -sx], [-sx, sxx]]) / det
    return s, t, inv


def _robust_weights(u: NDArray, loss: str, huber_k: float, tukey_c: float) -> NDArray:
    """IRLS weights psi(u)/u for standardised residuals ``u``."""
    a = np.abs(u)
    if loss == "huber":
        return np.where(a <= huber_k, 1.0, huber_k / np.maximum(a, 1e-12))
    return np.where(a < tukey_c, (1.0 - (u / tukey_c) ** 2) ** 2, 0.0)


def _unhealthy(n_points: int, reasons: list[str], s: float = math.nan, t: float = math.nan,
               cov: tuple = NAN_COV, n_in: int = 0, residual: float = math.nan) -> ScaleEstimate:
    return ScaleEstimate(scale=s, shift=t, cov_2x2=cov, n_inliers=n_in, n_points=n_points,
                         residual=residual, healthy=False, reasons=tuple(reasons))


def _fit_core_np(x, y, sig, ii, jj, scale_only, th, tukey, huber_k, tukey_c, irls_iters):  # type: ignore[no-untyped-def]
    """RANSAC (vectorised over hypotheses, MSAC score) + IRLS + final WLS and covariance, numpy.

    Returns (code, s, t, C00, C01, C11, n_inliers, residual_rel); code 0 = fitted, 1 = no positive-scale
    hypothesis, 2 = RANSAC consensus < 2, 3 = too few final inliers.
    """
    nan = math.nan
    with np.errstate(divide="ignore", invalid="ignore"):
        if scale_only:
            s_h = y[ii] / x[ii]
            t_h = np.zeros(len(ii))
        else:
            s_h = (y[ii] - y[jj]) / (x[ii] - x[jj])
            t_h = y[ii] - s_h * x[ii]
    good = np.isfinite(s_h) & (s_h > 0) & np.isfinite(t_h)
    if not np.any(good):
        return 1, nan, nan, nan, nan, nan, 0, nan
    s_h, t_h = s_h[good], t_h[good]
    res = (s_h[:, None] * x[None, :] + t_h[:, None] - y[None, :]) / sig[None, :]
    cost = np.minimum(res * res, th * th).sum(axis=1)
    best = int(np.argmin(cost))
    inl = np.abs(res[best]) < th
    if int(inl.sum()) < 2:
        return 2, nan, nan, nan, nan, nan, int(inl.sum()), nan
    w_sig = 1.0 / (sig * sig)
    s, t, _ = _wls(x, y, w_sig * inl, scale_only)
    scale_hat = 1.0
    for _ in range(irls_iters):
        u = (s * x + t - y) / sig
        # robust scale of the standardised residuals: MAD over the RANSAC consensus set (a Huber
        # support would include the gross outliers)
        scale_hat = max(1.4826 * float(np.median(np.abs(u[inl]))), 1e-9)
        w_new = _robust_weights(u / scale_hat, "tukey" if tukey else "huber", huber_k, tukey_c)
        s_new, t_new, _ = _wls(x, y, w_sig * w_new, scale_only)
        if not (math.isfinite(s_new) and math.isfinite(t_new)):
            break
        converged = abs(s_new - s) <= 1e-9 * abs(s) + 1e-15 and abs(t_new - t) <= 1e-9 * max(abs(t), abs(s)) + 1e-15
        s, t = s_new, t_new
        if converged:
            break
    u = (s * x + t - y) / sig
    inliers = np.abs(u) < (tukey_c * scale_hat if tukey else th * max(scale_hat, 1.0))
    n_in = int(inliers.sum())
    p = 1 if scale_only else 2
    if n_in <= p:
        return 3, s, t, nan, nan, nan, n_in, nan
    w_fin = w_sig * inliers
    s, t, inv_n = _wls(x, y, w_fin, scale_only)
    rr = s * x + t - y
    # cov = sigma_hat^2 (A^T W A)^-1, sigma_hat^2 = sum(w r^2) / (n - p)
    sigma2 = float(np.sum(w_fin * rr * rr)) / (n_in - p)
    cov = sigma2 * inv_n
    if scale_only:
        cov[0, 1] = cov[1, 0] = cov[1, 1] = 0.0
    rel_res = rr[inliers] / y[inliers]
    residual = float(np.sqrt(np.mean(rel_res * rel_res)))
    return 0, float(s), float(t), float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1]), n_in, residual


@numba.njit(cache=True, nogil=True)
def _wls_nb(x, y, w, scale_only):  # pragma: no cover - numba
    sw = sx = sxx = sy = sxy = 0.0
    for k in range(x.size):
        wk = w[k]
        sw += wk
        sx += wk * x[k]
        sxx += wk * x[k] * x[k]
        sy += wk * y[k]
        sxy += wk * x[k] * y[k]
    if scale_only:
        if sxx <= 0.0:
            return math.nan, 0.0, math.nan, 0.0, 0.0
        return sxy / sxx, 0.0, 1.0 / sxx, 0.0, 0.0
    det = sxx * sw - sx * sx
    if not det > 1e-300:
        return math.nan, math.nan, math.nan, math.nan, math.nan
    return (sw * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det, sw / det, -sx / det, sxx / det


@numba.njit(cache=True, nogil=True)
def _fit_core_nb(x, y, sig, ii, jj, scale_only, th, tukey, huber_k, tukey_c, irls_iters):  # pragma: no cover
    """The numba statement of :func:`_fit_core_np` (same algorithm, same hypotheses, same outputs)."""
    nan = math.nan
    n = x.size
    best_cost = np.inf
    bs = bt = nan
    for h in range(ii.size):
        i = ii[h]
        if scale_only:
            sh = y[i] / x[i] if x[i] != 0.0 else nan
            th_ = 0.0
        else:
            j = jj[h]
            dx = x[i] - x[j]
            sh = (y[i] - y[j]) / dx if dx != 0.0 else nan
            th_ = y[i] - sh * x[i]
        if not (math.isfinite(sh) and sh > 0.0 and math.isfinite(th_)):
            continue
        cost = 0.0
        for k in range(n):
            r = (sh * x[k] + th_ - y[k]) / sig[k]
            cost += min(r * r, th * th)
        if cost < best_cost:
            best_cost, bs, bt = cost, sh, th_
    if not math.isfinite(best_cost):
        return 1, nan, nan, nan, nan, nan, 0, nan
    inl = np.empty(n, np.bool_)
    w_sig = np.empty(n)
    w = np.empty(n)
    n_inl = 0
    for k in range(n):
        inl[k] = abs((bs * x[k] + bt - y[k]) / sig[k]) < th
        n_inl += inl[k]
        w_sig[k] = 1.0 / (sig[k] * sig[k])
        w[k] = w_sig[k] * inl[k]
    if n_inl < 2:
        return 2, nan, nan, nan, nan, nan, n_inl, nan
    s, t, _, _, _ = _wls_nb(x, y, w, scale_only)
    scale_hat = 1.0
    core = np.empty(n_inl)
    for _ in range(irls_iters):
        m = 0
        for k in range(n):
            if inl[k]:
                core[m] = abs((s * x[k] + t - y[k]) / sig[k])
                m += 1
        scale_hat = max(1.4826 * np.median(core), 1e-9)
        for k in range(n):
            a = (s * x[k] + t - y[k]) / sig[k] / scale_hat
            if tukey:
                q = a / tukey_c
                rw = (1.0 - q * q) ** 2 if abs(a) < tukey_c else 0.0
            else:
                rw = 1.0 if abs(a) <= huber_k else huber_k / max(abs(a), 1e-12)
            w[k] = w_sig[k] * rw
        s_new, t_new, _, _, _ = _wls_nb(x, y, w, scale_only)
        if not (math.isfinite(s_new) and math.isfinite(t_new)):
            break
        converged = abs(s_new - s) <= 1e-9 * abs(s) + 1e-15 and abs(t_new - t) <= 1e-9 * max(abs(t), abs(s)) + 1e-15
        s, t = s_new, t_new
        if converged:
            break
    lim = tukey_c * scale_hat if tukey else th * max(scale_hat, 1.0)
    n_in = 0
    for k in range(n):
        inl[k] = abs((s * x[k] + t - y[k]) / sig[k]) < lim
        n_in += inl[k]
        w[k] = w_sig[k] * inl[k]
    p = 1 if scale_only else 2
    if n_in <= p:
        return 3, s, t, nan, nan, nan, n_in, nan
    s, t, i00, i01, i11 = _wls_nb(x, y, w, scale_only)
    ssq = 0.0
    rsq = 0.0
    for k in range(n):
        if inl[k]:
            rr = s * x[k] + t - y[k]
            ssq += w[k] * rr * rr
            rsq += (rr / y[k]) ** 2
    sigma2 = ssq / (n_in - p)
    c00, c01, c11 = sigma2 * i00, sigma2 * i01, sigma2 * i11
    if scale_only:
        c01 = c11 = 0.0
    return 0, s, t, c00, c01, c11, n_in, math.sqrt(rsq / n_in)


def fit_scale_shift(
    rel: RelativeDepth | NDArray,
    points: SparsePoints,
    valid_mask: NDArray | None = None,
    cfg: ScaleFitConfig | None = None,
    use_numba: bool = True,
    shift_prior: float | None = None,
) -> ScaleEstimate:
    """Fit metric inverse depth = ``s * rel + t`` to sparse metric points, robustly.

    rel: :class:`RelativeDepth` or its inverse-depth array ``[H, W]`` (larger = nearer).
    points: sparse metric points in this frame's camera (pixels, z-depth [m], 1-sigma [m]).
    valid_mask: ``[H, W]`` bool, False at edge / invalid pixels (those never enter the fit).
    Returns a :class:`ScaleEstimate`; ``residual`` is the RMS relative inverse-depth residual of the
    inliers (``(s r + t) z - 1``, about the relative depth error). ``n_points`` counts the usable points.
    ``use_numba=False`` runs the plain numpy statement of the same core (agreement tests).
    ``shift_prior`` [1/m]: the shift to hold when the points do not separate scale from shift (module doc).
    """
    cfg = cfg or ScaleFitConfig()
    inv = rel.inv_depth if isinstance(rel, RelativeDepth) else np.asarray(rel)
    if inv.ndim != 2:
        raise ContractError(f"relative inverse depth must be [H, W], got {inv.shape}")
    if not isinstance(points, SparsePoints):
        raise ContractError(f"points must be SparsePoints, got {type(points).__name__}")
    scale_only = cfg.mode == "scale_only"
    n_total = len(points)

    r, ok = sample_bilinear(inv, points.uv_px, valid_mask)
    z = np.asarray(points.depth_m, dtype=np.float64)
    sz = np.asarray(points.sigma_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok &= np.isfinite(z) & (z >= cfg.min_depth_m) & (z <= cfg.max_depth_m)
        ok &= np.isfinite(sz) & (sz > 0)
    x = r[ok]
    y = 1.0 / z[ok]
    # sigma of 1/z from sigma of z: d(1/z) = dz / z^2, floored at a share of 1/z
    sig = np.maximum(sz[ok] / z[ok] ** 2, cfg.sigma_floor_rel * y)
    n = int(x.size)
    reasons: list[str] = []
    if n < cfg.min_points:
        reasons.append(f"too few usable points: {n} < {cfg.min_points} (of {n_total}; the rest off-image, "
                       f"on edges/invalid pixels or outside {cfg.min_depth_m}-{cfg.max_depth_m} m)")
        return _unhealthy(n, reasons)
    can_hold = not scale_only and shift_prior is not None and math.isfinite(shift_prior)
    if float(np.std(x)) < cfg.min_rel_spread and not scale_only:
        if can_hold:
            return _fit(x, y, sig, n, True, cfg, use_numba, held_shift=float(shift_prior))  # type: ignore[arg-type]
        reasons.append(f"degenerate: relative depth spread {np.std(x):.3g} < {cfg.min_rel_spread:g} at the points")
        return _unhealthy(n, reasons)
    est = _fit(x, y, sig, n, scale_only, cfg, use_numba)
    if scale_only:
        return est
    poorly_pinned = math.isfinite(est.shift) and not (math.sqrt(max(est.cov_2x2[1][1], 0.0)) <= cfg.max_shift_sigma)
    only_conditioning = bool(est.reasons) and all(r.startswith(SIGMA_REASON) for r in est.reasons)
    if (est.healthy and poorly_pinned) or (can_hold and only_conditioning):
        held = _fit(x, y, sig, n, True, cfg, use_numba, held_shift=float(shift_prior) if can_hold else 0.0)  # type: ignore[arg-type]
        if held.healthy:
            return held
    return est


SIGMA_REASON = "scale 1-sigma"


@lru_cache(maxsize=64)
def _hypothesis_pairs(seed: int, n: int, m: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The RANSAC hypotheses' index pairs ``(i, j)``, ``i != j``, for ``n`` points: drawn by numpy's
    generator seeded with ``seed`` (so a fit is reproducible), the same for every fit with that many
    points, hence kept (read-only)."""
    rng = np.random.default_rng(seed)
    ii = rng.integers(0, n, size=m)
    jj = (ii + rng.integers(1, n, size=m)) % n  # j != i
    ii.flags.writeable = jj.flags.writeable = False
    return ii, jj


def pins_scale(est: ScaleEstimate, cfg: ScaleFitConfig) -> bool:
    """True when ``est`` is healthy with its scale's 1-sigma within ``cfg.prior_drop_scale_sigma_rel``
    (never when that is 0)."""
    if not (cfg.prior_drop_scale_sigma_rel > 0 and est.healthy and math.isfinite(est.scale) and est.scale > 0):
        return False
    return math.sqrt(max(est.cov_2x2[0][0], 0.0)) / est.scale <= cfg.prior_drop_scale_sigma_rel


def fit_with_prior(
    rel: RelativeDepth | NDArray,
    points: SparsePoints,
    prior: SparsePoints | Callable[[], SparsePoints | None] | None,
    valid_mask: NDArray | None = None,
    cfg: ScaleFitConfig | None = None,
    shift_prior: float | None = None,
    use_numba: bool = True,
) -> tuple[ScaleEstimate, bool]:
    """:func:`fit_scale_shift` on the sparse ``points`` alone when they pin the scale
    (:func:`pins_scale`), else on them with the ``prior``'s points (the flat-ground prior; None: none;
    a function: called for them only then). Returns (the fit, whether the prior entered it).

    The prior's points are many (a grid over the lower image), near, and share one error: the ground's
    tilt against the body's plane, which nothing in a frame averages away. Fitted together with
    sparse points they outnumber them: most RANSAC pairs are the prior's, and the robust residual
    scale (MAD) is theirs, so where the ground ahead rises or falls against the body (a slope ahead,
    a rover on a flat patch facing one) the sparse points fall outside the inlier bound and the
    prior's tilt bends the whole fit, the far field most (AbsRel 0.121 against 0.058 at 10-20 m on
    the depth-path benchmark, 0.061 against 0.032 within 5 m). So the prior is the bootstrap: it
    enters only while the sparse points alone cannot pin the scale (too few, standing still, or a
    fit unhealthy or uncertain), and then exactly as before. With ``cfg.prior_drop_scale_sigma_rel``
    0 (the default) it enters every fit: the rover's recovery from a scale failure leans on it.
    """
    cfg = cfg or ScaleFitConfig()
    est = None
    if prior is None or (cfg.prior_drop_scale_sigma_rel > 0 and len(points) >= cfg.min_points):
        est = fit_scale_shift(rel, points, valid_mask, cfg, use_numba, shift_prior)
        if prior is None or pins_scale(est, cfg):
            return est, False
    pts = prior() if callable(prior) else prior
    if pts is None or len(pts) == 0:
        return (fit_scale_shift(rel, points, valid_mask, cfg, use_numba, shift_prior) if est is None else est), False
    return fit_scale_shift(rel, points.concat(pts), valid_mask, cfg, use_numba, shift_prior), True


def _fit(x: NDArray, y: NDArray, sig: NDArray, n: int, scale_only: bool, cfg: ScaleFitConfig,
         use_numba: bool, held_shift: float | None = None) -> ScaleEstimate:
    """RANSAC + IRLS on the usable points and the health verdict; with ``held_shift`` the scale
    alone, the shift held there (see the module doc)."""
    reasons: list[str] = []
    y_fit = y if held_shift is None else y - held_shift
    scale_only = scale_only or held_shift is not None

    ii, jj = _hypothesis_pairs(cfg.ransac_seed, n, cfg.ransac_iterations)
    core = _fit_core_nb if use_numba else _fit_core_np
    code, s, t, c00, c01, c11, n_in, residual = core(
        x, y_fit, sig, ii, jj, scale_only, float(cfg.ransac_threshold), cfg.irls_loss == "tukey",
        float(cfg.huber_k), float(cfg.tukey_c), int(cfg.irls_iterations))
    if code == 1:
        reasons.append("no RANSAC hypothesis with a positive scale (relative depth not increasing with 1/z?)")
        return _unhealthy(n, reasons)
    if code == 2:
        reasons.append(f"RANSAC found {n_in} inliers")
        return _unhealthy(n, reasons)
    if code == 3:
        reasons.append(f"too few inliers: {n_in} of {n}")
        return _unhealthy(n, reasons, s, t, n_in=n_in)
    if held_shift is not None:
        # the core's residual is relative to 1/z - t: restate it relative to 1/z, over the points
        # within the RANSAC threshold
        t, c11 = held_shift, HELD_SHIFT_VAR
        close = np.abs((s * x + t - y) / sig) < cfg.ransac_threshold
        rel = (s * x[close] + t - y[close]) / y[close]
        residual = float(np.sqrt(np.mean(rel * rel))) if rel.size else math.nan
    cov = np.array([[c00, c01], [c01, c11]])
    cov_t = ((c00, c01), (c01, c11))

    ratio = n_in / n
    if n_in < cfg.min_inliers:
        reasons.append(f"too few inliers: {n_in} < {cfg.min_inliers}")
    if ratio < cfg.min_inlier_ratio:
        reasons.append(f"inlier ratio {ratio:.2f} < {cfg.min_inlier_ratio:.2f}")
    if not (s > 0 and math.isfinite(s) and math.isfinite(t)):
        reasons.append(f"non-positive or non-finite scale {s:.4g}")
    if not residual <= cfg.max_residual_rel:
        reasons.append(f"RMS relative residual {residual:.3f} > {cfg.max_residual_rel:.3f}")
    s_sigma_rel = math.sqrt(max(cov[0, 0], 0.0)) / abs(s) if s else math.inf
    if not np.all(np.isfinite(cov)) or s_sigma_rel > cfg.max_scale_sigma_rel:
        reasons.append(f"{SIGMA_REASON} {s_sigma_rel:.1%} of the scale > {cfg.max_scale_sigma_rel:.0%}")
    healthy = not reasons
    if not healthy:
        log.debug("scale fit unhealthy: %s", "; ".join(reasons))
    return ScaleEstimate(scale=float(s), shift=float(t), cov_2x2=cov_t, n_inliers=n_in, n_points=n,
                         residual=residual, healthy=healthy, reasons=tuple(reasons),
                         shift_held=held_shift is not None)
