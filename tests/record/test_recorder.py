"""The MCAP recorder on its own: numbered files, rotation, the oldest deleted, the disk floor, what
Foxglove's schemas carry, and `companion replay` refusing what is no recording (exit 2)."""

from __future__ import annotations

import base64
import json
import logging
import math
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.config import Config, dump_config, load_config
from companion.errors import ConfigError
from companion.record.config import RecordConfig
from companion.record.reader import RecordingError, RecordingReader
from companion.record.recorder import Recorder
from companion.record.schemas import FOXGLOVE_SCHEMAS, decode, encode
from companion.safety.gate import GateInputs
from companion.types import CameraIntrinsics, CheckResult, Frame, ScaleCheck, ScaleConsensus, Verdict


def _mcap_messages(path: Path):
    """(schema name, topic, data) of every message, through the mcap package's own reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(s.name, c.topic, json.loads(m.data)) for s, c, m in make_reader(f).iter_messages()]


def test_recorder_rotates_into_numbered_files_and_keeps_only_the_newest(tmp_path):
    cfg = RecordConfig(enabled=True, directory=str(tmp_path), max_file_mb=0.05, flush_period_s=0.05,
                       max_files=3, min_free_mb=0.0)
    rec = Recorder(cfg, "vehicle: {}\n")
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, 1500, dtype=np.uint8).tobytes() for _ in range(400)]
    for i, fr in enumerate(frames):  # about 0.8 MB of incompressible "MAVLink" over 0.8 s
        rec.mavlink(fr, float(i))
        time.sleep(0.002)
    rec.close()
    names = sorted(p.name for p in tmp_path.glob("*.mcap"))
    assert len(rec.files) > 3, rec.summary()  # it rotated more often than it keeps
    assert names == [p.name for p in rec.files[-3:]]  # the oldest deleted, the newest three kept
    assert [int(n.rsplit("-", 1)[1].split(".")[0]) for n in names] == [len(rec.files) - 3, len(rec.files) - 2,
                                                                       len(rec.files) - 1]
    # each file is complete in itself: its own configuration, and the frames in order
    stamps = []
    for n in names:
        msgs = _mcap_messages(tmp_path / n)
        assert {t for _, t, _ in msgs} == {"/mavlink"}
        stamps += [d["stamp_s"] for _, _, d in msgs]
        assert RecordingReader(tmp_path / n).config.record == RecordConfig()
    assert stamps == sorted(stamps) and stamps[-1] == 399.0


def test_recorder_below_the_disk_floor_records_nothing_and_says_why(tmp_path, caplog):
    cfg = RecordConfig(enabled=True, directory=str(tmp_path), min_free_mb=1e12)  # an exabyte free: never
    with caplog.at_level(logging.WARNING, logger="companion.record.recorder"):
        rec = Recorder(cfg, "")
    assert not rec.active
    assert any("record.min_free_mb" in r.getMessage() for r in caplog.records)
    rec.mavlink(b"\xfd\x00", 0.0)  # the daemon's calls go on, recording nothing
    rec.close()
    assert list(tmp_path.iterdir()) == []


def test_recorded_messages_carry_foxglove_schemas_and_decode_back(tmp_path):
    from companion.stages import PerceptionInputs, PerceptionResult
    from companion.types import DepthMap, RelativeDepth, SparsePoints

    cfg = RecordConfig(enabled=True, directory=str(tmp_path), min_free_mb=0.0)
    rec = Recorder(cfg, "")
    K = CameraIntrinsics.from_fov(64, 48, 90.0)
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=2).astype(np.uint8)  # smooth: JPEG keeps it close
    frame = Frame(12.5, 7, img, K, np.eye(4), "test")
    rec.frame(frame)
    rel = RelativeDepth(12.5, np.linspace(0.1, 1.0, 64 * 48, dtype=np.float32).reshape(48, 64), "emulator")
    pts = SparsePoints(12.5, np.array([[K.cx, K.cy], [10.5, 40.25]]), np.array([3.0, 5.5]), np.array([0.1, 0.2]), "ekf")
    T_wb = np.eye(4)
    T_wb[:3, 3] = (1.0, 2.0, -0.5)
    inp = PerceptionInputs(frame, T_wb, rel, pts, 0.5, True, None, None, None)
    dm = DepthMap(12.5, np.full((48, 64), 4.0, np.float32), np.full((48, 64), 0.1, np.float32),
                  np.ones((48, 64), bool), K, T_wb, "test")
    cons = ScaleConsensus(12.5, Verdict.FAILED, (), ("scale jump",))
    rec.perception(inp, PerceptionResult(dm, cons, {}), True, None, None)
    rec.close()
    msgs = _mcap_messages(rec.files[0])
    by_topic = {t: (s, d) for s, t, d in msgs}
    assert set(FOXGLOVE_SCHEMAS) >= {by_topic[t][0] for t in ("/camera/image", "/depth/input", "/pose/body",
                                                               "/points/sparse", "/depth/metric")}
    s, d = by_topic["/camera/image"]
    assert s == "foxglove.CompressedImage" and d["format"] == "jpeg" and d["stamp_s"] == 12.5
    back = cv2.imdecode(np.frombuffer(base64.b64decode(d["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == img.shape and np.abs(back.astype(int) - img).mean() < 3.0
    s, d = by_topic["/depth/input"]
    assert s == "foxglove.RawImage" and d["encoding"] == "32FC1" and d["step"] == 64 * 4
    assert np.array_equal(np.frombuffer(base64.b64decode(d["data"]), "<f4").reshape(48, 64), rel.inv_depth)
    s, d = by_topic["/pose/body"]
    assert d["pose"]["position"] == {"x": 1.0, "y": 2.0, "z": -0.5} and d["pose"]["orientation"]["w"] == 1.0
    s, d = by_topic["/points/sparse"]
    a = np.frombuffer(base64.b64decode(d["data"]), "<f8").reshape(-1, d["point_stride"] // 8)
    assert [f["name"] for f in d["fields"]][:3] == ["x", "y", "z"]
    assert np.array_equal(a[:, 3:5], pts.uv_px) and np.array_equal(a[:, 6], pts.sigma_m)
    assert np.allclose(a[0, :3], [0.0, 0.0, 3.0])  # the principal point's ray, 3 m ahead
    assert by_topic["/perception"][1]["consensus"]["verdict"] == "failed"


def test_gate_inputs_survive_the_round_trip_with_non_finite_values():
    x = GateInputs(stamp_s=3.25, scale=ScaleConsensus(3.0, Verdict.DEGRADED, (
        ScaleCheck("ground_plane", CheckResult.DISAGREE, "off", {"ratio": math.inf, "h": math.nan}),), ("r",)),
        depth_stamp_s=None, position_ned_m=(1.0, -2.0, 0.5), faults=("camera: stalled",), mode="GUIDED")
    text = json.dumps(encode(x))
    assert "NaN" not in text and "Infinity" not in text  # strict JSON for other readers
    y = decode(GateInputs, json.loads(text))
    assert y.scale.checks[0].values["ratio"] == math.inf and math.isnan(y.scale.checks[0].values["h"])
    assert (y.stamp_s, y.position_ned_m, y.faults, y.scale.verdict, y.mode) == (3.25, (1.0, -2.0, 0.5),
                                                                                ("camera: stalled",), Verdict.DEGRADED, "GUIDED")


def test_record_config_is_validated_with_the_key_named(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("record:\n  jpeg_quality: 0\n")
    with pytest.raises(ConfigError, match=r"record.*jpeg_quality must be 1\.\.100"):
        load_config(p)
    p.write_text("record:\n  image_format: bmp\n")
    with pytest.raises(ConfigError, match=r"record\.image_format"):
        load_config(p)


def _replay_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", "replay", *args], capture_output=True, text=True,
                          timeout=60)


def test_replay_of_garbage_or_a_cut_header_is_a_clear_error_exit_2(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not an mcap file at all" * 10)
    r = _replay_cli(str(garbage))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and "Traceback" not in r.stderr, r.stderr
    # a real recording cut inside its header records, before the configuration
    rec = Recorder(RecordConfig(enabled=True, directory=str(tmp_path / "rec"), min_free_mb=0.0), dump_config(Config()))
    rec.mavlink(b"\xfd" * 20, 1.0)
    rec.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.files[0].read_bytes()[:40])
    r = _replay_cli(str(cut))
    assert r.returncode == 2 and "metadata" in r.stderr and "Traceback" not in r.stderr, r.stderr
    # a recording with no stage events in it (the daemon never processed a frame)
    r = _replay_cli(str(rec.files[0]))
    assert r.returncode == 2 and "no recorded events" in r.stderr, r.stderr
    r = _replay_cli(str(rec.files[0]), "--set", "safety.min_hold_secs=1")
    assert r.returncode == 2 and "no key 'min_hold_secs' in safety" in r.stderr, r.stderr
    r = _replay_cli(str(rec.files[0]), "--set", "safety.min_hold_s=soon")
    assert r.returncode == 2 and "min_hold_s: must be a number" in r.stderr, r.stderr
    r = _replay_cli(str(tmp_path / "missing"))
    assert r.returncode == 2 and "no such recording" in r.stderr
    with pytest.raises(RecordingError, match="no companion-"):
        RecordingReader(tmp_path)  # a directory without recordings
