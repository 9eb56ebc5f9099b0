"""Feature front end: Shi-Tomasi corners over a grid, pyramidal KLT with a forward-backward check,
affine refinement of every track against its own template (:mod:`companion.vio.affine_klt`),
no corners or tracks on silhouettes against textureless background, essential-matrix RANSAC
helped by the IMU-predicted rotation, persistent track ids, keyframe flag.

OpenCV does the pixels; this module owns the bookkeeping. Conventions: pixels (u, v) with integer
pixel centres; ``R_cur_prev`` rotates previous-camera vectors into the current camera (OpenCV
optical frames), e.g. from the gyro: ``R_bc^T dR_prev_cur^T R_bc``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.types import CameraIntrinsics
from companion.vio.affine_klt import refine_affine, sample_templates
from companion.vio.config import FrontendConfig, FrontendPixels, frontend_pixels

log = logging.getLogger(__name__)

_threads_set = False


def set_opencv_threads(n: int) -> None:
    """``cv2.setNumThreads`` once per process (1 keeps the front end from competing with other stages)."""
    global _threads_set
    if not _threads_set:
        cv2.setNumThreads(int(n))
        _threads_set = True


@dataclass(frozen=True)
class Tracks:
    """Tracks of one frame: ids ``[N]`` (persistent), pixels ``[N, 2]``, age in frames ``[N]``, and stats."""

    ids: NDArray[np.int64]
    uv_px: NDArray[np.float64]
    age: NDArray[np.int64]
    keyframe: bool
    parallax_px: float  # median rotation-compensated displacement since the last keyframe [px]
    n_tracked: int  # survived KLT + checks from the previous frame
    n_new: int  # newly detected this frame


def flat_fraction(gray: NDArray, cfg: FrontendConfig, px: FrontendPixels) -> NDArray[np.float32]:
    """Share ``[H, W]`` of each pixel's KLT window (``px.klt_window_px``) that is textureless (rms gradient below
    ``flat_gradient_grey_px``, i.e. sensor noise only: sky, a blank wall).

    A window that is part textureless sits on the silhouette of a surface against it (the horizon,
    a tree against the sky): its corner is a T-junction that slides along the outline as the camera
    moves, not a fixed point, and KLT follows it happily.
    """
    g = gray.astype(np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)  # grey levels per pixel
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    energy = cv2.boxFilter(gx * gx + gy * gy, -1, (3, 3))
    flat = (energy < cfg.flat_gradient_grey_px**2).astype(np.float32)
    return cv2.boxFilter(flat, -1, (px.klt_window_px, px.klt_window_px), borderType=cv2.BORDER_REPLICATE)


def grid_corners(gray: NDArray, existing_uv: NDArray, n_wanted: int, cfg: FrontendConfig, px: FrontendPixels,
                 flat: NDArray | None = None) -> NDArray[np.float64]:
    """Shi-Tomasi corners ``[M, 2]`` spread over a ``grid_rows x grid_cols`` grid, ``px.min_distance_px`` apart
    and away from existing tracks and from windows more than ``max_flat_fraction`` textureless
    (``flat``: :func:`flat_fraction`)."""
    H, W = gray.shape
    if flat is None:
        flat = flat_fraction(gray, cfg, px)
    mask = np.where(flat > cfg.max_flat_fraction, 0, 255).astype(np.uint8)
    r = int(px.min_distance_px)
    for u, v in np.asarray(existing_uv).reshape(-1, 2):
        cv2.circle(mask, (int(round(u)), int(round(v))), r, 0, -1)
    per_cell = max(1, int(np.ceil(n_wanted / (cfg.grid_rows * cfg.grid_cols))))
    # the corner quality is judged against the best corner of the whole image, not of each cell:
    # in a textureless cell (sky) the cell's best "corner" is pixel noise, which KLT cannot follow
    eig = cv2.cornerMinEigenVal(gray, 3)
    thr = cfg.quality_level * float(eig.max())
    out = []
    hs, ws = H / cfg.grid_rows, W / cfg.grid_cols
    for i in range(cfg.grid_rows):
        for j in range(cfg.grid_cols):
            y0, y1, x0, x1 = int(i * hs), int((i + 1) * hs), int(j * ws), int((j + 1) * ws)
            sub = gray[y0:y1, x0:x1]
            c = cv2.goodFeaturesToTrack(sub, per_cell, cfg.quality_level, px.min_distance_px, mask=mask[y0:y1, x0:x1])
            if c is not None:
                c = c.reshape(-1, 2)
                ok = eig[y0 + np.round(c[:, 1]).astype(int).clip(0, y1 - y0 - 1),
                         x0 + np.round(c[:, 0]).astype(int).clip(0, x1 - x0 - 1)] >= thr
                out.append(c[ok] + (x0, y0))
    if not out:
        return np.zeros((0, 2))
    pts = np.concatenate(out).astype(np.float64)
    return pts[:n_wanted]


class FeatureTracker:
    """Track corners frame to frame. ``track(gray, R_cur_prev)`` returns :class:`Tracks`.

    The pixel parameters are ``cfg``'s scaled to the camera's focal length (``self.px``, :func:`frontend_pixels`).
    """

    def __init__(self, intrinsics: CameraIntrinsics, cfg: FrontendConfig | None = None):
        self.cfg = cfg or FrontendConfig()
        self.K = intrinsics
        self.px = frontend_pixels(self.cfg, intrinsics)
        set_opencv_threads(self.cfg.opencv_threads)
        self._prev: NDArray | None = None
        self._uv = np.zeros((0, 2))
        self._ids = np.zeros(0, dtype=np.int64)
        self._age = np.zeros(0, dtype=np.int64)
        self._flow = np.zeros((0, 2))  # translational (rotation-compensated) flow of the last frame [px], NaN: new
        self._half_px = self.px.affine_window_px // 2
        P = 2 * self._half_px + 1
        self._tpl = np.zeros((0, P, P), dtype=np.float32)  # each track's template (affine refinement)
        self._A = np.zeros((0, 2, 2))  # each track's affine warp, template -> current image
        self._dA = np.zeros((0, 2, 2))  # each track's last frame-to-frame deformation (predicts the next warp)
        self._next_id = 0
        self._kf_uv: dict[int, NDArray] = {}
        self._R_cur_kf = np.eye(3)
        self.last_losses: dict[str, int] = {}  # tracks lost in the last frame, by the check that dropped them
        self._lk = dict(winSize=(self.px.klt_window_px, self.px.klt_window_px), maxLevel=self.px.klt_levels,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def _normalised(self, uv: NDArray) -> NDArray:
        return np.stack([(uv[:, 0] - self.K.cx) / self.K.fx, (uv[:, 1] - self.K.cy) / self.K.fy], axis=1)

    def track(self, image: NDArray, R_cur_prev: NDArray | None = None) -> Tracks:
        """Track into ``image`` (uint8 grey ``[H, W]`` or BGR ``[H, W, 3]``)."""
        if image.dtype != np.uint8 or image.shape[:2] != (self.K.height, self.K.width):
            raise ContractError(
                f"image must be uint8 {self.K.height}x{self.K.width}, got {image.dtype} {image.shape}"
            )
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        gray_f = gray.astype(np.float32)
        flat = flat_fraction(gray, self.cfg, self.px)
        n_tracked = 0
        if self._prev is not None and len(self._uv):
            p0 = self._uv.astype(np.float32).reshape(-1, 1, 2)
            # IMU-predicted positions (rotation only), plus each track's translational flow of the
            # previous frame (or its neighbours' for a new corner) as the initial guess of KLT: driving
            # over the ground, near features move tens of pixels a frame, beyond what KLT finds alone
            rot = self._rotate(self._uv, R_cur_prev)
            guesses = [rot + self._predicted_flow(rot), rot] if self.cfg.predict_flow else [rot]
            # a flow guess is near the answer: few pyramid levels, so coarse levels (whose window spans
            # ground, horizon and sky alike) cannot pull it away; the rotation-only retry uses all levels
            uv1, klt_ok, fb = self._klt(gray, p0, guesses[0], self.px.klt_levels_predicted if len(guesses) > 1 else None)
            for alt in guesses[1:]:  # tracks lost with the flow guess get a second try from the rotation alone
                retry = np.flatnonzero(~klt_ok | (fb >= self.px.fb_max_px))
                if retry.size:
                    u2, k2, f2 = self._klt(gray, p0[retry], alt[retry])
                    better = k2 & (~klt_ok[retry] | (f2 < fb[retry]))
                    sel = retry[better]
                    uv1[sel], klt_ok[sel], fb[sel] = u2[better], True, f2[better]
            good = klt_ok & (fb < self.px.fb_max_px)
            n_fb = int(good.sum())
            if self.cfg.affine_refine:
                good &= self._refine(gray_f, uv1, good)
            n_affine = int(good.sum())
            iu = np.round(uv1[:, 0]).astype(int).clip(0, self.K.width - 1)
            iv = np.round(uv1[:, 1]).astype(int).clip(0, self.K.height - 1)
            good &= flat[iv, iu] <= self.cfg.max_flat_fraction
            n_flat = int(good.sum())
            good &= self._geometric_inliers(self._uv, uv1, good, R_cur_prev)
            flow = uv1 - rot
            self._flow = np.where(good[:, None], flow, np.nan)[good]
            self.last_losses = {"klt": int(len(good) - klt_ok.sum()), "forward_backward": int(klt_ok.sum() - n_fb),
                                "affine": n_fb - n_affine, "silhouette": n_affine - n_flat,
                                "geometry": int(n_flat - good.sum())}
            self._uv, self._ids, self._age = uv1[good], self._ids[good], self._age[good] + 1
            self._tpl, self._A, self._dA = self._tpl[good], self._A[good], self._dA[good]
            n_tracked = int(good.sum())
            if R_cur_prev is not None:
                self._R_cur_kf = np.asarray(R_cur_prev) @ self._R_cur_kf
        # keyframe decision against the last keyframe's pixels
        parallax = self._parallax()
        keyframe = (
            self._prev is None or parallax >= self.px.keyframe_parallax_px or n_tracked < self.cfg.keyframe_min_tracks
        )
        n_new = 0
        want = self.cfg.max_features - len(self._uv)
        if want > 0 and (keyframe or len(self._uv) < 0.7 * self.cfg.max_features):
            new = grid_corners(gray, self._uv, want, self.cfg, self.px, flat)
            n_new = len(new)
            ids = np.arange(self._next_id, self._next_id + n_new, dtype=np.int64)
            self._next_id += n_new
            self._uv = np.concatenate([self._uv, new])
            self._ids = np.concatenate([self._ids, ids])
            self._age = np.concatenate([self._age, np.zeros(n_new, dtype=np.int64)])
            self._flow = np.concatenate([self._flow, np.full((n_new, 2), np.nan)])
            self._tpl = np.concatenate([self._tpl, sample_templates(gray_f, new, self._half_px)])
            self._A = np.concatenate([self._A, np.tile(np.eye(2), (n_new, 1, 1))])
            self._dA = np.concatenate([self._dA, np.tile(np.eye(2), (n_new, 1, 1))])
        if keyframe:
            self._kf_uv = {int(i): u.copy() for i, u in zip(self._ids, self._uv)}
            self._R_cur_kf = np.eye(3)
        self._prev = gray
        return Tracks(self._ids.copy(), self._uv.copy(), self._age.copy(), bool(keyframe), parallax, n_tracked, n_new)

    def _refine(self, gray_f: NDArray, uv1: NDArray, good: NDArray) -> NDArray:
        """Affine refinement of the ``good`` KLT positions ``uv1`` (updated in place) against each track's
        template; returns the tracks that pass it ``[N]``. Warps far from a unit-scale similarity are
        re-anchored: the template is taken anew from this frame at the refined position."""
        idx = np.flatnonzero(good)
        keep = np.zeros(len(uv1), dtype=bool)
        if idx.size == 0:
            return keep
        # the warp is predicted with the track's last frame-to-frame deformation (ground ahead keeps expanding)
        A0 = self._dA[idx] @ self._A[idx]
        A, uv, rms, last_step = refine_affine(gray_f, self._tpl[idx], A0, uv1[idx], self.cfg.affine_iterations,
                                              self.px.affine_eps_px)
        sv = np.linalg.svd(A, compute_uv=False)
        c = self.cfg
        ok = (last_step < self.px.affine_max_last_step_px) & (rms < c.affine_max_rms)
        ok &= np.linalg.norm(uv - uv1[idx], axis=1) < self.px.affine_max_shift_px
        ok &= (sv[:, 1] > 1.0 / c.affine_max_stretch) & (sv[:, 0] < c.affine_max_stretch)
        uv1[idx[ok]] = uv[ok]
        self._dA[idx[ok]] = A[ok] @ np.linalg.inv(self._A[idx[ok]])
        self._A[idx[ok]] = A[ok]
        keep[idx[ok]] = True
        # re-anchor warps that stretch or shrink the template beyond the re-anchor limit
        sel = idx[ok][(sv[ok, 0] > c.affine_reanchor_stretch) | (sv[ok, 1] < 1.0 / c.affine_reanchor_stretch)]
        if sel.size:
            self._tpl[sel] = sample_templates(gray_f, uv1[sel], self._half_px)
            self._A[sel] = np.eye(2)
        return keep

    def _rotate(self, uv: NDArray, R_cur_prev: NDArray | None) -> NDArray:
        """Pixels ``uv`` moved by the camera rotation ``R_cur_prev`` alone (unchanged without one)."""
        if R_cur_prev is None:
            return uv.copy()
        f = np.concatenate([self._normalised(uv), np.ones((len(uv), 1))], axis=1) @ np.asarray(R_cur_prev).T
        ok_z = f[:, 2] > 1e-3
        pred = f[:, :2] / np.where(ok_z, f[:, 2], 1.0)[:, None]
        out = np.stack([pred[:, 0] * self.K.fx + self.K.cx, pred[:, 1] * self.K.fy + self.K.cy], axis=1)
        return np.where(ok_z[:, None], out, uv)

    def _predicted_flow(self, at_uv: NDArray, k: int = 5) -> NDArray:
        """Translational flow expected this frame: each track's last one; a new corner takes the median of
        its ``k`` nearest tracked neighbours' (zero when no track has a flow yet)."""
        flow = self._flow.copy()
        known = np.isfinite(flow[:, 0])
        unknown = np.flatnonzero(~known)
        if unknown.size == 0:
            return flow
        if not known.any():
            flow[unknown] = 0.0
            return flow
        kn = np.flatnonzero(known)
        d2 = np.sum((at_uv[unknown, None, :] - at_uv[None, kn, :]) ** 2, axis=2)
        m = min(k, kn.size)
        nearest = np.argpartition(d2, m - 1, axis=1)[:, :m]
        flow[unknown] = np.median(flow[kn][nearest], axis=1)
        return flow

    def _klt(self, gray: NDArray, p0: NDArray, guess: NDArray, levels: int | None = None) -> tuple[NDArray, NDArray, NDArray]:
        """Pyramidal KLT from ``guess`` and back: positions ``[N, 2]``, found-both-ways-and-inside ``[N]``,
        forward-backward disagreement ``[N]`` [px]."""
        g = guess.astype(np.float32).reshape(-1, 1, 2)
        lk = dict(self._lk)
        if levels is not None:
            lk["maxLevel"] = int(levels)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(self._prev, gray, p0, g, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(gray, self._prev, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
        uv1 = p1.reshape(-1, 2).astype(np.float64)
        inside = (uv1[:, 0] >= 0) & (uv1[:, 0] <= self.K.width - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= self.K.height - 1)
        return uv1, (st.ravel() == 1) & (stb.ravel() == 1) & inside, fb

    def _parallax(self) -> float:
        common = [(self._kf_uv[int(i)], u) for i, u in zip(self._ids, self._uv) if int(i) in self._kf_uv]
        if not common:
            return 0.0
        a = np.array([c[0] for c in common])
        b = np.array([c[1] for c in common])
        f = np.concatenate([self._normalised(a), np.ones((len(a), 1))], axis=1) @ self._R_cur_kf.T
        pa = f[:, :2] / f[:, 2:3]
        pa = np.stack([pa[:, 0] * self.K.fx + self.K.cx, pa[:, 1] * self.K.fy + self.K.cy], axis=1)
        return float(np.median(np.linalg.norm(pa - b, axis=1)))

    def _geometric_inliers(self, uv0: NDArray, uv1: NDArray, good: NDArray, R_cur_prev: NDArray | None) -> NDArray:
        """Essential-matrix RANSAC on the good tracks; with an IMU rotation, tracks that disagree with
        it by more than ``rotation_check_px`` beyond the median translation flow are rejected too.
        """
        keep = good.copy()
        idx = np.flatnonzero(good)
        if idx.size < 8:
            return keep
        x0, x1 = self._normalised(uv0[idx]), self._normalised(uv1[idx])
        f_px = 0.5 * (self.K.fx + self.K.fy)
        if R_cur_prev is not None:
            f = np.concatenate([x0, np.ones((len(x0), 1))], axis=1) @ np.asarray(R_cur_prev).T
            pred = f[:, :2] / f[:, 2:3]
            resid = np.linalg.norm(pred - x1, axis=1) * f_px
            # the rotation-compensated flow is translation only: gross outliers stand far above its bulk
            thr = max(self.px.rotation_check_px, 4.0 * float(np.median(resid)))
            keep[idx[resid > thr]] = False
            if np.median(resid) < 0.5:
                return keep  # (almost) pure rotation: the essential matrix is degenerate, keep the rotation check only
        sel = np.flatnonzero(keep[idx])
        if sel.size < 8:
            return keep
        E, mask = cv2.findEssentialMat(x0[sel], x1[sel], np.eye(3), method=cv2.RANSAC, prob=0.999,
                                       threshold=self.px.ransac_px / f_px)
        if E is None or mask is None:
            return keep
        keep[idx[sel[mask.ravel() == 0]]] = False
        return keep
