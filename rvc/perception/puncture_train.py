"""Training of the recurrent puncture network on rendered puncture events (paper:
"Cannulation and Detecting Vein Puncture").

Reads a folder written by :func:`rvc.sim.sequences.write_puncture_set` (one
``event_NNNN.npz`` of 30 Hz 224 x 224 crops per event); it never touches the
simulator.  Each training clip is up to HORIZON = 15 steps of the video sub-sampled
from 30 Hz to 7 Hz (the first frame at or after each step of a 7 Hz grid, as the
run-time detector steps), starting at a random time from a second before the
insertion began (when the run-time detector is reset) to shortly before the
event's end; steps past the end are masked out of the loss.  The random start
keeps the number of steps since the clip began from predicting the label (a
clip that always ended just past the puncture taught "late in the clip means
punctured", which fired on nothing at run time).  A step is labelled 1 once its
frame is at least one network period past the true puncture, i.e. 1-2 network
frames after the event (the paper: this keeps the network from triggering
early).  The loss is the paper's binary cross-entropy plus the reconstruction
error of the training-only decoder.  Augmentations, the same for every frame of a clip: hue and
brightness jitter, small shifts, rotations and mirroring; pixel dropout per
frame.  Reproducible: a fixed seed drives every random choice.

Two stages, so that a CPU can train it: :func:`train_puncture_head` starts the
encoder from the tip network (same kind of images), freezes it, caches the
pooled features of every frame once (as rendered and in random looks) and
trains the recurrent head on clips of them (minutes); :func:`train_puncture`
then trains end to end with the paper's loss (hours on a CPU).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from rvc.perception.device import describe, resolve_device
from rvc.perception.puncture_detector import step_period_s
from rvc.perception.puncture_net import CROP, HORIZON, NETWORK_HZ, PunctureNet, puncture_loss, step_bce
from rvc.perception.tip_net import TipNet
from rvc.perception.weights import load_weights, save_weights

LEAD_S = 1.0  # clips start up to this long before the insertion began
GRAD_STEPS = 6  # encoder gradients through the last 6 of the 15 steps: about 1.8x the clips per CPU second


@dataclass
class PunctureEvent:
    crops: np.ndarray  # (T, 224, 224, 3) uint8
    t: np.ndarray  # (T,) frame times, s
    puncture_time: float  # inf: a negative event (an insertion that never punctures)
    insert_t: float  # time of the first frame of the insertion
    period_s: float  # network step period for the event's insertion speed (as the run-time detector steps)


def load_puncture_set(folder: Path, n: int | None = None) -> list[PunctureEvent]:
    """The first ``n`` (all by default) events of a rendered puncture set."""
    files = sorted(Path(folder).glob("event_*.npz"))[:n]
    if not files:
        raise ValueError(f"{folder}: no event_*.npz puncture events (render them with `rvc dataset puncture`)")
    events = []
    for f in files:
        with np.load(f) as d:
            events.append(PunctureEvent(d["crops"], d["t"], float(d["puncture_time"]), float(d["t"][int(d["insert_index"])]),
                                        step_period_s(float(d["speed"]) if "speed" in d else None)))
    return events


def sample_clip(ev: PunctureEvent, rng: np.random.Generator):
    """Frame indices (HORIZON,) of a clip stepped at the event's network period (7 Hz, slower for
    an insertion slower than the training speeds: :func:`step_period_s`) from a random start, its
    labels and its mask (HORIZON,): 1 for the steps within the event, 0 for those past its last frame."""
    onset = ev.puncture_time + 1.0 / NETWORK_HZ
    lo = max(float(ev.t[0]), ev.insert_t - LEAD_S)
    start = rng.uniform(lo, max(lo, float(ev.t[-1]) - 2.0 * ev.period_s))
    grid = start + np.arange(HORIZON) * ev.period_s
    mask = (grid <= ev.t[-1] + 1e-9).astype(np.float32)
    idx = np.clip(np.searchsorted(ev.t, grid - 1e-6), 0, len(ev.t) - 1)
    return idx, (ev.t[idx] >= onset - 1e-9).astype(np.float32) * mask, mask


def augment_clip(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One random look for a whole clip (shift, rotation, mirror, hue, brightness) and pixel dropout per frame."""
    c = CROP / 2
    m = cv2.getRotationMatrix2D((c, c), rng.uniform(-12, 12), rng.uniform(0.93, 1.07))
    m[:, 2] += rng.uniform(-6, 6, 2)
    flip, hue = rng.uniform() < 0.5, int(rng.integers(-8, 9))
    alpha, beta = rng.uniform(0.8, 1.2), rng.uniform(-15, 15)
    drop_p = rng.uniform(0, 0.02)
    out = np.empty_like(frames)
    for k, f in enumerate(frames):
        g = cv2.warpAffine(f, m, (CROP, CROP), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        g = g[:, ::-1] if flip else g
        hsv = cv2.cvtColor(np.ascontiguousarray(g), cv2.COLOR_RGB2HSV)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + hue) % 180).astype(np.uint8)
        g = cv2.convertScaleAbs(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), alpha=alpha, beta=beta)
        g[rng.uniform(size=g.shape[:2]) < drop_p] = 0
        out[k] = g
    return out


def clips_tensor(clips: np.ndarray) -> torch.Tensor:
    """(B, T, H, W, 3) uint8 -> (B, T, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(clips)).permute(0, 1, 4, 2, 3).float() / 255.0


def encoder_from_tip_net(net: PunctureNet, tip_weights: Path) -> None:
    """Start the puncture encoder from the tip network's ResNet-18 (trained on the same kind of images)."""
    tip = load_weights(TipNet(), tip_weights)
    layers = [tip.stem[0], tip.stem[1], None, None, tip.layer1, tip.layer2, tip.layer3, tip.layer4]
    for dst, src in zip(net.encoder, layers):
        if src is not None:
            dst.load_state_dict(src.state_dict())


@torch.no_grad()
def cache_features(net: PunctureNet, events: list[PunctureEvent], looks: int, rng: np.random.Generator,
                   log=print, device: torch.device | None = None) -> list[list[np.ndarray]]:
    """Pooled encoder features (T, FEATURES) of every frame of every event, per look: look 0 as
    rendered, each further one a random :func:`augment_clip` look of the whole event; the encoder
    runs on ``device`` (default the CPU)."""
    device = device or torch.device("cpu")
    fast = net.for_inference(None, device)
    out, t0 = [], time.time()
    for i, ev in enumerate(events):
        per_look = []
        for look in range(looks):
            crops = ev.crops if look == 0 else augment_clip(ev.crops, rng)
            per_look.append(np.concatenate([fast.pool(fast._features(clips_tensor(crops[None, k:k + 16])[0].to(device)))
                                            .float().cpu().numpy()
                                            for k in range(0, len(crops), 16)]))
        out.append(per_look)
        if (i + 1) % 20 == 0 or i + 1 == len(events):
            log(f"puncture features: {i + 1}/{len(events)} events x {looks} looks ({time.time() - t0:.0f} s)")
    return out


def _optimise(opt, sched, loss, logits, labels, mask) -> tuple[float, float]:
    """One optimiser and schedule step; returns the loss and the step accuracy over the unmasked steps."""
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()
    hits = ((logits.detach() > 0) == (labels > 0.5)).float() * mask
    return loss.item(), float(hits.sum() / mask.sum())


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]


def train_puncture_head(train_dir: Path, out: Path, encoder_init: Path, steps: int, n: int | None = None,
                        batch: int = 32, lr: float = 3e-3, seed: int = 0, looks: int = 3, log=print,
                        device: str | torch.device | None = None) -> dict:
    """Stage 1: the encoder from the tip weights ``encoder_init``, frozen; the GRU and head
    trained with the paper's binary cross-entropy on clips of cached features (the
    reconstruction term only trains the encoder, so it is left to :func:`train_puncture`).
    ``device``: :func:`rvc.perception.device.resolve_device`."""
    if steps < 1 or batch < 1 or looks < 1:
        raise ValueError(f"steps, batch and looks must be >= 1, got {steps}, {batch}, {looks}")
    device = resolve_device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    events = load_puncture_set(train_dir, n)
    net = PunctureNet()
    encoder_from_tip_net(net, encoder_init)
    net.eval()
    cache = Path(train_dir) / f"features_{_digest(encoder_init)}_{len(events)}x{looks}_seed{seed}.npz"
    if cache.is_file():
        with np.load(cache) as d:
            feats = [[d[f"e{i}_l{k}"] for k in range(looks)] for i in range(len(events))]
        log(f"puncture features: read from {cache}")
    else:
        feats = cache_features(net, events, looks, np.random.default_rng([seed, 1]), log, device)  # own stream: the
        np.savez(cache, **{f"e{i}_l{k}": f for i, per in enumerate(feats) for k, f in enumerate(per)})  # same clips either way
    net.to(device)
    params = list(net.gru.parameters()) + list(net.head.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    t0, recent = time.time(), []
    net.gru.train()
    for step in range(1, steps + 1):
        xs, ys, ms = [], [], []
        for e in rng.integers(0, len(events), batch):
            idx, y, m = sample_clip(events[e], rng)
            xs.append(feats[e][int(rng.integers(looks))][idx])
            ys.append(y)
            ms.append(m)
        x, y, m = (torch.from_numpy(np.stack(a)).to(device) for a in (xs, ys, ms))
        logits = net.sequence_logits(torch.nn.functional.dropout(x, 0.1, training=True))
        loss = step_bce(logits, y, m)
        recent.append(_optimise(opt, sched, loss, logits, y, m))
        if step % 100 == 0 or step == steps:
            mean_loss, acc = (float(v) for v in np.mean(recent, axis=0))
            recent.clear()
            log(f"puncture head step {step}/{steps} loss {mean_loss:.3f} step-accuracy {acc:.3f} ({time.time() - t0:.0f} s)")
    save_weights(net, out)
    return {"stage": "head", "steps": steps, "batch": batch, "lr": lr, "seed": seed, "events": len(events),
            "looks": looks, "encoder_init": str(encoder_init), "final_loss": round(mean_loss, 4), "device": describe(device),
            "train_seconds": round(time.time() - t0, 1)}


def train_puncture(train_dir: Path, out: Path, steps: int, n: int | None = None, batch: int = 2, lr: float = 1e-3,
                   seed: int = 0, init: Path | None = None, encoder_init: Path | None = None,
                   grad_steps: int | None = GRAD_STEPS, save_every: int = 50, log=print,
                   device: str | torch.device | None = None) -> dict:
    """Train from scratch (or from ``init``; or with the encoder from the tip weights ``encoder_init``),
    saving to ``out`` every ``save_every`` steps and at the end; return training facts.  Encoder
    gradients flow through the last ``grad_steps`` steps of each clip (None: all).  ``device``:
    :func:`rvc.perception.device.resolve_device`."""
    if steps < 1 or batch < 1:
        raise ValueError(f"steps and batch must be >= 1, got steps={steps}, batch={batch}")
    device = resolve_device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    events = load_puncture_set(train_dir, n)
    net = PunctureNet() if init is None else load_weights(PunctureNet(), init)
    if encoder_init is not None:
        encoder_from_tip_net(net, encoder_init)
    net.to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps,
                                                pct_start=min(0.3, max(0.1, 2.0 / steps)))  # >= 2 warm-up steps
    log(f"puncture training: {len(events)} events, {sum(len(e.t) for e in events)} frames, {steps} steps of "
        f"{batch} clips x {HORIZON} steps (encoder gradients through the last {grad_steps or HORIZON}); "
        f"checkpoints to {out} every {save_every} steps")
    t0, recent = time.time(), []
    net.train()
    for step in range(1, steps + 1):
        clips, labels, masks = [], [], []
        for e in rng.integers(0, len(events), batch):
            idx, y, m = sample_clip(events[e], rng)
            clips.append(augment_clip(events[e].crops[idx], rng))
            labels.append(y)
            masks.append(m)
        x, y, m = (t.to(device) for t in (clips_tensor(np.stack(clips)), torch.from_numpy(np.stack(labels)),
                                          torch.from_numpy(np.stack(masks))))
        logits, recon = net(x, reconstruct=True, grad_steps=grad_steps)
        loss = puncture_loss(logits, y, recon, x[:, HORIZON - recon.shape[1]:], m)
        recent.append(_optimise(opt, sched, loss, logits, y, m))
        if step % 10 == 0 or step == steps:
            mean_loss, acc = (float(v) for v in np.mean(recent, axis=0))
            recent.clear()
            log(f"puncture step {step}/{steps} loss {mean_loss:.3f} step-accuracy {acc:.3f} "
                f"lr {sched.get_last_lr()[0]:.2e} ({time.time() - t0:.0f} s)")
        if step % save_every == 0 or step == steps:
            save_weights(net, out)
    return {"steps": steps, "batch": batch, "lr": lr, "seed": seed, "events": len(events), "grad_steps": grad_steps,
            "init": None if init is None else str(init), "encoder_init": None if encoder_init is None else str(encoder_init),
            "final_loss": round(mean_loss, 4), "device": describe(device), "train_seconds": round(time.time() - t0, 1)}
