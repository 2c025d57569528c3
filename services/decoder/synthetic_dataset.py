"""A small synthetic dataset in the recorder's HDF5 format, for tests and benchmarks.

Terrain parameters are piecewise constant per foot and leave a learnable trace: slipperier
ground shifts the stance joint velocities (slip), softer ground shows as sinkage in the height
samples. Nothing here is physics; it only has to be learnable and shaped like the real thing.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from proto.messages import CONTROL_DT
from services.simulator.height_sampler import circular_pattern
from services.simulator.materials import BY_NAME
from services.simulator.scenarios import DECODER_SCENARIOS

SAMPLES_PER_FOOT = 8


def height_pattern(samples: int) -> np.ndarray:
    """One pattern for every episode, as the simulator has: its own where it has as many samples
    (so the shipped checkpoints read these episodes as they read it), else a ring 10 cm out."""
    simulator = circular_pattern().astype(np.float32)
    if len(simulator) == samples:
        return simulator
    ring = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    return (0.1 * np.stack([np.cos(ring), np.sin(ring)], axis=1)).astype(np.float32)


def _episode(rng: np.random.Generator, steps: int, scenario: str, samples: int) -> dict[str, np.ndarray]:
    t = np.arange(steps)
    phase = (t[:, None] * CONTROL_DT / 0.36 + np.array([0.0, 0.5, 0.5, 0.0])) % 1.0
    contact = (phase < 0.6).astype(np.uint8)
    patch = 40
    if scenario == "whiteboard":
        friction = np.where(t[:, None] > steps // 2 + np.array([0, 0, 60, 60]), 0.07, 0.9)
        stiffness = np.full((steps, 4), 10.0)
    elif scenario == "foam":
        friction = np.full((steps, 4), 0.8)
        stiffness = np.where(t[:, None] > steps // 2 + np.array([0, 0, 60, 60]), 1.5, 10.0)
    else:
        n = steps // patch + 1
        friction = np.repeat(rng.uniform(0.0, 1.0, (n, 4)), patch, axis=0)[:steps]
        stiffness = np.repeat(rng.uniform(1.0, 10.0, (n, 4)), patch, axis=0)[:steps]
    friction, stiffness = friction.astype(np.float32), stiffness.astype(np.float32)
    slip = (1.0 - friction) * contact
    joint_velocity = rng.normal(0, 0.1, (steps, 12)) + np.repeat(slip, 3, axis=1) * (
        1.0 + rng.normal(0, 0.2, (steps, 12))
    )
    sink = 0.014 * (10.0 - stiffness) / 9.0 * contact
    heights = -0.05 * (1 - contact)[:, :, None] + sink[:, :, None] + rng.normal(0, 0.002, (steps, 4, samples))
    segment_start = np.zeros(steps, np.uint8)
    segment_start[0] = 1
    segment_start[steps // 3] = 1
    foot_xy = np.cumsum(np.full((steps, 4, 3), [0.01, 0.0, 0.0]), axis=0)
    f32 = np.float32
    return {
        "command": np.tile([0.5, 0.0, 0.0], (steps, 1)).astype(f32),
        "base_linear_velocity": rng.normal(0.5, 0.05, (steps, 3)).astype(f32),
        "base_angular_velocity": rng.normal(0, 0.05, (steps, 3)).astype(f32),
        "projected_gravity": np.tile([0.0, 0.0, -1.0], (steps, 1)).astype(f32),
        "joint_position": rng.normal(0, 0.3, (steps, 12)).astype(f32),
        "joint_velocity": joint_velocity.astype(f32),
        "joint_target": rng.normal(0, 0.3, (steps, 12)).astype(f32),
        "leg_phase": phase.astype(f32),
        "foot_contact": contact,
        "foot_position_world": foot_xy.astype(f32),
        "heights": heights.astype(f32),
        "pattern_xy": height_pattern(samples),
        "gt_friction": friction,
        "gt_stiffness": stiffness,
        # Generic terrain under every foot for the first third, then a library material, so that
        # the report's by-terrain table has both kinds and its windows must be read at their steps.
        "gt_material": np.where(np.arange(steps)[:, None] < steps // 3, BY_NAME["generic"].id, 0)
        .repeat(4, axis=1)
        .astype(np.int32),
        "segment_start": segment_start,
    }


def write_dataset(
    root: Path, steps: int = 600, seeds: dict[str, list[int]] | None = None, samples_per_foot: int = SAMPLES_PER_FOOT
) -> Path:
    """Write train/val/test `random` episodes and the two `scenarios` episodes under ``root``."""
    root = Path(root)
    seeds = seeds or {"train": [1, 2, 3], "val": [4], "test": [5]}
    plan = [(split, "random", s) for split, ss in seeds.items() for s in ss]
    plan += [("scenarios", name, 100 + i) for i, name in enumerate(DECODER_SCENARIOS)]
    splits: dict[str, dict] = {}
    for split, scenario, seed in plan:
        arrays = _episode(np.random.default_rng(seed), steps, scenario, samples_per_foot)
        path = root / split / f"{scenario}_{seed}.h5"
        path.parent.mkdir(parents=True, exist_ok=True)
        with h5py.File(path, "w") as f:
            for name, a in arrays.items():
                f.create_dataset(name, data=a)
            f.attrs.update(
                seed=seed, scenario=scenario, dt=CONTROL_DT, sim_seconds=steps * CONTROL_DT, ptp_version="synthetic"
            )
        entry = splits.setdefault(split, {"seeds": [], "files": [], "sim_hours": 0.0})
        entry["seeds"].append(seed)
        entry["files"].append(str(path.relative_to(root)))
        entry["sim_hours"] += steps * CONTROL_DT / 3600.0
    (root / "manifest.json").write_text(
        json.dumps({"splits": splits, "versions": {"ptp": "synthetic"}, "command": "synthetic_dataset.write_dataset"})
    )
    return root
