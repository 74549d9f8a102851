"""What keeps a model store's history: one worker per folder, bad files kept aside.

:class:`StoreLock` is the worker's lock on its folder (``.worker.lock``): an exclusive
``flock`` held for the worker's lifetime, with the holder (pid, host, start time) written
into the file so that a refused second worker can say who holds it. The lock is the
``flock``, not the file: the kernel releases it when its holder dies, even by SIGKILL, so a
lock file left by a killed worker is stale by construction and the next worker takes it
over.

:func:`quarantine_file` moves a file the worker cannot use (a corrupt or unreadable model,
a corrupt ledger) to ``quarantine/``, named with its model, the highest version it shows
and the time, instead of letting the next write overwrite it; :func:`quarantined_versions`
reads those versions back, so that a person's next model continues from the highest
version ever stored and predictors never drop it as old.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
from pathlib import Path
import re
import socket
import time

from ioc_worker.errors import IocWorkerError
from reach_common.persistence import fsync_path

LOCK_NAME = '.worker.lock'
QUARANTINE = 'quarantine'
# Errors that mean "this folder cannot be written now" rather than a bug.
NOT_WRITABLE = (errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT)
_VERSION_IN_TEXT = re.compile(rb'"version"\s*:\s*(\d{1,15})')
_QUARANTINED = re.compile(r'(?P<stem>.+)\.v(?P<version>\d{1,15}|unknown)\.\d{8}T\d{6}\.\d{6}Z'
                          r'(?:\.\d+)?\.json')


class StoreReadOnlyError(IocWorkerError):
    """The model store cannot be written (read-only, no permission, disk full)."""


class StoreLock:
    """An exclusive lock on a model store folder for one worker process.

    Parameters
    ----------
    folder : path-like
        The store folder; it must exist.

    Raises
    ------
    IocWorkerError
        Another live worker holds the lock; the message names it.
    StoreReadOnlyError
        The lock file cannot be created (the folder is not writable).
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        """Take the lock (without waiting) and record this process as its holder."""
        self.path = Path(folder) / LOCK_NAME
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            if exc.errno in NOT_WRITABLE:
                raise StoreReadOnlyError(f'cannot create {self.path}: {exc.strerror}') from exc
            raise IocWorkerError(f'cannot open {self.path}: {exc}') from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = _read_holder(fd)
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise IocWorkerError(f'cannot lock {self.path}: {exc}') from exc
            msg = (f'the model store {self.path.parent} is in use by another IOC worker '
                   f'({holder}); stop it or give this one another model_dir')
            raise IocWorkerError(msg) from None
        self._fd: int | None = fd
        holder = {'pid': os.getpid(), 'host': socket.gethostname(),
                  'started_wall_s': time.time()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(holder).encode('utf-8'), 0)
        except OSError:
            # Only the holder's description is lost; the lock itself is held.
            pass

    def release(self) -> None:
        """Release the lock (idempotent); the file stays for the next worker."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _read_holder(fd: int) -> str:
    """Describe the lock's holder from the file's content (best effort)."""
    try:
        data = json.loads(os.pread(fd, 4096, 0).decode('utf-8'))
        started = time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(data['started_wall_s']))
        return f'pid {int(data["pid"])} on {data["host"]}, since {started}'
    except (OSError, ValueError, KeyError, TypeError, OverflowError):
        return 'holder unknown'


def version_in_text(data: bytes) -> int | None:
    """Return the highest ``"version": N`` in a (possibly corrupt) record, else None."""
    found = [int(m.group(1)) for m in _VERSION_IN_TEXT.finditer(data)]
    return max(found) if found else None


def quarantine_file(store: str | os.PathLike, path: str | os.PathLike, stem: str,
                    version: int | None) -> Path:
    """Move ``path`` to ``<store>/quarantine/<stem>.v<version>.<UTC time>.json``; return it.

    ``version`` is the highest version the file shows (None: unknown). Never overwrites:
    a name already taken gets a counter.

    Raises
    ------
    OSError
        If the file cannot be moved (it then stays where it is).
    """
    folder = Path(store) / QUARANTINE
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time()
    stamp = time.strftime('%Y%m%dT%H%M%S', time.gmtime(now)) + f'.{int(now % 1 * 1e6):06d}Z'
    tag = 'unknown' if version is None else str(int(version))
    target = folder / f'{stem}.v{tag}.{stamp}.json'
    k = 0
    while target.exists():
        k += 1
        target = folder / f'{stem}.v{tag}.{stamp}.{k}.json'
    os.rename(path, target)
    fsync_path(folder)
    fsync_path(Path(path).parent)
    return target


def quarantined_versions(store: str | os.PathLike) -> dict[str, int]:
    """Return the highest quarantined version of every model stem (unknown ones left out)."""
    versions: dict[str, int] = {}
    folder = Path(store) / QUARANTINE
    if not folder.is_dir():
        return versions
    for path in folder.iterdir():
        match = _QUARANTINED.fullmatch(path.name)
        if match and match['version'] != 'unknown':
            stem = match['stem']
            versions[stem] = max(versions.get(stem, 0), int(match['version']))
    return versions
