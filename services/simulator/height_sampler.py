"""Terrain height around each foot in a circular pattern (as Miki et al. 2022), by ray casts.

Heights are terrain z minus foot-sole z, so a foot sinking into soft ground shows up as
positive heights around it.
"""

from __future__ import annotations

import numpy as np
import pybullet as pb

from services.simulator.a1_robot import TERRAIN_GROUP

# Rings (radius m, points): 52 points per foot out to 0.48 m.
RINGS = ((0.08, 6), (0.16, 8), (0.26, 10), (0.36, 12), (0.48, 16))
RAY_HALF_LENGTH = 0.5


def circular_pattern() -> np.ndarray:
    """(N, 2) float32 offsets around a foot."""
    points = [
        (r * np.cos(a), r * np.sin(a))
        for r, n in RINGS
        for a in np.linspace(0, 2 * np.pi, n, endpoint=False) + (np.pi / n if n % 4 else 0.0)
    ]
    return np.asarray(points, dtype=np.float32)


class HeightSampler:
    def __init__(self, client: int):
        self.client = client
        self.pattern = circular_pattern()

    def sample(self, feet: np.ndarray) -> np.ndarray:
        """(4, N) float32 heights around each foot sole `feet` (4, 3); NaN where a ray hit nothing."""
        n = len(self.pattern)
        xy = (feet[:, None, :2] + self.pattern[None, :, :]).reshape(-1, 2)
        z = np.repeat(feet[:, 2], n)
        starts = np.column_stack([xy, z + RAY_HALF_LENGTH])
        ends = np.column_stack([xy, z - RAY_HALF_LENGTH])
        hits = pb.rayTestBatch(
            starts.tolist(), ends.tolist(), collisionFilterMask=TERRAIN_GROUP, physicsClientId=self.client
        )
        hit_z = np.array([h[3][2] if h[0] >= 0 else np.nan for h in hits])
        return (hit_z - z).reshape(4, n).astype(np.float32)
