"""Open-sky pig eye cup: curved retina and a branching vessel network from a seed.

Geometry only (world = robot base frame, metres, z up).  The retina is a
spherical cup (PHYSICS.md: retinal thickness, vessel diameters); veins and
arteries radiate from a virtual optic disc outside the field, branch, taper
and lie on the retina half-embedded, veins pressurised (round cross-section,
as after the paper's air injection).  The renderer paints its texture from
:meth:`Eye.rasterize`; the needle-tissue mechanics query
:meth:`Eye.nearest_vessel` and :meth:`Eye.surface_z`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rvc.config import EyeConfig

VEIN, ARTERY = "vein", "artery"
EMBED_FRACTION = 0.3  # share of a vessel's diameter sunk into the nerve-fibre layer
REGION_M = 10e-3  # side of the square around the eye centre that holds the vessel network
STEP_M = 20e-6  # centreline sampling
GRID_M = 400e-6  # spatial-hash cell for vessel queries


@dataclass(frozen=True)
class Vessel:
    """One vessel: a sampled centreline in XY, outer radius per point and wall mechanics."""

    kind: str
    xy: np.ndarray  # (N, 2) metres
    radius: np.ndarray  # (N,) outer radius, metres
    wall_m: float
    tenting_m: float
    release_jump_m: float
    release_s: float
    far_wall_tenting_m: float


@dataclass(frozen=True)
class VesselHit:
    """The vessel nearest to a query point: its index, the distance from its
    centreline in XY, the outer radius there, the centreline point and unit tangent."""

    index: int
    distance: float
    radius: float
    point: np.ndarray
    tangent: np.ndarray


class Eye:
    """Retinal cup centred at ``center_xy`` with its lowest point at ``apex_z``."""

    def __init__(self, cfg: EyeConfig, seed: int, center_xy=(0.0, 0.0), apex_z: float = -1.5e-3):
        self.cfg = cfg
        self.center_xy = np.asarray(center_xy, float)
        self.apex_z = float(apex_z)
        self.radius_m = cfg.radius_mm * 1e-3
        self.retina_thickness_m = cfg.retina_thickness_um * 1e-6
        rng = np.random.default_rng([seed, 0xE7E])
        self.vessels: tuple[Vessel, ...] = tuple(self._generate(rng))
        self._index_segments()
        self._radius_max = max(float(v.radius.max()) for v in self.vessels) if self.vessels else 0.0

    # ------------------------------------------------------------------ surface
    def retina_z(self, x, y):
        """Height of the inner retinal surface (spherical cup)."""
        r2 = (np.asarray(x) - self.center_xy[0]) ** 2 + (np.asarray(y) - self.center_xy[1]) ** 2
        return self.apex_z + self.radius_m - np.sqrt(np.maximum(self.radius_m**2 - r2, 0.0))

    def vessel_center_z(self, xy, radius: float) -> float:
        """Height of a vessel's centreline at ``xy``: resting on the retina, partly embedded."""
        return float(self.retina_z(xy[0], xy[1])) + (1.0 - 2.0 * EMBED_FRACTION) * radius

    def surface_z(self, xy) -> float:
        """Top of the tissue at ``xy``: vessel top where a vessel covers it, else the retina."""
        xy = np.asarray(xy, float)
        z = float(self.retina_z(xy[0], xy[1]))
        hit = self.nearest_vessel(xy)
        if hit is not None and hit.distance < hit.radius:
            z = max(z, self.vessel_top_z(hit))
        return z

    def vessel_top_z(self, hit: VesselHit) -> float:
        """Height of the top of the vessel ``hit`` over the queried point (within its radius)."""
        return self.vessel_center_z(hit.point, hit.radius) + float(np.sqrt(hit.radius**2 - hit.distance**2))

    def clear_above(self, xy, z: float) -> bool:
        """Whether height ``z`` is certainly above the tissue at ``xy`` (``z > surface_z(xy)``), known
        without the vessel search: a vessel's top rises at most ``(2 - 2 EMBED_FRACTION) r`` above the
        retina under its centreline, which is within ``r`` of ``xy`` where it covers ``xy``."""
        r = self._radius_max
        rho = float(np.hypot(xy[0] - self.center_xy[0], xy[1] - self.center_xy[1])) + r
        if rho >= self.radius_m:
            return False
        slope = rho / np.sqrt(self.radius_m**2 - rho**2)  # the cup's steepest within r of xy
        return z > float(self.retina_z(xy[0], xy[1])) + r * (2.0 - 2.0 * EMBED_FRACTION + slope)

    def nearest_vessel(self, xy, kind: str | None = None, vessel: int | None = None) -> VesselHit | None:
        """Nearest vessel centreline to ``xy`` (optionally only veins or arteries, or only vessel
        number ``vessel``), searched within ``GRID_M`` of the point; ``None`` when none is that close."""
        p = np.asarray(xy, float)[:2]
        cell = tuple(np.floor((p - self.center_xy) / GRID_M).astype(int))
        cand = self._grid.get(cell)
        if cand is None:
            return None
        if kind is None and vessel is None:  # the mechanics' query, every tick on the tissue: gathered once a cell
            geometry = self._cell_geometry.get(cell)
            if geometry is None:
                geometry = self._cell_geometry[cell] = self._segments(cand)
        else:
            if kind is not None:
                cand = cand[self._seg_kind[cand] == kind]
            if vessel is not None:
                cand = cand[self._seg_vessel[cand] == vessel]
            if len(cand) == 0:
                return None
            geometry = self._segments(cand)
        cand, a, d, len2 = geometry
        t = np.clip(np.einsum("ij,ij->i", p - a, d) / len2, 0.0, 1.0)
        proj = a + t[:, None] * d
        dist = np.hypot(*(p - proj).T)
        j = int(np.argmin(dist))
        i = cand[j]
        radius = float(self._seg_ra[i] + t[j] * (self._seg_rb[i] - self._seg_ra[i]))
        tangent = d[j] / np.sqrt(self._seg_len2[i])
        return VesselHit(int(self._seg_vessel[i]), float(dist[j]), radius, proj[j], tangent)

    def vein_points_along(self, heading, min_cos: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points (N, 2) of the veins where they run along the XY direction
        ``heading`` (|cos| of the angle above ``min_cos``: the sites a surgeon cannulates
        with a needle coming from that side), and the outer radius at each."""
        pts, radii = [np.zeros((0, 2))], [np.zeros(0)]
        for _, v, along in self._veins_along(heading, min_cos):
            pts.append(v.xy[along])
            radii.append(v.radius[along])
        return np.concatenate(pts), np.concatenate(radii)

    def vein_junctions_along(self, heading, min_cos: float = 0.7, within_m: float = 0.15e-3):
        """The points of :meth:`vein_points_along` within ``within_m`` of another vessel's
        centreline (where the vein branches from, joins or crosses another), and their radii:
        there the vein's end under a needle lying along it looks like a tip to the tracker
        (out/trials_s27 trial 3)."""
        pts, radii = [np.zeros((0, 2))], [np.zeros(0)]
        for i, v, along in self._veins_along(heading, min_cos):
            others = [w.xy for j, w in enumerate(self.vessels) if j != i]
            if not others:
                continue
            gap = np.linalg.norm(v.xy[:, None, :] - np.concatenate(others)[None], axis=2).min(axis=1)
            near = gap < within_m
            pts.append(v.xy[along & near])
            radii.append(v.radius[along & near])
        return np.concatenate(pts), np.concatenate(radii)

    def _veins_along(self, heading, min_cos: float):
        """(index, vein, mask of its points running along ``heading``) for every vein."""
        h = np.asarray(heading, float)[:2]
        h = h / np.linalg.norm(h)
        for i, v in enumerate(self.vessels):
            if v.kind == VEIN:
                tang = np.gradient(v.xy, axis=0)
                yield i, v, np.abs(tang @ h) / np.linalg.norm(tang, axis=1) > min_cos

    # --------------------------------------------------------------- raster maps
    def rasterize(self, texel_m: float):
        """Maps for the renderer over the vessel region, texel (0, 0) at ``origin_xy``.

        Returns ``(origin_xy, height, vessel_id, rel_dist)``: tissue top height
        above the retina (m, float32), the index of the covering vessel (-1 for
        bare retina, int16) and the distance from that vessel's centreline over
        its radius (0 at the centre, 1 at the edge, float32).
        """
        n = int(round(REGION_M / texel_m))
        origin = self.center_xy - REGION_M / 2
        height = np.zeros((n, n), np.float32)
        vessel_id = np.full((n, n), -1, np.int16)
        rel = np.ones((n, n), np.float32)
        # Draw thinner vessels last so that branches and crossings stay visible on top.
        order = sorted(range(len(self.vessels)), key=lambda k: -float(self.vessels[k].radius.mean()))
        for k in order:
            v = self.vessels[k]
            pix = (v.xy - origin) / texel_m
            r_max = float(v.radius.max()) / texel_m + 2
            lo = np.maximum(np.floor(pix.min(0) - r_max).astype(int), 0)
            hi = np.minimum(np.ceil(pix.max(0) + r_max).astype(int) + 1, n)
            if np.any(hi <= lo):
                continue
            w, h = hi - lo
            line = np.full((h, w), 255, np.uint8)
            pts = np.round((pix - lo) * 16).astype(np.int32)
            cv2.polylines(line, [pts], False, 0, 1, cv2.LINE_8, shift=4)
            dist, labels = cv2.distanceTransformWithLabels(line, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
            # radius of the nearest centreline pixel: interpolate along the vessel
            zero = np.argwhere(line == 0)  # (row, col) of centreline pixels, label order
            label_rad = np.empty(len(zero) + 1, np.float32)
            label_rad[0] = 0
            cl = zero[:, ::-1] + 0.5
            idx = np.argmin(((cl[:, None, :] - (pix - lo)[None, ::4, :]) ** 2).sum(-1), axis=1) * 4
            label_rad[1:] = v.radius[np.minimum(idx, len(v.radius) - 1)] / texel_m
            rad = label_rad[labels]
            inside = dist < rad
            rr = np.where(inside, dist / np.maximum(rad, 1e-6), 1.0).astype(np.float32)
            top = np.where(inside, ((2.0 - 2.0 * EMBED_FRACTION) - 1.0 + np.sqrt(np.clip(1 - rr**2, 0, 1))) * rad * texel_m, 0)
            sub = (slice(lo[1], hi[1]), slice(lo[0], hi[0]))
            take = inside & (top >= height[sub] - 1e-9)
            height[sub] = np.where(take, top, height[sub])
            vessel_id[sub] = np.where(take, k, vessel_id[sub])
            rel[sub] = np.where(take, rr, rel[sub])
        return origin, height, vessel_id, rel

    # --------------------------------------------------------------- generation
    def _generate(self, rng: np.random.Generator):
        cfg = self.cfg
        # The optic disc sits outside the field; vessels radiate from it across the region.
        disc_dir = rng.uniform(0, 2 * np.pi)
        disc = self.center_xy + rng.uniform(6e-3, 9e-3) * np.array([np.cos(disc_dir), np.sin(disc_dir)])
        vessels = []
        kinds = [VEIN] * cfg.n_veins + [ARTERY] * cfg.n_arteries
        rng.shuffle(kinds)
        # Aim each main vessel at its own point on a line across the field centre.
        across = np.array([-np.sin(disc_dir), np.cos(disc_dir)])
        offsets = np.linspace(-1.8e-3, 1.8e-3, len(kinds)) if len(kinds) > 1 else np.zeros(1)
        for kind, off in zip(kinds, offsets):
            lo, hi = cfg.vein_diameter_um if kind == VEIN else cfg.artery_diameter_um
            diameter = rng.uniform(lo, hi) * 1e-6
            aim = self.center_xy + (off + rng.normal(0, 0.15e-3)) * across
            heading = np.arctan2(*(aim - disc)[::-1])
            xy = self._walk(rng, disc, heading, curvature=rng.uniform(0.05, 0.25))
            vessels.append(self._vessel(rng, kind, xy, diameter))
            if rng.uniform() < cfg.branch_probability:
                start = int(rng.integers(len(xy) // 4, 3 * len(xy) // 4))
                tang = xy[min(start + 1, len(xy) - 1)] - xy[start]
                ang = np.arctan2(tang[1], tang[0]) + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
                bxy = self._walk(rng, xy[start], ang, curvature=rng.uniform(0.1, 0.4))
                if len(bxy) * STEP_M > 1e-3:
                    vessels.append(self._vessel(rng, kind, bxy, diameter * rng.uniform(0.6, 0.85), lo * 0.6e-6))
        return vessels

    def _walk(self, rng, start, heading, curvature):
        """A smooth random walk from ``start`` until it leaves the region."""
        pts = [np.asarray(start, float)]
        turn, entered = 0.0, False
        half = REGION_M / 2 + 0.5e-3
        for _ in range(int(4 * REGION_M / STEP_M)):
            turn = 0.99 * turn + rng.normal(0, curvature * 0.002)
            heading += turn
            p = pts[-1] + STEP_M * np.array([np.cos(heading), np.sin(heading)])
            pts.append(p)
            inside = bool(np.all(np.abs(p - self.center_xy) < half))
            if entered and not inside:
                break
            entered |= inside
        xy = np.array(pts)
        keep = np.all(np.abs(xy - self.center_xy) < half, axis=1)
        return xy[keep] if keep.sum() > 1 else xy[:2]

    def _vessel(self, rng, kind, xy, diameter, min_diameter=30e-6):
        cfg = self.cfg
        taper = np.linspace(1.0, rng.uniform(0.8, 0.95), len(xy))
        radius = np.maximum(diameter * taper, min_diameter) / 2
        u = lambda r: rng.uniform(*r) * 1e-6  # noqa: E731 - a range in um, drawn in metres
        return Vessel(
            kind=kind,
            xy=xy,
            radius=radius,
            wall_m=u(cfg.wall_thickness_um),
            tenting_m=u(cfg.tenting_depth_um),
            release_jump_m=u(cfg.release_jump_um),
            release_s=rng.uniform(*cfg.puncture_release_s),
            far_wall_tenting_m=u(cfg.far_wall_tenting_um),
        )

    def _index_segments(self):
        a, b, ra, rb, vid, kind = [], [], [], [], [], []
        for k, v in enumerate(self.vessels):
            a.append(v.xy[:-1])
            b.append(v.xy[1:])
            ra.append(v.radius[:-1])
            rb.append(v.radius[1:])
            vid.append(np.full(len(v.xy) - 1, k))
            kind.append(np.full(len(v.xy) - 1, v.kind))
        self._seg_a, self._seg_b = np.concatenate(a), np.concatenate(b)
        self._seg_ra, self._seg_rb = np.concatenate(ra), np.concatenate(rb)
        self._seg_vessel, self._seg_kind = np.concatenate(vid), np.concatenate(kind)
        self._seg_len2 = np.maximum(np.einsum("ij,ij->i", self._seg_b - self._seg_a, self._seg_b - self._seg_a), 1e-18)
        # Spatial hash: each cell lists the segments within one cell of it.
        mid = (self._seg_a + self._seg_b) / 2 - self.center_xy
        cells = np.floor(mid / GRID_M).astype(int)
        buckets: dict[tuple[int, int], list[int]] = {}
        for i, (cx, cy) in enumerate(cells):
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    buckets.setdefault((cx + dx, cy + dy), []).append(i)
        self._grid = {k: np.array(v) for k, v in buckets.items()}
        self._cell_geometry: dict[tuple[int, int], tuple] = {}

    def _segments(self, cand: np.ndarray) -> tuple:
        """Segments ``cand``: (indices, start points, start-to-end vectors, squared lengths)."""
        a = self._seg_a[cand]
        return cand, a, self._seg_b[cand] - a, self._seg_len2[cand]
