"""Terrain physics: friction cones per patch, soft patches sink, seeded reproducibility."""

import numpy as np

from services.simulator.height_sampler import circular_pattern
from services.simulator.materials import MATERIALS, stiffness_to_contact
from services.simulator.scenarios import build_scenario
from services.simulator.simulation import Simulation
from services.simulator.terrain import split_rectangle


def test_height_pattern_is_miki_like():
    pattern = circular_pattern()
    radii = np.linalg.norm(pattern, axis=1)
    assert pattern.shape == (52, 2) and pattern.dtype == np.float32
    assert 0.45 <= radii.max() <= 0.5 and radii.min() > 0.05


def test_material_ranges_are_physical_and_look_alikes_feel_different():
    for m in MATERIALS:
        assert 0.0 <= m.friction[0] < m.friction[1] <= 1.0
        assert 1.0 <= m.stiffness[0] < m.stiffness[1] <= 10.0
    by_texture: dict[str, list] = {}
    for m in MATERIALS:
        by_texture.setdefault(m.texture, []).append(m)
    look_alikes = [group for group in by_texture.values() if len(group) > 1]
    assert len(look_alikes) >= 3
    for group in look_alikes:
        a, b = group[:2]
        disjoint_friction = a.friction[1] < b.friction[0] or b.friction[1] < a.friction[0]
        disjoint_stiffness = a.stiffness[1] < b.stiffness[0] or b.stiffness[1] < a.stiffness[0]
        assert disjoint_friction or disjoint_stiffness, f"{a.name} and {b.name} look alike and feel alike"


def test_stiffness_mapping_spans_two_decades_critically_damped():
    k1, d1 = stiffness_to_contact(1.0, 6.25)
    k10, _ = stiffness_to_contact(10.0, 6.25)
    assert k1 == 2e3 and abs(k10 - 2e5) < 1e-6
    assert abs(d1 - 2 * np.sqrt(2e3 * 6.25)) < 1e-9


def test_patches_tile_the_area_within_size_limits():
    rng = np.random.default_rng(1)
    rects = np.array(split_rectangle(rng, -10, -10, 10, 10, 1.0, 3.0))
    sides = np.concatenate([rects[:, 2] - rects[:, 0], rects[:, 3] - rects[:, 1]])
    assert sides.min() >= 1.0 - 1e-9 and sides.max() <= 3.0 + 1e-9
    area = ((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])).sum()
    assert abs(area - 400.0) < 1e-6


def test_tangential_force_never_exceeds_the_patch_friction():
    sim = Simulation("random", 2)
    excess, contacts, patches = [], 0, set()
    for _ in range(500):
        sim.step()
        for toe in sim.robot.foot_contacts():
            for c in toe:
                normal, tangential = c[9], np.hypot(c[10], c[12])
                patch = sim.terrain.patch_of_body[c[2]]
                if normal > 1.0 and patch >= 0:
                    excess.append(tangential / normal - sim.terrain.friction[patch])
                    contacts += 1
                    patches.add(int(patch))
    sim.close()
    assert contacts > 500 and len(patches) >= 3
    assert max(excess) <= 1e-4


def test_soft_patch_sinks_the_foot_more_and_height_samples_show_it():
    # The foam scenario walks from rigid concrete across a soft foam board.
    sim = Simulation("foam", 0)
    sinkage: dict[str, list[float]] = {"foam": [], "concrete": []}
    for _ in range(1000):
        r = sim.step()
        for foot in np.flatnonzero(r.foot_contact):
            name = MATERIALS[r.gt_material[foot]].name
            # The inner ring (8 cm) of height samples: terrain surface minus sole height.
            sinkage[name].append(float(np.nanmean(r.heights[foot, :6])))
    sim.close()
    foam, concrete = np.median(sinkage["foam"]), np.median(sinkage["concrete"])
    assert len(sinkage["foam"]) > 100 and len(sinkage["concrete"]) > 100
    assert foam > 0.005, f"foam sinkage {foam * 1000:.1f} mm"
    assert concrete < 0.002, f"concrete sinkage {concrete * 1000:.1f} mm"
    assert foam > 4 * concrete


def test_same_seed_same_trajectory_other_seed_other():
    def trajectory(seed):
        sim = Simulation("random", seed)
        path = np.array([sim.step().state.position for _ in range(150)])
        sim.close()
        return path

    a, b, c = trajectory(5), trajectory(5), trajectory(6)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01


def test_scenarios_are_reproducible_layouts():
    for name in ("random", "whiteboard", "foam", "outdoor"):
        a, b = build_scenario(name, 3), build_scenario(name, 3)
        assert a.layout.patches == b.layout.patches and a.layout.scenery == b.layout.scenery
