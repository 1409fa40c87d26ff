"""Needle-tissue mechanics (issue: contact at the surface, puncture only after
tenting, the release jump, double puncture reachable, damage recorded)."""

import numpy as np
import pytest

from rvc.config import EyeConfig, NeedleConfig
from rvc.sim.eye import VEIN, Eye
from rvc.sim.tissue import CONTACT, FREE, LUMEN, TENTING, NeedleTissue

PITCH = np.deg2rad(25.0)
STEP = 0.5e-6
ZERO = np.zeros(3)


def _setup(seed=4):
    eye = Eye(EyeConfig(), seed, center_xy=(0.0, 0.0), apex_z=-1e-3)
    vessel = max((v for v in eye.vessels if v.kind == VEIN), key=lambda v: len(v.xy))
    i = len(vessel.xy) // 2
    p = vessel.xy[i]
    tang = vessel.xy[i + 1] - vessel.xy[i - 1]
    tang /= np.linalg.norm(tang)
    axis = np.array([np.cos(PITCH) * tang[0], np.cos(PITCH) * tang[1], -np.sin(PITCH)])
    return eye, vessel, p, axis


def _lower_to_contact(mech, eye, p, axis, t=0.0):
    z = eye.surface_z(p) + 100e-6
    while mech.state.phase == FREE:
        z -= STEP
        t += 1e-3
        mech.step(np.array([p[0], p[1], z]), axis, ZERO, t)
    return z, t


def _insert_to_puncture(mech, k, axis, t):
    """Forward along the needle in STEP increments until the vein wall gives; the kinematic tip and time then."""
    while mech.state.puncture_time is None:
        k = k + STEP * axis
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    return k, t


def test_contact_happens_at_the_surface():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, _ = _lower_to_contact(mech, eye, p, axis)
    assert abs(z - eye.surface_z(p)) <= STEP
    assert mech.state.phase == CONTACT and mech.state.contact_time is not None
    assert mech.state.vessel == eye.vessels.index(vessel)


def test_pressing_deflects_the_tip_and_dimples_but_never_punctures():
    eye, vessel, p, axis = _setup()
    cfg = EyeConfig()
    mech = NeedleTissue(eye, cfg, NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    surface = eye.surface_z(p)
    for _ in range(200):  # 100 um of pure lowering past contact
        z -= STEP
        t += 1e-3
        st = mech.step(np.array([p[0], p[1], z]), axis, ZERO, t)
    press = surface - z
    assert st.phase == CONTACT and st.puncture_time is None
    assert st.dimple_depth == pytest.approx(cfg.tissue_share * press, rel=1e-6)
    assert st.deflection[2] == pytest.approx((1 - cfg.tissue_share) * press, rel=1e-6)  # the tip bends up
    assert st.tip[2] == pytest.approx(surface - st.dimple_depth, abs=1e-9)  # it rests on the dent
    # the tip segment flattened about its elbow: the tip slid forward along the heading
    heading = axis[:2] / np.linalg.norm(axis[:2])
    slide = float(np.dot(st.deflection[:2], heading))
    assert slide == pytest.approx(st.deflection[2] * np.tan(PITCH), rel=0.1)
    assert np.linalg.norm(st.tip - (np.array([p[0], p[1], z]) - 4e-3 * axis)) == pytest.approx(4e-3, rel=1e-9)
    assert not st.damage


def test_puncture_only_after_tenting_then_release_jump():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    k = np.array([p[0], p[1], z - 20e-6])
    mech.step(k, axis, ZERO, t)
    travelled = 0.0
    while mech.state.puncture_time is None:
        before_phase, lag = mech.state.phase, mech.state.lag
        k = k + STEP * axis
        travelled += STEP
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    # the wall tented first and gave when the forward travel reached its tenting depth
    assert before_phase == TENTING and lag > 0.9 * vessel.release_jump_m
    assert abs(travelled * np.cos(PITCH) - vessel.tenting_m) <= STEP
    assert mech.state.phase == LUMEN
    tip_at_puncture = mech.state.tip.copy()
    # hold the kinematic tip still: the stored deflection releases, the tip springs forward
    mech.step(k, axis, ZERO, t + vessel.release_s + 1e-3)
    jump = np.dot(mech.state.tip - tip_at_puncture, axis)
    assert jump == pytest.approx(vessel.release_jump_m, abs=1e-6)
    assert mech.state.pop_intensity > 0


def test_double_puncture_is_reachable_and_recorded():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    k = np.array([p[0], p[1], z - 10e-6])
    for _ in range(4000):
        k = k + STEP * axis
        t += 1e-3
        mech.step(k, axis, ZERO, t)
        if mech.state.double_puncture_time is not None:
            break
    st = mech.state
    assert st.puncture_time is not None and st.double_puncture_time > st.puncture_time
    assert any("double puncture" in d for d in st.damage)
    # the far wall was met below the lumen's entry point
    assert st.tip[2] < st.puncture_tip[2]


def test_a_tip_dragged_from_the_retina_onto_a_vein_then_pushed_forward_tents_that_vein():
    eye, vessel, p, axis = _setup()
    heading = axis[:2] / np.linalg.norm(axis[:2])
    side = np.array([-heading[1], heading[0]])
    r = float(vessel.radius.mean())
    q = p + side * (r + 60e-6)  # bare retina beside the vein
    assert eye.nearest_vessel(q).distance > eye.nearest_vessel(q).radius
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, q, axis)
    assert mech.state.vessel == -1
    k = np.array([q[0], q[1], z - 5e-6])
    while np.dot(k[:2] - p, side) > 0:  # dragged sideways (and a little back) onto the vein, pressed all along
        k[:2] -= STEP * side + 0.05 * STEP * heading
        k[2] = min(k[2], eye.surface_z(k[:2]) - 5e-6)
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    assert mech.state.phase == CONTACT and mech.state.vessel == eye.vessels.index(vessel) and not mech.state.damage
    _insert_to_puncture(mech, k, axis, t)
    assert mech.state.phase == LUMEN and not mech.state.damage


def test_cutting_into_bare_retina_is_damage():
    eye, vessel, p, axis = _setup()
    # find bare retina: a point at least 300 um from every vessel
    rng = np.random.default_rng(1)
    while True:
        q = rng.uniform(-2e-3, 2e-3, 2)
        hit = eye.nearest_vessel(q)
        if hit is None or hit.distance > 300e-6:
            break
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, q, axis)
    assert mech.state.vessel == -1
    k = np.array([q[0], q[1], z])
    for _ in range(200):
        k = k + STEP * axis
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    assert mech.state.puncture_time is None
    assert any("retina" in d for d in mech.state.damage)


def test_pressing_too_hard_breaks_the_tip():
    eye, vessel, p, axis = _setup()
    needle = NeedleConfig(max_deflection_um=40.0)
    mech = NeedleTissue(eye, EyeConfig(), needle)
    z, t = _lower_to_contact(mech, eye, p, axis)
    mech.step(np.array([p[0], p[1], z - 80e-6]), axis, ZERO, t + 0.1)
    assert any("broke" in d for d in mech.state.damage)


def test_harm_is_recorded_once_per_contact_and_again_at_the_next():
    """A campaign's sites share one eye: the same harm at a later site must show in its trial's damage."""
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig(max_deflection_um=40.0))
    z, t = _lower_to_contact(mech, eye, p, axis)
    for k in range(3):  # held pressed: one contact, one record
        mech.step(np.array([p[0], p[1], z - 80e-6]), axis, ZERO, t + 0.1 + k * 1e-3)
    assert sum("broke" in d for d in mech.state.damage) == 1
    mech.step(np.array([p[0], p[1], z + 100e-6]), axis, ZERO, t + 0.2)  # lifted off: the contact ends
    assert mech.state.phase == FREE
    z, t = _lower_to_contact(mech, eye, p, axis, t + 0.3)
    mech.step(np.array([p[0], p[1], z - 80e-6]), axis, ZERO, t + 0.1)
    assert sum("broke" in d for d in mech.state.damage) == 2


def test_a_double_puncture_counts_after_the_needle_is_withdrawn():
    from rvc.config import load_scenario
    from rvc.sim.tissue import DOUBLE_PUNCTURE
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario(None), render=False)
    before = len(world.truth().damage)
    world.tissue.state.damage.append(DOUBLE_PUNCTURE)  # pierced, then withdrawn: the flag is down, the record stays
    g = world.truth()
    assert not g.double_punctured and g.double_punctured_since(before) and not g.double_punctured_since(before + 1)


def test_lifting_off_releases_contact_and_breathing_moves_the_tissue():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    mech.step(np.array([p[0], p[1], z + 50e-6]), axis, ZERO, t + 0.01)
    assert mech.state.phase == FREE and mech.state.dimple_depth == 0.0
    # the eye rising 60 um under a still needle brings the tissue into contact
    mech.step(np.array([p[0], p[1], z + 50e-6]), axis, np.array([0, 0, 60e-6]), t + 0.02)
    assert mech.state.phase == CONTACT


def test_far_wall_holds_a_vertical_push_and_gives_to_forward_travel():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    k, t = _insert_to_puncture(mech, np.array([p[0], p[1], z]), axis, t)
    t += 1.0  # let the release finish
    for _ in range(300):  # 150 um straight down: the far wall is pressed, not cut
        k = k - np.array([0, 0, STEP])
        t += 1e-3
        st = mech.step(k, axis, ZERO, t)
    assert st.phase == LUMEN and st.double_puncture_time is None
    hit = eye.nearest_vessel(st.tip[:2])
    r = np.hypot(hit.distance, st.tip[2] - eye.vessel_center_z(hit.point, hit.radius))
    assert r <= hit.radius - vessel.wall_m + 1e-9  # held on the inner wall
    travel = 0.0
    while mech.state.double_puncture_time is None and travel < 200e-6:
        k = k + STEP * axis
        travel += STEP
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    assert mech.state.double_puncture_time is not None
    assert travel * np.cos(PITCH) == pytest.approx(vessel.far_wall_tenting_m, abs=2 * STEP)


def test_pressed_tip_skids_sideways_off_the_vessel_crown_in_proportion_to_the_bend():
    eye, vessel, p, axis = _setup()
    heading = axis[:2] / np.linalg.norm(axis[:2])
    side = np.array([-heading[1], heading[0]])
    lateral = {}
    for skid in (0.0, 0.6):
        mech = NeedleTissue(eye, EyeConfig(), NeedleConfig(lateral_skid=skid))
        z, t = _lower_to_contact(mech, eye, p, axis)
        for _ in range(80):  # 40 um of pure lowering past contact
            z -= STEP
            t += 1e-3
            st = mech.step(np.array([p[0], p[1], z]), axis, ZERO, t)
        lateral[skid] = float(st.deflection[:2] @ side)
        bend = st.deflection[2]
    assert abs(lateral[0.6] - lateral[0.0]) == pytest.approx(0.6 * bend, rel=1e-6)


def test_a_tip_lifted_out_of_the_tissue_anywhere_is_free_again():
    eye, vessel, p, axis = _setup()
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    k = np.array([p[0], p[1], z - 10e-6])
    while mech.state.phase != LUMEN:
        k = k + STEP * axis
        t += 1e-3
        mech.step(k, axis, ZERO, t)
    far = k + np.array([0.6e-3, 0.6e-3, 0.0])  # away from the entry hole (as a careless reposition would)
    far[2] = eye.surface_z(far[:2]) + 0.2e-3
    st = mech.step(far, axis, ZERO, t + 1.0)
    assert st.phase == FREE and st.vessel == -1


def test_a_tip_in_the_lumen_stays_there_where_an_artery_crosses_the_vein():
    """Inside the punctured vein the vein's own wall holds the tip, whatever vessel's centreline is
    nearer: where an artery crosses the vein the nearest one is the artery's, and a tip in the vein's
    upper lumen, above the artery's top, was taken for withdrawn (session 23, trial 18: it was then said
    to cut the artery)."""
    eye, _, _, _ = _setup()
    vi, k = 7, 178  # vein 7 of this eye meets an artery here
    vein = eye.vessels[vi]
    p = vein.xy[k]
    tang = vein.xy[k + 1] - vein.xy[k - 1]
    tang /= np.linalg.norm(tang)
    side = np.array([-tang[1], tang[0]])  # across the vein, toward the artery
    heading = (tang + 0.3 * side) / np.linalg.norm(tang + 0.3 * side)  # along the vein, a little toward it
    axis = np.array([np.cos(PITCH) * heading[0], np.cos(PITCH) * heading[1], -np.sin(PITCH)])
    assert vein.kind == VEIN and eye.nearest_vessel(p).index == vi
    mech = NeedleTissue(eye, EyeConfig(), NeedleConfig())
    z, t = _lower_to_contact(mech, eye, p, axis)
    kin, t = _insert_to_puncture(mech, np.array([p[0], p[1], z]), axis, t)
    t += 1.0
    st = mech.step(kin, axis, ZERO, t)  # the release is over
    # inside the vein's lumen, 0.4 of its radius off its centreline and high in it, where the artery is nearer
    at = p + 0.4 * vein.radius[k] * side
    own = eye.nearest_vessel(at, vessel=vi)
    r_in = own.radius - vein.wall_m
    goal = np.array([*at, eye.vessel_center_z(own.point, own.radius) + 0.8 * np.sqrt(r_in**2 - own.distance**2)])
    artery = eye.nearest_vessel(at)
    assert eye.vessels[artery.index].kind != VEIN
    za = eye.vessel_center_z(artery.point, artery.radius)
    assert goal[2] > za and np.hypot(artery.distance, goal[2] - za) > artery.radius  # outside the artery, above it
    start = st.tip.copy()
    for f in np.linspace(0.0, 1.0, 100)[1:]:
        t += 1e-3
        st = mech.step(start + f * (goal - start), axis, ZERO, t)
        assert st.phase == LUMEN, f"left the lumen at {f:.2f} of the way"
    assert st.double_puncture_time is None and st.damage == []
    assert np.allclose(st.tip, goal)
