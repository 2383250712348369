"""The AvatarGo tab in the 3D viewport sidebar: the paper's flow, one sub-panel per step.

Avatar -> Devices -> Walk-In-Avatar -> Drive -> Record, then Calibration files and batch
retargeting of recorded logs. Every step says what state it is in and what to do next.
"""
from __future__ import annotations

import textwrap

import bpy

from ..core.devices import DEVICE_ROLES
from . import verify
from .runtime import STATE, active_armature, session

STEP_ICON = {True: "CHECKMARK", False: "RADIOBUT_OFF"}
STATE_ICON = {"tracking": "CHECKMARK", "lost (holding)": "ERROR", "disconnected": "CANCEL"}


#: the sidebar's width (pixels at a UI scale of 1) when Blender gives no region (drawing headless);
#: and the width of a character of its text, on average
SIDEBAR_PX = 300
CHAR_PX = 6.5


def wrapped(layout, context, text: str, icon: str = "NONE") -> None:
    """``text`` as labels as wide as the sidebar: a label is cut at its width, and the messages
    and warnings here are sentences (what went wrong and what to do). The first line carries
    ``icon``, the others are indented under it."""
    region = getattr(context, "region", None)
    scale = context.preferences.system.ui_scale if getattr(context, "preferences", None) else 1.0
    px = (region.width if region is not None and region.width > 1 else SIDEBAR_PX * scale) / max(scale, 0.1)
    width = max(20, int((px - 40) / CHAR_PX))
    for k, line in enumerate(textwrap.wrap(text, width) or [""]):
        layout.label(text=line, icon=icon if k == 0 else ("NONE" if icon == "NONE" else "BLANK1"))


class _Sub:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "AvatarGo"
    bl_parent_id = "AVATARGO_PT_main"


class AVATARGO_PT_main(bpy.types.Panel):
    bl_label = "AvatarGo"
    bl_idname = "AVATARGO_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "AvatarGo"

    def draw(self, context):
        layout = self.layout
        s = session()
        if STATE.message:
            wrapped(layout, context, STATE.message, "ERROR")
        if s is None:
            arm = active_armature(context)
            nxt = "Import or select an avatar" if arm is None else "Choose a source and press Connect"
            layout.label(text=f"Next: {nxt}", icon="INFO")
        else:
            wrapped(layout, context, s.message, "INFO")


class AVATARGO_PT_avatar(_Sub, bpy.types.Panel):
    bl_label = "1. Avatar"
    bl_idname = "AVATARGO_PT_avatar"

    def draw(self, context):
        layout = self.layout
        arm = active_armature(context)
        col = layout.column(align=True)
        col.operator("avatargo.import_avatar", icon="IMPORT")
        if arm is None:
            col.label(text="Select or import an armature", icon="INFO")
            return
        col.label(text=f"{arm.name}: {len(arm.data.bones)} bones", icon="ARMATURE_DATA")
        if "avatargo_fingers" in arm:
            col.label(text=f"Finger bones: {arm['avatargo_fingers']}", icon="VIEW_PAN")
        row = layout.row(align=True)
        row.operator("avatargo.map_bones", icon="BONE_DATA")
        row.operator("avatargo.preset_load", text="", icon="FILEBROWSER")
        row.operator("avatargo.preset_save", text="", icon="FILE_TICK")
        roles = arm.avatargo_roles
        if len(roles):
            missing = [it.role for it in roles if it.required and not it.bone]
            box = layout.box()
            if missing:
                wrapped(box, context, f"Missing: {', '.join(missing)}", "ERROR")
            else:
                box.label(text="Every required role is mapped", icon="CHECKMARK")
            grid = box.column(align=True)
            for it in roles:
                row = grid.row(align=True)
                row.alert = it.required and not it.bone
                row.prop_search(it, "bone", arm.data, "bones", text=it.role)
        else:
            layout.label(text="Press Map Bones to see and edit the mapping", icon="INFO")
        s = session()
        settings = context.scene.avatargo
        col = layout.column(align=True)
        if s is not None:
            col.label(text=f"Avatar eye height: {s.tpose.eye_height:.3f} m")
            if s.placement is not None:
                col.label(text=f"Scale: {s.placement.scale:.3f}")
        row = col.row(align=True)
        row.prop(settings, "scale")
        row.operator("avatargo.rescale", text="", icon="FILE_REFRESH")


class AVATARGO_PT_devices(_Sub, bpy.types.Panel):
    bl_label = "2. Devices"
    bl_idname = "AVATARGO_PT_devices"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.avatargo
        s = session()
        col = layout.column(align=True)
        col.enabled = s is None
        col.prop(settings, "source", expand=True)
        if settings.source == "REPLAY":
            col.prop(settings, "replay_path")
            row = col.row(align=True)
            row.prop(settings, "replay_speed")
            row.prop(settings, "replay_loop")
        elif settings.source == "VMC":
            row = col.row(align=True)
            row.prop(settings, "vmc_host")
            row.prop(settings, "vmc_port")
        col.prop(settings, "rate")
        col.prop(settings, "predict")
        row = col.row(align=True)
        row.prop(settings, "filter_on")
        if settings.filter_on:
            row = col.row(align=True)
            row.prop(settings, "filter_min_cutoff")
            row.prop(settings, "filter_beta")
            row.prop(settings, "filter_d_cutoff")
        row = col.row(align=True)
        row.prop(settings, "vmc_out")
        if settings.vmc_out:
            row.prop(settings, "vmc_out_target")
        row = layout.row(align=True)
        if s is None:
            row.operator("avatargo.session", icon="PLAY")
            if STATE.last_stats:
                st = STATE.last_stats
                layout.label(text=f"Last session: {st['ticks']} ticks, median {st['tick_us_median']:.0f} us")
            return
        row.operator("avatargo.session_stop", icon="PAUSE")
        layout.prop(settings, "show_devices")
        need = s.needs()
        if need:
            layout.label(text=f"Waiting for devices ({need})", icon="ERROR")
        if s.source.status:
            wrapped(layout, context, s.source.status, "ERROR")
        box = layout.box()
        rows = s.device_rows()
        if not rows:
            box.label(text="No devices yet: switch them on", icon="INFO")
        for r in rows:
            icon = STATE_ICON.get(r["state"], "TIME")
            line = box.row()
            line.label(text=f"{r['class']}: {r['role']}", icon=icon)
            line.label(text=f"{r['serial']} ({r['state']})")


class AVATARGO_PT_walkin(_Sub, bpy.types.Panel):
    bl_label = "3. Walk-In-Avatar"
    bl_idname = "AVATARGO_PT_walkin"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.avatargo
        s = session()
        if s is None:
            layout.label(text="Connect first (2. Devices)", icon="INFO")
            return
        done_t = s.phase in ("walk_in", "ready")
        done_c = s.phase == "ready"
        col = layout.column(align=True)
        col.label(text="T-pose: roles and scale", icon=STEP_ICON[done_t])
        row = col.row(align=True)
        row.operator("avatargo.tpose", text="T-pose now").countdown = False
        row.operator("avatargo.tpose", text=f"In {settings.countdown} s").countdown = True
        col.prop(settings, "countdown")
        left = s.countdown()
        if left is not None:
            col.label(text=f"Next step in {left:.1f} s: hold still", icon="TIME")
        if s.ident is not None:
            roles = ", ".join(f"{r}" for r in s.ident.roles)
            wrapped(col, context, f"Roles found: {roles}")
        for w in s.warnings:
            wrapped(col, context, w, "ERROR")
        col = layout.column(align=True)
        col.label(text="Walk in, then capture the offsets", icon=STEP_ICON[done_c])
        if s.phase == "walk_in" and s.distances:
            box = col.box()
            for role, dist in s.distances.items():
                box.label(
                    text=f"{role}: {dist * 100:.0f} cm from its place in the avatar",
                    icon="CHECKMARK" if dist < 0.05 else "FORWARD",
                )
        col.prop(settings, "offsets", expand=True)
        col.operator("avatargo.capture", icon="REC")


class AVATARGO_PT_drive(_Sub, bpy.types.Panel):
    bl_label = "4. Drive"
    bl_idname = "AVATARGO_PT_drive"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.avatargo
        s = session()
        row = layout.row(align=True)
        row.prop(settings, "fingers")
        row.prop(settings, "overlay")
        layout.prop(settings, "controller")
        if s is None or s.phase != "ready":
            layout.label(text="Capture the offsets first (3. Walk-In-Avatar)", icon="INFO")
            return
        layout.operator("avatargo.drive", text="Pause" if s.driving else "Drive", icon="PAUSE" if s.driving else "PLAY")
        st = s.stats.summary()
        box = layout.box()
        box.label(text=f"Tick {st['tick_us_median']:.0f} us median, {st['tick_us_p99']:.0f} us p99")
        box.label(text=f"Rate {st['rate_hz']:.0f} Hz, {st['solved']} poses, {st['late']} late ticks")
        box.label(text=f"Samples {st['samples']}: {st['invalid']} invalid, {st['dropped']} dropped")
        if st["latency_ms_median"] == st["latency_ms_median"]:  # not NaN
            wrapped(box, context, f"Added latency {st['latency_ms_median']:.1f} ms median, "
                    f"{st['latency_ms_p99']:.1f} ms p99 ({s.source.kind})")
        d = STATE.driver
        if d is not None and d.check is not None:
            w = d.check["worst"]
            box.label(text=f"Blender's pose within {w['mm']:.2f} mm of the solve",
                      icon="ERROR" if w["mm"] > verify.WARN_MM else "CHECKMARK")
        held = s.held
        if held.any():
            wrapped(box, context, "Holding (tracking lost): " + ", ".join(r for r, h in zip(DEVICE_ROLES, held) if h),
                    "ERROR")


class AVATARGO_PT_record(_Sub, bpy.types.Panel):
    bl_label = "5. Record"
    bl_idname = "AVATARGO_PT_record"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.avatargo
        s = session()
        layout.prop(settings, "record_dir")
        if s is None:
            layout.label(text="Connect to record a take", icon="INFO")
            return
        rec = s.recorder
        if rec is None:
            layout.operator("avatargo.record", text="Record", icon="REC")
        else:
            layout.operator("avatargo.record", text="Stop Recording", icon="SNAP_FACE")
            wrapped(layout, context, f"{rec.rows} samples to {bpy.path.basename(rec.path)}", "FILE")
        d = STATE.driver
        if d is not None and d.takes:
            wrapped(layout, context, f"Takes: {', '.join(d.takes)}", "ACTION")


class AVATARGO_PT_calibration(_Sub, bpy.types.Panel):
    bl_label = "Calibration"
    bl_idname = "AVATARGO_PT_calibration"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        s = session()
        row = layout.row(align=True)
        row.operator("avatargo.calibration_save", icon="FILE_TICK")
        row.operator("avatargo.calibration_load", icon="FILEBROWSER")
        if s is not None and s.calib is not None:
            layout.label(text=f"{s.calib.mode} offsets, scale {s.calib.scale:.3f}")


class AVATARGO_PT_batch(_Sub, bpy.types.Panel):
    bl_label = "Recorded Tracker Log"
    bl_idname = "AVATARGO_PT_batch"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        self.layout.operator("avatargo.retarget_log", icon="ACTION")
        job = STATE.retarget_job
        if job is not None:
            self.layout.label(text=f"{job.progress()}; Esc cancels", icon="TIME")


PANELS = (
    AVATARGO_PT_main,
    AVATARGO_PT_avatar,
    AVATARGO_PT_devices,
    AVATARGO_PT_walkin,
    AVATARGO_PT_drive,
    AVATARGO_PT_record,
    AVATARGO_PT_calibration,
    AVATARGO_PT_batch,
)
