"""`companion inspect` on a live link (scripted peer) and on .tlog files."""

from __future__ import annotations

import json

import pytest
from mavpeer import ScriptedAutopilot, m2

from companion.io import inspect
from companion.io.config import MavlinkConfig
from companion.io.mavlink_link import MavlinkLink
from companion.io.recorder import TlogRecorder


def _synthetic_tlog(path, t0=1_577_836_800.0):
    """20 s of a rover log: HEARTBEAT 1 Hz (MANUAL, then GUIDED armed 5-12 s), RAW_IMU at 40 Hz,
    HOME_POSITION once, EKF 0x33F; timestamps from 2020 so wall time cannot leak into rates."""
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    recs: list[tuple[float, bytes]] = []
    for i in range(21):
        t = float(i)
        armed = 5 <= t < 12
        mode = 15 if t >= 4 else 0
        base = 1 | (128 if armed else 0)
        recs.append((t, m2.MAVLink_heartbeat_message(10, 3, base, mode, 4, 3).pack(mav)))
        recs.append((t + 0.5, m2.MAVLink_ekf_status_report_message(0x33F, 0.1, 0.1, 0.1, 0.1, 0).pack(mav)))
    for k in range(801):
        t = k * 0.025
        recs.append((t, m2.MAVLink_raw_imu_message(int(t * 1e6) + 1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0).pack(mav)))
    recs.append((2.0, m2.MAVLink_home_position_message(473977420, 85455940, 488000, 0, 0, 0, (1, 0, 0, 0), 0, 0, 0).pack(mav)))
    recs.sort(key=lambda r: r[0])
    with TlogRecorder(path) as rec:
        for t, b in recs:
            rec.write(b, t0 + t)


def test_inspect_tlog_rates_from_log_timestamps(tmp_path, capsys):
    p = tmp_path / "rover.tlog"
    _synthetic_tlog(p)
    assert inspect.main(["--mavlink", str(p), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["vehicle_type"] == "rover" and r["autopilot"] == "ardupilot"
    assert r["modes_seen"] == ["MANUAL", "GUIDED"]
    assert r["armed_s"] == [[5.0, 12.0]]
    assert r["message_rates_hz"]["RAW_IMU"] == pytest.approx(40.0)
    assert r["message_rates_hz"]["HEARTBEAT"] == pytest.approx(1.0)
    assert r["imu_message"] == "RAW_IMU" and r["imu_rate_hz"] == pytest.approx(40.0) and r["imu_ok_for_vio"]
    assert r["ekf_flags"] == 0x33F and r["ekf_ok"]
    assert r["home"] == pytest.approx({"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0})
    assert inspect.main(["--mavlink", str(p)]) == 0
    text = capsys.readouterr().out
    assert "RAW_IMU at 40.0 Hz -> enough for VIO" in text and "armed: 5.0-12.0 s" in text


def test_inspect_live_link_and_its_recording(tmp_path, capsys):
    peer = ScriptedAutopilot("rover", loop_rate_hz=50.0)
    try:
        assert inspect.main(["--mavlink", f"tcp:127.0.0.1:{peer.port}", "--duration", "2.5", "--json"]) == 0
        r = json.loads(capsys.readouterr().out)
    finally:
        peer.close()
    assert r["source"] == "live" and r["vehicle_type"] == "rover" and r["system_id"] == 1
    assert r["streams"]["streams"]["HIGHRES_IMU"]["result"] == "fallback"
    assert r["streams"]["streams"]["HIGHRES_IMU"]["accepted_hz"] == pytest.approx(40.0)
    assert 30.0 <= r["imu_rate_hz"] <= 45.0 and r["imu_ok_for_vio"] == (r["imu_rate_hz"] >= inspect.VIO_MIN_IMU_HZ)
    for key in ("vehicle_type", "autopilot", "modes_seen", "armed_s", "message_rates_hz", "imu_rate_hz",
                "imu_ok_for_vio", "home"):
        assert key in r

    # record a live session through the link, then inspect the recording
    peer = ScriptedAutopilot("rover", loop_rate_hz=50.0)
    tlog = tmp_path / "live.tlog"
    cfg = MavlinkConfig(connection=f"tcp:127.0.0.1:{peer.port}", record_tlog=str(tlog),
                        telemetry_streams=(), status_streams=("SYSTEM_TIME",))
    try:
        with MavlinkLink.open(cfg, "rover") as link:
            link.wait_connected(5.0)
            link.wait_streams(10.0)
            link.wait_for(lambda s: s.imu_count >= 60, 5.0)
            live_count = link.state.imu_count
    finally:
        peer.close()
    assert inspect.main(["--mavlink", str(tlog), "--json"]) == 0
    r2 = json.loads(capsys.readouterr().out)
    assert r2["source"] == "tlog" and r2["vehicle_type"] == "rover"
    assert 30.0 <= r2["message_rates_hz"]["HIGHRES_IMU"] <= 45.0
    # replaying through the link itself gives the same samples as live
    with MavlinkLink.open(MavlinkConfig(connection=str(tlog), replay_speed=0.0), "rover") as rl:
        assert rl.replay_done.wait(10.0)
        assert rl.state.imu_count >= live_count
        from companion.errors import LinkError
        with pytest.raises(LinkError, match="replays a log"):
            rl.statustext("hello")


def test_inspect_reports_no_autopilot(tmp_path, capsys):
    p = tmp_path / "empty.tlog"
    mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    with TlogRecorder(p) as rec:
        rec.write(m2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav), 1_600_000_000.0)
    assert inspect.main(["--mavlink", str(p), "--json"]) == 1
