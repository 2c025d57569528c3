"""Projection of a foothold's contact footprint into a camera image (the label projection of
Wellhausen et al. 2019, used by the paper's self-supervision task).

The footprint is a disk of the toe's radius around the foothold on the horizontal ground plane
through it. Points on its rim are projected with the pinhole model (OpenCV convention: x right,
y down, z forward; pixel (row i, column j) has its centre at u = j, v = i) and the polygon they
form is filled: every pixel whose centre lies inside it is labelled.

Rules that make the result well defined:
- a footprint with any rim point behind the camera (closer than ``NEAR_PLANE_M`` along z) is
  skipped whole: its image would wrap around the horizon and label the wrong side;
- a footprint wholly outside the image is skipped; one partly outside labels its visible part;
- a footprint smaller than a pixel, whose polygon covers no pixel centre, labels the one pixel
  containing its projected centre, so a distant foothold still gives a label.
"""

from __future__ import annotations

import numpy as np

from proto.messages import CameraModel

RIM_POINTS = 16
NEAR_PLANE_M = 0.05


def camera_to_world(camera: CameraModel) -> np.ndarray:
    return np.asarray(camera.T_world_camera, dtype=np.float64).reshape(4, 4)


def camera_position(camera: CameraModel) -> np.ndarray:
    return camera_to_world(camera)[:3, 3].copy()


def project_points(camera: CameraModel, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixel coordinates (N, 2) as (u, v) and depth along the optical axis (N,)."""
    T = camera_to_world(camera)
    R, t = T[:3, :3], T[:3, 3]
    p_cam = (np.asarray(points_world, dtype=np.float64) - t) @ R  # R^T (p - t), row-wise
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * p_cam[:, 0] / z + camera.cx
        v = camera.fy * p_cam[:, 1] / z + camera.cy
    return np.stack([u, v], axis=1), z


def footprint_rim(center_world: np.ndarray, radius: float, points: int = RIM_POINTS) -> np.ndarray:
    theta = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    rim = np.empty((points, 3))
    rim[:, 0] = center_world[0] + radius * np.cos(theta)
    rim[:, 1] = center_world[1] + radius * np.sin(theta)
    rim[:, 2] = center_world[2]
    return rim


def _fill_convex_polygon(poly_uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Flat indices (row * width + col) of the pixels whose centres lie inside a convex polygon."""
    lo = np.floor(poly_uv.min(axis=0)).astype(np.int64)
    hi = np.ceil(poly_uv.max(axis=0)).astype(np.int64)
    j0, i0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    j1, i1 = min(int(hi[0]), width - 1), min(int(hi[1]), height - 1)
    if j0 > j1 or i0 > i1:
        return np.empty(0, dtype=np.int64)
    jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1))
    u, v = jj.ravel().astype(np.float64), ii.ravel().astype(np.float64)
    a = poly_uv
    b = np.roll(poly_uv, -1, axis=0)
    # A point is inside a convex polygon when it is on the same side of every edge; the
    # orientation of the projected rim depends on the view, so accept either sign.
    cross = (b[:, 0:1] - a[:, 0:1]) * (v[None, :] - a[:, 1:2]) - (b[:, 1:2] - a[:, 1:2]) * (u[None, :] - a[:, 0:1])
    inside = np.all(cross >= 0.0, axis=0) | np.all(cross <= 0.0, axis=0)
    return (ii.ravel()[inside] * width + jj.ravel()[inside]).astype(np.int64)


def footprint_pixels(camera: CameraModel, center_world, radius: float) -> np.ndarray:
    """Flat pixel indices (row * width + col) the footprint covers in ``camera``'s image; empty
    when the footprint is behind the camera or outside the image."""
    center = np.asarray(center_world, dtype=np.float64)
    rim_uv, rim_z = project_points(camera, footprint_rim(center, radius))
    if not np.all(rim_z > NEAR_PLANE_M):
        return np.empty(0, dtype=np.int64)
    pixels = _fill_convex_polygon(rim_uv, camera.width, camera.height)
    if pixels.size:
        return pixels
    centre_uv, _ = project_points(camera, center[None, :])
    uc, vc = centre_uv[0]
    j, i = int(np.floor(uc + 0.5)), int(np.floor(vc + 0.5))
    if 0 <= j < camera.width and 0 <= i < camera.height:
        return np.array([i * camera.width + j], dtype=np.int64)
    return np.empty(0, dtype=np.int64)
