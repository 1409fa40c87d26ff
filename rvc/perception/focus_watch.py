"""Eye motion under a needle in the tissue, from the retina's focus (insertion and hold).

The paper holds the needle in the vein for the injection and leaves the eye's breathing
motion to future work (PHYSICS.md: cyclic, tens of um to about 100 um, mostly
vertical).  A monocular image barely shows vertical motion as a shift, but the
microscope is focused on the retina with a depth of field of tens of um: when the eye
rises or sinks the whole retina blurs or sharpens.  :class:`FocusWatch` measures the
sharpness (variance of the Laplacian) of each tile of a grid over the frame against the
first frames of the insertion and takes the median of the ratios, so that a local change (the
needle, glare, debris over a few tiles) does not count and a global one (focus) does.  It
fires when the median ratio has moved ``threshold`` or more from 1 on ``consecutive``
frames: the needle no longer moves with the vessel as planned and must come out before
the vessel wall is cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

GRID = (6, 8)  # tile rows, columns


@dataclass(frozen=True)
class FocusReading:
    change: float | None  # median relative change of tile sharpness since the reference (None: building it)
    fired: bool


def tile_sharpness(image: np.ndarray, grid: tuple[int, int] = GRID) -> np.ndarray:
    """Variance of the Laplacian of the grey image in each tile of a ``grid`` (rows, columns)."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    lap = cv2.Laplacian(grey, cv2.CV_32F)  # float output straight from the uint8 image
    rows, cols = grid
    h, w = (lap.shape[0] // rows) * rows, (lap.shape[1] // cols) * cols
    tiles = lap[:h, :w].reshape(rows, h // rows, cols, w // cols)
    return tiles.var(axis=(1, 3)).ravel()


class FocusWatch:
    """Fires when the retina's focus has changed by ``threshold`` (relative, median over
    tiles) on ``consecutive`` frames since the median of the first ``reference_frames``."""

    def __init__(self, threshold: float = 0.12, consecutive: int = 3, reference_frames: int = 5):
        if not 0 < threshold < 1 or consecutive < 1 or reference_frames < 1:
            raise ValueError(f"bad focus-watch parameters: threshold={threshold}, consecutive={consecutive}, "
                             f"reference_frames={reference_frames}")
        self.threshold, self.consecutive, self.reference_frames = threshold, consecutive, reference_frames
        self.reset()

    def reset(self) -> None:
        self._building: list[np.ndarray] = []
        self._reference: np.ndarray | None = None
        self._run = 0

    def update(self, image: np.ndarray) -> FocusReading:
        s = tile_sharpness(image)
        if self._reference is None:
            self._building.append(s)
            if len(self._building) == self.reference_frames:
                self._reference = np.maximum(np.median(self._building, axis=0), 1e-6)
            return FocusReading(None, False)
        change = float(np.median(s / self._reference) - 1.0)
        self._run = self._run + 1 if abs(change) >= self.threshold else 0
        return FocusReading(change, self._run >= self.consecutive)
