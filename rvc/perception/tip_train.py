"""Training of the needle-tip network on a rendered tip set (paper: needle tip detection).

Reads a folder written by :func:`rvc.sim.datasets.write_tip_set` (PNG images
and ``labels.jsonl``); it never touches the simulator.  Augmentations are the
paper's: random crop-and-resize near the tip (the out-of-focus look and scale
changes), random rotations, pixel dropout and hue jitter.  Training runs on
crops around the tip (the network is fully convolutional; it tracks on crops
at run time).  Reproducible: a fixed seed drives every random choice.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from rvc.perception.device import describe, resolve_device
from rvc.perception.tip_net import TipNet, bf16_supported, tip_loss
from rvc.perception.weights import load_weights, save_weights

CROP = 128  # the run-time tracking crop (rvc.perception.tip_detector)


def load_tip_set(*folders: Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Images (RGB uint8) and their (u, v) labels, of every tip set in ``folders`` together."""
    images, labels = [], []
    for folder in folders:
        if not (Path(folder) / "labels.jsonl").is_file():
            raise ValueError(f"{folder}: no labels.jsonl (a tip set from `rvc dataset tip`)")
        rows = [json.loads(x) for x in (Path(folder) / "labels.jsonl").read_text().splitlines()]
        if not rows:
            raise ValueError(f"{folder}: empty tip set")
        images += [cv2.cvtColor(cv2.imread(str(Path(folder) / r["file"])), cv2.COLOR_BGR2RGB) for r in rows]
        labels += [[r["u"], r["v"]] for r in rows]
    return images, np.array(labels, np.float32)


def augment(image: np.ndarray, uv: np.ndarray, rng: np.random.Generator, crop: int = CROP):
    """One augmented crop and its label: rotation and scale about the tip, a random
    placement of the tip in the crop, hue jitter and pixel dropout."""
    angle = rng.uniform(-180, 180)
    scale = float(np.exp(rng.uniform(np.log(0.55), np.log(1.5))))
    target = rng.uniform(12, crop - 12, 2)
    m = cv2.getRotationMatrix2D((float(uv[0]), float(uv[1])), angle, scale)
    m[:, 2] += target - uv
    out = cv2.warpAffine(image, m, (crop, crop), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)  # no mirrored ghost tips
    hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + int(rng.integers(-8, 9))) % 180).astype(np.uint8)
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    out = cv2.convertScaleAbs(out, alpha=rng.uniform(0.8, 1.2), beta=rng.uniform(-15, 15))
    drop = rng.uniform(size=out.shape[:2]) < rng.uniform(0, 0.02)
    out[drop] = 0
    return out, target.astype(np.float32)


def to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255.0


def train_tip(train_dir: Path, out: Path, steps: int, batch: int = 16, lr: float = 2e-3, seed: int = 0,
              log=print, init: Path | None = None, crop: int = CROP, bf16: bool | None = None,
              device: str | torch.device | None = None, extra_dirs: tuple[Path, ...] = ()) -> dict:
    """Train from scratch (or continue from the weights ``init``) on ``crop`` px crops of the tip sets
    ``train_dir`` and ``extra_dirs`` together; save to ``out``; return training facts.  ``bf16`` (None:
    where the device has it natively) runs the forward pass under bfloat16 autocast, about 1.7 x faster
    per step on AMX; the loss and the weights stay float32.  ``device``: :func:`rvc.perception.device.resolve_device` (the
    augmentation stays on the CPU, the network steps on the device)."""
    device = resolve_device(device)
    if bf16 is None:
        bf16 = bf16_supported() if device.type == "cpu" else torch.cuda.is_bf16_supported()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    images, labels = load_tip_set(train_dir, *extra_dirs)
    net = (TipNet() if init is None else load_weights(TipNet(), init)).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    t0 = time.time()
    net.train()
    for step in range(1, steps + 1):
        idx = rng.integers(0, len(images), batch)
        pairs = [augment(images[i], labels[i], rng, crop) for i in idx]
        x = to_tensor([p[0] for p in pairs]).to(device)
        uv = torch.from_numpy(np.stack([p[1] for p in pairs])).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            logits = net(x)
        loss = tip_loss(logits.float(), uv[:, 0], uv[:, 1])
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 25 == 0 or step == steps:
            log(f"tip step {step}/{steps} loss {loss.item():.3f} ({time.time() - t0:.0f} s)")
        if step % 200 == 0 and step < steps:  # a checkpoint, so a stopped run still leaves weights
            save_weights(net, out)
    save_weights(net, out)
    return {"steps": steps, "batch": batch, "crop": crop, "bf16": bf16, "device": describe(device), "lr": lr, "seed": seed,
            "init": None if init is None else str(init),
            "train_images": len(images), "train_sets": [str(d) for d in (train_dir, *extra_dirs)],
            "train_seconds": round(time.time() - t0, 1)}
