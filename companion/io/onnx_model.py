"""ONNX Runtime session for a Depth Anything V2-style depth network (the only onnxruntime user).

Contract of the model file, checked on load (each failure is a :class:`ModelError` naming it):

- the file exists and onnxruntime loads it;
- exactly one input, a float tensor ``[N, 3, H, W]`` (N dynamic or 1; H, W dynamic or equal to the
  configured input size);
- exactly one output with one channel: ``[N, H, W]`` or ``[N, 1, H, W]`` (spatial sizes dynamic or
  equal to the input size).

Execution providers are tried in the configured order (TensorRT, CUDA, CPU by default); the one the
session really uses is logged. The output is relative inverse depth, passed on without any per-frame
normalisation (see :mod:`companion.perception.model`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from companion.errors import ModelError
from companion.perception.model import SHIPPED_MODEL_PATH, check_input_hw, postprocess, preprocess
from companion.types import RelativeDepth

log = logging.getLogger(__name__)

PROVIDER_NAMES = {
    "TensorRT": "TensorrtExecutionProvider",
    "CUDA": "CUDAExecutionProvider",
    "CPU": "CPUExecutionProvider",
}


def _dim_ok(dim: Any, want: int) -> bool:
    """A symbolic/unknown dimension (str or None) or the expected integer."""
    return not isinstance(dim, int) or dim == want


class OnnxDepthModel:
    """A loaded, contract-checked depth network.

    ``predict(image_bgr, stamp_s)`` -> :class:`RelativeDepth` at the image's resolution.
    ``run(tensor)`` -> the raw output array for a preprocessed ``[1, 3, h, w]`` tensor.
    """

    def __init__(
        self,
        path: str | Path,
        input_hw: tuple[int, int] = (308, 406),
        providers: Sequence[str] = ("TensorRT", "CUDA", "CPU"),
        intra_op_threads: int = 0,
        inter_op_threads: int = 1,
        min_finite_fraction: float = 0.99,
    ) -> None:
        try:
            check_input_hw(input_hw)
        except ValueError as e:
            raise ModelError(str(e)) from e
        self.path = Path(path)
        self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        self.min_finite_fraction = float(min_finite_fraction)
        if not self.path.is_file():
            raise ModelError(f"depth model file not found: {self.path}")
        import onnxruntime as ort  # imported here: nothing at module import

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(intra_op_threads)
        opts.inter_op_num_threads = int(inter_op_threads)
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        available = set(ort.get_available_providers())
        wanted = []
        for p in providers:
            if p not in PROVIDER_NAMES:
                raise ModelError(f"unknown execution provider {p!r}; known: {list(PROVIDER_NAMES)}")
            full = PROVIDER_NAMES[p]
            if full in available:
                wanted.append(full)
            else:
                log.info("execution provider %s not available in this onnxruntime build", full)
        if not wanted:
            raise ModelError(f"none of the execution providers {list(providers)} is available; have {sorted(available)}")
        self.session = None
        last_err: Exception | None = None
        for i, prov in enumerate(wanted):
            try:
                # later providers stay as fall-backs for nodes the first cannot run
                self.session = ort.InferenceSession(str(self.path), sess_options=opts, providers=wanted[i:])
                break
            except Exception as e:  # onnxruntime raises several unrelated types for bad files
                last_err = e
                if _looks_like_bad_file(e):
                    break
                log.warning("execution provider %s failed to start: %s", prov, e)
        if self.session is None:
            raise ModelError(f"cannot load depth model {self.path}: {last_err}") from last_err
        self.provider = self.session.get_providers()[0]
        log.info("depth model %s loaded on %s (intra-op threads %d, inter-op %d)",
                 self.path.name, self.provider, intra_op_threads, inter_op_threads)
        self._check_io()

    def _check_io(self) -> None:
        ins = self.session.get_inputs()
        outs = self.session.get_outputs()
        name = self.path.name
        if len(ins) != 1:
            raise ModelError(f"depth model {name} must have exactly one image input, has {len(ins)}: "
                             f"{[i.name for i in ins]}")
        inp = ins[0]
        if inp.type != "tensor(float)":
            raise ModelError(f"depth model {name} input {inp.name!r} must be tensor(float), is {inp.type}")
        shp = list(inp.shape)
        h, w = self.input_hw
        if len(shp) != 4 or not _dim_ok(shp[0], 1) or shp[1] != 3:
            raise ModelError(f"depth model {name} input {inp.name!r} must be [N, 3, H, W], is {shp}")
        if not (_dim_ok(shp[2], h) and _dim_ok(shp[3], w)):
            raise ModelError(f"depth model {name} has a fixed input of {shp[2]}x{shp[3]} but the configured "
                             f"input is {h}x{w}; export it with dynamic axes or configure {shp[2]}x{shp[3]}")
        if len(outs) != 1:
            raise ModelError(f"depth model {name} must have exactly one output, has {len(outs)}: "
                             f"{[o.name for o in outs]}")
        out = outs[0]
        oshp = list(out.shape)
        if len(oshp) == 4:
            if oshp[1] != 1:
                raise ModelError(f"depth model {name} output {out.name!r} must have 1 channel, has shape {oshp}")
            spatial = oshp[2:]
        elif len(oshp) == 3:
            spatial = oshp[1:]
        else:
            raise ModelError(f"depth model {name} output {out.name!r} must be [N, H, W] or [N, 1, H, W], is {oshp}")
        if not (_dim_ok(spatial[0], h) and _dim_ok(spatial[1], w)):
            raise ModelError(f"depth model {name} output is fixed at {spatial[0]}x{spatial[1]}, "
                             f"not the input size {h}x{w}")
        self.input_name = inp.name
        self.output_name = out.name

    def run(self, tensor: NDArray[np.float32]) -> NDArray[np.float32]:
        """Raw network output for a preprocessed float32 ``[1, 3, h, w]`` tensor."""
        h, w = self.input_hw
        if tensor.shape != (1, 3, h, w) or tensor.dtype != np.float32:
            raise ModelError(f"network input must be float32 [1, 3, {h}, {w}], got {tensor.dtype} {tensor.shape}")
        try:
            (out,) = self.session.run([self.output_name], {self.input_name: tensor})
        except Exception as e:
            raise ModelError(f"depth model {self.path.name} failed at inference: {e}") from e
        return np.asarray(out)

    def predict(self, image_bgr: NDArray[np.uint8], stamp_s: float) -> RelativeDepth:
        """Camera image (uint8 BGR ``[H, W, 3]``) -> relative inverse depth at the image's resolution.

        Raises :class:`ModelError` when the output has the wrong size or too many non-finite values.
        """
        out = self.run(preprocess(image_bgr, self.input_hw))
        inv = postprocess(out, image_bgr.shape[:2])
        finite = float(np.isfinite(inv).mean())
        if finite < self.min_finite_fraction:
            raise ModelError(f"depth model {self.path.name} output is only {finite:.1%} finite "
                             f"(need {self.min_finite_fraction:.0%})")
        return RelativeDepth(stamp_s=stamp_s, inv_depth=inv, source=f"onnx:{self.path.name}")


def _looks_like_bad_file(e: Exception) -> bool:
    """True for errors about the file itself (retrying with another provider would not help)."""
    text = str(e).lower()
    return any(k in text for k in ("protobuf", "invalid_protobuf", "no_suchfile", "invalid_graph", "parse"))


def load_depth_model(cfg: Any, path: str | Path | None = None) -> OnnxDepthModel:
    """Build an :class:`OnnxDepthModel` from a :class:`companion.perception.config.DepthConfig`.

    ``path`` (else ``depth.model_path``) wins; when both are empty, the model shipped in the package
    (:data:`companion.perception.model.SHIPPED_MODEL_PATH`)."""
    p = path if path is not None else cfg.model_path
    if not p:
        p = SHIPPED_MODEL_PATH
        if not p.is_file():
            raise ModelError(f"depth.model_path is empty and the shipped depth model {p.name} is missing from "
                             "this installation; set depth.model_path to an exported ONNX file (EXPORT.md)")
    m = cfg.model
    return OnnxDepthModel(p, tuple(m.input_hw), m.providers, m.intra_op_threads, m.inter_op_threads,
                          m.min_finite_fraction)
