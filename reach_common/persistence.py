"""Crash-safe file writes: nothing a user recorded or learned is lost half-written.

Every write goes to a temporary sibling file, is flushed and fsync'ed, renamed over the
destination (atomic on POSIX), and the folder is fsync'ed so that the rename itself
survives a power cut. A reader sees the old file or the new one, never a mix.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import tempfile
from typing import Any


def fsync_path(path: Path | str) -> None:
    """Flush a file's or a folder's metadata and content to disk."""
    path = Path(path)
    flags = (os.O_RDONLY | getattr(os, 'O_DIRECTORY', 0)) if path.is_dir() else os.O_RDONLY
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file, fsync, rename, fsync folder).

    Parameters
    ----------
    path : pathlib.Path or str
        Destination file; its folder must exist.
    data : bytes
        The complete content.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        os.chmod(fd, 0o644)
        with os.fdopen(fd, 'wb') as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        # Leave no half-written temp file behind, whatever went wrong.
        Path(tmp_name).unlink(missing_ok=True)
        raise
    fsync_path(path.parent)


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode('utf-8'))


def atomic_write_json(path: Path | str, payload: Any, indent: int | None = 1) -> None:
    """Write ``payload`` as JSON to ``path`` atomically, creating the folder if needed.

    NaN and Infinity are refused (they are not JSON).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(payload, indent=indent, allow_nan=False))
