"""The Mission Graph (Sec. III-D): nodes of dense features with supervision masks filled by
projected footholds, kept in memory for sampling and mirrored write-through in a GraphStore.

- A node is added when the camera is farther than ``d_main`` from the camera of the last node
  added in its world frame (or is the first of its frame).
- A foothold is projected into every node whose camera is within ``d_reproj`` of it; footholds
  are kept (up to ``max_footholds``, oldest evicted) so a node added later is labelled by the
  footholds already walked within ``d_reproj`` of its camera.
- Distances are taken within one world frame (the messages' header frame_id, one per world the
  robot maps): a place in another world, or in another run of a state estimator, is not near
  anything of this one. The simulator names its frame after its scenario and seed.
- Overlapping footprints at a pixel combine as the mean of all of them (running sum / count),
  which does not depend on the order labels arrive in.
- At most ``max_nodes`` nodes: adding one more evicts by ``eviction``: 'oldest' (the reference
  code's policy) or 'farthest' (the node whose camera is farthest from the new one, which keeps
  the neighbourhood of the robot when a mission loops back; nodes of other frames go first).

Every change is written to the store before memory changes, so memory never holds a node or
label the store would lose.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np

from proto.arrays import MAX_ARRAY_BYTES
from proto.messages import CameraModel, DenseFeatures, FootholdLabel, Pose
from services.self_supervision.foothold_projector import Pinhole, footprint_pixels, footprint_rim
from services.self_supervision.graph_store import Footprint, GraphStore, StoredFoothold, StoredNode

Eviction = Literal["oldest", "farthest"]


@dataclass
class MissionNode:
    id: int
    stamp_ns: int
    frame_seq: int
    camera: CameraModel
    pose: Pose
    features: np.ndarray  # (H*W, C), pixel-major
    frame_id: str  # the world frame of its pose
    pinhole: Pinhole | None = None  # the camera's projection, parsed once (from `camera` if None)
    position: np.ndarray = field(init=False)  # camera position in the world
    label_sum: np.ndarray = field(init=False)  # (H*W, 2) float64: friction, stiffness sums
    label_count: np.ndarray = field(init=False)  # (H*W,) footprints covering each pixel

    def __post_init__(self) -> None:
        self.pinhole = self.pinhole or Pinhole.of(self.camera)
        self.position = self.pinhole.position
        pixels = self.camera.height * self.camera.width
        self.label_sum = np.zeros((pixels, 2))
        self.label_count = np.zeros(pixels, dtype=np.int64)

    def add(self, footprint: Footprint) -> None:
        # A footprint's pixels are unique, so fancy-index addition needs no np.add.at.
        self.label_sum[footprint.pixels, 0] += footprint.friction
        self.label_sum[footprint.pixels, 1] += footprint.stiffness
        self.label_count[footprint.pixels] += 1

    def labelled_pixels(self) -> np.ndarray:
        return np.flatnonzero(self.label_count)

    def labels_at(self, pixels: np.ndarray) -> np.ndarray:
        """(N, 2) float32 mean friction and stiffness at labelled ``pixels``."""
        return (self.label_sum[pixels] / self.label_count[pixels, None]).astype(np.float32)

    @property
    def supervised(self) -> bool:
        return bool(self.label_count.any())


@dataclass(frozen=True)
class BatchArrays:
    features: np.ndarray  # (N, C) float32, supervised pixels
    labels: np.ndarray  # (N, 2) float32
    context_features: np.ndarray  # (M, C) float32, random pixels of the same nodes
    node_count: int
    supervised_node_count: int  # those the batch could draw from (of the newest feature width)


class MissionGraph:
    def __init__(
        self,
        store: GraphStore,
        *,
        d_main: float = 1.0,
        d_reproj: float = 5.0,
        max_nodes: int = 40,
        eviction: Eviction = "oldest",
        max_footholds: int = 20_000,
    ):
        if d_main <= 0 or d_reproj <= 0 or max_nodes < 1 or max_footholds < 1:
            raise ValueError("d_main, d_reproj must be > 0 and max_nodes, max_footholds >= 1")
        if eviction not in get_args(Eviction):
            raise ValueError(f"eviction must be one of {get_args(Eviction)}, got {eviction!r}")
        self.store = store
        self.d_main = d_main
        self.d_reproj = d_reproj
        self.max_nodes = max_nodes
        self.eviction = eviction
        self.max_footholds = max_footholds
        self.nodes: dict[int, MissionNode] = {}
        self.footholds: deque[StoredFoothold] = deque()
        self._load()

    def _load(self) -> None:
        """The stored graph (the store raises StoreError for rows it cannot read)."""
        for stored in self.store.load_nodes():
            node = self._node_from(stored)
            pixels, f_sum, s_sum, count = self.store.load_labels(stored)
            node.label_sum[pixels, 0] = f_sum
            node.label_sum[pixels, 1] = s_sum
            node.label_count[pixels] = count
            self.nodes[node.id] = node
        self.footholds.extend(self.store.load_footholds())

    @staticmethod
    def _node_from(stored: StoredNode) -> MissionNode:
        return MissionNode(
            stored.id, stored.stamp_ns, stored.frame_seq, stored.camera, stored.pose, stored.features, stored.frame_id
        )

    def close(self) -> None:
        self.store.close()

    # --- inputs ----------------------------------------------------------------------------

    def add_features(self, msg: DenseFeatures) -> MissionNode | None:
        """Store ``msg`` as a node if its camera is farther than d_main from the last node of its frame's."""
        pinhole = Pinhole.of(msg.camera)
        position = pinhole.position
        frame = msg.header.frame_id
        # d_main counts from the frame's newest node: its highest id (SQLite gives a new row one
        # more than the highest present), a scan of at most max_nodes at the camera's rate.
        last = max((n for n in self.nodes.values() if n.frame_id == frame), key=lambda n: n.id, default=None)
        if last is not None and np.linalg.norm(position - last.position) <= self.d_main:
            return None
        chw = msg.features.to_numpy()
        features = np.ascontiguousarray(chw.reshape(chw.shape[0], -1).T)
        footholds = [fh for fh in self.footholds if fh.frame_id == frame]
        near = np.linalg.norm(np.array([fh.position for fh in footholds]).reshape(-1, 3) - position, axis=1)
        footprints = [
            fp
            for fh, distance in zip(footholds, near, strict=True)
            if distance <= self.d_reproj
            and (fp := _footprint(pinhole, fh.position, fh.radius, fh.friction, fh.stiffness)) is not None
        ]
        evicted = self._eviction_victims(position, frame)
        node_id = self.store.add_node(
            msg.header.stamp_ns, msg.frame_seq, msg.camera, msg.pose, features, frame, footprints, evicted
        )
        for victim in evicted:
            del self.nodes[victim]
        node = MissionNode(node_id, msg.header.stamp_ns, msg.frame_seq, msg.camera, msg.pose, features, frame, pinhole)
        for fp in footprints:
            node.add(fp)
        self.nodes[node_id] = node
        return node

    def _eviction_victims(self, new_position: np.ndarray, frame: str) -> list[int]:
        excess = len(self.nodes) + 1 - self.max_nodes
        if excess <= 0:
            return []
        if self.eviction == "oldest":
            return sorted(self.nodes)[:excess]

        def eviction_order(i: int) -> tuple[bool, float, int]:  # other frames first, oldest first among them
            node = self.nodes[i]
            same = node.frame_id == frame
            return same, -float(np.linalg.norm(node.position - new_position)) if same else 0.0, i

        return sorted(self.nodes, key=eviction_order)[:excess]

    def add_foothold(self, label: FootholdLabel) -> int:
        """Project ``label`` into every node within d_reproj; returns how many pixels it labelled."""
        position = np.asarray(label.position_world, dtype=np.float64)
        frame = label.header.frame_id
        rim = footprint_rim(position, label.radius)
        footprints = [
            (node.id, fp)
            for node in self.nodes.values()
            if node.frame_id == frame
            and np.linalg.norm(node.position - position) <= self.d_reproj
            and (fp := _footprint(node.pinhole, position, label.radius, label.friction, label.stiffness, rim))
            is not None
        ]
        excess = len(self.footholds) + 1 - self.max_footholds
        evicted = [self.footholds[i].id for i in range(max(excess, 0))]
        foothold_id = self.store.add_foothold(
            label.header.stamp_ns,
            label.foot,
            label.position_world,
            label.friction,
            label.stiffness,
            label.radius,
            frame,
            footprints,
            evicted,
        )
        for _ in evicted:
            self.footholds.popleft()
        self.footholds.append(
            StoredFoothold(
                foothold_id,
                label.header.stamp_ns,
                label.foot,
                tuple(label.position_world),
                label.friction,
                label.stiffness,
                label.radius,
                frame,
            )
        )
        for node_id, fp in footprints:
            self.nodes[node_id].add(fp)
        return sum(int(fp.pixels.size) for _, fp in footprints)

    # --- outputs ---------------------------------------------------------------------------

    def supervised_nodes(self) -> list[MissionNode]:
        return [n for n in self.nodes.values() if n.supervised]

    def newest_node(self) -> MissionNode | None:
        """The node stored last: the highest id (SQLite gives a row one more than the highest present)."""
        return self.nodes[max(self.nodes)] if self.nodes else None

    def feature_width(self) -> int:
        """The newest node's feature dimension (0 with no node)."""
        newest = self.newest_node()
        return newest.features.shape[1] if newest is not None else 0

    def readable_nodes(self) -> list[MissionNode]:
        """The nodes of the newest node's feature dimension: after a backbone change the older
        nodes' features mean nothing to the network being trained."""
        width = self.feature_width()
        return [n for n in self.nodes.values() if n.features.shape[1] == width]

    def labelled_pixel_count(self) -> int:
        return sum(int(np.count_nonzero(n.label_count)) for n in self.nodes.values())

    def sample_batch(self, rng: np.random.Generator, max_nodes: int, max_pixels: int) -> BatchArrays:
        """Supervised pixels of up to ``max_nodes`` randomly chosen supervised nodes (at most
        ``max_pixels``, drawn uniformly among them) and as many random pixels of the same nodes
        as context (for the trainer's out-of-distribution monitoring). With no supervised node
        the arrays are empty, (0, C) with C the newest node's feature dimension."""
        channels = self.feature_width()
        candidates = [n for n in self.readable_nodes() if n.supervised]
        chosen_idx = rng.choice(len(candidates), size=min(max_nodes, len(candidates)), replace=False)
        chosen = [candidates[i] for i in sorted(chosen_idx.tolist())]
        # Keep each array inside the wire's per-array bound.
        max_pixels = min(max_pixels, MAX_ARRAY_BYTES // max(4 * channels, 1))
        owners, pixels = [], []
        for k, node in enumerate(chosen):
            p = node.labelled_pixels()
            owners.append(np.full(p.size, k))
            pixels.append(p)
        owner = np.concatenate(owners) if owners else np.empty(0, dtype=np.int64)
        pixel = np.concatenate(pixels) if pixels else np.empty(0, dtype=np.int64)
        if owner.size > max_pixels:
            keep = np.sort(rng.choice(owner.size, size=max_pixels, replace=False))
            owner, pixel = owner[keep], pixel[keep]
        features = np.empty((owner.size, channels), dtype=np.float32)
        labels = np.empty((owner.size, 2), dtype=np.float32)
        for k, node in enumerate(chosen):
            sel = owner == k
            features[sel] = node.features[pixel[sel]]
            labels[sel] = node.labels_at(pixel[sel])
        context_owner = rng.integers(0, len(chosen), size=owner.size) if chosen else owner
        context = np.empty((owner.size, channels), dtype=np.float32)
        for k, node in enumerate(chosen):
            sel = context_owner == k
            context[sel] = node.features[rng.integers(0, node.features.shape[0], size=int(sel.sum()))]
        return BatchArrays(features, labels, context, len(self.nodes), len(candidates))


def _footprint(
    pinhole: Pinhole, position, radius: float, friction: float, stiffness: float, rim: np.ndarray | None = None
) -> Footprint | None:
    pixels = footprint_pixels(pinhole, position, radius, rim)
    return Footprint(pixels, float(friction), float(stiffness)) if pixels.size else None
