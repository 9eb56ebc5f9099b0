"""Real imagery: Middlebury 2014 "Motorcycle" (shipped in scikit-image) with ground-truth disparity.

scikit-image's copy is the full pair down-sampled by 4 (its docstring), so the published calibration
scales by 1/4 (:func:`sitl.harness.bench_depth.middlebury_motorcycle`): z = baseline * f / (disparity + doffs).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

pytest.importorskip("skimage.data", reason="scikit-image (test extra) provides the Middlebury pair")

from companion.perception.config import DepthConfig  # noqa: E402
from companion.perception.pipeline import MetricDepthEstimator  # noqa: E402
from companion.types import CameraIntrinsics, RelativeDepth, SparsePoints  # noqa: E402
from sitl.harness.bench_depth import MIDDLEBURY_CXY_PX, MIDDLEBURY_F_PX, middlebury_motorcycle  # noqa: E402

F_PX = MIDDLEBURY_F_PX
CX, CY = MIDDLEBURY_CXY_PX


def true_depth() -> tuple[np.ndarray, np.ndarray]:
    left, z = middlebury_motorcycle()
    assert z.shape == left.shape[:2] == (500, 741)
    return left, z


def test_calibration_scaling_gives_the_scene_its_metric_size():
    _, z = true_depth()
    v = np.isfinite(z)
    # the motorcycle stands 2-3 m from the rig; the backdrop about 4-6 m
    assert 1.5 < np.nanpercentile(z, 5) < 2.6
    assert 3.0 < np.nanpercentile(z, 95) < 6.5
    assert v.mean() > 0.85


def test_recovers_metric_depth_from_a_distorted_blurred_relative_copy():
    rng = np.random.default_rng(2014)
    left, z = true_depth()
    H, W = z.shape
    K = CameraIntrinsics(F_PX, F_PX, CX, CY, W, H)
    valid_gt = np.isfinite(z)
    # a network-like relative inverse depth: holes filled, blurred across edges, affine-distorted, noisy
    inv = np.where(valid_gt, 1.0 / np.where(valid_gt, z, 1.0), 0.0).astype(np.float32)
    filled = cv2.inpaint((inv * 1e4).astype(np.float32), (~valid_gt).astype(np.uint8), 5, cv2.INPAINT_TELEA) / 1e4
    blurred = cv2.GaussianBlur(filled, (0, 0), 2.5)
    a, b = 7.3, -0.9  # rel = a / z + b
    rel = (a * blurred + b + 0.01 * rng.standard_normal(blurred.shape)).astype(np.float32)
    # sparse points at Shi-Tomasi corners (where a VIO would track), 3 % noise, 15 % gross outliers
    grey = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(grey, 600, 0.01, 8).reshape(-1, 2)
    ci = np.round(corners).astype(int)
    ok = valid_gt[ci[:, 1], ci[:, 0]]
    uv = corners[ok][:400].astype(np.float64)
    zt = z[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]
    zm = zt * (1.0 + 0.03 * rng.standard_normal(len(zt)))
    out = rng.random(len(zt)) < 0.15
    zm[out] *= rng.uniform(0.4, 2.5, out.sum())
    pts = SparsePoints(0.0, uv, zm, 0.03 * zt)
    assert len(pts) >= 300

    est = MetricDepthEstimator(DepthConfig(max_range_m=10.0))
    dm = est.update(RelativeDepth(0.0, rel, "middlebury-distorted"), pts, np.eye(4), K)
    assert est.status.fit.healthy, est.status.fit.reasons
    both = dm.valid & valid_gt
    assert both.mean() > 0.5
    abs_rel = float(np.mean(np.abs(dm.depth_m[both] - z[both]) / z[both]))
    assert abs_rel < 0.02, abs_rel  # measured 0.007
    # recovered scale and shift: 1/z = s rel + t with s = 1/a, t = -b/a
    assert est.status.scale_used == pytest.approx(1.0 / a, rel=0.05)
    # the edge mask removed the smeared boundary pixels: masked AbsRel beats unmasked
    est_nomask = MetricDepthEstimator(DepthConfig(max_range_m=10.0, edge_mask=False))
    dm2 = est_nomask.update(RelativeDepth(0.0, rel, "middlebury-distorted"), pts, np.eye(4), K)
    both2 = dm2.valid & valid_gt
    abs_rel2 = float(np.mean(np.abs(dm2.depth_m[both2] - z[both2]) / z[both2]))
    assert abs_rel < abs_rel2
