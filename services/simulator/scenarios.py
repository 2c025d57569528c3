"""Seeded scenarios: a terrain layout, where the robot starts, and its command schedule.

- random: decoder training terrain, patches of library materials and generic random ones.
- whiteboard: walk backwards from high-friction ground onto a wet whiteboard (mu 0.05-0.1).
- foam: walk across a soft foam board on rigid ground and back.
- outdoor: a loop over patches of a few materials, materials never walked on off the loop,
  walls and crates as scenery; what the vision pipeline is scored on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.simulator.command_schedules import PathFollower, RandomCommands, ShuttleCommands
from services.simulator.materials import BY_NAME, MATERIALS
from services.simulator.terrain import Patch, SceneryBox, TerrainLayout, make_patch, split_rectangle

CommandSchedule = Callable[[float, np.ndarray, float], np.ndarray]


@dataclass
class Scenario:
    name: str
    seed: int
    layout: TerrainLayout
    start_xy: tuple[float, float]
    start_yaw: float
    commands: CommandSchedule
    # Keep-out margin: the robot is moved back in (a new segment) when it walks this close to the edge.
    margin: float = 1.0
    # Where a reset puts the robot: the start pose, or a random spot (random scenario).
    random_restart: bool = False

    @property
    def world_frame(self) -> str:
        """The frame every world position is published in: one per world, so a restart of the same
        scenario and seed maps the same place and another world does not (header frame_id)."""
        return f"{self.name}-seed{self.seed}"


def _wall_ring(rng: np.random.Generator, bounds: tuple[float, float, float, float], height: float) -> list[SceneryBox]:
    x0, y0, x1, y1 = bounds
    t = 0.15
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    walls = [
        ((cx, y0 - t, height / 2), (hx + 2 * t, t, height / 2)),
        ((cx, y1 + t, height / 2), (hx + 2 * t, t, height / 2)),
        ((x0 - t, cy, height / 2), (t, hy, height / 2)),
        ((x1 + t, cy, height / 2), (t, hy, height / 2)),
    ]
    return [
        SceneryBox(c, h, str(rng.choice(["brick", "painted_wall"])), int(rng.integers(2**31)), tile=1.5)
        for c, h in walls
    ]


def random_scenario(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    half = 15.0
    library = [m for m in MATERIALS if m.name != "generic"]
    patches = []
    for rect in split_rectangle(rng, -half, -half, half, half, 1.0, 3.0):
        material = BY_NAME["generic"] if rng.random() < 0.5 else library[int(rng.integers(len(library)))]
        patches.append(make_patch(rng, rect, material))
    layout = TerrainLayout(patches, _wall_ring(rng, (-half, -half, half, half), 1.0))
    return Scenario(
        "random",
        seed,
        layout,
        (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5))),
        float(rng.uniform(-np.pi, np.pi)),
        RandomCommands(rng),
        margin=1.5,
        random_restart=True,
    )


def _two_material_strip(rng: np.random.Generator, ground: str, board: str, board_rect, extent) -> TerrainLayout:
    """Ground material around one board rectangle, the ground cut into patches around it."""
    x0, y0, x1, y1 = extent
    bx0, by0, bx1, by1 = board_rect
    pieces = [(x0, y0, bx0, y1), (bx1, y0, x1, y1), (bx0, y0, bx1, by0), (bx0, by1, bx1, y1)]
    patches = [make_patch(rng, r, BY_NAME[ground]) for r in pieces if r[2] > r[0] and r[3] > r[1]]
    patches.append(make_patch(rng, board_rect, BY_NAME[board]))
    return TerrainLayout(patches, _wall_ring(rng, extent, 1.5))


def whiteboard_scenario(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    layout = _two_material_strip(rng, "concrete", "whiteboard", (-4.0, -0.9, -0.5, 0.9), (-7.0, -4.0, 6.0, 4.0))
    # Backwards from the ground onto the board, stop, walk forward off it, repeat.
    return Scenario("whiteboard", seed, layout, (3.0, 0.0), 0.0, ShuttleCommands([-3.3, 3.0], speed=0.35))


def foam_scenario(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    layout = _two_material_strip(rng, "concrete", "foam", (0.5, -0.75, 2.5, 0.75), (-5.0, -3.0, 7.0, 3.0))
    # Forward across the board onto rigid ground, stop, back across it, repeat.
    return Scenario("foam", seed, layout, (-1.5, 0.0), 0.0, ShuttleCommands([4.0, -1.5], speed=0.35))


@dataclass(frozen=True)
class DecoderScenario:
    """One of the decoder's scenarios (paper `tab:pred_error_real`, `realstiff`)."""

    parameter: str  # the one it shows
    walk: str  # what the robot does in it


DECODER_SCENARIOS = {
    "whiteboard": DecoderScenario("friction", "walks backwards from high-friction ground onto a wet whiteboard"),
    "foam": DecoderScenario("stiffness", "walks over a soft foam board on rigid ground"),
}

OUTDOOR_WALKED = ("grass", "asphalt", "gravel", "dry_sand")
OUTDOOR_UNVISITED = ("snow", "mud")


def outdoor_scenario(seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    hx, hy = 9.0, 7.0  # walls
    lx, ly = 5.5, 3.5  # loop corners
    w = 0.75  # half-width of the band the robot walks (its feet stay within 0.4 m of the loop)
    follower = PathFollower(np.array([[-lx, -ly], [lx, -ly], [lx, ly], [-lx, ly]]), speed=0.6)
    band = [
        (-lx - w, -ly - w, lx + w, -ly + w),
        (-lx - w, ly - w, lx + w, ly + w),
        (-lx - w, -ly + w, -lx + w, ly - w),
        (lx - w, -ly + w, lx + w, ly - w),
    ]
    beside = [
        (-lx + w, -ly + w, lx - w, ly - w),  # inside the loop
        (-hx, -hy, hx, -ly - w),
        (-hx, ly + w, hx, hy),
        (-hx, -ly - w, -lx - w, ly + w),
        (lx + w, -ly - w, hx, ly + w),
    ]
    walked = [BY_NAME[n] for n in OUTDOOR_WALKED]
    unvisited = [BY_NAME[n] for n in OUTDOOR_UNVISITED]
    patches: list[Patch] = []
    # Along the band, the walked materials in turn, so each is stepped on every lap.
    order = rng.permutation(len(walked))
    for strip in band:
        for rect in split_rectangle(rng, *strip, 1.5, 3.0):
            patches.append(make_patch(rng, rect, walked[order[len(patches) % len(walked)]]))
    # Beside the band, mostly materials the robot never steps on, in view beside those it walks.
    for region in beside:
        for rect in split_rectangle(rng, *region, 1.5, 3.0):
            pool = walked if rng.random() < 0.25 else unvisited
            patches.append(make_patch(rng, rect, pool[int(rng.integers(len(pool)))]))
    scenery = _wall_ring(rng, (-hx, -hy, hx, hy), 2.0)
    # Crates outside the loop, off the path, as obstacles the camera sees but the robot never touches.
    for _ in range(6):
        side = int(rng.integers(4))
        along = float(rng.uniform(-0.8, 0.8))
        x, y = [(along * hx, -hy + 0.8), (along * hx, hy - 0.8), (-hx + 0.8, along * hy), (hx - 0.8, along * hy)][side]
        size = float(rng.uniform(0.25, 0.5))
        scenery.append(
            SceneryBox(
                (x, y, size),
                (size, size, size),
                "crate",
                int(rng.integers(2**31)),
                float(rng.uniform(0, np.pi)),
                tile=2 * size,
            )
        )
    layout = TerrainLayout(patches, scenery)
    # Start in the middle of the band patch under (-3, -ly), so all four feet stand on one
    # material: a foot on a patch edge at spawn would "visit" a material nothing labels.
    first = next(p for p in patches if p.x0 <= -3.0 <= p.x1 and p.y0 <= -ly <= p.y1)
    return Scenario("outdoor", seed, layout, (0.5 * (first.x0 + first.x1), -ly), 0.0, follower)


SCENARIOS: dict[str, Callable[[int], Scenario]] = {
    "random": random_scenario,
    "whiteboard": whiteboard_scenario,
    "foam": foam_scenario,
    "outdoor": outdoor_scenario,
}


def build_scenario(name: str, seed: int) -> Scenario:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; scenarios are: {', '.join(SCENARIOS)}")
    return SCENARIOS[name](seed)
