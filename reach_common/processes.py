"""Child processes that die with their parent: no orphan takes a core after a kill -9.

A worker pool's processes (IOC jobs, target seeds) outlive a parent killed with SIGKILL:
they are re-parented to init and keep computing, beside the realtime predictor. On Linux
:func:`die_with_parent`, run in the child, asks the kernel for a signal when the parent
dies (``prctl(PR_SET_PDEATHSIG)``). The kernel sends it when the *thread* that started the
child ends, so pools must be started from long-lived threads (the main thread, a worker's
applier thread), as they are here.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def _prctl_death_signal(signum: int) -> bool:
    """Ask Linux for ``signum`` when the parent dies; return whether it was set."""
    if not sys.platform.startswith('linux'):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent(parent_pid: int | None, signum: int = signal.SIGKILL) -> bool:
    """Make this process receive ``signum`` when its parent dies (Linux; else no-op).

    Parameters
    ----------
    parent_pid : int or None
        The parent's pid as the parent knew it. If the parent died before the request took
        effect (the child is already re-parented), this process exits at once. None skips
        that check.
    signum : int
        The signal; SIGKILL by default, so that a child busy in native code dies too.

    Returns
    -------
    bool
        Whether the kernel will send the signal.
    """
    armed = _prctl_death_signal(signum)
    if parent_pid is not None and os.getppid() != parent_pid:
        # The parent is gone already: the death signal would never come.
        os._exit(1)
    return armed
