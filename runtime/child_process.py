"""Child processes that do not outlive their parent.

:func:`die_with_parent` is a ``preexec_fn``: in the child before exec, it asks the kernel (Linux
``prctl(PR_SET_PDEATHSIG)``) to send the child SIGTERM when the thread that started it dies,
however it dies (a ``kill -9`` included). The supervisor starts the rig's processes with it, and a
Dask worker its ``rig up``, so neither a killed supervisor nor a killed worker leaves a run behind.
"""
from __future__ import annotations

import signal

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):   # not Linux/glibc: the child may outlive a killed parent
        pass
