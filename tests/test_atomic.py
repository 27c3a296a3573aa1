"""Atomic writes: the target holds either the old contents or the new ones, never a part."""

from __future__ import annotations

import os

import pytest

from activescrew.atomic import write_bytes_atomically, write_text_atomically


def test_a_write_lands_whole_and_makes_its_folder(tmp_path):
    path = write_text_atomically(tmp_path / "new" / "map.json", '{"screws": []}')
    assert path.read_text() == '{"screws": []}'
    write_bytes_atomically(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["map.json"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "best.json"
    path.write_text("old")

    def disk_full(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        write_text_atomically(path, "new")
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["best.json"]
