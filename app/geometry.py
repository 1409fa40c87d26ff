"""Scene geometry of the console: the feed's image plane, click rays, mm scaling.

Pure functions (no viser): a click on the feed arrives as a ray in scene
coordinates; :func:`ray_to_pixel` intersects it with the feed's image plane,
so the pixel is exact for any window size, aspect or camera pose.  Pixel
coordinates are continuous with the image's left/top edge at 0 and its
right/bottom edge at width/height (the convention of ``ProcedureLoop.set_goal``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

MM = 1000.0  # scene units per metre: the interesting region is ~2 mm wide


@dataclass(frozen=True)
class ImagePlane:
    """A scene image: centre, rotation (columns: image right, image down, away from the viewer),
    size in scene units and in pixels (viser draws row 0 at local -y, column 0 at local -x)."""

    center: np.ndarray
    rotation: np.ndarray
    render_size: tuple[float, float]
    pixels: tuple[int, int]

    def pixel_to_scene(self, u: float, v: float) -> np.ndarray:
        """Scene point of image pixel ``(u, v)``."""
        (rw, rh), (w, h) = self.render_size, self.pixels
        local = np.array([(u / w - 0.5) * rw, (v / h - 0.5) * rh, 0.0])
        return self.center + self.rotation @ local


def tilted_rotation(elevation_rad: float) -> np.ndarray:
    """Rotation of a plane facing a viewer who looks along +y, tilted down by ``elevation_rad``."""
    forward = np.array([0.0, np.cos(elevation_rad), -np.sin(elevation_rad)])
    right = np.array([1.0, 0.0, 0.0])
    return np.column_stack([right, np.cross(forward, right), forward])


def ray_to_pixel(plane: ImagePlane, origin, direction) -> tuple[float, float]:
    """Pixel where the ray meets the image; ValueError if it misses the image."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    if o.shape != (3,) or d.shape != (3,) or not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise ValueError(f"a click ray needs a finite 3-D origin and direction, got {origin!r}, {direction!r}")
    lo, ld = plane.rotation.T @ (o - plane.center), plane.rotation.T @ d
    if abs(ld[2]) < 1e-12:
        raise ValueError("the click ray runs parallel to the microscope image")
    s = -lo[2] / ld[2]
    if s <= 0:
        raise ValueError("the microscope image is behind the camera")
    hit = lo + s * ld
    (rw, rh), (w, h) = plane.render_size, plane.pixels
    u, v = (hit[0] / rw + 0.5) * w, (hit[1] / rh + 0.5) * h
    if not (0.0 <= u < w and 0.0 <= v < h):
        raise ValueError(f"the click at ({u:.0f}, {v:.0f}) px is outside the {w}x{h} microscope image")
    return float(u), float(v)


def _quat_to_matrix(wxyz) -> np.ndarray:
    w, x, y, z = np.asarray(wxyz, float) / np.linalg.norm(wxyz)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def screen_ray(position, wxyz, fov_rad: float, aspect: float, screen_pos) -> tuple[np.ndarray, np.ndarray]:
    """The ray of a pinhole camera (viser/OpenCV convention: z forward, y down) through
    ``screen_pos`` (fractions of the canvas, (0, 0) top left)."""
    t = np.tan(fov_rad / 2.0)
    sx, sy = screen_pos
    d_cam = np.array([(2 * sx - 1) * t * aspect, (2 * sy - 1) * t, 1.0])
    d = _quat_to_matrix(wxyz) @ d_cam
    return np.asarray(position, float), d / np.linalg.norm(d)


def scene_to_screen(point, position, wxyz, fov_rad: float, aspect: float) -> tuple[float, float]:
    """Screen fractions where the camera sees scene ``point`` (inverse of :func:`screen_ray`)."""
    p = _quat_to_matrix(wxyz).T @ (np.asarray(point, float) - np.asarray(position, float))
    if p[2] <= 0:
        raise ValueError("the point is behind the camera")
    t = np.tan(fov_rad / 2.0)
    return float((p[0] / p[2] / (t * aspect) + 1) / 2), float((p[1] / p[2] / t + 1) / 2)


def retina_patch_mesh(eye, texture, half_width_m: float, grid: int = 41, texels: int = 1024):
    """The retina cup of ``eye`` over the square patch of half-width ``half_width_m`` about its
    centre (clipped to the painted ``texture``, a :class:`rvc.sim.retina_texture.RetinaTexture`) as
    one trimesh in scene units: a ``grid`` x ``grid`` height field on :meth:`Eye.retina_z`, textured
    with the retina the microscope images (``texels`` square), so the vessels in 3-D are the feed's."""
    import cv2
    import trimesh
    from PIL import Image

    tex_rgb = texture.rgb
    lo = np.maximum(eye.center_xy - half_width_m, texture.origin_xy)
    hi = np.minimum(eye.center_xy + half_width_m, texture.origin_xy + np.array(tex_rgb.shape[1::-1]) * texture.texel_m)
    (j0, i0), (j1, i1) = (np.round((c - texture.origin_xy) / texture.texel_m).astype(int) for c in (lo, hi))
    crop = cv2.resize(tex_rgb[i0:i1, j0:j1], (texels, texels), interpolation=cv2.INTER_AREA)
    x, y = np.meshgrid(np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid))
    verts = np.stack([x, y, eye.retina_z(x, y)], axis=-1).reshape(-1, 3) * MM
    u, v = np.meshgrid(np.linspace(0.0, 1.0, grid), np.linspace(1.0, 0.0, grid))  # texture row 0 is the lowest y
    i = np.arange(grid - 1)[:, None] * grid + np.arange(grid - 1)[None, :]
    faces = np.concatenate([np.stack([i, i + 1, i + grid], -1), np.stack([i + 1, i + grid + 1, i + grid], -1)])
    visual = trimesh.visual.TextureVisuals(uv=np.stack([u, v], -1).reshape(-1, 2), image=Image.fromarray(crop))
    return trimesh.Trimesh(verts, faces.reshape(-1, 3), visual=visual, process=False)


def unlit_glb(mesh) -> bytes:
    """``mesh`` (trimesh) as binary glTF whose materials are ``KHR_materials_unlit``: three.js then
    draws them with a basic material, which software-rendered (SwiftShader) pages fill at about
    twice the rate of lit ones."""
    glb = mesh.export(file_type="glb")
    (n_json,) = struct.unpack_from("<I", glb, 12)  # header (12 bytes), then the JSON chunk's length and type
    doc = json.loads(glb[20:20 + n_json])
    for material in doc.get("materials", []):
        material.setdefault("extensions", {})["KHR_materials_unlit"] = {}
    doc.setdefault("extensionsUsed", []).append("KHR_materials_unlit")
    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)  # chunks are 4-byte aligned, JSON padded with spaces
    rest = glb[20 + n_json:]
    return struct.pack("<III", 0x46546C67, 2, 20 + len(js) + len(rest)) + struct.pack("<II", len(js), 0x4E4F534A) + js + rest
