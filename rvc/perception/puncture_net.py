"""Recurrent puncture network (paper, "Cannulation and Detecting Vein Puncture").

A ResNet-18 encoder (torchvision, random initialisation) on 224 x 224 x 3
crops around the tip, a GRU over a 15-step horizon of video sub-sampled from
30 Hz to 7 Hz, and a per-step puncture probability.  During training only, an
auxiliary decoder reconstructs the input crop from the encoder features; the
loss is the paper's binary cross-entropy plus the squared reconstruction
error.  At inference the decoder is not run, and the GRU is stepped one frame
at a time with its hidden state carried over.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

from rvc.perception.tip_net import IMAGENET_MEAN, IMAGENET_STD, for_inference

CROP = 224
HORIZON = 15
SOURCE_HZ, NETWORK_HZ = 30.0, 7.0


def crop_around(image: np.ndarray, center, size: int = CROP) -> np.ndarray:
    """The ``size`` x ``size`` crop of ``image`` centred on ``center`` (u, v), shifted to stay inside it."""
    h, w = image.shape[:2]
    if h < size or w < size:
        raise ValueError(f"image {w}x{h} is smaller than the {size} px crop")
    x0 = int(np.clip(round(float(center[0]) - size / 2), 0, w - size))
    y0 = int(np.clip(round(float(center[1]) - size / 2), 0, h - size))
    return image[y0:y0 + size, x0:x0 + size]


class PunctureNet(nn.Module):
    def __init__(self, hidden: int = 128):
        super().__init__()
        r = resnet18(weights=None)
        self.encoder = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3, r.layer4)
        self.gru = nn.GRU(512, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 1)
        self.decoder = nn.Sequential(  # 7x7x512 -> 224x224x3, training only
            nn.ConvTranspose2d(512, 128, 4, 4), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(128, 32, 4, 4), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(32, 3, 2, 2), nn.Sigmoid(),
        )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def _features(self, frames: torch.Tensor) -> torch.Tensor:
        return self.encoder((frames - self.mean) / self.std)

    def forward(self, clips: torch.Tensor, reconstruct: bool = False, grad_steps: int | None = None):
        """``clips``: (B, T, 3, 224, 224) in [0, 1] -> logits (B, T) [, reconstruction (B, K, 3, 224, 224)].

        With ``grad_steps`` = K, encoder gradients flow (and the decoder reconstructs)
        through the last K steps only; the GRU and head still learn from all T (training
        on a CPU budget: the backward pass through the encoder is most of the cost)."""
        b, t = clips.shape[:2]
        k = t if grad_steps is None else min(grad_steps, t)
        with torch.no_grad():
            early = self._features(clips[:, :t - k].flatten(0, 1)) if k < t else None
        fmap = self._features(clips[:, t - k:].flatten(0, 1))
        pooled = F.adaptive_avg_pool2d(fmap, 1).flatten(1).view(b, k, -1)
        if early is not None:
            pooled = torch.cat([F.adaptive_avg_pool2d(early, 1).flatten(1).view(b, t - k, -1), pooled], 1)
        seq, _ = self.gru(pooled)
        logits = self.head(seq)[..., 0]
        if not reconstruct:
            return logits
        return logits, self.decoder(fmap).view(b, k, 3, CROP, CROP)

    @torch.no_grad()
    def step(self, frame: torch.Tensor, hidden: torch.Tensor | None):
        """One 7 Hz step at inference: (B, 3, 224, 224) -> (probability (B,), new hidden)."""
        feat = F.adaptive_avg_pool2d(self._features(frame), 1).flatten(1)[:, None]
        seq, hidden = self.gru(feat, hidden)
        return torch.sigmoid(self.head(seq)[:, 0, 0]), hidden

    def for_inference(self) -> "PunctureNet":
        """An inference-only copy for :meth:`step` (issue 3, part 6: the 7 Hz step on a CPU): the
        encoder's BatchNorms folded into its convolutions, channels_last
        (:func:`rvc.perception.tip_net.for_inference`); same outputs up to float rounding."""
        net = copy.deepcopy(self).eval()
        net.encoder = for_inference(net.encoder)
        return net


def puncture_loss(logits, labels, recon, clips, recon_weight: float = 1.0) -> torch.Tensor:
    """Binary cross-entropy on the per-step labels plus the squared reconstruction error."""
    bce = F.binary_cross_entropy_with_logits(logits, labels.float())
    return bce + recon_weight * F.mse_loss(recon, clips)
