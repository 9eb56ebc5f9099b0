"""``systemd/companion.service`` checked by systemd's own tools: ``systemd-analyze verify`` (the unit
parses, every setting is known and valid, its executable exists) and ``systemd-analyze security``
(the exposure score stays at 2.5 "OK" or below)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from sandbox import unit_settings

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "companion.service"
MAX_EXPOSURE = 2.5

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed on this machine")


def _copy_for_here(tmp_path: Path, replace: dict[str, str] | None = None) -> Path:
    """The unit with ExecStart on this environment's ``companion`` (verify checks that it exists)."""
    text = UNIT.read_text().replace("/opt/companion/.venv/bin/companion", str(Path(sys.executable).parent / "companion"))
    for old, new in (replace or {}).items():
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / "companion.service"
    p.write_text(text)
    return p


def _verify(unit: Path) -> tuple[int, list[str]]:
    r = subprocess.run([ANALYZE, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    # verify also loads the units this one names (network-online.target ...): keep what is about ours
    ours = [line for line in (r.stdout + r.stderr).splitlines() if unit.name in line]
    return r.returncode, ours


@needs_analyze
def test_unit_verifies_without_a_warning(tmp_path):
    rc, lines = _verify(_copy_for_here(tmp_path))
    assert rc == 0 and lines == [], lines


@needs_analyze
def test_verify_catches_a_bad_setting_and_a_missing_executable(tmp_path):
    # the check above can fail: an invalid value and a missing executable are both reported
    rc, lines = _verify(_copy_for_here(tmp_path, {"ProtectSystem=strict": "ProtectSystem=stricter"}))
    assert any("stricter" in line for line in lines), lines
    (tmp_path / "b").mkdir()
    bad = _copy_for_here(tmp_path / "b")
    bad.write_text(bad.read_text().replace(str(Path(sys.executable).parent / "companion"), "/nonexistent/companion"))
    rc, lines = _verify(bad)
    assert rc != 0 and any("/nonexistent/companion" in line for line in lines), lines


def _exposure(unit: Path) -> tuple[float, str]:
    r = subprocess.run([ANALYZE, "security", "--offline=true", str(unit)], capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?) (\w+)", out)
    assert m, f"no exposure level in systemd-analyze security's output (rc {r.returncode}):\n{out[-2000:]}"
    return float(m.group(1)), m.group(2)


@needs_analyze
def test_security_exposure_is_ok(tmp_path):
    score, verdict = _exposure(_copy_for_here(tmp_path))
    print(f"systemd-analyze security: {score} {verdict}")
    assert score <= MAX_EXPOSURE, (score, verdict)
    assert verdict == "OK"


@needs_analyze
def test_security_score_sees_the_hardening(tmp_path):
    # the same tool rates the unit without its sandboxing as unsafe (the score is not constant)
    text = _copy_for_here(tmp_path).read_text()
    bare = "\n".join(line for line in text.splitlines()
                     if not re.match(r"(Protect|Private|Restrict|Capability|NoNew|SystemCall|Device|IPAddress|"
                                     r"LockPersonality|RemoveIPC|UMask|AmbientCap)", line))
    p = tmp_path / "bare" / "companion.service"
    p.parent.mkdir()
    p.write_text(bare)
    score, _ = _exposure(p)
    assert score > 8.0, score


def test_the_unit_keeps_what_the_daemon_needs():
    s = unit_settings(UNIT)
    # numba's JIT needs writable+executable memory (docs/systemd.md): never MemoryDenyWriteExecute
    assert s.get("MemoryDenyWriteExecute", ["no"])[-1] == "no"
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"] and "WatchdogSec" in s
    assert s["StateDirectory"] == ["companion"] and s["CacheDirectory"] == ["companion"]
    assert "NUMBA_CACHE_DIR=/var/cache/companion/numba" in s["Environment"]
    assert s["ProtectSystem"] == ["strict"] and s["DevicePolicy"] == ["closed"]
    allowed = {v.split()[0] for v in s["DeviceAllow"]}
    assert {"char-ttyTHS", "char-ttyUSB", "char-ttyACM", "char-video4linux", "char-usb_device"} <= allowed
