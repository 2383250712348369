"""The add-on's run-time state (never saved with the .blend): the one live session, the last
message and statistics for the panel, the user folder, the viewport overlay, and stopping it all.

Properties (:mod:`.props`), operators (:mod:`.operators`, :mod:`.live_ops`) and panels (:mod:`.ui`)
all reach the session through :data:`STATE`; nothing else holds it.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

import bpy

if TYPE_CHECKING:  # the driver imports the solve; the state only holds one
    from .live import Driver
    from .retarget import Job

ROOT_PACKAGE = __package__.rsplit(".", 1)[0]  # bl_ext.<repo>.avatargo once installed
#: how often the panel's live figures are redrawn while a session runs (Hz)
REDRAW_HZ = 10.0


class State:
    """Run-time state of the one live session (a session drives one armature)."""

    driver: Driver | None = None  # while a session runs
    stop_requested = False
    message = ""  # the last plain message for the panel (e.g. SteamVR is not running)
    last_stats: dict | None = None  # the statistics of the last session, shown after it ended
    retarget_job: Job | None = None  # the panel's Retarget Log while its log is read and solved


STATE = State()


def session():
    """The running :class:`~avatargo_addon.core.live.Session`, or None."""
    d = STATE.driver
    return None if d is None else d.session


def active_armature(context, name: str = ""):
    """The armature called ``name`` (an operator's explicit target), else the active object when it
    is an armature, else None."""
    ob = bpy.data.objects.get(name) if name else context.active_object
    return ob if ob is not None and ob.type == "ARMATURE" else None


def user_dir(sub: str) -> str:
    """The add-on's own user folder (``extension_path_user``), for presets, calibrations and takes."""
    try:
        return bpy.utils.extension_path_user(ROOT_PACKAGE, path=sub, create=True)
    except (ValueError, RuntimeError, KeyError):  # running from a source checkout, not as an extension
        path = os.path.join(bpy.utils.user_resource("CONFIG", path="avatargo"), sub)
        os.makedirs(path, exist_ok=True)
        return path


def stop_session(restore: bool = True) -> None:
    """End the running session from anywhere (the Stop button, file load, unregister)."""
    d = STATE.driver
    STATE.driver = None
    if d is not None:
        STATE.last_stats = d.session.stats.summary()
        try:
            d.stop(restore=restore)
        except Exception as exc:  # noqa: BLE001 - never let a stop fail loudly in Blender
            STATE.message = f"the session stopped with an error: {exc}"


def redraw_every(period: float | None) -> int:
    """Ticks between two redraws of the panel when a tick comes every ``period`` seconds (about
    :data:`REDRAW_HZ` redraws a second; every tick when the period is unknown)."""
    return max(1, round(1.0 / (period * REDRAW_HZ))) if period else 1


def redraw(context) -> None:
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == "VIEW_3D":
            area.tag_redraw()


_OVERLAY_SAVED: dict = {}
OVERLAY_ALPHA = 0.4


def apply_overlay(context, on: bool) -> None:
    """The paper's overlaid avatar: the viewport in X-ray at :data:`OVERLAY_ALPHA` so the avatar is
    seen over the device empties, the armature in front. Off puts the viewport back as it was."""
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type != "VIEW_3D":
            continue
        sh = area.spaces.active.shading
        key = area.as_pointer()
        if on:
            _OVERLAY_SAVED.setdefault(key, (sh.show_xray, sh.xray_alpha))
            sh.show_xray, sh.xray_alpha = True, OVERLAY_ALPHA
        elif key in _OVERLAY_SAVED:
            sh.show_xray, sh.xray_alpha = _OVERLAY_SAVED.pop(key)
    arm = active_armature(context)
    if arm is not None:
        arm.show_in_front = on
