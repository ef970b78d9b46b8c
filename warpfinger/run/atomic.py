"""Atomic file writes: every file warpfinger writes appears whole or not at all.

A file is written to a temporary sibling (same folder, so the rename stays on one file
system) and renamed onto its name once complete. A reader, or a run interrupted at any
moment, sees either the old file or the new one, never a half-written one; a failed
write leaves no temporary file behind.
"""

from __future__ import annotations

from contextlib import contextmanager
import os
from pathlib import Path
import tempfile
from typing import Iterator

__all__ = ["atomic_path", "publish_file", "atomic_write", "write_bytes", "write_text"]


def atomic_path(path) -> Path:
    """A new, empty temporary sibling of ``path`` (its folder is created if missing).

    The name starts with a dot (``.<name>.<random><suffix>``), so listings and readers
    that skip hidden files never take it for a result.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def publish_file(tmp, path) -> None:
    """Rename the finished temporary file ``tmp`` onto ``path``, with the umask's permissions.

    (``tempfile.mkstemp`` creates files readable by their owner only.)
    """
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


@contextmanager
def atomic_write(path) -> Iterator[Path]:
    """``with atomic_write(path) as tmp:`` write ``tmp``; on leaving it becomes ``path``.

    On an exception (``KeyboardInterrupt`` included) ``path`` keeps its old content and the
    temporary file is removed.
    """
    path = Path(path)
    tmp = atomic_path(path)
    try:
        yield tmp
        publish_file(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; return ``path``."""
    with atomic_write(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; return ``path``."""
    with atomic_write(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)
