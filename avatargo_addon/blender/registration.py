"""The extension's classes, registered in one ordered list and unregistered in reverse, and the
handler that ends a live session when another file is loaded."""
from __future__ import annotations

import contextlib

import bpy
from bpy.app.handlers import persistent

from . import live_ops, operators, props, ui
from .runtime import STATE, stop_session

CLASSES = (operators.AVATARGO_OT_import_avatar, operators.AVATARGO_OT_retarget_log) + live_ops.CLASSES + ui.PANELS


@persistent
def _on_load_pre(*_args) -> None:
    """A file is being loaded: the session's armature is about to go; stop without touching it. A
    retarget being solved is dropped (its operator sees it and ends)."""
    STATE.retarget_job = None
    if STATE.driver is not None:
        STATE.stop_requested = True
        stop_session(restore=False)


def register() -> None:
    props.register()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    if _on_load_pre not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_on_load_pre)


def unregister() -> None:
    STATE.stop_requested = True
    STATE.retarget_job = None
    stop_session(restore=True)  # the modal operator sees the request and ends on its next event
    for h in list(bpy.app.handlers.load_pre):
        if getattr(h, "__name__", "") == "_on_load_pre" and getattr(h, "__module__", "") == __name__:
            bpy.app.handlers.load_pre.remove(h)
    for cls in reversed(CLASSES):
        with contextlib.suppress(RuntimeError):  # already unregistered: keep unregistering the rest
            bpy.utils.unregister_class(cls)
    props.unregister()
