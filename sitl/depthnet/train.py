"""``python -m sitl train-depth``: render a data set from the procedural worlds, train the small depth
network on it (torch, the ``bench`` extra) and export it to ONNX with the Depth Anything V2 contract.

Reproducible from its arguments: the worlds, views and rendering come from ``--seed`` and the world
seeds; training stops after ``--minutes`` of wall time (the number of steps it reached is reported), so
a slower machine trains fewer steps. The output directory gets ``depthnet_HxW.onnx``, ``depthnet.pt``
(the weights), ``train_log.jsonl`` (loss every 50 steps) and ``train_report.json`` (data, time, steps,
parameters and the held-out figures of the exported file run through the daemon's own ONNX runner).

World seeds: training uses ``--train-seeds`` (default 100-107, every scenario and difficulty), the
validation figures ``--val-seeds`` (default 200); the benchmarks and the test suite evaluate on seeds
below 100, which training never sees.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from companion.errors import CompanionError
from companion.perception.model import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, parse_hw

log = logging.getLogger(__name__)

EXTRA_HINT = ("python -m sitl train-depth needs torch (the optional 'bench' extra): "
              "pip install 'companion-nav[bench]'  (or: pip install torch==2.13.0)")
DEFAULT_INPUT_HW = (238, 322)  # multiples of 14 about the missions' 320x240 camera


def parse_seeds(text: str) -> list[int]:
    """``"100-107"`` or ``"1,5,9"`` (or a mix) -> sorted seeds; ValueError naming the bad part."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-"))
                if b < a:
                    raise ValueError
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise ValueError(f"seeds must be like 100-107 or 1,5,9 (non-negative integers), got {part!r}") from None
    if not out or min(out) < 0:
        raise ValueError(f"seeds must be non-negative integers, got {text!r}")
    return sorted(out)


def to_network_input(bgr: np.ndarray) -> np.ndarray:
    """uint8 BGR ``[N, h, w, 3]`` already at the network size -> float32 ``[N, 3, h, w]`` as
    :func:`companion.perception.model.preprocess` makes it (RGB, ImageNet mean/std)."""
    rgb = bgr[..., ::-1].astype(np.float32) * np.float32(1.0 / 255.0)
    rgb -= IMAGENET_MEAN_RGB
    rgb /= IMAGENET_STD_RGB
    return np.ascontiguousarray(rgb.transpose(0, 3, 1, 2))


def export_onnx(model, path: Path, input_hw: tuple[int, int]) -> None:  # type: ignore[no-untyped-def]
    """The trained network at a fixed input size, input "image" [1, 3, H, W], output "depth" [1, H, W]."""
    import torch

    model.eval()
    tmp = path.with_suffix(".tmp.onnx")
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on sizes becoming constants: intended
        torch.onnx.export(model, (torch.zeros(1, 3, *input_hw),), str(tmp), input_names=["image"],
                          output_names=["depth"], opset_version=17, dynamo=False)
    tmp.replace(path)


def evaluate_onnx(path: Path, input_hw: tuple[int, int], frames, threads: int = 1) -> dict[str, float]:  # type: ignore[no-untyped-def]
    """Mean AbsRel / delta1 after per-frame affine alignment of the exported file, run through the
    daemon's runner on each frame (at the network size), per vehicle and overall."""
    from companion.io.onnx_model import OnnxDepthModel
    from sitl.emulator import aligned_errors

    m = OnnxDepthModel(path, input_hw, ("CPU",), intra_op_threads=threads)
    per: dict[str, list[dict[str, float]]] = {"rover": [], "copter": []}
    for k in range(len(frames)):
        inv = m.predict(frames.bgr[k], float(k)).inv_depth
        per["copter" if frames.vehicle[k] else "rover"].append(aligned_errors(inv, frames.depth_m[k].astype(np.float32)))
    out: dict[str, float] = {}
    for name, errs in [("all", per["rover"] + per["copter"]), *per.items()]:
        if errs:
            out[f"abs_rel_{name}"] = round(float(np.mean([e["abs_rel"] for e in errs])), 4)
            out[f"delta1_{name}"] = round(float(np.mean([e["delta1"] for e in errs])), 4)
    return out


def train(args: argparse.Namespace) -> dict:
    import torch

    from sitl.depthnet.data import inverse_depth_target, render_frames, world_list
    from sitl.depthnet.net import DepthNet, depth_loss

    import numba

    torch.set_num_threads(args.threads)
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))  # the renderer
    torch.manual_seed(args.seed)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    hw = args.input_hw
    t0 = time.perf_counter()
    train_worlds = world_list(args.train_seeds)
    frames = render_frames(train_worlds, args.frames_per_world, hw, seed=args.seed, progress=True)
    val = render_frames(world_list(args.val_seeds), args.val_frames_per_world, hw, seed=args.seed + 1)
    render_s = time.perf_counter() - t0
    log.info("rendered %d training and %d validation frames in %.0f s", len(frames), len(val), render_s)
    targets = np.stack([inverse_depth_target(d) for d in frames.depth_m])

    model = DepthNet()
    n_params = int(sum(p.numel() for p in model.parameters()))
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    budget_s = args.minutes * 60.0
    warm_steps = 100
    t_train = time.perf_counter()
    step, losses, first_loss = 0, [], None
    log_f = (out / "train_log.jsonl").open("w")
    model.train()
    while True:
        elapsed = time.perf_counter() - t_train
        if elapsed >= budget_s or (args.max_steps and step >= args.max_steps):
            break
        frac = min(1.0, elapsed / budget_s) if not args.max_steps else step / args.max_steps
        lr = args.lr * min(1.0, (step + 1) / warm_steps) * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * frac)))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = rng.choice(len(frames), size=min(args.batch, len(frames)), replace=False)
        x = to_network_input(frames.bgr[idx])
        y = targets[idx]
        flip = rng.random(len(idx)) < 0.5
        x[flip] = x[flip][..., ::-1]
        y[flip] = y[flip][..., ::-1]
        xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(y))
        loss, parts = depth_loss(model(xt), yt)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if first_loss is None:
            first_loss = losses[0]
        step += 1
        if step % 50 == 0:
            rec = {"step": step, "minutes": round(elapsed / 60.0, 2), "lr": round(lr, 6),
                   "loss": round(float(np.mean(losses[-50:])), 4), **{k: round(v, 4) for k, v in parts.items()}}
            log_f.write(json.dumps(rec) + "\n")
            log_f.flush()
            log.info("step %d  %.1f min  loss %.4f", step, elapsed / 60.0, rec["loss"])
        if step % 1000 == 0:
            torch.save(model.state_dict(), out / "depthnet.pt")
    log_f.close()
    train_s = time.perf_counter() - t_train
    torch.save(model.state_dict(), out / "depthnet.pt")
    onnx_path = out / f"depthnet_{hw[0]}x{hw[1]}.onnx"
    export_onnx(model, onnx_path, hw)
    report = {
        "input_hw": list(hw), "params": n_params, "onnx_bytes": onnx_path.stat().st_size,
        "train_seeds": args.train_seeds, "val_seeds": args.val_seeds,
        "train_worlds": [f"{sc}-{di}-{s}" for sc, di, s in train_worlds],
        "train_frames": len(frames), "val_frames": len(val), "frames_per_world": args.frames_per_world,
        "render_minutes": round(render_s / 60.0, 2), "train_minutes": round(train_s / 60.0, 2),
        "steps": step, "batch": args.batch, "threads": args.threads, "seed": args.seed, "lr": args.lr,
        "loss_first": round(first_loss, 4) if first_loss is not None else None,
        "loss_last50": round(float(np.mean(losses[-50:])), 4) if losses else None,
        "val": evaluate_onnx(onnx_path, hw, val, threads=args.threads),
    }
    (out / "train_report.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl train-depth", description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="output directory")
    ap.add_argument("--seed", type=int, default=0, help="seed of the views, rendering and training")
    ap.add_argument("--minutes", type=float, default=50.0, help="training wall-time budget [min]")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: the time budget only)")
    ap.add_argument("--train-seeds", default="100-107", help="world seeds for training (every scenario and difficulty)")
    ap.add_argument("--val-seeds", default="200", help="world seeds for the validation figures")
    ap.add_argument("--frames-per-world", type=int, default=80, help="training views per world")
    ap.add_argument("--val-frames-per-world", type=int, default=10, help="validation views per world")
    ap.add_argument("--input", default=f"{DEFAULT_INPUT_HW[0]}x{DEFAULT_INPUT_HW[1]}",
                    help="network input HEIGHTxWIDTH, multiples of 14")
    ap.add_argument("--batch", type=int, default=8, help="frames per step")
    ap.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (AdamW, cosine decay over the budget)")
    ap.add_argument("--threads", type=int, default=1, help="torch / onnxruntime threads")
    args = ap.parse_args(argv)
    try:
        args.input_hw = parse_hw(args.input)
        args.train_seeds = parse_seeds(args.train_seeds)
        args.val_seeds = parse_seeds(args.val_seeds)
        if set(args.train_seeds) & set(args.val_seeds):
            raise ValueError(f"--train-seeds and --val-seeds overlap: {sorted(set(args.train_seeds) & set(args.val_seeds))}")
        for name in ("minutes", "frames_per_world", "val_frames_per_world", "batch", "threads"):
            if not getattr(args, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
        if args.max_steps < 0:
            raise ValueError(f"--max-steps must be >= 0, got {args.max_steps}")
    except (CompanionError, ValueError) as e:
        print(f"python -m sitl train-depth: {e}", file=sys.stderr)
        return 2
    try:
        import torch  # noqa: F401
    except ImportError:
        print(EXTRA_HINT, file=sys.stderr)
        return 2
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    report = train(args)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
