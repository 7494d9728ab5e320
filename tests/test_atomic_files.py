"""atomic_files: a failed write leaves the old file and no temporary beside it."""

import pytest

from mqes_jax.atomic_files import atomic_path, atomic_write_text, remove_stale_temporaries


def test_write_replaces_whole_file_and_leaves_nothing_else(tmp_path):
  target = tmp_path / "metrics.csv"
  atomic_write_text(target, "old\n")
  atomic_write_text(target, "new\n")
  assert target.read_text() == "new\n"
  assert [p.name for p in tmp_path.iterdir()] == ["metrics.csv"]


def test_write_that_fails_keeps_the_old_file(tmp_path):
  target = tmp_path / "curve.png"
  target.write_bytes(b"old")
  with pytest.raises(RuntimeError), atomic_path(target) as tmp:
    assert tmp.parent == tmp_path and tmp.name.startswith(".curve.tmp") and tmp.suffix == ".png"
    tmp.write_bytes(b"half")
    raise RuntimeError("killed mid-write")
  assert target.read_bytes() == b"old"
  assert [p.name for p in tmp_path.iterdir()] == ["curve.png"]


def test_stale_temporaries_of_a_killed_write_are_removed_and_nothing_else(tmp_path):
  target = tmp_path / "metrics.csv"
  with atomic_path(target) as tmp:
    tmp.write_text("done\n")
  tmp.write_text("cut short")  # what a kill inside the write would have left under that name
  (tmp_path / ".hidden").write_text("kept")
  (tmp_path / "notes.tmp").write_text("kept")
  remove_stale_temporaries(tmp_path)
  assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden", "metrics.csv", "notes.tmp"]
  assert target.read_text() == "done\n"
