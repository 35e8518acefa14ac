"""Atomic file writes with the usual permissions.

A file is written to a temporary sibling and renamed over its path (``os.replace``), so that a reader
never sees it half-written. ``tempfile.mkstemp`` creates its file with mode 0600; the file written
here gets ``0666 & ~umask`` instead, like any file made by ``open``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

__all__ = ["file_mode", "write_atomic"]


def file_mode() -> int:
    """The mode ``open`` gives a new file under the current umask: ``0666 & ~umask``."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def write_atomic(path: str | os.PathLike, data: bytes | Callable[[BinaryIO], object]) -> Path:
    """Write ``data`` (bytes, or a function that writes into a binary file) to ``path`` atomically.

    The temporary sibling is removed if anything fails; ``path`` is then left as it was. Raises the
    ``OSError`` of a failed write (a missing folder, no permission, a full disk).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), file_mode())
            if callable(data):
                data(f)
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
