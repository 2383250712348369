"""Batch retargeting in Blender: rig + tracker log -> calibrated, baked animation (.blend/.fbx/.bvh).

The Blender half of :mod:`avatargo_addon.core.batch`: import the rig with Blender's importers, bake
the solved frames with bulk F-curve writes, add the device empties and the held controllers, write
the output through a temporary file. The same calibration and per-frame solve as the live add-on,
vectorised over all frames.
"""
from __future__ import annotations

import contextlib
import json
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import bpy
import numpy as np
from mathutils import Matrix, Quaternion, Vector

from ..core.batch import Options, Solved, load_inputs, make_report, solve_log
from ..core.calibration import Calibration
from ..core.devices import DEVICE_ROLES
from ..core.errors import AvatarGoError, OutputError, counted
from ..core.files import check_not_overwriting, check_rig_first, tmp_beside, write_json_atomic
from ..core.skeleton import Rig
from ..core.solve import Pose, SolverSetup
from . import bake, rigio, verify
from .meshes import capsule, material


@dataclass
class Result:
    report: dict
    rig: Rig
    setup: SolverSetup
    pose: Pose
    armature: bpy.types.Object
    times: np.ndarray
    dev_p: np.ndarray
    dev_q: np.ndarray
    timings: dict = field(default_factory=dict)


def run(rig_path: str | None, log_path: str, out_path: str | None, opts: Options, armature=None,
        rig_name: str | None = None) -> Result:
    """The whole retarget. Writes nothing until everything has been solved; OUT is written to a
    temporary file and renamed, so a failure never leaves a partial OUT.

    With ``armature`` (the add-on's case) that object in the current scene is retargeted instead of
    importing ``rig_path`` into an empty scene."""
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    # (a report may replace the one whose calibration it reuses: that file is read first, whole)
    check_not_overwriting({"the output (-o)": out_path, "the report": opts.report},
                          {"the rig": rig_path, "the log": log_path, "the bone map": opts.bone_map})
    if armature is None and rig_path is not None:
        check_rig_first(rig_path, [log_path], "avatargo retarget RIG LOG -o OUT")
    inputs = load_inputs(log_path, out_path, opts, timings)
    t = time.perf_counter()
    if armature is None:
        assert rig_path is not None
        rigio.reset_scene()
        arm = rigio.import_rig(rig_path, opts.armature)
        rig_name = os.path.basename(rig_path)
        note = rigio.armature_note(arm, opts.armature)
        if note:
            opts.say(f"rig {rig_name}: {note}")
    else:
        arm = armature
        rig_name = rig_name or arm.name
    rigio.check_editable(arm)
    kept = rigio.mapping_overrides(arm)
    if inputs.overrides is None and kept:  # the panel's bone table (a .blend saved from the panel), as the live
        inputs.overrides, inputs.overrides_from = kept, rigio.TABLE  # session and the panel's Job use it
    rig = rigio.read_rig(arm, name=rig_name)
    timings["import_rig_s"] = time.perf_counter() - t
    sv = solve_log(inputs, rig, opts, timings)
    out_ext = inputs.out_ext
    del inputs  # the log's samples (an hour's: a third of a gigabyte) are not needed past the solve
    return bake_solved(arm, sv, log_path, out_path, out_ext, opts, timings, t_all)


class Job:
    """The panel's retarget, with Blender left free: the rig is read here (nothing changes), the
    log is read and solved on a worker thread (Blender-free code), and :meth:`finish`, on Blender's
    thread, bakes it: the same steps as :func:`run`."""

    def __init__(self, arm: bpy.types.Object, log_path: str, opts: Options):
        self.arm_name = arm.name
        self.log_path = log_path
        self.opts = opts
        self.timings: dict[str, float] = {}
        self.t_all = time.perf_counter()
        rigio.check_editable(arm)
        self.rig = rigio.read_rig(arm)
        self.placed = np.array(arm.matrix_world)  # the solve is for the armature where it stands
        self.overrides = rigio.mapping_overrides(arm)  # the panel's bone table, as the live session uses it
        self.timings["import_rig_s"] = time.perf_counter() - self.t_all
        self.stage = "reading the log"
        self._solved: tuple[Solved, str | None, dict] | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="AvatarGo retarget", daemon=True)

    def start(self) -> Job:
        self._thread.start()
        return self

    def _work(self) -> None:
        try:
            inputs = load_inputs(self.log_path, None, self.opts, self.timings)
            if inputs.overrides is None:
                inputs.overrides, inputs.overrides_from = self.overrides, rigio.TABLE
            self.stage = f"solving {inputs.log.t1 - inputs.log.t0:.0f} s of tracking"
            sv = solve_log(inputs, self.rig, self.opts, self.timings)
            self.stage = "measuring the solve"
            self._solved = (sv, inputs.out_ext, make_report(sv, self.log_path, self.opts))
        except BaseException as exc:  # noqa: BLE001 - handed to Blender's thread by finish()
            self._error = exc

    def done(self) -> bool:
        return not self._thread.is_alive()

    def progress(self) -> str:
        """What the job is doing, for the status bar and the panel."""
        return f"{self.stage} ({os.path.basename(self.log_path)}), {time.perf_counter() - self.t_all:.0f} s"

    def wait(self) -> Job:
        self._thread.join()
        return self

    def finish(self) -> Result:
        """Bake the solved log onto the armature (on Blender's thread, once :meth:`done`). Raises what
        the worker raised, or when the armature was deleted or its bones changed meanwhile; the
        armature is then left as it was."""
        if self._error is not None:
            raise self._error
        assert self._solved is not None, "finish() before the job is done"
        arm = bpy.data.objects.get(self.arm_name)
        if arm is None or arm.type != "ARMATURE":
            raise AvatarGoError(f"{self.arm_name}: the armature was deleted or renamed while the log was solved; "
                                "nothing was baked")
        if [b.name for b in arm.data.bones] != self.rig.names:
            raise AvatarGoError(f"{self.arm_name}: its bones changed while the log was solved; nothing was baked")
        bpy.context.view_layer.update()
        if not np.allclose(np.array(arm.matrix_world), self.placed, atol=1e-6):
            raise AvatarGoError(f"{self.arm_name}: it was moved, turned or scaled while the log was solved; nothing "
                                "was baked (retarget it again where it stands)")
        sv, out_ext, report = self._solved
        return bake_solved(arm, sv, self.log_path, None, out_ext, self.opts, self.timings, self.t_all, report)


def bake_solved(arm, sv: Solved, log_path: str, out_path: str | None, out_ext: str | None, opts: Options,
                timings: dict[str, float], t_all: float, report: dict | None = None) -> Result:
    """:func:`run`'s Blender half: the solve is done, and only now is the armature changed (a log or a
    mapping that fails leaves the user's rig as it was). Bakes, checks in Blender, writes OUT.
    ``report``: the solve's :func:`make_report`, when it was made already (off Blender's thread).
    All in Object Mode (Blender evaluates no pose in Edit Mode); the user's mode comes back after."""
    with rigio.object_mode():
        return _bake_solved(arm, sv, log_path, out_path, out_ext, opts, timings, t_all, report)


def _bake_solved(arm, sv: Solved, log_path: str, out_path: str | None, out_ext: str | None, opts: Options,
                 timings: dict[str, float], t_all: float, report: dict | None) -> Result:
    rig, rig_name = sv.rig, sv.rig.name
    F = sv.times.shape[0]
    changes: dict = bake.set_animation_aside(arm)
    changes["applied_scale"] = rigio.apply_object_scale(arm)
    if out_ext == ".blend" and out_path is not None:
        changes["earlier_take"] = set_earlier_take_aside(arm)
    t = time.perf_counter()
    scene = bpy.context.scene
    if opts.own_scene:
        scene.render.fps = round(opts.fps)
        scene.render.fps_base = scene.render.fps / opts.fps
        scene.frame_start, scene.frame_end = 1, F
    changes.update(rigio.take_over(arm, rig, sv.setup.out_bones))
    arm.matrix_world = Matrix.Diagonal((sv.calib.scale,) * 3 + (1.0,)) @ arm.matrix_world
    sampled = opts.sampled(F)
    if sampled:
        opts.say(f"baking sample points, not keys ({F:,} frames; --curves keys for keys)")
    start = 1 if opts.own_scene else scene.frame_start  # the user's scene: from its start, as the live takes
    action = bake.bake_armature(arm, list(sv.setup.out_bones), sv.rot, sv.setup.loc_bone, sv.loc,
                                name=f"AvatarGo {os.path.basename(log_path)}", start=start, sampled=sampled)
    keys = {"armature": bake.point_count(action)}
    _tag(arm, sv, log_path)
    timings["bake_s"] = time.perf_counter() - t
    timings["bake_frames_per_s"] = F / max(timings["bake_s"], 1e-9)

    report = make_report(sv, log_path, opts) if report is None else report
    report["first_frame"] = start
    report["rig_changes"] = changes
    for line in describe_changes(changes):
        opts.say(f"rig {rig_name}: {line}")
    t = time.perf_counter()
    capture_frame = round((sv.calib.t_capture - float(sv.times[0])) * opts.fps) + 1
    report["blender_check"] = check = verify.check_bake(arm, rig, sv.pose, capture_frame, start)
    timings["blender_check_s"] = time.perf_counter() - t
    warn = verify.warning(check)
    if warn:
        report["warnings"].append(warn)
        opts.warn(warn)
    if out_ext is not None and out_path is not None:
        t = time.perf_counter()
        if out_ext == ".blend":
            empties = add_device_empties(sv.calib, sv.dev_p, sv.dev_q, sampled)
            if "armature_moves" in check:  # the room rides with the armature: so do its devices
                room = Matrix(sv.setup.out_matrix.tolist()).inverted()
                for e in empties:
                    e.parent, e.matrix_parent_inverse = arm, room
            keys["device_empties"] = sum(bake.point_count(e.animation_data.action) for e in empties)
            if sv.setup.grip is not None:
                add_held_controllers(arm, rig, sv.setup)
        write_output(out_path, out_ext, arm, F)
        timings["write_s"] = time.perf_counter() - t
        opts.say(f"wrote {out_path}")
    report["curves"] = "samples" if sampled else "keys"
    report["keyframes"] = keys  # keys (runs of equal values keep only their ends: bake.kept_keys) or samples
    timings["total_s"] = time.perf_counter() - t_all
    report["timings"] = {k: round(v, 4) for k, v in timings.items()}
    if opts.report:
        write_json_atomic(opts.report, report)
        opts.say(f"wrote {opts.report}")
    return Result(report=report, rig=rig, setup=sv.setup, pose=sv.pose, armature=arm, times=sv.times, dev_p=sv.dev_p,
                  dev_q=sv.dev_q, timings=timings)


#: muted constraints or drivers listed one by one on stderr and in the panel; more are summed up
LISTED_CHANGES = 6


def _muted_line(noun: str, items: list[dict], label, kind=None) -> str:
    """``"muted N <noun>s that would override the pose: ..."``: each item's ``label`` when they are
    few; else their kinds (``kind``) and the bones, the first :data:`LISTED_CHANGES` named."""
    what = f"muted {counted(len(items), noun)} that would override the pose"
    if len(items) <= LISTED_CHANGES:
        return f"{what}: " + ", ".join(label(i) for i in items)
    # a generated control rig (Rigify: about a hundred): the kinds and the bones, the rest in the report
    if kind is not None:
        what += f" ({', '.join(f'{n} {k}' for k, n in Counter(kind(i) for i in items).most_common())})"
    bones = list(dict.fromkeys(i["bone"] for i in items))
    more = len(bones) - LISTED_CHANGES
    return (f"{what} on {counted(len(bones), 'bone')}: {', '.join(bones[:LISTED_CHANGES])}"
            + (f" and {more} more (each in the report's rig_changes)" if more > 0 else ""))


def describe_changes(changes: dict) -> list[str]:
    """One line per change :func:`run` made on the rig (its report's ``rig_changes``), for stderr and
    the panel alike."""
    out = []
    muted = changes.get("muted_constraints") or []
    if muted:
        out.append(_muted_line("constraint", muted, lambda m: f"{m['bone']}: {m['constraint']} ({m['type']})",
                               lambda m: m["constraint"]))
    drivers = changes.get("muted_drivers") or []
    if drivers:
        out.append(_muted_line("driver", drivers, lambda d: f"{d['bone']} {d['channel']}"))
    if changes.get("pose_position"):
        out.append("the armature showed its rest position: set to Pose Position")
    if changes.get("kept_action"):
        out.append(f"kept its action '{changes['kept_action']}' in a muted NLA track")
    if changes.get("muted_nla_tracks"):
        out.append(f"muted its NLA tracks {', '.join(changes['muted_nla_tracks'])} (kept)")
    if changes.get("applied_scale"):
        out.append(changes["applied_scale"])
    if changes.get("earlier_take"):
        out.append(f"set aside an earlier take's {len(changes['earlier_take'])} device empties and held controllers "
                   f"(hidden, renamed '...{EARLIER}', kept)")
    return out


def _tag(arm, sv: Solved, log_path: str) -> None:
    """What the armature keeps of the run: the calibration, the log's name, the mapping, the grip."""
    arm["avatargo_calibration"] = sv.calib.dumps()
    arm["avatargo_log"] = os.path.basename(log_path)
    arm["avatargo_mapping"] = json.dumps(sv.hmap.as_names())
    if sv.setup.grip is not None:
        g = sv.setup.grip
        arm["avatargo_grip"] = json.dumps(
            {
                "controller": g.ctrl.name,
                "frame": "hand bone (world metres, bone axes)",
                "hands": {
                    side: {
                        "bone": sv.rig.names[int(g.hands.hand_bones[h])],
                        "position": g.ctrl_pos[h].round(6).tolist(),
                        "rotation": g.ctrl_rot[h].round(8).tolist(),
                    }
                    for h, side in enumerate(g.hands.sides)
                },
            }
        )


#: what an earlier take's objects are renamed with when they are set aside
EARLIER = " (earlier take)"


def _tool_objects(arm) -> list:
    """What this tool added to a scene that is not the rig: device empties (a take's or a live
    session's) and the controllers held on ``arm``'s hands."""
    return [o for o in bpy.data.objects if o.get("avatargo_device") is not None
            or (o.get("avatargo_held") and o.parent == arm)]


def set_earlier_take_aside(arm) -> list[str]:
    """A rig file that is a take this tool wrote (or a saved live session) already holds device
    empties and controllers on the hands: they would stand beside the new take's, the old
    controllers riding on the new hands. They are hidden (viewport and render) and renamed
    ``... (earlier take)``, with their collections, not deleted. Returns their names as they were."""
    names = []
    for o in _tool_objects(arm):
        names.append(o.name)
        for it in [o] + [c for c in o.users_collection if c.name.startswith("AvatarGo")]:
            it.hide_viewport = it.hide_render = True
            if not it.name.endswith(EARLIER):  # names are at most 63 characters
                it.name = it.name[: 63 - len(EARLIER)] + EARLIER
    return names


def add_device_empties(calib: Calibration, P: np.ndarray, Q: np.ndarray, sampled: bool = False) -> list:
    """Six animated empties showing the devices (the paper's view of the tracking devices);
    ``sampled``: sample points instead of keys (:func:`.bake.write_curves`)."""
    coll = bpy.data.collections.new("AvatarGo Devices")
    bpy.context.scene.collection.children.link(coll)
    out = []
    for k, r in enumerate(DEVICE_ROLES):
        dev = calib.roles[r]
        e = bpy.data.objects.new(f"AG {r} ({dev})", None)
        e.empty_display_type = "ARROWS"
        e.empty_display_size = 0.1
        e["avatargo_device"] = dev
        e["avatargo_role"] = r
        coll.objects.link(e)
        bake.bake_object(e, P[:, k], Q[:, k], name=f"AvatarGo device {r}", sampled=sampled)
        out.append(e)
    return out


def add_held_controllers(arm, rig: Rig, setup: SolverSetup) -> list:
    """The controllers the fingers hold, as capsule meshes parented to the hand bones (the paper's
    virtual controller, attached to the hand), so the avatar is seen holding them in any frame."""
    grip = setup.grip
    mat = material("AvatarGo held controller", (0.08, 0.08, 0.09, 1.0))
    scene = bpy.context.scene
    frame = scene.frame_current
    scene.frame_set(scene.frame_start)
    out = []
    for h, side in enumerate(grip.hands.sides):
        bone = rig.names[int(grip.hands.hand_bones[h])]
        pb = arm.pose.bones[bone]
        loc, rot, _ = (arm.matrix_world @ pb.matrix).decompose()
        want = Matrix.LocRotScale(
            loc + rot @ Vector(grip.ctrl_pos[h].tolist()), rot @ Quaternion(grip.ctrl_rot[h].tolist()), None
        )
        ob = capsule(grip.ctrl, f"AG {side} controller (held)", mat)
        ob["avatargo_held"] = side
        ob.parent = arm
        ob.parent_type = "BONE"
        ob.parent_bone = bone
        # a bone parent's space sits at the bone's tail
        parent = arm.matrix_world @ pb.matrix @ Matrix.Translation((0.0, pb.bone.length, 0.0))
        ob.matrix_parent_inverse = Matrix.Identity(4)
        ob.matrix_basis = parent.inverted() @ want
        out.append(ob)
    scene.frame_set(frame)
    return out


def write_output(path: str, ext: str, arm, frames: int) -> None:
    tmp = tmp_beside(path, ext)
    try:
        with rigio.quiet():
            if ext == ".blend":
                bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True, check_existing=False)
            else:
                for o in bpy.context.view_layer.objects:
                    o.select_set(False)
                arm.select_set(True)
                tools = _tool_objects(arm)  # an earlier take's held controllers are not the rig's
                for o in bpy.data.objects:
                    if o.type == "MESH" and o not in tools and (
                        o.parent == arm or any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers)
                    ):
                        o.select_set(True)
                bpy.context.view_layer.objects.active = arm
                res = {".fbx": export_fbx, ".bvh": export_bvh, ".glb": export_glb}[ext](arm, tmp, frames)
                if "FINISHED" not in res:
                    raise OutputError(f"{path}: Blender's exporter failed")
        if not os.path.isfile(tmp):
            raise OutputError(f"{path}: Blender wrote nothing")
        os.replace(tmp, path)
    finally:
        for leftover in (tmp, tmp + "1"):
            if os.path.exists(leftover):
                os.unlink(leftover)


def export_fbx(arm, path: str, frames: int) -> set:
    """Blender's FBX exporter on the selected armature and its meshes, the take starting at FBX time
    0 as FBX takes do. Blender's exporter writes a scene frame ``f`` at ``f / fps`` and its importer
    (like other tools') reads time 0 as the first frame, so frame 1 came back as frame 2: the keys
    are moved back by the scene's first frame while it writes (and put back), and so are the actions
    of the objects that move it (:func:`_movers`: the file carries that motion)."""
    scene = bpy.context.scene
    first = scene.frame_start
    keep = (scene.frame_start, scene.frame_end)
    actions = [arm.animation_data.action]
    for o in _movers(arm):
        act = o.animation_data.action if o.animation_data is not None else None
        if act is not None and act not in actions:
            actions.append(act)
    with contextlib.ExitStack() as stack:
        for act in actions:
            stack.enter_context(bake.shifted(act, -first))
        scene.frame_start, scene.frame_end = 0, frames - 1
        try:
            return bpy.ops.export_scene.fbx(
                filepath=path,
                use_selection=True,
                object_types={"ARMATURE", "MESH"},
                add_leaf_bones=False,
                bake_anim=True,
                bake_anim_use_all_actions=False,
                bake_anim_use_nla_strips=False,
                bake_anim_force_startend_keying=True,
                bake_anim_simplify_factor=0.0,
            )
        finally:
            scene.frame_start, scene.frame_end = keep


def export_glb(arm, path: str, frames: int) -> set:
    """Blender's glTF exporter on the selected armature and its meshes, one binary file (``.glb``):
    the scene as Blender evaluates it over the take, sampled at every frame (a parent's or a
    constraint's motion of the armature baked in), the take starting at glTF time 0 (the exporter
    writes a frame ``f`` at ``f / fps``: frame 1 came at one frame's time)."""
    scene = bpy.context.scene
    keep = (scene.frame_start, scene.frame_end)
    scene.frame_start, scene.frame_end = 1, frames
    try:
        return bpy.ops.export_scene.gltf(
            filepath=path,
            export_format="GLB",
            use_selection=True,
            export_animations=True,
            export_animation_mode="SCENE",
            export_bake_animation=True,
            export_frame_range=True,
            export_force_sampling=True,
            export_anim_slide_to_zero=True,
            export_apply=False,
        )
    finally:
        scene.frame_start, scene.frame_end = keep


def _movers(arm) -> list:
    """The objects whose animation can move ``arm`` in the world: its parents, the targets of its
    and their object constraints, and theirs in turn."""
    seen: list = []
    todo = [arm]
    while todo:
        o = todo.pop()
        near = [o.parent] + [getattr(c, "target", None) for c in o.constraints]
        near += [t.target for c in o.constraints for t in getattr(c, "targets", ())]
        for n in near:
            if n is not None and n is not arm and n not in seen:
                seen.append(n)
                todo.append(n)
    return seen


def export_bvh(arm, path: str, frames: int) -> set:
    """Blender's BVH exporter on ``arm``, as the world shows it. The exporter writes the armature's
    own space (Blender's, Z up) and drops the object's transform, but a BVH file is Y up: Blender's
    importer and other tools read it so (CMU's and Biovision's are), and the take came back lying on
    its back, at the rig's size and at the origin. So a copy is exported, placed and turned as the
    object stands in the world (a parent's transform too) and by Blender's importer's axis
    conversion (its defaults, inverted: forward -Z, up Y) with *Apply Location and Rotation*, at the
    object's (even) scale; the rest pose and the keys are shared, and the copy is removed. A file
    has no parent: what moves the armature over the take (a moving parent, an object constraint) is
    folded into the copy's keys (:func:`_world_in_the_keys`)."""
    from bpy_extras.io_utils import axis_conversion  # noqa: PLC0415 - Blender's own, loaded with bpy

    to_file = axis_conversion(from_forward="-Z", from_up="Y").to_4x4().inverted()
    scene = bpy.context.scene
    keep = scene.frame_current
    scene.frame_set(scene.frame_start)  # an armature a parent moves: where it stands as the take starts
    start = arm.matrix_world.copy()
    loc, rot, scale = start.decompose()  # the world's, with a parent's
    world = _world_over_the_take(arm, frames)
    scene.frame_set(keep)
    view = bpy.context.view_layer
    active = view.objects.active
    with rigio.twin_of(arm) as twin, _own_action(twin) if world is not None else contextlib.nullcontext():
        try:
            twin.parent = None
            twin.constraints.clear()
            # the exporter scales what it writes by global_scale: the place goes in before that scale
            placed = to_file @ Matrix.Translation(loc / scale[0]) @ rot.to_matrix().to_4x4()
            twin.matrix_world = placed
            view.update()
            for o in view.objects:
                o.select_set(False)
            twin.select_set(True)
            view.objects.active = twin
            bpy.ops.object.transform_apply(location=True, rotation=True, scale=False)
            if world is not None:
                _world_in_the_keys(arm, twin, placed, start, *world)
            return bpy.ops.export_anim.bvh(filepath=path, frame_start=1, frame_end=frames, rotate_mode="NATIVE",
                                           global_scale=float(scale[0]))
        finally:
            view.objects.active = active


def _may_move(arm) -> bool:
    """Whether something may move ``arm`` in the world over the take: an animated or constrained
    parent or constraint target (:func:`_movers`), an object constraint, its own object channels or
    drivers (not its bones')."""
    if any(o.animation_data is not None or len(o.constraints) for o in _movers(arm)):
        return True
    ad = arm.animation_data
    if len(arm.constraints) or ad is None:
        return bool(len(arm.constraints))
    own = [fc for fc in ad.drivers if not fc.mute and not fc.data_path.startswith("pose.")]
    if ad.action is not None:
        own += [fc for fc in bake.fcurves(ad.action) if not fc.data_path.startswith("pose.")]
    return bool(own)


def _world_over_the_take(arm, frames: int) -> tuple[list, list[str], list, list] | None:
    """What a BVH copy of ``arm`` must carry in its keys, evaluated at frames 1..``frames``: the
    armature's world matrix, and the pose (armature space) and basis of the bones it does not carry
    there by itself: its root bones (a root whose location is not local moves in the armature's
    axes, which the copy's turn changes) and, when the armature moves, the bones that inherit no
    rotation. None when there are none (the common case: nothing is evaluated)."""
    bones = arm.data.bones
    moving = _may_move(arm)
    roots = [b.name for b in bones if b.parent is None]
    if not moving and all(bones[n].use_local_location for n in roots):
        return None
    names = roots + ([b.name for b in bones if b.parent is not None and not b.use_inherit_rotation] if moving else [])
    pbs = [arm.pose.bones[n] for n in names]
    scene = bpy.context.scene
    worlds, poses, bases = [], [], []
    for f in range(1, frames + 1):
        scene.frame_set(f)
        worlds.append(arm.matrix_world.copy())
        poses.append([pb.matrix.copy() for pb in pbs])
        bases.append([pb.matrix_basis.copy() for pb in pbs])
    return worlds, names, poses, bases


@contextlib.contextmanager
def _own_action(obj):
    """``obj`` (a copy sharing its original's action) keys a copy of that action, removed after."""
    ad = obj.animation_data
    shared, slot = ad.action, ad.action_slot
    own = shared.copy()
    ad.action = own
    if ad.action_slot is None and len(own.slots):
        ad.action_slot = own.slots.get(slot.identifier) if slot is not None else None
        if ad.action_slot is None:
            ad.action_slot = own.slots[0]
    try:
        yield own
    finally:
        ad.action = shared
        bpy.data.actions.remove(own)


def _world_in_the_keys(arm, twin, placed: Matrix, start: Matrix, worlds: list, names: list[str], poses: list,
                       bases: list) -> None:
    """Key into ``twin`` (``arm``'s copy, ``placed`` where the file has it and applied) what the
    world did to ``arm`` over the take (:func:`_world_over_the_take`), so that it stands in the
    file's space as ``arm`` stood in the world at every frame. The armature's motion since the
    take's start (its world matrix ``start`` there) is ``start^-1 world(f)`` (the scale it had at
    the start left out: a BVH file scales nothing); a root bone's pose in the copy is then
    ``placed motion(f) pose(f)``, made a basis by
    Blender (``convert_space``, which knows the bone's flags); a bone that inherits no rotation
    turns by the motion's rotation in its own rest frame."""
    start_inv = start.inverted()
    motions = []
    for w in worlds:
        t, r, _ = (start_inv @ w).decompose()
        motions.append(Matrix.Translation(t) @ r.to_matrix().to_4x4())
    frames = np.arange(1, len(worlds) + 1, dtype=np.float64)
    loc = np.empty((len(worlds), len(names), 3))
    quat = np.empty((len(worlds), len(names), 4))
    tpbs = [twin.pose.bones[n] for n in names]
    rests = [arm.data.bones[n].matrix_local.to_quaternion() for n in names]
    for f, m in enumerate(motions):
        turn = m.to_quaternion()
        for k, tpb in enumerate(tpbs):
            if tpb.parent is None:
                basis = twin.convert_space(pose_bone=tpb, matrix=placed @ m @ poses[f][k], from_space="POSE",
                                           to_space="LOCAL")
            else:
                conj = (rests[k].inverted() @ turn @ rests[k]).to_matrix().to_4x4()
                basis = conj @ bases[f][k]
            t, q, _ = basis.decompose()
            loc[f, k], quat[f, k] = t, q
    bake.rekey_bones(twin, names, frames, loc, quat)


def joint_world_positions(arm, bone_names: list[str], frames: list[int]) -> np.ndarray:
    """Evaluated world positions of bone heads at ``frames`` (for measuring; uses frame_set)."""
    scene = bpy.context.scene
    out = np.empty((len(frames), len(bone_names), 3))
    mw = None
    for k, f in enumerate(frames):
        scene.frame_set(f)
        mw = np.array(arm.matrix_world)
        for j, n in enumerate(bone_names):
            h = np.array(list(arm.pose.bones[n].head) + [1.0])
            out[k, j] = (mw @ h)[:3]
    return out
