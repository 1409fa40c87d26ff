"""Simulated top-down microscope: the images every perception network sees.

Camera (PHYSICS.md: 640 x 480 RGB, 30 Hz, top-down monocular; optical axis a
few degrees off robot Z): an orthographic view along the unit optical axis
``a`` (looking down), tilted from -Z by ``tilt_deg`` toward ``tilt_azimuth_deg``.
The image axes ``e_u`` (right) and ``e_v`` (down) are perpendicular to ``a``;
at ``rotation_deg = 0`` they are +X and -Y carried by the tilt, and
``rotation_deg`` turns them about ``a`` (a positive angle turns the picture
counter-clockwise on screen).  A world point ``P`` lands at::

    u = 320 + s * e_u . (P - O) + shift_u,   v = 240 + s * e_v . (P - O) + shift_v

with ``s = px_per_mm * 1000`` px/m, ``O = center_w`` (on the focus plane) and
pixel (0, 0) the centre of the top-left pixel.  Lowering the needle by ``dz``
along robot Z moves it in the image by ``s * sin(tilt) * dz`` (the orthographic
image of the tilt; ``s * tan(tilt) * dz`` to within 0.14 % at 3 degrees), away
from the tilt azimuth: the drift that makes the paper re-align in XY while
lowering (navigation logic).

What the picture contains (paper: contact, puncture and tip detection
sections; PHYSICS.md, "what the camera shows"):

* the painted retina (:mod:`rvc.sim.retina_texture`) ray-cast along ``a`` onto
  the cup and the vessels, with depth-of-field blur from the height above the
  focus plane (``|h| / blur_um_per_px`` px of sigma), moved by breathing;
* the dimple where the tip presses and the pop at puncture;
* light-pipe illumination: a vignetted spot that wanders slowly and a few
  moving specular glints on the wet tissue;
* the needle's shadow along the light direction, offset by height * cot(elevation)
  and softer the higher the needle, meeting the tip at contact;
* the silver-coated glass needle, anti-aliased with sub-pixel accuracy, with
  cylinder shading and highlights, dimmed and tinted where inside a vessel,
  blurred by its own height above focus (sharp tip, blurred shaft);
* sensor noise and JPEG compression.

Everything is deterministic in (eye, seed, scene, camera).
"""

from __future__ import annotations

import struct
import zlib
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from rvc.config import MicroscopeConfig
from rvc.sim.eye import Eye
from rvc.sim.retina_texture import paint_retina

WIDTH, HEIGHT = 640, 480
U0, V0 = 320.0, 240.0
MARGIN = 40  # background rendered beyond the frame, for blur and breathing shifts
BG_SIGMAS = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0)  # depth-of-field stack of the background
BAND_SIGMAS = (0.0, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0)  # blur bands of needle and shadow
BAND_CELL = (1, 1, 2, 4, 8, 16, 32, 64)  # px per grid cell of each band (blurred there by ~1 cell)
COARSE = 8  # bands with cells this wide or wider end on this grid, folded into the illumination
DH_STEP_M = 8e-6  # breathing focus changes are cached in these steps (0.11 px of sigma at 70 um/px)
SHADOW_DARKNESS = 0.6  # share of the light the needle blocks (the rest is scattered light)
PENUMBRA = 0.04  # shadow blur sigma per metre of travel along the light (the light pipe's size)
SHADOW_STEP_M = 40e-6  # shadow sampling along the lower needle: resolves its bends over vessels
SHADOW_DENSE_M = 2.5e-3  # ... this far up the needle (beyond, the shadow is too soft to show them)
NEEDLE_OPACITY = 0.97
INSIDE_TINT = np.array([25.0, 22.0, 80.0], np.float32)  # BGR of the needle seen through blood
LUT_N = 25  # cross-section samples of the needle shading
ATLAS_GAP = 4  # empty rows between band grids stacked in one image (more than the blur reaches)
N_GLINTS = 5
GAIN_CODE = 160.0  # the illumination gain travels as uint8 gain * GAIN_CODE (0.6 % steps, up to 1.59)
NOISE_PAD = 1024  # the noise bank has this many rows more than a frame; each frame takes a seeded band
CODEC_SEAM = 240  # the frame is coded as two halves in parallel, split on this row (a multiple of 16)


# ============================================================== camera model
@dataclass(frozen=True, eq=False)
class CameraState:
    """Where the microscope looks: magnification, axis tilt, image rotation,
    ``center_w`` (3,) the world point on the focus plane at the image centre
    and ``shift_px`` (2,) an extra image shift (a bumped microscope)."""

    px_per_mm: float
    tilt_deg: float
    tilt_azimuth_deg: float
    rotation_deg: float
    center_w: np.ndarray
    shift_px: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self):
        for name, n in (("center_w", 3), ("shift_px", 2)):
            v = np.array(getattr(self, name), dtype=float).reshape(n)
            v.flags.writeable = False
            object.__setattr__(self, name, v)

    @classmethod
    def from_config(cls, cfg: MicroscopeConfig, center_w, shift_px=(0.0, 0.0)) -> "CameraState":
        """Camera of ``cfg`` whose optical axis passes through ``center_w``; the
        caller puts that point at the retina plus ``cfg.focus_offset_um``."""
        return cls(cfg.px_per_mm, cfg.tilt_deg, cfg.tilt_azimuth_deg, cfg.rotation_deg, center_w, shift_px)

    @property
    def scale(self) -> float:
        """Pixels per metre."""
        return self.px_per_mm * 1e3

    @property
    def key(self) -> tuple:
        """Hashable identity (the renderer caches per camera state)."""
        return (float(self.px_per_mm), float(self.tilt_deg), float(self.tilt_azimuth_deg), float(self.rotation_deg),
                *self.center_w.tolist(), *self.shift_px.tolist())


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation of ``v`` about the unit ``axis``."""
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)


@lru_cache(maxsize=64)
def _axes(tilt_deg: float, azimuth_deg: float, rotation_deg: float):
    t, phi, rot = np.radians([tilt_deg, azimuth_deg, rotation_deg])
    a = np.array([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), -np.cos(t)])
    k = np.cross([0.0, 0.0, -1.0], a)
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    if np.linalg.norm(k) > 1e-12:  # the minimal rotation that tilts -Z onto a
        k /= np.linalg.norm(k)
        ex, ey = _rotate(ex, k, t), _rotate(ey, k, t)
    eu = np.cos(rot) * ex + np.sin(rot) * ey
    ev = -np.sin(rot) * ex + np.cos(rot) * ey
    for v in (a, eu, ev):
        v.flags.writeable = False
    return a, eu, ev


def camera_axes(cam: CameraState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(a, e_u, e_v)``: optical axis (looking down) and image right/down axes, a right-handed frame."""
    return _axes(float(cam.tilt_deg), float(cam.tilt_azimuth_deg), float(cam.rotation_deg))


def project(cam: CameraState, points_w) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points (N, 3), orthographic along the optical axis."""
    p = np.asarray(points_w, float).reshape(-1, 3) - cam.center_w
    _, eu, ev = camera_axes(cam)
    return np.stack([U0 + cam.scale * (p @ eu), V0 + cam.scale * (p @ ev)], axis=1) + cam.shift_px


def height_above_focus(cam: CameraState, points_w) -> np.ndarray:
    """Distance (N,) of world points above the focus plane, along the optical axis (m)."""
    a, _, _ = camera_axes(cam)
    return -(np.asarray(points_w, float).reshape(-1, 3) - cam.center_w) @ a


# ================================================================== the scene
@dataclass
class RenderScene:
    """What the world shows the microscope at time ``t`` (world frame, metres).

    ``needle_points`` run from the tip (index 0) back through the elbow and up
    the shaft, with outer diameters ``needle_diameter`` and ``needle_inside``
    marking points inside a vessel.  ``dimple_xy``/``pop_xy`` are in the eye's
    rest frame (world XY minus ``eye_offset``), the eye being moved rigidly by
    ``eye_offset`` (breathing).  ``pop_intensity`` in [0, 1] is the decaying
    puncture transient.
    """

    t: float
    needle_points: np.ndarray
    needle_diameter: np.ndarray
    needle_inside: np.ndarray | None = None
    dimple_xy: np.ndarray | None = None
    dimple_depth_m: float = 0.0
    dimple_radius_m: float = 0.0
    pop_xy: np.ndarray | None = None
    pop_intensity: float = 0.0
    eye_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))


# ================================================================== helpers
def _tent(sigma, levels, k):
    """Weight of blur level ``k`` (scalar or per element) when interpolating linearly between ``levels``."""
    lv = np.asarray(levels, np.float32)
    below = 1.0 / np.maximum(lv - np.r_[lv[0], lv[:-1]], 1e-6)  # 1 / (level - the one below)
    above = 1.0 / np.maximum(np.r_[lv[1:], lv[-1]] - lv, 1e-6)
    d = np.clip(sigma, lv[0], lv[-1]) - lv[k]
    return np.clip(1.0 - np.abs(d) * np.where(d < 0, below[k], above[k]), 0, 1)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; large sigmas on a downscaled copy (the same to the eye, much cheaper)."""
    f = int(max(1, sigma // 2))
    if f == 1:
        return cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), np.sqrt(max(sigma**2 / f**2 - 0.25, 0.25)), borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


@lru_cache(maxsize=1)
def _codec_pool() -> ThreadPoolExecutor:
    """One worker thread for the second half of the sensor-and-codec step."""
    return ThreadPoolExecutor(1, thread_name_prefix="rvc-codec")


@lru_cache(maxsize=4)
def _falloff(vignette: float) -> np.ndarray:
    """The objective's own radial fall-off on the coarse grid (a quarter of ``vignette`` at the corners)."""
    px = np.arange(WIDTH // COARSE) * COARSE + (COARSE - 1) / 2
    py = np.arange(HEIGHT // COARSE) * COARSE + (COARSE - 1) / 2
    rho2 = ((px[None, :] - U0) ** 2 + (py[:, None] - V0) ** 2) / (U0**2 + V0**2)
    return 1.0 - 0.25 * vignette * rho2**2


def _keep(shadow, alpha):
    """Share of the scene behind the needle that survives: frame <- frame * keep + needle colour."""
    keep = np.minimum(shadow, 1.0)
    keep *= -SHADOW_DARKNESS
    keep += 1.0
    a = np.minimum(alpha, 1.0)
    np.subtract(1.0, a, out=a)
    keep *= a
    return keep


def _gain_at(gain, uv):
    """The (BGR) illumination gain at pixel positions (G, 2), clamped to the frame."""
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, WIDTH - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, HEIGHT - 1)
    return gain[v, u] / GAIN_CODE


def _add_blobs(frame, uv, sigma, amp):
    """Add Gaussian spots (BGR amplitudes ``amp`` (G, 3)) at sub-pixel centres ``uv`` (G, 2)."""
    on = np.flatnonzero(np.max(amp, axis=1) > 0.5)
    if len(on) == 0:
        return
    uv, sigma, amp = uv[on], np.asarray(sigma, float)[on], amp[on].astype(np.float32)
    r = int(np.ceil(3 * float(np.max(sigma)))) + 1
    w = 2 * r + 2
    corner = np.floor(uv).astype(int) - r
    grid = corner[:, :, None] + np.arange(w)[None, None, :]  # (G, 2, w) pixel indices
    prof = np.exp(-((grid - uv[:, :, None]) ** 2) / (2 * sigma[:, None, None] ** 2)).astype(np.float32)
    spots = prof[:, 1, :, None, None] * prof[:, 0, None, :, None] * amp[:, None, None, :]  # (G, w, w, 3)
    for g, (x0, y0) in enumerate(corner):
        x1, y1, x2, y2 = max(x0, 0), max(y0, 0), min(x0 + w, WIDTH), min(y0 + w, HEIGHT)
        if x2 > x1 and y2 > y1:
            frame[y1:y2, x1:x2] += spots[g, y1 - y0:y2 - y0, x1 - x0:x2 - x0]


def _simplify(feat: np.ndarray, tol: float) -> np.ndarray:
    """Indices of the polyline vertices to keep: an interior vertex goes when it lies within
    ``tol`` of the chord of its neighbours in feature space (image position, radius, blur,
    inside flag, all in px), so the densely sampled tip becomes a few long strokes."""
    f = np.ascontiguousarray(feat.T)
    keep = np.arange(f.shape[1])
    for _ in range(5):
        if len(keep) < 3:
            break
        p0, p1, p2 = f[:, keep[:-2]], f[:, keep[1:-1]], f[:, keep[2:]]
        d = p2 - p0
        t = np.clip(np.einsum("ij,ij->j", p1 - p0, d) / np.maximum(np.einsum("ij,ij->j", d, d), 1e-12), 0, 1)
        e = p0 + t * d - p1
        drop = np.einsum("ij,ij->j", e, e) < tol * tol
        drop[1:] &= ~drop[:-1]  # never two neighbours in one pass
        if not drop.any():
            break
        keep = np.concatenate([keep[:1], keep[1:-1][~drop], keep[-1:]])
    return keep


@dataclass
class _Strokes:
    """A polyline split where its blur crosses a band level: piece ``i`` runs from
    ``a[i]`` to ``b[i]`` (columns: u, v, radius, sigma, weight; px) and lies in
    bands ``band[i]`` and ``band[i] + 1``."""

    a: np.ndarray
    b: np.ndarray
    band: np.ndarray
    owner: np.ndarray  # index of the original segment (for the shading table)


def _strokes(feat: np.ndarray) -> _Strokes:
    """Split the polyline ``feat`` (N, 5: u, v, radius, sigma, weight) where |sigma| crosses a band level."""
    n = len(feat)
    sg = feat[:, 3]
    lv = np.asarray(BAND_SIGMAS[1:])
    targets = np.concatenate([-lv[::-1], [0.0], lv])
    s0, ds = sg[:-1, None], sg[1:, None] - sg[:-1, None]
    t = (targets[None, :] - s0) / np.where(ds == 0, np.inf, ds)
    ok = (t > 1e-6) & (t < 1 - 1e-6)
    g = np.sort(np.concatenate([np.arange(n, dtype=float), (np.arange(n - 1)[:, None] + t)[ok]]))
    i = np.minimum(g.astype(int), n - 2)
    v = feat[i] + (g - i)[:, None] * (feat[i + 1] - feat[i])
    v[:, 3] = np.abs(v[:, 3])
    mid = 0.5 * (v[:-1, 3] + v[1:, 3])
    band = np.clip(np.searchsorted(np.asarray(BAND_SIGMAS), mid, side="right") - 1, 0, len(BAND_SIGMAS) - 1)
    return _Strokes(v[:-1], v[1:], band, i[:-1])


class _Canvas:
    """Accumulates blurred strokes: the needle as premultiplied BGR + alpha (4 channels) and
    the shadow strength (1 channel).  A band blurred by sigma is rasterised on cells of
    ``BAND_CELL`` px and blurred there by about one cell; narrow bands are upsampled into
    the full-resolution grids, wide ones (cells of COARSE px or more) go to a pyramid of
    coarse grids that is collapsed onto the COARSE grid, which is folded into the (also
    smooth) illumination."""

    def __init__(self):
        self.fine = (np.zeros((HEIGHT, WIDTH, 4), np.float32), np.zeros((HEIGHT, WIDTH), np.float32))
        self.levels = {f: (np.zeros((-(-HEIGHT // f), -(-WIDTH // f), 4), np.float32),
                           np.zeros((-(-HEIGHT // f), -(-WIDTH // f)), np.float32))
                       for f in sorted(set(BAND_CELL)) if f >= COARSE}
        self.fbox = None
        self.used = set()

    def add(self, layers, x0, y0, f):
        """Add band layers (needle, shadow; either may be None) whose cell (0, 0) covers frame
        pixels from (x0, y0), cells f px wide."""
        for dst, layer in zip(self.fine if f < COARSE else self.levels[f], layers):
            if layer is None:
                continue
            if f < COARSE:
                if f > 1:
                    layer = cv2.resize(layer, (layer.shape[1] * f, layer.shape[0] * f), interpolation=cv2.INTER_LINEAR)
                box = _add_clipped(dst, layer, x0, y0)
                if box is not None:
                    fb = self.fbox
                    self.fbox = box if fb is None else (min(fb[0], box[0]), min(fb[1], box[1]),
                                                        max(fb[2], box[2]), max(fb[3], box[3]))
            elif _add_clipped(dst, layer, x0 // f, y0 // f) is not None:
                self.used.add(f)

    def collapse(self):
        """The COARSE grids (needle, shadow) with every wide band upsampled onto them, or None."""
        if not self.used:
            return None
        fs = sorted(self.levels, reverse=True)
        for f, g in zip(fs[:-1], fs[1:]):
            if f in self.used:
                for src, dst in zip(self.levels[f], self.levels[g]):
                    up = cv2.resize(src, (src.shape[1] * 2, src.shape[0] * 2), interpolation=cv2.INTER_LINEAR)
                    dst += up[: dst.shape[0], : dst.shape[1]]
                    src[...] = 0
                self.used.add(g)
        self.used = set()
        return self.levels[COARSE]


def _add_clipped(dst, layer, x0, y0):
    """dst[y0:, x0:] += layer, clipped to dst; the touched box or None."""
    h, w = dst.shape[:2]
    x1, y1, x2, y2 = max(x0, 0), max(y0, 0), min(x0 + layer.shape[1], w), min(y0 + layer.shape[0], h)
    if x2 <= x1 or y2 <= y1:
        return None
    roi = dst[y1:y2, x1:x2]
    cv2.add(roi, layer[y1 - y0:y2 - y0, x1 - x0:x2 - x0], dst=roi)  # in place, faster than numpy
    return x1, y1, x2, y2


def _splat(canvas: _Canvas, needle: _Strokes, shadow: _Strokes, lut: np.ndarray) -> None:
    """Rasterise needle and shadow strokes into ``canvas``, band by band.

    Each tapered piece gets exact box-filtered coverage (flat cap at the tip, round
    joins) on the band's grid and is weighted by the linear interpolation between bands;
    each band layer is then blurred and added.  All band grids are stacked in one atlas:
    candidate cells come from a label mask per polyline (one quad per run of pieces of the
    same straight segment, labelled with the run's middle piece), the coverage of every
    cell is evaluated in one vectorised pass against its label and the label's two
    neighbours, and bands with the same blur in cell units are blurred together.
    """
    sizes = [len(needle.a), len(shadow.a)]
    nb = len(BAND_SIGMAS)
    a2 = np.concatenate([needle.a, shadow.a])
    b2 = np.concatenate([needle.b, shadow.b])
    band = np.concatenate([needle.band, shadow.band])
    owner = np.concatenate([needle.owner, shadow.owner + len(needle.a) + 1])  # distinct per job
    # each piece is drawn in its two bands; pairs sorted by band, then piece (needle before shadow)
    pl = np.concatenate([band, band + 1])
    pi = np.tile(np.arange(len(a2)), 2)
    order = np.lexsort((pi, pl))
    pl, pi = pl[order], pi[order]
    pi, pl = pi[pl < nb], pl[pl < nb]
    if len(pi) == 0:
        return
    # runs of up to 3 consecutive pieces of one straight segment in one band share a quad
    new = np.r_[True, (pl[1:] != pl[:-1]) | (owner[pi[1:]] != owner[pi[:-1]]) | (pi[1:] != pi[:-1] + 1)]
    run = np.cumsum(new) - 1
    new |= (np.arange(len(pi)) - np.flatnonzero(new)[run]) % 3 == 0
    rs = np.flatnonzero(new)
    re = np.r_[rs[1:], len(pi)] - 1
    first, last, rl = pi[rs], pi[re], pl[rs]
    label = pi[(rs + re) // 2]
    u = b2[last, :2] - a2[first, :2]
    lu = np.hypot(u[:, 0], u[:, 1])[:, None]
    u = np.where(lu > 1e-6, u / np.maximum(lu, 1e-6), [1.0, 0.0])
    nv = np.stack([-u[:, 1], u[:, 0]], axis=1)
    dirs = np.stack([nv - u, u + nv, u - nv, -u - nv], axis=1)  # (R, 4, 2)
    ends = np.stack([a2[first, :2], b2[last, :2], b2[last, :2], a2[first, :2]], axis=1)
    base = ends + dirs * np.stack([a2[first, 2], b2[last, 2], b2[last, 2], a2[first, 2]], axis=1)[..., None]
    # the band grids: bounds, origin (a multiple of the cell size f), size; then their rows in the atlas
    starts = np.flatnonzero(np.r_[True, rl[1:] != rl[:-1]])
    lvl = rl[starts]
    sig_g, f_g = np.asarray(BAND_SIGMAS)[lvl], np.asarray(BAND_CELL)[lvl]
    margin = (3 * sig_g + 2 * f_g)[:, None]
    lo = np.maximum(np.minimum.reduceat(base.min(axis=1), starts) - margin, -margin)
    hi = np.minimum(np.maximum.reduceat(base.max(axis=1), starts) + margin, np.array([WIDTH, HEIGHT]) + margin)
    org0 = (lo // f_g[:, None]).astype(int) * f_g[:, None]
    gsize = np.where(np.all(hi > lo, axis=1)[:, None], ((hi - org0) // f_g[:, None]).astype(int) + 2, 0)  # (gw, gh)
    row0 = np.concatenate([[0], np.cumsum(gsize[:, 1] + np.where(gsize[:, 1] > 0, ATLAS_GAP, 0))])
    width = max(int(gsize[:, 0].max()), 1)
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(rl)]))
    fp = f_g[group][:, None, None]
    # grid cell (i, j) has its centre at frame pixel (x0 + j f + (f - 1) / 2, y0 + i f + (f - 1) / 2);
    # the quad reaches 0.8 cell beyond the run on every side: every cell with coverage (its centre
    # within radius + half a cell) is inside it
    quad = (base + dirs * (0.8 * fp) - org0[group][:, None, :] - (fp - 1) / 2) / fp
    quad[..., 1] += row0[group][:, None]
    quads = list(np.round(quad * 16).astype(np.int32))
    live = (gsize[group, 1] > 0).tolist()
    cells_all, labels_all = [], []
    for j, runs in enumerate((np.flatnonzero(label < sizes[0]), np.flatnonzero(label >= sizes[0]))):
        runs = [r for r in runs.tolist() if live[r]]
        mask = np.zeros((int(row0[-1]), width), np.uint8 if len(runs) < 255 else np.uint16)
        for k, r in enumerate(runs):  # labelled 1, 2, ... in polyline order: the last drawn wins
            cv2.fillConvexPoly(mask, quads[r], k + 1, cv2.LINE_8, 4)
        if mask.dtype == np.uint8:
            nz = cv2.findNonZero(mask)  # much faster than numpy on integer masks
            nz = np.zeros((0, 2), np.int32) if nz is None else nz.reshape(-1, 2)
        else:
            yy, xx = np.nonzero(mask)
            nz = np.stack([xx, yy], axis=1)
        cells_all.append(nz)
        labels_all.append(label[np.asarray(runs, int)][mask[nz[:, 1], nz[:, 0]].astype(np.int64) - 1] if runs else
                          np.zeros(0, int))
    n0 = len(cells_all[0])
    nz = np.concatenate(cells_all)
    if len(nz) == 0:
        return
    job_c = (np.arange(len(nz)) >= n0).astype(int)
    grp = np.searchsorted(row0, nz[:, 1], side="right") - 1  # the band grid of each cell
    band_c, f_c = lvl[grp], f_g[grp]
    fc = f_c.astype(np.float32)
    px = (org0[grp, 0] + nz[:, 0] * f_c).astype(np.float32) + (fc - 1) / 2
    py = (org0[grp, 1] + (nz[:, 1] - row0[grp]) * f_c).astype(np.float32) + (fc - 1) / 2

    # every piece of both jobs in one float32 table (columns), plus an empty one (the last) for padding;
    # per-cell arrays are (3 candidates, cells): long inner loops keep numpy fast
    P0 = np.concatenate([needle.a, shadow.a, np.zeros((1, 5))]).T.astype(np.float32)
    P1 = np.concatenate([needle.b, shadow.b, np.zeros((1, 5))]).T.astype(np.float32)
    P0[:2, -1] = P1[:2, -1] = -1e6
    d = P1 - P0
    ln = np.hypot(d[0], d[1])
    dot = ln < 1e-3  # a piece seen end-on: any direction will do, its caps make a disc
    ln = np.where(dot, 0.0, ln)
    ux, uy = np.where(dot, 1.0, d[0] / np.maximum(ln, 1e-3)), np.where(dot, 0.0, d[1] / np.maximum(ln, 1e-3))
    slope = d[2:] / np.maximum(ln, 1e-3)  # radius, sigma, weight per px along the piece
    n_all = P0.shape[1]
    tip = np.zeros(n_all, bool)
    tip[[0, sizes[0]]] = True  # the first piece of each polyline starts at the tip: a flat cap
    band_all = np.concatenate([band, [-9]])
    job_all = np.concatenate([np.zeros(sizes[0], int), np.ones(sizes[1], int), [-1]])
    lab = np.concatenate(labels_all)
    seg = np.minimum(lab + np.array([[0], [-1], [1]]), n_all - 2)  # argmax ties go to the label
    bs = band_all[seg]
    ok = (seg >= 0) & ((bs == band_c) | (bs == band_c - 1)) & (job_all[seg] == job_c)
    seg = np.where(ok, seg, n_all - 1)
    # one gather of everything the candidates need: start, direction, length, radius, caps
    table = np.stack([P0[0], P0[1], ux, uy, ln, P0[2], slope[0], np.where(tip, -np.inf, 0.0),
                      np.where(tip, 0.5, 1e9)]).astype(np.float32)
    ax, ay, sux, suy, sln, ra, dr, lo_c, cap = table[:, seg]
    qx, qy = px - ax, py - ay
    along = qx * sux + qy * suy  # px from the piece start
    perp = qy * sux - qx * suy  # signed, along the image left normal (-uy, ux)
    tl = np.clip(along, 0, sln)
    inv_f = 1.0 / fc
    over = along - np.clip(along, lo_c, sln)
    dist = np.sqrt(over * over + perp * perp) * inv_f
    rr = (ra + tl * dr) * inv_f
    cov = np.clip(np.minimum(dist + 0.5, rr) - np.maximum(dist - 0.5, -rr), 0, 1)
    cov *= np.clip(along * inv_f + cap, 0, 1)
    k = np.argmax(cov, axis=0)
    cols = np.arange(len(nz))
    sk, tk = seg[k, cols], tl[k, cols]
    c = cov[k, cols] * _tent(P0[3, sk] + tk * slope[1, sk], BAND_SIGMAS, band_c)
    w = P0[4, sk] + tk * slope[2, sk]
    # needle: shading across the tube, dimmed and tinted toward the blood where inside a vessel
    nrm = np.clip(perp[k, cols] / np.maximum(rr[k, cols] * fc, 1e-3), -1, 1)
    across = np.round((nrm[:n0] + 1) * (LUT_N - 1) / 2).astype(int)
    col = lut[:, needle.owner[np.minimum(sk[:n0], sizes[0] - 1)], across]
    wn = w[:n0]
    col = col * (1 - 0.75 * wn) + wn * INSIDE_TINT[:, None]
    alpha = c[:n0] * (NEEDLE_OPACITY * (1 - 0.55 * wn))
    flat = nz[:, 1].astype(np.int64) * width + nz[:, 0]
    nd_atlas = np.zeros((int(row0[-1]) * width, 4), np.float32)  # premultiplied BGR, alpha
    nd_atlas[flat[:n0], :3] = (col * alpha).T
    nd_atlas[flat[:n0], 3] = alpha
    sh_atlas = np.zeros(int(row0[-1]) * width, np.float32)
    sh_atlas[flat[n0:]] = c[n0:] * w[n0:]
    nd_atlas = nd_atlas.reshape(-1, width, 4)
    sh_atlas = sh_atlas.reshape(-1, width)
    # blur in place, band groups with one sigma in cell units: the sigma-1 band on 1-px cells,
    # the wider ones by sqrt(1 - 0.25) cells (the cell's box and the upsampling add the rest)
    for sel, sigma in ((lvl == 1, 1.0), (lvl >= 2, float(np.sqrt(0.75)))):
        idx = np.flatnonzero(sel & (gsize[:, 1] > 0))
        if len(idx):
            r0, r1 = int(row0[idx[0]]), int(row0[idx[-1]] + gsize[idx[-1], 1])
            for atlas in (nd_atlas, sh_atlas):
                part = atlas[r0:r1]
                cv2.GaussianBlur(part, (0, 0), sigma, dst=part, borderType=cv2.BORDER_CONSTANT)
    for g in np.flatnonzero(gsize[:, 1] > 0).tolist():
        r0, gw, gh = int(row0[g]), int(gsize[g, 0]), int(gsize[g, 1])
        layers = (nd_atlas[r0:r0 + gh, :gw], sh_atlas[r0:r0 + gh, :gw])
        canvas.add(layers, int(org0[g, 0]), int(org0[g, 1]), int(f_g[g]))


@dataclass
class _CameraCache:
    """Per camera state: the ray-cast texel maps, the depth-of-field stack of the
    background and the coarse-grid world offsets used by the illumination."""

    h0: np.ndarray  # height of the imaged surface above the focus plane (m), margined
    stack: list  # background blurred at BG_SIGMAS (float32 BGR, margined)
    grid_x: np.ndarray  # (gh, gw) world X offsets from center_w of the coarse grid cells
    grid_y: np.ndarray
    blended: OrderedDict = field(default_factory=OrderedDict)  # focus step -> (uint8 bg, coarse bg planes)


# ================================================================== renderer
class MicroscopeRenderer:
    """Renders 480 x 640 x 3 uint8 RGB microscope frames of one eye."""

    def __init__(self, cfg: MicroscopeConfig, eye: Eye, seed: int):
        self.cfg = cfg
        self.eye = eye
        self.seed = int(seed)
        self.tex = paint_retina(eye, seed=self.seed, light_elevation_deg=cfg.light_elevation_deg,
                                light_azimuth_deg=cfg.light_azimuth_deg)
        self._tex_bgr = np.ascontiguousarray(self.tex.rgb[..., ::-1])
        self._levels: dict = {}
        self._cams: OrderedDict = OrderedDict()
        el, az = np.radians([cfg.light_elevation_deg, cfg.light_azimuth_deg])
        self.light_dir = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        self._blur_m = cfg.blur_um_per_px * 1e-6
        rng = np.random.default_rng([self.seed, 0x11647])
        # Light-spot wander: a few incommensurate slow sinusoids per axis (PHYSICS.md: moving illumination).
        self._wander_f = rng.uniform(0.03, 0.25, (2, 3))
        self._wander_p = rng.uniform(0, 2 * np.pi, (2, 3))
        amp = rng.uniform(0.5, 1.0, (2, 3))
        self._wander_a = amp / amp.sum(axis=1, keepdims=True)
        self._spot0 = rng.uniform(-0.4e-3, 0.4e-3, 2)
        self._spot_w = rng.uniform(1.6e-3, 2.2e-3)
        # Glints: on vessel tops (sliding along the vessel with the light) and on the wet retina.
        pts, tans = [], []
        for k in range(N_GLINTS):
            if k % 2 == 0 and eye.vessels:
                v = eye.vessels[int(rng.integers(len(eye.vessels)))]
                near = np.flatnonzero(np.linalg.norm(v.xy - eye.center_xy, axis=1) < 2.5e-3)
                i = int(rng.choice(near)) if near.size else len(v.xy) // 2
                d = v.xy[min(i + 1, len(v.xy) - 1)] - v.xy[max(i - 1, 0)]
                pts.append(v.xy[i])
                tans.append(d / max(np.linalg.norm(d), 1e-12))
            else:
                pts.append(eye.center_xy + rng.uniform(-2.5e-3, 2.5e-3, 2))
                tans.append(np.full(2, np.nan))
        self._glint_xy = np.array(pts)
        self._glint_tan = np.array(tans)
        self._glint_z = self.surface_z(self._glint_xy)
        self._glint_slide = rng.uniform(-0.4, 0.4, N_GLINTS)  # how far a glint moves with the light spot
        self._glint_f = rng.uniform(0.1, 0.5, N_GLINTS)
        self._glint_p = rng.uniform(0, 2 * np.pi, N_GLINTS)
        self._glint_i = rng.uniform(50, 130, N_GLINTS)
        self._glint_s = rng.uniform(1.0, 2.2, N_GLINTS)
        self._noise = rng.standard_normal((HEIGHT + NOISE_PAD, WIDTH, 3), dtype=np.float32) * cfg.noise_sigma
        self._canvas = _Canvas()
        self._shape_key, self._shape = None, None

    # ------------------------------------------------------------ background
    def _texture_level(self, px_m: float):
        """Texture pre-filtered to about the pixel size (no aliasing in the remap) and its scale."""
        f = px_m / self.tex.texel_m
        key = round(f, 4)
        if key not in self._levels:
            if f > 1.2:
                n = self._tex_bgr.shape[0]
                m = max(2, int(round(n / f)))
                self._levels[key] = (cv2.resize(self._tex_bgr, (m, m), interpolation=cv2.INTER_AREA), n / m)
            else:
                self._levels[key] = (self._tex_bgr, 1.0)
        return self._levels[key]

    def _camera(self, cam: CameraState) -> _CameraCache:
        key = cam.key
        if key in self._cams:
            self._cams.move_to_end(key)
            return self._cams[key]
        a, eu, ev = camera_axes(cam)
        s = cam.scale
        u = (np.arange(-MARGIN, WIDTH + MARGIN, dtype=np.float64) - U0 - cam.shift_px[0]) / s
        v = (np.arange(-MARGIN, HEIGHT + MARGIN, dtype=np.float64) - V0 - cam.shift_px[1]) / s
        uu, vv = np.meshgrid(u, v)
        q = cam.center_w + uu[..., None] * eu + vv[..., None] * ev  # on the focus plane
        # March along the axis to the tissue surface: z(P) = retina(P) + vessel height(P).
        org, tx = self.tex.origin_xy, self.tex.texel_m
        lam = np.zeros(uu.shape)
        for _ in range(5):
            x = q[..., 0] + lam * a[0]
            y = q[..., 1] + lam * a[1]
            mx = ((x - org[0]) / tx).astype(np.float32)
            my = ((y - org[1]) / tx).astype(np.float32)
            hv = cv2.remap(self.tex.height, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            lam = (self.eye.retina_z(x, y) + hv - q[..., 2]) / a[2]
        level, f = self._texture_level(1.0 / s)
        img = cv2.remap(level, (mx + 0.5) / f - 0.5, (my + 0.5) / f - 0.5, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        img = img.astype(np.float32)
        stack = [img] + [_blur(img, sg) for sg in BG_SIGMAS[1:]]
        gu = (np.arange(WIDTH // COARSE) * COARSE + (COARSE - 1) / 2 - U0 - cam.shift_px[0]) / s
        gv = (np.arange(HEIGHT // COARSE) * COARSE + (COARSE - 1) / 2 - V0 - cam.shift_px[1]) / s
        gu, gv = np.meshgrid(gu, gv)
        cc = _CameraCache((-lam).astype(np.float32), stack, gu * eu[0] + gv * ev[0], gu * eu[1] + gv * ev[1])
        self._cams[key] = cc
        while len(self._cams) > 4:
            self._cams.popitem(last=False)
        return cc

    def _background(self, cc: _CameraCache, dh: float):
        """Margined uint8 background with the focus moved by ``dh`` (breathing), and its
        coarse-grid average; cached by focus step."""
        step = int(round(dh / DH_STEP_M))
        if step in cc.blended:
            cc.blended.move_to_end(step)
            return cc.blended[step]
        sigma = np.abs(cc.h0 + step * DH_STEP_M) / self._blur_m
        out = np.zeros_like(cc.stack[0])
        for k, layer in enumerate(cc.stack):
            w = _tent(sigma, BG_SIGMAS, k).astype(np.float32)
            if w.max() > 0:
                out += cv2.multiply(layer, cv2.merge([w, w, w]))
        bg = np.clip(out + 0.5, 0, 255).astype(np.uint8)
        inner = bg[MARGIN:MARGIN + HEIGHT, MARGIN:MARGIN + WIDTH]
        coarse = cv2.resize(inner, (WIDTH // COARSE, HEIGHT // COARSE), interpolation=cv2.INTER_AREA)
        coarse = cv2.split(coarse.astype(np.float32))
        cc.blended[step] = (bg, coarse)
        while len(cc.blended) > 48:
            cc.blended.popitem(last=False)
        return cc.blended[step]

    def surface_z(self, xy_w, eye_offset=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Tissue top (retina + vessels, as painted) under world XY points, the eye moved by ``eye_offset``."""
        off = np.asarray(eye_offset, float).reshape(3)
        xy = np.asarray(xy_w, float).reshape(-1, 2) - off[:2]
        org, tx = self.tex.origin_xy, self.tex.texel_m
        maps = ((xy - org) / tx).astype(np.float32).reshape(1, -1, 2)
        hv = cv2.remap(self.tex.height, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]
        return self.eye.retina_z(xy[:, 0], xy[:, 1]) + hv + off[2]

    # --------------------------------------------------------------- per frame
    def render(self, scene: RenderScene, cam: CameraState) -> np.ndarray:
        """One frame: (480, 640, 3) uint8 RGB."""
        cc = self._camera(cam)
        a, eu, ev = camera_axes(cam)
        off = np.asarray(scene.eye_offset, float).reshape(3)
        bg, bg_coarse = self._background(cc, float(-off @ a))
        dimple = self._dimple(scene)
        pts = np.asarray(scene.needle_points, float).reshape(-1, 3)
        coarse = self._splat_needle(scene, cam, off, pts, dimple) if len(pts) >= 2 else None
        # the light falls on everything: the background is lit as it is converted to float
        gain = self._illumination(scene.t, cam, cc, coarse, bg_coarse)
        shift = cam.scale * np.array([eu @ off, ev @ off])
        if np.abs(shift).max() < 1e-3:
            base = bg[MARGIN:MARGIN + HEIGHT, MARGIN:MARGIN + WIDTH]
        else:
            m = np.float32([[1, 0, MARGIN - shift[0]], [0, 1, MARGIN - shift[1]]])
            base = cv2.warpAffine(bg, m, (WIDTH, HEIGHT), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REPLICATE)
        frame = cv2.multiply(base, gain, scale=1.0 / GAIN_CODE, dtype=cv2.CV_32F)
        popping = scene.pop_xy is not None and scene.pop_intensity > 0
        if dimple is not None:
            self._draw_dimple(frame, cam, off, dimple)
        if popping:
            self._draw_pop_shift(frame, scene, cam, off)
        self._draw_glints(frame, gain, scene.t, cam, off)
        self._composite_needle(frame, gain)
        if popping:
            self._draw_pop_flash(frame, gain, scene, cam, off)
        # the noise band is chosen by a hash of the seed and the frame time (a generator per frame costs 0.2 ms)
        oy = zlib.crc32(struct.pack("<qq", self.seed, int(round(scene.t * 1e6)))) % NOISE_PAD
        return self._sensor_and_codec(frame, oy)

    def _sensor_and_codec(self, frame: np.ndarray, oy: int) -> np.ndarray:
        """Sensor noise (8 bits) and the JPEG round trip of the video link, RGB out.

        The top and bottom halves go through it in parallel (OpenCV releases the GIL).  They
        split on a 16-row MCU boundary, so every 8 x 8 block is coded as in one whole-frame
        pass; only the decoder's chroma upsampling on the two seam rows sees its own edge
        instead of the neighbouring block row."""
        quality = [cv2.IMWRITE_JPEG_QUALITY, int(self.cfg.jpeg_quality)]
        out = np.empty((HEIGHT, WIDTH, 3), np.uint8)

        def code(r0, r1):
            img = cv2.add(frame[r0:r1], self._noise[oy + r0:oy + r1], dtype=cv2.CV_8U)
            out[r0:r1] = cv2.imdecode(cv2.imencode(".jpg", img, quality)[1], cv2.IMREAD_COLOR_RGB)

        if cv2.getNumThreads() <= 1:  # a process held to one core (rvc.perception.device.limit_threads)
            code(0, CODEC_SEAM)
            code(CODEC_SEAM, HEIGHT)
            return out
        top = _codec_pool().submit(code, 0, CODEC_SEAM)
        code(CODEC_SEAM, HEIGHT)
        top.result()
        return out

    # ---------------------------------------------------------- illumination
    def light_center(self, t: float, cam: CameraState) -> np.ndarray:
        """World XY of the light-pipe spot centre at ``t`` (smooth, seeded wander of ``light_motion_um``)."""
        w = np.sum(self._wander_a * np.sin(2 * np.pi * self._wander_f * t + self._wander_p), axis=1)
        return cam.center_w[:2] + self._spot0 + self.cfg.light_motion_um * 1e-6 * w

    def _illumination(self, t, cam, cc, coarse, bg_coarse) -> np.ndarray:
        """Per-pixel BGR gain, 8-bit coded (x GAIN_CODE): the light spot (vignetting strength ``cfg.vignette``) and the
        objective's fall-off, times what the widely blurred needle and shadow let through.
        Their own colour is folded in as a gain relative to the coarse background, which is
        exact where the background is smooth at the scale of their blur (8 px or more)."""
        c = self.light_center(t, cam) - cam.center_w[:2]
        spot = np.exp(-((cc.grid_x - c[0]) ** 2 + (cc.grid_y - c[1]) ** 2) / (2 * self._spot_w**2))
        g = (1.0 - self.cfg.vignette * (1.0 - spot)) * _falloff(float(self.cfg.vignette))
        # the spot's core is whiter, its rim warmer (BGR)
        gain = [g * (0.84 + 0.126 * spot), g * (0.945 + 0.084 * spot), g * 1.05]
        if coarse is not None:
            nd, sh = coarse
            planes = cv2.split(nd)
            keep = _keep(sh, planes[3])
            gain = [gc * (keep + np.minimum(planes[i] / np.maximum(bg_coarse[i], 8.0), 1.5 * planes[3]))
                    for i, gc in enumerate(gain)]
            nd[...] = 0
            sh[...] = 0
        gain8 = cv2.convertScaleAbs(cv2.merge([x.astype(np.float32) for x in gain]), alpha=GAIN_CODE)  # saturating
        return cv2.resize(gain8, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR)

    def _draw_glints(self, frame, gain, t, cam, off):
        """Specular glints of the light pipe on the wet tissue: they slide as the spot moves
        (vessel glints along their vessel) and twinkle."""
        wander = self.light_center(t, cam) - (cam.center_w[:2] + self._spot0)
        slide = self._glint_slide[:, None] * wander[None, :]
        along = np.sum(slide * self._glint_tan, axis=1, keepdims=True) * self._glint_tan
        xy = self._glint_xy + np.where(np.isnan(along), slide, along) + off[:2]
        uv = project(cam, np.column_stack([xy, self._glint_z + off[2]]))
        amp = self._glint_i * np.clip(np.sin(2 * np.pi * self._glint_f * t + self._glint_p), 0, 1) ** 3
        _add_blobs(frame, uv, self._glint_s, amp[:, None] * np.array([0.9, 0.95, 1.0]) * _gain_at(gain, uv))

    # ----------------------------------------------------------- dimple, pop
    @staticmethod
    def _dimple(scene: RenderScene):
        """(centre, depth, radius) of the dent, profile depth * (1 - (r/R)^2)^2 inside R; or None."""
        if scene.dimple_xy is None or scene.dimple_depth_m <= 0 or scene.dimple_radius_m <= 0:
            return None
        return np.asarray(scene.dimple_xy, float).reshape(2), float(scene.dimple_depth_m), float(scene.dimple_radius_m)

    @staticmethod
    def _dent(dimple, xy_rest) -> np.ndarray:
        c, d, rad = dimple
        q = np.clip(1.0 - np.sum((xy_rest - c) ** 2, axis=-1) / rad**2, 0.0, None)
        return d * q * q

    def _local_grid(self, cam, off, xy_rest, half_px):
        """Pixel grid (gx, gy) around the surface point at ``xy_rest`` and its centre (cu, cv); None off-frame."""
        z = self.surface_z(xy_rest + off[:2], off)[0]
        cu, cv = project(cam, [[xy_rest[0] + off[0], xy_rest[1] + off[1], z]])[0]
        r0 = int(np.ceil(half_px)) + 2
        x1, y1 = max(int(np.floor(cu)) - r0, 0), max(int(np.floor(cv)) - r0, 0)
        x2, y2 = min(int(np.floor(cu)) + r0 + 1, WIDTH), min(int(np.floor(cv)) + r0 + 1, HEIGHT)
        if x2 <= x1 or y2 <= y1:
            return None
        gx, gy = np.meshgrid(np.arange(x1, x2, dtype=np.float32), np.arange(y1, y2, dtype=np.float32))
        return gx, gy, cu, cv, (x1, y1, x2, y2)

    def _draw_dimple(self, frame, cam, off, dimple):
        """The dent where the tip presses: the texture is dragged toward the tip and lowered
        (seen shifted through the tilt), and its slopes are shaded by the light pipe."""
        c, d, rad = dimple
        a, eu, ev = camera_axes(cam)
        s = cam.scale
        loc = self._local_grid(cam, off, c, rad * s)
        if loc is None:
            return
        gx, gy, cu, cv, (x1, y1, x2, y2) = loc
        du, dv = gx - cu, gy - cv
        inv = np.linalg.inv(np.array([[eu[0], eu[1]], [ev[0], ev[1]]]) * s)  # image offset -> world XY
        wx, wy = inv[0, 0] * du + inv[0, 1] * dv, inv[1, 0] * du + inv[1, 1] * dv
        q = np.clip(1.0 - (wx * wx + wy * wy) / rad**2, 0.0, None)
        dep = d * q * q
        drag = 0.5 * dep / rad
        mx = gx - x1 - ((-dep * eu[2]) * s - drag * du)
        my = gy - y1 - ((-dep * ev[2]) * s - drag * dv)
        roi = frame[y1:y2, x1:x2]
        warped = cv2.remap(np.ascontiguousarray(roi), mx.astype(np.float32), my.astype(np.float32), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        # surface z = z0 - dep: normal ~ (d dep/dx, d dep/dy, 1); Lambert relative to the flat surface
        gdx, gdy = -4 * d * q * wx / rad**2, -4 * d * q * wy / rad**2
        L = self.light_dir
        lam = (gdx * L[0] + gdy * L[1] + L[2]) / np.sqrt(gdx * gdx + gdy * gdy + 1) / L[2]
        roi[...] = warped * np.clip(lam, 0.3, 2.0)[..., None].astype(np.float32)

    def _pop_geometry(self, scene, cam, off):
        c = np.asarray(scene.pop_xy, float).reshape(2)
        hit = self.eye.nearest_vessel(c)
        radius = hit.radius if hit is not None else 40e-6
        tangent = hit.tangent if hit is not None else np.array([1.0, 0.0])
        _, eu, ev = camera_axes(cam)
        nrm = np.array([-tangent[1], tangent[0]])
        n_img = np.array([eu[:2] @ nrm, ev[:2] @ nrm])
        return c, radius * cam.scale, n_img / max(np.linalg.norm(n_img), 1e-9)

    def _draw_pop_shift(self, frame, scene, cam, off):
        """The tented wall relaxes at puncture: the vessel and its reflex jump sideways locally."""
        c, rp, n = self._pop_geometry(scene, cam, off)
        loc = self._local_grid(cam, off, c, 3 * rp)
        if loc is None:
            return
        gx, gy, cu, cv, (x1, y1, x2, y2) = loc
        amp = 0.35 * rp * scene.pop_intensity * np.exp(-((gx - cu) ** 2 + (gy - cv) ** 2) / (2 * (1.2 * rp) ** 2))
        roi = frame[y1:y2, x1:x2]
        roi[...] = cv2.remap(np.ascontiguousarray(roi), (gx - x1 - amp * n[0]).astype(np.float32),
                             (gy - y1 - amp * n[1]).astype(np.float32), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)

    def _draw_pop_flash(self, frame, gain, scene, cam, off):
        """A small bright air bubble escaping at the puncture site and a faint glow, fading with the intensity."""
        c, rp, n = self._pop_geometry(scene, cam, off)
        z = self.surface_z(c + off[:2], off)[0]
        cu, cv = project(cam, [[c[0] + off[0], c[1] + off[1], z]])[0]
        i = float(np.clip(scene.pop_intensity, 0, 1))
        uv = np.array([[cu + 0.3 * rp * n[0], cv + 0.3 * rp * n[1]], [cu, cv]])
        amp = i * np.array([[170.0, 170.0, 160.0], [38.0, 40.0, 45.0]]) * _gain_at(gain, uv)
        _add_blobs(frame, uv, np.array([0.25 * rp + 1.0, 0.9 * rp]), amp)

    # ------------------------------------------------------ needle and shadow
    def _splat_needle(self, scene, cam, off, pts, dimple):
        """Shadow and needle as strokes in blur bands, into the canvas; returns the coarse
        grids (or None) for the illumination, the sharp bands wait for :meth:`_composite_needle`."""
        s = cam.scale
        diam = np.broadcast_to(np.asarray(scene.needle_diameter, float), (len(pts),))
        inside = np.zeros(len(pts))
        if scene.needle_inside is not None:
            inside = np.asarray(scene.needle_inside, float).reshape(-1)
        needle = np.column_stack([project(cam, pts), diam * s / 2, height_above_focus(cam, pts) / self._blur_m, inside])
        # The simplified centreline and the shading table depend only on the needle's shape and
        # orientation (not on where it is), here rounded to 10 nm: a rigidly moving needle reuses
        # them frame to frame, and they are a function of the rounded shape alone (deterministic).
        rel = np.round((pts - pts[0]) * 1e8)
        shape_key = (rel.tobytes(), diam.tobytes(), inside.tobytes(), cam.key[:4])
        if shape_key != self._shape_key:
            rel = rel * 1e-8 + cam.center_w
            feat = np.column_stack([project(cam, rel), needle[:, 2], height_above_focus(cam, rel) / self._blur_m,
                                    inside])
            kept = _simplify(feat, 0.03)
            self._shape_key, self._shape = shape_key, (kept, self._needle_lut(rel[kept], cam))
        kept, lut = self._shape
        # The shadow: points every SHADOW_STEP_M along the lower needle (and its own vertices),
        # each marched back along the light onto the (dimpled) surface; the shadow bends where
        # it crosses the relief of a vessel, so those samples are kept too.
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        q = np.union1d(arc, np.arange(0.0, min(arc[-1], SHADOW_DENSE_M), SHADOW_STEP_M))
        q = q[np.r_[True, np.diff(q) > 1e-9]]
        j = np.clip(np.searchsorted(arc, q, side="right") - 1, 0, len(arc) - 2)
        fr = ((q - arc[j]) / np.maximum(arc[j + 1] - arc[j], 1e-15))[:, None]
        attrs = np.column_stack([pts, diam, inside])
        sp = attrs[j] + fr * (attrs[j + 1] - attrs[j])  # x, y, z, diameter, inside at each sample
        L = self.light_dir
        dent = (lambda xy: self._dent(dimple, xy - off[:2])) if dimple is not None else (lambda xy: 0.0)
        surf0 = self.surface_z(sp[:, :2], off) - dent(sp[:, :2])
        gap = np.maximum(sp[:, 2] - surf0, 0.0)
        lift = gap / L[2]
        sh_xy = sp[:, :2] - lift[:, None] * L[:2]
        zs = self.surface_z(sh_xy, off) - dent(sh_xy)
        lift = np.maximum(sp[:, 2] - zs, 0.0) / L[2]
        sh = sp[:, :3] - lift[:, None] * L
        relief = np.zeros(len(q), bool)
        relief[1:-1] = np.abs(zs[:-2] - 2 * zs[1:-1] + zs[2:]) > 1e-6
        relief[[0, -1]] = True
        relief[np.searchsorted(q, arc[kept])] = True
        enters = np.diff((gap > 0).astype(int)) != 0  # where the needle enters the tissue
        relief[1:] |= enters
        relief[:-1] |= enters
        ks = np.flatnonzero(relief)
        ssig = np.hypot(PENUMBRA * lift[ks] * s, height_above_focus(cam, sh[ks]) / self._blur_m)
        strength = (1.0 - sp[ks, 4]) * (gap[ks] > 0)
        shadow = np.column_stack([project(cam, sh[ks]), sp[ks, 3] * s / 2, ssig, strength])
        _splat(self._canvas, _strokes(needle[kept]), _strokes(shadow), lut)
        return self._canvas.collapse()

    def _composite_needle(self, frame, gain):
        """frame <- frame * (1 - darkness * shadow) * (1 - alpha) + lit needle colour, where the
        sharp bands touched (and clears them)."""
        cv = self._canvas
        if cv.fbox is None:
            return
        x1, y1, x2, y2 = cv.fbox
        acc, sacc = cv.fine[0][y1:y2, x1:x2], cv.fine[1][y1:y2, x1:x2]
        roi = frame[y1:y2, x1:x2]
        keep = _keep(sacc, cv2.extractChannel(acc, 3))
        cv2.multiply(roi, cv2.cvtColor(keep, cv2.COLOR_GRAY2BGR), dst=roi)
        cv2.add(roi, cv2.multiply(cv2.cvtColor(acc, cv2.COLOR_BGRA2BGR), gain[y1:y2, x1:x2], scale=1.0 / GAIN_CODE,
                                  dtype=cv2.CV_32F), dst=roi)
        acc[...] = 0
        sacc[...] = 0
        cv.fbox = None

    def _needle_lut(self, pts, cam) -> np.ndarray:
        """Colour (3 BGR planes, 0-255 before the light's gain; segments x LUT_N) across each
        segment of the silver-coated glass tube, by lateral position n in [-1, 1] along the
        image's left normal of the segment.

        The chemically deposited silver is rough: it scatters the light pipe and the microscope's
        lamp (bright on the side facing the light, dark at the silhouette), mirrors the lit
        retina at its flanks, and shows highlight lobes whose place and strength follow the
        geometry (a crest stripe from the lamp, strongest where the tube is level; the light-pipe
        lobe toward the light's side)."""
        a, eu, ev = camera_axes(cam)
        view = -a
        d = np.diff(pts, axis=0)
        d /= np.sqrt(np.sum(d * d, axis=1, keepdims=True)) + 1e-15
        up = view - (d @ view)[:, None] * d
        up /= np.sqrt(np.sum(up * up, axis=1, keepdims=True)) + 1e-15
        side = np.stack([d[:, 1] * up[:, 2] - d[:, 2] * up[:, 1], d[:, 2] * up[:, 0] - d[:, 0] * up[:, 2],
                         d[:, 0] * up[:, 1] - d[:, 1] * up[:, 0]], axis=1)
        # orient 'side' with the image left normal (-dv, du) of the projected segment
        side *= np.sign((side @ ev) * (d @ eu) - (side @ eu) * (d @ ev) + 1e-12)[:, None]
        half = self.light_dir + view
        half /= np.sqrt(half @ half)
        # cosines of the surface normal n side + sqrt(1 - n^2) up with the view, the half vector,
        # +Z and the light
        dirs = np.stack([view, half, np.array([0.0, 0.0, 1.0]), self.light_dir], axis=1)  # (3, 4)
        cs, cu = side @ dirs, up @ dirs  # (S, 4)
        n = np.linspace(-1, 1, LUT_N)
        m = np.sqrt(1 - n * n)
        cos = n[None, :, None] * cs[:, None, :] + m[None, :, None] * cu[:, None, :]  # (S, LUT_N, 4)
        # the mirrored ray's height: refl_z = 2 (N.view) N_z - view_z; looking down sees the lit retina
        below = np.clip(-(2 * cos[..., 0] * cos[..., 2] - view[2]) * 3.0, 0, 1)
        c = np.clip(cos[..., :2], 1e-3, 1.0)
        lobes = np.exp(-(1 - c * c) / (c * c) / 0.45**2) @ np.array([200.0, 300.0])  # Beckmann-like, roughness 0.45
        scatter = 50.0 * np.clip(cos[..., 3], 0, None) + 25.0 * np.clip(cos[..., 0], 0, None)
        edge = 1.0 - 0.6 * np.abs(n) ** 4
        planes = [(scatter * k + e1 * below + lobes) * edge for k, e1 in ((0.92, 18.0), (0.95, 30.0), (1.0, 60.0))]
        return np.stack(planes).astype(np.float32)


# ================================================================ benchmark
def synthetic_needle(tip, heading_deg: float = 0.0, tip_len_m: float = 4e-3, shaft_len_m: float = 12e-3,
                     tip_diameter_m: float = 12e-6, taper: float = 45e-3):
    """A straight tip segment descending at 25 degrees toward ``heading_deg`` (0 = +X), a 45 degree
    elbow and a shaft rising at 70 degrees: centreline points from the tip and outer diameters."""
    h = np.radians(heading_deg)
    back = -np.array([np.cos(h), np.sin(h)])
    d1 = np.array([*(np.cos(np.radians(25)) * back), np.sin(np.radians(25))])
    d2 = np.array([*(np.cos(np.radians(70)) * back), np.sin(np.radians(70))])
    s1 = tip_len_m * np.concatenate([[0, 0.002, 0.005, 0.01, 0.02, 0.04], np.linspace(0.07, 1, 10)])
    s2 = np.linspace(0, shaft_len_m, 8)[1:]
    tip = np.asarray(tip, float)
    pts = np.vstack([tip + s1[:, None] * d1, tip + tip_len_m * d1 + s2[:, None] * d2])
    return pts, tip_diameter_m + taper * np.concatenate([s1, tip_len_m + s2])

