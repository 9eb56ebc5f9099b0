"""The shipped vehicle configuration loads through the daemon's loader, and the keys it marks MUST are
the ones docs/preflight.md tells an owner to set."""

from __future__ import annotations

import re
from pathlib import Path

from companion.config import Config, load_config

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "systemd" / "config.vehicle.example.yaml"


def must_keys(text: str) -> set[str]:
    """Dotted keys marked ``MUST`` in a YAML file: on the key's own line, or in the comment block right
    above it (a blank line ends a block, so the file's header does not count)."""
    out: set[str] = set()
    stack: list[tuple[int, str]] = []
    pending = False
    for line in text.splitlines():
        body = line.split("#", 1)[0].rstrip()
        comment = line.split("#", 1)[1] if "#" in line else ""
        if not line.strip():  # a blank line ends a comment block
            pending = False
            continue
        if not body.strip():
            pending = pending or "MUST" in comment
            continue
        m = re.match(r"^(\s*)([A-Za-z_][A-Za-z0-9_]*):", body)
        if m is None:
            continue
        indent, key = len(m.group(1)), m.group(2)
        while stack and stack[-1][0] >= indent:
            stack.pop()
        stack.append((indent, key))
        if pending or "MUST" in comment:
            out.add(".".join(k for _, k in stack))
        pending = False
    return out


def documented_keys() -> set[str]:
    doc = (ROOT / "docs" / "preflight.md").read_text()
    section = doc.split("Keys an owner must set:", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^- `([a-z_.]+)`", section, flags=re.M))


def test_the_vehicle_example_loads_and_is_a_vehicle():
    cfg = load_config(EXAMPLE)  # unknown keys and wrong types are rejected here
    assert cfg.mavlink.connection == "/dev/ttyTHS1,921600"
    assert cfg.camera.source == "opencv" and cfg.camera.calibration and cfg.camera.uri
    assert cfg.depth.backend == "onnx" and cfg.depth.model_path.endswith(".onnx")
    assert cfg.mavlink.speedup == 1.0
    # everything not in the file keeps the defaults
    assert cfg.planning == Config().planning and cfg.safety == Config().safety


def test_the_keys_an_owner_must_set_are_the_documented_ones():
    marked = must_keys(EXAMPLE.read_text())
    assert marked == documented_keys()
    assert {"mavlink.connection", "camera.calibration", "camera.position_body_m", "depth.model_path"} <= marked
    cfg = load_config(EXAMPLE)
    for key in marked:  # each names a real key of the configuration
        obj = cfg
        for part in key.split("."):
            assert hasattr(obj, part), key
            obj = getattr(obj, part)


def test_must_keys_parser():
    text = "# set every key marked MUST\n\na:\n  b: 1  # MUST: x\n  # MUST: the next\n  c: 2\n  d: 3\ne:\n  f: 1\n"
    assert must_keys(text) == {"a.b", "a.c"}
