"""Malformed calibration files: whatever the file holds, loading it gives a CameraError naming the
problem, or intrinsics a camera could have (finite, principal point inside a plausible image)."""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.errors import CameraError
from companion.io.calibration import MAX_IMAGE_SIDE_PX, calibration_to_dict, load_calibration
from companion.types import CameraIntrinsics

GOOD: dict[str, Any] = calibration_to_dict(CameraIntrinsics(525.0, 525.0, 319.5, 239.5, 640, 480,
                                                            (0.01, -0.02, 0.0, 0.0, 0.0)))
KEYS = ["format", "version", "model", "width", "height", "fx", "fy", "cx", "cy", "distortion", "n_images"]
VALUES = st.one_of(
    st.sampled_from([math.nan, math.inf, -1, 0, 10**12, 1e300, "", None, True, [], [math.nan] * 5, [1, 2, 3],
                     {"a": 1}, "pinhole", 2]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(2**40), max_value=2**40),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(KEYS), st.one_of(VALUES, st.just("<delete>"))), min_size=1, max_size=3))
def test_a_mutated_calibration_loads_as_a_possible_camera_or_names_its_problem(tmp_path_factory, mutations):
    data = copy.deepcopy(GOOD)
    for key, value in mutations:
        if value == "<delete>":
            data.pop(key, None)
        else:
            data[key] = value
    p = tmp_path_factory.mktemp("cal") / "calibration.yaml"
    p.write_text(yaml.safe_dump(data))
    try:
        K = load_calibration(p)
    except CameraError as e:
        assert str(p) in str(e)
        return
    assert all(math.isfinite(v) for v in (K.fx, K.fy, K.cx, K.cy, *K.distortion))
    assert 1 <= K.width <= MAX_IMAGE_SIDE_PX and 1 <= K.height <= MAX_IMAGE_SIDE_PX
    assert 0 <= K.cx <= K.width and 0 <= K.cy <= K.height


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_as_a_calibration_file_give_a_camera_error(tmp_path_factory, blob):
    p = tmp_path_factory.mktemp("cal") / "calibration.yaml"
    p.write_bytes(blob)
    with pytest.raises(CameraError):
        load_calibration(p)


@pytest.mark.parametrize("key, value, message", [
    ("fx", math.nan, "fx must be a finite number"),
    ("distortion", [0.0, math.inf, 0.0, 0.0, 0.0], "distortion must be a list of 4, 5 or 8 finite numbers"),
    ("width", 10**9, "width must be 1-16384 px"),
    ("cx", 1000.0, "cx 1000 px lies outside the image"),
])
def test_impossible_values_are_named(tmp_path, key, value, message):
    data = dict(GOOD, **{key: value})
    p = tmp_path / "calibration.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(CameraError, match=message):
        load_calibration(p)
