"""The depth network shipped in the package, loaded through the daemon's real runner and judged on
rendered frames of a world seed its training never saw (training: seeds 100-107, MODEL_CARD.md)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.errors import ModelError
from companion.io import onnx_model
from companion.io.onnx_model import load_depth_model
from companion.perception.config import DepthConfig
from companion.perception.model import SHIPPED_MODEL_HW, SHIPPED_MODEL_PATH
from sitl.camera.render import CameraModel, Renderer
from sitl.emulator import aligned_errors
from sitl.harness.bench_depth import rover_poses
from sitl.world import generate_world

HELD_OUT = ("forest", "medium", 3)  # a mission seed; training used 100-107
# measured on these four frames: AbsRel after alignment 0.139 (0.07-0.31 per frame, delta1 0.81;
# MODEL_CARD.md); the bound leaves margin for onnxruntime builds and a retrained model
MAX_ALIGNED_ABS_REL = 0.20


@pytest.fixture(scope="module")
def model():
    return load_depth_model(DepthConfig(backend="onnx"))


@pytest.fixture(scope="module")
def frames():
    world = generate_world(*HELD_OUT)
    cam = CameraModel(width=320, height=240)  # the missions' camera
    rend = Renderer(world, cam.intrinsics())
    rng = np.random.default_rng(7)
    poses = rover_poses(world, cam, 80)
    return [rend.render(poses[k].T_world_cam, rng=rng) for k in (0, 25, 50, 75)]


def test_empty_model_path_loads_the_shipped_file_at_its_size(model):
    assert model.path == SHIPPED_MODEL_PATH
    assert model.input_hw == SHIPPED_MODEL_HW
    size_mb = SHIPPED_MODEL_PATH.stat().st_size / 1e6
    assert 0.5 < size_mb < 8.0  # a few MB: it ships in the wheel


def test_a_configured_path_wins_over_the_shipped_model(tmp_path):
    cfg = DepthConfig(backend="onnx", model_path=str(tmp_path / "other.onnx"))
    with pytest.raises(ModelError, match="other.onnx"):
        load_depth_model(cfg)


def test_missing_shipped_model_is_named(monkeypatch, tmp_path):
    monkeypatch.setattr(onnx_model, "SHIPPED_MODEL_PATH", tmp_path / "depthnet_missing.onnx")
    with pytest.raises(ModelError, match=r"depth.model_path is empty and the shipped depth model depthnet_missing.onnx"):
        load_depth_model(DepthConfig(backend="onnx"))


def test_near_is_larger_inverse_depth_than_far_on_held_out_frames(model, frames):
    for ro in frames:
        inv = model.predict(ro.bgr, 0.0).inv_depth
        assert inv.shape == ro.depth_m.shape and np.isfinite(inv).all()
        z = ro.depth_m
        near, far = np.isfinite(z) & (z < 3.0), np.isfinite(z) & (z > 12.0)
        assert near.sum() > 500 and far.sum() > 500
        assert np.median(inv[near]) > 2.0 * np.median(inv[far])
        sky = ~np.isfinite(z)
        if sky.sum() > 500:  # the sky reads as farther than any ground
            assert np.median(inv[sky]) < np.median(inv[far])


def test_aligned_abs_rel_on_held_out_frames_is_bounded(model, frames):
    errs = [aligned_errors(model.predict(ro.bgr, 0.0).inv_depth, ro.depth_m, max_depth_m=20.0) for ro in frames]
    abs_rel = float(np.mean([e["abs_rel"] for e in errs]))
    print(f"shipped model on {HELD_OUT}: AbsRel after alignment {abs_rel:.3f}, "
          f"delta1 {np.mean([e['delta1'] for e in errs]):.3f}")
    assert abs_rel < MAX_ALIGNED_ABS_REL
