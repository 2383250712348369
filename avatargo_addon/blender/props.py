"""The add-on's settings, saved with the .blend: one namespace per ID type (``Scene.avatargo``,
``Object.avatargo_roles``). The run-time state is :mod:`.runtime`'s."""
from __future__ import annotations

import contextlib
import json

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..core.fingers import CONTROLLERS
from ..core.live import TICK_RATE_RANGE
from ..core.vmc import VMC_PORT
from . import rigio
from .runtime import STATE, apply_overlay


def _update_fingers(self, context):
    d = STATE.driver
    if d is not None:
        d.session.set_fingers(self.fingers)


def _update_overlay(self, context):
    apply_overlay(context, self.overlay)


def _update_empties(self, context):
    d = STATE.driver
    if d is not None:
        d.show_empties = self.show_devices
        if not self.show_devices:
            d.remove_empties()


def _update_offsets(self, context):
    d = STATE.driver
    if d is not None:
        d.session.set_offsets(self.offsets)


#: the offsets modes (:data:`~avatargo_addon.core.calibration.OFFSET_MODES`) as the panel shows them
OFFSET_ITEMS = (
    ("exact", "Exact", "Measured at the walk-in (the paper's method)"),
    ("fixed", "Fixed", "Constant offsets (the paper's baseline)"),
)


def _update_bone(self, context):
    """A bone picked in the table is kept in the armature's ``avatargo_mapping`` too, a plain custom
    property: a Blender without the add-on (``retarget`` on the saved .blend, batch's workers)
    reads the bones picked from it (:func:`.rigio.mapping_overrides`)."""
    ob = self.id_data
    with contextlib.suppress(TypeError, ValueError):
        ob["avatargo_mapping"] = json.dumps(rigio.mapping_overrides(ob) or {})


class AvatarGoRole(bpy.types.PropertyGroup):
    role: StringProperty(name="Role")
    bone: StringProperty(name="Bone", description="The armature's bone for this role (empty: missing)",
                         update=_update_bone)
    required: BoolProperty(default=False)


class AvatarGoSettings(bpy.types.PropertyGroup):
    source: EnumProperty(name="Source", items=(
        ("STEAMVR", "SteamVR", "Live devices from a running SteamVR"),
        ("VMC", "VMC", "Device poses from a VMC sender (SlimeVR, VirtualMotionCapture) over UDP"),
        ("REPLAY", "Replay", "Play a recorded tracker log as if it were live")), default="STEAMVR")
    vmc_port: IntProperty(name="Port", default=VMC_PORT, min=1, max=65535, description="UDP port to listen on")
    vmc_host: StringProperty(name="Address", default="127.0.0.1",
                             description="Address to listen on (127.0.0.1: this computer only; 0.0.0.0: the network)")
    vmc_out: BoolProperty(name="Send VMC", default=False,
                          description="Send the driven avatar to a VMC receiver (VSeeFace, VRM4U, Unity...)")
    vmc_out_target: StringProperty(name="To", default="127.0.0.1:39540", description="HOST:PORT of the receiver")
    predict: BoolProperty(name="Predict", default=False,
                          description="Solve the newest sample's moment, extrapolating the devices behind it "
                          "(about 10 ms less latency, under a millimetre off on average)")
    filter_on: BoolProperty(name="Filter", default=False, description="One Euro jitter filter on every device")
    filter_min_cutoff: FloatProperty(name="Min cutoff", default=1.0, min=0.01, max=100.0, unit="NONE",
                                     description="Cutoff holding still (Hz): lower, less jitter")
    filter_beta: FloatProperty(name="Beta", default=5.0, min=0.0, max=1000.0,
                               description="How fast the cutoff rises with speed: higher, less lag")
    filter_d_cutoff: FloatProperty(name="D cutoff", default=1.0, min=0.01, max=100.0,
                                   description="Cutoff of the speed's own low-pass (Hz)")
    replay_path: StringProperty(name="Log", subtype="FILE_PATH", description="Tracker log (.csv) to replay")
    replay_loop: BoolProperty(name="Loop", default=False, description="Start the replay again at its end")
    replay_speed: FloatProperty(name="Speed", default=1.0, min=0.1, max=4.0, description="Replay speed (1: real time)")
    rate: FloatProperty(name="Rate", default=90.0, min=TICK_RATE_RANGE[0], max=TICK_RATE_RANGE[1], soft_max=240.0,
                        subtype="NONE", description="Ticks per second")
    countdown: IntProperty(
        name="Countdown", default=3, min=0, max=10, description="Seconds before a T-pose taken with the button"
    )
    offsets: EnumProperty(name="Offsets", items=OFFSET_ITEMS, default="exact", update=_update_offsets)
    fingers: BoolProperty(
        name="Fingers",
        default=True,
        update=_update_fingers,
        description="Close the hands on the controllers (rigs with finger bones)",
    )
    controller: EnumProperty(
        name="Controller",
        items=[("AUTO", "Automatic", "The source's controller model, else the HTC Vive wand")]
        + [(k, c.label, f"Hold a {c.label}") for k, c in CONTROLLERS.items()],
        default="AUTO",
    )
    scale: FloatProperty(
        name="Scale",
        default=0.0,
        min=0.0,
        max=20.0,
        description="Avatar scale (0: from the user's eye height at the T-pose)",
    )
    overlay: BoolProperty(
        name="Overlay",
        default=False,
        update=_update_overlay,
        description="Show the avatar semi-transparent over the device empties",
    )
    show_devices: BoolProperty(
        name="Device empties", default=True, update=_update_empties, description="Show every device as a labelled empty"
    )
    record_dir: StringProperty(
        name="Folder",
        subtype="DIR_PATH",
        default="",
        description="Where takes are recorded (empty: the add-on's user folder)",
    )


CLASSES = (AvatarGoRole, AvatarGoSettings)


def register() -> None:
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.avatargo = PointerProperty(type=AvatarGoSettings)
    bpy.types.Object.avatargo_roles = CollectionProperty(type=AvatarGoRole)


def unregister() -> None:
    for attr, owner in (("avatargo", bpy.types.Scene), ("avatargo_roles", bpy.types.Object)):
        if hasattr(owner, attr):
            delattr(owner, attr)
    for c in reversed(CLASSES):
        with contextlib.suppress(RuntimeError):  # already unregistered
            bpy.utils.unregister_class(c)
