"""``companion inspect --mavlink CONN [--duration S] [--json]``: what a MAVLink link provides.

Connects (or replays a ``.tlog``) and reports what the link derived: vehicle and autopilot type,
modes seen, armed intervals, message rates per type, the IMU rate and whether it suffices for VIO,
EKF flags, home, stream requests (live links: requested / accepted / DENIED fallbacks).

Rates: on a live link, messages counted between the end of the stream requests and the end of the
observation, over that wall-clock span; on a ``.tlog``, from the log's own timestamps (the replay
runs as fast as it can).

JSON keys: ``vehicle_type``, ``autopilot``, ``system_id``, ``modes_seen``, ``armed_s`` (list of
``[start_s, end_s]`` from the start of the observation; ``end_s`` null while still armed),
``message_rates_hz``, ``imu_message``, ``imu_rate_hz``, ``imu_ok_for_vio``, ``ekf_flags``,
``ekf_ok``, ``home``, ``origin``, ``streams``, ``statustexts``, ``bad_data``, ``source``,
``duration_s``. Exit status 0, or 1 when no autopilot was heard (or the log holds none).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import Any

from companion.errors import CompanionError, LinkError
from companion.io.config import MavlinkConfig
from companion.io.vehicle_state import IMU_MESSAGES, VehicleState, VehicleStateTracker

log = logging.getLogger(__name__)

# The VIO needs at least the ~40 Hz a default ArduPilot rover can stream (0.8 x 50 Hz loop);
# 5 % below that allows for jitter in the measurement.
VIO_MIN_IMU_HZ = 38.0


def _geo(g: Any) -> dict[str, float] | None:
    return None if g is None else {"lat_deg": g.lat_deg, "lon_deg": g.lon_deg, "alt_m": g.alt_m}


def build_report(st: VehicleState, history: dict[str, Any], rates: dict[str, float], source: str,
                 duration_s: float, streams: dict[str, Any] | None) -> dict[str, Any]:
    """The inspection report as plain data (see the module docstring for the keys)."""
    t0 = history.get("first_stamp_s") or 0.0
    armed = [[round(a - t0, 3), None if math.isnan(b) else round(b - t0, 3)] for a, b in history["armed_intervals"]]
    imu_candidates = {k: v for k, v in rates.items() if k in IMU_MESSAGES}
    imu_msg = st.imu_source if st.imu_source in imu_candidates else (
        max(imu_candidates, key=lambda k: imu_candidates[k]) if imu_candidates else None)
    imu_rate = rates.get(imu_msg, 0.0) if imu_msg else 0.0
    return {
        "source": source,
        "duration_s": round(duration_s, 3),
        "system_id": st.system_id,
        "vehicle_type": st.vehicle_type,
        "autopilot": st.autopilot,
        "mode": st.mode,
        "modes_seen": list(history["modes_seen"]),
        "armed_s": armed,
        "message_rates_hz": {k: round(v, 2) for k, v in sorted(rates.items())},
        "imu_message": imu_msg,
        "imu_rate_hz": round(imu_rate, 2),
        "imu_ok_for_vio": imu_rate >= VIO_MIN_IMU_HZ,
        "imu_gaps": st.imu_gaps,
        "imu_max_gap_s": round(st.imu_max_gap_s, 4),
        "ekf_flags": None if st.ekf is None else st.ekf.flags,
        "ekf_flag_names": [] if st.ekf is None else list(st.ekf.flag_names),
        "ekf_ok": st.ekf_ok,
        "home": _geo(st.home),
        "origin": _geo(st.origin),
        "origin_source": st.origin_source,
        "landed_state": st.landed_state,
        "reboots": st.reboot_count,
        "streams": streams,
        "statustexts": [[s.severity, s.text] for s in st.statustexts[-20:]],
        "bad_data": st.bad_data,
        "foreign_messages": st.foreign_messages,
        "rejected": st.rejected,
    }


def inspect_tlog(path: str, target_system: int = 0) -> dict[str, Any]:
    """Replay a .tlog as fast as possible; rates from the log's timestamps."""
    from companion.io.mavlink_link import _pymavlink

    mavutil, _ = _pymavlink()
    try:
        conn = mavutil.mavlink_connection(path, dialect="ardupilotmega")
    except OSError as e:
        raise LinkError(f"cannot open tlog {path}: {e}") from e
    tracker = VehicleStateTracker(target_system=target_system, heartbeat_timeout_s=3.0)
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                break
            tracker.handle(msg, float(msg._timestamp))
    finally:
        conn.close()
    last = tracker.last_stamp_s or 0.0
    st = tracker.snapshot(last, window_rates=False)
    hist = {"modes_seen": tracker.modes_seen, "armed_intervals": tracker.armed_intervals,
            "first_stamp_s": tracker.first_stamp_s}
    dur = 0.0 if tracker.first_stamp_s is None else last - tracker.first_stamp_s
    return build_report(st, hist, tracker.rates.session_rates_hz(), "tlog", dur, None)


def inspect_live(cfg: MavlinkConfig, duration_s: float, vehicle_kind: str = "rover") -> dict[str, Any]:
    """Connect, request the configured streams (unless disabled), observe for ``duration_s``."""
    from companion.io.mavlink_link import MavlinkLink

    t_start = time.monotonic()
    link = MavlinkLink.open(cfg, vehicle_kind)
    try:
        link.wait_connected(timeout_s=max(duration_s, 1.0), check_kind=False)
        streams = None
        if cfg.request_streams:
            left = max(1.0, duration_s - (time.monotonic() - t_start))
            try:
                streams = link.wait_streams(timeout_s=left + 10.0).as_dict()
            except LinkError as e:
                log.warning("%s", e)
        c0, t0 = link.history()["message_counts"], time.monotonic()
        left = duration_s - (t0 - t_start)
        if left < 1.0:
            left = 1.0  # measure rates over at least a second
        link._stop.wait(left)
        hist = link.history()
        t1 = time.monotonic()
        rates = {k: (n - c0.get(k, 0)) / (t1 - t0) for k, n in hist["message_counts"].items() if n > c0.get(k, 0)}
        st = link.session_state()
        return build_report(st, hist, rates, "live", t1 - t_start, streams)
    finally:
        link.close()


def format_text(r: dict[str, Any]) -> str:
    lines = [
        f"source: {r['source']} over {r['duration_s']:.1f} s",
        f"vehicle: {r['vehicle_type']} (system {r['system_id']}), autopilot {r['autopilot']}, mode {r['mode']}",
        f"modes seen: {', '.join(r['modes_seen']) or '-'}",
        "armed: " + (", ".join(f"{a:.1f}-{'now' if b is None else f'{b:.1f}'} s" for a, b in r["armed_s"]) or "never"),
        f"IMU: {r['imu_message'] or 'none'} at {r['imu_rate_hz']:.1f} Hz -> "
        + ("enough for VIO" if r["imu_ok_for_vio"] else f"NOT enough for VIO (needs >= {VIO_MIN_IMU_HZ:.0f} Hz)")
        + f", {r['imu_gaps']} gaps (longest {r['imu_max_gap_s']:.3f} s)",
        f"EKF: flags {r['ekf_flags']} {r['ekf_flag_names']} ok={r['ekf_ok']}",
        f"home: {r['home']}",
        f"origin: {r['origin']}",
        f"bad data: {r['bad_data']}, messages from other systems: {r['foreign_messages']}, reboots: {r['reboots']}",
        "message rates [Hz]:",
    ]
    lines += [f"  {k:<28} {v:8.2f}" for k, v in r["message_rates_hz"].items()]
    if r.get("streams"):
        lines.append("stream requests:")
        for k, s in r["streams"]["streams"].items():
            lines.append(f"  {k:<28} requested {s['requested_hz']:.1f} Hz -> {s['result']}"
                         + (f" at {s['accepted_hz']:.1f} Hz" if s["accepted_hz"] else ""))
    if r["statustexts"]:
        lines.append("status texts:")
        lines += [f"  [{sev}] {text}" for sev, text in r["statustexts"]]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion inspect", description=__doc__.splitlines()[0])
    ap.add_argument("--mavlink", required=True, help="pymavlink connection string or a .tlog file")
    ap.add_argument("--duration", type=float, default=10.0, help="observation time on a live link [s]")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("--vehicle", choices=("rover", "copter"), default="rover", help="configured vehicle kind")
    ap.add_argument("--sysid", type=int, default=0, help="autopilot system id (0 = first heard)")
    ap.add_argument("--imu-rate", type=float, default=None, help="IMU rate to request [Hz]")
    ap.add_argument("--no-request", action="store_true", help="do not request streams (passive)")
    ap.add_argument("--baud", type=int, default=None, help="serial baud rate")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from companion.io.mavlink_link import is_tlog

    if args.mavlink.lower().endswith(".tlog") and not is_tlog(args.mavlink):
        print(f"companion inspect: no such tlog file {args.mavlink!r}", file=sys.stderr)
        return 1
    try:
        if is_tlog(args.mavlink):
            report = inspect_tlog(args.mavlink, args.sysid)
        else:
            cfg = MavlinkConfig(connection=args.mavlink, target_system=args.sysid, request_streams=not args.no_request)
            if args.imu_rate is not None:
                cfg.imu_rate_hz = args.imu_rate
            if args.baud is not None:
                cfg.baud = args.baud
            report = inspect_live(cfg, args.duration, args.vehicle)
    except CompanionError as e:
        print(f"companion inspect: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_text(report))
    return 0 if report["system_id"] is not None else 1
