"""Malformed mission files (.plan and .waypoints): whatever the bytes, loading one gives its goals
or a MissionError naming the file's line or item; never another exception."""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.errors import MissionError
from companion.geometry.geodetic import GeoOrigin
from mission.goals import load_mission_file
from mission.items import MissionContext

ORIGIN = GeoOrigin(-35.3632621, 149.1652374, 584.0)
CTX = MissionContext(ORIGIN, "copter", home_ned_m=(0.0, 0.0, 0.0))
WAYPOINTS = ["QGC WPL 110", f"0\t1\t0\t16\t0\t0\t0\t0\t{ORIGIN.lat_deg:.8f}\t{ORIGIN.lon_deg:.8f}\t584.0\t1",
             "1\t0\t3\t22\t0\t0\t0\t0\t0\t0\t3\t1",
             f"2\t0\t3\t16\t0\t0.8\t0\t0\t{ORIGIN.lat_deg + 1e-4:.8f}\t{ORIGIN.lon_deg:.8f}\t3\t1",
             "3\t0\t3\t21\t0\t0\t0\t0\t0\t0\t0\t1"]
PLAN = {"fileType": "Plan", "mission": {"items": [
    {"type": "SimpleItem", "command": 22, "frame": 3, "params": [0, 0, 0, None, 0, 0, 3]},
    {"type": "SimpleItem", "command": 16, "frame": 3, "params": [0, 0.8, 0, None, ORIGIN.lat_deg + 1e-4, ORIGIN.lon_deg, 3]}]}}
ODD = st.sampled_from(["nan", "inf", "-inf", "1e400", "", "x", "-1", "999999999", "\x00", "0x10", "1,5", "１"])
JSON_ODD = st.one_of(st.sampled_from([None, True, "nan", [], {}, -1, 10**30, 1e308, "16"]),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6))


def _load(name: str, data: bytes | str) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
        try:
            plan = load_mission_file(p, CTX)
        except MissionError as e:
            assert str(e) and ("line" in str(e) or "item" in str(e) or name in str(e)), str(e)
            return
        for g in plan.goals:  # accepted: every goal is a finite point
            assert math.isfinite(g.north_m) and math.isfinite(g.east_m)
            assert g.down_m is None or math.isfinite(g.down_m)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(1, 4), st.integers(0, 11), ODD), min_size=1, max_size=4),
       st.integers(0, 3), st.booleans())
def test_a_mutated_waypoints_file_loads_or_names_its_line(edits, drop_line, truncate):
    lines = [ln.split("\t") for ln in WAYPOINTS]
    for row, col, value in edits:
        if col < len(lines[row]):
            lines[row][col] = value
    text = "\n".join("\t".join(ln) for i, ln in enumerate(lines) if i != drop_line + 1 or not truncate)
    _load("m.waypoints", text[: len(text) * 2 // 3] if truncate else text)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(0, 1), st.sampled_from(["command", "frame", "params", "type", "p"]),
                          st.integers(0, 6), JSON_ODD), min_size=1, max_size=4))
def test_a_mutated_plan_file_loads_or_names_its_item(edits):
    data = json.loads(json.dumps(PLAN))
    for k, key, idx, value in edits:
        item = data["mission"]["items"][k]
        if key == "p":
            if isinstance(item.get("params"), list) and idx < len(item["params"]):
                item["params"][idx] = value
        else:
            item[key] = value
    _load("m.plan", json.dumps(data, allow_nan=True))


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(["m.plan", "m.waypoints"]))
def test_binary_garbage_as_a_mission_file_is_a_mission_error(data, name):
    _load(name, data)
