"""A .tlog recorder: every received MAVLink message, readable even if the process dies.

Format (pymavlink / MAVProxy / Mission Planner telemetry log): for each message an 8-byte
big-endian timestamp in microseconds since the Unix epoch, followed by the raw MAVLink frame.
Each record is handed to the kernel with a single unbuffered ``write``, so a crash or SIGKILL of
the daemon loses nothing already recorded and never leaves half a record behind a process exit;
``fsync_period_s`` additionally pushes the file to the storage device (power loss).

Usage::

    rec = TlogRecorder("flight.tlog")
    rec.write(msg.get_msgbuf(), time.time())
    rec.close()

Thread-safe (one lock around the write). ``companion inspect --mavlink flight.tlog`` replays it.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from pathlib import Path

from companion.errors import ContractError, LinkError

log = logging.getLogger(__name__)


def tlog_record(frame: bytes, stamp_unix_s: float) -> bytes:
    """One tlog record: ``>Q`` usec timestamp + the frame bytes."""
    if not frame:
        raise ContractError("tlog record needs a non-empty MAVLink frame, got 0 bytes")
    usec = int(stamp_unix_s * 1e6)
    if usec < 0:
        raise ContractError(f"tlog timestamp must be >= 0 s since the epoch, got {stamp_unix_s}")
    return struct.pack(">Q", usec) + bytes(frame)


class TlogRecorder:
    """Appends records to ``path`` (created with its parent folders; an existing file is appended to)."""

    def __init__(self, path: str | Path, fsync_period_s: float = 0.0) -> None:
        self.path = Path(path)
        self.fsync_period_s = fsync_period_s
        self._lock = threading.Lock()
        self._last_fsync = time.monotonic()
        self.records = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as e:
            raise LinkError(f"cannot open tlog {self.path} for writing: {e}") from e

    def write(self, frame: bytes, stamp_unix_s: float) -> None:
        rec = tlog_record(frame, stamp_unix_s)
        with self._lock:
            if self._fd is None:
                return
            try:
                os.write(self._fd, rec)  # one syscall per record: no partial record on a crash
                self.records += 1
                if self.fsync_period_s > 0 and time.monotonic() - self._last_fsync > self.fsync_period_s:
                    os.fsync(self._fd)
                    self._last_fsync = time.monotonic()
            except OSError as e:
                log.error("tlog %s: write failed (%s); recording stopped", self.path, e)
                self._close_locked()

    def _close_locked(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                try:
                    os.fsync(self._fd)
                except OSError:
                    pass
            self._close_locked()

    def __enter__(self) -> "TlogRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
