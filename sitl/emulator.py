"""Depth-network *emulator*: what a monocular relative-depth network (Depth Anything V2) would output,
made from the simulator's ground-truth z-depth. Simulation only; named ``emulator`` everywhere.

The output is relative *inverse* depth ``r = a / z' + b`` (larger = nearer), where

- ``a > 0`` and ``b`` are an unknown affine transform that drifts slowly from frame to frame
  (a seeded random walk on ``log a`` and on ``b / a``, pulled gently back to the initial values so
  it stays bounded over long runs);
- ``z'`` is the true depth with multiplicative error whose 1-sigma grows with distance,
  ``sigma_rel(z) = noise_rel_near + noise_rel_per_m * z``, split into a spatially smooth part
  (an upsampled coarse random field, correlated over time like a network's view-dependent bias)
  and per-pixel white noise;
- the inverse depth is then blurred with a Gaussian of ``edge_blur_px`` (at 640 px width) so pixels near a depth
  discontinuity take intermediate values (the *phantom wall* between a trunk and the background
  that the daemon's edge mask must remove);
- sky (NaN truth) gets a fixed, arbitrary far inverse depth ``sky_inv_depth`` before the affine.

Failure modes, switchable at run time: textureless patches (rectangles where the output is a flat,
wrong value, as a network guesses on a blank wall or a blown-out sky) and a sudden affine jump at a
given frame (or on request).

Default parameters were chosen so that the error after a per-frame least-squares affine alignment
in inverse depth (:func:`abs_rel_after_alignment`) is inside the 0.05-0.1 AbsRel range published for
Depth Anything V2 on outdoor scenes: measured 0.064-0.072 on analytic ground-and-trunk scenes at
320x240 and 640x480, and 0.073-0.081 on a rendered medium forest; ``tests/sitl/test_emulator.py``
checks both. Cost: about 9 ms per 640x480 frame on one idle core (numpy + OpenCV).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError

log = logging.getLogger(__name__)


@dataclass
class EmulatorParams:
    """Parameters of :class:`DepthNetworkEmulator` (defaults: Depth-Anything-V2-like outdoors)."""

    scale_init: float = 10.0  # initial a [relative units * m]
    shift_init_rel: float = 0.02  # initial b / a [1/m]
    scale_log_drift_per_frame: float = 0.01  # 1-sigma per frame of the random walk of log(a)
    shift_rel_drift_per_frame: float = 0.001  # 1-sigma per frame of the random walk of b / a [1/m]
    drift_reversion_per_frame: float = 0.01  # fraction of the offset from the initial a, b removed each frame
    noise_rel_near: float = 0.04  # relative depth error 1-sigma close to the camera
    noise_rel_per_m: float = 0.003  # added relative depth error 1-sigma per metre of distance [1/m]
    smooth_noise_share: float = 0.7  # share of the error variance in the spatially smooth field (0..1)
    smooth_noise_cell_px: int = 48  # correlation length of the smooth error field [px]
    smooth_noise_time_corr: float = 0.9  # frame-to-frame correlation of the smooth error field (0..1)
    edge_blur_px: float = 3.0  # Gaussian sigma of the smear across depth discontinuities [px at 640 px width]
    sky_inv_depth: float = 0.002  # inverse depth assigned to sky before the affine [1/m]
    max_depth_m: float = 300.0  # truth beyond this is treated as sky [m]
    textureless_bias_rel: float = 0.4  # textureless patch: output = patch median inverse depth * (1 + this)

    def validate(self) -> None:
        if self.scale_init <= 0:
            raise ValueError(f"scale_init must be > 0, got {self.scale_init}")
        if not 0.0 <= self.smooth_noise_share <= 1.0:
            raise ValueError(f"smooth_noise_share must be in [0, 1], got {self.smooth_noise_share}")
        if not 0.0 <= self.smooth_noise_time_corr < 1.0:
            raise ValueError(f"smooth_noise_time_corr must be in [0, 1), got {self.smooth_noise_time_corr}")
        for name in ("noise_rel_near", "noise_rel_per_m", "edge_blur_px", "sky_inv_depth",
                     "scale_log_drift_per_frame", "shift_rel_drift_per_frame"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.smooth_noise_cell_px < 1:
            raise ValueError(f"smooth_noise_cell_px must be >= 1, got {self.smooth_noise_cell_px}")


@dataclass
class EmulatorFailures:
    """Failure modes of the emulator; change them at run time through the emulator's methods."""

    # textureless patches as (row0, col0, height, width) fractions of the image, each in [0, 1]
    textureless_patches: list[tuple[float, float, float, float]] = field(default_factory=list)
    jump_at_frame: int | None = None  # frame index (0-based count of processed frames) of an affine jump
    jump_scale_factor: float = 2.0  # a is multiplied by this at the jump
    jump_shift_rel: float = 0.05  # b / a is increased by this at the jump [1/m]
    nan_output: bool = False  # a broken network: every output pixel NaN (while set)
    raises: bool = False  # a network that raises on every frame (while set): no output at all


class EmulatedNetworkError(RuntimeError):
    """The emulated network failed on a frame (``EmulatorFailures.raises``), as an inference runtime
    raises on a broken model or a device error: the frame has no depth output."""


# ----------------------------------------------------------------------------------- pure functions


def _check_depth(depth_m: NDArray) -> NDArray[np.float32]:
    d = np.asarray(depth_m)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise ContractError(f"depth_m must be float [H, W] z-depth in metres (NaN = sky), got {d.dtype} {d.shape}")
    return d.astype(np.float32, copy=False)


def noise_sigma_rel(depth_m: NDArray, near: float, per_m: float) -> NDArray[np.float32]:
    """Relative depth error 1-sigma at each depth: ``near + per_m * z``."""
    out: NDArray[np.float32] = (near + per_m * np.asarray(depth_m, dtype=np.float32)).astype(np.float32)
    return out


def smear_inverse_depth(inv_depth: NDArray, sigma_px: float) -> NDArray[np.float32]:
    """Gaussian blur of inverse depth ``[H, W]``: pixels within ~2 sigma of a discontinuity get
    intermediate values (phantom walls). ``sigma_px = 0`` returns a copy."""
    inv = np.asarray(inv_depth, dtype=np.float32)
    if sigma_px <= 0:
        return inv.copy()
    return np.asarray(cv2.GaussianBlur(inv, (0, 0), sigmaX=float(sigma_px), borderType=cv2.BORDER_REFLECT),
                      dtype=np.float32)


def fit_affine_inverse(pred: NDArray, depth_m: NDArray, mask: NDArray | None = None) -> tuple[float, float]:
    """Least-squares (s, t) with ``s * pred + t ~= 1 / depth`` over finite, positive-depth pixels.

    Raises :class:`ContractError` when fewer than 2 usable pixels exist or ``pred`` is constant.
    """
    p = np.asarray(pred, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    if p.shape != d.shape:
        raise ContractError(f"pred and depth_m must have the same shape, got {p.shape} and {d.shape}")
    ok = np.isfinite(p) & np.isfinite(d) & (d > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    x, y = p[ok], 1.0 / d[ok]
    if x.size < 2 or np.ptp(x) == 0:
        raise ContractError(f"affine alignment needs >= 2 pixels with varying prediction, got {x.size}")
    A = np.stack([x, np.ones_like(x)], axis=1)
    (s, t), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(s), float(t)


def abs_rel_after_alignment(
    pred: NDArray, depth_m: NDArray, max_depth_m: float = 80.0, mask: NDArray | None = None
) -> float:
    """AbsRel = mean |z_hat - z| / z after a per-frame affine alignment of ``pred`` in inverse depth.

    Evaluated on pixels with finite truth in (0, ``max_depth_m``]; aligned inverse depth is clipped
    to ``>= 1 / max_depth_m`` as evaluation code for these networks does.
    """
    return aligned_errors(pred, depth_m, max_depth_m, mask)["abs_rel"]


def aligned_errors(pred: NDArray, depth_m: NDArray, max_depth_m: float = 80.0,
                   mask: NDArray | None = None) -> dict[str, float]:
    """``abs_rel`` and ``delta1`` (share with max(z_hat/z, z/z_hat) < 1.25) after the per-frame affine
    alignment of :func:`abs_rel_after_alignment`."""
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0) & (d <= max_depth_m)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    s, t = fit_affine_inverse(pred, d, ok)
    inv_hat = np.maximum(s * np.asarray(pred, dtype=np.float64)[ok] + t, 1.0 / max_depth_m)
    z = d[ok]
    z_hat = 1.0 / inv_hat
    ratio = z_hat / z
    return {"abs_rel": float(np.mean(np.abs(z_hat - z) / z)),
            "delta1": float(np.mean(np.maximum(ratio, 1.0 / ratio) < 1.25))}


# ----------------------------------------------------------------------------------- the emulator


class DepthNetworkEmulator:
    """Seeded depth-network emulator; one instance per camera stream (its drift is a state).

    ``process(depth_m)`` takes truth z-depth float ``[H, W]`` [m] (NaN or inf = sky) and returns the
    emulated network output, float32 ``[H, W]`` relative inverse depth. Each call is one frame: it
    advances the affine drift and the smooth error field. Not thread-safe.
    """

    def __init__(self, params: EmulatorParams | None = None, seed: int = 0,
                 failures: EmulatorFailures | None = None):
        self.params = params or EmulatorParams()
        self.params.validate()
        self.failures = failures or EmulatorFailures()
        self._rng = np.random.default_rng(seed)
        self._log_a0 = float(np.log(self.params.scale_init))
        self._log_a = self._log_a0
        self._b_rel = self.params.shift_init_rel
        self._smooth: NDArray[np.float32] | None = None
        self._pending_jump: tuple[float, float] | None = None
        self.frames_processed = 0

    # --- run-time controls
    @property
    def affine(self) -> tuple[float, float]:
        """The current (a, b) of ``r = a / z + b`` (truth, for benchmarks and tests)."""
        a = float(np.exp(self._log_a))
        return a, a * self._b_rel

    def set_textureless_patches(self, patches: list[tuple[float, float, float, float]]) -> None:
        """Replace the textureless patches: (row0, col0, height, width) fractions of the image."""
        for p in patches:
            if len(p) != 4 or not all(0.0 <= v <= 1.0 for v in p):
                raise ContractError(f"a textureless patch is (row0, col0, height, width) fractions in [0, 1], got {p}")
        self.failures.textureless_patches = [tuple(map(float, p)) for p in patches]  # type: ignore[misc]

    def trigger_affine_jump(self, scale_factor: float | None = None, shift_rel: float | None = None) -> None:
        """Apply a sudden affine jump at the next processed frame."""
        f = self.failures
        sf = f.jump_scale_factor if scale_factor is None else scale_factor
        if sf <= 0:
            raise ContractError(f"jump scale factor must be > 0, got {sf}")
        self._pending_jump = (sf, f.jump_shift_rel if shift_rel is None else shift_rel)

    # --- one frame
    def process(self, depth_m: NDArray) -> NDArray[np.float32]:
        p = self.params
        z = _check_depth(depth_m)
        if self.failures.raises:
            raise EmulatedNetworkError(f"depth network failed on frame {self.frames_processed}")
        h, w = z.shape
        self._advance_affine()
        sky = ~np.isfinite(z) | (z <= 0) | (z > p.max_depth_m)
        zc = np.where(sky, np.float32(1.0), z)

        # multiplicative depth error, 1-sigma growing with distance
        sig = noise_sigma_rel(zc, p.noise_rel_near, p.noise_rel_per_m)
        n_smooth = self._smooth_field(h, w)
        n_white = self._rng.standard_normal((h, w), dtype=np.float32)
        ks, kw = np.sqrt(p.smooth_noise_share), np.sqrt(1.0 - p.smooth_noise_share)
        err = np.clip(sig * (ks * n_smooth + kw * n_white), -0.5, 0.5)
        # z' = z (1 + err)  ->  1 / z'
        inv = 1.0 / (zc * (1.0 + err))
        inv[sky] = p.sky_inv_depth

        # a network runs at a fixed input size: the smear scales with the image width
        inv = smear_inverse_depth(inv, p.edge_blur_px * w / 640.0)
        self._apply_textureless(inv)
        a, b = self.affine
        out = (a * inv + b).astype(np.float32)
        if self.failures.nan_output:
            out[:] = np.nan
        self.frames_processed += 1
        return out

    def _advance_affine(self) -> None:
        p, f = self.params, self.failures
        if self.frames_processed > 0:
            r = p.drift_reversion_per_frame
            self._log_a += -r * (self._log_a - self._log_a0) + p.scale_log_drift_per_frame * self._rng.standard_normal()
            self._b_rel += -r * (self._b_rel - p.shift_init_rel) + p.shift_rel_drift_per_frame * self._rng.standard_normal()
        if f.jump_at_frame is not None and self.frames_processed == f.jump_at_frame:
            self._pending_jump = (f.jump_scale_factor, f.jump_shift_rel)
        if self._pending_jump is not None:
            sf, ds = self._pending_jump
            self._pending_jump = None
            # the jump moves the reference point too, so the drift does not pull it back
            self._log_a += float(np.log(sf))
            self._log_a0 += float(np.log(sf))
            self._b_rel += ds
            log.info("depth emulator: affine jump at frame %d (scale x%.3g, shift %+.3g 1/m)",
                     self.frames_processed, sf, ds)

    def _smooth_field(self, h: int, w: int) -> NDArray[np.float32]:
        """Unit-variance smooth random field ``[H, W]``, AR(1)-correlated over frames."""
        p = self.params
        gh, gw = max(2, int(np.ceil(h / p.smooth_noise_cell_px)) + 1), max(2, int(np.ceil(w / p.smooth_noise_cell_px)) + 1)
        fresh = self._rng.standard_normal((gh, gw), dtype=np.float32)
        if self._smooth is None or self._smooth.shape != (gh, gw):
            self._smooth = fresh
        else:
            rho = p.smooth_noise_time_corr
            self._smooth = (rho * self._smooth + np.sqrt(1.0 - rho * rho) * fresh).astype(np.float32)
        up = cv2.resize(self._smooth, (w, h), interpolation=cv2.INTER_CUBIC)
        # bicubic interpolation lowers the variance between grid nodes; renormalise to unit sigma
        std = float(up.std())
        out: NDArray[np.float32] = (up / std if std > 1e-6 else up).astype(np.float32, copy=False)
        return out

    def _apply_textureless(self, inv: NDArray[np.float32]) -> None:
        h, w = inv.shape
        for r0, c0, ph, pw in self.failures.textureless_patches:
            rs, cs = int(r0 * h), int(c0 * w)
            re, ce = min(h, rs + max(1, int(ph * h))), min(w, cs + max(1, int(pw * w)))
            if re <= rs or ce <= cs:
                continue
            patch = inv[rs:re, cs:ce]
            patch[...] = np.float32(np.median(patch) * (1.0 + self.params.textureless_bias_rel))
