"""Files replaced whole: written beside their final name and renamed over it only once complete,
so a crash mid-write leaves the previous file (or none), never a partial one."""

from __future__ import annotations

import glob
import os
import secrets
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


@contextmanager
def replaced_on_success(path: Path, *, durable: bool = False) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` to write; once the block ends without an error it
    replaces ``path`` (with ``durable``, its bytes and the rename are on disk when this returns).
    On an error the temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Its own name per writer (pid and a random part), so two writers of one path never rename
    # each other's half-written file into place; a dot first, so readers that skip dot-named files
    # skip it; the final name's own suffix last: numpy adds ".npz" to a name without it.
    _remove_dead_writers_files(path)
    tmp = path.with_name(f".tmp.{os.getpid()}.{secrets.token_hex(4)}.{path.name}")
    try:
        yield tmp
        if durable:
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if durable:  # the rename is durable only once the directory entry is
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def _remove_dead_writers_files(path: Path) -> None:
    """The temporary files of writers of `path` killed mid-write (their pid is gone): each kill
    would leave one more (a checkpoint's size) otherwise. A live process of the same pid keeps its."""
    for tmp in path.parent.glob(f".tmp.*.*.{glob.escape(path.name)}"):
        pid = tmp.name.split(".")[2]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
        except PermissionError:  # another user's live process
            pass


def write_replacing(path: Path, write: Callable[[BinaryIO], object], *, durable: bool = False) -> None:
    """``write(file)`` into a file that then replaces ``path`` whole."""
    with replaced_on_success(path, durable=durable) as tmp, open(tmp, "wb") as f:
        write(f)


def why_no_file_can_be_at(path: Path, what: str = "file") -> str | None:
    """Why no `what` can ever be written at `path`, or None if one can: `path` is a folder, or a
    regular file lies among its folders. Below a regular file nothing exists: the nearest path
    that does is the one in the way."""
    path = Path(path)
    if path.is_dir():
        return f"a folder, not a {what}"
    nearest = next(p for p in path.parents if p.exists())
    return None if nearest.is_dir() else f"{nearest} is a file, not a folder"
