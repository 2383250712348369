"""The AvatarGo tab in the 3D viewport sidebar."""
from __future__ import annotations

import bpy


class AVATARGO_PT_main(bpy.types.Panel):
    bl_label = "AvatarGo"
    bl_idname = "AVATARGO_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "AvatarGo"

    def draw(self, context):
        layout = self.layout
        col = layout.column(align=True)
        col.label(text="Avatar", icon="ARMATURE_DATA")
        col.operator("avatargo.import_avatar", icon="IMPORT")
        ob = context.active_object
        if ob is not None and ob.type == "ARMATURE":
            col.label(text=f"{ob.name}: {len(ob.data.bones)} bones")
            if "avatargo_fingers" in ob:
                col.label(text=f"Finger bones: {ob['avatargo_fingers']}", icon="VIEW_PAN")
        else:
            col.label(text="Select or import an armature", icon="INFO")
        layout.separator()
        col = layout.column(align=True)
        col.label(text="Recorded tracker log", icon="FILE")
        col.operator("avatargo.retarget_log", icon="ACTION")
