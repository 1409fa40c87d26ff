"""Needle-tip network (paper, "Needle tip detection").

A ResNet-18 encoder (torchvision, random initialisation) with a U-Net style
decoder to a single-channel map the size of the input.  The loss is the
paper's: cross-entropy over the u (width) and v (height) marginals of that
map.  The network is fully convolutional, so the same weights run on the full
640 x 480 frame (acquisition) and on a crop around the last tip (tracking).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.fx.experimental.optimization import fuse
from torchvision.models import resnet18

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class _Up(nn.Module):
    """Upsample x2, concatenate the skip feature, two 3x3 convs."""

    def __init__(self, c_in: int, c_skip: int, c_out: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(c_in + c_skip, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )

    def forward(self, x, skip):
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], 1))


class TipNet(nn.Module):
    """ResNet-18 encoder-decoder: (B, 3, H, W) image -> (B, H, W) tip logits."""

    def __init__(self):
        super().__init__()
        r = resnet18(weights=None)
        self.stem = nn.Sequential(r.conv1, r.bn1, r.relu)  # /2, 64
        self.pool = r.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = r.layer1, r.layer2, r.layer3, r.layer4
        self.up3 = _Up(512, 256, 128)
        self.up2 = _Up(128, 128, 64)
        self.up1 = _Up(64, 64, 48)
        self.up0 = _Up(48, 64, 32)
        self.head = nn.Conv2d(32, 1, 1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: float RGB in [0, 1], H and W multiples of 32."""
        h, w = x.shape[-2:]
        x = (x - self.mean) / self.std
        s0 = self.stem(x)
        s1 = self.layer1(self.pool(s0))
        s2 = self.layer2(s1)
        s3 = self.layer3(s2)
        s4 = self.layer4(s3)
        y = self.up0(self.up1(self.up2(self.up3(s4, s3), s2), s1), s0)
        y = self.head(y)
        return F.interpolate(y, size=(h, w), mode="bilinear", align_corners=False)[:, 0]


def image_tensor(image: np.ndarray, device: torch.device | None = None) -> torch.Tensor:
    """H x W x 3 uint8 RGB -> (1, 3, H, W) float in [0, 1], channels_last (the permuted view keeps it),
    on ``device`` (the uint8 pixels are sent, a quarter of the float bytes)."""
    pixels = torch.from_numpy(np.ascontiguousarray(image))
    if device is not None:
        pixels = pixels.to(device, non_blocking=True)
    return pixels.permute(2, 0, 1)[None].float() / 255.0


def bf16_supported() -> bool:
    """Whether this CPU runs bfloat16 convolutions natively (oneDNN on AVX-512 BF16 / AMX):
    there they take about half the time of float32, elsewhere they are emulated and slower."""
    return torch.backends.mkldnn.is_available() and bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def inference_bf16(bf16: bool | None, device: torch.device | None = None) -> bool:
    """Whether an inference copy runs in bfloat16: only on the CPU (``device`` None or cpu), and there
    where asked, or where it is native (``bf16`` None: :func:`bf16_supported`); float32 on a GPU."""
    on_cpu = device is None or device.type == "cpu"
    return on_cpu and (bf16_supported() if bf16 is None else bool(bf16))


def for_inference(net: nn.Module, bf16: bool | None = None, device: torch.device | None = None) -> nn.Module:
    """An inference-only copy of ``net`` on ``device`` (default the CPU; issue 3, part 6: real time
    on a CPU): every BatchNorm folded into the convolution before it (``torch.fx`` fuse), the weights
    in channels_last, the memory order oneDNN's CPU convolutions run fastest in (an image permuted
    from H x W x 3 already is), and in bfloat16 by :func:`inference_bf16`.  The copy takes float32
    input and returns float32 output; same outputs up to rounding."""
    fused = fuse(copy.deepcopy(net).eval()).to(memory_format=torch.channels_last)
    fast = _Bf16(fused) if inference_bf16(bf16, device) else fused
    return fast if device is None else fast.to(device)


class _Bf16(nn.Module):
    """``net`` with bfloat16 weights behind a float32 interface."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net.to(torch.bfloat16)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x.to(torch.bfloat16)).float()


def marginal_logits(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-marginals of the tip map: over u (width, (B, W)) and over v (height, (B, H))."""
    return torch.logsumexp(logits, dim=1), torch.logsumexp(logits, dim=2)


def tip_loss(logits: torch.Tensor, u: torch.Tensor, v: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """The paper's loss: cross-entropy of the u and v marginals against the true tip
    column ``u`` and row ``v`` (float pixels; the target is a Gaussian of ``sigma`` px
    around them, so sub-pixel labels are kept)."""
    lu, lv = marginal_logits(logits)
    return _soft_ce(lu, u, sigma) + _soft_ce(lv, v, sigma)


def _soft_ce(logit: torch.Tensor, target: torch.Tensor, sigma: float) -> torch.Tensor:
    grid = torch.arange(logit.shape[1], device=logit.device, dtype=logit.dtype)
    p = torch.exp(-0.5 * ((grid[None, :] - target[:, None]) / sigma) ** 2)
    p = p / p.sum(1, keepdim=True)
    return -(p * F.log_softmax(logit, dim=1)).sum(1).mean()


@dataclass(frozen=True)
class TipDecode:
    u: float
    v: float
    confidence: float  # product of the marginal probability mass within 2 px of the peak


def decode(logits: torch.Tensor, window: int = 3, exclude=()) -> list[TipDecode]:
    """Tip pixel per image: peak of each marginal refined by a local soft-argmax (on the CPU: the
    marginals of a map on a GPU are brought over, H + W values per image).  ``exclude``: discs
    (u, v, radius) in the map's pixels left out of every map before the marginals (the static
    look-alikes of :mod:`rvc.perception.decoy_watch`)."""
    logits = logits.detach()
    if exclude:
        h, w = logits.shape[-2:]
        vv, uu = torch.meshgrid(torch.arange(h, device=logits.device), torch.arange(w, device=logits.device),
                                indexing="ij")
        out_of = torch.zeros((h, w), dtype=torch.bool, device=logits.device)
        for u, v, r in exclude:
            out_of |= (uu - u) ** 2 + (vv - v) ** 2 <= r * r
        logits = logits.masked_fill(out_of, torch.finfo(logits.dtype).min)
    lu, lv = (m.cpu() for m in marginal_logits(logits))
    out = []
    for a, b in zip(F.softmax(lu, 1), F.softmax(lv, 1)):
        (u, cu), (v, cv) = _peak(a, window), _peak(b, window)
        out.append(TipDecode(u, v, cu * cv))
    return out


def _peak(p: torch.Tensor, window: int) -> tuple[float, float]:
    i = int(torch.argmax(p))
    lo, hi = max(i - window, 0), min(i + window + 1, p.shape[0])
    w = p[lo:hi]
    pos = float((w * torch.arange(lo, hi, dtype=p.dtype)).sum() / w.sum())
    mass = float(p[max(i - 2, 0) : i + 3].sum())
    return pos, mass
