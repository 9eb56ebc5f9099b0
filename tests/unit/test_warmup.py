"""The pipeline warm-up runs the real stages on its analytic scene (and that scene is what it says)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.app import T_body_cam_from_config
from companion.config import Config
from companion.geometry import R_body_cam_forward, make_T
from companion.types import CameraIntrinsics
from companion.warmup import BOX_AHEAD_M, scene_depth, warm_up_pipeline

K = CameraIntrinsics.from_fov(320, 240, 90.0)


def test_the_warm_up_scene_is_flat_ground_with_a_box_across_the_way():
    # a level camera 0.5 m up at the origin: the ground 2 m ahead is seen 14.04 deg below the axis
    T = make_T(R_body_cam_forward(0.0), np.array([0.0, 0.0, -0.5]))
    z = scene_depth(K, T, BOX_AHEAD_M)
    v = K.cy + K.fy * 0.5 / 2.0
    assert z[int(round(v)), int(K.cx)] == pytest.approx(0.5 / ((round(v) - K.cy) / K.fy), rel=1e-3)
    assert z[int(K.cy) - 5, int(K.cx)] == pytest.approx(BOX_AHEAD_M, rel=1e-6)  # the box's face, straight ahead
    assert math.isnan(z[0, 0])  # sky in the corner, past the box


@pytest.mark.parametrize("kind", ["rover", "copter"])
def test_the_warm_up_maps_the_box_as_an_obstacle_and_the_ground_before_it_as_free(kind):
    cfg = Config()
    cfg = replace(cfg, vehicle=replace(cfg.vehicle, kind=kind))
    if kind == "copter":
        cfg = replace(cfg, camera=replace(cfg.camera, pitch_down_deg=25.0))
    cm = warm_up_pipeline(cfg, K, T_body_cam_from_config(cfg))
    i, j = cm.grid.cell_of(BOX_AHEAD_M + 0.05, 0.0)
    assert cm.obstacle_height_m[i, j] > 0.3, kind  # the box stands out of the ground
    i, j = cm.grid.cell_of(2.0, 0.0)
    assert cm.obstacle_height_m[i, j] < 0.1, kind
