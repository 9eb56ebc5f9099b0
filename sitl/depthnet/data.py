"""Training and evaluation frames for the depth network, rendered from the procedural worlds.

Each frame is a random view of a world: a rover camera (the daemon's default mounting, body levelled
on the terrain) or a copter camera (the missions' copter mounting, 25 deg down, body 0.8-8 m above the
terrain, tilted as in forward flight), looking any way. The look of each world varies: sun azimuth and
elevation, haze distance and the world-fixed texture seed; per frame the exposure (mostly 0.6-1.6,
one frame in ten over-exposed x2.5-8 as the camera's exposure fault), the sensor noise and, for one
frame in five, motion blur.

Frames are rendered at the missions' camera (320x240, 90 deg) and resized to the network input
exactly as the daemon resizes a camera frame (:func:`companion.perception.model.preprocess`'s
interpolation); the target is the true z-depth resized by nearest neighbour (no mixed depths),
NaN = sky.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.geometry import R_from_euler, make_T
from sitl.camera.render import CameraModel, Renderer
from sitl.harness.bench_depth import levelled_body_pose
from sitl.world import generate_world
from sitl.world.generate import DIFFICULTIES, SCENARIOS

log = logging.getLogger(__name__)

ROVER_CAMERA = CameraModel(width=320, height=240)  # the daemon's default mounting: 0.5 m up, 10 deg down
COPTER_CAMERA = CameraModel(width=320, height=240, pitch_down_deg=25.0, position_body_m=(0.1, 0.0, 0.05))
MIN_CLEARANCE_M = 0.4  # no camera nearer than this to any surface [m]


@dataclass(frozen=True)
class FrameSet:
    """Rendered frames: ``bgr`` uint8 ``[N, h, w, 3]`` at the network input, ``depth_m`` float16
    ``[N, h, w]`` (NaN = sky), ``vehicle`` uint8 ``[N]`` (0 rover, 1 copter), ``world`` the world name
    of each frame."""

    bgr: NDArray[np.uint8]
    depth_m: NDArray[np.float16]
    vehicle: NDArray[np.uint8]
    world: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.bgr)


def resize_frame(bgr: NDArray[np.uint8], depth_m: NDArray[np.float32],
                 input_hw: tuple[int, int]) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """A camera frame and its truth depth at the network input: the image as the daemon resizes it
    (area when shrinking, cubic when enlarging), the depth by nearest neighbour."""
    h, w = input_hw
    shrink = h * w < bgr.shape[0] * bgr.shape[1]
    img = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    dep = cv2.resize(depth_m, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, dep


def _random_view(world, rng: np.random.Generator, copter: bool) -> NDArray[np.float64] | None:  # type: ignore[no-untyped-def]
    """``T_world_cam`` of a random rover or copter view in the world's drivable area, or None when the
    drawn place is inside or too close to a solid."""
    (nmin, emin), (nmax, emax) = world.bounds_ne_m
    n, e = float(rng.uniform(nmin, nmax)), float(rng.uniform(emin, emax))
    # mostly towards the goal (as a mission drives), sometimes any way
    to_goal = math.atan2(world.goal_ne_m[1] - e, world.goal_ne_m[0] - n)
    yaw = to_goal + float(rng.normal(0.0, 0.6)) if rng.random() < 0.6 else float(rng.uniform(-math.pi, math.pi))
    if copter:
        cam = COPTER_CAMERA
        h = float(rng.choice([rng.uniform(0.8, 8.0), rng.uniform(2.5, 3.5)]))  # cruise height 3 m, or any
        pitch = math.radians(float(rng.uniform(-12.0, 4.0)))  # nose down in forward flight
        roll = math.radians(float(rng.normal(0.0, 3.0)))
        T_wb = make_T(R_from_euler(roll, pitch, yaw), np.array([n, e, float(world.terrain_down_m(n, e)) - h]))
    else:
        cam = ROVER_CAMERA
        T_wb = levelled_body_pose(world, n, e, yaw)
    T_wc = T_wb @ cam.T_body_cam()
    p = T_wc[:3, 3][None]
    body = T_wb[:3, 3][None]
    if not (world.is_free(p)[0] and world.is_free(body)[0]):
        return None
    if world.distance_to_surface_m(p)[0] < MIN_CLEARANCE_M:
        return None
    return T_wc


def world_list(seeds: list[int]) -> list[tuple[str, str, int]]:
    """(scenario, difficulty, seed) for every scenario and difficulty of each seed."""
    return [(sc, di, s) for s in seeds for sc in SCENARIOS for di in DIFFICULTIES]


def render_frames(worlds: list[tuple[str, str, int]], frames_per_world: int, input_hw: tuple[int, int],
                  seed: int = 0, copter_share: float = 0.4, progress: bool = False) -> FrameSet:
    """Render ``frames_per_world`` random views of each world, resized to ``input_hw``."""
    rng = np.random.default_rng(seed)
    h, w = input_hw
    n = len(worlds) * frames_per_world
    bgr = np.empty((n, h, w, 3), np.uint8)
    depth = np.empty((n, h, w), np.float16)
    vehicle = np.empty(n, np.uint8)
    names: list[str] = []
    K = ROVER_CAMERA.intrinsics()
    k = 0
    for wi, (sc, di, ws) in enumerate(worlds):
        world = generate_world(sc, di, ws)
        rend = Renderer(world, K, sun_azimuth_deg=float(rng.uniform(0.0, 360.0)),
                        sun_elevation_deg=float(rng.uniform(20.0, 75.0)), fog_m=float(rng.uniform(70.0, 250.0)),
                        texture_seed=int(rng.integers(0, 2**31 - 1)))
        got = 0
        while got < frames_per_world:
            copter = bool(rng.random() < copter_share)
            T = _random_view(world, rng, copter)
            if T is None:
                continue
            exposure = float(rng.uniform(2.5, 8.0)) if rng.random() < 0.1 else float(np.exp(rng.uniform(-0.5, 0.5)))
            blur = None
            if rng.random() < 0.2:  # the pose at the start of the exposure: 2-10 cm behind
                dt = make_T(None, np.array([0.0, 0.0, -float(rng.uniform(0.02, 0.1))]))
                blur = T @ dt
            ro = rend.render(T, exposure=exposure, noise_sigma=float(rng.uniform(0.5, 4.0)),
                             motion_blur_T_prev=blur, rng=rng)
            bgr[k], d = resize_frame(ro.bgr, ro.depth_m, input_hw)
            depth[k] = d.astype(np.float16)
            vehicle[k] = int(copter)
            names.append(world.spec.name)
            k += 1
            got += 1
        if progress:
            log.info("rendered %s (%d/%d worlds, %d frames)", world.spec.name, wi + 1, len(worlds), k)
    return FrameSet(bgr, depth, vehicle, tuple(names))


def inverse_depth_target(depth_m: NDArray, scale: float = 10.0, min_depth_m: float = 0.1) -> NDArray[np.float32]:
    """Target relative inverse depth ``scale / z`` (sky, NaN depth: 0)."""
    z = np.asarray(depth_m, dtype=np.float32)
    out = np.zeros(z.shape, np.float32)
    ok = np.isfinite(z)
    out[ok] = scale / np.maximum(z[ok], min_depth_m)
    return out
