"""Pre- and post-processing of a Depth Anything V2-style network, as pure array functions.

The runtime session lives in :mod:`companion.io.onnx_model` (the only place that touches
onnxruntime); this module only shapes arrays:

- :func:`preprocess`: BGR uint8 ``[H, W, 3]`` -> float32 ``[1, 3, h, w]`` RGB, resized to the
  network input (multiples of 14, the ViT patch size), ImageNet mean/std normalised.
- :func:`postprocess`: network output ``[1, 1, h, w]`` / ``[1, h, w]`` / ``[h, w]`` -> float32
  ``[H, W]`` relative inverse depth at camera resolution. The values are *not* renormalised per frame:
  a per-frame 0-255 (or min-max) normalisation changes the affine relation to metric inverse depth
  every frame and defeats the temporal filter on (scale, shift).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from companion.errors import ContractError

PATCH_PX = 14
# the depth network shipped in the package (trained on the simulator's worlds: models/MODEL_CARD.md),
# used when depth.backend is onnx and depth.model_path is empty; its fixed input size [px]
SHIPPED_MODEL_HW = (238, 322)
SHIPPED_MODEL_PATH = Path(__file__).resolve().parent / "models" / f"depthnet_{SHIPPED_MODEL_HW[0]}x{SHIPPED_MODEL_HW[1]}.onnx"
IMAGENET_MEAN_RGB = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD_RGB = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def parse_hw(text: str) -> tuple[int, int]:
    """``"308x406"`` -> (308, 406): height x width [px], both positive multiples of 14."""
    try:
        h_s, w_s = text.lower().split("x")
        h, w = int(h_s), int(w_s)
    except ValueError:
        raise ContractError(f"input size must be HEIGHTxWIDTH like 308x406, got {text!r}") from None
    check_input_hw((h, w))
    return h, w


def check_input_hw(input_hw: tuple[int, int]) -> None:
    """Raise :class:`ContractError` unless ``input_hw`` are positive multiples of 14."""
    h, w = input_hw
    if h <= 0 or w <= 0 or h % PATCH_PX or w % PATCH_PX:
        raise ContractError(f"network input must be positive multiples of {PATCH_PX} px, got {h}x{w}")


def preprocess(image_bgr: NDArray[np.uint8], input_hw: tuple[int, int]) -> NDArray[np.float32]:
    """Camera image -> network tensor.

    image_bgr: uint8 ``[H, W, 3]`` (OpenCV BGR order) or ``[H, W]`` grey.
    Returns float32 ``[1, 3, h, w]``, RGB, ``(x / 255 - mean) / std`` with the ImageNet statistics.
    Resizing uses area interpolation when shrinking and cubic when enlarging.
    """
    check_input_hw(input_hw)
    img = np.asarray(image_bgr)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ContractError(f"image must be uint8 [H, W, 3] BGR or [H, W] grey, got {img.dtype} {img.shape}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    h, w = input_hw
    shrink = h * w < img.shape[0] * img.shape[1]
    resized = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    rgb = resized[:, :, ::-1].astype(np.float32) * np.float32(1.0 / 255.0)
    rgb -= IMAGENET_MEAN_RGB
    rgb /= IMAGENET_STD_RGB
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None])


def postprocess(output: NDArray, camera_hw: tuple[int, int]) -> NDArray[np.float32]:
    """Network output -> relative inverse depth ``[H, W]`` float32 at camera resolution (bilinear).

    Accepts ``[1, 1, h, w]``, ``[1, h, w]`` or ``[h, w]``. The values pass through unchanged apart
    from the interpolation: no per-frame normalisation.
    """
    out = np.asarray(output)
    if out.ndim == 4 and out.shape[:2] == (1, 1):
        out = out[0, 0]
    elif out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    elif out.ndim != 2:
        raise ContractError(f"network output must be [1, 1, h, w], [1, h, w] or [h, w], got {out.shape}")
    out = out.astype(np.float32, copy=False)
    H, W = camera_hw
    if out.shape == (H, W):
        return out.copy()
    return cv2.resize(out, (W, H), interpolation=cv2.INTER_LINEAR)
