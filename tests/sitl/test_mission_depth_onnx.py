"""A mission with the daemon's own depth network (``depth onnx``): what the harness refuses up front."""

from __future__ import annotations

import pytest

from companion.errors import ConfigError
from sitl.harness.mission import MissionSpec, daemon_config, run_mission


def test_an_emulator_fault_is_refused_when_the_daemon_runs_its_network(tmp_path):
    spec = MissionSpec(depth="onnx", faults=[{"at_s": 5, "emulator_jump": {"scale_factor": 1.6}}])
    with pytest.raises(ConfigError, match="emulator_jump fault needs depth 'emulator'"):
        run_mission(spec, tmp_path, progress=False)
    assert not any(tmp_path.iterdir())  # refused before anything started


def test_the_daemon_is_configured_for_the_shipped_network():
    cfg = daemon_config(MissionSpec(depth="onnx"), 5760, 5600)
    assert cfg.depth.backend == "onnx" and cfg.depth.model_path == ""  # "": the shipped model
