"""advdo.atomic: a reader sees the old file or the new one, never a half-written one."""

import os
import stat
import threading

import pytest

from advdo.atomic import atomic_path, atomic_write_text
from advdo.bounds import DatasetBounds


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "result.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        assert target.read_text() == "old"  # nothing reaches the target before the block ends
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_a_finished_write_replaces_the_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "result.json"
    atomic_write_text(target, "first")
    atomic_write_text(target, "second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["result.json"]


def test_written_files_get_the_permissions_of_a_plain_write(tmp_path):
    """Caches and releases are shared: an atomic write must not leave a file only its owner can read."""
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "atomic.json", "x")
        (tmp_path / "plain.json").write_text("x")
    finally:
        os.umask(old)
    mode = stat.S_IMODE((tmp_path / "atomic.json").stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain.json").stat().st_mode) == 0o644


def test_concurrent_writers_get_their_own_temporaries(tmp_path):
    """Grid jobs run in threads of one process, DDP ranks in processes: a temporary named after the
    process alone would be shared by two threads."""
    target = tmp_path / "bounds.json"
    names: list = []
    inside = threading.Barrier(2)

    def write(text: str) -> None:
        with atomic_path(target) as tmp:
            names.append(tmp)
            inside.wait(timeout=10)  # both writers hold a temporary at once
            tmp.write_text(text)

    threads = [threading.Thread(target=write, args=(t,)) for t in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(names)) == 2
    assert target.read_text() in {"a", "b"}


def test_dataset_bounds_save_is_atomic(tmp_path, monkeypatch):
    target = tmp_path / "stats.json"
    target.write_text("{}")
    bounds = DatasetBounds(speed=1.0, lon_acc=1.0, lat_acc=1.0, lon_jerk=1.0, lat_jerk=1.0, dt=0.5)

    def crash_halfway(self, text):
        with open(self, "w") as fh:
            fh.write(text[: len(text) // 2])
        raise OSError("disk full")

    monkeypatch.setattr("pathlib.Path.write_text", crash_halfway)
    with pytest.raises(OSError):
        bounds.save(target)
    monkeypatch.undo()
    assert target.read_text() == "{}"
