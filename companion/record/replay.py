"""``companion replay RECORDING [--from T] [--report DIR] [--json]``: rerun a recorded run's decisions.

Reruns perception (scale fit, filter, edge mask, scale checks), mapping (elevation map, costmap),
planning (A*) and the safety gate on the recorded inputs, on the recording's clock, with no
autopilot and no camera, through the same calls the daemon's stage threads make
(:func:`companion.stages.perceive`, :func:`companion.stages.map_and_plan`, ``SafetyGate.update``),
and reports where its decisions differ from the recorded ones.

What it feeds each stage is what that stage consumed in the run, event by event:

- perception, for exactly the frames the daemon's perception processed (a concurrent daemon skips
  frames while it is busy; each processed frame is recorded): the network's relative depth (its
  output is recorded, the network is not rerun), the frame's EKF pose and metric points (the
  odometry is not rerun), the vehicle state it read, and the costmap it saw (the one replay made
  from the same depth map);
- mapping, for each depth map the daemon's mapping took: replay's own depth map of that frame, the
  recorded position and goal, and the scale consensus it saw (replay's own, of the same frame);
- the gate, at every recorded control tick's stamp: the recorded vehicle state, stage health and
  VIO health, with replay's own scale consensus (of the frame the daemon's gate saw) and the
  ground under the vehicle from replay's own map.

The events run in the order they were recorded; one whose inputs come later in the file (threads
record a few microseconds apart) waits for them. Differences therefore come only from the stage
code and its configuration, or from inputs not recorded exactly (``record.input_depth: float16``).
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import math
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.errors import CompanionError, ConfigError
from companion.record.reader import RecordedMessage, RecordingError, RecordingReader
from companion.record.schemas import decode, decode_float, unb64

log = logging.getLogger(__name__)

EVENT_TOPICS = ("/perception", "/mapping", "/gate")
DATA_TOPICS = ("/depth/input", "/points/sparse")
KEEP_RECENT = 256  # depth maps / costmaps kept for later events that refer to them by stamp


@dataclass
class ReplayReport:
    files: list[str]
    from_s: float | None
    span_s: tuple[float, float] | None = None  # first and last replayed event [s, recording clock]
    frames: int = 0  # frames perception reran
    maps: int = 0  # depth maps mapping took (mapped or refused)
    ticks: int = 0  # gate ticks rerun
    verdict_differences: list[dict[str, Any]] = field(default_factory=list)
    mapping_differences: list[dict[str, Any]] = field(default_factory=list)
    gate_differences: list[dict[str, Any]] = field(default_factory=list)
    path_max_deviation_m: float = 0.0  # largest distance between a recorded and a replayed path
    scale_max_rel_difference: float = 0.0  # |replayed - recorded| / recorded scale used, largest
    gate_events: list[dict[str, Any]] = field(default_factory=list)  # recorded and replayed decision changes
    not_replayed: list[str] = field(default_factory=list)  # events whose inputs the recording lacks
    # ticks whose recorded decision only the ground the daemon's gate read explains (it read the map
    # between a mapping update and the costmap's publication), by stamp
    ground_reads_raced: list[float] = field(default_factory=list)
    truncated: str | None = None

    @property
    def identical(self) -> bool:
        return not (self.verdict_differences or self.mapping_differences or self.gate_differences)

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items()}
        d["identical"] = self.identical
        return d


def _points(d: dict[str, Any]) -> Any:
    from companion.record.recorder import POINT_FIELDS
    from companion.types import SparsePoints

    raw = np.frombuffer(unb64(d["data"]), dtype="<f8")
    stride = len(POINT_FIELDS)
    if raw.size % stride:
        raise RecordingError(f"/points/sparse at {d.get('stamp_s')}: {raw.size} values, not a multiple of {stride}")
    a = raw.reshape(-1, stride)
    return SparsePoints(float(d["stamp_s"]), a[:, 3:5].copy(), a[:, 5].copy(), a[:, 6].copy(), source=d.get("source", "recorded"))


def _image(d: dict[str, Any]) -> np.ndarray:
    dtype = {"32FC1": "<f4", "16FC1": "<f2"}.get(d["encoding"])
    if dtype is None:
        raise RecordingError(f"/depth/input at {d.get('stamp_s')}: unknown encoding {d['encoding']!r}")
    a = np.frombuffer(unb64(d["data"]), dtype=dtype)
    return a.reshape(int(d["height"]), int(d["width"])).astype(np.float32)


def _key(decision: Any) -> tuple[Any, ...]:
    """What a gate decision is compared by: its action, its descent flag and its reasons."""
    return decision.action, decision.allow_descent, tuple(decision.reasons)


def _path_deviation_m(a: Any, b: Any) -> float:
    """Symmetric largest distance between two paths' waypoints [m] (Hausdorff over the waypoints)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return 0.0 if len(a) == len(b) else math.inf
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


class Replay:
    """Reruns the stages on one recording's events as they stream in (bounded memory)."""

    def __init__(self, reader: RecordingReader, from_s: float | None = None) -> None:
        from companion.stages import build_stages

        self.reader = reader
        self.cfg = reader.config
        self.stages = build_stages(self.cfg, None)  # no network: its recorded output is the input
        self.from_s = from_s
        self.t0: float | None = None  # first event's stamp (``--from`` counts from it)
        self.report = ReplayReport([str(p) for p in reader.files], from_s)
        self.pending: list[RecordedMessage] = []
        self.points: dict[float, Any] = {}
        self.input_depth: dict[float, tuple[np.ndarray, str]] = {}
        self.consensus: dict[float, Any] = {}
        self.depth_maps: dict[float, Any] = {}
        self.costmaps: dict[float, Any] = {}
        self.mapped: set[float] = set()
        self.last_perception_s = -math.inf
        self.first_frame_s: float | None = None  # the first frame perception reruns
        self._zero_images: dict[tuple[int, int], np.ndarray] = {}

    # -- readiness -----------------------------------------------------------------------------------
    def _before_start(self, stamp: float | None) -> bool:
        return stamp is not None and self.start_s is not None and stamp < self.start_s

    def _gone(self, stamp: float) -> bool:
        """A frame's output that this replay will never have: before ``--from``, or older than the
        first frame it replays (a later file of a session, replayed alone); judged as missing."""
        return self._before_start(stamp) or (self.first_frame_s is not None and stamp < self.first_frame_s)

    @property
    def start_s(self) -> float | None:
        """Events stamped before this are skipped (``--from``; None: nothing is)."""
        if self.t0 is None or self.from_s is None:
            return None
        return self.t0 + self.from_s

    def _ready(self, m: RecordedMessage) -> bool:
        d = m.data
        if m.topic == "/perception":
            s = d["stamp_s"]
            c = d["costmap_stamp_s"]
            return (s in self.points and s in self.input_depth
                    and (c is None or c in self.costmaps or self._gone(c)))
        if m.topic == "/mapping":
            s, sc = d["stamp_s"], d["scale_stamp_s"]
            return s in self.depth_maps and (sc is None or sc in self.consensus or self._gone(sc))
        scale = d["inputs"].get("scale")
        sc = scale["stamp_s"] if scale else None
        mp = d["inputs"].get("map_stamp_s")
        return ((sc is None or sc in self.consensus or self._gone(sc) or sc <= self.last_perception_s)
                and (mp is None or mp in self.mapped or self._gone(mp)))

    def feed(self, m: RecordedMessage) -> None:
        d = m.data
        stamp = float(d.get("stamp_s", m.log_time_s))
        if self.t0 is None and m.topic in EVENT_TOPICS:
            self.t0 = stamp
        if self._before_start(stamp):
            return
        if m.topic == "/points/sparse":
            self.points[stamp] = _points(d)
        elif m.topic == "/depth/input":
            self.input_depth[stamp] = (_image(d), d.get("kind", "relative_inverse"))
        elif m.topic in EVENT_TOPICS:
            if m.topic == "/perception" and self.first_frame_s is None:
                self.first_frame_s = stamp
            self.pending.append(m)
        self._drain()

    def _drain(self) -> None:
        progressed = True
        while progressed:
            progressed = False
            seen: set[str] = set()
            for i, m in enumerate(self.pending):
                # events of one stage run in their recorded order: a later one never overtakes
                if m.topic not in seen and self._ready(m):
                    del self.pending[i]
                    self._run(m)
                    progressed = True
                    break
                seen.add(m.topic)

    def finish(self) -> ReplayReport:
        for m in self.pending:
            self.report.not_replayed.append(f"{m.topic} at {m.data.get('stamp_s')}: its inputs are not in the recording")
        self.pending.clear()
        self.report.truncated = self.reader.truncated
        return self.report

    # -- the stages ----------------------------------------------------------------------------------
    def _span(self, stamp: float) -> None:
        r = self.report
        r.span_s = (stamp, stamp) if r.span_s is None else (r.span_s[0], max(r.span_s[1], stamp))

    def _run(self, m: RecordedMessage) -> None:
        self._span(float(m.data["stamp_s"]))
        {"/perception": self._perception, "/mapping": self._mapping, "/gate": self._gate}[m.topic](m.data)

    def _perception(self, d: dict[str, Any]) -> None:
        from companion.stages import ORACLE_ATTACHMENT, PerceptionInputs, RangefinderReading, perceive
        from companion.types import CameraIntrinsics, Frame, RelativeDepth, ScaleConsensus

        stamp = float(d["stamp_s"])
        K = decode(CameraIntrinsics, d["intrinsics"], "intrinsics")
        shape = (K.height, K.width)
        img = self._zero_images.setdefault(shape, np.zeros(shape, np.uint8))  # perception never reads pixels
        arr, kind = self.input_depth.pop(stamp)
        attachments = {ORACLE_ATTACHMENT: arr} if kind == "oracle_m" else {}
        frame = Frame(stamp, int(d["frame_no"]), img, K, np.array(d["T_body_cam"], dtype=np.float64), "replay", attachments)
        rel = None if kind == "oracle_m" else RelativeDepth(stamp, arr, d["input_depth"])
        c = d["costmap_stamp_s"]
        vb = d.get("vio_baseline_m")  # absent in recordings from before the VIO-vs-EKF check ran
        inp = PerceptionInputs(
            frame, np.array(d["T_world_body"], dtype=np.float64), rel, self.points.pop(stamp),
            d["camera_height_on_ground_m"], bool(d["ekf_ok"]),
            decode(RangefinderReading | None, d["rangefinder"], "rangefinder"),
            decode(tuple[float, float, float] | None, d["home_ned_m"], "home_ned_m"),
            self.costmaps.get(c) if c is not None else None,
            None if vb is None else (np.array(vb[0], dtype=np.float64), np.array(vb[1], dtype=np.float64)))
        res = perceive(self.cfg, self.stages.estimator, inp)
        self.consensus[stamp] = res.consensus
        self._keep(self.depth_maps, stamp, res.depth)
        self.last_perception_s = stamp
        self.report.frames += 1
        rec = decode(ScaleConsensus, d["consensus"], "consensus")
        if rec.verdict is not res.consensus.verdict or rec.reasons != res.consensus.reasons:
            self.report.verdict_differences.append({
                "stamp_s": stamp, "frame_no": frame.frame_no,
                "recorded": {"verdict": rec.verdict.value, "reasons": list(rec.reasons)},
                "replayed": {"verdict": res.consensus.verdict.value, "reasons": list(res.consensus.reasons)}})
        s_rec, s_new = decode_float(d["scale_used"]), self.stages.estimator.status.scale_used
        if math.isfinite(s_rec) and math.isfinite(s_new) and s_rec != 0:
            self.report.scale_max_rel_difference = max(self.report.scale_max_rel_difference, abs(s_new - s_rec) / abs(s_rec))

    def _mapping(self, d: dict[str, Any]) -> None:
        from companion.stages import MappingInputs, map_and_plan

        stamp = float(d["stamp_s"])
        sc = d["scale_stamp_s"]
        inp = MappingInputs(self.depth_maps[stamp], decode(tuple[float, float, float], d["position_ned_m"], "position_ned_m"),
                            self.consensus.get(sc) if sc is not None else None,
                            decode(tuple[float, float] | None, d["goal_ne_m"], "goal_ne_m"), d["camera_height_on_ground_m"],
                            _fence(d.get("fence")))
        if d.get("map_restarted"):
            from companion.stages import build_mapper

            self.stages.mapper = build_mapper(self.cfg)
        res = map_and_plan(self.cfg, self.stages.mapper, self.stages.planner, inp)
        self.report.maps += 1
        if res.costmap is not None:
            self.mapped.add(stamp)
            self._keep(self.costmaps, stamp, res.costmap)
        diff: dict[str, Any] = {}
        if (res.costmap is not None) != bool(d["mapped"]):
            diff["mapped"] = {"recorded": bool(d["mapped"]), "replayed": res.costmap is not None}
        rec_path = d["path"]
        if (rec_path is None) != (res.path is None):
            diff["path"] = {"recorded": rec_path is not None, "replayed": res.path is not None,
                            "plan_error": {"recorded": d["plan_error"], "replayed": res.plan_error}}
        elif rec_path is not None and res.path is not None:
            dev = _path_deviation_m(rec_path["waypoints_ne_m"], res.path.waypoints_ne_m)
            self.report.path_max_deviation_m = max(self.report.path_max_deviation_m, dev)
        if diff:
            self.report.mapping_differences.append({"stamp_s": stamp, **diff})

    def _gate(self, d: dict[str, Any]) -> None:
        from companion.safety.gate import GateInputs
        from companion.types import GateDecision

        stamp = float(d["stamp_s"])
        x = decode(GateInputs, d["inputs"], "gate inputs")
        scale = self.consensus.get(x.scale.stamp_s) if x.scale is not None else None
        q = d["ground_query"]
        # the daemon reads the ground only from a map made since the last estimate jump (a costmap then)
        ground = self.stages.mapper.ground_below(*q) if q is not None and x.map_stamp_s is not None else None
        rec = decode(GateDecision, d["decision"], "gate decision")
        recorded_ground = x.ground_below
        x = replace(x, scale=scale, ground_below=ground)
        gate = self.stages.gate
        before = copy.deepcopy(gate) if ground != recorded_ground else None
        got = gate.update(x)
        if before is not None and _key(got) != _key(rec):
            # the daemon's gate reads the elevation map while the mapping thread updates it: between
            # a map update and the costmap's publication (the plan runs in between) a tick sees the
            # newer map under the older costmap's stamp, which replay cannot place. Where the ground
            # the daemon read explains the recorded decision, replay goes on from that
            alt = copy.deepcopy(before)
            if _key(alt.update(replace(x, ground_below=recorded_ground))) == _key(rec):
                self.stages.gate = gate = alt
                got = gate.decision
                self.report.ground_reads_raced.append(stamp)
        events = gate.pop_events()
        self.report.ticks += 1
        for ev in d["events"]:
            self.report.gate_events.append({"stamp_s": stamp, "recorded": ev["text"]})
        for ev in events:
            self.report.gate_events.append({"stamp_s": stamp, "replayed": ev.text})
        if _key(rec) != _key(got):
            self.report.gate_differences.append({
                "stamp_s": stamp,
                "recorded": {"action": rec.action.value, "allow_descent": rec.allow_descent, "reasons": list(rec.reasons)},
                "replayed": {"action": got.action.value, "allow_descent": got.allow_descent, "reasons": list(got.reasons)}})

    @staticmethod
    def _keep(store: dict[float, Any], stamp: float, value: Any) -> None:
        store[stamp] = value
        if len(store) > KEEP_RECENT:
            del store[min(store)]


def replay_recording(path: str | Path, from_s: float | None = None,
                     overrides: dict[str, Any] | None = None) -> ReplayReport:
    """Replay the recording at ``path`` (a file or a directory of one session's files), with its
    configuration changed by ``overrides`` (dotted key -> value) if given."""
    reader = RecordingReader(path, overrides)
    if reader.config.record.input_depth == "off":
        raise RecordingError(f"{reader.files[0]}: recorded with record.input_depth 'off': perception cannot be rerun")
    rp = Replay(reader, from_s)
    n = 0
    for m in reader.messages(EVENT_TOPICS + DATA_TOPICS):
        try:
            rp.feed(m)
        except (KeyError, TypeError, ValueError) as e:
            raise RecordingError(f"{m.topic} message at {m.log_time_s:.3f} s is malformed: {type(e).__name__}: {e}") from e
        n += 1
    if n == 0:
        raise RecordingError(f"{reader.files[0]}: no recorded events in it"
                             + (f" ({reader.truncated})" if reader.truncated else ""))
    return rp.finish()


def _print(r: ReplayReport) -> None:
    span = f"{r.span_s[0]:.2f}-{r.span_s[1]:.2f} s" if r.span_s else "nothing"
    print(f"replayed {span} of {', '.join(r.files)}: {r.frames} frames, {r.maps} depth maps, {r.ticks} gate ticks")
    if r.truncated:
        print(f"  the recording is truncated: {r.truncated}")
    print(f"  scale verdicts differ on {len(r.verdict_differences)} frames; largest scale difference "
          f"{100 * r.scale_max_rel_difference:.3g} %")
    print(f"  mapping differs on {len(r.mapping_differences)} depth maps; paths at most "
          f"{r.path_max_deviation_m:.3g} m apart")
    print(f"  gate decisions differ on {len(r.gate_differences)} of {r.ticks} ticks"
          + (f" ({len(r.ground_reads_raced)} more explained by the ground the daemon's gate read mid map update)"
             if r.ground_reads_raced else ""))
    for g in r.gate_differences[:10]:
        print(f"    {g['stamp_s']:.3f} s: recorded {g['recorded']['action']} {g['recorded']['reasons']}, "
              f"replayed {g['replayed']['action']} {g['replayed']['reasons']}")
    for v in r.verdict_differences[:5]:
        print(f"    frame {v['frame_no']} at {v['stamp_s']:.3f} s: recorded {v['recorded']}, replayed {v['replayed']}")
    if r.not_replayed:
        print(f"  {len(r.not_replayed)} events not replayed (their inputs are missing), first: {r.not_replayed[0]}")
    print("  IDENTICAL decisions" if r.identical else "  DECISIONS DIFFER")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion replay", description=__doc__.splitlines()[0].split(": ", 1)[-1])
    ap.add_argument("recording", help="an .mcap file of `companion run` (record.enabled), or its directory")
    ap.add_argument("--from", dest="from_s", type=float, default=None, metavar="T",
                    help="start T seconds after the recording's first event, the stages empty then (as a daemon "
                         "started at T: the scale filter and the map rebuild, so early decisions may differ)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="replay with this configuration key changed, e.g. safety.min_hold_s=1.0 (repeatable): "
                         "what the changed stages would have decided in the recorded situation")
    ap.add_argument("--report", type=Path, help="write replay.json (every difference, both sides) here")
    ap.add_argument("--json", action="store_true", help="print the report as JSON")
    ap.add_argument("--log-level", default="ERROR", help="the stages' own log (WARNING: the gate's decision changes)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.WARNING),
                        format="%(levelname).1s %(name)s: %(message)s", stream=sys.stderr)
    if args.from_s is not None and args.from_s < 0:
        print("companion replay: --from must be >= 0 s", file=sys.stderr)
        return 2
    try:
        overrides = {}
        for kv in args.set:
            key, sep, value = kv.partition("=")
            if not sep or not key:
                raise ConfigError(f"--set needs KEY=VALUE, got {kv!r}")
            overrides[key] = yaml.safe_load(value)
        r = replay_recording(args.recording, args.from_s, overrides)
    except CompanionError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    if args.report is not None:
        args.report.mkdir(parents=True, exist_ok=True)
        (args.report / "replay.json").write_text(json.dumps(r.as_dict(), indent=1))
    if args.json:
        print(json.dumps(r.as_dict(), indent=1))
    else:
        _print(r)
    return 0 if r.identical else 1


def _fence(d: Any) -> Any:
    """The recorded geofence (None: none, or a recording made before fences were recorded)."""
    if d is None:
        return None
    from mission.fence import Fence

    try:
        return Fence(tuple(np.asarray(p, dtype=np.float64) for p in d["inclusion_polygons"]),
                     tuple(np.asarray(p, dtype=np.float64) for p in d["exclusion_polygons"]),
                     tuple(tuple(float(v) for v in c) for c in d["inclusion_circles"]),  # type: ignore[misc]
                     tuple(tuple(float(v) for v in c) for c in d["exclusion_circles"]))  # type: ignore[misc]
    except (KeyError, TypeError, ValueError) as e:
        raise RecordingError(f"/mapping fence is malformed: {e}") from e
