"""Benchmark harness and mission runner: the only place where the truth meets the daemon's output."""
