"""Procedural textures: reproducible, varied within a family, and the outdoor looks separable."""

import numpy as np

from services.simulator import textures
from services.simulator.materials import BY_NAME, MATERIALS
from services.simulator.scenarios import OUTDOOR_UNVISITED, OUTDOOR_WALKED


def _mean_colour(family: str, seeds=range(6)) -> np.ndarray:
    return np.array([textures.render(family, s).reshape(-1, 3).mean(0) for s in seeds])


def test_every_family_renders_reproducibly_with_variation_inside():
    for family in textures.FAMILIES:
        a, b, c = textures.render(family, 1), textures.render(family, 1), textures.render(family, 2)
        assert a.shape == (textures.SIZE, textures.SIZE, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, b)
        assert np.abs(a.astype(int) - c).mean() > 2, f"{family}: seeds give the same picture"
    assert all(m.texture in textures.FAMILIES for m in MATERIALS)


def test_outdoor_walked_unvisited_and_scenery_looks_are_far_apart():
    # The vision pipeline must tell what was walked from what was not by appearance alone.
    walked = {BY_NAME[n].texture for n in OUTDOOR_WALKED}
    others = {BY_NAME[n].texture for n in OUTDOOR_UNVISITED} | {"brick", "crate", "painted_wall"}
    for w in walked:
        cw = _mean_colour(w)
        for o in others:
            gap = np.linalg.norm(cw.mean(0) - _mean_colour(o).mean(0))
            spread = cw.std(0).max()
            assert gap > 4 * spread and gap > 30, f"{w} and {o} look alike (mean colour gap {gap:.0f})"
