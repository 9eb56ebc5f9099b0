"""The recording's channels, their JSON schemas, and plain-data encoding of the daemon's messages.

Every channel is JSON-encoded (``message_encoding: json``) with a ``jsonschema`` schema, so Foxglove
Studio (and any MCAP reader) opens a recording without protobuf. Where a Foxglove schema fits, the
channel uses it by name, with its field names (``timestamp {sec, nsec}``, base64 ``data``):
``foxglove.CompressedImage``, ``foxglove.RawImage`` (32FC1 depth), ``foxglove.PoseInFrame``,
``foxglove.PointCloud``, ``foxglove.Grid`` and ``foxglove.Log``. Messages may carry extra fields
(``stamp_s``: the daemon clock's exact stamp, which replay uses; Foxglove ignores them). The
daemon's own decisions use ``companion.*`` schemas.

Floats that JSON cannot carry (NaN, +-inf) are written as the strings ``"nan"``, ``"inf"``,
``"-inf"`` (Python's ``json`` would write bare ``NaN``, which other readers reject); :func:`decode`
turns them back, guided by the dataclass's type hints.
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import math
import types
import typing
from typing import Any

import numpy as np

from companion.errors import ContractError

# MCAP channel -> schema name
TOPICS: dict[str, str] = {
    "/camera/image": "foxglove.CompressedImage",  # every camera frame, with its capture stamp
    "/depth/input": "foxglove.RawImage",  # the network's relative inverse depth (or the oracle's metres) of each processed frame
    "/depth/metric": "foxglove.RawImage",  # the metric depth computed [m], at record.depth_map_hz
    "/pose/body": "foxglove.PoseInFrame",  # the EKF body pose at each processed frame's capture (NED)
    "/points/sparse": "foxglove.PointCloud",  # the metric points each processed frame was fitted with (camera frame)
    "/costmap": "foxglove.Grid",  # the costmap, at record.costmap_hz
    "/log": "foxglove.Log",  # gate decision changes (as sent by STATUSTEXT) and the daemon's warnings
    "/perception": "companion.PerceptionStep",  # one per processed frame: its inputs and the scale verdict
    "/mapping": "companion.MappingStep",  # one per depth map mapped (or refused): inputs, plan
    "/gate": "companion.GateTick",  # one per control tick: the gate's inputs and decision
    "/setpoint": "companion.Setpoint",  # what was sent to the autopilot
    "/mavlink": "companion.MavlinkFrame",  # every MAVLink frame received, raw
}
FOXGLOVE_SCHEMAS = sorted({s for s in TOPICS.values() if s.startswith("foxglove.")})
METADATA_NAME = "companion"  # the metadata record: config YAML, clock offset, version

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_B64 = {"type": "string", "contentEncoding": "base64"}
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                             "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {k: _NUM for k in "xyz"}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "properties": {k: _NUM for k in "xyzw"}}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_FIELD = {"type": "object", "title": "foxglove.PackedElementField",
          "properties": {"name": _STR, "offset": _INT, "type": _INT}}  # type: foxglove.NumericType (8 = FLOAT64)


def _obj(title: str, description: str, **props: Any) -> dict[str, Any]:
    return {"title": title, "description": description, "type": "object", "properties": props}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.CompressedImage": _obj("foxglove.CompressedImage", "A compressed image", timestamp=_TIME,
                                     frame_id=_STR, data=_B64, format=_STR),
    "foxglove.RawImage": _obj("foxglove.RawImage", "A raw image", timestamp=_TIME, frame_id=_STR, width=_INT,
                              height=_INT, encoding=_STR, step=_INT, data=_B64),
    "foxglove.PoseInFrame": _obj("foxglove.PoseInFrame", "A timestamped pose in a named frame", timestamp=_TIME,
                                 frame_id=_STR, pose=_POSE),
    "foxglove.PointCloud": _obj("foxglove.PointCloud", "A collection of N-dimensional points", timestamp=_TIME,
                                frame_id=_STR, pose=_POSE, point_stride=_INT,
                                fields={"type": "array", "items": _FIELD}, data=_B64),
    "foxglove.Grid": _obj("foxglove.Grid", "A 2D grid of data", timestamp=_TIME, frame_id=_STR, pose=_POSE,
                          column_count=_INT, cell_size={"type": "object", "properties": {"x": _NUM, "y": _NUM}},
                          row_stride=_INT, cell_stride=_INT, fields={"type": "array", "items": _FIELD}, data=_B64),
    "foxglove.Log": _obj("foxglove.Log", "A log message", timestamp=_TIME, level=_INT, message=_STR, name=_STR,
                         file=_STR, line=_INT),
    "companion.PerceptionStep": _obj("companion.PerceptionStep", "A processed frame: its inputs and scale verdict",
                                     stamp_s=_NUM),
    "companion.MappingStep": _obj("companion.MappingStep", "A depth map mapped (or refused) and the plan from it",
                                  stamp_s=_NUM),
    "companion.GateTick": _obj("companion.GateTick", "One control tick: the safety gate's inputs and decision",
                               stamp_s=_NUM),
    "companion.Setpoint": _obj("companion.Setpoint", "A setpoint or hold sent to the autopilot", stamp_s=_NUM),
    "companion.MavlinkFrame": _obj("companion.MavlinkFrame", "One MAVLink frame as received", stamp_s=_NUM, data=_B64),
}

NUMERIC_FLOAT32 = 7  # foxglove.NumericType
NUMERIC_FLOAT64 = 8
LOG_LEVELS = {"DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "CRITICAL": 5}


def foxglove_time(unix_s: float) -> dict[str, int]:
    ns = max(int(round(unix_s * 1e9)), 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def unb64(text: str) -> bytes:
    return base64.b64decode(text, validate=True)


def quat_xyzw(R: np.ndarray) -> dict[str, float]:
    """Rotation matrix -> unit quaternion (x, y, z, w), w >= 0 (Shepperd's method)."""
    m = np.asarray(R, dtype=np.float64)
    t = float(np.trace(m))
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-300))
        q = [0.0, 0.0, 0.0]
        q[i] = 0.25 * s
        q[j] = (m[j, i] + m[i, j]) / s
        q[k] = (m[k, i] + m[i, k]) / s
        w = (m[k, j] - m[j, k]) / s
        x, y, z = q
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    return {"x": x, "y": y, "z": z, "w": w}


def foxglove_pose(T: np.ndarray) -> dict[str, Any]:
    T = np.asarray(T, dtype=np.float64)
    return {"position": dict(zip("xyz", (float(v) for v in T[:3, 3]))), "orientation": quat_xyzw(T[:3, :3])}


# --------------------------------------------------------------------------------------------
# plain data <-> typed messages
# --------------------------------------------------------------------------------------------
def _float_out(v: float) -> float | str:
    return v if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))


def encode(obj: Any) -> Any:
    """JSON-ready plain data of a message: dataclasses as dicts, enums as their values, arrays as
    (nested) lists, tuples as lists, non-finite floats as strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: encode(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _float_out(float(obj))
    if isinstance(obj, np.ndarray):
        return encode(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [encode(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): encode(v) for k, v in obj.items()}
    if obj is None or isinstance(obj, str):
        return obj
    raise ContractError(f"cannot record a {type(obj).__name__}: {obj!r}")


def decode_float(v: Any, path: str = "value") -> float:
    if isinstance(v, str) and v in ("nan", "inf", "-inf"):
        return float(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ContractError(f"{path}: expected a number, got {v!r}")
    return float(v)


def decode(tp: Any, v: Any, path: str = "message") -> Any:
    """The typed value of plain data ``v`` for type ``tp`` (a dataclass, enum, tuple, float, ...);
    ContractError naming ``path`` when the data does not fit."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return decode(inner[0], v, path)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(v, dict):
            raise ContractError(f"{path}: expected an object for {tp.__name__}, got {type(v).__name__}")
        hints = typing.get_type_hints(tp)
        kw = {f.name: decode(hints[f.name], v[f.name], f"{path}.{f.name}")
              for f in dataclasses.fields(tp) if f.name in v}
        try:
            return tp(**kw)
        except TypeError as e:
            raise ContractError(f"{path}: {e}") from None
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(v)
        except ValueError:
            raise ContractError(f"{path}: {v!r} is no {tp.__name__}") from None
    if origin is tuple:
        if not isinstance(v, list):
            raise ContractError(f"{path}: expected a list, got {type(v).__name__}")
        if args and args[-1] is Ellipsis:
            return tuple(decode(args[0], x, f"{path}[{i}]") for i, x in enumerate(v))
        return tuple(decode(a, x, f"{path}[{i}]") for i, (a, x) in enumerate(zip(args, v)))
    if origin is dict:
        if not isinstance(v, dict):
            raise ContractError(f"{path}: expected an object, got {type(v).__name__}")
        vt = args[1] if args else Any
        return {k: decode(vt, x, f"{path}.{k}") for k, x in v.items()}
    if tp is float:
        return decode_float(v, path)
    if tp is int or tp is bool or tp is str:
        if not isinstance(v, tp) or (tp is int and isinstance(v, bool)):
            raise ContractError(f"{path}: expected {tp.__name__}, got {v!r}")
        return v
    return v
