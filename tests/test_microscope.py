"""The simulated microscope: camera geometry, what the picture shows where, blur, determinism.

Synthetic needles (a straight tip segment at 25 degrees plus a shaft at 70 degrees),
not the robot model.  A 'clean' camera (no sensor noise, JPEG quality 100) is used
where a measurement must be precise.
"""

import dataclasses

import cv2
import numpy as np
import pytest

from rvc.config import EyeConfig, MicroscopeConfig
from rvc.sim import microscope
from rvc.sim.eye import VEIN, Eye
from rvc.sim.microscope import (
    CameraState,
    MicroscopeRenderer,
    RenderScene,
    camera_axes,
    height_above_focus,
    project,
    synthetic_needle,
)
from rvc.sim.retina_texture import paint_retina

CFG = MicroscopeConfig(blur_um_per_px=70.0)  # a shallow depth of field makes the blur tests sharp
CLEAN = dataclasses.replace(CFG, noise_sigma=0.0, jpeg_quality=100)


@pytest.fixture(scope="module")
def eye():
    return Eye(EyeConfig(), 3, center_xy=(0.0, 0.0), apex_z=-1.5e-3)


@pytest.fixture(scope="module")
def clean(eye):
    return MicroscopeRenderer(CLEAN, eye, seed=3)


@pytest.fixture(scope="module")
def overhead(eye):
    """Light from straight above: the shadow hides under the needle (for locating the needle itself)."""
    return MicroscopeRenderer(dataclasses.replace(CLEAN, light_elevation_deg=89.0), eye, seed=3)


@pytest.fixture(scope="module")
def noisy(eye):
    return MicroscopeRenderer(CFG, eye, seed=3)


def _camera(eye, cfg=CLEAN, xy=(0.0, 0.0), **kw):
    return CameraState.from_config(dataclasses.replace(cfg, **kw), (xy[0], xy[1], float(eye.retina_z(*xy))))


def _scene(tip, t=0.5, **kw):
    pts, diam = synthetic_needle(tip, heading_deg=kw.pop("heading_deg", 0.0))
    return RenderScene(t=t, needle_points=pts, needle_diameter=diam, **kw)


def _no_needle(t=0.5, **kw):
    return RenderScene(t=t, needle_points=np.zeros((0, 3)), needle_diameter=np.zeros(0), **kw)


def _vessel_near(eye, xy):
    """(index, distance past the wall) of the nearest vessel, or (None, inf) when none is near."""
    hit = eye.nearest_vessel(xy)
    return (None, np.inf) if hit is None else (hit.index, hit.distance - hit.radius)


def _bare_spot(eye, near=(0.0, 0.0), clearance=0.4e-3):
    """A retina point without vessels within ``clearance`` of it."""
    rng = np.random.default_rng(0)
    for _ in range(2000):
        xy = np.asarray(near) + rng.uniform(-1e-3, 1e-3, 2)
        if all(_vessel_near(eye, xy + clearance * np.array([np.cos(a), np.sin(a)]))[1] > 0
               for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)) and _vessel_near(eye, xy)[1] > clearance / 2:
            return xy
    raise AssertionError("no bare retina near the centre")


def _luma(img):
    return img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def _sample(img, uv):
    """Bilinear samples of a 2-D image at (N, 2) pixel coordinates."""
    m = cv2.remap(img.astype(np.float32), uv[:, 0].astype(np.float32)[None], uv[:, 1].astype(np.float32)[None],
                  cv2.INTER_LINEAR)
    return m[0]


# ------------------------------------------------------------------ geometry
def test_projection_is_the_documented_orthographic_formula(eye):
    cam = _camera(eye, tilt_deg=4.0, tilt_azimuth_deg=35.0, rotation_deg=20.0)
    cam = dataclasses.replace(cam, shift_px=np.array([3.25, -1.5]))
    a, eu, ev = camera_axes(cam)
    assert np.allclose([a @ a, eu @ eu, ev @ ev, a @ eu, a @ ev, eu @ ev], [1, 1, 1, 0, 0, 0])
    assert np.allclose(np.cross(eu, ev), a)  # u right, v down, looking along a: right-handed
    assert a[2] == pytest.approx(-np.cos(np.radians(4.0)))
    assert np.degrees(np.arctan2(a[1], a[0])) == pytest.approx(35.0)
    rng = np.random.default_rng(1)
    pts = cam.center_w + rng.normal(0, 1e-3, (20, 3))
    s = CLEAN.px_per_mm * 1e3
    want = np.stack([320 + s * (pts - cam.center_w) @ eu + 3.25, 240 + s * (pts - cam.center_w) @ ev - 1.5], axis=1)
    assert np.allclose(project(cam, pts), want, atol=1e-9)
    assert np.allclose(project(cam, cam.center_w[None]), [[323.25, 238.5]])
    assert np.allclose(height_above_focus(cam, pts), -(pts - cam.center_w) @ a)


def test_untilted_unrotated_view_has_x_right_and_y_up(eye):
    cam = _camera(eye, tilt_deg=0.0, rotation_deg=0.0)
    o = cam.center_w
    uv = project(cam, np.array([o, o + [1e-3, 0, 0], o + [0, 1e-3, 0], o + [0, 0, 1e-3]]))
    s = CLEAN.px_per_mm
    assert np.allclose(uv[1] - uv[0], [s, 0]) and np.allclose(uv[2] - uv[0], [0, -s])
    assert np.allclose(uv[3], uv[0])  # straight down the axis: no drift without tilt


@pytest.mark.parametrize("tilt, azimuth", [(3.0, 35.0), (8.0, -120.0), (15.0, 90.0)])
def test_lowering_along_z_drifts_by_scale_sin_tilt_away_from_the_tilt(eye, tilt, azimuth):
    cam = _camera(eye, tilt_deg=tilt, tilt_azimuth_deg=azimuth, rotation_deg=0.0)
    p = cam.center_w + [0.3e-3, -0.2e-3, 1.0e-3]
    dz = 0.5e-3
    d = project(cam, (p - [0, 0, dz])[None])[0] - project(cam, p[None])[0]
    s = CLEAN.px_per_mm * 1e3
    assert np.linalg.norm(d) == pytest.approx(s * np.sin(np.radians(tilt)) * dz, rel=1e-9)
    if tilt <= 3.0:  # the paper's "few degrees": s tan(tilt) dz to within 0.14 %
        assert np.linalg.norm(d) == pytest.approx(s * np.tan(np.radians(tilt)) * dz, rel=2e-3)
    # a point lower down is seen further against the tilt: opposite to the azimuth (X right, Y up)
    toward = np.array([np.cos(np.radians(azimuth)), -np.sin(np.radians(azimuth))])
    assert d @ toward / np.linalg.norm(d) == pytest.approx(-1.0, abs=0.01)


def test_rotation_turns_the_picture_counter_clockwise(eye):
    o = _camera(eye).center_w
    pts = np.array([o, o + [1e-3, 0, 0], o + [0.3e-3, 0.7e-3, 0]])
    base = project(_camera(eye, tilt_deg=0.0, rotation_deg=0.0), pts)
    for rot in (30.0, -75.0, 180.0):
        v = project(_camera(eye, tilt_deg=0.0, rotation_deg=rot), pts)
        for k in (1, 2):
            a0 = np.arctan2(-(base[k] - base[0])[1], (base[k] - base[0])[0])  # screen angle, y up
            a1 = np.arctan2(-(v[k] - v[0])[1], (v[k] - v[0])[0])
            assert np.exp(1j * (a1 - a0)) == pytest.approx(np.exp(1j * np.radians(rot)), abs=1e-9)
            assert np.linalg.norm(v[k] - v[0]) == pytest.approx(np.linalg.norm(base[k] - base[0]))


# ------------------------------------------------------------------ the frame
def test_frame_is_640x480_rgb_uint8(noisy, eye):
    img = noisy.render(_scene(_camera(eye).center_w + [0, 0, 0.3e-3]), _camera(eye, CFG))
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert 40 < img.mean() < 220 and img.std() > 5


def test_same_inputs_same_bytes_other_seed_or_time_differs(noisy, eye):
    cam = _camera(eye, CFG)
    scene = _scene(cam.center_w + [20e-6, 0, 0.2e-3], eye_offset=np.array([5e-6, -3e-6, 30e-6]))
    a = noisy.render(scene, cam)
    b = noisy.render(scene, cam)
    again = MicroscopeRenderer(CFG, eye, seed=3).render(scene, cam)
    assert np.array_equal(a, b) and np.array_equal(a, again)
    other = MicroscopeRenderer(CFG, eye, seed=4).render(scene, cam)
    assert not np.array_equal(a, other)
    later = noisy.render(dataclasses.replace(scene, t=scene.t + 1 / 30), cam)
    assert not np.array_equal(a, later)  # sensor noise and the light move frame to frame


def test_a_process_held_to_one_thread_codes_the_same_frame_in_line(noisy, eye):
    cam = _camera(eye, CFG)
    scene = _scene(cam.center_w + [20e-6, 0, 0.2e-3])
    threads = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        pooled = noisy.render(scene, cam)
        cv2.setNumThreads(1)  # rvc.perception.device.limit_threads in a campaign's processes
        assert np.array_equal(noisy.render(scene, cam), pooled)
    finally:
        cv2.setNumThreads(threads)


def test_texture_is_deterministic_and_vessels_are_red_and_darker(clean, eye):
    t1 = paint_retina(eye, seed=3)  # as the renderer painted it
    assert np.array_equal(t1.rgb, clean.tex.rgb) and t1.rgb.dtype == np.uint8 and t1.height.dtype == np.float32
    assert t1.rgb.shape == t1.height.shape + (3,)
    assert not np.array_equal(t1.rgb, paint_retina(eye, seed=6).rgb)
    on = t1.height > 10e-6
    rgb = t1.rgb.reshape(-1, 3).astype(float)
    ves, bg = rgb[on.ravel()].mean(0), rgb[~on.ravel()].mean(0)
    assert ves[0] > 2 * ves[1] and bg[0] > bg[1] > bg[2]  # red vessels on an orange fundus
    assert ves[1] < 0.6 * bg[1]


# ------------------------------------------------------- where things appear
def test_vessels_appear_where_the_eye_geometry_projects(clean, eye):
    cam = _camera(eye, tilt_deg=3.0, rotation_deg=25.0)
    img = clean.render(_no_needle(), cam)
    g = img[..., 1].astype(np.float32)
    checked = 0
    for vi, v in enumerate(eye.vessels):
        if v.kind != VEIN:
            continue
        for i in range(5, len(v.xy) - 5, 19):
            xy, r = v.xy[i], v.radius[i]
            if np.linalg.norm(xy) > 1.3e-3 or _vessel_near(eye, xy)[0] != vi:
                continue
            tang = v.xy[i + 1] - v.xy[i - 1]
            nrm = np.array([-tang[1], tang[0]]) / np.linalg.norm(tang)
            others = [j for j, gap in (_vessel_near(eye, xy + k * r * nrm) for k in np.linspace(-4, 4, 17))
                      if j is not None and j != vi and gap < 60e-6]
            if others:
                continue  # keep clear of crossings and branches
            zc = eye.vessel_center_z(xy, r)  # the widest section: where the silhouette edges are
            line = np.array([[*(xy + k * r * nrm), zc] for k in np.linspace(-3, 3, 241)])
            uv = project(cam, line)
            prof = _sample(g, uv)
            inside = prof[80:161]  # |k| < 1
            outside = np.concatenate([prof[:40], prof[-40:]])
            assert inside[:20].mean() < 0.6 * outside.mean() and inside[-20:].mean() < 0.6 * outside.mean()
            # the silhouette edges, where the green channel crosses half-way (on each side, against
            # the lighting gradient): centred on the geometry
            core = np.percentile(inside, 20)
            left = np.flatnonzero(prof[:100] > 0.5 * (np.median(prof[:40]) + core))[-1]  # clear of the reflex
            right = 140 + np.flatnonzero(prof[140:] > 0.5 * (np.median(prof[-40:]) + core))[0]
            mid_px = 0.5 * (uv[left] + uv[right])
            assert np.linalg.norm(mid_px - project(cam, [[*xy, zc]])[0]) < 0.5
            assert np.linalg.norm(uv[right] - uv[left]) == pytest.approx(2 * r * cam.scale, abs=2.5)
            checked += 1
    assert checked >= 4


def _needle_difference(renderer, cam, scene):
    with_needle = renderer.render(scene, cam).astype(np.float32)
    without = renderer.render(dataclasses.replace(scene, needle_points=scene.needle_points[:0],
                                                  needle_diameter=scene.needle_diameter[:0]), cam).astype(np.float32)
    return np.abs(with_needle - without).sum(axis=2)


@pytest.mark.parametrize("heading, frac", [(0.0, (0.3, 0.6)), (-35.0, (0.75, 0.2)), (110.0, (0.5, 0.5))])
def test_the_rendered_tip_is_where_projection_puts_it(overhead, eye, heading, frac):
    spot = _bare_spot(eye)
    cam = _camera(eye, xy=spot, tilt_deg=3.0, rotation_deg=10.0)  # in focus at the spot
    base = np.array([*spot, float(eye.surface_z(spot))])
    # put the tip at a chosen sub-pixel position, 15 um above the tissue (in focus)
    tip = base + [0, 0, 15e-6]
    uv0 = project(cam, tip[None])[0]
    a, eu, ev = camera_axes(cam)
    want = np.floor(uv0) + frac
    jac = np.array([[eu[0], eu[1]], [ev[0], ev[1]]]) * cam.scale
    tip[:2] += np.linalg.solve(jac, want - uv0)
    scene = _scene(tip, heading_deg=heading)
    diff = _needle_difference(overhead, cam, scene)
    tip_px = project(cam, tip[None])[0]
    assert np.linalg.norm(tip_px - want) < 1e-6
    back = project(cam, scene.needle_points[6][None])[0] - tip_px  # along the needle, toward the shaft
    back /= np.linalg.norm(back)
    side = np.array([-back[1], back[0]])
    # lateral: the needle's cross-section centroid 4-8 px behind the tip lies on the projected line
    offs = np.linspace(-4, 4, 33)
    for d in (4.0, 6.0, 8.0):
        prof = _sample(diff, tip_px + d * back + offs[:, None] * side)
        assert abs((prof * offs).sum() / prof.sum()) < 0.5
    # along the axis: the needle ends (half-way up from the haze of its blurred shaft) at the projected tip
    ts = np.linspace(-6, 8, 141)
    prof = _sample(diff, tip_px + ts[:, None] * back)
    floor, plateau = prof[ts < -4].mean(), prof[(ts > 3) & (ts < 7)].mean()
    end = ts[np.flatnonzero(prof > 0.5 * (floor + plateau))[0]]
    assert abs(end) < 1.0


def test_blur_grows_with_height_above_focus(clean, eye, monkeypatch):
    monkeypatch.setattr(microscope, "SHADOW_DARKNESS", 0.0)  # the needle alone
    cam = _camera(eye)
    spot = _bare_spot(eye)
    surf = float(eye.surface_z(spot))
    widths, peaks = [], []
    offs = np.linspace(-40, 40, 321)
    for h in (0.0, 100e-6, 250e-6, 500e-6, 900e-6):
        tip = np.array([*spot, surf + 5e-6 + h])
        scene = _scene(tip)
        diff = _needle_difference(clean, cam, scene)
        tip_px = project(cam, tip[None])[0]
        back = project(cam, scene.needle_points[8][None])[0] - tip_px
        back /= np.linalg.norm(back)
        side = np.array([-back[1], back[0]])
        # the needle's cross-section 10-20 px behind the tip (there 34-68 um higher), averaged
        prof = np.mean([_sample(diff, tip_px + d * back + offs[:, None] * side) for d in range(10, 21)], axis=0)
        prof = prof - np.median(np.r_[prof[:30], prof[-30:]])
        widths.append((prof > 0.5 * prof.max()).sum() * (offs[1] - offs[0]))  # full width at half maximum
        peaks.append(prof.max())
    assert all(a < b for a, b in zip(widths, widths[1:])), widths
    assert all(a > b for a, b in zip(peaks, peaks[1:])), peaks
    assert widths[-1] > 3 * widths[0] and peaks[0] > 4 * peaks[-1]


def test_shadow_meets_the_tip_at_contact_and_separates_above(clean, eye):
    cam = _camera(eye, tilt_deg=0.0)
    spot = _bare_spot(eye, clearance=0.8e-3)
    surf = float(eye.surface_z(spot))
    el, az = np.radians([CLEAN.light_elevation_deg, CLEAN.light_azimuth_deg])
    away = -np.array([np.cos(az), np.sin(az)])  # shadows fall away from the light
    for h in (0.0, 150e-6):
        tip = np.array([*spot, surf + h])
        img = _luma(clean.render(_scene(tip), cam))
        ref = _luma(clean.render(_no_needle(), cam))
        dark = np.clip(ref - img, 0, None)
        # where the tip's shadow falls: h cot(elevation) away from below the tip
        sh = np.array([*(spot + away * h / np.tan(el)), surf])
        s_uv, t_uv = project(cam, sh[None])[0], project(cam, tip[None])[0]
        assert np.linalg.norm(s_uv - t_uv) == pytest.approx(h / np.tan(el) * cam.scale, rel=0.05, abs=1e-6)
        win = lambda c: dark[int(c[1]) - 3:int(c[1]) + 4, int(c[0]) - 3:int(c[0]) + 4].mean()  # noqa: E731
        assert win(s_uv) > 3  # darkened where the shadow of the tip must be
        if h > 0:  # not on the other side of the tip, and a gap between the tip and its shadow
            assert win(s_uv) > 3 * win(2 * t_uv - s_uv)
            assert win(0.5 * (s_uv + t_uv)) < 0.5 * win(s_uv)


def test_dimple_and_pop_change_the_picture_only_near_the_tip(clean, eye):
    cam = _camera(eye)
    hit = None
    for v in eye.vessels:
        if v.kind == VEIN:
            i = int(np.argmin(np.linalg.norm(v.xy, axis=1)))
            if np.linalg.norm(v.xy[i]) < 1.5e-3:
                hit = (v.xy[i], v.radius[i])
                break
    assert hit is not None
    xy, r = hit
    tip = np.array([*xy, float(eye.surface_z(xy)) - 20e-6])
    plain = clean.render(_scene(tip), cam).astype(np.float32)
    dent = dict(dimple_xy=xy, dimple_depth_m=25e-6, dimple_radius_m=2.5 * r)
    dimpled = clean.render(_scene(tip, **dent), cam).astype(np.float32)
    popped = clean.render(_scene(tip, pop_xy=xy, pop_intensity=1.0), cam).astype(np.float32)
    u, v = project(cam, tip[None])[0]
    yy, xx = np.mgrid[0:480, 0:640]
    near = np.hypot(xx - u, yy - v) < 6 * r * cam.scale + 6  # the dent, its shading, the shadow on it; the pop
    for changed in (dimpled, popped):
        d = np.abs(changed - plain).sum(axis=2)
        assert d[near].max() > 30
        assert d[~near].max() < 1.0
    assert (popped - plain)[near].max() > 60  # the bright bubble


def test_breathing_moves_the_tissue_by_its_projection(clean, eye):
    cam = _camera(eye, tilt_deg=6.0, tilt_azimuth_deg=-40.0, rotation_deg=15.0)
    off = np.array([12e-6, -20e-6, 0.0])
    a = _luma(clean.render(_no_needle(), cam)).astype(np.float32)
    b = _luma(clean.render(_no_needle(eye_offset=off), cam)).astype(np.float32)
    hp = lambda x: (x - cv2.GaussianBlur(x, (0, 0), 8))[60:420, 80:560]  # noqa: E731 - drop the fixed lighting
    win = cv2.createHanningWindow((480, 360), cv2.CV_32F)
    (du, dv), _ = cv2.phaseCorrelate(hp(a), hp(b), win)
    want = project(cam, (cam.center_w + off)[None])[0] - project(cam, cam.center_w[None])[0]
    assert np.allclose([du, dv], want, atol=0.15)
