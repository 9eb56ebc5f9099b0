"""Top view of a world as a BGR image: terrain shading, obstacles, start, goal (north up, east right)."""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from sitl.world.model import World


def draw_top_view(world: World, px_per_m: float = 10.0, margin_m: float = 3.0,
                  path_ne_m: NDArray[np.float64] | None = None) -> NDArray[np.uint8]:
    """BGR uint8 image of the drivable bounds plus ``margin_m``; ``path_ne_m`` ``[K, 2]`` drawn if given."""
    (nmin, emin), (nmax, emax) = world.bounds_ne_m
    nmin, emin, nmax, emax = nmin - margin_m, emin - margin_m, nmax + margin_m, emax + margin_m
    h = int(math.ceil((nmax - nmin) * px_per_m))
    w = int(math.ceil((emax - emin) * px_per_m))
    rows, cols = np.mgrid[0:h, 0:w]
    nn = nmax - (rows + 0.5) / px_per_m
    ee = emin + (cols + 0.5) / px_per_m

    def px(n: float, e: float) -> tuple[int, int]:
        return int(round((e - emin) * px_per_m)), int(round((nmax - n) * px_per_m))

    # hillshade from the terrain normals, light from the north-west, plus elevation tint
    nrm = world.terrain_normal(nn, ee)
    light = np.array([1.0, -1.0, -1.5])
    light /= np.linalg.norm(light)
    shade = np.clip(nrm @ light, 0.0, 1.0)
    height = -world.terrain_down_m(nn, ee)
    hn = (height - height.min()) / max(float(np.ptp(height)), 1e-6)
    base = np.stack([60 + 30 * hn, 110 + 40 * hn, 120 + 40 * hn], axis=-1)  # BGR soil
    img = base * (0.45 + 0.55 * shade[..., None])
    soft = world.soft_mask(nn, ee)
    img[soft] = img[soft] * 0.5 + np.array([40.0, 150.0, 60.0]) * 0.5
    hole = world.in_hole(nn, ee)
    img[hole] *= 0.45
    img = np.clip(img, 0, 255).astype(np.uint8)

    for s in world.sph:
        if int(s[5]) == 3:  # canopy outline
            cv2.circle(img, px(s[0], s[1]), int(s[3] * px_per_m), (40, 90, 30), 1, cv2.LINE_AA)
    for lg in world.cap:
        cv2.line(img, px(lg[0], lg[1]), px(lg[3], lg[4]), (40, 70, 110), max(1, int(2 * lg[6] * px_per_m)),
                 cv2.LINE_AA)
    for s in world.sph:
        if int(s[5]) == 4:
            cv2.circle(img, px(s[0], s[1]), max(1, int(s[3] * px_per_m)), (150, 150, 150), -1, cv2.LINE_AA)
    for c in world.cyl:
        cv2.circle(img, px(c[0], c[1]), max(1, int(c[2] * px_per_m)), (20, 50, 90), -1, cv2.LINE_AA)
    (bn0, be0), (bn1, be1) = world.bounds_ne_m
    cv2.rectangle(img, px(bn1, be0), px(bn0, be1), (255, 255, 255), 1)
    if path_ne_m is not None and len(path_ne_m) > 1:
        pts = np.array([px(p[0], p[1]) for p in path_ne_m], dtype=np.int32)
        cv2.polylines(img, [pts], False, (0, 220, 255), 1, cv2.LINE_AA)
    r = max(2, int(world.vehicle_radius_m * px_per_m))
    s0 = px(*world.start_ne_m)
    cv2.circle(img, s0, r, (0, 200, 0), -1, cv2.LINE_AA)
    tip = (int(s0[0] + 3 * r * math.sin(world.start_yaw_rad)), int(s0[1] - 3 * r * math.cos(world.start_yaw_rad)))
    cv2.line(img, s0, tip, (0, 200, 0), 2, cv2.LINE_AA)
    cv2.circle(img, px(*world.goal_ne_m), r, (0, 0, 230), -1, cv2.LINE_AA)
    return img
