"""``companion bench depth-model``: latency of the ONNX depth runner on a depth network.

``--model dav2-small-random`` (the default): the network is Depth Anything V2 Small's architecture (DINOv2 ViT-S/14 encoder + DPT head, about
24.8 M parameters) built from its configuration with random weights, so no checkpoint download is
needed and the figure is the real compute cost; the accuracy of random weights is irrelevant here.
It is exported to ONNX once per input size into a cache directory and then timed through the
project's own runner (:class:`companion.io.onnx_model.OnnxDepthModel`), pre- and post-processing
included, on a 640x480 camera frame.

Needs the optional ``bench`` extra (torch + transformers) for the one-off export only.

``--model shipped``: the small network shipped in the package (``models/MODEL_CARD.md``) at its fixed
input size; ``--model PATH``: any contract-conforming ONNX file (``--input`` must then be its size).
``--threads 1,2`` times each thread count in turn (``by_threads``).
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from companion.errors import CompanionError
from companion.perception.model import SHIPPED_MODEL_HW, SHIPPED_MODEL_PATH, parse_hw
from companion.run_stats import json_text

log = logging.getLogger(__name__)

EXTRA_HINT = ("companion bench depth-model needs the optional 'bench' extra (torch and transformers) to build "
              "the network: pip install 'companion-nav[bench]'  (or: pip install torch==2.13.0 transformers)")


def default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "companion" / "depth-model-bench"


def build_dav2_small(seed: int = 0):  # type: ignore[no-untyped-def]
    """A randomly initialised Depth Anything V2 Small network (transformers), in eval mode."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    backbone = Dinov2Config(
        hidden_size=384, num_hidden_layers=12, num_attention_heads=6, mlp_ratio=4, patch_size=14,
        image_size=518, out_indices=[3, 6, 9, 12], reshape_hidden_states=False, apply_layernorm=True,
    )
    cfg = DepthAnythingConfig(
        backbone_config=backbone, patch_size=14, reassemble_hidden_size=384, reassemble_factors=[4, 2, 1, 0.5],
        neck_hidden_sizes=[48, 96, 192, 384], fusion_hidden_size=64, head_hidden_size=32,
        depth_estimation_type="relative",
    )
    model = DepthAnythingForDepthEstimation(cfg)
    model.eval()
    return model


def export_onnx(path: Path, input_hw: tuple[int, int], seed: int = 0) -> int:
    """Export the random DAv2-Small network at a fixed input size to ``path``; returns its parameter count."""
    import torch

    model = build_dav2_small(seed)
    n_params = int(sum(p.numel() for p in model.parameters()))

    class Wrapper(torch.nn.Module):
        def __init__(self, m):  # type: ignore[no-untyped-def]
            super().__init__()
            self.m = m

        def forward(self, image):  # type: ignore[no-untyped-def]
            return self.m(pixel_values=image).predicted_depth  # [N, H, W] relative inverse depth

    h, w = input_hw
    x = torch.randn(1, 3, h, w)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer warns that the traced sizes become constants: intended, the export is per size
        warnings.simplefilter("ignore")
        torch.onnx.export(Wrapper(model), (x,), str(tmp), input_names=["image"], output_names=["depth"],
                          opset_version=17, dynamo=False)
    tmp.replace(path)
    path.with_suffix(".params").write_text(str(n_params))
    return n_params


def cached_dav2_small(input_hw: tuple[int, int], cache_dir: Path | None = None, quiet: bool = False) -> tuple[Path, int]:
    """The random DAv2-Small network exported at ``input_hw`` (exported once into ``cache_dir``):
    its path and parameter count. ModelError with the install hint when it must be exported and the
    ``bench`` extra is missing."""
    from companion.errors import ModelError

    path = (cache_dir or default_cache_dir()) / f"dav2_small_random_{input_hw[0]}x{input_hw[1]}.onnx"
    if path.is_file() and path.with_suffix(".params").is_file():
        return path, int(path.with_suffix(".params").read_text())
    try:
        import torch  # noqa: F401
        import transformers  # noqa: F401
    except ImportError as e:
        raise ModelError(EXTRA_HINT) from e
    if not quiet:
        print(f"exporting {input_hw[0]}x{input_hw[1]} to {path} (once) ...", file=sys.stderr)
    return path, export_onnx(path, input_hw)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="companion bench depth-model", description=__doc__.splitlines()[0])
    ap.add_argument("--input", action="append", default=None,
                    help="network input HEIGHTxWIDTH, multiples of 14 (repeatable; default 308x406)")
    ap.add_argument("--runs", type=int, default=10, help="timed runs per size (median reported)")
    ap.add_argument("--warmup", type=int, default=2, help="untimed runs first")
    ap.add_argument("--threads", default="0",
                    help="onnxruntime intra-op threads, comma-separated to time several (0 = its default)")
    ap.add_argument("--model", default="dav2-small-random",
                    help="dav2-small-random (random weights, for timing), shipped (the packaged network) or an ONNX file")
    ap.add_argument("--providers", default="TensorRT,CUDA,CPU", help="execution providers in order of preference")
    ap.add_argument("--camera", default="480x640", help="camera frame HEIGHTxWIDTH fed to the runner")
    ap.add_argument("--cache-dir", type=Path, default=None, help="where the exported ONNX files are kept")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    try:
        default_hw = f"{SHIPPED_MODEL_HW[0]}x{SHIPPED_MODEL_HW[1]}" if args.model == "shipped" else "308x406"
        sizes = [parse_hw(s) for s in (args.input or [default_hw])]
        ch, cw = (int(v) for v in args.camera.lower().split("x"))
        threads = [int(t) for t in args.threads.split(",") if t.strip()]
        if not threads or min(threads) < 0:
            raise ValueError(f"--threads must be non-negative integers, got {args.threads!r}")
        if args.model != "dav2-small-random":
            path = SHIPPED_MODEL_PATH if args.model == "shipped" else Path(args.model)
            if not path.is_file():
                raise ValueError(f"--model: no such ONNX file: {path}")
    except (CompanionError, ValueError) as e:
        print(f"companion bench depth-model: {e}", file=sys.stderr)
        return 2
    from companion.io.onnx_model import OnnxDepthModel
    from companion.perception.model import preprocess

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (ch, cw, 3), dtype=np.uint8)
    names = {"dav2-small-random": "depth-anything-v2-small architecture, random weights",
             "shipped": f"shipped {SHIPPED_MODEL_PATH.name}"}
    result: dict = {"model": names.get(args.model, str(args.model)), "camera_hw": [ch, cw],
                    "runs": args.runs, "threads": threads[0], "latency_ms": {}, "network_ms": {}, "by_threads": {}}
    n_params = None
    for hw in sizes:
        key = f"{hw[0]}x{hw[1]}"
        if args.model == "dav2-small-random":
            try:
                path, n_params = cached_dav2_small(hw, args.cache_dir, quiet=args.json)
            except CompanionError as e:
                print(e, file=sys.stderr)
                return 2
        for nt in threads:
            try:
                m = OnnxDepthModel(path, hw, args.providers.split(","), intra_op_threads=nt)
            except CompanionError as e:
                print(f"companion bench depth-model: {e}", file=sys.stderr)
                return 1
            if n_params is None:
                n_params = onnx_parameter_count(path)
            result["provider"] = m.provider
            for _ in range(max(0, args.warmup)):
                m.predict(frame, 0.0)
            lat, net = [], []
            for _ in range(max(1, args.runs)):
                t0 = time.perf_counter()
                m.predict(frame, 0.0)
                lat.append((time.perf_counter() - t0) * 1e3)
                x = preprocess(frame, hw)
                t1 = time.perf_counter()
                m.run(x)
                net.append((time.perf_counter() - t1) * 1e3)
            by = result["by_threads"].setdefault(str(nt), {"latency_ms": {}, "network_ms": {}})
            by["latency_ms"][key] = round(statistics.median(lat), 2)
            by["network_ms"][key] = round(statistics.median(net), 2)
        first = result["by_threads"][str(threads[0])]
        result["latency_ms"][key] = first["latency_ms"][key]
        result["network_ms"][key] = first["network_ms"][key]
    result["params"] = n_params
    result["params_m"] = round(n_params / 1e6, 2) if n_params else None
    result["model_bytes"] = path.stat().st_size
    if args.json:
        print(json_text(result))
    else:
        print(f"{result['model']}: {result['params_m']} M parameters, provider {result.get('provider')}")
        for nt, by in result["by_threads"].items():
            for key, ms in by["latency_ms"].items():
                print(f"  input {key}, {nt} thread(s): {ms:.1f} ms per frame (network {by['network_ms'][key]:.1f} ms), "
                      f"median of {args.runs}")
    return 0


def onnx_parameter_count(path: Path) -> int | None:
    """Number of weights stored in an ONNX file (its initializers); None without the onnx package."""
    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        return None
    model = onnx.load(str(path))
    return int(sum(numpy_helper.to_array(t).size for t in model.graph.initializer))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
