"""Silencing a standard stream for Python and C code alike (no bpy)."""
from __future__ import annotations

import contextlib
import io
import os
import sys


@contextlib.contextmanager
def silenced(name: str = "stdout"):
    """Send ``sys.stdout`` or ``sys.stderr`` (``name``) and its file descriptor to /dev/null for
    the duration: Blender's importers and libopenvr_api print from C, which Python cannot catch."""
    stream = getattr(sys, name)
    redirect = contextlib.redirect_stdout if name == "stdout" else contextlib.redirect_stderr
    try:
        stream.flush()
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        fd = None
    if fd is None:
        with redirect(io.StringIO()):
            yield
        return
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        with redirect(io.StringIO()):
            yield
    finally:
        stream.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
