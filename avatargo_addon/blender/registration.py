"""The extension's classes, registered in one ordered list and unregistered in reverse."""
from __future__ import annotations

import bpy

from . import operators, ui

CLASSES = (
    operators.AVATARGO_OT_import_avatar,
    operators.AVATARGO_OT_retarget_log,
    ui.AVATARGO_PT_main,
)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:  # already unregistered: keep unregistering the rest
            pass
