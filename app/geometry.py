"""Scene geometry of the console: the feed's image plane, click rays, mm scaling.

Pure functions (no viser): a click on the feed arrives as a ray in scene
coordinates; :func:`ray_to_pixel` intersects it with the feed's image plane,
so the pixel is exact for any window size, aspect or camera pose.  Pixel
coordinates are continuous with the image's left/top edge at 0 and its
right/bottom edge at width/height (the convention of ``ProcedureLoop.set_goal``).
"""

from __future__ import annotations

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


def vessel_ribbons(eye, kind: str, half_width_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One triangle mesh (vertices in scene units, faces) for every vessel of ``kind`` inside the
    square patch of half-width ``half_width_m`` about the eye's centre: a flat ribbon along each
    centreline as wide as the vessel, at the height of its top.  One mesh per kind keeps the
    browser's draw calls to two however many vessels there are (a line node per vessel cost the
    software-rendered page two thirds of its frame rate)."""
    verts, faces, n = [], [], 0
    for v in eye.vessels:
        if v.kind != kind or len(v.xy) < 2:
            continue
        inside = np.all(np.abs(v.xy - eye.center_xy) < half_width_m, axis=1)
        tangent = np.gradient(v.xy, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) * v.radius[:, None]
        z = np.array([eye.vessel_center_z(p, r) + r for p, r in zip(v.xy, v.radius)])
        # runs of consecutive points inside the patch
        edges = np.flatnonzero(np.diff(np.r_[0, inside.astype(int), 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            if b - a < 2:
                continue
            left = np.column_stack([v.xy[a:b] + normal[a:b], z[a:b]])
            right = np.column_stack([v.xy[a:b] - normal[a:b], z[a:b]])
            verts.append(np.stack([left, right], axis=1).reshape(-1, 3))  # left_i at 2i, right_i at 2i + 1
            i = n + 2 * np.arange(b - a - 1)
            faces.append(np.concatenate([np.stack([i, i + 1, i + 2], 1), np.stack([i + 1, i + 3, i + 2], 1)]))
            n += 2 * (b - a)
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(verts) * MM, np.concatenate(faces)
