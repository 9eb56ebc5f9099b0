"""Visual-inertial initialisation in the manner of VINS-Mono (Qin, Li, Shen, T-RO 2018, sec. V).

1. Up-to-scale structure from motion on the window: relative pose of a reference pair from the
   essential matrix (RANSAC), triangulation, PnP for the other frames, triangulation of the rest.
2. Gyro bias from the visual rotations against the preintegrated ones (linear least squares).
3. Linear alignment: per-frame body velocities, gravity in the first camera frame and the metric
   scale from the preintegrated velocities/positions (whitened by their covariance), then a
   refinement of gravity on its sphere of radius 9.80665 m/s^2.
4. Checks that say why an attempt is refused: too little IMU excitation, too little parallax,
   failed geometry, negative scale, gravity magnitude off, or a scale whose 1-sigma (from the
   conditioning of the alignment, scaled by its residual) exceeds the configured bound.

All functions are pure; :func:`initialise` returns an :class:`InitResult` either way.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix, csr_matrix

from companion.geometry import so3_exp, so3_log
from companion.vio.config import EstimatorConfig
from companion.vio.ekf_triangulation import triangulate_batch
from companion.vio.preintegration import GRAVITY_M_S2, Preintegration
from companion.vio.so3_batch import exp_batch, jr_batch, skew_batch

log = logging.getLogger(__name__)

SFM_MIN_COMMON = 25  # features the structure from motion's reference pair must share [-]


@dataclass
class InitResult:
    """Outcome of one initialisation attempt. On success the states are in the gravity-aligned world."""

    ok: bool
    reasons: tuple[str, ...] = ()
    structure: bool = False  # the structure from motion succeeded (the attempt got as far as the alignment)
    scale: float = float("nan")
    scale_rel_sigma: float = float("inf")
    excitation_m_s2: float = 0.0
    gyro_bias: NDArray = field(default_factory=lambda: np.zeros(3))
    R_world_body: NDArray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # [F, 3, 3]
    p_world_body: NDArray = field(default_factory=lambda: np.zeros((0, 3)))  # [F, 3]
    v_world: NDArray = field(default_factory=lambda: np.zeros((0, 3)))  # [F, 3]
    points_world: dict[int, NDArray] = field(default_factory=dict)  # landmark id -> [3]


def imu_excitation(pres: list[Preintegration], accel_noise: float) -> float:
    """Noise-corrected spread [m/s^2] of the per-interval mean specific force (body frame).

    ``sqrt(max(0, sum_axes var(mean_k) - 3 mean(sigma^2 / dt_k)))``: zero for constant velocity
    (and constant body acceleration), where monocular VIO cannot observe scale.
    """
    if len(pres) < 3:
        return 0.0
    means = np.array([p.mean_accel for p in pres])
    noise_var = np.mean([accel_noise**2 / max(p.dt_s, 1e-3) for p in pres])
    ex = float(np.sum(np.var(means, axis=0)) - 3.0 * noise_var)
    return float(np.sqrt(max(ex, 0.0)))


def _common(obs_a: dict[int, NDArray], obs_b: dict[int, NDArray]) -> tuple[list[int], NDArray, NDArray]:
    ids = sorted(set(obs_a) & set(obs_b))
    if not ids:
        return [], np.zeros((0, 2)), np.zeros((0, 2))
    return ids, np.array([obs_a[i] for i in ids]), np.array([obs_b[i] for i in ids])


def rotation_compensated_parallax_px(xa: NDArray, xb: NDArray, R_cb_ca: NDArray, focal_px: float) -> float:
    """Median distance [px] between ``xb`` and ``xa`` rotated into camera b (normalised coords ``[N, 2]``)."""
    if len(xa) == 0:
        return 0.0
    f = np.concatenate([xa, np.ones((len(xa), 1))], axis=1) @ R_cb_ca.T
    proj = f[:, :2] / f[:, 2:3]
    return float(np.median(np.linalg.norm(proj - xb, axis=1)) * focal_px)


def sfm_window(
    obs: list[dict[int, NDArray]], focal_px: float, ransac_px: float, min_parallax_px: float,
    R_cam_pred: list[NDArray],
) -> tuple[NDArray, NDArray, dict[int, NDArray], tuple[str, ...]]:
    """Up-to-scale camera poses of the window in the frame of camera 0.

    ``obs[k]``: landmark id -> normalised (x, y) in frame k; ``R_cam_pred[k]``: IMU-predicted
    ``R_c0_ck`` used only for the parallax check. Returns (R_c0_ck ``[F,3,3]``, centres
    ``[F,3]`` with ``|c_ref| = 1`` for the reference frame, points id -> ``[3]`` in c0, reasons) —
    reasons empty on success. The reference pair is frame 0 and the latest frame sharing >= ``SFM_MIN_COMMON``
    features and enough parallax with it; frames beyond it are registered by PnP on the growing
    structure, so tracks may be shorter than the window.
    """
    F = len(obs)
    # reference pair (0, k): the latest frame that still shares enough features with frame 0 and
    # has enough rotation-compensated parallax (tracks may be shorter than the window)
    best_n, best_par = 0, 0.0
    k_ref = -1
    for k in range(F - 1, 0, -1):
        ids, x0, x1 = _common(obs[0], obs[k])
        if len(ids) < SFM_MIN_COMMON:
            best_n = max(best_n, len(ids))
            continue
        par = rotation_compensated_parallax_px(x0, x1, R_cam_pred[k].T @ R_cam_pred[0], focal_px)
        best_par = max(best_par, par)
        if par >= min_parallax_px:
            k_ref = k
            break
    if k_ref < 0:
        if best_par == 0.0:
            return np.zeros(0), np.zeros(0), {}, (f"{best_n} features common to the first and any later frame < {SFM_MIN_COMMON}",)
        return np.zeros(0), np.zeros(0), {}, (f"parallax {best_par:.1f} px < {min_parallax_px:.1f} px: not enough translation",)
    last = k_ref
    ids, x0, x1 = _common(obs[0], obs[last])
    E, inl = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=ransac_px / focal_px)
    if E is None or E.shape != (3, 3):
        return np.zeros(0), np.zeros(0), {}, ("essential matrix estimation failed",)
    n_in, R, t, inl2 = cv2.recoverPose(E, x0, x1, np.eye(3), mask=inl.copy())
    if n_in < 20:
        return np.zeros(0), np.zeros(0), {}, (f"{n_in} inliers of the essential matrix < 20",)
    # x_ref = R x0 + t (cam0 -> cam_ref);  R_c0_cref = R^T, centre = -R^T t
    Rs: list[NDArray | None] = [None] * F
    cs: list[NDArray | None] = [None] * F
    Rs[0], cs[0] = np.eye(3), np.zeros(3)
    Rs[last], cs[last] = R.T, (-R.T @ t).reshape(3)
    points: dict[int, NDArray] = {}

    def triangulate(ids_to_do: set[int]) -> None:
        known = [k for k in range(F) if Rs[k] is not None]
        cand = []
        for i in ids_to_do:
            ks = [k for k in known if i in obs[k]]
            if len(ks) >= 2:
                cand.append((i, ks))
        if not cand:
            return
        M = max(len(ks) for _, ks in cand)
        N = len(cand)
        Rw = np.tile(np.eye(3), (N, M, 1, 1))
        cw = np.zeros((N, M, 3))
        xo = np.zeros((N, M, 2))
        mask = np.zeros((N, M), dtype=bool)
        for n, (i, ks) in enumerate(cand):
            for m, k in enumerate(ks):
                Rw[n, m], cw[n, m], xo[n, m], mask[n, m] = Rs[k], cs[k], obs[k][i], True
        res = triangulate_batch(Rw, cw, xo, mask, focal_px, 1.0, 0.0, iterations=2)
        good = res.ok & (res.parallax_rad > np.radians(0.3)) & (res.rms_px < 3.0)
        for n, (i, _) in enumerate(cand):
            if good[n]:
                points[i] = res.p_world[n]

    inlier_ids = {i for i, m in zip(ids, inl2.ravel()) if m}
    triangulate(inlier_ids)
    all_ids = set().union(*[set(o) for o in obs])
    for k in [m for m in range(1, F) if m != last]:
        pid = [i for i in obs[k] if i in points]
        if len(pid) < 12:
            return np.zeros(0), np.zeros(0), {}, (f"frame {k} sees {len(pid)} triangulated points < 12",)
        X = np.array([points[i] for i in pid])
        x = np.array([obs[k][i] for i in pid])
        ok, rvec, tvec, inl_p = cv2.solvePnPRansac(
            X, x, np.eye(3), None, reprojectionError=3.0 * ransac_px / focal_px, iterationsCount=100,
            flags=cv2.SOLVEPNP_EPNP,
        )
        if not ok or inl_p is None or len(inl_p) < 10:
            return np.zeros(0), np.zeros(0), {}, (f"PnP failed on frame {k}",)
        ok, rvec, tvec = cv2.solvePnP(X[inl_p.ravel()], x[inl_p.ravel()], np.eye(3), None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
        Rk, _ = cv2.Rodrigues(rvec)
        Rs[k], cs[k] = Rk.T, (-Rk.T @ tvec).reshape(3)
        if k > last:
            triangulate(all_ids - set(points))  # beyond the reference pair: grow the structure
    triangulate(all_ids - set(points))
    R_arr, c_arr = bundle_adjust(np.array(Rs), np.array(cs), points, obs, focal_px)
    return R_arr, c_arr, points, ()


def bundle_adjust(
    R_c0_ck: NDArray, c_c0: NDArray, points: dict[int, NDArray], obs: list[dict[int, NDArray]],
    focal_px: float, huber_px: float = 2.0, max_evaluations: int = 30,
) -> tuple[NDArray, NDArray]:
    """Visual-only bundle adjustment of the SfM window (camera 0 fixed, ``|c_last| = 1`` softly).

    Rotations ``R = R_init Exp(d)``, centres and points are refined in place (``points`` is updated);
    Huber loss at ``huber_px``. The Jacobian is analytic and sparse (:func:`_ba_jacobian`).
    """
    F = len(R_c0_ck)
    pid = sorted(points)
    P = len(pid)
    if P < 10 or F < 2:
        return R_c0_ck, c_c0
    pix = {i: n for n, i in enumerate(pid)}
    fk, pk, xo = [], [], []
    for k in range(F):
        for i, x in obs[k].items():
            if i in pix:
                fk.append(k)
                pk.append(pix[i])
                xo.append(x)
    fk_a, pk_a, xo_a = np.array(fk), np.array(pk), np.array(xo)
    X0 = np.array([points[i] for i in pid])
    nf = 6 * (F - 1)
    n = nf + 3 * P
    last_norm = float(np.linalg.norm(c_c0[-1]))

    def unpack(x):
        d = x[:nf].reshape(F - 1, 6)
        R = R_c0_ck.copy()
        c = c_c0.copy()
        R[1:] = R_c0_ck[1:] @ exp_batch(d[:, :3])
        c[1:] = c_c0[1:] + d[:, 3:]
        return d, R, c, X0 + x[nf:].reshape(P, 3)

    def camera_points(R, c, X):
        pc = np.einsum("nji,nj->ni", R[fk_a], X[pk_a] - c[fk_a])
        z = np.where(np.abs(pc[:, 2]) > 1e-6, pc[:, 2], 1e-6)
        return pc, z

    def fun(x):
        _, R, c, X = unpack(x)
        pc, z = camera_points(R, c, X)
        r = (pc[:, :2] / z[:, None] - xo_a) * focal_px
        return np.concatenate([r.ravel(), [100.0 * (np.linalg.norm(c[-1]) - last_norm)]])

    def jac(x):
        d, R, c, X = unpack(x)
        pc, z = camera_points(R, c, X)
        return _ba_jacobian(pc, z, R[fk_a], jr_batch(d[:, :3]), fk_a, pk_a, c[-1], F, P, focal_px)

    sol = least_squares(fun, np.zeros(n), jac=jac, loss="huber", f_scale=huber_px, method="trf",
                        tr_solver="lsmr", max_nfev=max_evaluations, x_scale="jac")
    log.debug("init BA: cost %.1f -> %.1f in %d evaluations", 0.5 * np.sum(fun(np.zeros(n)) ** 2), sol.cost, sol.nfev)
    _, R, c, X = unpack(sol.x)
    for i, q in pix.items():
        points[i] = X[q]
    return R, c


def _ba_jacobian(pc: NDArray, z: NDArray, R_obs: NDArray, Jr: NDArray, fk: NDArray, pk: NDArray,
                 c_last: NDArray, F: int, P: int, focal_px: float) -> csr_matrix:
    """Jacobian of :func:`bundle_adjust`'s residuals: observation ``o`` of point ``pk[o]`` in frame
    ``fk[o]`` at camera point ``pc[o] = R^T (X - c)``; with ``R = R_init Exp(d)``,
    ``d pc / d d = [pc]x Jr(d)``, ``d pc / d c = -R^T``, ``d pc / d X = R^T``; then the pinhole
    ``f (pc_xy / pc_z)``. The last row is the soft ``|c_last|`` constraint (weight 100)."""
    N = len(fk)
    nf = 6 * (F - 1)
    D = np.zeros((N, 2, 3))  # d r / d pc
    D[:, 0, 0] = D[:, 1, 1] = focal_px / z
    D[:, 0, 2] = -focal_px * pc[:, 0] / z**2
    D[:, 1, 2] = -focal_px * pc[:, 1] / z**2
    A_pt = D @ np.transpose(R_obs, (0, 2, 1))  # d r / d X  [N, 2, 3]
    rows = (2 * np.arange(N)[:, None] + np.arange(2)[None, :])[:, :, None]  # [N, 2, 1]
    r_pt = np.broadcast_to(rows, (N, 2, 3))
    c_pt = np.broadcast_to((nf + 3 * pk)[:, None, None] + np.arange(3), (N, 2, 3))
    moving = fk > 0
    m = np.flatnonzero(moving)
    A_rot = D[m] @ skew_batch(pc[m]) @ Jr[fk[m] - 1]
    base = (6 * (fk[m] - 1))[:, None, None]
    r_mv = np.broadcast_to(rows[m], (m.size, 2, 3))
    c_rot = np.broadcast_to(base + np.arange(3), (m.size, 2, 3))
    c_ctr = np.broadcast_to(base + 3 + np.arange(3), (m.size, 2, 3))
    last_row = 2 * N
    c_norm = np.linalg.norm(c_last)
    data = np.concatenate([A_pt.ravel(), A_rot.ravel(), -A_pt[m].ravel(), 100.0 * c_last / max(c_norm, 1e-12)])
    ri = np.concatenate([r_pt.ravel(), r_mv.ravel(), r_mv.ravel(), np.full(3, last_row)])
    ci = np.concatenate([c_pt.ravel(), c_rot.ravel(), c_ctr.ravel(), nf - 3 + np.arange(3)])
    return coo_matrix((data, (ri, ci)), shape=(2 * N + 1, nf + 3 * P)).tocsr()


def _tangent_basis(g: NDArray) -> NDArray:
    a = g / np.linalg.norm(g)
    tmp = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, tmp)
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(a, b1)
    return np.stack([b1, b2], axis=1)


@dataclass(frozen=True)
class _Span:
    i: int
    j: int
    dt: float
    dR: NDArray
    dv: NDArray
    dp: NDArray


def _spans(pres: list[Preintegration], lengths: tuple[int, ...]) -> list[_Span]:
    """Preintegrations composed over frame spans ``j - i`` in ``lengths``:
    ``dR_ik = dR_ij dR_jk``, ``dv_ik = dv_ij + dR_ij dv_jk``, ``dp_ik = dp_ij + dv_ij dt_jk + dR_ij dp_jk``.
    """
    F = len(pres) + 1
    out = []
    for i in range(F - 1):
        dt, dR, dv, dp = 0.0, np.eye(3), np.zeros(3), np.zeros(3)
        for k in range(i, F - 1):
            p = pres[k]
            dp = dp + dv * p.dt_s + dR @ p.dp
            dv = dv + dR @ p.dv
            dR = dR @ p.dR
            dt += p.dt_s
            if (k + 1 - i) in lengths:
                out.append(_Span(i, k + 1, dt, dR, dv, dp))
    return out


def linear_alignment(
    R_c0_b: NDArray, c_c0_cam: NDArray, pres: list[Preintegration], t_body_cam: NDArray,
    accel_noise: float = 0.02, accel_bias_sigma: float = 0.05, visual_rel_sigma: float = 0.01,
    span_lengths: tuple[int, ...] = (1, 2, 4, 8, 16),
) -> tuple[NDArray, NDArray, float, float, float]:
    """Solve body velocities ``u_k`` (each in its body frame), gravity ``g`` in c0 and scale ``s``.

    With ``p_k = s c_k - R_k t_bc`` (body position from the camera centre) and ``v_k = R_k u_k``,
    for frame pairs (i, j) over several spans (composed preintegrations):

        dp_ij = -dt u_i - 1/2 dt^2 R_i^T g + s R_i^T (c_j - c_i) - R_i^T R_j t_bc + t_bc
        dv_ij = -u_i + R_i^T R_j u_j - dt R_i^T g

    Long spans matter: over one frame interval the acceleration signal (a dt^2 / 2, millimetres)
    is far below the up-to-scale structure's error, and regressing on noisy positions biases the
    scale low. Each equation is weighted by a noise model: accelerometer white noise, an
    unestimated accelerometer bias (``accel_bias_sigma``) and a relative error of the visual
    displacement (``visual_rel_sigma`` of ``s |c_j - c_i|``, using the previous pass's scale).
    Gravity is then refined on its sphere (two tangent parameters). Returns
    ``(u [F,3], g_c0 [3], s, s_rel_sigma, |g| of the unconstrained solution)``.
    """
    F = len(R_c0_b)
    spans = _spans(pres, span_lengths)

    def build(g_fixed: NDArray | None, B: NDArray | None, s_prev: float | None):
        ng = 3 if g_fixed is None else 2
        n = 3 * F + ng + 1
        rows, rhs = [], []
        for sp_ in spans:
            i, j, dt = sp_.i, sp_.j, sp_.dt
            Ri, Rj = R_c0_b[i], R_c0_b[j]
            A = np.zeros((6, n))
            b = np.zeros(6)
            A[0:3, 3 * i : 3 * i + 3] = -np.eye(3)
            A[0:3, 3 * j : 3 * j + 3] = Ri.T @ Rj
            Gv = -dt * Ri.T
            A[3:6, 3 * i : 3 * i + 3] = -dt * np.eye(3)
            Gp = -0.5 * dt * dt * Ri.T
            dc = c_c0_cam[j] - c_c0_cam[i]
            A[3:6, -1] = Ri.T @ dc
            b[0:3] = sp_.dv
            b[3:6] = sp_.dp + Ri.T @ Rj @ t_body_cam - t_body_cam
            if g_fixed is None:
                A[0:3, 3 * F : 3 * F + 3] = Gv
                A[3:6, 3 * F : 3 * F + 3] = Gp
            else:
                A[0:3, 3 * F : 3 * F + 2] = Gv @ B
                A[3:6, 3 * F : 3 * F + 2] = Gp @ B
                b[0:3] -= Gv @ g_fixed
                b[3:6] -= Gp @ g_fixed
            var_v = accel_noise**2 * dt + (accel_bias_sigma * dt) ** 2 + 1e-8
            var_p = accel_noise**2 * dt**3 / 3.0 + (0.5 * accel_bias_sigma * dt * dt) ** 2 + 1e-8
            if s_prev is not None:
                var_p += (visual_rel_sigma * abs(s_prev) * float(np.linalg.norm(dc))) ** 2
            w = np.array([1.0 / np.sqrt(var_v)] * 3 + [1.0 / np.sqrt(var_p)] * 3)
            rows.append(A * w[:, None])
            rhs.append(b * w)
        return np.vstack(rows), np.concatenate(rhs)

    s_prev: float | None = None
    for _ in range(3):
        A, b = build(None, None, s_prev)
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        s_prev = float(x[-1]) if np.isfinite(x[-1]) and x[-1] > 0 else s_prev
    g = x[3 * F : 3 * F + 3]
    g_norm_free = float(np.linalg.norm(g))
    g = g / max(g_norm_free, 1e-9) * GRAVITY_M_S2
    for _ in range(4):
        B = _tangent_basis(g)
        A, b = build(g, B, s_prev)
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
        g = g + B @ x[3 * F : 3 * F + 2]
        g = g / np.linalg.norm(g) * GRAVITY_M_S2
        if x[-1] > 0:
            s_prev = float(x[-1])
    s = float(x[-1])
    dof = max(A.shape[0] - A.shape[1], 1)
    chi2 = float(np.sum((A @ x - b) ** 2)) / dof
    H = A.T @ A
    try:
        cov = np.linalg.inv(H) * max(chi2, 1.0)
        s_sigma = float(np.sqrt(max(cov[-1, -1], 0.0)))
    except np.linalg.LinAlgError:
        s_sigma = float("inf")
    u = x[: 3 * F].reshape(F, 3)
    rel = s_sigma / abs(s) if s != 0 else float("inf")
    return u, g, s, rel, g_norm_free


def gyro_bias_from_rotations(R_c0_b: NDArray, pres: list[Preintegration]) -> NDArray[np.float64]:
    """Least-squares gyro bias from ``Log(dR_k^T R_i^T R_j) = J_R_bg dbg`` over consecutive frames."""
    A = np.vstack([p.J_R_bg for p in pres])
    b = np.concatenate([so3_log(p.dR.T @ R_c0_b[k].T @ R_c0_b[k + 1]) for k, p in enumerate(pres)])
    dbg, *_ = np.linalg.lstsq(A, b, rcond=None)
    return pres[0].bg_lin + dbg


def initialise(
    obs: list[dict[int, NDArray]], pres: list[Preintegration], T_body_cam: NDArray, focal_px: float,
    cfg: EstimatorConfig, ransac_px: float, min_parallax_px: float, initial_yaw_rad: float = 0.0,
    origin_ned_m: NDArray | None = None,
) -> InitResult:
    """Try to initialise from ``obs`` (per frame: id -> normalised xy) and ``pres[k]`` (frame k -> k+1).

    ``ransac_px`` and ``min_parallax_px`` are image pixels (the caller scales the configured
    reference-pixel values to the camera: :func:`companion.vio.config.frontend_pixels`).

    On success the world is local NED with gravity along +z, the first body at ``origin_ned_m``
    with yaw ``initial_yaw_rad`` (yaw and position are unobservable to VIO; the daemon passes the
    autopilot's when it has them).
    """
    R_bc, t_bc = T_body_cam[:3, :3], T_body_cam[:3, 3]
    ex = imu_excitation(pres, cfg.accel_noise_m_s2_rt_hz)
    if ex < cfg.init_min_accel_std_m_s2:
        return InitResult(False, (f"motion not exciting enough: specific-force spread {ex:.3f} m/s^2 < "
                                  f"{cfg.init_min_accel_std_m_s2:.3f}: scale unobservable",), excitation_m_s2=ex)
    # IMU-predicted camera rotations (for the parallax check only)
    R_b = [np.eye(3)]
    for p in pres:
        R_b.append(R_b[-1] @ p.dR)
    R_cam_pred = [R_bc.T @ Rb @ R_bc for Rb in R_b]
    R_c, c_c, pts, reasons = sfm_window(obs, focal_px, ransac_px, min_parallax_px, R_cam_pred)
    if reasons:
        return InitResult(False, reasons, excitation_m_s2=ex)
    R_c0_b = np.einsum("nij,kj->nik", R_c, R_bc)  # R_c0_ck R_bc^T
    bg = gyro_bias_from_rotations(R_c0_b, pres)
    if np.linalg.norm(bg) > cfg.init_max_gyro_bias_rad_s:
        # a calibrated MEMS gyro's bias is a few mrad/s: the window's visual rotations are wrong
        return InitResult(False, (f"gyro bias estimate {np.linalg.norm(bg):.3f} rad/s > {cfg.init_max_gyro_bias_rad_s:.3f}: "
                                  "the structure from motion's rotations disagree with the gyro",),
                          structure=True, excitation_m_s2=ex)
    for p in pres:
        p.repropagate(bg, p.ba_lin)
    u, g_c0, s, rel, g_free = linear_alignment(R_c0_b, c_c, pres, t_bc)
    out = InitResult(False, (), True, s, rel, ex, bg)
    if not (s > 0):
        out.reasons = (f"alignment gave a non-positive scale {s:.3f}",)
        return out
    if abs(g_free - GRAVITY_M_S2) > 0.15 * GRAVITY_M_S2:
        out.reasons = (f"unconstrained gravity {g_free:.2f} m/s^2 far from {GRAVITY_M_S2:.2f}: alignment inconsistent",)
        return out
    if rel > cfg.init_max_scale_rel_sigma:
        out.reasons = (f"scale 1-sigma {100 * rel:.1f} % > {100 * cfg.init_max_scale_rel_sigma:.1f} %: motion not exciting enough",)
        return out
    # world: rotate c0 so gravity is +z, then set the first body's yaw
    gz = g_c0 / np.linalg.norm(g_c0)
    v = np.cross(gz, [0.0, 0.0, 1.0])
    sv, cv = np.linalg.norm(v), float(np.dot(gz, [0.0, 0.0, 1.0]))
    if sv < 1e-9:
        R_w_c0 = np.eye(3) if cv > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        R_w_c0 = so3_exp(v / sv * np.arctan2(sv, cv))
    R0 = R_w_c0 @ R_c0_b[0]
    yaw0 = np.arctan2(R0[1, 0], R0[0, 0])
    dyaw = initial_yaw_rad - yaw0
    Rz = np.array([[np.cos(dyaw), -np.sin(dyaw), 0.0], [np.sin(dyaw), np.cos(dyaw), 0.0], [0.0, 0.0, 1.0]])
    R_w_c0 = Rz @ R_w_c0
    R_wb = np.einsum("ij,njk->nik", R_w_c0, R_c0_b)
    p_c0 = s * c_c - np.einsum("nij,j->ni", R_c0_b, t_bc)
    p_w = p_c0 @ R_w_c0.T
    origin = np.zeros(3) if origin_ned_m is None else np.asarray(origin_ned_m, dtype=np.float64)
    shift = origin - p_w[0]
    p_w = p_w + shift
    v_w = np.einsum("nij,nj->ni", R_wb, u)
    pts_w = {i: R_w_c0 @ (s * X) + shift for i, X in pts.items()}
    log.debug("alignment: scale %.4f (1-sigma %.2f %%), gyro bias %s rad/s, excitation %.2f m/s^2",
              s, 100 * rel, np.round(bg, 4), ex)
    return InitResult(True, (), True, s, rel, ex, bg, R_wb, p_w, v_w, pts_w)


def excitation_speed_factor(t_s: float, period_s: float, depth: float) -> float:
    """The share of the speed limit to drive at, at time ``t_s``, while the VIO needs motion to
    initialise: ``1`` at the fast end, ``1 - depth`` at the slow end, a cosine between. At a speed
    limit ``v`` the acceleration swings by ``+-(depth v / 2)(2 pi / period_s)`` (0.31 m/s^2 at the
    defaults and a rover's 0.5 m/s slow limit), above the initialisation's excitation threshold."""
    return 1.0 - depth * 0.5 * (1.0 - math.cos(2.0 * math.pi * t_s / period_s))
