"""The benchmarks' JSON: strict, so a reader that refuses NaN (jq, JavaScript) can read every figure."""

from __future__ import annotations

import json
import math

import numpy as np

from companion.run_stats import json_text


def test_a_figure_not_measured_is_null_and_numpy_numbers_are_plain() -> None:
    text = json_text({"latency_ms": math.nan, "inf": [math.inf, -math.inf], "n": np.int64(3),
                      "x": np.float32(0.5), "arr": np.array([1.0, np.nan]), "nested": {"s": "ok", "t": (1, 2)}})
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict reader
    assert back == {"latency_ms": None, "inf": [None, None], "n": 3, "x": 0.5, "arr": [1.0, None],
                    "nested": {"s": "ok", "t": [1, 2]}}


def test_the_compute_budget_tells_a_stage_that_waited_from_one_that_ran() -> None:
    import time

    from companion.run_stats import STARVED_CPU_SHARE, Stats, compute_budget

    stats = Stats()
    for _ in range(3):  # a step that waits (as for a core) runs on none for most of its wall time
        w0, c0 = time.perf_counter(), time.thread_time()
        time.sleep(0.02)
        stats.add_cpu_share("waiting", time.perf_counter() - w0, time.thread_time() - c0)
    for cpu in (0.010, 0.009, 0.0095):  # steps that ran on a core all along
        stats.add_cpu_share("running", 0.010, cpu)
    stats.latency_ms.extend([100.0, 120.0, 240.0, 260.0, 900.0])
    b = compute_budget(stats, 250.0)
    assert b["latency_within_share"] == 0.6  # 3 of 5 within the speed limit's 250 ms
    assert b["cpu_share_median"]["waiting"] < STARVED_CPU_SHARE <= b["cpu_share_median"]["running"]
    assert b["starved_step_share"] == 0.5
    assert json.loads(json_text(b)) == b
    assert compute_budget(Stats(), 250.0)["latency_within_share"] is None
