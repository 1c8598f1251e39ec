"""Ctrl-C handlers that run on the interrupted thread's own stack.

Python installs every signal handler with SA_ONSTACK: the kernel runs it on the thread's alternate
signal stack where it has one. Each network OpenVINO compiles gives the thread an alternate stack of
its own and, when released, frees it and puts back the one it found. Two networks released in the
order they were made (A, B made; A released, then B) leave the thread the stack A freed. A Ctrl-C after
that, in `vprdb ingest` once its networks were done, found no stack to run its handler on and the
kernel killed the process with SIGSEGV. Cleared of SA_ONSTACK, a handler runs on the ordinary stack of
whichever thread the signal lands in, whatever alternate stack that thread was left.
"""

from __future__ import annotations

import ctypes
import signal
import sys
from collections.abc import Callable
from types import FrameType

Handler = Callable[[int, FrameType | None], object] | int | signal.Handlers

SA_ONSTACK = 0x08000000  # Linux, every architecture vprdb runs on


class _SigAction(ctypes.Structure):
    """glibc's and musl's `struct sigaction` on Linux: handler, 1024-bit mask, flags, restorer."""

    _fields_ = [
        ("handler", ctypes.c_void_p),
        ("mask", ctypes.c_ulong * (1024 // (8 * ctypes.sizeof(ctypes.c_ulong)))),
        ("flags", ctypes.c_int),
        ("restorer", ctypes.c_void_p),
    ]


def on_ctrl_c(handler: Handler) -> None:
    """`signal.signal(SIGINT, handler)` (from the main thread), the handler off the alternate stack."""
    signal.signal(signal.SIGINT, handler)
    if callable(handler):
        _off_alternate_stack(signal.SIGINT)


def _off_alternate_stack(signum: int) -> None:
    """Clear SA_ONSTACK from the installed action of `signum`; where that cannot be done (not Linux, no
    C library to call) the action stays as Python installed it."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        action = _SigAction()
        if libc.sigaction(signum, None, ctypes.byref(action)) != 0 or not action.flags & SA_ONSTACK:
            return
        action.flags &= ~SA_ONSTACK
        libc.sigaction(signum, ctypes.byref(action), None)
    except (OSError, AttributeError):
        return
