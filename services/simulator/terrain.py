"""Terrain: rectangular patches of one material each, plus scenery, built as static boxes.

Patches are static single-link bodies with maximal coordinates (2-3x faster than one
multibody, which also breaks above 128 links); each has its own lateral friction and contact
stiffness/damping. Patch tops lie at z = 0.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field

import matplotlib.image
import numpy as np
import pybullet as pb

from services.simulator import textures
from services.simulator.a1_robot import TERRAIN_GROUP
from services.simulator.materials import SCENERY_ID, Material, stiffness_to_contact

PATCH_THICKNESS = 0.5  # deep enough that a sinking foot never nears the bottom face
MASS_PER_FOOT = 12.5 / 2  # kg a stance foot carries in a trot (two feet down), for damping
PATCH_TILE = 0.6  # metres one texture image covers on a patch


@dataclass
class Mesh:
    """A visual mesh of textured rectangles, each tiled with mirrored copies of one image.

    PyBullet's own box maps its faces onto parts of one texture atlas; explicit UVs put the
    whole image on each tile, and mirroring hides the seams. Texture lookups do not wrap, so
    UVs stay inside [0, 1].
    """

    vertices: list = field(default_factory=list)
    indices: list = field(default_factory=list)
    uvs: list = field(default_factory=list)
    normals: list = field(default_factory=list)

    def add_face(self, center: np.ndarray, half_u: np.ndarray, half_v: np.ndarray, tile: float) -> Mesh:
        """A rectangle `center` +- half_u +- half_v, facing along half_u x half_v."""
        normal = np.cross(half_u, half_v)
        normal = (normal / np.linalg.norm(normal)).tolist()
        nu = max(1, int(np.ceil(2 * np.linalg.norm(half_u) / tile)))
        nv = max(1, int(np.ceil(2 * np.linalg.norm(half_v) / tile)))
        su, sv = np.linspace(-1, 1, nu + 1), np.linspace(-1, 1, nv + 1)
        lo, hi = 0.002, 0.998
        for i in range(nu):
            for j in range(nv):
                base = len(self.vertices)
                u0, u1 = (lo, hi) if i % 2 == 0 else (hi, lo)
                v0, v1 = (lo, hi) if j % 2 == 0 else (hi, lo)
                corners = [(su[i], sv[j]), (su[i + 1], sv[j]), (su[i + 1], sv[j + 1]), (su[i], sv[j + 1])]
                self.vertices += [(center + a * half_u + b * half_v).tolist() for a, b in corners]
                self.uvs += [[u0, v0], [u1, v0], [u1, v1], [u0, v1]]
                self.normals += [normal] * 4
                self.indices += [base, base + 1, base + 2, base, base + 2, base + 3]
        return self

    def add_box(self, half: np.ndarray, tile: float) -> Mesh:
        ex, ey, ez = np.diag(half)
        for axis, u, v in ((ez, ex, ey), (ex, ey, ez), (ey, ez, ex)):
            self.add_face(axis, u, v, tile)
            self.add_face(-axis, v, u, tile)
        return self


@dataclass(frozen=True)
class Patch:
    x0: float
    y0: float
    x1: float
    y1: float
    material: Material
    friction: float
    stiffness: float
    texture_seed: int


@dataclass(frozen=True)
class SceneryBox:
    """A box that is never walked on: wall, crate, pillar."""

    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    texture: str
    texture_seed: int
    yaw: float = 0.0
    tile: float = 1.0  # metres one texture image covers


@dataclass
class TerrainLayout:
    patches: list[Patch]
    scenery: list[SceneryBox] = field(default_factory=list)

    def __post_init__(self) -> None:
        a = np.array([(p.x0, p.y0, p.x1, p.y1) for p in self.patches])
        self.bounds = (float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 2].max()), float(a[:, 3].max()))


def split_rectangle(
    rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float, min_side: float, max_side: float
) -> list[tuple[float, float, float, float]]:
    """Guillotine-split a rectangle into pieces with sides in [min_side, max_side] (where it fits)."""
    w, h = x1 - x0, y1 - y0
    can_x, can_y = w >= 2 * min_side, h >= 2 * min_side
    must = w > max_side or h > max_side
    if not (can_x or can_y) or (not must and rng.random() < 0.5):
        return [(x0, y0, x1, y1)]
    along_x = can_x and (not can_y or w >= h)
    if along_x:
        c = x0 + rng.uniform(min_side, w - min_side)
        parts = [(x0, y0, c, y1), (c, y0, x1, y1)]
    else:
        c = y0 + rng.uniform(min_side, h - min_side)
        parts = [(x0, y0, x1, c), (x0, c, x1, y1)]
    return [r for part in parts for r in split_rectangle(rng, *part, min_side, max_side)]


def make_patch(rng: np.random.Generator, rect: tuple[float, float, float, float], material: Material) -> Patch:
    friction, stiffness = material.sample(rng)
    return Patch(
        *rect, material=material, friction=friction, stiffness=stiffness, texture_seed=int(rng.integers(2**31))
    )


class BuiltTerrain:
    """The layout instantiated in a PyBullet client, with lookups from body id and position."""

    def __init__(self, client: int, layout: TerrainLayout, visual: bool):
        self.layout = layout
        self.client = client
        self.visual = visual  # textured meshes: without them a camera sees blank untextured boxes
        self._texture_dir = tempfile.TemporaryDirectory(prefix="ptp_textures_") if visual else None
        self.patch_bodies = [self._add_patch(p, visual) for p in layout.patches]
        self.scenery_bodies = [self._add_scenery(s, visual) for s in layout.scenery]
        rect = np.array([(p.x0, p.y0, p.x1, p.y1) for p in layout.patches])
        self._rects = rect
        self.friction = np.array([p.friction for p in layout.patches], dtype=np.float32)
        self.stiffness = np.array([p.stiffness for p in layout.patches], dtype=np.float32)
        self.material = np.array([p.material.id for p in layout.patches], dtype=np.int32)
        # Per body id: patch index, -1 for scenery and everything else (robot, background).
        size = max(self.patch_bodies + self.scenery_bodies) + 2
        self.patch_of_body = np.full(size, -1, dtype=np.int64)
        self.patch_of_body[self.patch_bodies] = np.arange(len(self.patch_bodies))

    def patch_at(self, xy: np.ndarray) -> np.ndarray:
        """Index of the patch containing each (x, y) in `xy` (K, 2); the nearest patch if outside all."""
        x, y = xy[:, 0:1], xy[:, 1:2]
        r = self._rects
        dx = np.maximum(np.maximum(r[None, :, 0] - x, x - r[None, :, 2]), 0)
        dy = np.maximum(np.maximum(r[None, :, 1] - y, y - r[None, :, 3]), 0)
        return np.argmin(dx * dx + dy * dy, axis=1)

    def labels_of_bodies(self, body_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Friction, stiffness (NaN) and material id (-1) for an array of body ids (-1 = none)."""
        ids = np.where((body_ids >= 0) & (body_ids < len(self.patch_of_body)), body_ids, len(self.patch_of_body) - 1)
        patch = self.patch_of_body[ids]
        on_terrain = patch >= 0
        safe = np.where(on_terrain, patch, 0)
        friction = np.where(on_terrain, self.friction[safe], np.nan).astype(np.float32)
        stiffness = np.where(on_terrain, self.stiffness[safe], np.nan).astype(np.float32)
        material = np.where(on_terrain, self.material[safe], SCENERY_ID).astype(np.int32)
        return friction, stiffness, material

    def _texture(self, family: str, seed: int) -> int:
        path = os.path.join(self._texture_dir.name, f"{family}_{seed}.png")
        matplotlib.image.imsave(path, textures.render(family, seed))
        return pb.loadTexture(path, physicsClientId=self.client)

    def _box(self, center, half_extents, yaw: float, mesh: Mesh | None, texture: tuple[str, int]) -> int:
        c = self.client
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        vis = -1
        if mesh is not None:
            vis = pb.createVisualShape(
                pb.GEOM_MESH,
                vertices=mesh.vertices,
                indices=mesh.indices,
                uvs=mesh.uvs,
                normals=mesh.normals,
                physicsClientId=c,
            )
        body = pb.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=center,
            baseOrientation=pb.getQuaternionFromEuler([0, 0, yaw]),
            useMaximalCoordinates=True,
            physicsClientId=c,
        )
        pb.setCollisionFilterGroupMask(body, -1, TERRAIN_GROUP, 0xFFFF, physicsClientId=c)
        # Asleep for good: the world then skips the body's per-step bookkeeping (3x faster with
        # hundreds of patches); contacts with the awake robot are still computed.
        pb.changeDynamics(
            body, -1, activationState=pb.ACTIVATION_STATE_SLEEP | pb.ACTIVATION_STATE_DISABLE_WAKEUP, physicsClientId=c
        )
        if mesh is not None:
            pb.changeVisualShape(
                body, -1, textureUniqueId=self._texture(*texture), rgbaColor=[1, 1, 1, 1], physicsClientId=c
            )
        return body

    def _add_patch(self, p: Patch, visual: bool) -> int:
        half = [(p.x1 - p.x0) / 2, (p.y1 - p.y0) / 2, PATCH_THICKNESS / 2]
        center = [(p.x0 + p.x1) / 2, (p.y0 + p.y1) / 2, -PATCH_THICKNESS / 2]
        # Only the top face is ever seen: neighbours and walls hide the sides.
        mesh = (
            Mesh().add_face(np.array([0, 0, half[2]]), np.array([half[0], 0, 0]), np.array([0, half[1], 0]), PATCH_TILE)
            if visual
            else None
        )
        body = self._box(center, half, 0.0, mesh, (p.material.texture, p.texture_seed))
        k, d = stiffness_to_contact(p.stiffness, MASS_PER_FOOT)
        pb.changeDynamics(
            body, -1, lateralFriction=p.friction, contactStiffness=k, contactDamping=d, physicsClientId=self.client
        )
        return body

    def _add_scenery(self, s: SceneryBox, visual: bool) -> int:
        mesh = Mesh().add_box(np.asarray(s.half_extents), s.tile) if visual else None
        return self._box(list(s.center), list(s.half_extents), s.yaw, mesh, (s.texture, s.texture_seed))

    def close(self) -> None:
        if self._texture_dir is not None:
            self._texture_dir.cleanup()
