"""The .tlog recorder: pymavlink reads what it wrote, also after the writer was SIGKILLed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

from mavpeer import m2

from companion.io.recorder import TlogRecorder
from pymavlink import mavutil


def _read_all(path: str) -> list:
    conn = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    out = []
    while (m := conn.recv_msg()) is not None:
        out.append(m)
    conn.close()
    return out


def test_records_round_trip_with_timestamps(tmp_path):
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    p = tmp_path / "sub" / "a.tlog"
    with TlogRecorder(p) as rec:
        for i in range(10):
            rec.write(m2.MAVLink_system_time_message(0, 1000 * i).pack(mav), 1_600_000_000.0 + 0.5 * i)
    msgs = _read_all(str(p))
    assert [m.time_boot_ms for m in msgs] == [1000 * i for i in range(10)]
    assert [m._timestamp for m in msgs] == [1_600_000_000.0 + 0.5 * i for i in range(10)]


def test_tlog_survives_sigkill_of_the_writer(tmp_path):
    p = tmp_path / "killed.tlog"
    code = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from mavpeer import m2
        from companion.io.recorder import TlogRecorder
        mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        rec = TlogRecorder({str(p)!r})
        for i in range(500):
            rec.write(m2.MAVLink_system_time_message(0, i).pack(mav), 1_600_000_000.0 + i * 0.01)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert r.returncode == -signal.SIGKILL
    msgs = _read_all(str(p))
    assert len(msgs) == 500 and [m.time_boot_ms for m in msgs] == list(range(500))
    assert all(m.get_type() == "SYSTEM_TIME" for m in msgs)
