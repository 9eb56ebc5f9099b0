"""The per-frame depth-path benchmark times every stage of the daemon's path and scores it per range band."""

from __future__ import annotations

import numpy as np

from sitl.harness.bench_pipeline import DEPTH_PATH_STAGES, depth_path_benchmark


def test_the_depth_path_benchmark_times_every_stage_and_scores_each_band(tmp_path) -> None:  # type: ignore[no-untyped-def]
    npz = tmp_path / "depth.npz"
    r = depth_path_benchmark(frames=3, warmup=1, prior_drop=0.05, save_npz=str(npz))
    assert set(r["stages_ms"]) == set(DEPTH_PATH_STAGES) | {"total"}  # type: ignore[arg-type]
    assert all(v["median"] >= 0 for v in r["stages_ms"].values())  # type: ignore[union-attr]
    # the edge mask, the fit, the depth kernel and the cloud do real work on every frame
    assert min(r["stages_cpu_ms"][s] for s in ("mask", "fit", "sigma", "cloud")) > 0  # type: ignore[index]
    assert set(r["bands_prior"]) == {"0-5", "5-10", "10-20"}  # type: ignore[arg-type]
    for band in r["bands_prior"].values():  # type: ignore[union-attr]
        assert band["pixels"] > 1000 and band["abs_rel"] < 0.15 and band["delta1"] > 0.8
    # 150 points pin the scale: the flat-ground prior stays out of the fit, the depth is the same as without it
    assert r["prior_used_fraction"] == 0.0
    assert r["bands_prior"] == r["bands_no_prior"]
    saved = np.load(npz)
    assert saved["depth_m"].shape == (3, 480, 640) and np.isfinite(saved["depth_m"]).any()


def test_with_few_sparse_points_the_prior_enters_the_fit() -> None:
    r = depth_path_benchmark(frames=2, warmup=1, n_points=8, prior_drop=0.05)
    assert r["prior_used_fraction"] == 1.0 and r["prior_points_median"] > 100  # type: ignore[operator]
