"""Loopback helpers for tests (importable as ``netutil``: pytest puts ``tests/`` on the path)."""

from __future__ import annotations

import socket


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A currently free loopback port (TCP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(pred, timeout_s: float = 5.0) -> bool:
    """Poll a condition that has no event to wait on (e.g. a health snapshot) until it holds."""
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return False
