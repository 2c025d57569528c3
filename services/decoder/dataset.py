"""Recorded decoder episodes (see the recorder's HDF5 format) as 50-step training windows.

A window ending at step t holds the steps since the later of t-49 and the start of t's
continuous segment, front-padded: windows never cross a fall/reset, exactly like the live
service's window after a reset.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from proto.messages import CONTROL_DT
from services.decoder.observation import observation

DATASET_ROOT = Path("data/decoder_dataset")  # where `make dataset` records one, the tools' default --data

LABEL_FIELDS = {
    "friction": ("gt_friction",),
    "stiffness": ("gt_stiffness",),
    "baseline": ("gt_friction", "gt_stiffness"),
}


@dataclass
class Episode:
    name: str
    scenario: str
    seed: int
    dt: float
    proprio: np.ndarray  # (T, Dp)
    extero: np.ndarray  # (T, Dg)
    friction: np.ndarray  # (T, 4)
    stiffness: np.ndarray  # (T, 4)
    segment_first: np.ndarray  # (T,) index of the first step of t's segment
    path: Path | None = None  # the recording it was read from
    material: np.ndarray | None = None  # (T, 4) material id under each foot (evaluation only)
    pattern_xy: np.ndarray | None = None  # (N, 2) where the height samples lie around each foot

    @property
    def steps(self) -> int:
        return self.proprio.shape[0]

    def labels(self, target: str) -> np.ndarray:
        return np.concatenate(
            [self.friction if f == "gt_friction" else self.stiffness for f in LABEL_FIELDS[target]], axis=1
        )


def load_episode(path: Path) -> Episode:
    with h5py.File(path, "r") as f:
        fields = {name: f[name][()] for name in f if name != "pattern_xy"}
        pattern = f["pattern_xy"][()].astype(np.float32) if "pattern_xy" in f else None
        attrs = dict(f.attrs)
    proprio, extero = observation(fields)
    steps = proprio.shape[0]
    starts = fields["segment_start"].astype(bool).copy()
    starts[0] = True
    segment_first = np.maximum.accumulate(np.where(starts, np.arange(steps), 0))
    return Episode(
        name=path.stem,
        scenario=str(attrs.get("scenario", "")),
        seed=int(attrs.get("seed", -1)),
        dt=float(attrs.get("dt", CONTROL_DT)),  # the recorder's step when the file does not say
        proprio=proprio,
        extero=extero,
        friction=fields["gt_friction"].astype(np.float32),
        stiffness=fields["gt_stiffness"].astype(np.float32),
        segment_first=segment_first,
        path=path,
        material=fields["gt_material"].astype(np.int16),
        pattern_xy=pattern,
    )


def height_pattern(episodes: list[Episode]) -> np.ndarray | None:
    """The height-sample pattern the episodes share (None if they record none): a network trained
    on them reads heights at those offsets. ValueError if two differ: the data would be mixed."""
    patterns = [e.pattern_xy for e in episodes if e.pattern_xy is not None]
    for e in episodes:
        if e.pattern_xy is not None and not np.array_equal(e.pattern_xy, patterns[0]):
            raise ValueError(f"{e.name}: its height samples lie elsewhere than the other episodes'")
    return patterns[0] if patterns else None


def _episode_order(path: Path) -> tuple[str, int, str]:
    """Scenario, then seed as a number (the recorder names episodes ``<scenario>_<seed>.h5``), so
    the first N hours of a grown dataset are the episodes a smaller one held."""
    scenario, _, seed = path.stem.rpartition("_")
    return (scenario, int(seed), path.name) if seed.isascii() and seed.isdigit() else (path.stem, -1, path.name)


def split_files(root: Path, split: str) -> list[Path]:
    # A dot-name is a recording still being written (shared.atomic_file), or one a crash left.
    files = [p for p in (Path(root) / split).glob("*.h5") if not p.name.startswith(".")]
    return sorted(files, key=_episode_order)


def require_episodes(parser: argparse.ArgumentParser, root: Path, splits: Sequence[str]) -> None:
    """Exit 2 in one line (not argparse's usage: the arguments are not what is wrong) where a tool
    that reads `splits` of the dataset at `root` cannot run: checked before it writes or trains
    anything, instead of failing later."""
    empty = [str(Path(root) / split) for split in splits if not split_files(root, split)]
    if empty:
        why = f"no recorded episodes in {', '.join(empty)}: `make dataset` records a dataset in {DATASET_ROOT}"
        parser.exit(2, f"{parser.prog}: error: {why}\n")


def load_split(root: Path, split: str, max_hours: float | None = None) -> list[Episode]:
    """Episodes of one split in seed order; with ``max_hours``, whole episodes, each while at least
    half of it fits in the budget (so a budget rounded either way, 1.0 h or 0.167 h of 10-min
    episodes, loads the episodes it stands for)."""
    episodes: list[Episode] = []
    hours = 0.0
    for path in split_files(root, split):
        if max_hours is not None:
            length = episode_hours(path)
            if hours + length / 2 > max_hours:
                break
            hours += length
        episodes.append(load_episode(path))
    return episodes


def episode_hours(path: Path) -> float:
    """An episode's length, read without loading it."""
    with h5py.File(path, "r") as f:
        return f["gt_friction"].shape[0] * float(f.attrs.get("dt", CONTROL_DT)) / 3600.0


def manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    return json.loads(path.read_text()) if path.exists() else {}


class WindowSet:
    """Episodes concatenated; windows are addressed by the global index of their last step."""

    def __init__(self, episodes: list[Episode], history: int, target: str):
        if not episodes:
            raise ValueError("no episodes to build windows from")
        self.history = history
        self.episodes = episodes
        offsets = np.cumsum([0] + [e.steps for e in episodes])
        self._first_steps = offsets[:-1]
        self.proprio = np.concatenate([e.proprio for e in episodes])
        self.extero = np.concatenate([e.extero for e in episodes])
        self.labels = np.concatenate([e.labels(target) for e in episodes])
        self.segment_first = np.concatenate([e.segment_first + o for e, o in zip(episodes, offsets[:-1], strict=True)])
        # The material under each foot at every step (evaluation only; None if an episode lacks it).
        materials = [e.material for e in episodes]
        self.material = None if any(m is None for m in materials) else np.concatenate(materials)
        self._back = np.arange(history - 1, -1, -1)

    def __len__(self) -> int:
        return self.proprio.shape[0]

    @property
    def hours(self) -> float:
        return sum(e.steps * e.dt for e in self.episodes) / 3600.0

    def episode_of(self, ends: np.ndarray) -> np.ndarray:
        """Index into ``episodes`` of each window's episode."""
        return np.searchsorted(self._first_steps, ends, side="right") - 1

    def published_valid(self, ends: np.ndarray, valid_from: int) -> np.ndarray:
        """Which windows the live decoder publishes as valid: those of at least `valid_from` steps
        since their segment began (CoreParams.valid_from)."""
        return ends - self.segment_first[ends] + 1 >= valid_from

    def ends(self, stride: int = 1, offset: int = 0) -> np.ndarray:
        return np.arange(offset % stride, len(self), stride)

    def steps(self, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B, T) global step indices of the windows and their validity; a padded step points at
        the window's last step."""
        idx = ends[:, None] - self._back[None, :]
        valid = idx >= self.segment_first[ends][:, None]
        return np.where(valid, idx, ends[:, None]), valid

    def batch(self, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """proprio (B, T, Dp), extero (B, T, Dg), valid (B, T), labels (B, L)."""
        idx, valid = self.steps(ends)
        return self.proprio[idx], self.extero[idx], valid, self.labels[ends]


class IntervalWeights:
    """Loss weights inverse to the frequency of each label interval (friction bins of 0.1,
    stiffness bins of 1.0), normalised to mean 1 over the training labels, capped so an almost
    empty interval cannot dominate."""

    def __init__(self, edges: np.ndarray, labels: np.ndarray, cap: float = 10.0):
        self.edges = np.asarray(edges, dtype=np.float64)
        counts = np.bincount(interval_index(labels.ravel(), self.edges), minlength=len(self.edges) - 1).astype(
            np.float64
        )
        freq = counts / max(counts.sum(), 1.0)
        inv = np.where(freq > 0, 1.0 / np.maximum(freq, 1e-12), 0.0)
        inv = np.minimum(inv, cap * inv[freq > 0].min() if (freq > 0).any() else 1.0)
        mean = (freq * inv).sum()
        self.weights = (inv / mean if mean > 0 else inv).astype(np.float32)

    def __call__(self, labels: np.ndarray) -> np.ndarray:
        return self.weights[interval_index(labels, self.edges)]


def interval_index(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Index of the label interval (between consecutive ``edges``) each value falls in; values
    outside count to the first or last."""
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)


def interval_labels(edges: np.ndarray) -> list[str]:
    return [f"{a:.1f}-{b:.1f}" for a, b in zip(edges[:-1], edges[1:], strict=True)]


FRICTION_EDGES = np.round(np.arange(0.0, 1.0 + 1e-9, 0.1), 6)
STIFFNESS_EDGES = np.arange(1.0, 10.0 + 1e-9, 1.0)


def label_weights(target: str, labels: np.ndarray) -> list[IntervalWeights]:
    """One weighting per label group of ``target``, in LABEL_FIELDS order."""
    out = []
    for i, name in enumerate(LABEL_FIELDS[target]):
        edges = FRICTION_EDGES if name == "gt_friction" else STIFFNESS_EDGES
        out.append(IntervalWeights(edges, labels[:, 4 * i : 4 * i + 4]))
    return out
