"""Redirecting a C-level file descriptor for a while: native libraries (pybullet, V-HACD,
SVT-AV1) print with printf, past Python's sys.stdout/sys.stderr."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def redirect_fd(fd: int, to: int | None = None) -> Iterator[None]:
    """Send file descriptor `fd` (1 stdout, 2 stderr) to descriptor `to` (default
    /dev/null) until the block ends; Python's buffers are flushed first."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(fd)
    target = os.open(os.devnull, os.O_WRONLY) if to is None else to
    try:
        os.dup2(target, fd)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved, fd)
        os.close(saved)
        if to is None:
            os.close(target)


__all__ = ["redirect_fd"]
