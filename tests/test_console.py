"""The console without a browser: click geometry, serving policy, overlays, URDF scaling."""

from __future__ import annotations

import socket
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from app.geometry import MM, ImagePlane, ray_to_pixel, scene_to_screen, retina_patch_mesh, screen_ray, tilted_rotation, unlit_glb
from app.overlay import draw_overlay, path_pixels
from app.server import FEED, ConsoleError, check_host, check_port_free, scaled_urdf
from rvc.cli import build_parser, main


def look_at_wxyz(position, target) -> np.ndarray:
    """Camera orientation (OpenCV axes: z forward, y down) looking from ``position`` at ``target``, z up."""
    f = np.asarray(target, float) - position
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    R = np.column_stack([r, np.cross(f, r), f])
    w = np.sqrt(max(1.0 + np.trace(R), 1e-12)) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


@pytest.mark.parametrize("aspect", [0.5, 1.0, 4 / 3, 16 / 9, 3.2])
def test_click_ray_gives_the_pixel_for_any_window_aspect(aspect):
    rng = np.random.default_rng(1)
    position = FEED.center + np.array([1.5, -8.0, 5.0])
    wxyz = look_at_wxyz(position, FEED.center)
    for u, v in rng.uniform([0, 0], [640, 480], (20, 2)):
        screen = scene_to_screen(FEED.pixel_to_scene(u, v), position, wxyz, np.deg2rad(40), aspect)
        origin, direction = screen_ray(position, wxyz, np.deg2rad(40), aspect, screen)
        assert ray_to_pixel(FEED, origin, direction) == pytest.approx((u, v), abs=1e-6)


def test_pixel_axes_follow_viser_image_plane():
    """viser draws row 0 at local -y and column 0 at local -x of the image node."""
    plane = ImagePlane(np.zeros(3), np.eye(3), (6.4, 4.8), (640, 480))
    assert plane.pixel_to_scene(0, 0) == pytest.approx([-3.2, -2.4, 0])
    assert plane.pixel_to_scene(640, 480) == pytest.approx([3.2, 2.4, 0])
    assert ray_to_pixel(plane, [1.0, 1.2, -5.0], [0, 0, 1]) == pytest.approx((420.0, 360.0))


def test_tilted_rotation_is_a_rotation():
    R = tilted_rotation(0.6)
    assert R @ R.T == pytest.approx(np.eye(3))
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("origin, direction, why", [
    ([0.0, 0.0, -5.0], [0.0, 0.0, 1.0], None),
    ([9.0, 0.0, -5.0], [0.0, 0.0, 1.0], "outside"),
    ([0.0, 0.0, -5.0], [1.0, 0.0, 0.0], "parallel"),
    ([0.0, 0.0, -5.0], [0.0, 0.0, -1.0], "behind"),
    ([0.0, np.nan, -5.0], [0.0, 0.0, 1.0], "finite"),
])
def test_bad_click_rays_are_refused_with_a_message(origin, direction, why):
    plane = ImagePlane(np.zeros(3), np.eye(3), (6.4, 4.8), (640, 480))
    if why is None:
        assert ray_to_pixel(plane, origin, direction) == pytest.approx((320.0, 240.0))
    else:
        with pytest.raises(ValueError, match=why):
            ray_to_pixel(plane, origin, direction)


def test_console_defaults_to_loopback_8080():
    args = build_parser().parse_args(["console"])
    assert (args.host, args.port, args.allow_remote) == ("127.0.0.1", 8080, False)


def test_port_in_use_is_a_clear_error(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ConsoleError, match="already in use"):
            check_port_free("127.0.0.1", port)
        assert main(["console", "--port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port} is already in use" in err


def test_free_port_passes():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    check_port_free("127.0.0.1", port)


def test_remote_host_needs_the_flag(capsys):
    with pytest.raises(ConsoleError, match="--allow-remote"):
        check_host("0.0.0.0", allow_remote=False)
    check_host("0.0.0.0", allow_remote=True)
    check_host("localhost", allow_remote=False)
    check_host("::1", allow_remote=False)
    assert main(["console", "--host", "0.0.0.0"]) == 2
    assert "--allow-remote" in capsys.readouterr().err


def test_scaled_urdf_keeps_the_kinematics():
    import io

    import yourdfpy

    from rvc.robot.kinematics import SherKinematics, urdf_xml

    kin = SherKinematics()
    urdf = yourdfpy.URDF.load(io.StringIO(scaled_urdf(urdf_xml(), 1000.0)))
    q = np.array([1e-3, -2e-3, 0.5e-3, 0.1, -0.2])
    urdf.update_cfg(q * np.where(kin.prismatic, 1000.0, 1.0))
    tip = urdf.get_transform(kin.TIP_FRAME, urdf.base_link)[:3, 3]
    assert tip == pytest.approx(kin.tip_pose(q).translation * 1000.0, abs=1e-6)
    box = next(ET.fromstring(scaled_urdf(urdf_xml(), 1000.0)).iter("box")).get("size")
    assert [float(x) for x in box.split()] == pytest.approx([80.0, 80.0, 10.0])


def test_overlay_draws_on_a_copy():
    image = np.zeros((480, 640, 3), np.uint8)
    record = {"tip_px": [300.0, 200.0], "tip_m": [0.0, 0.0, 0.0], "tip_confidence": 0.9, "goal_px": [400.0, 250.0],
              "jacobian": [136e3, 0.0, 0.0, 136e3], "ncc_roi": [236, 136, 364, 264]}
    plan = np.array([[0.0, 0.0, 0.0], [0.5e-3, 0.25e-3, -1e-4]])
    assert path_pixels(record, plan)[-1] == pytest.approx([368.0, 234.0])
    out = draw_overlay(image, record, plan, 0.3, "ALIGN")
    assert out.shape == image.shape and out.any() and not image.any()
    assert tuple(out[250, 400]) == (0, 255, 255)  # the goal cross
    assert path_pixels({"tip_px": None, "tip_m": None}, plan) is None
    marked = draw_overlay(image, {**record, "decoys_px": [[100.0, 100.0, 5.0]]}, plan, 0.3, "ALIGN")
    assert tuple(marked[100, 100]) == (255, 60, 0) and not out[95:106, 95:106].any()  # a look-alike left out
    seen, reckoned = (draw_overlay(image, {**record, "tip_dead_reckoned": r}, plan, 0.3, "ALIGN") for r in (False, True))
    label = (slice(170, 195), slice(305, 380))  # right of the tip and above it: its confidence, or that it is reckoned
    assert seen[label].any() and reckoned[label].any() and not np.array_equal(seen[label], reckoned[label])


def test_empty_passcode_is_refused(capsys):
    assert main(["console", "--passcode", " "]) == 2
    assert "--passcode must not be empty" in capsys.readouterr().err


def test_feed_rate_is_checked(capsys):
    assert main(["console", "--feed-fps", "0"]) == 2
    assert "--feed-fps must be in 1..120" in capsys.readouterr().err


def test_the_retina_patch_lies_on_the_cup_and_shows_the_microscopes_texture():
    from rvc.config import load_scenario
    from rvc.sim.world import SimWorld

    world = SimWorld(load_scenario(None))
    eye, tex = world.eye, world.renderer.tex
    half = 1.5e-3
    mesh = retina_patch_mesh(eye, tex, half, grid=21, texels=512)
    xyz = mesh.vertices / MM
    assert np.all(np.abs(xyz[:, :2] - eye.center_xy) <= half + 1e-12)
    assert np.allclose(xyz[:, 2], eye.retina_z(xyz[:, 0], xyz[:, 1]))
    # the texel a vertex's UV picks in the mesh's image is the painted texture at that vertex
    image = np.asarray(mesh.visual.material.image)
    uv = mesh.visual.uv
    rows = np.clip(((1 - uv[:, 1]) * image.shape[0]).astype(int), 0, image.shape[0] - 1)
    cols = np.clip((uv[:, 0] * image.shape[1]).astype(int), 0, image.shape[1] - 1)
    ti, tj = (np.round((xyz[:, 1::-1] - tex.origin_xy[::-1]) / tex.texel_m).astype(int)).T
    ti, tj = np.clip(ti, 0, tex.rgb.shape[0] - 1), np.clip(tj, 0, tex.rgb.shape[1] - 1)
    err = np.abs(image[rows, cols].astype(float) - tex.rgb[ti, tj].astype(float)).mean(axis=1)
    assert np.median(err) < 12, np.median(err)  # area-averaged texels against single ones


def test_unlit_glb_marks_every_material_unlit_and_stays_loadable():
    import io
    import json
    import struct

    import trimesh
    from PIL import Image

    box = trimesh.creation.box(extents=(1, 2, 3))
    box.visual = trimesh.visual.TextureVisuals(uv=box.vertices[:, :2] % 1, image=Image.new("RGB", (4, 4)))
    glb = unlit_glb(box)
    magic, version, length = struct.unpack_from("<III", glb)
    assert (magic, version, length) == (0x46546C67, 2, len(glb))
    n, kind = struct.unpack_from("<II", glb, 12)
    doc = json.loads(glb[20:20 + n])
    assert kind == 0x4E4F534A and n % 4 == 0
    assert "KHR_materials_unlit" in doc["extensionsUsed"]
    assert doc["materials"] and all("KHR_materials_unlit" in m["extensions"] for m in doc["materials"])
    back = trimesh.load(io.BytesIO(glb), file_type="glb", force="mesh")
    assert np.allclose(back.extents, (1, 2, 3))


def test_the_readout_says_when_the_puncture_network_only_advises():
    from app.controller import Snapshot
    from app.server import readout_html
    from rvc.procedure.navigation import Phase

    s = Snapshot(seq=0, image=None, record={"puncture_probability": 0.8}, phase=Phase.INSERT, message="",
                 goal_px=None, rcm_m=None, tool_axis=np.zeros(3), plan_p=None, q=np.zeros(5), needle=np.zeros((2, 3)),
                 trail=np.zeros((0, 3)), sim_t=1.0, elapsed_s=1.0, rtf=1.0, rcm_max_um=None, jacobian_change=None,
                 truth_phase="tenting")
    advising = readout_html(s, 0.09, 0, None, puncture_stops=False)
    assert "Puncture prob. (advisory)" in advising and "0.80" in advising
    assert "(advisory)" not in readout_html(s, 0.09, 0, None, puncture_stops=True)


def test_a_recording_folder_that_cannot_be_written_is_refused_before_the_console_serves(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert main(["console", "--record-dir", str(blocker / "recordings")]) == 2
    assert f"--record-dir {blocker / 'recordings'}: {blocker} is a file, not a folder" in capsys.readouterr().err
