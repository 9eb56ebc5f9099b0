"""Malformed configuration files: whatever the bytes, the loader says what is wrong as a ConfigError
naming the key (or the file), and the command line exits 2 without a traceback."""

from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import Config, dump_config, from_dict, load_config
from companion.errors import ConfigError

DEFAULTS: dict[str, Any] = yaml.safe_load(dump_config(Config()))


def _leaf_paths(d: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    if isinstance(d, dict):
        return [p for k, v in d.items() for p in _leaf_paths(v, prefix + (k,))]
    return [prefix]


LEAVES = _leaf_paths(DEFAULTS)

# values a careless or corrupted file puts where a leaf belongs
BAD_VALUES = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, -1, -1e9, 0, 1e308, 10**30, "", "fast", None, True,
                     [], [1, 2], {"x": 1}, "1e3", b"\x00\xff".decode("latin-1")]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.text(max_size=8),
)


def _set(d: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(LEAVES), BAD_VALUES), min_size=1, max_size=4))
def test_a_mutated_config_loads_or_gets_a_config_error_naming_a_mutated_key(mutations):
    data = copy.deepcopy(DEFAULTS)
    for path, value in mutations:
        _set(data, path, value)
    try:
        cfg = from_dict(Config, data)
    except ConfigError as e:
        # the message names an offending key (its dotted path, or its name in its section's check)
        assert any(p[-1] in str(e) for p, _ in mutations), (str(e), mutations)
        return
    # accepted: every float it holds is finite (NaN and inf never reach a stage)
    for path in LEAVES:
        v: Any = cfg
        for k in path:
            v = getattr(v, k)
        if isinstance(v, float):
            assert math.isfinite(v), (path, v)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_as_a_config_file_load_or_get_a_config_error(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("cfg") / "c.yaml"
    p.write_bytes(blob)
    try:
        load_config(p)
    except ConfigError:
        pass


def test_nan_and_infinity_are_refused_with_the_key_named():
    with pytest.raises(ConfigError, match=r"config.mapping.resolution_m: must be a finite number, got nan"):
        from_dict(Config, {"mapping": {"resolution_m": math.nan}})
    with pytest.raises(ConfigError, match=r"config.vehicle.max_speed_m_s: must be a finite number, got inf"):
        from_dict(Config, {"vehicle": {"max_speed_m_s": math.inf}})


def test_an_exponent_without_a_dot_is_explained(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mavlink:\n  clock_rate_tol: 2e-2\n")  # YAML 1.1 reads this as text
    with pytest.raises(ConfigError, match=r"mavlink.clock_rate_tol: .*YAML needs a dot: write 2.0e-2"):
        load_config(p)


def test_a_binary_file_is_named_as_not_text(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_bytes(b"\x00\x01\xff\xfe garbage")
    with pytest.raises(ConfigError, match="is not UTF-8 text"):
        load_config(p)


@pytest.mark.parametrize("command", [["config", "--file"], ["run", "--config"]])
@pytest.mark.parametrize("content", [b"\x00\x01\xff\xfe", b"mapping:\n  resolution_m: .nan\n", b"- 1\n- 2\n",
                                     b"vehicle: [unclosed\n"])
def test_the_command_line_exits_2_with_one_clear_line_and_no_traceback(tmp_path, command, content):
    p: Path = tmp_path / "c.yaml"
    p.write_bytes(content)
    r = subprocess.run([sys.executable, "-m", "companion.cli", *command, str(p)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    assert str(p.name) in r.stderr, r.stderr


@pytest.mark.parametrize("value", [-1, 0, -1e9, 1e308, 10**30, "x", [], True, None, math.nan])
def test_every_key_set_to_a_bad_value_loads_or_gets_an_error_naming_that_key(value):
    """The whole sweep (each key of the shipped configuration in turn), deterministic: what the random
    mutations above sample."""
    unnamed = []
    for path in LEAVES:
        data = copy.deepcopy(DEFAULTS)
        _set(data, path, value)
        try:
            from_dict(Config, data)
        except ConfigError as e:
            if path[-1] not in str(e):
                unnamed.append((".".join(path), str(e)))
    assert not unnamed, unnamed
