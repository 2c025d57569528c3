"""Terrain physics: friction cones per patch, truth per foot, soft patches sink, seeded reproducibility."""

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


def test_contact_friction_is_the_patch_friction():
    # Bounded by it (the cone) and reached by it on each patch (sliding contacts): a contact mu
    # below the published one would pass the bound alone.
    sim = Simulation("random", 2)
    ratios: dict[int, list[float]] = {}
    for _ in range(500):
        sim.step()
        for toe in sim.robot.foot_contacts():
            for c in toe:
                normal, tangential = c[9], np.hypot(c[10], c[12])
                patch = sim.terrain.patch_of_body[c[2]]
                if normal > 1.0 and patch >= 0:
                    ratios.setdefault(int(patch), []).append(tangential / normal / sim.terrain.friction[patch])
    sim.close()
    walked = {p: max(r) for p, r in ratios.items() if len(r) >= 20}
    assert sum(map(len, ratios.values())) > 500 and len(walked) >= 3
    assert max(max(r) for r in ratios.values()) <= 1.0 + 1e-4
    assert min(walked.values()) >= 0.99, f"peak tangential/normal over patch friction: {walked}"


def _stance_patch(sim, foot: int, toe: list[tuple], margin: float = 0.03) -> int | None:
    """The one patch a loaded toe touches, where its sole is clear of that patch's border."""
    touched = {int(sim.terrain.patch_of_body[c[2]]) for c in toe if c[9] > 1.0}
    if len(touched) != 1 or -1 in touched:
        return None
    patch = touched.pop()
    p, (x, y) = sim.terrain.layout.patches[patch], sim.state.foot_sole_world[foot, :2]
    inside = p.x0 + margin < x < p.x1 - margin and p.y0 + margin < y < p.y1 - margin
    return patch if inside else None


def test_each_foots_truth_is_the_patch_that_foot_stands_on():
    sim = Simulation("random", 2)
    checked, apart = 0, 0
    for _ in range(500):
        r = sim.step()
        stance = {
            f: p for f, toe in enumerate(sim.robot.foot_contacts()) if (p := _stance_patch(sim, f, toe)) is not None
        }
        for foot, patch in stance.items():
            t = sim.terrain
            truth = (r.gt_friction[foot], r.gt_stiffness[foot], r.gt_material[foot])
            assert truth == (t.friction[patch], t.stiffness[patch], t.material[patch]), f"foot {foot}"
        checked += len(stance)
        apart += len(set(stance.values())) > 1
    sim.close()
    assert checked > 500 and apart > 30, "stance feet on different patches at once"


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
