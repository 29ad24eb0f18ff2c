"""Atomic file writes. Caches, job results and weights are read by other processes (DDP ranks, parallel
grid jobs) and by resumed runs, so a reader must see the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside `path`, unique to this process and thread, to write to; it is renamed onto
    `path` when the block ends and removed if the block raises, leaving any old `path` as it was.

        with atomic_path(out) as tmp:
            torch.save(state, tmp)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | Path, text: str) -> None:
    """`Path.write_text`, atomically (see atomic_path)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
