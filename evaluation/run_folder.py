"""Where a `make demo` run folder keeps the state its services wrote and the ground truth the
offline evaluations need (the report's own files are named in mission_report)."""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from shared.atomic_file import replaced_on_success


def state_dir(run: Path) -> Path:
    return run / "var"


def graph_store(run: Path) -> Path:
    return state_dir(run) / "mission_graph.sqlite"


def trainer_checkpoint(run: Path) -> Path:
    return state_dir(run) / "trainer_checkpoint.pt"


def _material_maps_path(run: Path) -> Path:
    return run / "material_maps.npz"


def save_material_maps(run: Path, maps: Mapping[int, np.ndarray], visited: set[int]) -> Path:
    """Ground-truth material ids at the prediction pixels of frames (by frame seq), and the
    materials the robot stood on."""
    path = _material_maps_path(run)
    with replaced_on_success(path) as tmp:
        np.savez_compressed(tmp, visited=np.array(sorted(visited)), **{str(seq): m for seq, m in maps.items()})
    return path


def load_material_maps(run: Path) -> tuple[dict[int, np.ndarray], set[int]]:
    path = _material_maps_path(run)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: is {run} a `make demo` run folder?")
    try:
        with np.load(path) as saved:
            return {int(k): saved[k] for k in saved.files if k != "visited"}, set(saved["visited"].tolist())
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise ValueError(f"{path} cannot be read ({type(e).__name__}: {e})") from None
