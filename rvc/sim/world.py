"""The simulated bench: SHER, open-sky eye, needle-tissue mechanics and microscope
on one clock (DESIGN.md: a step-driven sim clock, the same loop on the wall clock).

The controller side sees only :attr:`SimWorld.robot` (a :class:`rvc.interfaces.Robot`)
and :attr:`SimWorld.camera` (a :class:`rvc.interfaces.Microscope`).  Everything
else here, above all :meth:`SimWorld.truth`, is ground truth for metrics,
recordings, dataset labels and test oracles.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np

from rvc.config import FAULT_KINDS, FaultConfig, Scenario
from rvc.robot.kinematics import SherKinematics
from rvc.sim.clock import SimClock
from rvc.sim.eye import Eye
from rvc.sim.microscope import CameraState, MicroscopeRenderer, RenderScene, project
from rvc.sim.sher import SimSher
from rvc.sim.tissue import DOUBLE_PUNCTURE, NeedleTissue
from rvc.types import Frame

START_HEIGHT_M = 1.2e-3  # tip above the retina at q = 0
BEND_M = 0.6e-3  # length of the pliable distal tip that takes the deflection
TISSUE_HZ = 600.0  # mechanics update rate: puncture timing resolution ~ 1.7 ms
# Arc lengths (m) from the tip at which the tip segment is sampled: dense near the tip.
TIP_SAMPLES_M = np.array([0, 8, 16, 28, 44, 64, 90, 125, 170, 230, 310, 420, 560, 750, 1000, 1350, 1800, 2400, 3100, 4000]) * 1e-6


@dataclass(frozen=True)
class GroundTruth:
    """What really happened at time ``t`` (never given to the controller)."""

    t: float
    tip_m: np.ndarray  # true tip, world
    kinematic_tip_m: np.ndarray  # undeflected tip from the true joints
    tip_px: np.ndarray  # projection of the true tip in the current camera
    phase: str
    contact: bool
    contact_time: float | None
    punctured: bool
    puncture_time: float | None
    puncture_tip_m: np.ndarray | None
    double_punctured: bool
    damage: tuple[str, ...]
    px_per_mm: float

    def double_punctured_since(self, n_damage: int) -> bool:
        """Whether the far wall was pierced since the first ``n_damage`` entries of ``damage``: now, or
        earlier in a contact the needle has since been withdrawn from (which clears ``double_punctured``)."""
        return self.double_punctured or DOUBLE_PUNCTURE in self.damage[n_damage:]

    def as_json(self) -> dict:
        um = lambda v: None if v is None else [round(float(x) * 1e6, 3) for x in v]  # noqa: E731
        return {
            "t": round(self.t, 6),
            "tip_px": [round(float(x), 3) for x in self.tip_px],
            "tip_um": um(self.tip_m),
            "phase": self.phase,
            "contact": self.contact,
            "punctured": self.punctured,
            "double_punctured": self.double_punctured,
            "damage": list(self.damage),
        }


def _patch(image: np.ndarray, centre, radius_px: float, bright: bool) -> None:
    """A soft-edged patch over ``centre``: saturated glare of the light pipe, or dark debris/blood."""
    h, w = image.shape[:2]
    yy, xx = np.ogrid[:h, :w]
    r = np.hypot(xx - centre[0], yy - centre[1]) / radius_px
    alpha = np.clip(1.5 - r, 0.0, 1.0)[..., None]
    colour = np.array([255.0, 250.0, 240.0]) if bright else np.array([40.0, 12.0, 8.0])
    image[...] = (image * (1 - alpha) + colour * alpha).astype(np.uint8)


class SimCamera:
    """Delivers rendered frames after the microscope latency (the Microscope protocol)."""

    def __init__(self, clock, latency_s: float):
        self.clock = clock
        self.latency_s = latency_s
        self._pending: deque[tuple[float, Frame]] = deque()
        self._latest: Frame | None = None

    def push(self, frame: Frame, extra_latency_s: float = 0.0):
        self._pending.append((frame.t + self.latency_s + extra_latency_s, frame))

    def grab(self) -> Frame | None:
        now = self.clock.now()
        while self._pending and self._pending[0][0] <= now + 1e-12:
            self._latest = self._pending.popleft()[1]
        return self._latest


class SimWorld:
    """One simulated eye under the microscope with the SHER holding the needle above it."""

    def __init__(self, scenario: Scenario, clock: SimClock | None = None, render: bool = True):
        self.scenario = scenario
        self.clock = clock or SimClock()
        self.kin = SherKinematics()
        rng = np.random.default_rng([scenario.seed, 0x3D])
        self.q0 = np.zeros(5)
        tip0 = self.kin.tip_pose(self.q0).translation
        # The eye sits under the tip with a seeded offset; its lowest point START_HEIGHT_M below.
        center = tip0[:2] + rng.uniform(-0.6e-3, 0.6e-3, 2)
        self.eye = Eye(scenario.eye, scenario.seed, center_xy=center, apex_z=tip0[2] - START_HEIGHT_M)
        self.tissue = NeedleTissue(self.eye, scenario.eye, scenario.needle)
        self.robot = SimSher(self.kin, scenario.robot, self.clock, self.q0)
        mc = scenario.microscope
        view = tip0[:2] + rng.uniform(-0.3e-3, 0.3e-3, 2)
        focus_z = float(self.eye.retina_z(*view)) + mc.focus_offset_um * 1e-6
        self._camera0 = CameraState.from_config(mc, np.array([view[0], view[1], focus_z]))
        self.camera_state = self._camera0
        self.renderer = MicroscopeRenderer(mc, self.eye, scenario.seed) if render else None
        self.camera = SimCamera(self.clock, mc.latency_ms * 1e-3)
        self.frame_period = 1.0 / mc.fps
        self.frame_index = 0
        self._frame_truth: deque[GroundTruth] = deque(maxlen=512)
        self._next_frame_t = 0.0
        self._fault_rng = np.random.default_rng([scenario.seed, 0xFA])
        self.faults: list[FaultConfig] = list(scenario.faults)  # the scenario's, and any injected while running
        self._breath_dir = np.array([0.15, 0.1, 1.0]) / np.linalg.norm([0.15, 0.1, 1.0])
        self._update_tissue()
        if render:
            self._capture()

    def place_needle(self, q: np.ndarray) -> None:
        """Bench set-up (datasets, tests): put the SHER at rest at joints ``q`` and
        restart the needle-tissue contact from there."""
        self.robot = SimSher(self.kin, self.scenario.robot, self.clock, q)
        self.tissue = NeedleTissue(self.eye, self.scenario.eye, self.scenario.needle)
        self._update_tissue()

    # --------------------------------------------------------------- stepping
    def step(self, dt: float, render: bool = True) -> None:
        """Advance the world by ``dt`` seconds: robot, mechanics, camera frames.  ``render`` False: the
        frames due are exposed (their truth kept) but not drawn or sent, for a stretch nobody watches
        (the operator's jog between campaign trials, 4 % of a campaign's time); each frame is drawn from
        its own time, so the frames after are the same."""
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        end = self.clock.now() + dt
        while self.clock.now() < end - 1e-12:
            h = min(1.0 / TISSUE_HZ, end - self.clock.now())
            if self.renderer is not None:
                h = min(h, max(self._next_frame_t - self.clock.now(), 1e-9))
            self._robot_faults(self.clock.now())
            self.robot.step(h)
            self.clock.advance(h)
            self._update_tissue()
            if self.renderer is not None and self.clock.now() >= self._next_frame_t - 1e-9:
                self._capture(render)

    def inject(self, kind: str, duration_s: float, value: float = 0.0) -> FaultConfig:
        """Start a fault now (the fault campaign injects them as a procedure reaches a phase)."""
        fault = FaultConfig(kind=kind, at_s=self.clock.now(), duration_s=duration_s, value=value)
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r}; expected one of {', '.join(FAULT_KINDS)}")
        self.faults.append(fault)
        return fault

    def eye_offset(self, t: float | None = None) -> np.ndarray:
        """Breathing displacement of the eye (PHYSICS.md: cyclic, mostly vertical); a
        ``breathing`` fault adds a cycle of its amplitude that starts from rest at its onset
        (the eye does not jump when it begins) and lasts while the fault does."""
        m = self.scenario.motion
        t = self.clock.now() if t is None else t
        w = 2 * np.pi * m.breathing_hz
        um = m.breathing_amplitude_um * np.sin(w * t) + sum(
            f.value * np.sin(w * (t - f.at_s)) for f in self._active_faults(t) if f.kind == "breathing")
        return um * 1e-6 * self._breath_dir

    def _robot_faults(self, t: float) -> None:
        kinds = self._active_faults(t)
        self.robot.comm_lost = any(f.kind == "comm_loss" for f in kinds)
        self.robot.encoder_offset[0] = sum(f.value for f in kinds if f.kind == "encoder_glitch") * 1e-6

    def _update_tissue(self):
        pose = self.kin.tip_pose(self.robot.q_true)
        self.tip_pose = pose  # truth: the undeflected tip frame from the true joints
        self.tissue.step(pose.translation, pose.rotation[:, 2], self.eye_offset(), self.clock.now())

    # ---------------------------------------------------------------- camera
    def _active_faults(self, t: float) -> list[FaultConfig]:
        return [f for f in self.faults if f.at_s <= t and (f.duration_s == 0 or t < f.at_s + f.duration_s)]

    def _camera_at(self, t: float, faults) -> CameraState:
        cam = self._camera0
        for f in faults:
            if f.kind == "magnification_change":
                cam = dataclasses.replace(cam, px_per_mm=f.value)
            elif f.kind == "microscope_bump":
                ang = self._bump_angle(f)
                cam = dataclasses.replace(cam, shift_px=cam.shift_px + f.value * np.array([np.cos(ang), np.sin(ang)]))
        return cam

    def _bump_angle(self, f: FaultConfig) -> float:
        return float(np.random.default_rng([self.scenario.seed, int(f.at_s * 1000)]).uniform(0, 2 * np.pi))

    def _capture(self, render: bool = True):
        t = self._next_frame_t
        self._next_frame_t = t + self.frame_period
        self.frame_index += 1
        faults = self._active_faults(t)
        self.camera_state = self._camera_at(t, faults)
        self._frame_truth.append(self.truth())
        kinds = {f.kind for f in faults}
        if not render or "camera_freeze" in kinds:
            return
        drop = max((f.value for f in faults if f.kind == "dropped_frames"), default=0.0)
        if drop > 0 and self._fault_rng.uniform() < drop:
            return
        image = self.renderer.render(self.render_scene(t), self.camera_state)
        for f in faults:
            if f.kind in ("tip_occlusion", "glare") and f.value > 0:
                _patch(image, project(self.camera_state, self.tissue.state.tip[None])[0], f.value, f.kind == "glare")
        extra = sum(f.value for f in faults if f.kind == "latency_spike") * 1e-3
        self.camera.push(Frame(image=image, t=t), extra_latency_s=extra)

    def needle_centerline(self) -> tuple[np.ndarray, np.ndarray]:
        """True needle centreline (tip first, deflection applied) and outer diameters."""
        pose = self.tip_pose
        z = pose.rotation[:, 2]
        tip_seg = pose.translation[None, :] - TIP_SAMPLES_M[:, None] * z[None, :]
        # The glass is thinnest at the tip (bending stiffness ~ diameter^4), so the
        # deflection bends the distal BEND_M of the needle and fades behind it.
        shape = np.clip(1.0 - TIP_SAMPLES_M / BEND_M, 0.0, 1.0) ** 2
        tip_seg = tip_seg + shape[:, None] * self.tissue.state.deflection[None, :]
        shaft, s_shaft = self.kin.needle_centerline(self.robot.q_true)
        beyond = s_shaft > TIP_SAMPLES_M[-1] + 1e-9
        pts = np.vstack([tip_seg, shaft[beyond]])
        s = np.concatenate([TIP_SAMPLES_M, s_shaft[beyond]])
        nc = self.scenario.needle
        diam = (nc.tip_diameter_um + nc.taper_um_per_mm * s * 1e3) * 1e-6
        return pts, diam

    def render_scene(self, t: float) -> RenderScene:
        st = self.tissue.state
        pts, diam = self.needle_centerline()
        offset = self.eye_offset(t)
        dimple_xy = None if st.contact_xy is None and st.dimple_depth <= 0 else st.tip[:2] - offset[:2]
        pop_xy = None if st.puncture_tip is None else st.puncture_tip[:2] - offset[:2]
        return RenderScene(
            t=t,
            needle_points=pts,
            needle_diameter=diam,
            needle_inside=self.tissue.needle_inside(pts, offset),
            dimple_xy=dimple_xy,
            dimple_depth_m=st.dimple_depth,
            dimple_radius_m=st.dimple_radius,
            pop_xy=pop_xy,
            pop_intensity=st.pop_intensity,
            eye_offset=offset,
        )

    # ----------------------------------------------------------------- truth
    def truth(self) -> GroundTruth:
        st = self.tissue.state
        return GroundTruth(
            t=self.clock.now(),
            tip_m=st.tip.copy(),
            kinematic_tip_m=self.tip_pose.translation.copy(),
            tip_px=project(self.camera_state, st.tip[None, :])[0],
            phase=st.phase,
            contact=st.phase != "free",
            contact_time=st.contact_time,
            punctured=st.puncture_time is not None,
            puncture_time=st.puncture_time,
            puncture_tip_m=None if st.puncture_tip is None else st.puncture_tip.copy(),
            double_punctured=st.double_puncture_time is not None,
            damage=tuple(st.damage),
            px_per_mm=self.camera_state.px_per_mm,
        )

    def truth_at(self, t: float) -> GroundTruth:
        """Ground truth recorded when the frame captured at ``t`` was exposed."""
        for g in reversed(self._frame_truth):
            if abs(g.t - t) < 1e-9:
                return g
        raise KeyError(f"no frame was captured at t={t}")
