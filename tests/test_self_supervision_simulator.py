"""Footholds of the simulated robot, projected into its own camera's earlier frames, land on the
pixels the renderer shows as the material the foot stood on: the projection and the simulator
agree on camera conventions, extrinsics and timing."""

import numpy as np

from proto.arrays import NDArray
from proto.messages import CameraModel, DenseFeatures, FootholdLabel, Header, Pose
from services.self_supervision.graph_store import GraphStore
from services.self_supervision.mission_graph import MissionGraph
from services.simulator.simulation import Simulation

SIZE = 64
MATERIAL_SCALE = 20  # friction label = material id / 20 carries the id through the mask


def test_simulated_footholds_label_the_material_they_stood_on(tmp_path):
    sim = Simulation("outdoor", seed=0)
    graph = MissionGraph(GraphStore(tmp_path / "g.sqlite"), d_main=0.5)
    truth: dict[int, np.ndarray] = {}
    in_contact = np.zeros(4, dtype=bool)
    try:
        for k in range(1000):  # 20 s of control steps
            r = sim.step()
            if k % 10 == 0:  # frames at 5 Hz
                cap = sim.capture(SIZE, SIZE)
                _, _, material = sim.terrain.labels_of_bodies(cap.body_ids)
                i = cap.intrinsics
                camera = CameraModel(
                    width=SIZE,
                    height=SIZE,
                    fx=i.fx,
                    fy=i.fy,
                    cx=i.cx,
                    cy=i.cy,
                    T_world_camera=cap.T_world_camera.ravel().tolist(),
                )
                q = r.state.orientation_xyzw / np.linalg.norm(r.state.orientation_xyzw)
                node = graph.add_features(
                    DenseFeatures(
                        header=Header(stamp_ns=r.stamp_ns, seq=k, source="inference"),
                        frame_seq=k,
                        features=NDArray.from_numpy(material.astype(np.float32)[None]),
                        camera=camera,
                        pose=Pose(position=r.state.position.tolist(), orientation_xyzw=q.tolist()),
                    )
                )
                if node is not None:
                    truth[node.id] = material.ravel()
            for foot in np.flatnonzero(r.foot_contact & ~in_contact):  # touch-downs
                graph.add_foothold(
                    FootholdLabel(
                        header=Header(stamp_ns=r.stamp_ns, seq=0, source="decoder"),
                        foot=int(foot),
                        position_world=r.state.foot_sole_world[foot].tolist(),
                        friction=int(r.gt_material[foot]) / MATERIAL_SCALE,
                        stiffness=1.0,
                        radius=0.02,
                    )
                )
            in_contact = r.foot_contact
        agree = total = 0
        for node_id, node in graph.nodes.items():
            pixels = node.labelled_pixels()
            labelled = np.rint(node.labels_at(pixels)[:, 0] * MATERIAL_SCALE).astype(int)
            agree += int((labelled == truth[node_id][pixels]).sum())
            total += pixels.size
        assert total > 500
        # Misses are footprints straddling a patch border, where labels average.
        assert agree / total > 0.9
    finally:
        graph.close()
        sim.close()
