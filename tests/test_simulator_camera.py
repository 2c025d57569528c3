"""Onboard camera: published intrinsics/extrinsics agree with the rendered segmentation."""

import numpy as np
import pytest

from services.self_supervision.foothold_projector import Pinhole
from services.simulator import onboard_camera
from services.simulator.simulation import Simulation
from services.simulator.simulator_core import camera_model


@pytest.fixture(scope="module")
def foam_view():
    # The robot stands on concrete facing +x with the foam board (x 0.5..2.5, y +-0.75) ahead.
    sim = Simulation("foam", 0, visual=True)
    for _ in range(20):
        sim.step()
    cap = sim.capture(224, 224)
    board = next(i for i, p in enumerate(sim.scenario.layout.patches) if p.material.name == "foam")
    yield sim, cap, board
    sim.close()


def test_patch_corner_projects_onto_the_segmentation_edge(foam_view):
    sim, cap, board = foam_view
    p = sim.scenario.layout.patches[board]
    is_board = cap.body_ids == sim.terrain.patch_bodies[board]
    corners = np.array([[p.x0, p.y0, 0.0], [p.x1, p.y0, 0.0], [p.x1, p.y1, 0.0], [p.x0, p.y1, 0.0]])
    # Through the published camera model, as the consumers of the camera frames project.
    uv, z = Pinhole.of(camera_model(cap)).project(corners)
    uvz = np.column_stack([uv, z])
    assert (uvz[:, 2] > 0).all() and (uvz[:, :2] > 2).all() and (uvz[:, :2] < 221).all(), "board must be in view"
    v, u = np.mgrid[0:224, 0:224]
    for cu, cv, _ in uvz:
        # A corner is a wedge of the board: the nearest board and non-board pixels are close by.
        distance = np.hypot(u - cu, v - cv)
        assert distance[is_board].min() < 3.0 and distance[~is_board].min() < 1.0
    # The projected quadrilateral covers the pixels the segmentation shows as the board.
    inside = np.ones_like(is_board)
    for (u0, v0, _), (u1, v1, _) in zip(uvz, np.roll(uvz, -1, axis=0), strict=True):
        inside &= (u1 - u0) * (v - v0) - (v1 - v0) * (u - u0) <= 0  # left of each edge (image y down)
    if not inside.any():
        inside = ~inside  # opposite winding
    iou = (inside & is_board).sum() / (inside | is_board).sum()
    assert iou > 0.95, f"projected board vs segmentation IoU {iou:.3f}"


def test_ground_truth_maps_agree_with_patch_ids(foam_view):
    sim, cap, _ = foam_view
    friction, stiffness, material = sim.terrain.labels_of_bodies(cap.body_ids)
    k = cap.intrinsics
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=float)], axis=-1)
    points = (rays * cap.depth[..., None]) @ cap.T_world_camera[:3, :3].T + cap.T_world_camera[:3, 3]
    terrain = material >= 0
    assert terrain.mean() > 0.5 and (~terrain).any(), "view must hold terrain and scenery/sky"
    # Unprojected terrain pixels lie on the ground and inside the patch the map names.
    on_ground = np.abs(points[..., 2][terrain]) < 0.02
    assert on_ground.mean() > 0.99
    # (each patch has its own friction and stiffness, so these name the patch itself, not just its material).
    # Exactly, away from patch borders: there a depth rounded to float32 may land across the border.
    xy = points[..., :2][terrain]
    patch = sim.terrain.patch_at(xy)
    steps = 0.03 * np.array([[1, 0], [-1, 0], [0, 1], [0, -1]])  # 3 cm each way: still the same patch
    interior = np.all([sim.terrain.patch_at(xy + d) == patch for d in steps], axis=0)
    assert interior.mean() > 0.9
    assert (sim.terrain.material[patch] == material[terrain])[interior].all()
    assert (sim.terrain.friction[patch].astype(np.float32) == friction[terrain])[interior].all()
    assert (sim.terrain.stiffness[patch].astype(np.float32) == stiffness[terrain])[interior].all()
    assert np.isnan(friction[~terrain]).all() and np.isnan(stiffness[~terrain]).all()


def test_robot_body_is_hidden_from_the_onboard_camera(foam_view):
    sim, cap, _ = foam_view
    outside = onboard_camera.look_at(sim.state.position + np.array([-1.0, -1.0, 0.8]), sim.state.position)

    def robot_seen_from_outside() -> bool:
        return bool((onboard_camera.capture(sim.client, cap.intrinsics, outside).body_ids == sim.robot.body).any())

    sim.robot.set_visible(True)
    assert robot_seen_from_outside(), "a visible robot must show from outside"
    sim.capture(64, 64)  # the onboard camera hides it itself
    assert not robot_seen_from_outside()


def test_look_at_straight_down_is_a_rotation():
    T = onboard_camera.look_at(np.array([1.0, 2.0, 5.0]), np.array([1.0, 2.0, 0.0]))
    R = T[:3, :3]
    assert np.isfinite(T).all() and np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], [0.0, 0.0, -1.0])  # it looks down
