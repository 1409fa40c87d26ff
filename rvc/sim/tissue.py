"""Needle-tissue mechanics: contact, tip deflection, dimple, tenting, puncture.

Quasi-static model stepped at the simulation rate (PHYSICS.md: wall, tenting,
release jump are scenario parameters).  Inputs are the *kinematic* tip (where
the undeflected tip would be, from the robot's true joints) and the tip axis.

- Pressing onto tissue (the kinematic tip below the surface by ``press``)
  is shared between the dimple of the tissue (``tissue_share``) and the
  bending of the pliable glass tip about its elbow (the rest): the true tip
  stays on the dented surface, and as the tip segment flattens about the
  elbow the tip slides forward along the needle's heading (and downhill
  sideways on the flank of a vessel).  This deflection is what the NCC cue sees
  (paper, contact detection).  Bending past ``max_deflection_um`` breaks the
  tip: damage.
- Cutting needs motion along the needle: the forward *horizontal* travel
  along the needle's heading (``cut``) since the tip touched where it is (a
  pressed tip that slides back or sideways without cutting touches anew, on
  whatever vessel is under it).  Pure lowering along Z
  only presses (the paper's observation that lowering pushes the vein but
  does not injure it).  On a vein the wall tents with ``cut``; the true tip
  lags the kinematic one by up to ``release_jump`` (stored deflection); when
  ``cut`` reaches the vein's tenting depth the wall gives, the lag relaxes
  over ``release_s`` (a dramatic pop when short, a subtle slow puncture when
  long) and the tip is in the lumen.
- In the lumen the tip moves freely; the inner wall holds it (the needle
  bends), and forward travel of ``far_wall_tenting`` against it punctures the
  far (or side) wall: a double puncture.  Cutting into the retina or an artery past ``retina_puncture_um``
  is damage.

Coordinates: world metres; the eye may move (breathing), so the model works
in eye coordinates (world minus the eye offset).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rvc.config import EyeConfig, NeedleConfig
from rvc.robot.kinematics import SherKinematics
from rvc.sim.eye import VEIN, Eye

FREE, CONTACT, TENTING, LUMEN = "free", "contact", "tenting", "lumen"
LIFTED_M = 50e-6  # a tip this far above the surface is out of the tissue, wherever it left the vessel
DOUBLE_PUNCTURE = "double puncture: needle through the far vessel wall"


@dataclass
class TissueState:
    """Mechanical state plus the ground-truth events it has produced."""

    phase: str = FREE
    tip: np.ndarray = field(default_factory=lambda: np.zeros(3))  # true tip, world m
    deflection: np.ndarray = field(default_factory=lambda: np.zeros(3))  # true - kinematic tip
    press: float = 0.0  # kinematic tip below the unloaded surface, m
    cut: float = 0.0  # forward travel along the needle heading since the tip touched where it is, m
    contact_xy: np.ndarray | None = None  # eye frame
    vessel: int = -1  # vessel under the contact, -1 for bare retina
    dimple_depth: float = 0.0
    dimple_radius: float = 0.0
    lag: float = 0.0  # axial lag of the true tip (stored deflection), m
    contact_time: float | None = None
    puncture_time: float | None = None
    puncture_tip: np.ndarray | None = None  # true tip at the moment the wall gave, world
    double_puncture_time: float | None = None
    damage: list[str] = field(default_factory=list)  # every harm done, in order (once per kind and contact)
    pop_intensity: float = 0.0


class NeedleTissue:
    """Steps the contact mechanics of the needle tip against one :class:`Eye`."""

    def __init__(self, eye: Eye, eye_cfg: EyeConfig, needle_cfg: NeedleConfig,
                 tip_segment_m: float = SherKinematics.TIP_SEGMENT_M):
        self.eye = eye
        self.tip_segment_m = tip_segment_m
        self.tissue_share = eye_cfg.tissue_share
        self.retina_cut_m = eye_cfg.retina_puncture_um * 1e-6
        self.max_deflection_m = needle_cfg.max_deflection_um * 1e-6
        self.skid = needle_cfg.lateral_skid
        self._skid_side = 1.0
        self.state = TissueState()
        self._cut_origin: np.ndarray | None = None  # kinematic tip at first contact, eye frame
        self._far_origin: np.ndarray | None = None  # kinematic tip when the tip met the inner wall
        self._release_lag = self._release_dimple = 0.0
        self._site_damage: set[str] = set()  # the kinds of damage recorded since this contact began
        self._entered = False  # the tip has been inside the lumen proper since the puncture

    def step(self, kin_tip_w: np.ndarray, axis_w: np.ndarray, eye_offset: np.ndarray, t: float) -> TissueState:
        """Advance to time ``t`` with the kinematic tip at ``kin_tip_w`` pointing along ``axis_w``."""
        s = self.state
        p = np.asarray(kin_tip_w, float) - eye_offset  # eye frame
        n = np.asarray(axis_w, float) / np.linalg.norm(axis_w)
        heading = n[:2] / max(np.linalg.norm(n[:2]), 1e-9)
        if s.phase == LUMEN:
            true_eye = self._in_lumen(p, n, t)
        else:
            true_eye = self._on_surface(p, n, heading, t)
        s.tip = true_eye + eye_offset
        s.deflection = true_eye - p
        if s.puncture_time is not None:
            v = self.eye.vessels[s.vessel]
            tau = max(v.release_s, 0.05)
            s.pop_intensity = min(1.0, 0.02 / max(v.release_s, 0.02)) * float(np.exp(-(t - s.puncture_time) / tau))
        return s

    # ------------------------------------------------------------------ phases
    def _on_surface(self, p, n, heading, t):
        s, eye = self.state, self.eye
        if s.phase == FREE and eye.clear_above(p, p[2]):
            return p  # the surface search below could only say the same
        surface = eye.surface_z(p[:2])
        press = surface - p[2]
        if press <= 0.0 and s.phase == FREE:
            return p
        if press <= 0.0 and s.cut <= 0.0:  # lifted off
            self._release_contact()
            return p
        if s.phase == FREE:
            s.phase, s.contact_time = CONTACT, t
            self._touch(p, heading, landed=True)
            ahead = 0.0
        else:
            ahead = float(np.dot(p[:2] - self._cut_origin[:2], heading))
            if s.phase == CONTACT and ahead <= 0.0:  # nothing cut, the tip slid back or sideways
                self._touch(p, heading)
                ahead = 0.0
        s.press = max(press, 0.0)
        s.cut = max(ahead, 0.0)
        vessel = eye.vessels[s.vessel] if s.vessel >= 0 else None
        if s.cut > 0.0:
            if vessel is not None and vessel.kind == VEIN:
                s.phase = TENTING
                s.lag = vessel.release_jump_m * min(s.cut / vessel.tenting_m, 1.0)
                if s.cut >= vessel.tenting_m:
                    return self._puncture(p, n, vessel, t)
            elif s.cut > self.retina_cut_m:
                self._damage("cut into " + ("an artery" if vessel is not None else "the retina"))
        tissue = self.tissue_share * s.press
        bend = s.press - tissue
        if bend > self.max_deflection_m:
            self._damage("needle tip broke against the tissue")
        s.dimple_depth = tissue + (s.cut - s.lag if s.phase == TENTING else 0.0) * abs(n[2])
        s.dimple_radius = max(2.5 * (vessel.radius.mean() if vessel is not None else 30e-6), 4 * s.dimple_depth)
        # The tip segment pivots about the elbow until the tip rests on the dented
        # surface: it flattens and the tip slides forward (the visible deflection),
        # then the stored lag pulls it back along the needle.
        elbow = p - self.tip_segment_m * n
        rest_z = surface - tissue
        # On a sloping surface (the flank of a vessel) the pressed tip also slips downhill
        # sideways, and on a vessel the pliable tip skids off the convex crown toward the side
        # it landed on; the segment swings about the elbow, its length unchanged.
        slope = self._side_slope(p[:2], heading)
        lateral = -np.clip(slope, -1.0, 1.0) * bend - (self.skid * self._skid_side * bend if vessel is not None else 0.0)
        reach = np.sqrt(max(self.tip_segment_m**2 - (elbow[2] - rest_z) ** 2 - lateral**2, 0.0))
        tip_xy = elbow[:2] + reach * heading + lateral * np.array([-heading[1], heading[0]])
        return np.array([*tip_xy, rest_z]) - s.lag * n

    def _touch(self, p, heading, landed: bool = False) -> None:
        """The pressed tip touches the tissue at ``p`` (eye frame): the cut is measured from there, on the
        vessel under it.  Called again whenever the tip, still cutting nothing, slides back or sideways, so a
        tip dragged from the bare retina onto a vein and then pushed along the needle tents that vein (with
        the first touch's vessel kept, it pushed on without ever tenting it).  The skid side is the side the
        tip ``landed`` on, chosen again on each new vessel."""
        s, eye = self.state, self.eye
        s.contact_xy, self._cut_origin = p[:2].copy(), p.copy()
        hit = eye.nearest_vessel(p[:2])
        vessel = hit.index if hit is not None and hit.distance < hit.radius else -1
        if landed or vessel != s.vessel:
            s.vessel = vessel
            self._skid_side = 1.0 if self._side_slope(p[:2], heading) >= 0 else -1.0

    def _puncture(self, p, n, vessel, t):
        s = self.state
        s.phase = LUMEN
        s.puncture_time = t
        s.puncture_tip = p - s.lag * n
        self._release_lag, self._release_dimple = s.lag, s.dimple_depth
        self._far_origin = None
        self._entered = False
        return self._in_lumen(p, n, t)

    def _in_lumen(self, p, n, t):
        s, eye = self.state, self.eye
        v = eye.vessels[s.vessel]
        # the stored deflection springs forward over release_s, the top wall recovers
        frac = 1.0 if v.release_s <= 0 else min((t - s.puncture_time) / v.release_s, 1.0)
        s.lag = self._release_lag * (1.0 - frac)
        s.dimple_depth = self._release_dimple * (1.0 - frac)
        tip = p - s.lag * n
        # the punctured vessel's own wall, not the nearest vessel's: where an artery crosses the vein
        # the nearest centreline can be the artery's with the tip inside the vein (paper campaign,
        # session 23, trial 18: the tip in the lumen taken for withdrawn, then "cutting" the artery)
        hit = eye.nearest_vessel(tip[:2], vessel=s.vessel)
        zc = None if hit is None else eye.vessel_center_z(hit.point, hit.radius)
        top = eye.surface_z(tip[:2])
        if hit is not None and hit.distance < hit.radius:
            top = max(top, eye.vessel_top_z(hit))
        if tip[2] > top + LIFTED_M:  # out of the tissue, wherever it left the vessel
            return self._withdrawn(tip)
        if hit is None:
            return tip
        offset = np.array([*(tip[:2] - hit.point), tip[2] - zc])
        radial = float(np.linalg.norm(offset))
        r_in = max(hit.radius - v.wall_m, 1e-6)
        near_hole = np.linalg.norm(tip - s.puncture_tip) < 4.0 * v.wall_m
        if offset[2] > 0 and radial > hit.radius and near_hole:  # withdrawn back out through the entry hole
            return self._withdrawn(tip)
        if s.double_puncture_time is not None:
            return tip  # through the far wall: nothing holds the tip any more
        if radial <= r_in:
            self._far_origin = None
            self._entered = True
            return tip
        if not self._entered and near_hole:
            return tip  # still passing through the hole it cut in the near wall
        # On the inner wall: the wall holds the tip (the needle bends) and is cut
        # only by forward travel along the needle, like the near wall.
        if self._far_origin is None:
            self._far_origin = p.copy()
        heading = n[:2] / max(np.linalg.norm(n[:2]), 1e-9)
        if float(np.dot(p[:2] - self._far_origin[:2], heading)) >= v.far_wall_tenting_m:
            s.double_puncture_time = t
            self._damage(DOUBLE_PUNCTURE)
            return tip
        held = offset * (r_in / radial)
        return np.array([*(hit.point + held[:2]), zc + held[2]])

    # ----------------------------------------------------------------- helpers
    def _withdrawn(self, tip):
        """The needle is out of the vessel: free again."""
        self._release_contact()
        self.state.lag, self.state.vessel = 0.0, -1
        self._entered = False
        return tip

    def _side_slope(self, xy, heading) -> float:
        """Surface slope across the needle's heading at ``xy`` (eye frame)."""
        side = 3e-6 * np.array([-heading[1], heading[0]])
        return float(self.eye.surface_z(xy + side) - self.eye.surface_z(xy - side)) / 6e-6

    def _release_contact(self):
        """The needle is free again: the site's events end (damage stays on record)."""
        s = self.state
        s.phase, s.press, s.cut, s.lag = FREE, 0.0, 0.0, 0.0
        s.dimple_depth = s.pop_intensity = 0.0
        s.contact_xy = s.contact_time = s.puncture_time = s.puncture_tip = s.double_puncture_time = None
        self._cut_origin = None
        self._site_damage.clear()

    def _damage(self, what: str):
        """Record ``what`` once per contact: a later contact that does the same harm again (the next
        site of a campaign's eye, a second insertion) is recorded again."""
        if what not in self._site_damage:
            self._site_damage.add(what)
            self.state.damage.append(what)

    def needle_inside(self, points_w: np.ndarray, eye_offset: np.ndarray) -> np.ndarray:
        """Which needle centreline points are inside the punctured vessel (for the renderer)."""
        s = self.state
        inside = np.zeros(len(points_w), bool)
        if s.puncture_time is None or s.vessel < 0:
            return inside
        for i, q in enumerate(np.asarray(points_w) - eye_offset):
            hit = self.eye.nearest_vessel(q[:2], vessel=s.vessel)
            if hit is None or hit.distance > hit.radius:
                if i > 0:
                    break
                continue
            zc = self.eye.vessel_center_z(hit.point, hit.radius)
            inside[i] = np.hypot(hit.distance, q[2] - zc) < hit.radius
            if not inside[i] and i > 0:
                break
        return inside
