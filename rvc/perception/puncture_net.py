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
FEATURES = 1024  # per frame: the encoder map averaged over the whole crop and over its centre (the tip)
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
        self.gru = nn.GRU(FEATURES, hidden, batch_first=True)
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

    @staticmethod
    def pool(fmap: torch.Tensor) -> torch.Tensor:
        """(N, 512, 7, 7) encoder map -> (N, FEATURES): its mean over the crop and over the centre
        3 x 3 cells, where the tip and the puncture site are (a global mean alone dilutes
        the local change of a puncture 49-fold)."""
        h, w = fmap.shape[-2:]
        centre = fmap[..., h // 2 - 1:h // 2 + 2, w // 2 - 1:w // 2 + 2]
        return torch.cat([fmap.mean((-2, -1)), centre.mean((-2, -1))], 1)

    def sequence_logits(self, pooled: torch.Tensor) -> torch.Tensor:
        """(B, T, FEATURES) pooled features -> (B, T) puncture logits (the recurrent head)."""
        seq, _ = self.gru(pooled)
        return self.head(seq)[..., 0]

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
        pooled = self.pool(fmap).view(b, k, -1)
        if early is not None:
            pooled = torch.cat([self.pool(early).view(b, t - k, -1), pooled], 1)
        logits = self.sequence_logits(pooled)
        if not reconstruct:
            return logits
        return logits, self.decoder(fmap).view(b, k, 3, CROP, CROP)

    @torch.no_grad()
    def step(self, frame: torch.Tensor, hidden: torch.Tensor | None):
        """One 7 Hz step at inference: (B, 3, 224, 224) -> (probability (B,), new hidden)."""
        feat = self.pool(self._features(frame))[:, None]
        seq, hidden = self.gru(feat, hidden)
        return torch.sigmoid(self.head(seq)[:, 0, 0]), hidden

    def for_inference(self, bf16: bool | None = None, device: torch.device | None = None) -> "PunctureNet":
        """An inference-only copy for :meth:`step` (issue 3, part 6: the 7 Hz step on a CPU): the
        encoder's BatchNorms folded into its convolutions, channels_last, bfloat16 where native
        (:func:`rvc.perception.tip_net.for_inference`); same outputs up to rounding."""
        net = copy.deepcopy(self).eval()
        net.encoder = for_inference(net.encoder, bf16, device)
        return net if device is None else net.to(device)


def step_bce(logits, labels, mask=None) -> torch.Tensor:
    """Binary cross-entropy on the per-step labels, over the steps ``mask`` keeps (all by default)."""
    bce = F.binary_cross_entropy_with_logits(logits, labels.float(), reduction="none")
    if mask is None:
        return bce.mean()
    return (bce * mask).sum() / mask.sum().clamp(min=1.0)


def puncture_loss(logits, labels, recon, clips, mask=None, recon_weight: float = 1.0) -> torch.Tensor:
    """The paper's loss: binary cross-entropy on the per-step labels plus the squared reconstruction error."""
    return step_bce(logits, labels, mask) + recon_weight * F.mse_loss(recon, clips)
