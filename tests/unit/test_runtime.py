import os
import socket
import threading

import time

import pytest

from companion import clock
from companion.runtime import Latest, Recent, Stage, SystemdWatchdog, sd_notify


@pytest.fixture
def fast_clock():
    clock.set_speedup(4.0)
    yield clock
    clock.set_speedup(1.0)


def test_at_a_speedup_timeouts_and_stage_periods_are_on_the_daemon_clock(fast_clock):
    slot: Latest[int] = Latest()
    t0, w0 = fast_clock.now(), time.monotonic()
    assert slot.wait_newer(0, timeout_s=2.0) is None
    # 2 s of the daemon's clock passed, which at 4x is 0.5 s of the wall's (not 2)
    assert fast_clock.now() - t0 >= 2.0
    assert time.monotonic() - w0 < 1.5
    beats: list[float] = []
    six = threading.Event()

    def beat() -> None:
        beats.append(fast_clock.now())
        if len(beats) >= 6:
            six.set()

    stage = Stage("tick", beat, period_s=0.4)
    stage.start()
    try:
        assert six.wait(5.0)
    finally:
        stage.stop()
    gaps = [b - a for a, b in zip(beats, beats[1:])]
    # the period holds on the daemon's clock (on the wall's it would be 1.6 s of the daemon's)
    assert len(gaps) >= 5 and all(g >= 0.39 for g in gaps) and sorted(gaps)[len(gaps) // 2] < 1.0


def test_the_clock_refuses_a_speedup_it_cannot_run_at():
    for bad in (0.0, -1.0, float("nan"), 1000.0, "2"):
        with pytest.raises(ValueError, match="speedup must be in"):
            clock.set_speedup(bad)
    assert clock.speedup() == 1.0


def test_latest_wait_newer_returns_only_newer_items():
    slot: Latest[int] = Latest()
    assert slot.get() is None
    assert slot.wait_newer(0, timeout_s=0.01) is None
    slot.put(7, stamp_s=1.0)
    item = slot.get()
    assert item.value == 7 and item.stamp_s == 1.0
    assert slot.wait_newer(item.seq, timeout_s=0.01) is None
    threading.Timer(0.05, slot.put, args=(8, 2.0)).start()
    newer = slot.wait_newer(item.seq, timeout_s=5.0)
    assert newer.value == 8 and newer.seq == item.seq + 1


def test_recent_finds_a_value_by_stamp_after_the_producer_moved_on_and_gives_up_on_one_skipped():
    box: Recent[str] = Recent(maxlen=3)
    for k in range(5):
        box.put(f"v{k}", stamp_s=float(k))
    # the consumer asks for frame 3 after 4 was put: still there; 0 and 1 fell out of the window
    assert box.wait_for(3.0, timeout_s=0.0) == "v3"
    assert box.wait_for(1.0, timeout_s=5.0) is None
    # 4.5 was skipped (5.0 came without it): no wait for a value that cannot come
    box.put("v5", stamp_s=5.0)
    t0 = time.monotonic()
    assert box.wait_for(4.5, timeout_s=5.0) is None
    assert time.monotonic() - t0 < 1.0
    # a value still to come is waited for; one that does not come in time is not
    threading.Timer(0.05, box.put, args=("v6", 6.0)).start()
    assert box.wait_for(6.0, timeout_s=5.0) == "v6"
    assert box.wait_for(7.0, timeout_s=0.05) is None


def test_stage_reports_errors_and_recovers():
    state = {"n": 0}
    failed = threading.Event()
    recovered = threading.Event()

    def step():
        state["n"] += 1
        if state["n"] == 2:
            failed.set()
            raise RuntimeError("boom")
        if state["n"] > 3:
            recovered.set()
            stage._stop.wait(0.01)

    stage = Stage("t", step)
    stage.start()
    try:
        assert failed.wait(5)
        assert recovered.wait(5)
        assert stage.errors == 1 and "RuntimeError: boom" in stage.last_error
        assert stage.healthy()[0]
    finally:
        stage.stop()


def test_stage_detects_a_hang():
    release = threading.Event()
    stage = Stage("slow", lambda: release.wait(5), hang_timeout_s=0.5)
    stage.start()
    try:
        ok, reason = stage.healthy(now_s=stage.last_beat_s + 1.0)
        assert not ok and "slow hung" in reason
    finally:
        release.set()
        stage.stop()


def test_sd_notify_sends_datagram(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.settimeout(2)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    assert sd_notify("READY=1")
    assert srv.recv(64) == b"READY=1"
    srv.close()
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert not sd_notify("READY=1")


def test_systemd_watchdog_pets_at_half_the_interval_systemd_asks_for(tmp_path, monkeypatch):
    path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(path)
    srv.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    wd = SystemdWatchdog({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())})
    assert wd.interval_s == 1.5
    assert wd.pet()  # the first call pets
    assert srv.recv(64) == b"WATCHDOG=1"
    assert not wd.pet()  # and the next one only once 1.5 s have passed
    with pytest.raises(BlockingIOError):
        srv.recv(64)
    srv.close()


@pytest.mark.parametrize("env", [{}, {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"},
                                 {"WATCHDOG_USEC": "soon"}, {"WATCHDOG_USEC": "0"}])
def test_systemd_watchdog_is_off_unless_systemd_watches_this_process(env):
    wd = SystemdWatchdog(env)
    assert wd.interval_s is None and not wd.pet()
