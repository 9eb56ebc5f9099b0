"""Camera renderer: RGB, ground-truth z-depth and labels of a :class:`~sitl.world.World`.

Why a numba ray caster over analytic primitives (and not a GL rasteriser or Embree):

- Exact depth. Trunks are vertical cylinders, canopies and rocks spheroids, logs capsules, the ground
  the same bilinear heightfield the truth queries use; every pixel's depth is the analytic
  intersection with the very surfaces :meth:`World.clearance_m` and :meth:`World.distance_to_surface_m`
  measure. Tests compare against independent closed-form intersections, and the benchmark
  harness's phantom-point counts are not polluted by tessellation error.
- Nothing to install. numba is a Python wheel; a headless GL context needs Mesa's EGL libraries from
  the operating system, which a fresh machine or a CI box does not have.
- Fast enough, and it scales with what is in view, not with a triangle count. Measured with
  ``python -m sitl bench-render --json`` (2 numba threads, no GPU, a 2-core machine shared with other
  jobs, 1-minute load average about 4; medium forest, 608 primitives, rover camera, RGB + depth +
  labels + noise): 102 fps at 320x240 and 27 fps at 640x480 (median of 5 runs of 20 frames); the
  copter view at 3 m, with more canopy in sight, about 33 and 17 fps under the same load. The two
  threads were busy for 74 ms of CPU per 640x480 frame, so 640x480 falls a little short of the
  30 fps aim on this kind of machine; 320x240 clears the 60 fps aim. Rays above the horizon cost
  most: they pass many trunks and canopies before rising above the forest.

Conventions: world = local NED, camera = OpenCV optical, ``T_world_cam`` maps camera points into the
world; ``T_world_cam = T_world_body @ T_body_cam``. Pixel (row r, column c) is the ray through
u = c, v = r. Depth is z-depth along the optical axis [m], NaN where the ray sees sky.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError
from companion.geometry import R_body_cam_forward, make_T, so3_exp, so3_log
from companion.types import CameraIntrinsics
from sitl.camera import raycast as rc
from sitl.world.model import World

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraModel:
    """A simulated camera: resolution, field of view, rate and mounting on the vehicle body."""

    width: int = 640  # [px]
    height: int = 480  # [px]
    hfov_deg: float = 90.0  # horizontal field of view [deg]
    rate_hz: float = 15.0  # frame rate [Hz]
    position_body_m: tuple[float, float, float] = (0.2, 0.0, -0.5)  # optical centre in body FRD [m]
    pitch_down_deg: float = 10.0  # optical axis below the body x axis [deg]
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # OpenCV k1 k2 p1 p2 k3

    def intrinsics(self) -> CameraIntrinsics:
        K = CameraIntrinsics.from_fov(self.width, self.height, self.hfov_deg)
        return CameraIntrinsics(K.fx, K.fy, K.cx, K.cy, K.width, K.height, tuple(self.distortion))

    def T_body_cam(self) -> NDArray[np.float64]:
        return make_T(R_body_cam_forward(math.radians(self.pitch_down_deg)), np.array(self.position_body_m))


@dataclass(frozen=True, eq=False)
class RenderOutput:
    """One rendered frame: ``bgr`` uint8 ``[H, W, 3]``, ``depth_m`` float32 ``[H, W]`` (z-depth, NaN = sky),
    ``labels`` uint8 ``[H, W]`` (values in :data:`sitl.world.LABEL_NAMES`)."""

    bgr: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    labels: NDArray[np.uint8]


def interpolate_pose(T_a: NDArray, T_b: NDArray, s: float) -> NDArray[np.float64]:
    """Pose a fraction ``s`` in [0, 1] of the way from ``T_a`` to ``T_b`` (geodesic rotation, linear position)."""
    R = T_a[:3, :3] @ so3_exp(s * so3_log(T_a[:3, :3].T @ T_b[:3, :3]))
    return make_T(R, (1 - s) * T_a[:3, 3] + s * T_b[:3, 3])


def pixel_rays_distorted(K: CameraIntrinsics) -> NDArray[np.float64]:
    """Normalised undistorted coordinates ``[H, W, 2]`` (x/z, y/z) of every pixel centre."""
    u = np.arange(K.width, dtype=np.float64)
    v = np.arange(K.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    if not any(K.distortion):
        return np.ascontiguousarray(np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy], axis=-1))
    k1, k2, p1, p2, k3 = (list(K.distortion) + [0.0] * 5)[:5]
    xd = (uu - K.cx) / K.fx
    yd = (vv - K.cy) / K.fy

    def distort(x: NDArray, y: NDArray) -> tuple[NDArray, NDArray]:
        # OpenCV's model: radial (k1, k2, k3) and tangential (p1, p2)
        r2 = x * x + y * y
        rad = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        return (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)

    # fixed-point inversion, then check the residual in pixels
    x, y = xd.copy(), yd.copy()
    for _ in range(100):
        fx, fy = distort(x, y)
        x, y = x - (fx - xd), y - (fy - yd)
    fx, fy = distort(x, y)
    resid_px = float(np.max(np.hypot((fx - xd) * K.fx, (fy - yd) * K.fy)))
    if not np.isfinite(resid_px) or resid_px > 1e-6:
        raise ContractError(
            f"distortion {K.distortion} cannot be inverted over the image (residual {resid_px:.3g} px); "
            "is it too strong for this field of view?"
        )
    return np.ascontiguousarray(np.stack([x, y], axis=-1))


class Renderer:
    """Renders a world through a pinhole camera (optionally with radial distortion).

    Args:
        world: the scene.
        intrinsics: camera intrinsics; distortion (k1, k2, p1, p2, k3) is applied exactly per pixel.
        max_range_m: rays end here [m] (sky beyond).
        sun_azimuth_deg, sun_elevation_deg: direction towards the sun (azimuth from north to east).
        fog_m: e-folding distance of the aerial-perspective haze [m].
        blur_samples: sub-frames averaged when motion blur is requested.
        texture_seed: seed of the world-fixed textures (default: the world's seed).
        block_cells: terrain cells per side of an acceleration block (speed only, not the image).
    """

    def __init__(self, world: World, intrinsics: CameraIntrinsics, *, max_range_m: float = 200.0,
                 sun_azimuth_deg: float = 135.0, sun_elevation_deg: float = 50.0, fog_m: float = 150.0,
                 blur_samples: int = 4, texture_seed: int | None = None, block_cells: int = 8) -> None:
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ContractError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
        if not (max_range_m > 0 and fog_m > 0 and blur_samples >= 1):
            raise ContractError(f"max_range_m, fog_m must be > 0 and blur_samples >= 1, got "
                                f"{max_range_m}, {fog_m}, {blur_samples}")
        self.world = world
        self.intrinsics = intrinsics
        self.max_range_m = float(max_range_m)
        self.fog_m = float(fog_m)
        self.blur_samples = int(blur_samples)
        self.texture_seed = int(world.seed if texture_seed is None else texture_seed) & 0x7FFFFFFF
        az, el = math.radians(sun_azimuth_deg), math.radians(sun_elevation_deg)
        self.sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
        self.horizon = np.array([0.80, 0.85, 0.90])
        self.zenith = np.array([0.35, 0.55, 0.88])
        self.textures = rc.make_texture_stack(self.texture_seed)
        self.rays = pixel_rays_distorted(intrinsics)
        self.accel = rc.Accel(world.cyl, world.sph, world.cap, world.grid_down_m, world.grid_n0_m,
                              world.grid_e0_m, world.grid_res_m, block_cells=block_cells)
        H, W = intrinsics.height, intrinsics.width
        self._rgb = np.zeros((H, W, 3), dtype=np.float32)
        self._rows_for = 0
        self._rows = np.arange(H, dtype=np.int64)

    def _trace(self, T_world_cam: NDArray, weight: float, accumulate: bool, write_geometry: bool,
               depth: NDArray[np.float32], labels: NDArray[np.uint8], final: tuple[float, float, int] | None,
               bgr: NDArray[np.uint8]) -> None:
        gain, sigma, seed = final if final is not None else (1.0, 0.0, 0)
        w, a = self.world, self.accel
        R = np.ascontiguousarray(T_world_cam[:3, :3], dtype=np.float64)
        o = np.ascontiguousarray(T_world_cam[:3, 3], dtype=np.float64)
        rc.render_kernel(
            self.rays, R, o, self.max_range_m, 1.0 / self.intrinsics.fx,
            w.cyl, w.sph, w.cap, w.grid_down_m, w.grid_normals, w.grid_n0_m, w.grid_e0_m, w.grid_res_m,
            w.grass_arr, w.hole_arr, w.ditch_arr,
            a.bc, a.bs, a.nbi, a.nbj, a.ter_top, a.obj_top, a.obj_bot, a.cell_start, a.items, a.global_top,
            self.sun, self.horizon, self.zenith, self.fog_m, self.textures,
            weight, accumulate, write_geometry, self._row_order(), self._rgb, depth, labels,
            final is not None, gain, sigma, seed, bgr,
        )

    def _row_order(self) -> NDArray[np.int64]:
        # rows dealt round-robin to the threads, so each gets sky, horizon and ground alike
        n = max(1, numba.get_num_threads())
        if self._rows_for != n:
            H = self.intrinsics.height
            self._rows = np.concatenate([np.arange(k, H, n) for k in range(n)]).astype(np.int64)
            self._rows_for = n
        return self._rows

    def render(self, T_world_cam: NDArray, *, exposure: float = 1.0, noise_sigma: float = 2.0,
               motion_blur_T_prev: NDArray | None = None, rng: np.random.Generator | None = None) -> RenderOutput:
        """Render one frame seen from ``T_world_cam`` (4x4, camera optical -> world NED).

        ``exposure`` multiplies the radiance (> 1 brightens and may blow out); ``noise_sigma`` is the
        per-channel sensor noise [DN]; with ``motion_blur_T_prev`` (the pose at the start of the
        exposure) the colour is the mean of ``blur_samples`` sub-frames from there to ``T_world_cam``,
        while depth and labels are those of ``T_world_cam``. ``rng`` draws the noise seed (default:
        a fixed seed, so identical calls give identical images).
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ContractError(f"T_world_cam must be a finite 4x4 transform, got shape {T.shape}")
        if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            raise ContractError("T_world_cam rotation is not orthonormal")
        if not (exposure >= 0 and noise_sigma >= 0):
            raise ContractError(f"exposure and noise_sigma must be >= 0, got {exposure}, {noise_sigma}")
        H, W = self.intrinsics.height, self.intrinsics.width
        depth = np.empty((H, W), dtype=np.float32)
        labels = np.empty((H, W), dtype=np.uint8)
        bgr = np.empty((H, W, 3), dtype=np.uint8)
        seed = int(rng.integers(0, 2**31 - 1)) if rng is not None else 1
        final = (float(exposure), float(noise_sigma), seed)
        if motion_blur_T_prev is None or self.blur_samples == 1:
            self._trace(T, 1.0, False, True, depth, labels, final, bgr)
        else:
            Tp = np.asarray(motion_blur_T_prev, dtype=np.float64)
            if Tp.shape != (4, 4):
                raise ContractError(f"motion_blur_T_prev must be 4x4, got shape {Tp.shape}")
            n = self.blur_samples
            self._rgb[:] = 0.0
            for i in range(n):
                s = (i + 1) / n
                last = i == n - 1
                self._trace(interpolate_pose(Tp, T, s), 1.0 / n, True, last, depth, labels,
                            final if last else None, bgr)
        return RenderOutput(bgr=bgr, depth_m=depth, labels=labels)

    def render_body(self, T_world_body: NDArray, T_body_cam: NDArray, **kw: object) -> RenderOutput:
        """Render from a body pose and the camera mounting: ``T_world_cam = T_world_body @ T_body_cam``."""
        return self.render(np.asarray(T_world_body) @ np.asarray(T_body_cam), **kw)  # type: ignore[arg-type]


def look_at(eye_ned: NDArray, target_ned: NDArray) -> NDArray[np.float64]:
    """``T_world_cam`` of a camera at ``eye_ned`` looking at ``target_ned`` with image rows pointing down-ish."""
    eye = np.asarray(eye_ned, dtype=np.float64)
    z = np.asarray(target_ned, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    down = np.array([0.0, 0.0, 1.0])
    x = np.cross(down, z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


__all__ = ["CameraModel", "RenderOutput", "Renderer", "interpolate_pose", "look_at"]
