"""The ONNX depth runner's input/output contract, end to end with real onnxruntime sessions on tiny models."""

from __future__ import annotations

import logging

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from companion.errors import ModelError
from companion.io.onnx_model import OnnxDepthModel
from companion.perception.model import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, postprocess, preprocess

HW = (28, 42)


def _save(tmp_path, name, inputs, outputs, nodes, inits=()):
    graph = helper.make_graph(nodes, name, inputs, outputs, initializer=list(inits))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    p = tmp_path / f"{name}.onnx"
    onnx.save(model, p)
    return p


def _conv_model(tmp_path, name="sum", out_channels=1, in_shape=("N", 3, "H", "W"), out_shape=None, two_inputs=False):
    """out = sum over the 3 input channels (a 1x1 convolution with unit weights)."""
    w = numpy_helper.from_array(np.ones((out_channels, 3, 1, 1), np.float32), "w")
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, list(in_shape))
    out_shape = out_shape or [in_shape[0], out_channels, in_shape[2], in_shape[3]]
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, list(out_shape))
    inputs = [x]
    nodes = [helper.make_node("Conv", ["image", "w"], ["depth"])]
    if two_inputs:
        inputs.append(helper.make_tensor_value_info("extra", TensorProto.FLOAT, [1]))
        nodes = [helper.make_node("Conv", ["image", "w"], ["c"]), helper.make_node("Add", ["c", "extra"], ["depth"])]
    return _save(tmp_path, name, inputs, [y], nodes, [w])


def expected_sum(bgr: np.ndarray) -> np.ndarray:
    rgb = bgr[..., ::-1].astype(np.float64) / 255.0
    return (((rgb - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB).sum(axis=-1)).astype(np.float32)


def test_correct_model_runs_end_to_end_on_cpu_and_logs_the_provider(tmp_path, caplog):
    p = _conv_model(tmp_path)
    with caplog.at_level(logging.INFO, logger="companion.io.onnx_model"):
        m = OnnxDepthModel(p, HW, intra_op_threads=1)
    assert m.provider == "CPUExecutionProvider"
    assert "loaded on CPUExecutionProvider" in caplog.text
    img = np.full((60, 80, 3), (10, 120, 250), np.uint8)  # a constant BGR image
    rel = m.predict(img, 1.5)
    assert rel.inv_depth.shape == (60, 80) and rel.inv_depth.dtype == np.float32
    assert rel.stamp_s == 1.5 and rel.source == f"onnx:{p.name}"
    np.testing.assert_allclose(rel.inv_depth, expected_sum(img[:1, :1])[0, 0], rtol=1e-5)


def test_output_is_not_renormalised_per_frame(tmp_path):
    """Two frames: the outputs keep their absolute values, so a fixed affine map to metric still holds."""
    m = OnnxDepthModel(_conv_model(tmp_path), HW)
    ramp = np.tile(np.linspace(40, 120, 80).astype(np.uint8)[None, :, None], (60, 1, 3))
    a = m.predict(ramp, 0.0).inv_depth
    b = m.predict((ramp * 2).astype(np.uint8), 0.1).inv_depth
    # a min-max (or 0-255) normalisation would make the two frames identical
    assert not np.allclose(a, b, atol=1e-2)
    assert np.mean(b) > np.mean(a) + 1.0
    # the absolute values: constant frames give the analytic network output
    c1 = m.predict(np.full((60, 80, 3), 50, np.uint8), 0.2).inv_depth
    c2 = m.predict(np.full((60, 80, 3), 200, np.uint8), 0.3).inv_depth
    np.testing.assert_allclose(c1, expected_sum(np.full((1, 1, 3), 50, np.uint8))[0, 0], rtol=1e-5)
    np.testing.assert_allclose(c2, expected_sum(np.full((1, 1, 3), 200, np.uint8))[0, 0], rtol=1e-5)


def test_rank3_output_and_matching_fixed_sizes_are_accepted(tmp_path):
    w = numpy_helper.from_array(np.ones((1, 3, 1, 1), np.float32), "w")
    axes = numpy_helper.from_array(np.array([1], np.int64), "axes")
    x = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, *HW])
    y = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, *HW])
    nodes = [helper.make_node("Conv", ["image", "w"], ["c"]), helper.make_node("Squeeze", ["c", "axes"], ["depth"])]
    m = OnnxDepthModel(_save(tmp_path, "rank3", [x], [y], nodes, [w, axes]), HW)
    assert m.predict(np.zeros((30, 40, 3), np.uint8), 0.0).inv_depth.shape == (30, 40)


def test_two_inputs_are_rejected(tmp_path):
    with pytest.raises(ModelError, match="exactly one image input, has 2"):
        OnnxDepthModel(_conv_model(tmp_path, "two", two_inputs=True), HW)


def test_three_channel_output_is_rejected(tmp_path):
    with pytest.raises(ModelError, match="must have 1 channel"):
        OnnxDepthModel(_conv_model(tmp_path, "rgbout", out_channels=3), HW)


def test_fixed_input_of_another_size_is_rejected(tmp_path):
    p = _conv_model(tmp_path, "fixed", in_shape=(1, 3, 14, 14))
    with pytest.raises(ModelError, match="fixed input of 14x14 but the configured input is 28x42"):
        OnnxDepthModel(p, HW)
    assert OnnxDepthModel(p, (14, 14)).input_hw == (14, 14)


def test_missing_and_garbage_files_are_named(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        OnnxDepthModel(tmp_path / "nope.onnx", HW)
    g = tmp_path / "garbage.onnx"
    g.write_bytes(b"\x00not a protobuf\xff" * 64)
    with pytest.raises(ModelError, match="cannot load depth model"):
        OnnxDepthModel(g, HW)


def test_input_size_must_be_a_multiple_of_14(tmp_path):
    with pytest.raises(ModelError, match="multiples of 14"):
        OnnxDepthModel(_conv_model(tmp_path), (30, 42))


def test_preprocess_and_postprocess_shapes_and_values():
    img = np.zeros((48, 64, 3), np.uint8)
    img[..., 2] = 255  # pure red in BGR
    t = preprocess(img, (28, 42))
    assert t.shape == (1, 3, 28, 42) and t.dtype == np.float32
    np.testing.assert_allclose(t[0, :, 5, 5], (np.array([1.0, 0, 0]) - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB,
                               rtol=1e-6)
    out = np.arange(28 * 42, dtype=np.float32).reshape(1, 1, 28, 42) * 1e3
    back = postprocess(out, (56, 84))
    assert back.shape == (56, 84)
    # no renormalisation: the value range is kept by the bilinear resize
    assert back.max() <= out.max() + 1e-3 and back.max() > 0.9 * out.max()
