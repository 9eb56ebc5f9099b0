"""A recorded simulated mission, replayed: the real daemon (``companion run`` with ``record.enabled``)
drives the simulated rover, the depth network's emulator jumps in scale mid-mission (the gate must
hold on it), and the daemon is SIGKILLed mid-run. The recording must read back with mcap's own reader
to within 2 s of the kill, name Foxglove's schemas, and ``companion replay`` must find the same
decisions: exactly the same gate action, descent flag and reasons at every recorded control tick
(replay runs at the ticks' own stamps, so the tolerance is zero, not one control period; a tick
whose decision only the ground the daemon's gate read mid map update explains is counted apart,
at most 1 % of them), the same scale verdicts, and the same paths (within 1 mm)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.record.schemas import FOXGLOVE_SCHEMAS
from sitl.harness.mission import MissionSpec, run_mission

pytestmark = pytest.mark.timeout(300)

FAULT_S = 3.0  # seconds after the rover first moved at which the emulator's scale jumps
KILL_S = 10.0  # seconds after the rover first moved at which the daemon is SIGKILLed (mid-way on an idle
# machine, whose rover reaches an 18 m goal about 12 s after it moved; a loaded one's later still)


@pytest.fixture(scope="module")
def killed_mission(tmp_path_factory):
    d = tmp_path_factory.mktemp("recorded")
    spec = MissionSpec(vehicle="rover", difficulty="easy", seed=1, max_goal_distance_m=30.0, timeout_s=120.0,
                       record=True, faults=[{"after_motion_s": FAULT_S, "emulator_jump": {"scale_factor": 1.7, "shift_rel": 0.0}},
                                            {"after_motion_s": KILL_S, "kill_daemon": True}])
    res = run_mission(spec, d, progress=False)
    return d, res


@pytest.fixture(scope="module")
def replayed(killed_mission):
    from companion.record.replay import replay_recording

    return replay_recording(killed_mission[0] / "recording")


def test_recording_of_a_killed_daemon_reads_back_to_within_two_seconds_of_the_kill(killed_mission):
    from mcap.reader import NonSeekingReader

    d, res = killed_mission
    assert res["daemon_killed_at_s"] is not None and res["daemon_exit_code"] == -9, res["outcome"]
    files = sorted((d / "recording").glob("companion-*.mcap"))
    assert files
    schemas, last_ns, topics = set(), 0, set()
    with open(files[-1], "rb") as f:
        try:
            for schema, channel, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                schemas.add(schema.name)
                topics.add(channel.topic)
                last_ns = max(last_ns, msg.log_time)
        except Exception as e:  # noqa: BLE001 - a file cut by the kill ends inside a record, or just after one
            print(f"the killed file ends in a partial record: {type(e).__name__}: {e}")
    assert set(FOXGLOVE_SCHEMAS) <= schemas, schemas
    assert {"/camera/image", "/depth/input", "/perception", "/mapping", "/gate", "/setpoint", "/mavlink"} <= topics
    from companion.record.reader import RecordingReader

    offset = RecordingReader(files[-1]).clock_offset_s
    last_s = last_ns * 1e-9 - offset  # the daemon's clock, as the harness read it at the kill
    assert res["daemon_killed_at_s"] - 2.0 <= last_s <= res["daemon_killed_at_s"], (last_s, res["daemon_killed_at_s"])


def test_replay_of_the_recorded_scale_failure_makes_the_same_decisions(killed_mission, replayed):
    d, _ = killed_mission
    r = replayed
    assert r.ticks > 100 and r.frames > 30 and r.maps > 20, r.as_dict()
    recorded = [(e["stamp_s"], e["recorded"]) for e in r.gate_events if "recorded" in e]
    replayed = [(e["stamp_s"], e["replayed"]) for e in r.gate_events if "replayed" in e]
    # the fault did what the mission test says it does: the gate held on the scale
    from companion.record.reader import RecordingReader

    ticks = [m.data["decision"] for m in RecordingReader(d / "recording").messages(("/gate",))]
    assert any(t["action"] == "hold" and any("scale" in x for x in t["reasons"]) for t in ticks), recorded
    assert replayed == recorded
    assert r.gate_differences == [] and r.verdict_differences == [] and r.mapping_differences == [], r.as_dict()
    assert r.path_max_deviation_m <= 1e-3
    # the daemon's own race (its gate reading the map mid update), told apart by the ground it read
    assert len(r.ground_reads_raced) <= 0.01 * r.ticks, r.ground_reads_raced
    # at most the last few events, waiting for inputs the kill cut off
    assert len(r.not_replayed) <= 3, r.not_replayed



def test_replay_with_a_changed_configuration_finds_the_decisions_it_changes(killed_mission):
    """Replay reruns the stages, it does not copy the recorded decisions: a gate that calls the link
    silent after 10 ms (heartbeats come once a second), and a fit that also estimates the shift,
    decide otherwise."""
    from companion.record.replay import replay_recording

    d, _ = killed_mission
    r = replay_recording(d / "recording", overrides={"safety.link_max_silence_s": 0.01, "depth.fit.mode": "scale_shift"})
    silent = [g for g in r.gate_differences if any(x.startswith("link silent") for x in g["replayed"]["reasons"])
              and not any(x.startswith("link silent") for x in g["recorded"]["reasons"])]
    assert len(silent) > 0.1 * r.ticks, r.gate_differences[:5]  # (a hold keeps the reasons it began with a while)
    assert all(g["replayed"]["action"] == "hold" for g in silent)
    assert r.scale_max_rel_difference > 1e-3


def test_replay_command_of_a_recording_cut_mid_file_replays_what_is_complete(killed_mission, tmp_path):
    d, _ = killed_mission
    f = sorted((d / "recording").glob("companion-*.mcap"))[0]
    data = f.read_bytes()
    cut = tmp_path / "companion-cut-000.mcap"
    cut.write_bytes(data[: len(data) // 3])
    out = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(cut), "--json",
                          "--report", str(tmp_path / "report")], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    rep = json.loads((tmp_path / "report" / "replay.json").read_text())
    assert rep == json.loads(out.stdout)
    assert rep["truncated"] is not None and "ends inside a record" in rep["truncated"]
    assert rep["identical"] and rep["ticks"] > 20, rep


def test_replay_from_a_later_time_starts_there_with_empty_stages(killed_mission, replayed):
    from companion.record.replay import replay_recording

    d, _ = killed_mission
    full = replayed
    half_s = 0.5 * (full.span_s[1] - full.span_s[0])  # seconds into the recording
    late = replay_recording(d / "recording", from_s=half_s)
    assert late.span_s[0] >= full.span_s[0] + half_s and late.span_s[1] == full.span_s[1]
    assert 0 < late.ticks < full.ticks and 0 < late.frames < full.frames
