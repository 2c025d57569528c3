"""Foothold footprint projection: known cameras, known pixels, and the skip rules."""

import numpy as np
import pytest

from proto.messages import CameraModel
from services.self_supervision.foothold_projector import RIM_POINTS, Pinhole, _fill_convex_polygon, footprint_pixels
from services.self_supervision.synthetic_mission import forward_camera, ground_hits


def fronto_parallel_camera(size: int = 100, f: float = 100.0) -> CameraModel:
    """Camera frame = world frame: the ground plane z = const faces the camera, so a footprint
    projects to a circle of radius f * r / z around (f x / z + c, f y / z + c)."""
    return CameraModel(
        width=size, height=size, fx=f, fy=f, cx=size / 2, cy=size / 2, T_world_camera=np.eye(4).ravel().tolist()
    )


def test_known_world_point_lands_at_the_expected_pixels():
    cam = fronto_parallel_camera()
    pixels = footprint_pixels(cam, (0.2, -0.1, 2.0), 0.1)
    # centre u = 100 * 0.2 / 2 + 50 = 60, v = 100 * -0.1 / 2 + 50 = 45, radius 5 px
    rows, cols = np.divmod(pixels, cam.width)
    d = np.hypot(cols - 60, rows - 45)
    assert d.max() <= 5.0
    inscribed = 5.0 * np.cos(np.pi / RIM_POINTS)  # the rim polygon is inscribed in the circle
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    expected_inside = np.flatnonzero(np.hypot(jj - 60, ii - 45).ravel() <= inscribed)
    assert set(expected_inside) <= set(pixels.tolist())
    assert 60 * 1 + 45 * cam.width in pixels


def test_rotated_camera_footprint_matches_ray_casting():
    """Independent check with a pitched camera: a pixel is labelled iff its centre's ray meets the
    ground inside the footprint disk (up to the inscribed polygon's margin)."""
    cam = forward_camera(0.0, size=96)
    centre, radius = np.array([1.2, 0.1, 0.0]), 0.1
    pixels = set(footprint_pixels(cam, centre, radius).tolist())
    hits, ok = ground_hits(cam)
    dist = np.linalg.norm(hits[:, :2] - centre[:2], axis=1)
    surely_in = set(np.flatnonzero(ok & (dist < radius * np.cos(np.pi / RIM_POINTS) - 1e-9)).tolist())
    surely_out = set(np.flatnonzero(~ok | (dist > radius)).tolist())
    assert len(surely_in) >= 20
    assert surely_in <= pixels
    assert not (pixels & surely_out)


def test_projection_matches_pinhole_formula():
    cam = forward_camera(0.0, size=64)
    uv, z = Pinhole.of(cam).project(np.array([[2.0, 0.0, 0.0]]))
    # On the optical axis' vertical plane: u is the principal point's column.
    assert uv[0, 0] == pytest.approx(cam.cx)
    assert z[0] > 0
    # Off axis, with fx != fy and cx != cy (camera frame = world frame): worked out by hand.
    skewed = CameraModel(
        width=80, height=60, fx=100.0, fy=150.0, cx=40.0, cy=30.0, T_world_camera=np.eye(4).ravel().tolist()
    )
    uv, z = Pinhole.of(skewed).project(np.array([[0.5, -0.25, 2.0]]))
    np.testing.assert_allclose(uv[0], [100.0 * 0.5 / 2.0 + 40.0, 150.0 * -0.25 / 2.0 + 30.0])
    assert z[0] == pytest.approx(2.0)


def test_behind_camera_is_skipped():
    cam = fronto_parallel_camera()
    assert footprint_pixels(cam, (0.0, 0.0, -2.0), 0.1).size == 0
    # straddling the camera plane counts as behind
    assert footprint_pixels(cam, (0.0, 0.0, 0.0), 0.1).size == 0


def test_a_footprint_straddling_the_camera_plane_labels_nothing():
    # The pitched camera's plane meets the ground at x = -0.6 tan(30 deg) = -0.35: this disk has
    # rim points on both sides. Its behind half would project mirrored and label the wrong side.
    cam = forward_camera(0.0, size=64)
    _, z = Pinhole.of(cam).project(np.array([[-0.4, 0.0, 0.0], [-0.2, 0.0, 0.0]]))
    assert z[0] < 0 < z[1]
    assert footprint_pixels(cam, (-0.3, 0.0, 0.0), 0.1).size == 0


def test_a_footprint_nearer_than_the_near_plane_is_skipped():
    # In front of the lens but within the 5 cm near plane: skipped; just beyond it: labelled.
    cam = fronto_parallel_camera()
    assert footprint_pixels(cam, (0.0, 0.0, 0.04), 0.001).size == 0
    assert footprint_pixels(cam, (0.0, 0.0, 0.06), 0.001).size > 0


def test_a_projection_that_overflows_labels_nothing():
    cam = fronto_parallel_camera(f=1e7)
    with np.errstate(over="ignore", invalid="ignore"):
        assert footprint_pixels(cam, (1e305, -1e305, 1.0), 0.1).size == 0


def test_outside_image_is_skipped_and_partial_is_clipped():
    cam = fronto_parallel_camera()
    assert footprint_pixels(cam, (10.0, 0.0, 2.0), 0.1).size == 0  # u = 550
    assert footprint_pixels(cam, (0.0, -1.5, 2.0), 0.1).size == 0  # v = -25
    partial = footprint_pixels(cam, (-1.0, 0.0, 2.0), 0.1)  # centre at u = 0: right half visible
    rows, cols = np.divmod(partial, cam.width)
    assert partial.size > 0 and cols.min() == 0 and cols.max() <= 5


def test_subpixel_footprint_labels_its_centre_pixel():
    cam = fronto_parallel_camera()
    pixels = footprint_pixels(cam, (0.205, -0.105, 2.0), 0.001)  # 0.05 px radius, between pixel centres
    assert pixels.tolist() == [45 * cam.width + 60]


def _inside_reference(poly: np.ndarray, width: int, height: int) -> set[int]:
    """Every pixel centre on the inner side of all edges (either orientation), by brute force."""
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    u, v = jj.ravel().astype(float), ii.ravel().astype(float)
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = (b[:, :1] - a[:, :1]) * (v - a[:, 1:2]) - (b[:, 1:2] - a[:, 1:2]) * (u - a[:, :1])
    inside = np.all(cross >= 0, axis=0) | np.all(cross <= 0, axis=0)
    return set((ii.ravel()[inside] * width + jj.ravel()[inside]).tolist())


def test_the_row_fill_matches_a_brute_force_inside_test():
    rng = np.random.default_rng(0)
    width, height = 24, 18
    polygons = [
        np.array([[2.0, 2.0], [8.0, 2.0], [8.0, 6.0], [2.0, 6.0]]),  # integer corners, edges on rows
        np.array([[5.0, 1.0], [9.0, 5.0], [5.0, 9.0], [1.0, 5.0]]),  # diamond: vertices on pixel centres
        np.array([[-6.0, -3.0], [30.0, 4.0], [10.0, 25.0]]),  # past every border
    ]
    for _ in range(300):  # ellipses of either orientation, many partly outside the image
        theta = np.linspace(0, 2 * np.pi, 16, endpoint=False) * rng.choice([-1, 1])
        centre, axes = rng.uniform([-4, -4], [width + 4, height + 4]), rng.uniform(0.2, 9.0, 2)
        polygons.append(centre + axes * np.column_stack((np.cos(theta), np.sin(theta))))
    for poly in polygons:
        filled = _fill_convex_polygon(poly, width, height)
        assert len(set(filled.tolist())) == filled.size  # every pixel once
        assert set(filled.tolist()) == _inside_reference(poly, width, height)
