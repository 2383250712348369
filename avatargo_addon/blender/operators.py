"""Thin operators: validate, call the same code as the CLI, report. CANCELLED only when nothing changed.

Every operator's ``execute`` is wrapped in :func:`reports_errors`: an error the user can fix becomes
one report and CANCELLED, never a traceback.
"""
from __future__ import annotations

import functools
import json
import os
import traceback

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..core.batch import Options
from ..core.errors import AvatarGoError
from ..core.fingers import CONTROLLERS
from ..core.humanoid import ALL_ROLES, REQUIRED
from . import retarget, rigio
from .props import OFFSET_ITEMS
from .runtime import STATE, active_armature, redraw


def reports_errors(execute):
    """Wrap an operator's ``execute``: an :class:`AvatarGoError` or an ``OSError`` is reported (and
    kept for the panel) and the operator returns CANCELLED. Any other exception is a bug: one
    report too (its traceback on the console), never Blender's traceback popup."""

    @functools.wraps(execute)
    def wrapper(self, context):
        try:
            return execute(self, context)
        except (AvatarGoError, OSError) as exc:
            msg = str(exc) if isinstance(exc, AvatarGoError) else f"{exc.filename or ''}: {exc.strerror or exc}"
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        except Exception as exc:  # noqa: BLE001 - a bug: say so in one line, keep Blender going
            traceback.print_exc()
            self.report({"ERROR"}, f"AvatarGo internal error: {type(exc).__name__}: {exc} (the traceback is on the "
                                   "console; please report it)")
            return {"CANCELLED"}

    return wrapper


def fill_roles(arm, mapping: dict[str, str]) -> list[str]:
    """Put ``mapping`` into the armature's editable role table; returns the missing required roles."""
    items = arm.avatargo_roles
    items.clear()
    for r in ALL_ROLES:
        it = items.add()
        it.role = r
        it.bone = mapping.get(r, "")
        it.required = r in REQUIRED
    return [r for r in REQUIRED if not mapping.get(r)]


def finger_summary(hmap) -> str:
    """'left 15, right 15' (finger bones the grip will use per hand), or 'none'."""
    parts = [f"{side} {sum(min(len(ch), 3) for ch in hmap.fingers[side].values())}"
             for side in ("left", "right") if hmap.fingers.get(side)]
    return ", ".join(parts) if parts else "none"


class AVATARGO_OT_import_avatar(bpy.types.Operator, ImportHelper):
    """Import a humanoid rig (FBX, glTF, VRM or BVH) and map its bones"""

    bl_idname = "avatargo.import_avatar"
    bl_label = "Import Avatar"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default="*.fbx;*.glb;*.gltf;*.vrm;*.bvh", options={"HIDDEN"})

    @reports_errors
    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        if path.lower().endswith(".blend"):  # opening it would replace the user's file
            self.report({"ERROR"}, f"{os.path.basename(path)}: use File > Append for rigs in .blend files")
            return {"CANCELLED"}
        arm = rigio.import_rig(path)
        for o in context.view_layer.objects:
            o.select_set(False)
        arm.select_set(True)
        context.view_layer.objects.active = arm
        try:
            rig = rigio.read_rig(arm, name=os.path.basename(path))
            hmap = rig.map()
        except AvatarGoError as exc:  # imported, but not usable as it is: say why, keep the import
            self.report({"WARNING"}, str(exc))
            return {"FINISHED"}
        arm["avatargo_mapping"] = json.dumps(hmap.as_names())
        arm["avatargo_fingers"] = finger_summary(hmap)
        fill_roles(arm, hmap.as_names())
        self.report({"INFO"}, f"Imported {arm.name}: {len(rig.names)} bones, mapped as {hmap.convention}; "
                              f"fingers: {arm['avatargo_fingers']}")
        return {"FINISHED"}


def _not_driven(name: str) -> None:
    """Refuse to bake onto the armature a live session drives (checked before and after the solve)."""
    d = STATE.driver
    if d is not None and d.arm_name == name:
        raise AvatarGoError(f"{name}: a live session drives it; stop the session, then retarget the log")


class AVATARGO_OT_retarget_log(bpy.types.Operator, ImportHelper):
    """Calibrate from a recorded tracker log and bake its motion onto the selected armature"""

    bl_idname = "avatargo.retarget_log"
    bl_label = "Retarget Log"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv", options={"HIDDEN"})
    armature: StringProperty(name="Armature", description="Armature to drive (default: the active object)", default="")
    offsets: EnumProperty(name="Offsets", items=OFFSET_ITEMS, default="exact")
    fps: FloatProperty(
        name="FPS",
        description="Frames per second of the baked action (0: the scene's)",
        default=0.0,
        min=0.0,
        max=1000.0,
    )
    fingers: BoolProperty(
        name="Fingers", description="Close the hands on the controllers (rigs with finger bones)", default=True
    )
    controller: EnumProperty(
        name="Controller",
        items=[("LOG", "From the log", "The log's controller_model metadata (else the HTC Vive wand)")]
        + [(k.upper(), c.label, f"Hold a {c.label}") for k, c in CONTROLLERS.items()],
        default="LOG",
    )
    grip_fit: EnumProperty(
        name="Hands",
        items=(
            ("measured", "Measured", "The hands keep the walk-in's exact offsets"),
            (
                "palm",
                "Controller in the palm",
                "Each hand moves so the real controller lies in its palm (the paper's rule)",
            ),
        ),
        default="measured",
    )

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None and STATE.retarget_job is None

    _timer = None
    _job: retarget.Job | None = None

    @reports_errors
    def execute(self, context):
        arm = active_armature(context, self.armature)
        if arm is None:
            self.report({"ERROR"}, "Select the avatar's armature first")
            return {"CANCELLED"}
        scene = context.scene
        fps = self.fps or scene.render.fps / scene.render.fps_base
        opts = Options(
            offsets=self.offsets,
            fps=fps,
            quiet=True,
            own_scene=False,
            fingers=self.fingers,
            controller=None if self.controller == "LOG" else self.controller.lower(),
            grip_fit=self.grip_fit,
        )
        _not_driven(arm.name)
        path = bpy.path.abspath(self.filepath)
        if not self.filepath or os.path.isdir(path):
            raise AvatarGoError("choose a tracker log (.csv) to retarget")
        self._job = job = retarget.Job(arm, path, opts).start()
        if bpy.app.background or context.window is None:  # headless (scripts, tests): wait for it here
            job.wait()
            return self._finish(context)
        # the log is read and solved on a worker thread: Blender stays free, Esc cancels
        STATE.retarget_job = job
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.1, window=context.window)
        wm.modal_handler_add(self)
        self._say(context, job)
        return {"RUNNING_MODAL"}

    @staticmethod
    def _say(context, job: retarget.Job | None) -> None:
        """The status bar's line while the log is solved (cleared with None)."""
        if context.workspace is not None:
            context.workspace.status_text_set(None if job is None else f"AvatarGo: {job.progress()}; Esc cancels")

    def _end(self, context) -> None:
        if self._timer is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if STATE.retarget_job is self._job:
            STATE.retarget_job = None
        self._say(context, None)
        redraw(context)

    def modal(self, context, event):
        job = self._job
        if job is None or STATE.retarget_job is not job:  # another file was loaded, or the add-on disabled
            self._end(context)
            return {"CANCELLED"}
        if event.type == "ESC" and event.value == "PRESS":
            self._end(context)  # the worker ends on its own; what it solved is dropped
            self.report({"WARNING"}, f"Retarget of {os.path.basename(job.log_path)} cancelled; nothing was changed")
            return {"CANCELLED"}
        if event.type == "TIMER":
            if not job.done():
                self._say(context, job)
                redraw(context)
                return {"PASS_THROUGH"}
            self._end(context)
            return self._finish(context)
        return {"PASS_THROUGH"}

    def cancel(self, context):
        self._end(context)

    @reports_errors
    def _finish(self, context):
        """Bake what the worker solved (Blender's thread); a failure is one report, nothing changed."""
        assert self._job is not None
        _not_driven(self._job.arm_name)
        res = self._job.finish()
        arm = res.armature
        rc = res.report["residual_cm"]
        fr = res.report["fingers"]
        grip = (
            f"; fingers on the controllers within {max(h['mean_abs_sdf_mm'] for h in fr['hands'].values()):.1f} mm"
            if fr["solved"]
            else f"; fingers not solved ({fr['reason']})"
        )
        self.report(
            {"INFO"},
            f"Baked {res.report['frames']} frames onto {arm.name} from frame {res.report['first_frame']} "
            f"(scale {res.report['scale']:.3f}); "
            f"mean residual wrists {rc['left_wrist']['mean']:.1f}/{rc['right_wrist']['mean']:.1f} cm{grip}",
        )
        # what the CLI says on stderr, the user sees too
        for line in retarget.describe_changes(res.report["rig_changes"]) + res.report["warnings"]:
            self.report({"WARNING"}, line)
        return {"FINISHED"}
