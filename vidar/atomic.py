"""Atomic writes: a file appears whole or not at all, with the permissions a plain write would give it.

A temp file beside the target (same file system, so the rename is atomic) is written, given the target's
mode if it exists or else the umask's (`0o666 & ~umask`, not `mkstemp`'s private 0600, so a lab's group
can read a shared dataset folder), and renamed over the target; on any error it is removed.
"""

from __future__ import annotations

import json
import os
import stat
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def plain_file_mode() -> int:
    """The mode `open(path, "w")` gives a new file under the current umask."""
    return 0o666 & ~_umask()


def plain_dir_mode() -> int:
    """The mode `mkdir` gives a new folder under the current umask (not `mkdtemp`'s private 0700)."""
    return 0o777 & ~_umask()


@contextmanager
def atomic_path(path: str | Path, fsync: bool = False) -> Iterator[Path]:
    """Yield a temp path to write; on success it replaces `path` (created folders included)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")  # writers pick formats by suffix
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb+") as handle:
                os.fsync(handle.fileno())
        os.chmod(tmp, stat.S_IMODE(path.stat().st_mode) if path.exists() else plain_file_mode())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text(path: str | Path, text: str) -> Path:
    """Write `text` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | Path, data: Any) -> Path:
    """Write `data` as indented JSON atomically."""
    return write_text(path, json.dumps(data, indent=2))
