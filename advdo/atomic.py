"""Atomic file writes. Caches, job results and weights are read by other processes (DDP ranks, parallel
grid jobs) and by resumed runs, so a reader must see the old file or the new one, never half of one."""

from __future__ import annotations

import contextlib
import os
import secrets
import threading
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
    tmp = _create_unique(path)
    try:
        yield tmp
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _create_unique(path: Path) -> Path:
    """Create an empty temporary file beside `path` with the permissions a plain `open` would give it
    (0666 less the umask; `tempfile.mkstemp` gives 0600, unreadable to the others sharing a cache or a
    release), named for this process and thread plus a random part, and never one that exists."""
    while True:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.{secrets.token_hex(4)}.tmp")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp


def atomic_write_text(path: str | Path, text: str) -> None:
    """`Path.write_text`, atomically (see atomic_path)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
