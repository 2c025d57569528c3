"""Files replaced whole: a write that fails leaves the old file, one that succeeds replaces it."""

import numpy as np
import pytest

from shared.atomic_file import replaced_on_success, write_replacing


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "report.json"
    path.write_text("old")
    with pytest.raises(RuntimeError), replaced_on_success(path) as tmp:
        tmp.write_text("half of the new")
        raise RuntimeError("crash mid-write")
    assert path.read_text() == "old" and list(tmp_path.iterdir()) == [path]


def test_a_finished_write_replaces_the_file_whatever_writes_it(tmp_path):
    maps = tmp_path / "run" / "material_maps.npz"  # its folder is made
    with replaced_on_success(maps) as tmp:
        np.savez_compressed(tmp, a=np.arange(3))  # numpy keeps a name that ends in .npz
    with np.load(maps) as saved:
        assert saved["a"].tolist() == [0, 1, 2]
    checkpoint = tmp_path / "ckpt.pt"
    write_replacing(checkpoint, lambda f: f.write(b"new"), durable=True)
    assert checkpoint.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["ckpt.pt", "material_maps.npz", "run"]
