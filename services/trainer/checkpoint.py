"""The trainer's checkpoint: network, optimiser and counters in one file, replaced atomically so
a crash mid-write leaves the previous checkpoint intact."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    # The rename is durable only once the directory entry is.
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def set_aside(path: Path) -> Path:
    """Rename an unusable checkpoint out of the way (never delete it); returns its new path."""
    for n in range(1000):
        aside = path.with_name(f"{path.name}.unusable{n if n else ''}")
        if not aside.exists():
            os.replace(path, aside)
            return aside
    raise FileExistsError(f"{path}: 1000 unusable checkpoints are already set aside")


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None
    return torch.load(path, map_location="cpu", weights_only=True)
