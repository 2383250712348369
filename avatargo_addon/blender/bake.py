"""Baking: bulk F-curve writes into layered (slotted) actions, Blender 4.4+ and 5.x."""
from __future__ import annotations

import contextlib

import bpy
import numpy as np
from bpy_extras import anim_utils

from ..core import rotations as rq

LINEAR = 1  # enum value of 'LINEAR' in Keyframe.interpolation


def channelbag_for(action: bpy.types.Action, slot) -> object:
    ensure = getattr(anim_utils, "action_ensure_channelbag_for_slot", None)
    if ensure is not None:
        return ensure(action, slot)
    layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
    strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
    return strip.channelbag(slot, ensure=True)


def new_action(obj: bpy.types.Object, name: str) -> tuple[bpy.types.Action, object]:
    """A fresh action with one slot for ``obj``, assigned to it; returns (action, channelbag)."""
    action = bpy.data.actions.new(name)
    if obj.animation_data is None:
        obj.animation_data_create()
    obj.animation_data.action = action
    slot = obj.animation_data.action_slot
    if slot is None:
        slot = action.slots.new(id_type="OBJECT", name=obj.name)
        obj.animation_data.action_slot = slot
    return action, channelbag_for(action, slot)


def kept_keys(values: np.ndarray) -> np.ndarray:
    """Which keys of one channel (F,) to write: all but those inside a run of equal values (as
    stored, float32). With linear interpolation the curve is the same at every frame: a run is
    held between its first and last key. A finger that does not move, a bone the solve leaves
    still, costs two keys instead of one per frame."""
    v = np.asarray(values, dtype=np.float32)
    keep = np.ones(v.shape[0], dtype=bool)
    if v.shape[0] > 2:
        same = v[1:] == v[:-1]
        keep[1:-1] = ~(same[:-1] & same[1:])
    return keep


def fcurves(action: bpy.types.Action):
    """Every F-curve of ``action``, over all its layers, strips and channel bags."""
    return (fc for layer in action.layers for strip in layer.strips for bag in strip.channelbags for fc in bag.fcurves)


def point_count(action: bpy.types.Action) -> int:
    """How many keyframes or samples ``action`` holds."""
    return sum(len(fc.keyframe_points) + len(fc.sampled_points) for fc in fcurves(action))


@contextlib.contextmanager
def shifted(action: bpy.types.Action, frames: float):
    """Every key and sample point of ``action`` moved by ``frames`` (bulk writes), and back after."""
    def move(d: float) -> None:
        for fc in fcurves(action):
            for points, props in ((fc.keyframe_points, ("co", "handle_left", "handle_right")),
                                  (fc.sampled_points, ("co",))):
                for prop in props if len(points) else ():
                    buf = np.empty(2 * len(points), dtype=np.float32)
                    points.foreach_get(prop, buf)
                    buf[0::2] += d
                    points.foreach_set(prop, buf)
            fc.update()

    move(frames)
    try:
        yield
    finally:
        move(-frames)


def write_curves(bag, frames: np.ndarray, channels: list[tuple[str, int, str, np.ndarray]],
                 sampled: bool = False) -> None:
    """Bulk-fill F-curves: ``channels`` = [(data_path, index, group, values (F,))] at whole
    ``frames`` (F,), linear interpolation, the keys inside runs of equal values left out
    (:func:`kept_keys`). With ``sampled`` (``frames`` must then be consecutive), each curve is
    instead Blender's baked form, one sample point per frame (as FCurve.convert_to_samples, the
    Graph Editor's *Keys to Samples*, makes them): the same values at every frame (samples
    interpolate linearly between frames, as the keys do) in a sixth of the memory (11 bytes a
    point, 70 a key) and about a quarter of the file."""
    groups: dict[str, object] = {}
    for path, index, group, values in channels:
        try:
            fc = bag.fcurves.new(path, index=index, group_name=group)
        except TypeError:  # Blender 4.5: no group_name here; attach the group by hand
            fc = bag.fcurves.new(path, index=index)
            if group not in groups:
                groups[group] = bag.groups.get(group) or bag.groups.new(group)
            fc.group = groups[group]
        if sampled:
            # Blender makes sample points only by sampling keys: two keys sampled at every frame
            # give the points, then one bulk write sets their values (five times faster than
            # sampling a key on every frame)
            fc.keyframe_points.add(2)
            fc.keyframe_points.foreach_set("co", (float(frames[0]), 0.0, float(frames[-1]), 0.0))
            fc.convert_to_samples(int(frames[0]), int(frames[-1]) + 1)
            co = np.empty(2 * frames.shape[0], dtype=np.float32)
            co[0::2] = frames
            co[1::2] = values
            fc.sampled_points.foreach_set("co", co)
            continue
        keep = kept_keys(values)
        n = int(keep.sum())
        co = np.empty(2 * n, dtype=np.float32)
        co[0::2] = frames[keep]
        co[1::2] = np.asarray(values)[keep]
        fc.keyframe_points.add(n)
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", np.full(n, LINEAR, dtype=np.int32))
        fc.update()


def bake_armature(obj: bpy.types.Object, bones: list[int], rot: np.ndarray, root: int, root_loc: np.ndarray,
                  name: str, start: int = 1, sampled: bool = False) -> bpy.types.Action:
    """Key quaternion channels for ``bones`` (rot (F, K, 4), in ``bones`` order) and the location of
    ``root`` (F, 3).

    Quaternions are made sign-continuous first; curves are grouped per bone; ``start`` is the first
    frame; ``sampled``: sample points instead of keys (:func:`write_curves`).
    """
    F = rot.shape[0]
    frames = np.arange(start, start + F, dtype=np.float64)
    names = [b.name for b in obj.data.bones]
    for b in bones:
        pb = obj.pose.bones[names[b]]
        pb.rotation_mode = "QUATERNION"
    action, bag = new_action(obj, name)
    chans = []
    for k, b in enumerate(bones):
        q = rq.qcontinuous(rot[:, k], axis=0)
        path = f'pose.bones["{_esc(names[b])}"].rotation_quaternion'
        chans += [(path, i, names[b], q[:, i]) for i in range(4)]
    path = f'pose.bones["{_esc(names[root])}"].location'
    chans += [(path, i, names[root], root_loc[:, i]) for i in range(3)]
    write_curves(bag, frames, chans, sampled)
    return action


def bake_object(obj: bpy.types.Object, p: np.ndarray, q: np.ndarray, name: str,
                sampled: bool = False) -> bpy.types.Action:
    """Key an object's location (F, 3) and quaternion rotation (F, 4) (``sampled``: see :func:`write_curves`)."""
    obj.rotation_mode = "QUATERNION"
    F = p.shape[0]
    frames = np.arange(1, F + 1, dtype=np.float64)
    action, bag = new_action(obj, name)
    q = rq.qcontinuous(q, axis=0)
    chans = [("location", i, "Object Transforms", p[:, i]) for i in range(3)]
    chans += [("rotation_quaternion", i, "Object Transforms", q[:, i]) for i in range(4)]
    write_curves(bag, frames, chans, sampled)
    return action


def rekey_bones(obj: bpy.types.Object, bones: list[str], frames: np.ndarray, loc: np.ndarray,
                quat: np.ndarray) -> None:
    """Replace the location and rotation channels of ``bones`` in ``obj``'s action (whatever their
    rotation mode) by keys of ``loc`` (F, n, 3) and quaternions ``quat`` (F, n, 4) at ``frames``
    (F,), made sign-continuous; the bones' rotation mode becomes quaternions."""
    ad = obj.animation_data
    bag = channelbag_for(ad.action, ad.action_slot)
    chans = []
    for k, name in enumerate(bones):
        stem = f'pose.bones["{_esc(name)}"].'
        for fc in [fc for fc in bag.fcurves if fc.data_path.startswith(stem) and fc.data_path[len(stem):] in
                   ("location", "rotation_quaternion", "rotation_euler", "rotation_axis_angle")]:
            bag.fcurves.remove(fc)
        obj.pose.bones[name].rotation_mode = "QUATERNION"
        q = rq.qcontinuous(quat[:, k], axis=0)
        chans += [(stem + "location", i, name, loc[:, k, i]) for i in range(3)]
        chans += [(stem + "rotation_quaternion", i, name, q[:, i]) for i in range(4)]
    write_curves(bag, frames, chans)


def _esc(name: str) -> str:
    return name.replace("\\", "\\\\").replace('"', '\\"')


def keep_in_nla(arm: bpy.types.Object, action: bpy.types.Action) -> None:
    """Keep ``action`` as a muted NLA track of ``arm`` (an earlier take, the rig's own animation)."""
    ad = arm.animation_data_create() if arm.animation_data is None else arm.animation_data
    for tr in ad.nla_tracks:
        if any(st.action == action for st in tr.strips):
            tr.mute = True
            return
    tr = ad.nla_tracks.new()
    tr.name = action.name
    strip = tr.strips.new(action.name, int(action.frame_range[0]), action)
    slot = getattr(strip, "action_slot", None)
    if slot is None and hasattr(strip, "action_slot") and len(action.slots):
        strip.action_slot = action.slots[0]
    tr.mute = True


def set_animation_aside(arm: bpy.types.Object) -> dict:
    """Before baking onto a rig that is animated already: its active action goes to a muted NLA
    track and its NLA tracks are muted, all kept (they would move the bones the bake drives).
    Shape-key and other objects' animation is left alone. Returns what was done, for the report."""
    ad = arm.animation_data
    out: dict = {"kept_action": None, "muted_nla_tracks": []}
    if ad is None:
        return out
    if ad.action is not None:
        out["kept_action"] = ad.action.name
        keep_in_nla(arm, ad.action)
        ad.action = None
    for tr in ad.nla_tracks:
        if not tr.mute:
            tr.mute = True
            out["muted_nla_tracks"].append(tr.name)
    return out
