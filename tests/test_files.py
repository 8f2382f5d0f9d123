"""Writing results: a set of files lands whole or not at all."""

import pytest

from dualguard.files import atomic_write_many


def test_a_failed_set_leaves_every_file_as_it_was(tmp_path):
    first, second = tmp_path / "summary.json", tmp_path / "details.npz"
    first.write_bytes(b"old summary")
    with pytest.raises(TypeError):
        atomic_write_many({first: b"new summary", second: "not bytes"})
    assert first.read_bytes() == b"old summary" and not second.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    (tmp_path / "table.png").mkdir()
    with pytest.raises(IsADirectoryError, match="table.png"):
        atomic_write_many({first: b"new summary", tmp_path / "table.png": b"png"})
    assert first.read_bytes() == b"old summary"
    assert atomic_write_many({first: b"new", second: b"npz"}) == [first, second]
    assert (first.read_bytes(), second.read_bytes()) == (b"new", b"npz")
