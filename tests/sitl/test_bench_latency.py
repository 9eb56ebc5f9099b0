"""The camera-to-setpoint latency benchmark runs the daemon's chain and accounts for every stage."""

from __future__ import annotations

import pytest

from sitl.harness.bench_pipeline import LATENCY_STAGES, measure_latency


def test_latency_chain_times_every_stage_and_reaches_a_setpoint() -> None:
    r = measure_latency("emulator", frames=3, warmup=1, width=160, height=120)
    stages = r["stages_ms"]
    assert set(stages) == set(LATENCY_STAGES)
    assert all(v >= 0 for v in stages.values())
    # the odometry, the metric scale, the map and the plan do real work on every frame
    assert min(stages[s] for s in ("odometry", "metric", "mapping", "plan")) > 0
    # a frame's latency is the sum of its stages (medians of sums and sums of medians differ a little)
    assert r["latency_ms"] == pytest.approx(sum(stages.values()), rel=0.5)
    # with the odometry beside the network the shorter of the two leaves the critical path
    shorter = min(stages["odometry"], stages["network"])
    assert r["latency_concurrent_ms"] == pytest.approx(sum(stages.values()) - shorter, rel=0.5)
    assert r["latency_concurrent_ms"] <= r["latency_ms"]
    assert r["setpoints"] == 3


def test_an_unknown_depth_source_is_refused() -> None:
    with pytest.raises(ValueError, match="dav2-small.*shipped"):
        measure_latency("midas", frames=1)


def test_latency_chain_runs_the_shipped_network() -> None:
    r = measure_latency("shipped", frames=2, warmup=1, width=160, height=120)
    assert r["depth"] == "shipped" and "shipped network depthnet_238x322.onnx" in r["note"]
    assert set(r["stages_ms"]) == set(LATENCY_STAGES)
