"""Colour texture of an open-sky cadaveric pig retina, painted from the eye geometry.

The texture covers the eye's vessel region (:meth:`rvc.sim.eye.Eye.rasterize`)
at ``texel_m`` per texel and is what :mod:`rvc.sim.microscope` images.  The
look follows the paper's bench (experimental setup: open-sky porcine eye cups,
veins pressurised with air) and PHYSICS.md (vein diameters 60-120 um):

* background: orange-pink to red-brown fundus, mottled at several scales,
  a blurred choroidal vessel network showing through, faint nerve-fibre
  striations radiating from the optic disc and a pale post-mortem sheen;
* vessels: veins dark red, arteries brighter red and thinner; tubular shading
  (darker edges) from the round cross-section, a specular central light reflex
  (broad and glossy on the air-pressurised veins, narrow on the arteries) and a
  small cast shadow on the retina on the side away from the light pipe.

Texel ``(i, j)`` has its centre at ``origin_xy + (j, i) * texel_m`` (column =
world X, row = world Y), the convention of :meth:`Eye.rasterize`.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import cv2
import numpy as np

from rvc.sim.eye import ARTERY, Eye


_RASTERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # eye -> {texel_m: raster maps}


def _raster(eye: Eye, texel_m: float):
    """:meth:`Eye.rasterize`, kept in memory while the eye lives (painting it with
    several seeds or lights reuses the geometry)."""
    per_eye = _RASTERS.setdefault(eye, {})
    if texel_m not in per_eye:
        maps = eye.rasterize(texel_m)
        for m in maps[1:]:
            m.flags.writeable = False
        per_eye[texel_m] = maps
    return per_eye[texel_m]


@dataclass(frozen=True)
class RetinaTexture:
    """RGB texture and tissue height above the retina (metres) on the same grid."""

    origin_xy: np.ndarray
    texel_m: float
    rgb: np.ndarray  # (H, W, 3) uint8
    height: np.ndarray  # (H, W) float32


def _noise(rng: np.random.Generator, n: int, scale_m: float, texel_m: float) -> np.ndarray:
    """Band-limited value noise, zero mean, unit-ish amplitude, feature size ``scale_m``."""
    m = max(int(np.ceil(n * texel_m / scale_m)) + 3, 4)
    small = rng.standard_normal((m, m)).astype(np.float32)
    return cv2.resize(small, (n, n), interpolation=cv2.INTER_CUBIC)


def _disc_estimate(eye: Eye) -> np.ndarray:
    """Where the main vessels come from (the optic disc, outside the field):
    least-squares intersection of the lines along their initial tangents."""
    a = np.zeros((2, 2))
    b = np.zeros(2)
    for v in eye.vessels:
        if len(v.xy) < 10:
            continue
        d = v.xy[9] - v.xy[0]
        d = d / max(np.linalg.norm(d), 1e-12)
        proj = np.eye(2) - np.outer(d, d)
        a += proj
        b += proj @ v.xy[0]
    if abs(np.linalg.det(a)) < 1e-12:
        return eye.center_xy + np.array([8e-3, 0.0])
    return np.linalg.solve(a, b)


def _vessel_coords(eye: Eye, origin, texel_m: float, vessel_id, rel, ids):
    """Exact distance from the centreline over the radius, and the outward unit
    direction in XY, for the vessel texels ``ids`` (flat indices).

    The raster distance map of :meth:`Eye.rasterize` is measured from a
    texel-quantised centreline, which would make the sharp light reflex wobble;
    here the nearest centreline sample is found with a distance transform at
    half resolution and the distance is taken to its two adjacent segments.
    """
    n = vessel_id.shape[0]
    m = (n + 1) // 2
    pts = np.concatenate([v.xy for v in eye.vessels])
    rad = np.concatenate([v.radius for v in eye.vessels])
    owner = np.concatenate([np.full(len(v.xy), k) for k, v in enumerate(eye.vessels)])
    pix = np.round((pts - origin) / (2 * texel_m)).astype(np.int64)
    ok = np.all((pix >= 0) & (pix < m), axis=1)
    mask = np.full((m, m), 255, np.uint8)
    mask[pix[ok, 1], pix[ok, 0]] = 0
    _, labels = cv2.distanceTransformWithLabels(mask, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    at_pixel = np.full(m * m, -1, np.int64)
    at_pixel[pix[ok, 1] * m + pix[ok, 0]] = np.flatnonzero(ok)
    label_pid = np.concatenate([[-1], at_pixel[np.flatnonzero(mask.ravel() == 0)]])
    row, col = np.divmod(ids, n)
    pid = label_pid[labels[row >> 1, col >> 1]]
    vid = vessel_id.ravel()[ids]
    # Work in texel units, float32, one coordinate at a time.
    q = ((pts - origin) / texel_m).astype(np.float32)
    qx, qy = q[:, 0], q[:, 1]
    px, py = col.astype(np.float32), row.astype(np.float32)
    rad_t = (rad / texel_m).astype(np.float32)
    best = np.full(len(ids), np.inf, np.float32)
    r_out = rel.ravel()[ids]
    ox = np.zeros(len(ids), np.float32)
    oy = np.zeros(len(ids), np.float32)
    for a_off in (-1, 0):  # the segments before and after the nearest sample
        a = np.clip(pid + a_off, 0, len(pts) - 2)
        valid = (pid >= 0) & (owner[a] == vid) & (owner[a + 1] == vid)
        ax, ay = qx[a], qy[a]
        dx, dy = qx[a + 1] - ax, qy[a + 1] - ay
        t = np.clip(((px - ax) * dx + (py - ay) * dy) / np.maximum(dx * dx + dy * dy, 1e-12), 0, 1)
        vx, vy = px - (ax + t * dx), py - (ay + t * dy)
        dist = np.sqrt(vx * vx + vy * vy)
        take = valid & (dist < best)
        best = np.where(take, dist, best)
        ra = rad_t[a]
        r_out = np.where(take, dist / (ra + t * (rad_t[a + 1] - ra)), r_out)
        ox = np.where(take, vx, ox)
        oy = np.where(take, vy, oy)
    norm = np.maximum(np.sqrt(ox * ox + oy * oy), 1e-6)
    return np.clip(r_out, 0, 1), ox / norm, oy / norm


def paint_retina(
    eye: Eye,
    texel_m: float = 4e-6,
    seed: int = 0,
    light_elevation_deg: float = 55.0,
    light_azimuth_deg: float = -120.0,
) -> RetinaTexture:
    """Paint the retina of ``eye``; deterministic in its arguments.

    The light-pipe direction (as in :class:`rvc.config.MicroscopeConfig`) sets
    where the vessel highlights and the vessels' own small shadows fall.
    """
    origin, height, vessel_id, rel = _raster(eye, texel_m)
    n = height.shape[0]
    rng = np.random.default_rng([seed, 0x7E7])

    # ------------------------------------------------------------ background
    # Painted at half resolution (8 um texels: finer than a 7.3 um pixel) and upsampled.
    m = (n + 1) // 2
    t2 = texel_m * n / m
    mottle = 0.035 * _noise(rng, m, 1.5e-3, t2) + 0.035 * _noise(rng, m, 0.35e-3, t2)
    mottle += 0.045 * _noise(rng, m, 80e-6, t2) + 0.05 * _noise(rng, m, 25e-6, t2)
    hue = np.clip(0.3 + 0.15 * _noise(rng, m, 1.0e-3, t2), 0.0, 1.0)
    # Choroidal vessels: ridges of band-limited noise, blurred through the RPE.
    ridge = 1.0 - np.abs(_noise(rng, m, 0.28e-3, t2) + 0.5 * _noise(rng, m, 0.12e-3, t2))
    choroid = np.clip((ridge - 0.35) * 1.6, 0.0, 1.0) * np.clip(0.6 + 0.4 * _noise(rng, m, 0.8e-3, t2), 0, 1)
    # Nerve-fibre striations: fine stripes along rays from the optic disc, fading in and out.
    disc = _disc_estimate(eye)
    coord = np.arange(m, dtype=np.float32) * t2
    ang = np.arctan2((origin[1] + coord)[:, None] - disc[1], (origin[0] + coord)[None, :] - disc[0])
    period_rad = 20e-6 / max(float(np.linalg.norm(eye.center_xy - disc)), 1e-3)
    lut = rng.standard_normal(int(2 * np.pi / period_rad) + 4).astype(np.float32)
    lut = np.convolve(lut, np.ones(3, np.float32) / 3, "same")
    fib = np.interp(((ang + np.pi) / period_rad).ravel(), np.arange(lut.size), lut).astype(np.float32).reshape(m, m)
    fib *= np.clip(_noise(rng, m, 0.6e-3, t2), 0.0, None)
    sheen = np.clip(0.25 + 0.3 * _noise(rng, m, 1.2e-3, t2), 0.0, 0.6) * (0.35 + 0.12 * fib)

    orange = (0.86, 0.45, 0.31)
    brown = (0.62, 0.27, 0.18)
    pale = (0.88, 0.66, 0.58)
    chor = (0.93, 0.42, 0.26)
    choroid *= 0.45

    # Cast shadow of the raised vessels on the retina, away from the light pipe.
    el, az = np.radians(light_elevation_deg), np.radians(light_azimuth_deg)
    q = 4
    hq = cv2.resize(height, (n // q, n // q), interpolation=cv2.INTER_AREA)
    shadow = np.zeros_like(hq)
    for k in range(1, 7):  # march towards the light: shadowed if a vessel top is above the ray
        d = k * 8e-6
        shift = -d * np.array([np.cos(az), np.sin(az)]) / (q * texel_m)
        moved = cv2.warpAffine(hq, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), hq.shape[::-1],
                               borderMode=cv2.BORDER_REPLICATE)
        shadow = np.maximum(shadow, np.clip((moved - d * np.tan(el) - hq) / 8e-6, 0, 1))
    shadow = cv2.resize(cv2.GaussianBlur(shadow, (0, 0), 1.0), (m, m), interpolation=cv2.INTER_LINEAR)
    gain = (1.0 + mottle + 0.03 * fib) * (1.0 - 0.35 * shadow) * 255.0
    chans = []
    for c in range(3):  # orange-pink to red-brown, choroidal network, pale sheen
        x = orange[c] + (brown[c] - orange[c]) * hue
        x += (chor[c] - x) * choroid
        x += (pale[c] - x) * sheen
        chans.append(x * gain)
    bg = cv2.merge(chans)
    bg8 = cv2.resize(np.clip(bg, 0, 255).astype(np.uint8), (n, n), interpolation=cv2.INTER_LINEAR)
    mottle = cv2.resize(mottle, (n, n), interpolation=cv2.INTER_LINEAR)

    # --------------------------------------------------------------- vessels
    inside = vessel_id >= 0
    ids = np.flatnonzero(inside)
    r, out_x, out_y = _vessel_coords(eye, origin, texel_m, vessel_id, rel, ids)
    kinds = np.array([v.kind == ARTERY for v in eye.vessels])
    vid = vessel_id.ravel()[ids]
    is_art = kinds[vid]
    tint = (1.0 + 0.12 * rng.standard_normal(len(eye.vessels))).astype(np.float32)
    vein_rgb = np.array([0.40, 0.06, 0.07], np.float32)
    art_rgb = np.array([0.74, 0.15, 0.11], np.float32)
    base = np.where(is_art[:, None], art_rgb, vein_rgb) * tint[vid][:, None]
    base *= 1.0 + 0.5 * mottle.ravel()[ids][:, None]
    # Round cross-section: outward normal (r * outward, sqrt(1 - r^2)).
    nz = np.sqrt(np.clip(1.0 - r * r, 0.0, 1.0))
    nx, ny = out_x * r, out_y * r
    light = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float32)
    lambert = np.clip(nx * light[0] + ny * light[1] + nz * light[2], 0.0, None) / light[2]
    shade = (0.45 + 0.55 * lambert) * (1.0 - 0.45 * r**3)
    col = base * shade[:, None]
    # Specular reflexes: the microscope's near-coaxial light (the central stripe) and the light pipe.
    half_v = light + np.array([0, 0, 1], np.float32)
    half_v /= np.linalg.norm(half_v)
    n_dot_h = np.clip(nx * half_v[0] + ny * half_v[1] + nz * half_v[2], 0.0, 1.0)
    p_axial = np.where(is_art, 900.0, 260.0)
    k_axial = np.where(is_art, 0.45, 0.7)
    spec = k_axial * nz**p_axial + np.where(is_art, 0.15, 0.35) * n_dot_h**80
    col = col + spec[:, None] * np.array([1.0, 0.93, 0.9], np.float32)
    # A faint translucent wall at the rim, blending into the background at the edge.
    rim = np.clip((r - 0.82) / 0.18, 0.0, 1.0)
    flat = bg8.reshape(-1, 3)
    bgv = flat[ids].astype(np.float32) * (0.8 / 255.0)
    col = col + (bgv - col) * (0.25 * rim**2)[:, None]
    flat[ids] = np.clip(col * 255.0, 0, 255).astype(np.uint8)
    rgb = flat.reshape(n, n, 3)
    return RetinaTexture(origin_xy=np.asarray(origin, float), texel_m=float(texel_m), rgb=rgb, height=height)
