"""The small monocular depth network (torch; tooling only) and its affine-invariant loss.

Network: a U-Net-style encoder-decoder of plain 3x3 convolutions (batch norm, ReLU; the norms fold
into the convolutions in the ONNX runtime). Encoder: five stride-2 stages (16, 32, 48, 64, 128
channels; the deepest at 1/32 of the input sees the whole image, which the sky/ground layout needs);
decoder: FPN-style, each level upsampled bilinearly to the skip's size (any input size works, the
input need not divide by 32), the skip projected by a 1x1 convolution and added, then one 3x3
convolution; the head predicts at 1/2 of the input and is upsampled bilinearly to the input size.
Output: relative inverse depth ``[N, H, W]`` (larger = nearer, sky about 0), the Depth Anything V2
export's contract (``companion/perception/EXPORT.md``).

Loss, per image, on inverse depth (MiDaS, Ranftl et al. 2020):

- scale-and-shift-invariant L1: prediction and target each normalised by their median and mean
  absolute deviation, the mean absolute difference (a least-squares alignment instead lets the
  network learn depth instead of inverse depth with a negative scale, and one training run did);
- multi-scale gradient matching of that residual (4 scales, strides 1, 2, 4, 8);
- scale-only L1 (the prediction aligned by a positive scale alone): the rover's scale fit assumes no shift
  (``depth.fit.mode: scale_only``), so the network is pushed to keep sky at 0 and the shift small;
- a weak absolute term towards ``10 / z`` (the emulator's magnitude), so the frame-to-frame scale
  the daemon's filter tracks stays near one value.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ENCODER_CHANNELS = (16, 32, 48, 64, 128)
W_GRAD = 0.5  # gradient-matching weight
W_SCALE_ONLY = 0.5  # scale-only term weight
W_ABSOLUTE = 0.1  # absolute term weight


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class DepthNet(nn.Module):
    """Image ``[N, 3, H, W]`` (ImageNet-normalised RGB) -> relative inverse depth ``[N, H, W]``."""

    def __init__(self, channels: tuple[int, ...] = ENCODER_CHANNELS) -> None:
        super().__init__()
        stages, cin = [], 3
        for i, c in enumerate(channels):
            blocks = [_conv(cin, c, 2), _conv(c, c)]
            if i == len(channels) - 1:
                blocks.append(_conv(c, c))
            stages.append(nn.Sequential(*blocks))
            cin = c
        self.encoder = nn.ModuleList(stages)
        dec = list(channels[:-1])  # decoder width at each skip level
        self.lateral = nn.ModuleList([nn.Conv2d(c, d, 1) for c, d in zip(channels[:-1], dec)])
        self.top = nn.ModuleList([nn.Conv2d(channels[i + 1] if i == len(dec) - 1 else dec[i + 1], dec[i], 1)
                                  for i in range(len(dec))])
        self.fuse = nn.ModuleList([_conv(d, d) for d in dec])
        self.head = nn.Sequential(_conv(dec[0], dec[0]), nn.Conv2d(dec[0], 1, 3, 1, 1))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        feats, x = [], image
        for stage in self.encoder:
            x = stage(x)
            feats.append(x)
        y = feats[-1]
        for i in range(len(feats) - 2, -1, -1):
            skip = feats[i]
            y = F.interpolate(self.top[i](y), size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = self.fuse[i](y + self.lateral[i](skip))
        out = self.head(y)
        out = F.interpolate(out, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return out[:, 0]


def _normalise(x: torch.Tensor) -> torch.Tensor:
    """Per image ``(x - median) / mean |x - median|`` for ``[N, P]``: MiDaS's scale-and-shift
    normalisation. Its scale is positive, so unlike a least-squares alignment it keeps the sign: a
    network predicting depth instead of inverse depth is not aligned away."""
    med = x.median(dim=1, keepdim=True).values
    return (x - med) / (x - med).abs().mean(dim=1, keepdim=True).clamp_min(1e-6)


def depth_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts for predictions and targets ``[N, H, W]`` (target: ``10 / z``, sky 0)."""
    N = pred.shape[0]
    p, g = pred.reshape(N, -1), target.reshape(N, -1)
    res = _normalise(p) - _normalise(g)
    l_ssi = res.abs().mean()
    r = res.reshape(pred.shape)
    l_grad = pred.new_zeros(())
    for k in (1, 2, 4, 8):
        rk = r[:, ::k, ::k]
        l_grad = l_grad + (rk[:, :, 1:] - rk[:, :, :-1]).abs().mean() + (rk[:, 1:, :] - rk[:, :-1, :]).abs().mean()
    mad = (g - g.median(dim=1, keepdim=True).values).abs().mean(1).clamp_min(1e-3)  # target spread per image
    s0 = ((p * g).sum(1) / (p * p).sum(1).clamp_min(1e-8)).clamp_min(0.0)  # a positive scale alone
    l_so = ((s0[:, None] * p - g).abs().mean(1) / mad).mean()
    l_abs = ((p - g).abs().mean(1) / mad).mean()
    total = l_ssi + W_GRAD * l_grad + W_SCALE_ONLY * l_so + W_ABSOLUTE * l_abs
    parts = {"ssi": l_ssi, "grad": l_grad, "scale_only": l_so, "abs": l_abs}
    return total, {k: float(v.detach()) for k, v in parts.items()}
