"""Run the real IOC worker node with one injected fault (for test_faults).

``python fault_injection.py FAULT MODEL_DIR [--ros-args ...]`` patches this process's file
system calls for paths under MODEL_DIR, then runs :func:`reach_ros.ioc_worker_node.main`:

- ``none``: no fault;
- ``kill_before_rename``: SIGKILL this process when a person model's temp file is complete
  and about to be renamed over ``<key>.json`` (an atomic write cut in the middle);
- ``enospc=N``: the first N writes of a person model write half the file, then fail with
  ``OSError(ENOSPC)`` (a full disk);
- ``read_only``: every call that would create, change or delete something under MODEL_DIR
  fails with ``OSError(EROFS)`` (a read-only mount; the tests run as root, so chmod
  would not do).

Only the parent's calls are patched: the IOC itself runs in the worker's pool processes.
"""

import builtins
import errno
import os
from pathlib import Path
import signal
import sys


def _under(path, root: Path) -> bool:
    try:
        return Path(os.path.abspath(os.fsdecode(path))).is_relative_to(root)
    except (TypeError, ValueError):
        return False


def _is_model(path, root: Path) -> bool:
    path = Path(os.path.abspath(os.fsdecode(path)))
    return path.parent == root and path.suffix == '.json' and not path.name.startswith('.')


def install(fault: str, root: Path) -> None:
    """Patch the calls for ``fault`` (see the module docstring)."""
    if fault == 'kill_before_rename':
        replace = os.replace

        def killing_replace(src, dst, *args, **kwargs):
            if _is_model(dst, root):
                os.kill(os.getpid(), signal.SIGKILL)
            return replace(src, dst, *args, **kwargs)
        os.replace = killing_replace
    elif fault.startswith('enospc='):
        left = [int(fault.split('=')[1])]
        fdopen = os.fdopen

        def full_disk_fdopen(fd, *args, **kwargs):
            stream = fdopen(fd, *args, **kwargs)
            target = Path(os.readlink(f'/proc/self/fd/{fd}'))
            # A model's temp file: '.<key>.json.<random>.tmp' beside it.
            if (left[0] > 0 and target.parent == root and target.name.startswith('.')
                    and target.name.endswith('.tmp') and '.json.' in target.name):
                left[0] -= 1
                write = stream.write

                def half_then_full(data):
                    write(data[:len(data) // 2])
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                stream.write = half_then_full
            return stream
        os.fdopen = full_disk_fdopen
    elif fault == 'read_only':
        def refuse(*_):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))

        def guard(function, path_args=1, check=None):
            def guarded(*args, **kwargs):
                if any(_under(a, root) for a in args[:path_args]) and (
                        check is None or check(*args, **kwargs)):
                    refuse()
                return function(*args, **kwargs)
            return guarded
        writing = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
        os.open = guard(os.open, check=lambda path, flags, *a, **k: flags & writing)
        for name in ('mkdir', 'unlink', 'rmdir'):
            setattr(os, name, guard(getattr(os, name)))
        for name in ('rename', 'replace'):
            setattr(os, name, guard(getattr(os, name), path_args=2))
        builtins.open = guard(builtins.open, check=lambda path, mode='r', *a, **k: any(
            c in mode for c in 'wax+'))
    elif fault != 'none':
        raise SystemExit(f'unknown fault {fault!r}')


if __name__ == '__main__':
    install(sys.argv[1], Path(sys.argv[2]).resolve())
    from reach_ros.ioc_worker_node import main
    main([sys.argv[0], *sys.argv[3:]])
