"""Procedural texture families: each family draws a different image from every seed.

Variation inside a family (hue, scale, pattern orientation) means a material is not one fixed
picture; families differ in colour statistics and structure, so looks separate by family.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import ndimage

SIZE = 128


def _noise(rng: np.random.Generator, cells: int, size: int = SIZE) -> np.ndarray:
    """Smooth value noise in [0, 1] with about `cells` features across the image."""
    grid = rng.random((cells + 1, cells + 1))
    out = ndimage.zoom(grid, size / (cells + 1), order=3, mode="wrap")[:size, :size]
    lo, hi = out.min(), out.max()
    return (out - lo) / (hi - lo + 1e-9)


def _fine(rng: np.random.Generator, size: int = SIZE) -> np.ndarray:
    return rng.random((size, size))


def _mix(base: np.ndarray, other: np.ndarray, weight: np.ndarray) -> np.ndarray:
    return base * (1 - weight[..., None]) + other * weight[..., None]


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], amount: float) -> np.ndarray:
    return np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0, 1)


def _shade(color: np.ndarray, field: np.ndarray, contrast: float) -> np.ndarray:
    return np.clip(color[None, None, :] * (1 + contrast * (field[..., None] - 0.5)), 0, 1)


def grass(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.25, 0.5, 0.15), 0.07)
    blades = ndimage.uniform_filter1d(_fine(rng), size=int(rng.integers(4, 9)), axis=0)
    img = _shade(color, 0.6 * blades + 0.4 * _noise(rng, 6), 1.4)
    dry = _noise(rng, 4) > rng.uniform(0.75, 0.95)
    return _mix(img, np.array([0.55, 0.5, 0.25]) * np.ones_like(img), dry * 0.5)


def sand(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.82, 0.72, 0.5), 0.05)
    angle = rng.uniform(0, np.pi)
    y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    ripples = 0.5 + 0.5 * np.sin(
        2 * np.pi * rng.uniform(5, 10) * (x * np.cos(angle) + y * np.sin(angle)) + 3 * _noise(rng, 3)
    )
    return _shade(color, 0.35 * ripples + 0.25 * _fine(rng) + 0.4 * _noise(rng, 8), 0.5)


def ice(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.75, 0.88, 0.95), 0.04)
    img = _shade(color, _noise(rng, 3), 0.25)
    cracks = np.abs(_noise(rng, 10) - 0.5) < rng.uniform(0.01, 0.025)
    return _mix(img, np.ones_like(img), cracks * 0.8)


def mud(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.32, 0.22, 0.13), 0.04)
    img = _shade(color, 0.7 * _noise(rng, 5) + 0.3 * _fine(rng), 0.9)
    puddles = _noise(rng, 4) > rng.uniform(0.7, 0.85)
    return _mix(img, np.array([0.45, 0.4, 0.35]) * np.ones_like(img), puddles * 0.6)


def gravel(rng: np.random.Generator) -> np.ndarray:
    grey = rng.uniform(0.45, 0.6)
    base = np.full((SIZE, SIZE, 3), grey * 0.6)
    count = int(rng.integers(250, 450))
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    centres = rng.integers(0, SIZE, (count, 2))
    radii = rng.uniform(2, 5, count)
    shades = rng.uniform(0.6, 1.3, count) * grey
    for (cy, cx), r, s in zip(centres, radii, shades, strict=True):
        lo_y, hi_y, lo_x, hi_x = max(cy - 6, 0), min(cy + 6, SIZE), max(cx - 6, 0), min(cx + 6, SIZE)
        inside = (y[lo_y:hi_y, lo_x:hi_x] - cy) ** 2 + (x[lo_y:hi_y, lo_x:hi_x] - cx) ** 2 <= r * r
        base[lo_y:hi_y, lo_x:hi_x][inside] = s * np.array([1.0, 0.97, 0.92])
    return np.clip(base, 0, 1)


def asphalt(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.2, 0.2, 0.22), 0.03)
    img = _shade(color, 0.8 * _fine(rng) + 0.2 * _noise(rng, 6), 0.8)
    return img


def snow(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.94, 0.95, 0.98), 0.02)
    return _shade(color, 0.7 * _noise(rng, 6) + 0.3 * _fine(rng), 0.12)


def wood(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.6, 0.4, 0.22), 0.06)
    planks = int(rng.integers(4, 8))
    y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (40 * y + 4 * _noise(rng, 4)))
    seams = (np.mod(y * planks, 1.0) < 0.04).astype(float)
    tone = rng.uniform(0.85, 1.15, planks)[np.minimum((y * planks).astype(int), planks - 1)]
    img = _shade(color, 0.5 * grain + 0.5 * _noise(rng, 8), 0.5) * tone[..., None]
    return np.clip(_mix(img, np.zeros_like(img), seams * 0.7), 0, 1)


def foam(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.2, 0.45, 0.85), 0.08)
    pores = ndimage.gaussian_filter(_fine(rng), 1.0)
    return _shade(color, 0.7 * pores + 0.3 * _noise(rng, 5), 1.2)


def whiteboard(rng: np.random.Generator) -> np.ndarray:
    img = _shade(_jitter(rng, (0.95, 0.96, 0.96), 0.01), _noise(rng, 2), 0.06)
    y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    for _ in range(int(rng.integers(1, 4))):
        stroke = (
            np.abs(y - 0.5 - 0.3 * np.sin(rng.uniform(2, 8) * x + rng.uniform(0, 6)) - rng.uniform(-0.3, 0.3)) < 0.008
        )
        img = _mix(img, np.array([0.6, 0.65, 0.8]) * np.ones_like(img), stroke * 0.6)
    frame = (np.minimum.reduce([x, y, 1 - x, 1 - y]) < 0.02).astype(float)
    return _mix(img, np.full_like(img, 0.7), frame)


def concrete(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.62, 0.6, 0.56), 0.04)
    return _shade(color, 0.4 * _fine(rng) + 0.6 * _noise(rng, 10), 0.35)


def rubber(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.08, 0.08, 0.08), 0.02)
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    pitch = int(rng.integers(6, 10))
    studs = ((x % pitch - pitch / 2) ** 2 + (y % pitch - pitch / 2) ** 2 < (pitch / 4) ** 2).astype(float)
    return _shade(color, 0.6 * studs + 0.4 * _fine(rng), 2.0)


def painted(rng: np.random.Generator) -> np.ndarray:
    """Generic training terrain: a random flat colour with mild noise."""
    return _shade(rng.uniform(0.15, 0.9, 3), _noise(rng, 6), 0.3)


# Scenery (never walked on).
def brick(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.6, 0.25, 0.18), 0.06)
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    rows = 16
    h = SIZE // rows
    offset = (y // h % 2) * 8
    mortar = ((y % h) < 1) | (((x + offset) % 16) < 1)
    img = _shade(color, _noise(rng, 12), 0.5)
    return _mix(img, np.full_like(img, 0.8), mortar.astype(float))


def crate(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.75, 0.55, 0.2), 0.05)
    y, x = np.mgrid[0:SIZE, 0:SIZE] / SIZE
    border = (np.minimum.reduce([x, y, 1 - x, 1 - y]) < 0.08) | (np.abs(x - y) < 0.05)
    img = _shade(color, _noise(rng, 8), 0.4)
    return _mix(img, img * 0.5, border.astype(float))


def painted_wall(rng: np.random.Generator) -> np.ndarray:
    color = _jitter(rng, (0.55, 0.62, 0.75), 0.06)
    return _shade(color, _noise(rng, 4), 0.1)


FAMILIES: dict[str, Callable[[np.random.Generator], np.ndarray]] = {
    f.__name__: f
    for f in (
        grass,
        sand,
        ice,
        mud,
        gravel,
        asphalt,
        snow,
        wood,
        foam,
        whiteboard,
        concrete,
        rubber,
        painted,
        brick,
        crate,
        painted_wall,
    )
}


def render(family: str, seed: int) -> np.ndarray:
    """(SIZE, SIZE, 3) uint8 image of `family` for `seed`."""
    rgb = FAMILIES[family](np.random.default_rng(seed))
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
