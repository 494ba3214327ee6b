"""Atomic writes (hrg_node.atomic): a write that fails leaves neither file nor temporary; the room reserved is
given back."""

import os

import pytest

from hrg_node.atomic import WriteError, atomic, reserve


def test_an_atomic_write_that_fails_leaves_neither_file_nor_temporary(tmp_path):
    target = tmp_path / "x.json"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic(target) as f:
            f.write(b"half")
            raise RuntimeError("cut")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
    with atomic(target) as f:
        f.write(b"new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]


def test_reserve_takes_the_room_and_gives_it_back(tmp_path):
    with reserve(tmp_path / "s.json", 4096):
        (tmp, ) = [p for p in tmp_path.iterdir()]
        assert tmp.name.startswith(".tmp-") and os.stat(tmp).st_blocks * 512 >= 4096
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(WriteError, match="cannot write"):
        with reserve(tmp_path / "gone" / "s.json", 4096):
            pass
