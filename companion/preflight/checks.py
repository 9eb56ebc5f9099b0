"""The preflight checks as pure functions: measurements in, a :class:`Check` (pass / fail / skip, with
the reason and the numbers behind it) out. The runner (:mod:`companion.preflight.cli`) gathers the
measurements from the daemon's own link, camera and model code; what each check measures, its
threshold and why: docs/preflight.md.

A ``skip`` is a check that does not apply (a copter in the air has no ground under its camera; the
simulator's depth emulator has no network to load) and says so; it does not fail the preflight.
A check that applies but could not be measured fails: preflight never vouches for what it did not see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from companion.types import CameraIntrinsics, CheckResult, ScaleCheck

PASS, FAIL, SKIP = "pass", "fail", "skip"
# a system clock before this (2025-01-01 UTC) has never been set: a board without a real-time clock
# boots at its image's date or at 1970 until NTP or GPS sets it
CLOCK_FLOOR_UNIX_S = 1735689600.0


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # PASS, FAIL or SKIP
    reason: str
    values: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status != FAIL


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


def check_link(error: str | None, system_id: int | None, vehicle_type: str, autopilot: str,
               configured_kind: str) -> Check:
    """The autopilot answered (a HEARTBEAT) and is the kind of vehicle the configuration is for."""
    vals = {"system_id": system_id, "vehicle_type": vehicle_type, "autopilot": autopilot}
    if error is not None or system_id is None:
        return Check("link", FAIL, error or "no autopilot HEARTBEAT", vals)
    if vehicle_type not in (configured_kind, "boat" if configured_kind == "rover" else "-"):
        return Check("link", FAIL, f"the autopilot is a {vehicle_type}, the configuration (vehicle.kind) a "
                     f"{configured_kind}", vals)
    return Check("link", PASS, f"{autopilot} {vehicle_type}, system id {system_id}", vals)


def check_imu(imu_message: str | None, rate_hz: float, vio_min_hz: float, gate_min_hz: float,
              max_gap_s: float, vio_max_gap_s: float) -> Check:
    """The IMU stream the daemon turns into samples reaches the rate the VIO needs (``vio.imu.min_rate_hz``)
    and the safety gate holds below (``safety.imu_min_rate_hz``), without gaps longer than ``vio.imu.max_gap_s``."""
    need = max(vio_min_hz, gate_min_hz)
    which = "vio.imu.min_rate_hz" if vio_min_hz >= gate_min_hz else "safety.imu_min_rate_hz"
    vals = {"imu_message": imu_message, "rate_hz": _r(rate_hz, 1), "needed_hz": need, "max_gap_s": _r(max_gap_s)}
    if imu_message is None or rate_hz <= 0:
        return Check("imu", FAIL, "no IMU messages (HIGHRES_IMU / SCALED_IMU / RAW_IMU)", vals)
    if rate_hz < need:
        return Check("imu", FAIL, f"{imu_message} at {rate_hz:.1f} Hz < {need:g} Hz ({which})", vals)
    if max_gap_s > vio_max_gap_s:
        return Check("imu", FAIL, f"{imu_message} at {rate_hz:.1f} Hz but with a {max_gap_s:.3f} s gap "
                     f"> {vio_max_gap_s:g} s (vio.imu.max_gap_s)", vals)
    return Check("imu", PASS, f"{imu_message} at {rate_hz:.1f} Hz >= {need:g} Hz ({which})", vals)


def check_ekf(flags: int | None, required_flags: int, bad_flags: int, flag_names: Sequence[str] = ()) -> Check:
    """EKF_STATUS_REPORT flags as the safety gate judges them: every ``required_flags`` bit set, no ``bad_flags`` bit."""
    vals = {"flags": flags, "flag_names": list(flag_names), "required": required_flags, "bad": bad_flags}
    if flags is None:
        return Check("ekf", FAIL, "no EKF_STATUS_REPORT", vals)
    missing, bad = required_flags & ~flags, bad_flags & flags
    if missing or bad:
        parts = ([f"lacks 0x{missing:X} (safety.ekf_required_flags)"] if missing else []) + (
            [f"reports 0x{bad:X} (safety.ekf_bad_flags)"] if bad else [])
        return Check("ekf", FAIL, f"EKF flags 0x{flags:X} " + " and ".join(parts), vals)
    return Check("ekf", PASS, f"EKF flags 0x{flags:X}: healthy", vals)


def check_timesync(rtt_s: float, rounds: int, max_rtt_s: float) -> Check:
    """The best TIMESYNC round trip (the one the clock offset comes from) is within ``max_rtt_s``:
    the offset, and so every IMU and pose stamp, is then good to half of it."""
    vals = {"rtt_ms": _r(rtt_s * 1e3 if rounds else math.nan), "rounds": rounds, "max_rtt_ms": max_rtt_s * 1e3}
    if rounds == 0 or not math.isfinite(rtt_s):
        return Check("timesync", FAIL, "no TIMESYNC answer: IMU stamps fall back to arrival times", vals)
    if rtt_s > max_rtt_s:
        return Check("timesync", FAIL, f"round trip {rtt_s * 1e3:.1f} ms > {max_rtt_s * 1e3:g} ms "
                     "(preflight.timesync_max_rtt_ms)", vals)
    return Check("timesync", PASS, f"round trip {rtt_s * 1e3:.1f} ms <= {max_rtt_s * 1e3:g} ms ({rounds} rounds)", vals)


def check_camera(error: str | None, frames: int, fps: float, needed_fps: float, size_wh: tuple[int, int] | None,
                 expected_wh: tuple[int, int] | None, expected_from: str) -> Check:
    """The camera delivers frames at ``needed_fps`` or faster, of the size its calibration (or the
    configured ``camera.width`` x ``camera.height``) is for."""
    vals = {"frames": frames, "fps": _r(fps, 1), "needed_fps": _r(needed_fps, 1),
            "size": None if size_wh is None else list(size_wh), "expected_size": None if expected_wh is None else list(expected_wh)}
    if error is not None:
        return Check("camera", FAIL, error, vals)
    if frames == 0 or size_wh is None:
        return Check("camera", FAIL, "no frame", vals)
    if expected_wh is not None and tuple(size_wh) != tuple(expected_wh):
        return Check("camera", FAIL, f"{size_wh[0]}x{size_wh[1]} images, {expected_from} is for "
                     f"{expected_wh[0]}x{expected_wh[1]}", vals)
    if fps < needed_fps:
        return Check("camera", FAIL, f"{fps:.1f} Hz < {needed_fps:g} Hz ({frames} frames)", vals)
    size = f"{size_wh[0]}x{size_wh[1]}" + (f" as {expected_from}" if expected_wh is not None else f" ({expected_from})")
    return Check("camera", PASS, f"{fps:.1f} Hz >= {needed_fps:g} Hz, {size}", vals)


def check_model(backend: str, error: str | None, latencies_ms: Sequence[float], budget_ms: float,
                provider: str | None = None, emulator_output: bool | None = None) -> Check:
    """The ONNX network loads and its median latency over the timed runs is within ``budget_ms``.

    ``backend`` "emulator" / "oracle" exist in simulation only: there is no network to load, so the
    check is skipped, saying so (with the emulator, ``emulator_output`` says whether the frames carry
    the simulator's emulator output the daemon would use; False fails)."""
    vals: dict[str, Any] = {"backend": backend, "budget_ms": budget_ms, "provider": provider,
                            "latency_ms": [round(x, 2) for x in latencies_ms]}
    if backend != "onnx":
        if backend == "emulator" and emulator_output is False:
            return Check("depth_model", FAIL, "depth.backend emulator but the camera's frames carry no emulator "
                         "output (the simulator's camera serves it)", vals)
        return Check("depth_model", SKIP, f"depth.backend {backend}: the simulator's depth {backend}, no network "
                     "to load (simulation only)", vals)
    if error is not None:
        return Check("depth_model", FAIL, error, vals)
    if not latencies_ms:
        return Check("depth_model", FAIL, "no timed inference", vals)
    med = float(np.median(latencies_ms))
    vals["median_ms"] = round(med, 2)
    on = f" on {provider}" if provider else ""
    if med > budget_ms:
        return Check("depth_model", FAIL, f"median {med:.1f} ms{on} > {budget_ms:g} ms (preflight.depth_budget_ms)", vals)
    return Check("depth_model", PASS, f"median {med:.1f} ms{on} <= {budget_ms:g} ms ({len(latencies_ms)} runs)", vals)


def check_disk(path: str, free_bytes: int | None, floor_mb: float, error: str | None = None) -> Check:
    """At least ``floor_mb`` free where recordings are written."""
    vals = {"path": path, "free_mb": None if free_bytes is None else round(free_bytes / 1e6, 1), "floor_mb": floor_mb}
    if error is not None or free_bytes is None:
        return Check("disk", FAIL, error or f"cannot read the free space of {path}", vals)
    free_mb = free_bytes / 1e6
    if free_mb < floor_mb:
        return Check("disk", FAIL, f"{free_mb:.0f} MB free in {path} < {floor_mb:g} MB (preflight.min_free_disk_mb)", vals)
    return Check("disk", PASS, f"{free_mb:.0f} MB free in {path} >= {floor_mb:g} MB", vals)


def check_clock(system_unix_s: float, autopilot_unix_s: float | None, max_offset_s: float, wall_step_s: float,
                max_step_s: float, rate_faults: Sequence[str] = (), rate_ratio: float | None = None) -> Check:
    """The system clock (which stamps recordings) is set, agrees with the autopilot's UTC
    (SYSTEM_TIME.time_unix_usec, from GPS) within ``max_offset_s`` and did not step against the
    monotonic clock during the check; the autopilot's clock runs at the daemon's rate
    (``rate_faults``, from :func:`companion.app.clock_rate_faults`)."""
    vals = {"system_unix_s": round(system_unix_s, 3), "autopilot_unix_s": _r(autopilot_unix_s),
            "wall_step_s": _r(wall_step_s), "rate_ratio": _r(rate_ratio, 5)}
    if system_unix_s < CLOCK_FLOOR_UNIX_S:
        return Check("clock", FAIL, f"the system clock reads {system_unix_s:.0f} s since 1970, before 2025: never set "
                     "(no NTP, no real-time clock)", vals)
    if abs(wall_step_s) > max_step_s:
        return Check("clock", FAIL, f"the system clock stepped {wall_step_s:+.2f} s against the monotonic clock "
                     f"during the check (> {max_step_s:g} s)", vals)
    if rate_faults:
        return Check("clock", FAIL, "; ".join(rate_faults), vals)
    rate = "" if rate_ratio is None else f", autopilot clock rate {rate_ratio:.4f}"
    if autopilot_unix_s is None:
        return Check("clock", PASS, "system clock set; the autopilot has no UTC yet (SYSTEM_TIME without GPS time), "
                     "not compared" + rate, vals)
    off = system_unix_s - autopilot_unix_s
    vals["offset_s"] = round(off, 3)
    if abs(off) > max_offset_s:
        return Check("clock", FAIL, f"system clock {off:+.1f} s from the autopilot's UTC (> {max_offset_s:g} s, "
                     "preflight.clock_max_offset_s)", vals)
    return Check("clock", PASS, f"system clock {off:+.2f} s from the autopilot's UTC{rate}", vals)


# ------------------------------------------------------------------------------------------ extrinsics
@dataclass(frozen=True)
class GroundDirection:
    """The ground plane seen in relative inverse depth: ``r(x, y) = a + b x + c y`` over normalised image
    coordinates ``x = (u - cx) / fx``, ``y = (v - cy) / fy`` of the lower image (a plane ``n . p = d``
    has inverse depth ``(n_x x + n_y y + n_z) / d``: linear in (x, y) whatever the network's unknown
    scale and shift, so its direction ``(b, c) ~ (n_x, n_y)`` is observable, its height and pitch not)."""

    direction_xy: NDArray[np.float64]  # unit (b, c)
    inlier_fraction: float
    n_points: int


def fit_ground_direction(inv_depth: NDArray, K: CameraIntrinsics, lower_fraction: float, stride_px: int,
                         valid: NDArray | None = None, inlier_rel: float = 0.1, seed: int = 0) -> GroundDirection | None:
    """The dominant plane of the relative inverse depth over the lower ``lower_fraction`` of the image
    (every ``stride_px`` pixels): 3-point RANSAC (256 draws), inliers within ``inlier_rel`` of the median
    |r|, refined by least squares on its inliers. None with fewer than 10 finite samples, or when the
    dominant plane does not change across the region by more than the inlier band (constant inverse
    depth: a wall facing the camera, not the ground)."""
    inv = np.asarray(inv_depth, dtype=np.float64)
    H, W = inv.shape
    v0 = int(H * (1.0 - lower_fraction))
    vv, uu = np.mgrid[v0:H:stride_px, 0:W:stride_px]
    r = inv[vv, uu].ravel()
    ok = np.isfinite(r)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)[vv, uu].ravel()
    n = int(ok.sum())
    if n < 10:
        return None
    r = r[ok]
    A = np.column_stack([np.ones(n), ((uu - K.cx) / K.fx).ravel()[ok], ((vv - K.cy) / K.fy).ravel()[ok]])
    tol = inlier_rel * float(np.median(np.abs(r)))
    tri = np.random.default_rng(seed).integers(0, n, size=(256, 3))
    M = A[tri]
    keep = np.abs(np.linalg.det(M)) > 1e-12
    if not keep.any():
        return None
    coef = np.linalg.solve(M[keep], r[tri[keep]][..., None])[..., 0]  # [m, 3]
    inl = np.abs(A @ coef.T - r[:, None]) <= tol  # [n, m]
    best = inl[:, int(np.argmax(inl.sum(axis=0)))]
    for _ in range(2):  # refine on the inliers, re-select
        c, *_ = np.linalg.lstsq(A[best], r[best], rcond=None)
        best = np.abs(A @ c - r) <= tol
        if best.sum() < 3:
            return None
    g = np.array([c[1], c[2]])
    span = A[:, 1:] @ g
    if not float(span.max() - span.min()) > 2.0 * tol:
        return None
    return GroundDirection(g / float(np.linalg.norm(g)), float(best.sum()) / n, n)


def predicted_ground_direction(R_body_cam: NDArray) -> NDArray[np.float64]:
    """Unit ``(n_x, n_y)`` of the ground's downward normal in the camera frame for a vehicle standing on
    it (the body's down axis, as the flat-ground prior takes it): the direction in which the inverse
    depth of the ground grows across the image."""
    n = np.asarray(R_body_cam, dtype=np.float64).T @ np.array([0.0, 0.0, 1.0])
    xy = n[:2]
    return xy / max(float(np.linalg.norm(xy)), 1e-12)


def check_extrinsics(on_ground: bool | None, error: str | None, measured: GroundDirection | None,
                     predicted_xy: NDArray | None, max_roll_deg: float, min_ground_fraction: float,
                     metric: ScaleCheck | None = None) -> Check:
    """The camera's mounting against the ground it sees (vehicle on the ground only).

    Always: the ground's direction in the relative inverse depth (:func:`fit_ground_direction`) within
    ``max_roll_deg`` of what the configured mounting predicts (a rolled, sideways or upside-down camera
    fails), with at least ``min_ground_fraction`` of the lower image on that plane. With metric depth
    (``metric``: a :class:`companion.types.ScaleCheck` of the daemon's ground-plane check, from stereo
    depth or the simulator's oracle) also the plane's distance against the mounting height.
    Relative depth alone cannot tell the height or the pitch (the unknown scale and shift absorb them)."""
    name = "extrinsics"
    if on_ground is False:
        return Check(name, SKIP, "vehicle in the air: no ground at the mounting height to compare with")
    if on_ground is None:
        return Check(name, FAIL, "landed state unknown (no EXTENDED_SYS_STATE): cannot tell the ground is under the camera")
    if error is not None:
        return Check(name, FAIL, error)
    if measured is None or predicted_xy is None:
        return Check(name, FAIL, "no ground plane in the lower image (too few valid depth pixels, or one surface "
                     "facing the camera): clear the camera's view of the ground ahead")
    cosang = float(np.clip(np.dot(measured.direction_xy, predicted_xy), -1.0, 1.0))
    ang = math.degrees(math.acos(cosang))
    vals: dict[str, Any] = {"angle_deg": round(ang, 2), "ground_fraction": round(measured.inlier_fraction, 3),
                            "max_roll_deg": max_roll_deg}
    if measured.inlier_fraction < min_ground_fraction:
        return Check(name, FAIL, f"only {measured.inlier_fraction:.0%} of the lower image is one ground plane "
                     f"(< {min_ground_fraction:.0%}): clear the camera's view of the ground ahead", vals)
    if ang > max_roll_deg:
        return Check(name, FAIL, f"the ground in the image is {ang:.1f} deg from where the mounting puts it "
                     f"(> {max_roll_deg:g} deg): camera rolled or mounted otherwise than camera.pitch_down_deg says", vals)
    text = f"ground direction {ang:.1f} deg from the mounting's, {measured.inlier_fraction:.0%} of the lower image on it"
    if metric is None:
        return Check(name, PASS, text + "; height and pitch not observable from relative depth", vals)
    vals.update({k: _r(v) for k, v in metric.values.items()})
    if metric.result is not CheckResult.AGREE:
        return Check(name, FAIL, f"{text}; but {metric.detail}", vals)
    return Check(name, PASS, f"{text}; {metric.detail}", vals)


# ------------------------------------------------------------------------------------------ output
def all_ok(checks: Sequence[Check]) -> bool:
    return all(c.ok for c in checks)


def format_table(checks: Sequence[Check]) -> str:
    """The operator's table: one row per check, its status and its reason."""
    w = max(len(c.name) for c in checks) if checks else 4
    lines = [f"{'check':<{w}}  result  reason", f"{'-' * w}  ------  ------"]
    lines += [f"{c.name:<{w}}  {c.status.upper():<6}  {c.reason}" for c in checks]
    n_fail = sum(not c.ok for c in checks)
    lines.append("PREFLIGHT " + ("PASSED" if n_fail == 0 else f"FAILED ({n_fail} of {len(checks)} checks)"))
    return "\n".join(lines)
