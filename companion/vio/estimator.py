"""Sliding-window visual-inertial estimator (in the spirit of VINS-Mono).

State per window frame k (body FRD in local NED): ``R_k, p_k, v_k, b_g,k, b_a,k``; per landmark
its inverse depth ``rho`` along the bearing it had in its anchor frame (the first window frame
that saw it). The cost, solved with :func:`scipy.optimize.least_squares` (trust-region, sparse
analytic Jacobian), is

    || prior(x_0) ||^2 + sum_k || L_k^T r_imu(x_k, x_k+1) ||^2 + sum_obs huber(|| f/sigma (pi(P_c) - x_obs) ||)

with the preintegrated-IMU residual of :mod:`companion.vio.preintegration` whitened by its
covariance, and reprojection errors in pixels over ``pixel_sigma_px`` (Huber weights by IRLS
from the residuals at the start of each solve). Window management as in VINS-Mono: a new frame
enters; if the frame before it was not a keyframe (too little parallax) it is removed (its IMU
segment merged into the next), otherwise the oldest frame is marginalised. Marginalisation keeps
a prior on the new oldest frame: the Schur complement of the old prior and the old IMU factor
(the visual information of the dropped frame is discarded — conservative, never overconfident).

Covariances come from ``J^T J`` at the solution (Schur complement over the landmarks): the
newest pose's 6x6 block and each landmark's inverse-depth variance.

Scale observability: the health reports it only while the IMU shows excitation in the window
(noise-corrected spread of the per-frame mean specific force) and the window's own scale
uncertainty is small. That uncertainty (``VioOutput.scale_rel_sigma``, recomputed after every
solve) is the marginal 1-sigma of the oldest-to-newest displacement along itself over its length,
from the window's covariance; the prior of the marginalised frames holds no visual information,
so it measures what the current window observes: at constant velocity (or constant body
acceleration) it grows, scale is carried from earlier estimates only, and the health says so.

Frames: world = local NED with gravity along +z; body FRD; camera OpenCV optical.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.sparse as sp
from numba import njit
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.optimize import least_squares

from companion.errors import ContractError, EstimatorError
from companion.types import CameraIntrinsics, ImuSample, Pose, SparsePoints, VioHealth
from companion.vio.config import VioConfig, frontend_pixels
from companion.vio.ekf_triangulation import triangulate_batch
from companion.vio.imu_buffer import ImuBuffer, ImuVerdict, PushResult
from companion.vio.initialization import SFM_MIN_COMMON, imu_excitation, initialise, rotation_compensated_parallax_px
from companion.vio.preintegration import G_WORLD, ImuNoise, Preintegration, predict_state, propagate
from companion.vio.so3_batch import exp_batch, jr_batch, jr_inv_batch, log_batch, skew_batch

log = logging.getLogger(__name__)

NX = 15  # parameters per frame: dtheta, dp, dv, dbg, dba


@dataclass
class WindowFrame:
    serial: int
    stamp_s: float
    pre: Preintegration | None  # from the previous window frame to this one
    obs: dict[int, NDArray]  # landmark id -> normalised (x, y)
    uv: dict[int, NDArray]  # landmark id -> pixel (u, v)
    keyframe: bool = True
    R: NDArray = field(default_factory=lambda: np.eye(3))
    p: NDArray = field(default_factory=lambda: np.zeros(3))
    v: NDArray = field(default_factory=lambda: np.zeros(3))
    bg: NDArray = field(default_factory=lambda: np.zeros(3))
    ba: NDArray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Landmark:
    anchor: int  # serial of the anchor frame
    bearing: NDArray  # (x, y, 1) in the anchor camera
    rho: float = float("nan")  # inverse depth [1/m] along the bearing (z-depth = 1/rho)
    rho_var: float = float("inf")


@dataclass
class Prior:
    """Gaussian prior on one frame: mean state and the upper-triangular square root of its information."""

    serial: int
    R: NDArray
    p: NDArray
    v: NDArray
    bg: NDArray
    ba: NDArray
    sqrt_info: NDArray  # [15, 15]


@dataclass(frozen=True)
class VioOutput:
    """What one frame produces: the pose (None until initialised), metric points, health, timing [ms]."""

    pose: Pose | None
    points: SparsePoints
    health: VioHealth
    backend_ms: float = 0.0  # wall time of this frame's back-end work [ms]
    scale_rel_sigma: float = float("nan")
    backend_cpu_ms: float = 0.0  # CPU time of the same work (one thread: BLAS limited, kernels serial) [ms]


def _normalise(K: CameraIntrinsics, uv: NDArray) -> NDArray:
    if any(abs(d) > 0 for d in K.distortion):
        pts = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K.K, np.asarray(K.distortion))
        return pts.reshape(-1, 2)
    return np.stack([(uv[:, 0] - K.cx) / K.fx, (uv[:, 1] - K.cy) / K.fy], axis=1)


class VioEstimator:
    """Feed IMU samples (``add_imu``) and per-frame tracks (``add_tracks``); read :class:`VioOutput`.

    Tracks are ``ids [N]`` (persistent per feature) and ``uv_px [N, 2]`` in the raw image; a
    frame must be bracketed by IMU samples (frames whose IMU has not arrived are refused with a
    reason, not queued). ``reset_counter`` increments on every re-initialisation (a MAVLink
    ODOMETRY consumer forwards it).
    """

    def __init__(self, cfg: VioConfig, intrinsics: CameraIntrinsics, T_body_cam: NDArray,
                 initial_yaw_rad: float = 0.0, origin_ned_m: NDArray | None = None):
        if np.shape(T_body_cam) != (4, 4):
            raise ContractError(f"T_body_cam must be 4x4, got {np.shape(T_body_cam)}")
        self.cfg = cfg
        self.ec = cfg.estimator
        self.K = intrinsics
        self.focal = 0.5 * (intrinsics.fx + intrinsics.fy)
        self.px = frontend_pixels(cfg.frontend, intrinsics)  # the front end's pixel thresholds at this camera
        self.T_bc = np.asarray(T_body_cam, dtype=np.float64)
        self.R_bc, self.t_bc = self.T_bc[:3, :3].copy(), self.T_bc[:3, 3].copy()
        self.initial_yaw_rad = initial_yaw_rad
        self.origin = np.zeros(3) if origin_ned_m is None else np.asarray(origin_ned_m, dtype=np.float64)
        self.noise = ImuNoise(self.ec.gyro_noise_rad_s_rt_hz, self.ec.accel_noise_m_s2_rt_hz,
                              self.ec.gyro_bias_rw_rad_s2_rt_hz, self.ec.accel_bias_rw_m_s3_rt_hz)
        self.imu = ImuBuffer(cfg.imu)
        self._imu_resets_seen = 0
        self.reset_counter = 0
        self._serial = 0
        self.window: list[WindowFrame] = []
        self.landmarks: dict[int, Landmark] = {}
        self._bad_ids: set[int] = set()
        self.prior: Prior | None = None
        self.initialised = False
        self.init_time_s: float | None = None
        self.scale_rel_sigma = float("nan")
        self._cov_pose = np.eye(6)
        self._reasons: list[str] = []
        self._last_init_reasons: tuple[str, ...] = ()
        self._init_cooldown = 0
        # the window the last initialisation attempt saw: keyframe serials, the newest frame's parallax [px]
        self._init_view_tried: tuple[tuple[int, ...], float] = ((), 0.0)
        self._last_parallax_px = 0.0  # the newest frame's against the last keyframe [px]
        self._cov_p_span: NDArray | None = None
        self._cpu0 = 0.0
        self._pending: list[tuple[float, NDArray, NDArray]] = []

    # -- inputs --------------------------------------------------------------------------------
    def add_imu(self, s: ImuSample) -> PushResult:
        r = self.imu.push(s)
        if self.imu.reset_counter != self._imu_resets_seen:
            self._imu_resets_seen = self.imu.reset_counter
            self.reset("IMU time went back: autopilot reboot")
        return r

    def reset(self, reason: str) -> None:
        """Drop the window and landmarks; the next frames re-initialise."""
        if self.window or self.initialised:
            log.warning("VIO reset: %s", reason)
            self.reset_counter += 1
        self.window.clear()
        self._pending.clear()
        self.landmarks.clear()
        self._bad_ids.clear()
        self.prior = None
        self.initialised = False
        self.scale_rel_sigma = float("nan")
        self._cov_p_span = None
        self._reasons = [f"reset: {reason}"]

    def add_tracks(self, stamp_s: float, ids: NDArray, uv_px: NDArray) -> VioOutput:
        """Queue one frame's tracks and process every queued frame the IMU now reaches.

        IMU samples usually arrive after the frame they bracket (link latency): a frame waits in a
        queue of ``max_pending_frames`` until the IMU covers it (beyond that the oldest is processed
        anyway, and a stalled IMU then shows in the health). Returns the output of the newest frame
        processed (its ``health.stamp_s`` says which), or a "waiting for IMU" output for this frame.
        """
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if uv.shape[0] != ids.shape[0]:
            raise ContractError(f"ids [N] and uv_px [N,2] disagree: {ids.shape} vs {uv.shape}")
        last = self._pending[-1][0] if self._pending else (self.window[-1].stamp_s if self.window else -np.inf)
        if stamp_s <= last:
            raise ContractError(f"frame stamp {stamp_s:.4f} s not after the previous {last:.4f} s")
        self._pending.append((float(stamp_s), ids, uv))
        out = None
        while self._pending:
            st = self._pending[0][0]
            if self.imu.newest_s < st and len(self._pending) <= self.ec.max_pending_frames:
                break
            s_, i_, u_ = self._pending.pop(0)
            out = self._process(s_, i_, u_)
        if out is None:
            t0 = time.perf_counter()
            self._cpu0 = time.process_time()
            saved = list(self._reasons)
            self._reasons = [f"waiting for IMU to reach the frame at {stamp_s:.3f} s (newest {self.imu.newest_s:.3f} s)"]
            out = self._output(stamp_s, self.imu.assess(now_s=stamp_s).rate_hz, t0, ids.size)
            self._reasons = saved
        return out

    def _process(self, stamp_s: float, ids: NDArray, uv: NDArray) -> VioOutput:
        t0 = time.perf_counter()
        self._cpu0 = time.process_time()
        self._reasons = [r for r in self._reasons if r.startswith("reset")]
        assess = self.imu.assess(now_s=stamp_s)
        if assess.verdict is not ImuVerdict.OK:
            if self.window:
                self.reset(f"IMU {assess.verdict.value}: {'; '.join(assess.reasons)}")
            self._reasons.append(f"IMU {assess.verdict.value}: {'; '.join(assess.reasons)}")
            return self._output(stamp_s, assess.rate_hz, t0, ids.size)
        if self.window and self.imu.oldest_s > self.window[-1].stamp_s:
            # the samples since the last frame are gone (the buffer keeps imu.buffer_s): no IMU will
            # ever bridge this gap, so waiting for it would stall the estimator for good
            self.reset(f"IMU no longer reaches back to the last frame at {self.window[-1].stamp_s:.3f} s "
                       f"(oldest sample {self.imu.oldest_s:.3f} s): the odometry fell behind")
        if self.window:
            prev = self.window[-1]
            if not self.imu.covers(prev.stamp_s, stamp_s):
                self._reasons.append(f"IMU does not reach the frame at {stamp_s:.3f} s yet (newest {self.imu.newest_s:.3f} s)")
                return self._output(stamp_s, assess.rate_hz, t0, ids.size)
            tt, gg, aa = self.imu.window(prev.stamp_s, stamp_s)
            pre = Preintegration.from_samples(tt, gg, aa, prev.stamp_s, stamp_s, prev.bg, prev.ba, self.noise)
        else:
            pre = None
        self.imu.mark_consumed(stamp_s - 1.0)
        xn = _normalise(self.K, uv)
        fr = WindowFrame(self._serial, stamp_s, pre, {int(i): x for i, x in zip(ids, xn)},
                         {int(i): u for i, u in zip(ids, uv)})
        self._serial += 1
        if pre is not None:
            prev = self.window[-1]
            fr.bg, fr.ba = prev.bg.copy(), prev.ba.copy()
            if self.initialised:
                fr.R, fr.p, fr.v = predict_state(prev.R, prev.p, prev.v, pre, prev.bg, prev.ba)
            fr.keyframe = self._is_keyframe(fr)
        self.window.append(fr)
        for i in fr.obs:
            if i not in self.landmarks and i not in self._bad_ids:
                self.landmarks[i] = Landmark(fr.serial, np.array([*fr.obs[i], 1.0]))
        if not self.initialised:
            # an attempt that gets as far as a structure from motion costs a few tenths of a second
            # (bundle adjustment, alignment, window solves) while frames queue up behind it: one
            # every ``init_attempt_every`` frames at most, every ``init_retry_frames`` after one that
            # got that far, and only on a view not tried yet (a new keyframe, or the newest frame a
            # third of a keyframe's parallax further on): a vehicle standing still adds none, and
            # the same attempt would fail the same way
            view = (tuple(f.serial for f in self.window if f.keyframe), self._last_parallax_px)
            seen = (view[0] == self._init_view_tried[0]
                    and abs(view[1] - self._init_view_tried[1]) < self.px.keyframe_parallax_px / 3.0)
            if self._init_cooldown > 0 or seen:
                self._init_cooldown = max(self._init_cooldown - 1, 0)
                self._reasons.extend(self._waiting_reasons(seen))
            else:
                self._try_initialise(assess.rate_hz, view)
        else:
            try:
                self._triangulate_new()
                self._solve()
                self.scale_rel_sigma = self._window_scale_rel_sigma()
            except (np.linalg.LinAlgError, EstimatorError) as e:
                self.reset(f"optimisation failed: {e}")
        out = self._output(stamp_s, assess.rate_hz, t0, ids.size)
        self._slide()
        return out

    # -- keyframes and window ---------------------------------------------------------------------
    def _is_keyframe(self, fr: WindowFrame) -> bool:
        kf = next((f for f in reversed(self.window) if f.keyframe), self.window[0])
        common = [i for i in fr.obs if i in kf.obs]
        if len(common) < self.cfg.frontend.keyframe_min_tracks:
            return True
        R_bk_bn = np.eye(3)
        for f in self.window[self.window.index(kf) + 1 :]:
            R_bk_bn = R_bk_bn @ f.pre.dR
        R_bk_bn = R_bk_bn @ fr.pre.dR
        R_cn_ck = self.R_bc.T @ R_bk_bn.T @ self.R_bc
        xa = np.array([kf.obs[i] for i in common])
        xb = np.array([fr.obs[i] for i in common])
        fr_par = rotation_compensated_parallax_px(xa, xb, R_cn_ck, self.focal)
        self._last_parallax_px = fr_par
        return fr_par >= self.px.keyframe_parallax_px

    def _slide(self) -> None:
        limit = self.ec.window_size if self.initialised else self.ec.init_window_frames
        if len(self.window) <= limit:
            return
        if not self.window[-2].keyframe:
            self._remove_frame(len(self.window) - 2)
        else:
            if self.initialised:
                self._marginalise_oldest()
            self._remove_frame(0)

    def _remove_frame(self, k: int) -> None:
        fr = self.window[k]
        if k + 1 < len(self.window) and k > 0:
            nxt = self.window[k + 1]
            nxt.pre = fr.pre.merge(nxt.pre)
        elif k == 0 and len(self.window) > 1:
            self.window[1].pre = None
        del self.window[k]
        # re-anchor landmarks anchored here; forget those no frame sees any more
        still = set().union(*(f.obs.keys() for f in self.window)) if self.window else set()
        for i, lm in list(self.landmarks.items()):
            if i not in still:
                del self.landmarks[i]
                continue
            if lm.anchor == fr.serial:
                new = next(f for f in self.window if i in f.obs)
                if self.initialised and np.isfinite(lm.rho) and lm.rho > 0:
                    P_w = fr.R @ (self.R_bc @ (lm.bearing / lm.rho) + self.t_bc) + fr.p
                    P_c = self.R_bc.T @ (new.R.T @ (P_w - new.p) - self.t_bc)
                    lm.rho = 1.0 / P_c[2] if P_c[2] > 1e-3 else float("nan")
                else:
                    lm.rho = float("nan")
                lm.anchor = new.serial
                lm.bearing = np.array([*new.obs[i], 1.0])

    # -- initialisation ---------------------------------------------------------------------------
    def _waiting_reasons(self, seen: bool) -> list[str]:
        """Why the VIO is not initialised between attempts: the last attempt's reasons, and what it waits for."""
        waiting = "waiting for motion (this view was tried)" if seen else "waiting before the next attempt"
        if not self._last_init_reasons:
            return [f"initialising: {waiting}"]
        return [f"not initialised: {r}" for r in self._last_init_reasons] + [f"initialising: {waiting}"]

    def _try_initialise(self, rate_hz: float, view: tuple[tuple[int, ...], float]) -> None:
        # the window starts where its tracks do: a first frame sharing too few features with every
        # later one (the view has changed since: a takeoff, a turn) can never be the structure from
        # motion's reference, and a vehicle that then hovers adds no keyframe to slide it out
        while len(self.window) > 2 and max(len(self.window[0].obs.keys() & f.obs.keys())
                                           for f in self.window[1:]) < SFM_MIN_COMMON:
            self._remove_frame(0)
        if len(self.window) < self.ec.init_min_frames:
            self._reasons.append(f"initialising: {len(self.window)}/{self.ec.init_min_frames} frames")
            return
        self._init_cooldown = self.ec.init_attempt_every - 1
        self._init_view_tried = view
        w = self.window
        pres = [f.pre for f in w[1:]]
        res = initialise([f.obs for f in w], pres, self.T_bc, self.focal, self.ec, self.px.ransac_px,
                         self.ec.init_min_parallax_px * self.px.scale,
                         self.initial_yaw_rad, self.origin)
        self._last_init_reasons = res.reasons
        self.scale_rel_sigma = res.scale_rel_sigma
        if res.structure:
            self._init_cooldown = self.ec.init_retry_frames - 1
        if not res.ok:
            self._reasons.extend(f"not initialised: {r}" for r in res.reasons)
            return
        for k, f in enumerate(w):
            f.R, f.p, f.v = res.R_world_body[k], res.p_world_body[k], res.v_world[k]
            f.bg, f.ba = res.gyro_bias.copy(), np.zeros(3)
        for i, lm in list(self.landmarks.items()):
            a = next(f for f in w if f.serial == lm.anchor)
            if i in res.points_world:
                P_c = self.R_bc.T @ (a.R.T @ (res.points_world[i] - a.p) - self.t_bc)
                lm.rho = 1.0 / P_c[2] if P_c[2] > 1e-3 else float("nan")
        f0 = w[0]
        # the alignment's velocities are rough (errors-in-variables bias of the linear problem): leave them free
        sig = np.array([0.05] * 3 + [1e-3] * 3 + [5.0] * 3 + [0.01] * 3 + [0.2] * 3)
        self.prior = Prior(f0.serial, f0.R.copy(), f0.p.copy(), f0.v.copy(), f0.bg.copy(), f0.ba.copy(), np.diag(1.0 / sig))
        self.initialised = True
        log.debug("init: newest speed %.3f m/s from the alignment", np.linalg.norm(w[-1].v))
        try:
            for _ in range(3):
                self._solve(max_iterations=25)
        except (np.linalg.LinAlgError, EstimatorError) as e:
            self._abandon_init(f"window solve failed: {e}")
            return
        rel = self._window_scale_rel_sigma()
        log.debug("init: newest speed %.3f m/s after the window solve, scale 1-sigma %.2f %%", np.linalg.norm(w[-1].v), 100 * rel)
        self.scale_rel_sigma = rel
        if not rel <= self.ec.init_max_window_scale_rel_sigma:
            self._abandon_init(
                f"window scale 1-sigma {100 * rel:.1f} % > {100 * self.ec.init_max_window_scale_rel_sigma:.1f} %: motion not exciting enough"
            )
            return
        self.init_time_s = w[-1].stamp_s
        log.info("VIO initialised at %.2f s: window scale 1-sigma %.2f %%, gyro bias %s rad/s, excitation %.2f m/s^2",
                 self.init_time_s, 100 * rel, np.round(res.gyro_bias, 4), res.excitation_m_s2)
        self._reasons = []
        while len(self.window) > self.ec.window_size:
            self._marginalise_oldest()
            self._remove_frame(0)
        self._solve(max_iterations=10)
        self.scale_rel_sigma = self._window_scale_rel_sigma()

    def _abandon_init(self, reason: str) -> None:
        self.initialised = False
        self.prior = None
        for lm in self.landmarks.values():
            lm.rho, lm.rho_var = float("nan"), float("inf")
        self._reasons.append(f"not initialised: {reason}")
        self._last_init_reasons = (reason,)

    def _window_scale_rel_sigma(self) -> float:
        """1-sigma of the window's oldest-to-newest displacement length over that length (scale uncertainty)."""
        w = self.window
        d = w[-1].p - w[0].p
        n = float(np.linalg.norm(d))
        if n < 1e-3 or self._cov_p_span is None:
            return float("inf")
        u = d / n
        return float(np.sqrt(max(u @ self._cov_p_span @ u, 0.0)) / n)

    # -- landmarks --------------------------------------------------------------------------------
    def _triangulate_new(self) -> None:
        todo = [i for i, lm in self.landmarks.items() if not (np.isfinite(lm.rho) and lm.rho > 0)]
        cand = []
        for i in todo:
            fs = [f for f in self.window if i in f.obs]
            if len(fs) >= 2:
                cand.append((i, fs))
        if not cand:
            return
        M = max(len(fs) for _, fs in cand)
        N = len(cand)
        Rw = np.tile(np.eye(3), (N, M, 1, 1))
        cw = np.zeros((N, M, 3))
        xo = np.zeros((N, M, 2))
        mask = np.zeros((N, M), dtype=bool)
        for n, (i, fs) in enumerate(cand):
            for m, f in enumerate(fs):
                Rw[n, m] = f.R @ self.R_bc
                cw[n, m] = f.p + f.R @ self.t_bc
                xo[n, m] = f.obs[i]
                mask[n, m] = True
        res = triangulate_batch(Rw, cw, xo, mask, self.focal, self.ec.pixel_sigma_px, 0.0, iterations=2)
        ok = res.ok & (res.parallax_rad > np.radians(1.0)) & (res.rms_px < 3.0)
        for n, (i, fs) in enumerate(cand):
            if not ok[n]:
                continue
            lm = self.landmarks[i]
            a = next(f for f in self.window if f.serial == lm.anchor)
            P_c = self.R_bc.T @ (a.R.T @ (res.p_world[n] - a.p) - self.t_bc)
            if self.ec.min_depth_m < P_c[2] < self.ec.max_depth_m:
                lm.rho = 1.0 / P_c[2]

    # -- the optimisation ---------------------------------------------------------------------------
    def _problem(self):
        w = self.window
        K = len(w)
        idx = {f.serial: k for k, f in enumerate(w)}
        lms = []
        count = self._obs_count()
        for i, lm in self.landmarks.items():
            if not (np.isfinite(lm.rho) and lm.rho > 0) or lm.anchor not in idx:
                continue
            n = count.get(i, 0)
            if n >= self.ec.min_landmark_obs:
                lms.append((n, i))
        lms.sort(reverse=True)
        lms = [i for _, i in lms[: self.ec.max_landmarks]]
        ol, oa, oj, ox = [], [], [], []
        lidx = {i: l for l, i in enumerate(lms)}
        anchor_k = [idx[self.landmarks[i].anchor] for i in lms]
        for k, f in enumerate(w):
            for i, x in f.obs.items():
                l = lidx.get(i)
                if l is not None and anchor_k[l] != k:
                    ol.append(l)
                    oa.append(anchor_k[l])
                    oj.append(k)
                    ox.append(x)
        if ol:  # landmark-major order, as the Jacobian's sparsity bookkeeping expects nothing else
            order = np.lexsort((np.array(oj), np.array(ol)))
            ol, oa, oj = [ol[n] for n in order], [oa[n] for n in order], [oj[n] for n in order]
            ox = [ox[n] for n in order]
        return K, lms, np.array(ol, dtype=np.int64), np.array(oa, dtype=np.int64), np.array(oj, dtype=np.int64), np.array(ox).reshape(-1, 2)

    def _solve(self, max_iterations: int | None = None) -> None:
        w = self.window
        K, lms, ol, oa, oj, ox = self._problem()
        L = len(lms)
        R0 = np.array([f.R for f in w])
        p0 = np.array([f.p for f in w])
        v0 = np.array([f.v for f in w])
        bg0 = np.array([f.bg for f in w])
        ba0 = np.array([f.ba for f in w])
        rho0 = np.array([self.landmarks[i].rho for i in lms])
        bear = np.array([self.landmarks[i].bearing for i in lms]).reshape(-1, 3)
        pres = [f.pre for f in w[1:]]
        P = len(pres)
        dR = np.array([p.dR for p in pres])
        dv = np.array([p.dv for p in pres])
        dp = np.array([p.dp for p in pres])
        JRg = np.array([p.J_R_bg for p in pres])
        Jvg = np.array([p.J_v_bg for p in pres])
        Jva = np.array([p.J_v_ba for p in pres])
        Jpg = np.array([p.J_p_bg for p in pres])
        Jpa = np.array([p.J_p_ba for p in pres])
        bgl = np.array([p.bg_lin for p in pres])
        bal = np.array([p.ba_lin for p in pres])
        dts = np.array([p.dt_s for p in pres])
        S = np.array([p.sqrt_information() for p in pres])
        pr = self.prior
        if pr is None or pr.serial != w[0].serial:
            raise EstimatorError("no prior on the oldest window frame")
        vis_scale = self.focal / self.ec.pixel_sigma_px
        R_bc, t_bc = self.R_bc, self.t_bc
        nobs = ol.size
        n_par = NX * K + L
        n_res = 15 + 15 * P + 2 * nobs
        huber_w = np.ones(nobs)

        def states(x):
            d = x[: NX * K].reshape(K, NX)
            R = R0 @ exp_batch(d[:, 0:3])
            return d, R, p0 + d[:, 3:6], v0 + d[:, 6:9], bg0 + d[:, 9:12], ba0 + d[:, 12:15], rho0 + x[NX * K :]

        cache: dict[str, object] = {}

        def evaluate(x, want_jac: bool):
            d, R, p, v, bg, ba, rho = states(x)
            res = np.empty(n_res)
            # prior on frame 0
            rp = np.concatenate([log_batch((pr.R.T @ R[0])[None])[0], p[0] - pr.p, v[0] - pr.v, bg[0] - pr.bg, ba[0] - pr.ba])
            res[0:15] = pr.sqrt_info @ rp
            blk = J_w = Jv = None
            if want_jac:
                Jp = np.eye(15)
                Jp[0:3, 0:3] = jr_inv_batch(rp[None, 0:3])[0] @ jr_batch(d[None, 0, 0:3])[0]
                blk = pr.sqrt_info @ Jp
            # IMU factors between k and k+1
            if P:
                JrR_all = jr_cache["JrR"] if want_jac else np.zeros((K, 3, 3))
                r_w, J_w = _imu_kernel(R, p, v, bg, ba, dR, dv, dp, JRg, Jvg, Jva, Jpg, Jpa, bgl, bal, dts, S,
                                       JrR_all, G_WORLD, want_jac)
                res[15 : 15 + 15 * P] = r_w.ravel()
            # reprojection
            if nobs:
                JrR_all = jr_cache["JrR"] if want_jac else np.zeros((K, 3, 3))
                e, z, Jv = _reprojection_kernel(R, p, rho, bear, ol, oa, oj, ox, R_bc, t_bc, vis_scale, huber_w,
                                                JrR_all, want_jac)
                res[15 + 15 * P :] = (e * huber_w[:, None]).ravel()
                cache["vis_err"] = e
                cache["z"] = z
            if not want_jac:
                return res, None
            if J_w is None:
                J_w = np.zeros((0, 15, 30))
            if Jv is None:
                Jv = np.zeros((0, 2, 13))
            return res, WindowJacobian(K, L, blk, J_w, Jv, oa, oj, ol)

        jr_cache: dict[str, NDArray] = {}

        def fun(x):
            return evaluate(x, False)[0]

        def fun_jac(x):
            d = x[: NX * K].reshape(K, NX)
            jr_cache["JrR"] = jr_batch(d[:, 0:3])
            return evaluate(x, True)

        def jac(x):
            return fun_jac(x)[1].tocsr()

        x0 = np.zeros(n_par)
        if nobs:
            evaluate(x0, False)
            nrm = np.linalg.norm(cache["vis_err"], axis=1)
            k_h = self.ec.huber_px / self.ec.pixel_sigma_px
            huber_w[:] = np.where(nrm > k_h, np.sqrt(k_h / np.maximum(nrm, 1e-12)), 1.0)
        iters = max_iterations or self.ec.max_iterations
        if self.ec.solver == "scipy":
            sol = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", max_nfev=iters,
                                x_scale="jac", xtol=1e-8, ftol=1e-6)
            x = sol.x
        else:
            x, _, J_sol = levenberg_marquardt_schur(fun_jac, x0, NX * K, iters)
        d, R, p, v, bg, ba, rho = states(x)
        if not np.all(np.isfinite(x)):
            raise EstimatorError("non-finite solution")
        for k, f in enumerate(w):
            f.R, f.p, f.v, f.bg, f.ba = R[k], p[k], v[k], bg[k], ba[k]
        for l, i in enumerate(lms):
            self.landmarks[i].rho = float(rho[l])
        # covariance from J^T J (without the Huber down-weighting's effect on inliers: weights are 1 there)
        npp = NX * K
        J = fun_jac(x)[1] if self.ec.solver == "scipy" else J_sol
        Hpp, Hpl, hll, _ = normal_equations(J, None, npp)
        hll = np.maximum(hll, 1e-12)
        G = Hpl / hll  # [npp, L]
        Spp = Hpp - G @ Hpl.T
        # covariance blocks through the Cholesky factor Spp = C C^T, never the full inverse:
        # cov(a, b) = (C^-1 e_a)^T (C^-1 e_b), diag(G^T Spp^-1 G) = column norms of C^-1 G
        try:
            C = np.linalg.cholesky(Spp + np.eye(npp) * 1e-12)
        except np.linalg.LinAlgError as e:
            raise EstimatorError(f"singular window information: {e}") from None
        kN = K - 1
        sel = np.r_[NX * kN : NX * kN + 6, 3:6]  # newest pose (dtheta, dp), oldest position
        E = np.zeros((npp, sel.size))
        E[sel, np.arange(sel.size)] = 1.0
        Z = solve_triangular(C, E, lower=True, check_finite=False)
        Csel = Z.T @ Z
        self._cov_pose = 0.5 * (Csel[:6, :6] + Csel[:6, :6].T)
        # covariance of p_newest - p_oldest (scale uncertainty of the window)
        a1, a0 = np.r_[3:6], np.r_[6:9]
        self._cov_p_span = Csel[np.ix_(a1, a1)] + Csel[np.ix_(a0, a0)] - Csel[np.ix_(a1, a0)] - Csel[np.ix_(a0, a1)]
        if L:
            Y = solve_triangular(C, G, lower=True, check_finite=False)
            var = 1.0 / hll + np.sum(Y * Y, axis=0)  # diag(G^T Spp^-1 G)
            for l, i in enumerate(lms):
                self.landmarks[i].rho_var = float(var[l])
        # outliers and depth limits
        if nobs:
            evaluate(x, False)
            err_px = np.linalg.norm(cache["vis_err"], axis=1) * self.ec.pixel_sigma_px
            # a solve that has not converged (e.g. right after initialisation) has large residuals
            # everywhere: only residuals far above the bulk are outliers
            thr = max(self.ec.outlier_px, 4.0 * float(np.median(err_px)))
            bad = (err_px > thr) | (cache["z"] <= 0)
            n_bad = np.bincount(ol[bad], minlength=L)
            n_all = np.bincount(ol, minlength=L)
            for n in np.flatnonzero(bad):
                i = lms[ol[n]]
                w[oj[n]].obs.pop(i, None)
            for l in np.flatnonzero((n_bad >= 2) & (2 * n_bad >= n_all)):
                self._drop_landmark(lms[l])  # mostly outliers: a mismatched or moving feature
        for i in lms:
            lm = self.landmarks.get(i)
            if lm is not None and not (1.0 / self.ec.max_depth_m < lm.rho < 1.0 / self.ec.min_depth_m):
                lm.rho, lm.rho_var = float("nan"), float("inf")  # re-triangulated when it can be
        # re-linearise preintegrations whose bias moved
        for k, f in enumerate(w[1:]):
            prev = w[k]
            if np.linalg.norm(prev.bg - f.pre.bg_lin) > 2e-3 or np.linalg.norm(prev.ba - f.pre.ba_lin) > 5e-2:
                f.pre.repropagate(prev.bg, prev.ba)
        self._n_landmarks = L

    def _obs_count(self) -> Counter:
        """Landmark id -> number of window frames observing it."""
        c: Counter = Counter()
        for f in self.window:
            c.update(f.obs.keys())
        return c

    def _drop_landmark(self, i: int) -> None:
        self.landmarks.pop(i, None)
        self._bad_ids.add(i)
        for f in self.window:
            f.obs.pop(i, None)

    def _marginalise_oldest(self) -> None:
        """Prior on frame 1 = Schur complement of frame 0 in {prior(0), imu(0->1)}."""
        f0, f1 = self.window[0], self.window[1]
        pr = self.prior
        assert pr is not None and pr.serial == f0.serial
        pre = f1.pre
        J = np.zeros((30, 30))
        rp = so3_log_safe(pr.R.T @ f0.R)
        Jp = np.eye(15)
        Jp[0:3, 0:3] = jr_inv_batch(rp[None])[0]
        J[0:15, 0:15] = pr.sqrt_info @ Jp
        # IMU factor Jacobian at the current estimate (same expressions as in the solve)
        dbg = f0.bg - pre.bg_lin
        corr = pre.J_R_bg @ dbg
        dRc = pre.dR @ exp_batch(corr[None])[0]
        E = dRc.T @ f0.R.T @ f1.R
        rR = log_batch(E[None])[0]
        Jri = jr_inv_batch(rR[None])[0]
        RiT = f0.R.T
        dt = pre.dt_s
        avb = RiT @ (f1.v - f0.v - G_WORLD * dt)
        apb = RiT @ (f1.p - f0.p - f0.v * dt - 0.5 * G_WORLD * dt * dt)
        Ji = np.zeros((15, 30))
        Ji[0:3, 0:3] = -Jri @ f1.R.T @ f0.R
        Ji[0:3, 15:18] = Jri
        Ji[0:3, 9:12] = -Jri @ E.T @ jr_batch(corr[None])[0] @ pre.J_R_bg
        Ji[3:6, 0:3] = skew_batch(avb[None])[0]
        Ji[3:6, 6:9] = -RiT
        Ji[3:6, 21:24] = RiT
        Ji[3:6, 9:12] = -pre.J_v_bg
        Ji[3:6, 12:15] = -pre.J_v_ba
        Ji[6:9, 0:3] = skew_batch(apb[None])[0]
        Ji[6:9, 3:6] = -RiT
        Ji[6:9, 18:21] = RiT
        Ji[6:9, 6:9] = -RiT * dt
        Ji[6:9, 9:12] = -pre.J_p_bg
        Ji[6:9, 12:15] = -pre.J_p_ba
        Ji[9:12, 9:12], Ji[9:12, 24:27] = -np.eye(3), np.eye(3)
        Ji[12:15, 12:15], Ji[12:15, 27:30] = -np.eye(3), np.eye(3)
        J[15:30] = pre.sqrt_information() @ Ji
        H = J.T @ J
        H00, H01, H11 = H[:15, :15], H[:15, 15:], H[15:, 15:]
        Hm = H11 - H01.T @ np.linalg.solve(H00 + np.eye(15) * 1e-12, H01)
        Hm = 0.5 * (Hm + Hm.T) + np.eye(15) * 1e-9
        try:
            Lc = np.linalg.cholesky(Hm)
        except np.linalg.LinAlgError:
            ev, V = np.linalg.eigh(Hm)
            Hm = (V * np.maximum(ev, 1e-9)) @ V.T
            Lc = np.linalg.cholesky(Hm)
        self.prior = Prior(f1.serial, f1.R.copy(), f1.p.copy(), f1.v.copy(), f1.bg.copy(), f1.ba.copy(), Lc.T)

    # -- outputs ------------------------------------------------------------------------------------
    def _excitation(self) -> float:
        pres = [f.pre for f in self.window[1:] if f.pre is not None]
        return imu_excitation(pres, self.ec.accel_noise_m_s2_rt_hz)

    def _output(self, stamp_s: float, rate_hz: float, t0: float, n_tracks: int) -> VioOutput:
        reasons = list(self._reasons)
        pose = None
        pts = SparsePoints.empty(stamp_s, "vio")
        tracked = 0
        excitation = self._excitation() if len(self.window) > 3 else 0.0
        scale_obs = False
        par = self._last_parallax_px
        if self.initialised and self.window and self.window[-1].stamp_s == stamp_s:
            f = self.window[-1]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = f.R, f.p
            pose = Pose(stamp_s, T, self._cov_pose.copy(), f.v.copy(), source="vio")
            uv, dep, sig = [], [], []
            count = self._obs_count()
            by_serial = {g.serial: g for g in self.window}
            for i, x in f.obs.items():
                lm = self.landmarks.get(i)
                if lm is None or not (np.isfinite(lm.rho) and lm.rho > 0) or not np.isfinite(lm.rho_var):
                    continue
                a = by_serial.get(lm.anchor)
                if a is None or count.get(i, 0) < self.ec.min_landmark_obs:
                    continue
                P_w = a.R @ (self.R_bc @ (lm.bearing / lm.rho) + self.t_bc) + a.p
                P_c = self.R_bc.T @ (f.R.T @ (P_w - f.p) - self.t_bc)
                if P_c[2] <= 0:
                    continue
                d_a = 1.0 / lm.rho
                sd_a = np.sqrt(lm.rho_var) * d_a * d_a
                uv.append(f.uv[i])
                dep.append(P_c[2])
                sig.append(sd_a * P_c[2] / d_a)
            tracked = len(f.obs)
            if uv:
                pts = SparsePoints(stamp_s, np.array(uv), np.array(dep), np.array(sig), source="vio")
            excited = excitation >= self.ec.scale_min_accel_std_m_s2
            sig = self.scale_rel_sigma
            known = bool(np.isfinite(sig) and sig <= self.ec.scale_max_rel_sigma)
            scale_obs = excited and known
            if not excited:
                reasons.append(
                    f"scale not observable now: specific-force spread {excitation:.3f} m/s^2 < "
                    f"{self.ec.scale_min_accel_std_m_s2:.3f} (constant velocity); scale carried from earlier motion"
                )
            if not known:
                reasons.append(
                    f"scale not observable now: window scale 1-sigma {100 * sig:.1f} % > "
                    f"{100 * self.ec.scale_max_rel_sigma:.1f} %; scale carried from earlier motion"
                )
        health = VioHealth(stamp_s, self.initialised and pose is not None, tracked if tracked else n_tracks, par,
                           scale_obs, rate_hz, tuple(reasons))
        return VioOutput(pose, pts, health, (time.perf_counter() - t0) * 1e3, self.scale_rel_sigma,
                         (time.process_time() - self._cpu0) * 1e3)

    def propagate_to(self, t_s: float) -> Pose | None:
        """IMU-rate pose at ``t_s`` (daemon clock) from the newest window state and buffered IMU; None before init.

        Position covariance grows with the accelerometer noise (``sigma_a^2 dt^3 / 3``), rotation with the gyro's.
        """
        if not self.initialised or not self.window:
            return None
        f = self.window[-1]
        R, p, v = f.R, f.p, f.v
        t, g, a = self.imu.arrays()
        sel = (t > f.stamp_s) & (t <= t_s)
        tk = f.stamp_s
        for ti, gi, ai in zip(t[sel], g[sel], a[sel]):
            R, p, v = propagate(R, p, v, f.bg, f.ba, gi, ai, ti - tk)
            tk = ti
        if t_s > tk and sel.any():
            R, p, v = propagate(R, p, v, f.bg, f.ba, g[sel][-1], a[sel][-1], t_s - tk)
        dt = t_s - f.stamp_s
        cov = self._cov_pose.copy()
        cov[:3, :3] += np.eye(3) * self.ec.gyro_noise_rad_s_rt_hz**2 * dt
        cov[3:, 3:] += np.eye(3) * self.ec.accel_noise_m_s2_rt_hz**2 * dt**3 / 3.0
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return Pose(t_s, T, cov, v, source="vio-imu")


@njit(cache=True)
def _skew3(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@njit(cache=True)
def _exp3(phi):
    th = np.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
    K = _skew3(phi)
    if th < 1e-6:
        return np.eye(3) + K + 0.5 * (K @ K)
    return np.eye(3) + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * (K @ K)


@njit(cache=True)
def _log3(R):
    c = min(max((R[0, 0] + R[1, 1] + R[2, 2] - 1.0) * 0.5, -1.0), 1.0)
    th = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return (0.5 + th * th / 12.0) * w
    return th / (2.0 * np.sin(th)) * w


@njit(cache=True)
def _jr3(phi, inverse):
    th = np.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
    K = _skew3(phi)
    KK = K @ K
    if inverse:
        if th < 1e-5:
            return np.eye(3) + 0.5 * K + KK / 12.0
        return np.eye(3) + 0.5 * K + (1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))) * KK
    if th < 1e-5:
        return np.eye(3) - 0.5 * K + KK / 6.0
    return np.eye(3) - ((1.0 - np.cos(th)) / th**2) * K + ((th - np.sin(th)) / th**3) * KK


@njit(cache=True)
def _imu_kernel(R, p, v, bg, ba, dR, dv, dp, JRg, Jvg, Jva, Jpg, Jpa, bgl, bal, dts, S, JrR, g, want_jac):
    """Whitened IMU residuals ``[P, 15]`` and Jacobians ``[P, 15, 30]`` (frames i = k, j = k + 1).

    Same equations as :meth:`Preintegration.residual`; Jacobian columns (dtheta, dp, dv, dbg, dba)
    of frame i then frame j, rotations chained through ``Jr`` of the increments.
    """
    P = dts.size
    rw = np.zeros((P, 15))
    Jw = np.zeros((P, 15, 30))
    for k in range(P):
        Ri, Rj = R[k], R[k + 1]
        dt = dts[k]
        dbg = bg[k] - bgl[k]
        dba = ba[k] - bal[k]
        corr = JRg[k] @ dbg
        dRc = dR[k] @ _exp3(corr)
        RiT = Ri.T.copy()
        E = dRc.T @ RiT @ Rj
        rR = _log3(E)
        dvc = dv[k] + Jvg[k] @ dbg + Jva[k] @ dba
        dpc = dp[k] + Jpg[k] @ dbg + Jpa[k] @ dba
        av = v[k + 1] - v[k] - g * dt
        ap = p[k + 1] - p[k] - v[k] * dt - 0.5 * g * dt * dt
        avb = RiT @ av
        apb = RiT @ ap
        r = np.zeros(15)
        r[0:3] = rR
        r[3:6] = avb - dvc
        r[6:9] = apb - dpc
        r[9:12] = bg[k + 1] - bg[k]
        r[12:15] = ba[k + 1] - ba[k]
        rw[k] = S[k] @ r
        if not want_jac:
            continue
        J = np.zeros((15, 30))
        Jri = _jr3(rR, True)
        J[0:3, 0:3] = -(Jri @ Rj.T @ Ri) @ JrR[k]
        J[0:3, 15:18] = Jri @ JrR[k + 1]
        J[0:3, 9:12] = -Jri @ E.T @ _jr3(corr, False) @ JRg[k]
        J[3:6, 0:3] = _skew3(avb) @ JrR[k]
        J[3:6, 6:9] = -RiT
        J[3:6, 21:24] = RiT
        J[3:6, 9:12] = -Jvg[k]
        J[3:6, 12:15] = -Jva[k]
        J[6:9, 0:3] = _skew3(apb) @ JrR[k]
        J[6:9, 3:6] = -RiT
        J[6:9, 18:21] = RiT
        J[6:9, 6:9] = -RiT * dt
        J[6:9, 9:12] = -Jpg[k]
        J[6:9, 12:15] = -Jpa[k]
        for i in range(3):
            J[9 + i, 9 + i] = -1.0
            J[9 + i, 24 + i] = 1.0
            J[12 + i, 12 + i] = -1.0
            J[12 + i, 27 + i] = 1.0
        Jw[k] = S[k] @ J
    return rw, Jw


@njit(cache=True)
def _mv(M, v):
    return np.array([M[0, 0] * v[0] + M[0, 1] * v[1] + M[0, 2] * v[2],
                     M[1, 0] * v[0] + M[1, 1] * v[1] + M[1, 2] * v[2],
                     M[2, 0] * v[0] + M[2, 1] * v[1] + M[2, 2] * v[2]])


@njit(cache=True)
def _mtv(M, v):
    return np.array([M[0, 0] * v[0] + M[1, 0] * v[1] + M[2, 0] * v[2],
                     M[0, 1] * v[0] + M[1, 1] * v[1] + M[2, 1] * v[2],
                     M[0, 2] * v[0] + M[1, 2] * v[1] + M[2, 2] * v[2]])


@njit(cache=True)
def _reprojection_kernel(R, p, rho, bear, ol, oa, oj, ox, R_bc, t_bc, scale, huber_w, JrR, want_jac):
    """Reprojection errors ``[N, 2]`` (whitened, before Huber), camera z ``[N]`` and the Jacobian
    ``[N, 2, 13]`` (anchor dtheta, dp; target dtheta, dp; inverse depth), Huber weight included.

    Point: ``P_w = R_a (R_bc f / rho + t_bc) + p_a``, ``P_b = R_j^T (P_w - p_j)``,
    ``P_c = R_bc^T (P_b - t_bc)``; rotations perturbed on the right, chained through ``Jr`` of the increments.
    """
    n = ol.size
    e = np.zeros((n, 2))
    zz = np.zeros(n)
    J = np.zeros((n, 2, 13))
    A = np.zeros((2, 3))
    B = np.zeros((2, 3))
    BRa = np.zeros((2, 3))
    T1 = np.zeros((2, 3))
    for k in range(n):
        l, a, j = ol[k], oa[k], oj[k]
        rl = rho[l]
        fc = _mv(R_bc, bear[l])
        q = fc / rl + t_bc
        Ra = R[a]
        Rj = R[j]
        Pw = _mv(Ra, q) + p[a]
        Pb = _mtv(Rj, Pw - p[j])
        Pc = _mtv(R_bc, Pb - t_bc)
        z = Pc[2]
        zs = z if abs(z) > 1e-6 else 1e-6
        zz[k] = z
        e[k, 0] = (Pc[0] / zs - ox[k, 0]) * scale
        e[k, 1] = (Pc[1] / zs - ox[k, 1]) * scale
        if not want_jac:
            continue
        w = scale * huber_w[k]
        # d r / d P_c
        d00 = w / zs
        d02 = -w * Pc[0] / (zs * zs)
        d12 = -w * Pc[1] / (zs * zs)
        # A = dpi R_bc^T  (d r / d P_b);  B = A R_j^T  (d r / d P_w);  BRa = B R_a
        for c in range(3):
            A[0, c] = d00 * R_bc[c, 0] + d02 * R_bc[c, 2]
            A[1, c] = d00 * R_bc[c, 1] + d12 * R_bc[c, 2]
        for r in range(2):
            for c in range(3):
                B[r, c] = A[r, 0] * Rj[c, 0] + A[r, 1] * Rj[c, 1] + A[r, 2] * Rj[c, 2]
        for r in range(2):
            for c in range(3):
                BRa[r, c] = B[r, 0] * Ra[0, c] + B[r, 1] * Ra[1, c] + B[r, 2] * Ra[2, c]
        # anchor rotation: -(BRa skew(q)) Jr_a ; skew(q) columns: [0,q2,-q1], [-q2,0,q0], [q1,-q0,0]
        for r in range(2):
            T1[r, 0] = BRa[r, 1] * q[2] - BRa[r, 2] * q[1]
            T1[r, 1] = -BRa[r, 0] * q[2] + BRa[r, 2] * q[0]
            T1[r, 2] = BRa[r, 0] * q[1] - BRa[r, 1] * q[0]
        Ja = JrR[a]
        for r in range(2):
            for c in range(3):
                J[k, r, c] = -(T1[r, 0] * Ja[0, c] + T1[r, 1] * Ja[1, c] + T1[r, 2] * Ja[2, c])
                J[k, r, 3 + c] = B[r, c]
                J[k, r, 9 + c] = -B[r, c]
        # target rotation: (A skew(P_b)) Jr_j
        for r in range(2):
            T1[r, 0] = A[r, 1] * Pb[2] - A[r, 2] * Pb[1]
            T1[r, 1] = -A[r, 0] * Pb[2] + A[r, 2] * Pb[0]
            T1[r, 2] = A[r, 0] * Pb[1] - A[r, 1] * Pb[0]
        Jj = JrR[j]
        for r in range(2):
            for c in range(3):
                J[k, r, 6 + c] = T1[r, 0] * Jj[0, c] + T1[r, 1] * Jj[1, c] + T1[r, 2] * Jj[2, c]
            J[k, r, 12] = (BRa[r, 0] * fc[0] + BRa[r, 1] * fc[1] + BRa[r, 2] * fc[2]) * (-1.0 / (rl * rl))
    return e, zz, J


@njit(cache=True)
def _jtj_dense(indptr, indices, data, n):
    """Dense ``J^T J`` ``[n, n]`` of a CSR matrix (rows with few non-zeros: sum of row outer products)."""
    H = np.zeros((n, n))
    for r in range(indptr.size - 1):
        a, b = indptr[r], indptr[r + 1]
        for u in range(a, b):
            cu = indices[u]
            du = data[u]
            if du == 0.0:
                continue
            for w in range(a, b):
                H[cu, indices[w]] += du * data[w]
    return H


def jtj_dense(J: sp.csr_matrix) -> NDArray[np.float64]:
    """``(J^T J).toarray()`` for the estimator's CSR Jacobians, without forming the sparse product."""
    return _jtj_dense(J.indptr, J.indices, J.data, J.shape[1])


@njit(cache=True)
def _normal_kernel(npp, L, Jp, Jw, Jv, oa, oj, ol, r, want_g):
    """``J^T J`` blocks (pose-pose ``[npp, npp]``, pose-landmark ``[npp, L]``, landmark diagonal ``[L]``) and
    ``J^T r`` straight from the factor blocks: prior (frame 0), IMU (frames k, k+1), reprojection (anchor
    pose, target pose, inverse depth); ``r`` ordered prior, IMU, reprojection as in the residual vector."""
    Hpp = np.zeros((npp, npp))
    Hpl = np.zeros((npp, L))
    hll = np.zeros(L)
    g = np.zeros(npp + L)
    for a in range(15):
        for b in range(a, 15):
            s = 0.0
            for q in range(15):
                s += Jp[q, a] * Jp[q, b]
            Hpp[a, b] += s
            if b != a:
                Hpp[b, a] += s
        if want_g:
            s = 0.0
            for q in range(15):
                s += Jp[q, a] * r[q]
            g[a] += s
    P = Jw.shape[0]
    for k in range(P):
        o = NX * k
        ro = 15 + 15 * k
        Jk = Jw[k]
        for a in range(30):
            for b in range(a, 30):
                s = 0.0
                for q in range(15):
                    s += Jk[q, a] * Jk[q, b]
                if s != 0.0:
                    Hpp[o + a, o + b] += s
                    if b != a:
                        Hpp[o + b, o + a] += s
            if want_g:
                s = 0.0
                for q in range(15):
                    s += Jk[q, a] * r[ro + q]
                g[o + a] += s
    rv0 = 15 + 15 * P
    idx = np.empty(12, dtype=np.int64)
    for n in range(ol.size):
        a0, j0, l = NX * oa[n], NX * oj[n], ol[n]
        for c in range(6):
            idx[c] = a0 + c
            idx[6 + c] = j0 + c
        Jn = Jv[n]
        r0, r1 = r[rv0 + 2 * n], r[rv0 + 2 * n + 1]
        for u in range(12):
            x0, x1 = Jn[0, u], Jn[1, u]
            iu = idx[u]
            Hpp[iu, iu] += x0 * x0 + x1 * x1
            for w in range(u + 1, 12):
                s = x0 * Jn[0, w] + x1 * Jn[1, w]
                Hpp[iu, idx[w]] += s
                Hpp[idx[w], iu] += s
            Hpl[iu, l] += x0 * Jn[0, 12] + x1 * Jn[1, 12]
            if want_g:
                g[iu] += x0 * r0 + x1 * r1
        hll[l] += Jn[0, 12] * Jn[0, 12] + Jn[1, 12] * Jn[1, 12]
        if want_g:
            g[npp + l] += Jn[0, 12] * r0 + Jn[1, 12] * r1
    return Hpp, Hpl, hll, g


class WindowJacobian:
    """The sliding window's Jacobian as its factor blocks (never assembled for the solver).

    ``prior [15, 15]`` on frame 0's columns; ``imu [P, 15, 30]`` on frames k and k + 1; ``vis [N, 2, 13]`` on
    the anchor pose (6), the target pose (6) and the landmark's inverse depth. Rows: prior, IMU, reprojection.
    ``normal_equations`` gives ``J^T J`` blocks and ``J^T r``; ``tocsr`` / ``toarray`` the assembled matrix.
    """

    def __init__(self, K: int, L: int, prior: NDArray, imu: NDArray, vis: NDArray, oa: NDArray, oj: NDArray, ol: NDArray):
        self.K, self.L = K, L
        self.prior, self.imu, self.vis = prior, imu, vis
        self.oa, self.oj, self.ol = oa, oj, ol
        self.shape = (15 + 15 * imu.shape[0] + 2 * vis.shape[0], NX * K + L)

    def normal_equations(self, r: NDArray | None) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        want_g = r is not None
        rr = np.asarray(r, dtype=np.float64) if want_g else np.zeros(self.shape[0])
        return _normal_kernel(NX * self.K, self.L, self.prior, self.imu, self.vis, self.oa, self.oj, self.ol, rr, want_g)

    def tocsr(self) -> sp.csr_matrix:
        P, N = self.imu.shape[0], self.vis.shape[0]
        rr, cc = np.meshgrid(np.arange(15), np.arange(15), indexing="ij")
        rows, cols, vals = [rr.ravel()], [cc.ravel()], [self.prior.ravel()]
        if P:
            k = np.arange(P)
            r_ = 15 + 15 * k[:, None, None] + np.arange(15)[None, :, None]
            c_ = NX * k[:, None, None] + np.arange(30)[None, None, :]
            rows.append(np.broadcast_to(r_, self.imu.shape).ravel())
            cols.append(np.broadcast_to(c_, self.imu.shape).ravel())
            vals.append(self.imu.ravel())
        if N:
            r0 = 15 + 15 * P + 2 * np.arange(N)
            r_ = r0[:, None, None] + np.arange(2)[None, :, None]
            c_ = np.concatenate([NX * self.oa[:, None] + np.arange(6)[None], NX * self.oj[:, None] + np.arange(6)[None],
                                 (NX * self.K + self.ol)[:, None]], axis=1)[:, None, :]
            rows.append(np.broadcast_to(r_, self.vis.shape).ravel())
            cols.append(np.broadcast_to(c_, self.vis.shape).ravel())
            vals.append(self.vis.ravel())
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=self.shape)

    def toarray(self) -> NDArray:
        return self.tocsr().toarray()

    @property
    def T(self):
        return self.tocsr().T


def normal_equations(J, r: NDArray | None, n_pose: int) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """``(H_pp, H_pl, diag H_ll, J^T r)`` of a :class:`WindowJacobian` or of a sparse matrix (``J^T r`` zero without ``r``)."""
    if isinstance(J, WindowJacobian):
        return J.normal_equations(r)
    H = jtj_dense(J)
    g = J.T @ r if r is not None else np.zeros(J.shape[1])
    return H[:n_pose, :n_pose], H[:n_pose, n_pose:], np.diag(H)[n_pose:].copy(), g


def levenberg_marquardt_schur(fun_jac, x0: NDArray, n_pose: int, max_iterations: int,
                              lam0: float = 1e-4, ftol: float = 1e-7) -> NDArray:
    """Levenberg-Marquardt for ``min |fun(x)|^2`` whose parameters after ``n_pose`` each touch
    their own residuals only (landmark inverse depths), so their block of ``J^T J`` is diagonal
    and is eliminated by the Schur complement: per iteration one dense ``n_pose`` solve.

    ``fun_jac(x) -> (r [m], J)``, J a sparse ``[m, n]`` matrix or a :class:`WindowJacobian`. Returns the best ``(x, r, J)`` found; the last
    call of ``fun_jac`` is at the returned ``x`` only when the last step was accepted, so callers
    that depend on side effects of ``fun_jac`` re-evaluate.
    """
    x = x0.copy()
    r, J = fun_jac(x)
    cost = float(r @ r)
    lam = lam0
    for _ in range(max_iterations):
        Hpp, Hpl, hll, g = normal_equations(J, r, n_pose)
        improved = False
        for _try in range(6):
            Hd = Hpp + np.diag(lam * np.diag(Hpp) + 1e-9)
            hd = hll * (1.0 + lam) + 1e-9
            G = Hpl / hd
            Sc = Hd - G @ Hpl.T
            bS = g[:n_pose] - G @ g[n_pose:]
            try:
                dp = -cho_solve(cho_factor(Sc, check_finite=False), bS, check_finite=False)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dl = -(g[n_pose:] + Hpl.T @ dp) / hd
            xn = x + np.concatenate([dp, dl])
            rn, Jn = fun_jac(xn)
            cn = float(rn @ rn)
            if np.isfinite(cn) and cn < cost:
                improved = True
                rel = (cost - cn) / max(cost, 1e-12)
                x, r, J, cost = xn, rn, Jn, cn
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 4.0
        if not improved or rel < ftol:
            break
    return x, r, J


def so3_log_safe(R: NDArray) -> NDArray:
    return log_batch(np.asarray(R)[None])[0]
