"""Camera calibration files (YAML), as written by ``companion calibrate`` and read by camera sources.

Format (version 1); every key below is required unless marked optional, unknown keys are rejected::

    format: companion-camera-calibration
    version: 1
    model: pinhole            # pinhole with OpenCV radial-tangential distortion
    width: 640                # image size the calibration is valid for [px]
    height: 480
    fx: 525.0                 # focal lengths [px]
    fy: 525.0
    cx: 319.5                 # principal point [px], pixel centres at integer coordinates
    cy: 239.5
    distortion: [k1, k2, p1, p2, k3]   # OpenCV order, unitless
    rms_reprojection_px: 0.21 # optional: RMS reprojection error of the calibration [px]
    board: {cols: 9, rows: 6, square_m: 0.025}   # optional: inner corners and square size
    n_images: 14              # optional: images the board was found in
    created_utc: "2026-01-01T00:00:00Z"          # optional
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any

import yaml

from companion.errors import CameraError, ContractError
from companion.types import CameraIntrinsics

FORMAT = "companion-camera-calibration"
VERSION = 1
_REQUIRED = ("format", "version", "model", "width", "height", "fx", "fy", "cx", "cy", "distortion")
_OPTIONAL = ("rms_reprojection_px", "board", "n_images", "created_utc")
MAX_IMAGE_SIDE_PX = 16384  # larger is a corrupted file, not a camera


def calibration_to_dict(K: CameraIntrinsics, rms_reprojection_px: float | None = None,
                        board: dict[str, Any] | None = None, n_images: int | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "model": "pinhole", "width": int(K.width), "height": int(K.height),
        "fx": float(K.fx), "fy": float(K.fy), "cx": float(K.cx), "cy": float(K.cy),
        "distortion": [float(v) for v in K.distortion],
    }
    if rms_reprojection_px is not None:
        d["rms_reprojection_px"] = float(rms_reprojection_px)
    if board is not None:
        d["board"] = dict(board)
    if n_images is not None:
        d["n_images"] = int(n_images)
    d["created_utc"] = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return d


def write_calibration(path: str | Path, K: CameraIntrinsics, rms_reprojection_px: float | None = None,
                      board: dict[str, Any] | None = None, n_images: int | None = None) -> None:
    """Write ``K`` (and how it was obtained) to a calibration YAML file."""
    text = "# camera calibration written by `companion calibrate`\n" + yaml.safe_dump(
        calibration_to_dict(K, rms_reprojection_px, board, n_images), sort_keys=False
    )
    try:
        Path(path).write_text(text)
    except OSError as e:
        raise CameraError(f"cannot write calibration file {path}: {e}") from e


def _number(d: dict[str, Any], key: str, path: str) -> float:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CameraError(f"calibration file {path}: {key} must be a finite number, got {v!r}")
    return float(v)


def load_calibration(path: str | Path) -> CameraIntrinsics:
    """Read a calibration file. Raises :class:`CameraError` naming the problem when it is malformed."""
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise CameraError(f"cannot read calibration file {p}: {e}") from e
    except UnicodeDecodeError as e:
        raise CameraError(f"calibration file {p} is not UTF-8 text (byte {e.start}: {e.reason})") from e
    except yaml.YAMLError as e:
        raise CameraError(f"calibration file {p} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise CameraError(f"calibration file {p} must hold a mapping, got {type(data).__name__}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise CameraError(f"calibration file {p}: missing key(s) {missing}")
    unknown = sorted(set(data) - set(_REQUIRED) - set(_OPTIONAL))
    if unknown:
        raise CameraError(f"calibration file {p}: unknown key(s) {unknown}")
    if data["format"] != FORMAT:
        raise CameraError(f"calibration file {p}: format must be {FORMAT!r}, got {data['format']!r}")
    if data["version"] != VERSION:
        raise CameraError(f"calibration file {p}: version {data['version']!r} is not supported (expected {VERSION})")
    if data["model"] != "pinhole":
        raise CameraError(f"calibration file {p}: model must be 'pinhole', got {data['model']!r}")
    dist = data["distortion"]
    if not isinstance(dist, list) or len(dist) not in (4, 5, 8) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in dist
    ):
        raise CameraError(f"calibration file {p}: distortion must be a list of 4, 5 or 8 finite numbers, got {dist!r}")
    for key in ("width", "height"):
        if isinstance(data[key], bool) or not isinstance(data[key], int):
            raise CameraError(f"calibration file {p}: {key} must be an integer, got {data[key]!r}")
        if not 1 <= data[key] <= MAX_IMAGE_SIDE_PX:
            raise CameraError(f"calibration file {p}: {key} must be 1-{MAX_IMAGE_SIDE_PX} px, got {data[key]}")
    for key, side in (("cx", "width"), ("cy", "height")):
        c = _number(data, key, str(p))
        if not 0.0 <= c <= data[side]:
            raise CameraError(f"calibration file {p}: {key} {c:g} px lies outside the image (0-{data[side]} px)")
    try:
        return CameraIntrinsics(
            _number(data, "fx", str(p)), _number(data, "fy", str(p)), _number(data, "cx", str(p)),
            _number(data, "cy", str(p)), data["width"], data["height"], tuple(float(v) for v in dist),
        )
    except ContractError as e:
        raise CameraError(f"calibration file {p}: {e}") from e
