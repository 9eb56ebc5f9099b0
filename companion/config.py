"""Typed, validated configuration.

Each stage owns a small dataclass in its own package (``companion/<stage>/config.py``); this module
composes them into :class:`Config`, loads YAML into it (unknown keys and wrong types rejected with the
dotted path of the offending key) and dumps the whole effective configuration for the start-up log.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from companion.errors import ConfigError
from companion.io.config import CameraConfig, MavlinkConfig
from companion.mapping.config import MappingConfig
from companion.perception.config import DepthConfig
from companion.planning.config import PlanningConfig
from companion.preflight.config import PreflightConfig
from companion.record.config import RecordConfig
from companion.safety.config import SafetyConfig
from companion.vehicle import VehicleConfig
from companion.vio.config import VioConfig
from mission.config import MissionConfig

T = TypeVar("T")


@dataclasses.dataclass
class Config:
    """The daemon's whole configuration; every section has defaults."""

    vehicle: VehicleConfig = dataclasses.field(default_factory=VehicleConfig)
    mavlink: MavlinkConfig = dataclasses.field(default_factory=MavlinkConfig)
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    depth: DepthConfig = dataclasses.field(default_factory=DepthConfig)
    vio: VioConfig = dataclasses.field(default_factory=VioConfig)
    mapping: MappingConfig = dataclasses.field(default_factory=MappingConfig)
    planning: PlanningConfig = dataclasses.field(default_factory=PlanningConfig)
    safety: SafetyConfig = dataclasses.field(default_factory=SafetyConfig)
    preflight: PreflightConfig = dataclasses.field(default_factory=PreflightConfig)
    record: RecordConfig = dataclasses.field(default_factory=RecordConfig)
    mission: MissionConfig = dataclasses.field(default_factory=MissionConfig)


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, path)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{path}: {value!r} matches none of {tp}: {'; '.join(errors)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{path}: must be one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return from_dict(tp, value, path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{path}: must be one of {[m.value for m in tp]}, got {value!r}") from None
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: must be a list, got {type(value).__name__} {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{path}: must have {len(args)} items, got {len(value)}")
            return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
        inner = args[0] if args else Any
        out = [_convert(inner, v, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a mapping, got {type(value).__name__}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: must be true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and _looks_like_float(value):
            # YAML 1.1 reads 1e-3 (no dot) as text
            raise ConfigError(f"{path}: must be a number, got the text {value!r} (YAML needs a dot: write "
                              f"{value.lower().replace('e', '.0e', 1)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: must be an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported config type {tp}")


def _looks_like_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return "e" in text.lower() and "." not in text


def from_dict(cls: type[T], data: Any, path: str = "config") -> T:
    """Build dataclass ``cls`` from a mapping, rejecting unknown keys and wrong types.

    Missing keys take the dataclass defaults. After construction the dataclass's own
    ``validate()`` (if it has one) is called and its ``ValueError`` becomes a :class:`ConfigError`.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must be a mapping, got {type(data).__name__} {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}") for k, v in data.items()}
    try:
        obj = cls(**kwargs)
        validate = getattr(obj, "validate", None)
        if callable(validate):
            validate()
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{path}: {e}") from e
    return obj


def load_config(path: str | Path | None) -> Config:
    """Load the YAML file at ``path`` (None: all defaults)."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {e.start}: {e.reason})") from e
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from e
    return from_dict(Config, data, path=str(p))


def to_dict(obj: Any) -> Any:
    """Plain-data view of a config (enums as values, tuples as lists) for dumping."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


EXAMPLE_HEADER = """# Example configuration of the companion daemon (every key shown with its default: the
# simulator's TCP link and camera). For a vehicle start from systemd/config.vehicle.example.yaml,
# which names the keys an owner must set, and check it with `companion preflight --config FILE`.
# Units are in the key names; unknown keys are rejected at start-up.
# Regenerate with: companion config --example > systemd/config.example.yaml
"""


def main(argv: list[str]) -> int:
    """``companion config [--file FILE] [--example]``: print the effective configuration as YAML."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="companion config", description="print the effective configuration")
    ap.add_argument("--file", help="YAML file to load (default: all defaults)")
    ap.add_argument("--example", action="store_true", help="the commented example file (defaults)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.file)
    except ConfigError as e:
        print(f"companion config: {e}", file=sys.stderr)
        return 2
    print((EXAMPLE_HEADER if args.example else "") + dump_config(cfg), end="")
    return 0
