"""Eye geometry: seeded vessel network, surfaces, queries."""

import numpy as np

from rvc.config import EyeConfig
from rvc.sim.eye import ARTERY, VEIN, Eye


def test_network_is_seeded_and_in_range():
    cfg = EyeConfig()
    a, b, c = Eye(cfg, 5), Eye(cfg, 5), Eye(cfg, 6)
    assert len(a.vessels) == len(b.vessels)
    assert all(np.array_equal(u.xy, v.xy) for u, v in zip(a.vessels, b.vessels))
    assert not np.allclose(a.vessels[0].xy[:10], c.vessels[0].xy[:10])
    kinds = {v.kind for v in a.vessels}
    assert kinds == {VEIN, ARTERY}
    lo, hi = cfg.vein_diameter_um
    mains = [v for v in a.vessels if v.kind == VEIN]
    assert max(2 * v.radius.max() * 1e6 for v in mains) <= hi + 1e-6
    assert all(2 * v.radius.min() * 1e6 >= 30 - 1e-6 for v in a.vessels)
    for v in a.vessels:
        w = v.wall_m * 1e6
        assert cfg.wall_thickness_um[0] <= w <= cfg.wall_thickness_um[1]


def test_veins_cross_the_field_of_view():
    for seed in range(1, 9):
        eye = Eye(EyeConfig(), seed)
        near = [np.min(np.linalg.norm(v.xy - eye.center_xy, axis=1)) for v in eye.vessels if v.kind == VEIN]
        assert min(near) < 1.0e-3, seed


def test_surface_is_a_cup_with_vessels_on_top():
    eye = Eye(EyeConfig(), 3, center_xy=(0.0, 0.0), apex_z=-1e-3)
    assert abs(eye.retina_z(0.0, 0.0) + 1e-3) < 1e-12
    assert eye.retina_z(2e-3, 0.0) > eye.retina_z(1e-3, 0.0) > -1e-3  # rises toward the rim
    v = next(v for v in eye.vessels if v.kind == VEIN)
    p = v.xy[len(v.xy) // 2]
    hit = eye.nearest_vessel(p)
    assert hit.index == eye.vessels.index(v) and hit.distance < 1e-9
    top = eye.surface_z(p) - eye.retina_z(*p)
    assert 1.0 * hit.radius < top < 2.0 * hit.radius  # a round vessel half-embedded


def test_raster_height_matches_surface():
    eye = Eye(EyeConfig(), 2, center_xy=(0.0, 0.0))
    texel = 8e-6
    origin, height, vid, rel = eye.rasterize(texel)
    assert height.shape == vid.shape == rel.shape
    rng = np.random.default_rng(0)
    v = eye.vessels[0]
    for p in v.xy[rng.integers(0, len(v.xy), 20)]:
        i, j = np.round((p - origin) / texel - 0.5).astype(int)
        if 0 <= i < height.shape[1] and 0 <= j < height.shape[0]:
            expect = eye.surface_z(p) - eye.retina_z(*p)
            assert abs(height[j, i] - expect) < 0.25 * v.radius.max()
            assert vid[j, i] >= 0


def test_vein_points_along_a_heading_are_on_veins_running_that_way():
    eye = Eye(EyeConfig(), 3)
    heading = np.array([1.0, 0.0])
    pts, radii = eye.vein_points_along(heading, min_cos=0.9)
    assert len(pts) > 0 and len(pts) == len(radii)
    for p, r in zip(pts[::7], radii[::7]):
        hit = eye.nearest_vessel(p)
        assert hit is not None and hit.distance < 1e-9 and eye.vessels[hit.index].kind == VEIN
        assert abs(hit.tangent @ heading) > 0.85  # the segment's tangent; the sampled one may differ a little
        assert abs(hit.radius - r) < 2e-6


def test_tip_placements_near_veins_when_asked():
    from rvc.config import load_scenario
    from rvc.sim.datasets import random_needle_joints
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario(), render=False)
    rng = np.random.default_rng(0)
    for _ in range(20):
        world.place_needle(random_needle_joints(world, rng, vein_share=1.0))
        pose = world.tip_pose
        heading = pose.rotation[:2, 2] / np.linalg.norm(pose.rotation[:2, 2])
        across = np.array([-heading[1], heading[0]])
        pts, radii = world.eye.vein_points_along(heading)
        d = pose.translation[:2] - pts
        # within two radii across and 0.2 mm along the heading of a vein point running along it
        assert np.any((np.abs(d @ across) <= 2 * radii + 1e-9) & (np.abs(d @ heading) <= 0.2e-3 + 1e-9))


def test_vein_junction_points_are_vein_points_near_another_vessel():
    eye = Eye(EyeConfig(), 3)
    heading = np.array([1.0, 0.0])
    pts, _ = eye.vein_points_along(heading)
    near, radii = eye.vein_junctions_along(heading, within_m=0.15e-3)
    assert 0 < len(near) < len(pts) and len(near) == len(radii)
    assert all(np.any(np.all(np.isclose(pts, p), axis=1)) for p in near)  # a subset of the vein points
    for p in near[::5]:
        own = eye.nearest_vessel(p).index
        others = np.concatenate([v.xy for j, v in enumerate(eye.vessels) if j != own])
        assert np.min(np.hypot(*(others - p).T)) < 0.15e-3


def test_junction_share_zero_draws_the_same_placements():
    from rvc.config import load_scenario
    from rvc.sim.datasets import random_needle_joints
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario(), render=False)
    a = [random_needle_joints(world, np.random.default_rng(k), vein_share=1.0) for k in range(5)]
    b = [random_needle_joints(world, np.random.default_rng(k), vein_share=1.0, junction_share=0.0) for k in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = [random_needle_joints(world, np.random.default_rng(k), vein_share=1.0, junction_share=1.0) for k in range(5)]
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_tip_heights_are_drawn_from_the_range_asked_for():
    from rvc.config import load_scenario
    from rvc.sim.datasets import random_needle_joints
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario(), render=False)
    heights = []
    for k in range(40):
        world.place_needle(random_needle_joints(world, np.random.default_rng(k), vein_share=0.5, heights_um=(-20, 50)))
        tip = world.tissue.state.tip
        heights.append(1e6 * (tip[2] - world.eye.surface_z(tip[:2])))
    assert -20.5 < min(heights) < 0 < 50 - 10 < max(heights) < 50.5  # pressing (the tissue's rest surface) to 50 um up


def test_clear_above_never_claims_a_point_at_or_below_the_surface():
    eye = Eye(EyeConfig(), 3)
    rng = np.random.default_rng(0)
    # points over vessels (where the bound is tightest) and anywhere in the field
    on_vessels = np.concatenate([v.xy for v in eye.vessels])[rng.integers(0, 10**9, 1500) % sum(len(v.xy) for v in eye.vessels)]
    xy = np.concatenate([on_vessels + rng.normal(0, 30e-6, on_vessels.shape), eye.center_xy + rng.uniform(-3e-3, 3e-3, (1500, 2))])
    surface = np.array([eye.surface_z(p) for p in xy])
    for dz in (-50e-6, 0.0, 1e-6, 60e-6, 200e-6):
        clear = np.array([eye.clear_above(p, z + dz) for p, z in zip(xy, surface)])
        assert not clear[np.full(len(xy), dz <= 0)].any()
        if dz >= 200e-6:
            assert clear.all()  # a needle 0.2 mm up skips the search everywhere in the field


def test_nearest_vessel_is_the_same_found_through_a_cell_gathered_once_or_per_query():
    """The mechanics' query (no kind, no vessel) reuses each grid cell's gathered segments; the answer is that
    of the filtered query restricted to the vessel it finds, to the bit."""
    eye = Eye(EyeConfig(), 3)
    rng = np.random.default_rng(1)
    found = 0
    for xy in eye.center_xy + rng.uniform(-2e-3, 2e-3, (300, 2)):
        first, again = eye.nearest_vessel(xy), eye.nearest_vessel(xy)
        if first is None:
            assert again is None
            continue
        found += 1
        own = eye.nearest_vessel(xy, vessel=first.index)
        for hit in (again, own):
            assert (hit.index, hit.distance, hit.radius) == (first.index, first.distance, first.radius)
            assert np.array_equal(hit.point, first.point) and np.array_equal(hit.tangent, first.tangent)
    assert found > 100
