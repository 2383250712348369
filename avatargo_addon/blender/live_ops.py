"""Operators of the live panel: bone mapping and presets, the session (modal), the Walk-In-Avatar
steps, driving, recording and calibration files. Each is thin: it calls :mod:`.live` and reports."""
from __future__ import annotations

import json
import os
import time
import traceback

import bpy
from bpy.props import BoolProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..core.errors import AvatarGoError
from ..core.files import load_bone_map, save_bone_map
from ..core.filters import OneEuro
from ..core.live import SessionOptions
from . import rigio
from .live import Driver, open_source
from .operators import fill_roles, reports_errors
from .runtime import STATE, active_armature, redraw, redraw_every, stop_session, user_dir

# --- bone mapping and presets -----------------------------------------------------------------------

class _JsonFile:
    """The file browser of the JSON operators (presets, calibrations)."""

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})


class AVATARGO_OT_map_bones(bpy.types.Operator):
    """Map the armature's bones to the humanoid roles automatically (any naming convention)"""

    bl_idname = "avatargo.map_bones"
    bl_label = "Map Bones"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None

    @reports_errors
    def execute(self, context):
        arm = active_armature(context)
        rig = rigio.read_rig(arm)  # as retarget and the live session will read it
        try:
            hmap = rig.map()
            mapping = hmap.as_names()
        except AvatarGoError as exc:  # imported, but not mapped: the table shows what is missing
            fill_roles(arm, {})
            self.report({"WARNING"}, f"{exc}; pick the missing bones in the table")
            return {"FINISHED"}
        fill_roles(arm, mapping)
        arm["avatargo_mapping"] = json.dumps(mapping)
        note = hmap.mirrored_note()
        self.report({"WARNING" if note else "INFO"},
                    f"{arm.name}: mapped as {hmap.convention}" + (f"; {note}" if note else ""))
        return {"FINISHED"}


class AVATARGO_OT_preset_save(_JsonFile, bpy.types.Operator, ExportHelper):
    """Save the bone mapping as a preset (JSON) to use on rigs with the same names"""

    bl_idname = "avatargo.preset_save"
    bl_label = "Save Mapping Preset"

    @classmethod
    def poll(cls, context):
        a = active_armature(context)
        return a is not None and len(a.avatargo_roles) > 0

    def invoke(self, context, event):
        self.filepath = os.path.join(user_dir("presets"), f"{bpy.path.clean_name(active_armature(context).name)}.json")
        return super().invoke(context, event)

    @reports_errors
    def execute(self, context):
        arm = active_armature(context)
        bones = {it.role: it.bone for it in arm.avatargo_roles if it.bone}
        save_bone_map(bpy.path.abspath(self.filepath), arm.name, bones)
        self.report({"INFO"}, f"Saved {len(bones)} roles to {self.filepath}")
        return {"FINISHED"}


class AVATARGO_OT_preset_load(_JsonFile, bpy.types.Operator, ImportHelper):
    """Load a bone-mapping preset (JSON {role: bone}, as saved here or given to --bone-map)"""

    bl_idname = "avatargo.preset_load"
    bl_label = "Load Mapping Preset"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None

    def invoke(self, context, event):
        self.filepath = user_dir("presets") + os.sep
        return super().invoke(context, event)

    @reports_errors
    def execute(self, context):
        arm = active_armature(context)
        bones = load_bone_map(bpy.path.abspath(self.filepath))
        have = {b.name for b in arm.data.bones}
        unknown = sorted(b for b in bones.values() if b not in have)
        mapping = {r: b for r, b in bones.items() if b in have}
        missing = fill_roles(arm, mapping)
        arm["avatargo_mapping"] = json.dumps(mapping)
        msg = f"Loaded {len(mapping)} roles"
        if unknown:
            more = "..." if len(unknown) > 3 else ""
            msg += f"; {len(unknown)} bones are not in {arm.name} ({', '.join(unknown[:3])}{more})"
        if missing:
            msg += f"; missing: {', '.join(missing)}"
        self.report({"WARNING"} if unknown or missing else {"INFO"}, msg)
        return {"FINISHED"}


# --- the session ----------------------------------------------------------------------------------


def session_options(settings) -> SessionOptions:
    return SessionOptions(
        offsets=settings.offsets,
        fingers=settings.fingers,
        controller=None if settings.controller == "AUTO" else settings.controller,
        scale=settings.scale or None,
        filter=OneEuro(settings.filter_min_cutoff, settings.filter_beta, settings.filter_d_cutoff)
        if settings.filter_on else None,
        predict=settings.predict,
    )


def source_from(settings):
    """The panel's device source: a replay of its log, else SteamVR."""
    if settings.source == "REPLAY":
        if not settings.replay_path:
            raise AvatarGoError("choose a tracker log to replay")
        return open_source(
            bpy.path.abspath(settings.replay_path), speed=settings.replay_speed, loop=settings.replay_loop
        )
    if settings.source == "VMC":
        return open_source(None, vmc=settings.vmc_port, vmc_host=settings.vmc_host or "127.0.0.1")
    return open_source(None)


class AVATARGO_OT_session(bpy.types.Operator):
    """Connect to the devices and run the live session (ESC: stop and restore the pose)"""

    bl_idname = "avatargo.session"
    bl_label = "Connect"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None and STATE.driver is None

    def invoke(self, context, event):
        return self.execute(context)

    @reports_errors
    def execute(self, context):
        settings = context.scene.avatargo
        STATE.message = ""
        try:
            source = source_from(settings)
            try:
                driver = Driver(
                    active_armature(context),
                    source,
                    session_options(settings),
                    empties=settings.show_devices,
                    period=1.0 / settings.rate,
                )
                try:
                    if settings.vmc_out:
                        driver.start_vmc_out(settings.vmc_out_target)
                except BaseException:
                    driver.stop()
                    raise
                STATE.driver = driver
            except BaseException:
                source.close()
                raise
        except AvatarGoError as exc:
            STATE.message = str(exc)  # the panel keeps saying why (SteamVR is not running, ...)
            raise
        STATE.stop_requested = False
        wm = context.window_manager
        if bpy.app.background or context.window is None:  # headless (tests): the caller ticks the driver
            return {"FINISHED"}
        self._timer = wm.event_timer_add(1.0 / settings.rate, window=context.window)
        self._n = 0
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _finish(self, context, restore: bool):
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        d = STATE.driver
        took = bool(d is not None and d.takes)
        stop_session(restore=restore)
        redraw(context)
        return {"FINISHED"} if took or not restore else {"CANCELLED"}

    def modal(self, context, event):
        d = STATE.driver
        if d is None or STATE.stop_requested:  # stopped by the button, a file load or unregister
            return self._finish(context, restore=True)
        if event.type == "ESC" and event.value == "PRESS":
            return self._finish(context, restore=True)
        if event.type == "TIMER":  # ours, or another operator's: a tick with nothing new costs little
            try:
                d.tick()
            except ReferenceError:  # the armature was deleted
                STATE.message = "the avatar's armature was deleted; the session stopped"
                return self._finish(context, restore=False)
            except Exception as exc:  # noqa: BLE001 - a bug must not take Blender down: stop, restore, say so
                STATE.message = f"the session stopped: {type(exc).__name__}: {exc}"
                traceback.print_exc()
                self.report({"ERROR"}, STATE.message)
                return self._finish(context, restore=True)
            if d.session.source.finished:
                STATE.message = "the replay has ended"
                return self._finish(context, restore=False)
            self._n += 1
            if self._n % redraw_every(d.period) == 0:  # the panel's live figures, about ten times a second
                redraw(context)
        return {"PASS_THROUGH"}


class _InSession:
    """Operators that act on the running session: available only while one runs."""

    @classmethod
    def poll(cls, context):
        return STATE.driver is not None


class AVATARGO_OT_session_stop(_InSession, bpy.types.Operator):
    """Stop the live session and restore the pose (a recording is baked first)"""

    bl_idname = "avatargo.session_stop"
    bl_label = "Stop"

    @reports_errors
    def execute(self, context):
        STATE.stop_requested = True
        if bpy.app.background or context.window is None:  # no modal loop headless: stop here
            stop_session(restore=True)
        return {"FINISHED"}


class AVATARGO_OT_tpose(_InSession, bpy.types.Operator):
    """Take the T-pose now (or after the countdown): device roles, then the avatar is scaled to your eyes"""

    bl_idname = "avatargo.tpose"
    bl_label = "T-pose"
    countdown: BoolProperty(name="Countdown", default=False)

    @reports_errors
    def execute(self, context):
        s = STATE.driver.session
        delay = float(context.scene.avatargo.countdown) if self.countdown else 0.0
        s.request("tpose", delay)
        self.report({"INFO"}, f"T-pose in {delay:.0f} s: arms out, look ahead" if delay else "T-pose: hold still")
        return {"FINISHED"}


class AVATARGO_OT_capture(bpy.types.Operator):
    """Capture the offsets between every device and its joint, standing inside the avatar"""

    bl_idname = "avatargo.capture"
    bl_label = "Capture Offsets"

    @classmethod
    def poll(cls, context):
        return STATE.driver is not None and STATE.driver.session.phase in ("walk_in", "ready")

    @reports_errors
    def execute(self, context):
        STATE.driver.session.request("capture")  # after a capture: again, with the same T-pose
        return {"FINISHED"}


class AVATARGO_OT_drive(bpy.types.Operator):
    """Start or pause driving the avatar"""

    bl_idname = "avatargo.drive"
    bl_label = "Drive"

    @classmethod
    def poll(cls, context):
        return STATE.driver is not None and STATE.driver.session.phase == "ready"

    @reports_errors
    def execute(self, context):
        s = STATE.driver.session
        s.set_driving(not s.driving)
        return {"FINISHED"}


class AVATARGO_OT_record(_InSession, bpy.types.Operator):
    """Record the session as a tracker log; on stop the take is baked to an action"""

    bl_idname = "avatargo.record"
    bl_label = "Record"

    @reports_errors
    def execute(self, context):
        d = STATE.driver
        settings = context.scene.avatargo
        if d.session.recorder is None:
            folder = bpy.path.abspath(settings.record_dir) if settings.record_dir else user_dir("takes")
            path = os.path.join(folder, f"avatargo-take-{time.strftime('%Y%m%d-%H%M%S')}.csv")
            d.start_recording(path)
            self.report({"INFO"}, f"Recording {path}")
        else:
            path = d.session.recorder.path
            name = d.stop_recording(bake_take=True)
            self.report(
                {"INFO"}, f"Recorded {path}" + (f"; baked as '{name}'" if name else " (not calibrated: not baked)")
            )
        return {"FINISHED"}


class AVATARGO_OT_calibration_save(_JsonFile, bpy.types.Operator, ExportHelper):
    """Save the calibration (roles by device serial, offsets, scale) as JSON"""

    bl_idname = "avatargo.calibration_save"
    bl_label = "Save Calibration"

    @classmethod
    def poll(cls, context):
        return STATE.driver is not None and STATE.driver.session.calib is not None

    def invoke(self, context, event):
        self.filepath = os.path.join(user_dir("calibrations"), f"{bpy.path.clean_name(STATE.driver.arm_name)}.json")
        return super().invoke(context, event)

    @reports_errors
    def execute(self, context):
        STATE.driver.save_calibration(bpy.path.abspath(self.filepath))
        self.report({"INFO"}, f"Saved {self.filepath}")
        return {"FINISHED"}


class AVATARGO_OT_calibration_load(_InSession, _JsonFile, bpy.types.Operator, ImportHelper):
    """Load a saved calibration for these devices (rescaled to the panel's scale when it is set)"""

    bl_idname = "avatargo.calibration_load"
    bl_label = "Load Calibration"

    @reports_errors
    def execute(self, context):
        scale = context.scene.avatargo.scale or None
        calib = STATE.driver.load_calibration(bpy.path.abspath(self.filepath), scale)
        self.report({"INFO"}, f"Loaded the calibration (scale {calib.scale:.3f})")
        return {"FINISHED"}


class AVATARGO_OT_rescale(bpy.types.Operator):
    """Apply the panel's scale to the avatar (the captured offsets are rescaled, not measured again)"""

    bl_idname = "avatargo.rescale"
    bl_label = "Apply Scale"

    @classmethod
    def poll(cls, context):
        return STATE.driver is not None and context.scene.avatargo.scale > 0

    @reports_errors
    def execute(self, context):
        STATE.driver.rescale(context.scene.avatargo.scale)
        return {"FINISHED"}


CLASSES = (
    AVATARGO_OT_map_bones,
    AVATARGO_OT_preset_save,
    AVATARGO_OT_preset_load,
    AVATARGO_OT_session,
    AVATARGO_OT_session_stop,
    AVATARGO_OT_tpose,
    AVATARGO_OT_capture,
    AVATARGO_OT_drive,
    AVATARGO_OT_record,
    AVATARGO_OT_calibration_save,
    AVATARGO_OT_calibration_load,
    AVATARGO_OT_rescale,
)
