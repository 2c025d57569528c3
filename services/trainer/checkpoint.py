"""The trainer's checkpoint: network, optimiser and counters in one file, replaced atomically so
a crash mid-write leaves the previous checkpoint intact; beside it, the id of the last training
run started there, so a run whose checkpoint was set aside is still known to the next."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch

from shared.atomic_file import why_no_file_can_be_at, write_replacing
from shared.torch_file import load_tensors

log = logging.getLogger(__name__)


class CheckpointFile:
    """The trainer's checkpoint at `path` and the run record beside it: the trainer core is handed
    one (build_core makes it from the settings), as self-supervision's core is handed its store.

    NotADirectoryError at once where no checkpoint can ever be written (below a regular file):
    refused at start, not at the first checkpoint, minutes into training."""

    def __init__(self, path: Path):
        why = why_no_file_can_be_at(path, "checkpoint file")
        if why is not None:  # both are OSErrors a restart cannot mend: the trainer cannot start
            error = IsADirectoryError if Path(path).is_dir() else NotADirectoryError
            raise error(f"checkpoint_path {path}: {why}")
        self.path = Path(path)
        self._run_record = self.path.with_name(self.path.name + ".run_id")

    def load(self) -> dict[str, Any] | None:
        """The checkpoint, None if there is none; ValueError for a file that is not one."""
        if not self.path.exists():
            return None
        return load_tensors(self.path, "not a ptp trainer checkpoint")

    def save(self, state: dict[str, Any]) -> None:
        write_replacing(self.path, lambda f: torch.save(state, f), durable=True)

    def set_aside(self) -> Path:
        """Rename an unusable checkpoint out of the way (never delete it); returns its new path."""
        for n in range(1000):
            aside = self.path.with_name(f"{self.path.name}.unusable{n if n else ''}")
            if not aside.exists():
                os.replace(self.path, aside)
                return aside
        raise FileExistsError(f"{self.path}: 1000 unusable checkpoints are already set aside")

    def last_run_id(self) -> int | None:
        """The id of the last run started at this checkpoint, or None if none is recorded (or the
        record is unreadable: ids then start from the data stamp again, as in a fresh folder)."""
        try:
            return int(self._run_record.read_text().strip())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            log.warning("ignoring unreadable run record %s: %s", self._run_record, exc)
            return None

    def record_run_id(self, run_id: int) -> None:
        write_replacing(self._run_record, lambda f: f.write(f"{run_id}\n".encode()), durable=True)
