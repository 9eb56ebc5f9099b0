"""``python -m sitl bench NAME ...``: simulation benchmarks, one module per benchmark."""

from __future__ import annotations

import importlib
import sys

BENCHES = {
    "depth": "sitl.harness.bench_depth",
    "vio": "sitl.harness.bench_vio",
    "nav": "sitl.harness.bench_nav",
    "pipeline": "sitl.harness.bench_pipeline",
    "fuzz": "sitl.harness.bench_fuzz",
    "soak": "sitl.harness.bench_soak",
    "faults": "sitl.harness.bench_faults",
    "ditch": "sitl.harness.bench_ditch",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in BENCHES:
        print(f"usage: python -m sitl bench {{{','.join(BENCHES)}}} [ARGS...]", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHES[argv[0]]).main(argv[1:]) or 0)
