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
