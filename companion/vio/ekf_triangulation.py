"""Second metric source: triangulate tracked features from the autopilot's own EKF poses.

When the autopilot's EKF reports a healthy absolute position (ATTITUDE + LOCAL_POSITION_NED), the
camera poses are known metrically, so tracked features can be triangulated directly. The result
has the same form as the VIO's (:class:`SparsePoints` for the current frame, with a 1-sigma from
the triangulation geometry) and is independent of the VIO's scale, so it also serves as a scale
reference.

Method per track (vectorised over tracks): linear midpoint/DLT triangulation in the world frame
from its first and last ``max_frames - 1`` observations, then Gauss-Newton on the reprojection error. The
covariance of the point is ``(J^T W J)^-1`` with each observation's variance
``sigma_px^2 + (f * pose_sigma_m / range)^2`` (pixel noise plus the EKF's relative position
noise mapped into pixels); the depth sigma is that covariance projected on the current optical
axis. Points whose rays span less than ``min_parallax_deg``, whose relative sigma exceeds
``max_rel_sigma``, that lie behind a camera, or whose rms reprojection exceeds ``max_reproj_px``
are not reported.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import CameraIntrinsics, Pose, SparsePoints
from companion.vio.config import EkfTriangulationConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriangulationResult:
    """Per point: world position ``[N, 3]``, covariance ``[N, 3, 3]`` [m^2], max ray angle [rad], rms reprojection [px], ok mask."""

    p_world: NDArray[np.float64]
    cov: NDArray[np.float64]
    parallax_rad: NDArray[np.float64]
    rms_px: NDArray[np.float64]
    ok: NDArray[np.bool_]


def triangulate_batch(
    R_world_cam: NDArray, p_world_cam: NDArray, xn: NDArray, mask: NDArray,
    focal_px: float, pixel_sigma_px: float, pose_sigma_m: float, iterations: int = 4,
) -> TriangulationResult:
    """Triangulate ``N`` points from up to ``M`` observations each.

    R_world_cam ``[N, M, 3, 3]``, p_world_cam ``[N, M, 3]`` (camera centres, world), xn ``[N, M, 2]``
    normalised image coordinates (x/z, y/z), mask ``[N, M]`` which observations exist.
    """
    N, M = mask.shape
    w = mask.astype(np.float64)
    # rays in the world
    f_c = np.concatenate([xn, np.ones((N, M, 1))], axis=2)
    d = np.einsum("nmij,nmj->nmi", R_world_cam, f_c)
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    # midpoint: sum_k (I - d d^T) (X - c_k) = 0
    P = np.eye(3)[None, None] - d[..., :, None] * d[..., None, :]
    A = np.einsum("nm,nmij->nij", w, P)
    b = np.einsum("nm,nmij,nmj->ni", w, P, p_world_cam)
    det = np.linalg.det(A)
    good = np.abs(det) > 1e-12
    X = np.zeros((N, 3))
    X[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    # max ray angle between observations (parallax)
    cosang = np.einsum("nmi,nki->nmk", d, d)
    cosang = np.where(w[:, :, None] * w[:, None, :] > 0, cosang, 1.0)
    parallax = np.arccos(np.clip(cosang.min(axis=(1, 2)), -1.0, 1.0))
    cov = np.full((N, 3, 3), np.nan)
    rms = np.full(N, np.inf)
    for it in range(iterations + 1):
        # point in each camera: pc = R^T (X - c)
        pc = np.einsum("nmji,nmj->nmi", R_world_cam, X[:, None, :] - p_world_cam)
        z = pc[..., 2]
        zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
        r = pc[..., :2] / zs[..., None] - xn  # [N, M, 2] normalised
        # d(proj)/d(pc) @ R^T
        Jp = np.zeros((N, M, 2, 3))
        Jp[..., 0, 0] = 1.0 / zs
        Jp[..., 1, 1] = 1.0 / zs
        Jp[..., 0, 2] = -pc[..., 0] / zs**2
        Jp[..., 1, 2] = -pc[..., 1] / zs**2
        J = np.einsum("nmab,nmcb->nmac", Jp, R_world_cam)  # [N, M, 2, 3]
        # per-observation variance in normalised units
        rng_m = np.linalg.norm(pc, axis=2)
        var = (pixel_sigma_px**2 + (focal_px * pose_sigma_m / np.maximum(rng_m, 1e-3)) ** 2) / focal_px**2
        wi = w / var
        H = np.einsum("nm,nmai,nmaj->nij", wi, J, J)
        g = np.einsum("nm,nmai,nma->ni", wi, J, r)
        Hok = good & (np.abs(np.linalg.det(H)) > 1e-30)
        if it == iterations:
            cov[Hok] = np.linalg.inv(H[Hok])
            rms = np.sqrt(np.sum(w[..., None] * r**2, axis=(1, 2)) / np.maximum(np.sum(w, axis=1), 1)) * focal_px
            front = np.all((z > 0) | (w == 0), axis=1)
            good = Hok & front
            break
        step = np.zeros((N, 3))
        step[Hok] = np.linalg.solve(H[Hok], g[Hok][..., None])[..., 0]
        X = X - step
    return TriangulationResult(X, cov, parallax, rms, good)


class EkfTriangulator:
    """Keeps recent observations of each track with the camera pose of its frame; triangulates on demand.

    Call :meth:`add` once per frame with the EKF pose (or ``None`` / ``ekf_healthy=False`` when the
    EKF has no healthy absolute position: history is then cleared and nothing is reported).
    """

    def __init__(self, intrinsics: CameraIntrinsics, T_body_cam: NDArray, cfg: EkfTriangulationConfig | None = None):
        if np.shape(T_body_cam) != (4, 4):
            raise ContractError(f"T_body_cam must be 4x4, got {np.shape(T_body_cam)}")
        self.K = intrinsics
        self.T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
        self.cfg = cfg or EkfTriangulationConfig()
        self._frames: OrderedDict[int, tuple[NDArray, NDArray]] = OrderedDict()  # frame no -> (R_wc, c_w)
        self._obs: dict[int, list[tuple[int, NDArray]]] = {}  # track id -> [(frame no, xn)]
        self._frame_no = 0
        self.reasons: tuple[str, ...] = ()

    def reset(self, reason: str) -> None:
        if self._frames:
            log.info("EKF triangulation reset: %s", reason)
        self._frames.clear()
        self._obs.clear()

    def add(self, stamp_s: float, T_world_body_ekf: Pose | None, ids: NDArray, uv_px: NDArray,
            ekf_healthy: bool = True) -> SparsePoints:
        """Add one frame's tracks ``ids [N]``, ``uv_px [N, 2]`` seen at EKF pose; points for this frame."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if uv.shape[0] != ids.shape[0]:
            raise ContractError(f"ids [N] and uv_px [N,2] disagree: {ids.shape} vs {uv.shape}")
        empty = SparsePoints.empty(stamp_s, "ekf")
        if T_world_body_ekf is None or not ekf_healthy:
            self.reset("EKF position not healthy")
            self.reasons = ("EKF position not healthy: no triangulation",)
            return empty
        T_wc = T_world_body_ekf.T_world_body @ self.T_body_cam
        fno = self._frame_no
        self._frame_no += 1
        self._frames[fno] = (T_wc[:3, :3].copy(), T_wc[:3, 3].copy())
        xn = np.stack([(uv[:, 0] - self.K.cx) / self.K.fx, (uv[:, 1] - self.K.cy) / self.K.fy], axis=1)
        live = set(ids.tolist())
        for tid in list(self._obs):
            if tid not in live:
                del self._obs[tid]
        for tid, x in zip(ids.tolist(), xn):
            lst = self._obs.setdefault(tid, [])
            lst.append((fno, x))
            if len(lst) > self.cfg.max_frames:
                # keep the track's first observation: it has the longest baseline to the newest one,
                # so a track keeps its depth while the vehicle hovers or stands after moving
                del lst[1]
        # drop frames no track refers to
        oldest = min((lst[0][0] for lst in self._obs.values()), default=fno)
        for k in list(self._frames):
            if k < oldest:
                del self._frames[k]
        sel = [i for i, tid in enumerate(ids.tolist()) if len(self._obs[tid]) >= self.cfg.min_observations]
        if not sel:
            self.reasons = ("no track seen in enough frames yet",)
            return empty
        M = self.cfg.max_frames
        N = len(sel)
        Rw = np.tile(np.eye(3), (N, M, 1, 1))
        cw = np.zeros((N, M, 3))
        xo = np.zeros((N, M, 2))
        mask = np.zeros((N, M), dtype=bool)
        for n, i in enumerate(sel):
            for m, (f, x) in enumerate(self._obs[int(ids[i])]):
                Rw[n, m], cw[n, m] = self._frames[f]
                xo[n, m] = x
                mask[n, m] = True
        res = triangulate_batch(Rw, cw, xo, mask, 0.5 * (self.K.fx + self.K.fy), self.cfg.pixel_sigma_px, self.cfg.pose_sigma_m)
        R_wc, c_w = T_wc[:3, :3], T_wc[:3, 3]
        pc = (res.p_world - c_w) @ R_wc
        depth = pc[:, 2]
        ez = R_wc[:, 2]
        with np.errstate(invalid="ignore"):
            sigma = np.sqrt(np.einsum("i,nij,j->n", ez, res.cov, ez))
        ok = (
            res.ok & (depth > 0) & np.isfinite(sigma)
            & (res.parallax_rad >= np.radians(self.cfg.min_parallax_deg))
            & (sigma <= self.cfg.max_rel_sigma * np.abs(depth))
            & (res.rms_px <= self.cfg.max_reproj_px)
        )
        idx = np.asarray(sel)[ok]
        self.reasons = () if ok.any() else (f"{N} tracks triangulated, none passed parallax/sigma/reprojection gates",)
        return SparsePoints(stamp_s, uv[idx], depth[ok], sigma[ok], source="ekf")
