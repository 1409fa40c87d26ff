"""Run-time vein-puncture detection (paper: "Cannulation and Detecting Vein Puncture").

Activated once the needle touches the vein, the detector is fed every camera
frame with the tip pixel the tip detector found.  It keeps its own 7 Hz
schedule from the frame timestamps (a step on the first frame at or after each
tick of a 7 Hz grid, as the network was trained), slowed for an insertion
slower than the slowest the network was trained on (0.05 mm/s, models/puncture_net.md)
so that each step still sees as much travel as in training: at 0.025 mm/s the network
fired before the puncture in 19 of 48 campaign insertions at 7 Hz (out/trials_s42_slow;
on slow held-out events, 10 of 25: models/puncture_net.md).  It crops 224 x 224 around the
tip (kept inside the image) and steps the recurrent network with its hidden
state carried over.  A puncture is reported once the probability reaches
``threshold`` on ``consecutive`` network steps in a row (defaults 0.7 on 1
step, models/puncture_net.md: no early trigger on the 50 held-out events; in the
procedure the tip-retreat cue, rvc.perception.tip_motion, catches most punctures
first, and at 0.5 on 2 steps the network stopped insertions in tenting, before
any puncture, on 3 of 24 campaign sites, out/trials_s11).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rvc.perception.device import resolve_device
from rvc.perception.puncture_net import NETWORK_HZ, PunctureNet, crop_around
from rvc.perception.tip_net import image_tensor
from rvc.perception.weights import load_weights, shared_network
from rvc.types import Frame

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "models" / "puncture_net.pt"
PERIOD_S = 1.0 / NETWORK_HZ
SLOWEST_TRAINED_SPEED_M_S = 0.05e-3  # the training events' insertion speeds: 0.05-0.3 mm/s


def step_period_s(insert_speed_m_s: float | None) -> float:
    """Seconds between network steps for an insertion at ``insert_speed_m_s`` along the needle
    (None: unknown, the training rate)."""
    if insert_speed_m_s is None:
        return PERIOD_S
    if not (np.isfinite(insert_speed_m_s) and insert_speed_m_s > 0):
        raise ValueError(f"insertion speed must be positive, got {insert_speed_m_s!r}")
    return PERIOD_S * max(1.0, SLOWEST_TRAINED_SPEED_M_S / insert_speed_m_s)


@dataclass(frozen=True)
class PunctureReading:
    probability: float | None  # of the latest network step (None before the first)
    punctured: bool  # latched once detected, until reset()
    stepped: bool  # the network ran on this frame


class PunctureDetector:
    def __init__(self, weights: Path | None = None, threshold: float = 0.7, consecutive: int = 1,
                 bf16: bool | None = None, stops_insertion: bool = False, device: str | torch.device | None = None):
        """``stops_insertion``: whether a fire ends the insertion (the paper's system) or only shows and
        logs the probability.  Off by default: the shipped network's probability climbs with the
        insertion's time, and on eight eyes (session 16, `rvc trials --eyes 8 --per-eye 6`) its fire
        came first in 10 insertions, 8 of them in free space after a false contact; advisory, 32 / 48
        against 29 / 48 (its stops outside the lumen became 3 holds in the lumen, caught by the
        tip-retreat cue, and 6 insertion caps: explained stops instead of holds claiming a puncture).
        ``device``: :func:`rvc.perception.device.resolve_device` (bfloat16 only on a CPU that has it)."""
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold!r}")
        if consecutive < 1:
            raise ValueError(f"consecutive must be >= 1, got {consecutive!r}")
        self.device = resolve_device(device)
        weights = Path(weights or DEFAULT_WEIGHTS)
        self.net = shared_network([weights], ("puncture", bf16, str(self.device)),
                                  lambda: load_weights(PunctureNet(), weights).for_inference(bf16, self.device))
        self.threshold, self.consecutive, self.stops_insertion = threshold, consecutive, bool(stops_insertion)
        self.reset()

    def reset(self, insert_speed_m_s: float | None = None) -> None:
        """Forget the sequence: call when the insertion (contact) starts, with its speed along the
        needle (:func:`step_period_s`)."""
        self.period_s = step_period_s(insert_speed_m_s)
        self._hidden: torch.Tensor | None = None
        self._due: float | None = None
        self._last_t: float | None = None
        self._probability: float | None = None
        self._run = 0
        self._punctured = False

    def update(self, frame: Frame, tip_px) -> PunctureReading:
        """Feed one camera frame and the tip pixel (u, v) in it."""
        image = frame.image
        if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected an H x W x 3 uint8 frame, got {getattr(image, 'shape', None)} "
                             f"{getattr(image, 'dtype', type(image).__name__)}")
        if not np.isfinite(frame.t):
            raise ValueError(f"frame time must be finite, got {frame.t!r}")
        if self._last_t is not None and frame.t <= self._last_t:
            raise ValueError(f"frame time {frame.t} is not after the previous frame's {self._last_t}")
        u, v = (float(x) for x in tip_px)
        if not (np.isfinite(u) and np.isfinite(v)):
            raise ValueError(f"tip pixel must be finite, got {tip_px!r}")
        self._last_t = frame.t
        if self._due is None:
            self._due = frame.t
        elif frame.t < self._due - 1e-6:
            return PunctureReading(self._probability, self._punctured, False)
        self._due += self.period_s * (np.floor((frame.t - self._due + 1e-6) / self.period_s) + 1)  # next tick after t
        crop = crop_around(image, (u, v))
        p, self._hidden = self.net.step(image_tensor(crop, self.device), self._hidden)
        self._probability = float(p[0])
        self._run = self._run + 1 if self._probability >= self.threshold else 0
        self._punctured = self._punctured or self._run >= self.consecutive
        return PunctureReading(self._probability, self._punctured, True)
