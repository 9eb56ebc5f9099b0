"""On-manifold IMU preintegration (Forster et al., "On-Manifold Preintegration for Real-Time
Visual-Inertial Odometry", T-RO 2017) with bias states and first-order bias Jacobians.

Frames and signs: world = local NED, gravity ``G_WORLD = (0, 0, +9.80665)`` m/s^2 (down); body FRD.
The accelerometer measures specific force ``f = R_wb^T (a_w - g_w)`` (at rest, level: (0, 0, -g)).
Between times i and j, with bias-corrected measurements ``w = w_m - b_g``, ``f = f_m - b_a``:

    R_j = R_i dR_ij
    v_j = v_i + g dt_ij + R_i dv_ij
    p_j = p_i + v_i dt_ij + 1/2 g dt_ij^2 + R_i dp_ij

The error state of the preintegrated measurement orders ``(dtheta, dv, dp, db_g, db_a)`` (15);
rotation errors are right perturbations ``dR_true = dR_hat Exp(dtheta)``. Integration uses the
midpoint of linearly interpolated samples (exact for piecewise-constant rates and accelerations).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.geometry import skew, so3_exp, so3_log

GRAVITY_M_S2 = 9.80665
G_WORLD = np.array([0.0, 0.0, GRAVITY_M_S2])


@njit(cache=True)
def _skew_nb(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@njit(cache=True)
def _integrate_kernel(t, g, a, bg, ba, ng2, na2, nbg2, nba2):
    """Loop of :meth:`Preintegration._step` over a resampled segment (same equations, compiled)."""
    dR = np.eye(3)
    dv = np.zeros(3)
    dp = np.zeros(3)
    JRg = np.zeros((3, 3))
    Jvg = np.zeros((3, 3))
    Jva = np.zeros((3, 3))
    Jpg = np.zeros((3, 3))
    Jpa = np.zeros((3, 3))
    cov = np.zeros((15, 15))
    total = 0.0
    I3 = np.eye(3)
    for k in range(t.size - 1):
        dt = t[k + 1] - t[k]
        if dt <= 0:
            continue
        w = 0.5 * (g[k] + g[k + 1]) - bg
        f = 0.5 * (a[k] + a[k + 1]) - ba
        phi = w * dt
        th = np.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
        K = _skew_nb(phi)
        KK = K @ K
        if th < 1e-6:
            Rinc = I3 + K + 0.5 * KK
            Jr = I3 - 0.5 * K + KK / 6.0
        else:
            Rinc = I3 + (np.sin(th) / th) * K + ((1.0 - np.cos(th)) / th**2) * KK
            Jr = I3 - ((1.0 - np.cos(th)) / th**2) * K + ((th - np.sin(th)) / th**3) * KK
        fx = _skew_nb(f)
        dR_fx = dR @ fx
        F = np.eye(15)
        F[0:3, 0:3] = Rinc.T
        F[0:3, 9:12] = -Jr * dt
        F[3:6, 0:3] = -dR_fx * dt
        F[3:6, 12:15] = -dR * dt
        F[6:9, 0:3] = -0.5 * dR_fx * dt * dt
        F[6:9, 3:6] = I3 * dt
        F[6:9, 12:15] = -0.5 * dR * dt * dt
        G = np.zeros((15, 6))
        G[0:3, 0:3] = Jr * dt
        G[3:6, 3:6] = dR * dt
        G[6:9, 3:6] = 0.5 * dR * dt * dt
        Qm = np.zeros((6, 6))
        for i in range(3):
            Qm[i, i] = ng2 / dt
            Qm[3 + i, 3 + i] = na2 / dt
        Q = G @ Qm @ G.T
        for i in range(3):
            Q[9 + i, 9 + i] += nbg2 * dt
            Q[12 + i, 12 + i] += nba2 * dt
        cov = F @ cov @ F.T + Q
        Jpa = Jpa + Jva * dt - 0.5 * dR * dt * dt
        Jpg = Jpg + Jvg * dt - 0.5 * dR_fx @ JRg * dt * dt
        Jva = Jva - dR * dt
        Jvg = Jvg - dR_fx @ JRg * dt
        JRg = Rinc.T @ JRg - Jr * dt
        acc_w = dR @ f
        dp = dp + dv * dt + 0.5 * acc_w * dt * dt
        dv = dv + acc_w * dt
        dR = dR @ Rinc
        total += dt
    return total, dR, dv, dp, JRg, Jvg, Jva, Jpg, Jpa, cov


def right_jacobian_so3(phi: NDArray) -> NDArray[np.float64]:
    """Right Jacobian of SO(3): ``Exp(phi + d) ~= Exp(phi) Exp(Jr(phi) d)``."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    # Jr = I - (1 - cos t)/t^2 K + (t - sin t)/t^3 K^2
    return np.eye(3) - ((1.0 - np.cos(theta)) / theta**2) * K + ((theta - np.sin(theta)) / theta**3) * K @ K


def right_jacobian_inv_so3(phi: NDArray) -> NDArray[np.float64]:
    """Inverse right Jacobian: ``Log(Exp(phi) Exp(d)) ~= phi + Jr^-1(phi) d``."""
    phi = np.asarray(phi, dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = skew(phi)
    if theta < 1e-6:
        return np.eye(3) + 0.5 * K + K @ K / 12.0
    # Jr^-1 = I + 1/2 K + (1/t^2 - (1 + cos t) / (2 t sin t)) K^2
    return np.eye(3) + 0.5 * K + (1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))) * K @ K


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time noise densities of the IMU (see :class:`companion.vio.config.EstimatorConfig`)."""

    gyro_rad_s_rt_hz: float
    accel_m_s2_rt_hz: float
    gyro_bias_rw: float  # [rad/s^2/sqrt(Hz)]
    accel_bias_rw: float  # [m/s^3/sqrt(Hz)]


def resample_segment(
    stamps_s: NDArray, gyro: NDArray, accel: NDArray, t0_s: float, t1_s: float
) -> tuple[NDArray, NDArray, NDArray]:
    """Samples ``[N]``, ``[N,3]``, ``[N,3]`` bracketing ``[t0, t1]`` -> the same on the grid
    ``[t0, stamps strictly inside, t1]`` with linearly interpolated end values.
    """
    t = np.asarray(stamps_s, dtype=np.float64)
    if t.size < 2 or t[0] > t0_s + 1e-12 or t[-1] < t1_s - 1e-12:
        raise ContractError(
            f"IMU samples must bracket [{t0_s:.4f}, {t1_s:.4f}] s, got "
            f"{'none' if t.size == 0 else f'[{t[0]:.4f}, {t[-1]:.4f}]'} ({t.size} samples)"
        )
    if t1_s < t0_s:
        raise ContractError(f"segment end {t1_s} before start {t0_s}")
    inside = (t > t0_s) & (t < t1_s)
    grid = np.concatenate([[t0_s], t[inside], [t1_s]])
    g = np.stack([np.interp(grid, t, gyro[:, k]) for k in range(3)], axis=1)
    a = np.stack([np.interp(grid, t, accel[:, k]) for k in range(3)], axis=1)
    return grid, g, a


class Preintegration:
    """Preintegrated IMU between two frames, linearised at biases ``(bg_lin, ba_lin)``.

    Holds the raw (resampled) samples so it can be re-integrated at new biases (``repropagate``)
    and merged with the next segment (``merge``).
    """

    def __init__(self, bg_lin: NDArray, ba_lin: NDArray, noise: ImuNoise):
        self.bg_lin = np.asarray(bg_lin, dtype=np.float64).copy()
        self.ba_lin = np.asarray(ba_lin, dtype=np.float64).copy()
        self.noise = noise
        self._t = np.empty(0)
        self._g = np.empty((0, 3))
        self._a = np.empty((0, 3))
        self._reset_state()

    def _reset_state(self) -> None:
        self.dt_s = 0.0
        self.dR = np.eye(3)
        self.dv = np.zeros(3)
        self.dp = np.zeros(3)
        self.J_R_bg = np.zeros((3, 3))
        self.J_v_bg = np.zeros((3, 3))
        self.J_v_ba = np.zeros((3, 3))
        self.J_p_bg = np.zeros((3, 3))
        self.J_p_ba = np.zeros((3, 3))
        self.cov = np.zeros((15, 15))
        self._sqrt_info: NDArray | None = None

    @staticmethod
    def from_samples(
        stamps_s: NDArray, gyro: NDArray, accel: NDArray, t0_s: float, t1_s: float,
        bg_lin: NDArray, ba_lin: NDArray, noise: ImuNoise,
    ) -> "Preintegration":
        """Integrate samples bracketing ``[t0_s, t1_s]`` (see :func:`resample_segment`)."""
        pre = Preintegration(bg_lin, ba_lin, noise)
        grid, g, a = resample_segment(stamps_s, np.asarray(gyro, float), np.asarray(accel, float), t0_s, t1_s)
        pre._t, pre._g, pre._a = grid, g, a
        pre._integrate_all()
        return pre

    def _integrate_all(self) -> None:
        """Integrate the stored samples from scratch (compiled loop; :meth:`_step` is the reference)."""
        self._reset_state()
        if self._t.size < 2:
            return
        n = self.noise
        (self.dt_s, self.dR, self.dv, self.dp, self.J_R_bg, self.J_v_bg, self.J_v_ba, self.J_p_bg, self.J_p_ba,
         self.cov) = _integrate_kernel(self._t, self._g, self._a, self.bg_lin, self.ba_lin, n.gyro_rad_s_rt_hz**2,
                                       n.accel_m_s2_rt_hz**2, n.gyro_bias_rw**2, n.accel_bias_rw**2)
        self._sqrt_info = None

    def integrate_reference(self) -> None:
        """Pure-numpy integration of the stored samples, step by step (agreement reference)."""
        self._reset_state()
        t, g, a = self._t, self._g, self._a
        for k in range(t.size - 1):
            dt = t[k + 1] - t[k]
            if dt <= 0:
                continue
            self._step(0.5 * (g[k] + g[k + 1]), 0.5 * (a[k] + a[k + 1]), dt)

    def _step(self, gyro: NDArray, accel: NDArray, dt: float) -> None:
        n = self.noise
        w = gyro - self.bg_lin
        f = accel - self.ba_lin
        dR = self.dR
        phi = w * dt
        Rinc = so3_exp(phi)
        Jr = right_jacobian_so3(phi)
        fx = skew(f)
        dR_fx = dR @ fx
        # error-state transition, order (dtheta, dv, dp, dbg, dba)
        F = np.eye(15)
        F[0:3, 0:3] = Rinc.T
        F[0:3, 9:12] = -Jr * dt
        F[3:6, 0:3] = -dR_fx * dt
        F[3:6, 12:15] = -dR * dt
        F[6:9, 0:3] = -0.5 * dR_fx * dt * dt
        F[6:9, 3:6] = np.eye(3) * dt
        F[6:9, 12:15] = -0.5 * dR * dt * dt
        # discrete noise: white noise density^2 / dt on the measurement, bias random walk density^2 * dt
        Q = np.zeros((15, 15))
        G = np.zeros((15, 6))
        G[0:3, 0:3] = Jr * dt
        G[3:6, 3:6] = dR * dt
        G[6:9, 3:6] = 0.5 * dR * dt * dt
        Qm = np.diag([n.gyro_rad_s_rt_hz**2 / dt] * 3 + [n.accel_m_s2_rt_hz**2 / dt] * 3)
        Q += G @ Qm @ G.T
        Q[9:12, 9:12] = np.eye(3) * n.gyro_bias_rw**2 * dt
        Q[12:15, 12:15] = np.eye(3) * n.accel_bias_rw**2 * dt
        # Sigma = F Sigma F^T + Q
        self.cov = F @ self.cov @ F.T + Q
        # bias Jacobians (Forster eq. in appendix), position/velocity first: they use the old dR
        self.J_p_ba += self.J_v_ba * dt - 0.5 * dR * dt * dt
        self.J_p_bg += self.J_v_bg * dt - 0.5 * dR_fx @ self.J_R_bg * dt * dt
        self.J_v_ba += -dR * dt
        self.J_v_bg += -dR_fx @ self.J_R_bg * dt
        self.J_R_bg = Rinc.T @ self.J_R_bg - Jr * dt
        # the measurement itself
        acc_w = dR @ f
        self.dp += self.dv * dt + 0.5 * acc_w * dt * dt
        self.dv += acc_w * dt
        self.dR = dR @ Rinc
        self.dt_s += dt
        self._sqrt_info = None

    def repropagate(self, bg_lin: NDArray, ba_lin: NDArray) -> None:
        """Re-integrate the stored samples at new linearisation biases."""
        self.bg_lin = np.asarray(bg_lin, dtype=np.float64).copy()
        self.ba_lin = np.asarray(ba_lin, dtype=np.float64).copy()
        self._integrate_all()

    def merge(self, later: "Preintegration") -> "Preintegration":
        """A new preintegration over this segment followed by ``later`` (which must start at our end)."""
        if self._t.size and later._t.size and abs(later._t[0] - self._t[-1]) > 1e-9:
            raise ContractError(f"segments do not join: {self._t[-1]:.6f} vs {later._t[0]:.6f} s")
        out = Preintegration(self.bg_lin, self.ba_lin, self.noise)
        out._t = np.concatenate([self._t, later._t[1:]])
        out._g = np.concatenate([self._g, later._g[1:]])
        out._a = np.concatenate([self._a, later._a[1:]])
        out._integrate_all()
        return out

    @property
    def t0_s(self) -> float:
        return float(self._t[0])

    @property
    def t1_s(self) -> float:
        return float(self._t[-1])

    @property
    def mean_accel(self) -> NDArray[np.float64]:
        return self._a.mean(axis=0)

    def corrected(self, bg: NDArray, ba: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """First-order bias-corrected ``(dR, dv, dp)`` at biases ``bg``, ``ba``."""
        dbg = np.asarray(bg) - self.bg_lin
        dba = np.asarray(ba) - self.ba_lin
        dR = self.dR @ so3_exp(self.J_R_bg @ dbg)
        dv = self.dv + self.J_v_bg @ dbg + self.J_v_ba @ dba
        dp = self.dp + self.J_p_bg @ dbg + self.J_p_ba @ dba
        return dR, dv, dp

    def sqrt_information(self) -> NDArray[np.float64]:
        """Upper-triangular ``L^T`` with ``L L^T = cov^-1`` so that ``L^T r`` is whitened (15x15)."""
        if self._sqrt_info is None:
            cov = self.cov + np.eye(15) * 1e-12
            info = np.linalg.inv(cov)
            info = 0.5 * (info + info.T)
            self._sqrt_info = np.linalg.cholesky(info).T
        return self._sqrt_info

    def residual(
        self, R_i: NDArray, p_i: NDArray, v_i: NDArray, bg_i: NDArray, ba_i: NDArray,
        R_j: NDArray, p_j: NDArray, v_j: NDArray, bg_j: NDArray, ba_j: NDArray,
    ) -> NDArray[np.float64]:
        """Unwhitened 15-residual (rotation, velocity, position, gyro bias, accel bias) between states i, j."""
        dR, dv, dp = self.corrected(bg_i, ba_i)
        dt = self.dt_s
        RiT = R_i.T
        r = np.empty(15)
        r[0:3] = so3_log(dR.T @ RiT @ R_j)
        r[3:6] = RiT @ (v_j - v_i - G_WORLD * dt) - dv
        r[6:9] = RiT @ (p_j - p_i - v_i * dt - 0.5 * G_WORLD * dt * dt) - dp
        r[9:12] = bg_j - bg_i
        r[12:15] = ba_j - ba_i
        return r


def predict_state(
    R_i: NDArray, p_i: NDArray, v_i: NDArray, pre: Preintegration, bg: NDArray, ba: NDArray
) -> tuple[NDArray, NDArray, NDArray]:
    """State at the segment end from the state at its start: ``(R_j, p_j, v_j)``."""
    dR, dv, dp = pre.corrected(bg, ba)
    dt = pre.dt_s
    R_j = R_i @ dR
    v_j = v_i + G_WORLD * dt + R_i @ dv
    p_j = p_i + v_i * dt + 0.5 * G_WORLD * dt * dt + R_i @ dp
    return R_j, p_j, v_j


def propagate(
    R: NDArray, p: NDArray, v: NDArray, bg: NDArray, ba: NDArray, gyro: NDArray, accel: NDArray, dt_s: float
) -> tuple[NDArray, NDArray, NDArray]:
    """One IMU-rate strapdown step (for control between camera frames): returns ``(R, p, v)``."""
    w = np.asarray(gyro) - bg
    f = np.asarray(accel) - ba
    a_w = R @ f + G_WORLD
    p2 = p + v * dt_s + 0.5 * a_w * dt_s * dt_s
    v2 = v + a_w * dt_s
    R2 = R @ so3_exp(w * dt_s)
    return R2, p2, v2
