"""Terrain materials: how each feels (friction and stiffness ranges) and looks (texture family).

Look-alikes share a texture family but feel different (artificial turf vs grass, wet vs dry
asphalt, wet vs dry sand), so appearance alone never pins down the physics. Scenery kinds are
never walked on and carry no physical label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    id: int
    name: str
    texture: str  # a textures.FAMILIES key
    friction: tuple[float, float]  # uniform range, within [0, 1]
    stiffness: tuple[float, float]  # uniform range, within [1, 10]

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        return float(rng.uniform(*self.friction)), float(rng.uniform(*self.stiffness))


_SPECS = (
    ("grass", "grass", (0.5, 0.8), (3.0, 6.0)),
    ("artificial_turf", "grass", (0.85, 1.0), (8.0, 10.0)),
    ("dry_sand", "sand", (0.55, 0.75), (1.0, 3.0)),
    ("wet_sand", "sand", (0.3, 0.5), (4.0, 6.5)),
    ("ice", "ice", (0.02, 0.1), (9.5, 10.0)),
    ("mud", "mud", (0.15, 0.4), (1.0, 2.5)),
    ("gravel", "gravel", (0.6, 0.9), (5.0, 8.0)),
    ("asphalt", "asphalt", (0.8, 1.0), (9.5, 10.0)),
    ("wet_asphalt", "asphalt", (0.3, 0.5), (9.5, 10.0)),
    ("snow", "snow", (0.15, 0.35), (1.0, 4.0)),
    ("wood", "wood", (0.4, 0.6), (8.0, 10.0)),
    ("foam", "foam", (0.6, 0.9), (1.0, 2.0)),
    ("whiteboard", "whiteboard", (0.05, 0.1), (9.5, 10.0)),
    ("concrete", "concrete", (0.7, 1.0), (9.5, 10.0)),
    ("rubber_mat", "rubber", (0.9, 1.0), (6.0, 8.0)),
    # Decoder training terrain covering the whole parameter box, in plain random colours.
    ("generic", "painted", (0.0, 1.0), (1.0, 10.0)),
)

MATERIALS: tuple[Material, ...] = tuple(Material(i, *spec) for i, spec in enumerate(_SPECS))
BY_NAME: dict[str, Material] = {m.name: m for m in MATERIALS}
SCENERY_ID = -1


def stiffness_to_contact(stiffness: float, mass_per_foot: float) -> tuple[float, float]:
    """PyBullet (contactStiffness, contactDamping) for a stiffness level in [1, 10].

    k = 2e3 * 100**((s - 1) / 9) N/m, critically damped for the mass a foot carries.
    """
    k = 2e3 * 100.0 ** ((stiffness - 1.0) / 9.0)
    return k, 2.0 * np.sqrt(k * mass_per_foot)
