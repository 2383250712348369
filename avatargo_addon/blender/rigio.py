"""Rig import through Blender's own importers, and the Blender -> :class:`Rig` bridge."""
from __future__ import annotations

import contextlib
import json
import os
import re

import bpy
import numpy as np

from ..core.bvh import guess_unit, read_bvh
from ..core.errors import RigError
from ..core.files import RIG_EXTENSIONS
from ..core.humanoid import FINGER_ROLES
from ..core.silence import silenced
from ..core.skeleton import Rig
from ..core.vrm import vrm_declaration

#: where :func:`import_rig` keeps the humanoid a VRM file declares on its armature (JSON role -> bone)
DECLARED_KEY = "avatargo_declared_humanoid"
#: and its fingers (JSON side -> finger -> bone names from the hand out)
DECLARED_FINGERS_KEY = "avatargo_declared_fingers"


def fbx_light_shim() -> None:
    """bpy 5.0.1's FBX importer fails on any file with a light ('cast_shadow'); give it the property."""
    try:
        # Blender's own add-on, loaded late
        import cycles.properties as cp  # type: ignore[import-not-found]  # noqa: PLC0415

        if (
            not hasattr(cp.CyclesLightSettings, "cast_shadow")
            or "cast_shadow" not in cp.CyclesLightSettings.__annotations__
        ):
            cp.CyclesLightSettings.cast_shadow = bpy.props.BoolProperty(default=True)
    except Exception:  # noqa: BLE001 - a shim must never break the import itself
        pass


def reset_scene() -> None:
    """An empty scene (add-ons stay enabled)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    fbx_light_shim()


@contextlib.contextmanager
def quiet():
    """Silence what Blender's importers, exporters and renderer print on stdout, from Python and
    from C alike, so the command's own output stays readable. Errors still reach stderr."""
    with silenced("stdout"):
        yield


def import_rig(path: str, armature: str | None = None) -> bpy.types.Object:
    """Import ``path`` into the current scene and return its armature: the one named ``armature``,
    else the one with most bones (:func:`armature_note` says which when there are several)."""
    if os.path.isdir(path):
        raise RigError(f"{path}: is a folder, not a rig file")
    if not os.path.isfile(path):
        raise RigError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    if ext not in RIG_EXTENSIONS:
        raise RigError(f"{path}: unsupported rig format '{ext}' (use {', '.join(RIG_EXTENSIONS)})")
    if os.path.getsize(path) == 0:  # the FBX importer takes an empty file for ASCII FBX
        raise RigError(f"{path}: the file is empty")
    before = set(bpy.data.objects)
    try:
        # the importers print their own tracebacks on a damaged file (a truncated FBX): the
        # exception's last line says what went wrong, in one line of ours
        with quiet(), silenced("stderr"):
            if ext == ".fbx":
                fbx_light_shim()
                res = bpy.ops.import_scene.fbx(filepath=path, use_anim=False)
            elif ext in (".glb", ".gltf", ".vrm"):  # a VRM is a glTF binary
                res = bpy.ops.import_scene.gltf(filepath=path)
            elif ext == ".bvh":
                clip = read_bvh(path)
                _, unit = guess_unit(clip)
                res = bpy.ops.import_anim.bvh(
                    filepath=path,
                    global_scale=unit,
                    rotate_mode="NATIVE",
                    use_fps_scale=False,
                    update_scene_fps=False,
                    update_scene_duration=False,
                    # a clip written Z up (read_bvh tells) is already in Blender's axes
                    **({"axis_forward": "Y", "axis_up": "Z"} if clip.up == "Z" else {}),
                )
            else:
                res = bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
                before = set()
                fbx_light_shim()
    except RuntimeError as exc:
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and not ln.strip().startswith("Location:")]
        msg = lines[-1].removeprefix("Error:").strip() if lines else "import failed"
        if "Traceback" in str(exc):  # an importer's own error, not a refusal it explains
            msg = f"its importer failed ({msg}): the file is damaged or uses what the importer does not support"
        elif "ASCII FBX" in msg:
            msg += " (Blender reads binary FBX only: export it again as binary FBX)"
        raise RigError(f"{path}: Blender could not import it: {msg}") from None
    if "FINISHED" not in res:
        raise RigError(f"{path}: Blender could not import it")
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE" and o not in before]
    if not arms:
        raise RigError(f"{path}: no armature in the file (a humanoid rig is needed)")
    arm = pick_armature(arms, path, armature)
    for pb in arm.pose.bones:
        pb.matrix_basis.identity()
    roles, fingers = vrm_declaration(path)
    declared = {r: b for r, b in roles.items() if b in arm.data.bones}
    if declared:
        arm[DECLARED_KEY] = json.dumps(declared)
    if fingers:
        arm[DECLARED_FINGERS_KEY] = json.dumps(fingers)
    return arm


def pick_armature(arms: list, path: str, armature: str | None) -> bpy.types.Object:
    """The armature named ``armature`` among ``arms`` (a one-line error naming them when none is),
    else the one with most bones."""
    if armature is None:
        return max(arms, key=lambda o: len(o.data.bones))
    named = [o for o in arms if o.name == armature]
    if not named:
        have = ", ".join(f"'{o.name}'" for o in sorted(arms, key=lambda o: o.name))
        raise RigError(f"{path}: no armature named '{armature}' (the file has {have})")
    return named[0]


def armature_note(arm: bpy.types.Object, armature: str | None) -> str | None:
    """When the scene holds other armatures and none was named: which one the run uses, and how to
    pick another."""
    others = [o.name for o in bpy.data.objects if o.type == "ARMATURE" and o != arm]
    if armature is not None or not others:
        return None
    return (f"{len(others) + 1} armatures in the file: using '{arm.name}' ({len(arm.data.bones)} bones, the most); "
            f"--armature NAME picks another ({', '.join(repr(n) for n in sorted(others))})")


#: a mesh whose bottom is within this fraction of the character's height of the floor reaches the
#: feet: a body's (see :func:`floor_and_top`)
BODY_REACH_OF_HEIGHT = 0.1


def floor_and_top(arm: bpy.types.Object) -> tuple[float | None, float | None, float | None]:
    """z of the soles, of the top of the head and of the top of the body's meshes (those that reach
    the feet: a hat, hair or a helmet kept as a mesh of its own does not) from the meshes the
    armature deforms, in its rest pose (a rig left posed, or one whose action moved it, measures as
    it stands at rest: the armature is evaluated once in Rest Position and put back); all None for a
    bare skeleton."""
    # the body: meshes the armature deforms or carries whole, not props and clothes that follow one
    # bone (a hat on the head, a staff in the hand: parented to a bone) unless they deform with it
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and (
        (o.parent == arm and o.parent_type != "BONE")
        or any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers))]
    if not meshes:
        return None, None, None  # a bare skeleton: its leaf tails are not evidence (see skeleton.sole_of)
    was = arm.data.pose_position
    if was != "REST":
        arm.data.pose_position = "REST"
        bpy.context.view_layer.update()
    try:
        zs, tops = [], []
        for o in meshes:
            mw = np.array(o.matrix_world)
            bb = np.array([list(c) + [1.0] for c in o.bound_box]) @ mw.T
            zs.append(bb[:, 2].min())
            tops.append(bb[:, 2].max())
    finally:
        if was != "REST":
            arm.data.pose_position = was
            bpy.context.view_layer.update()
    floor, top = float(min(zs)), float(max(tops))
    body = [t for z, t in zip(zs, tops) if z - floor <= BODY_REACH_OF_HEIGHT * (top - floor)]
    return floor, top, float(max(body))


def load_rig(path: str) -> Rig:
    """The tool's :class:`Rig` of the rig file ``path``, imported into an empty scene."""
    reset_scene()
    return rig_from_object(import_rig(path), name=os.path.basename(path))


def rig_from_object(arm: bpy.types.Object, name: str | None = None,
                    floor_top: tuple[float | None, float | None, float | None] | None = None) -> Rig:
    """Read the armature's rest pose with bulk ``foreach_get`` calls (``floor_top``: the meshes'
    :func:`floor_and_top`, when they were measured on another armature object)."""
    bones = arm.data.bones
    B = len(bones)
    if B == 0:
        raise RigError(f"{name or arm.name}: the armature has no bones")
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    parents = np.array([index[b.parent.name] if b.parent else -1 for b in bones])
    ml = np.empty(B * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", ml)
    rest = ml.reshape(B, 4, 4).transpose(0, 2, 1).astype(np.float64)
    tl = np.empty(B * 3, dtype=np.float32)
    bones.foreach_get("tail_local", tl)
    tails = tl.reshape(B, 3).astype(np.float64)
    # orthonormalise (float32 storage)
    u, _, vt = np.linalg.svd(rest[:, :3, :3])
    rest[:, :3, :3] = u @ vt
    om = np.array(arm.matrix_world, dtype=np.float64)
    floor, top, body_top = floor_and_top(arm) if floor_top is None else floor_top
    flags = {}
    for prop in ("use_connect", "use_local_location", "use_inherit_rotation"):
        buf = np.empty(B, dtype=bool)
        bones.foreach_get(prop, buf)
        flags[prop] = buf
    declared, fingers = (_json_object(arm, key) for key in (DECLARED_KEY, DECLARED_FINGERS_KEY))
    return Rig(
        declared={r: b for r, b in declared.items() if isinstance(r, str) and b in index},
        declared_fingers={side: {f: c for f, c in chains.items()
                                 if isinstance(c, list) and all(isinstance(n, str) for n in c)}
                          for side, chains in fingers.items() if isinstance(chains, dict)},
        name=name or arm.name,
        names=names,
        parents=parents,
        rest_local=rest,
        tails_local=tails,
        object_matrix=om,
        floor=floor,
        top=top,
        body_top=body_top,
        connected=flags["use_connect"],
        local_location=flags["use_local_location"],
        inherit_rotation=flags["use_inherit_rotation"],
    )


#: how messages name the mapping :func:`mapping_overrides` reads
TABLE = "the panel's bone table"


def mapping_overrides(arm) -> dict[str, str] | None:
    """The bone mapping the user kept on the armature (the panel's editable table, and the finger
    bones of a loaded preset, which the table does not show), if any."""
    kept: dict[str, str] | None = None
    if "avatargo_mapping" in arm:
        try:
            kept = {r: b for r, b in dict(json.loads(arm["avatargo_mapping"])).items()
                    if isinstance(r, str) and isinstance(b, str)}
        except (TypeError, ValueError):
            kept = None
    items = getattr(arm, "avatargo_roles", None)
    if items is not None and len(items):
        fingers = {r: b for r, b in (kept or {}).items() if r in FINGER_ROLES}
        return {**{it.role: it.bone for it in items if it.bone}, **fingers}
    return kept


IK_TYPES = ("IK", "SPLINE_IK")


def _json_object(arm: bpy.types.Object, key: str) -> dict:
    """The JSON object kept in ``arm[key]`` ({} when there is none or it is not one)."""
    try:
        value = json.loads(arm.get(key, "{}"))
    except (TypeError, ValueError):
        return {}
    return value if isinstance(value, dict) else {}


def _affected(rig: Rig, keyed: np.ndarray) -> np.ndarray:
    """(B,) bool: the keyed bones and their ancestors (what moves them)."""
    affects = np.zeros(len(rig.names), dtype=bool)
    for b in keyed.tolist():
        while b >= 0 and not affects[b]:
            affects[b] = True
            b = int(rig.parents[b])
    return affects


def take_over(arm: bpy.types.Object, rig: Rig, keyed: np.ndarray) -> dict:
    """Everything of the rig's that would override the solved pose in Blender's evaluation, switched
    off: its constraints (:func:`mute_constraints`), the drivers on the transforms of the keyed bones
    or their ancestors (muted), and an armature left in Rest Position (set to Pose Position).
    Returns what was done, for the report (``rig_changes``) and for :func:`give_back`."""
    affects = _affected(rig, keyed)
    out = {"muted_constraints": mute_constraints(arm, rig, affects), "muted_drivers": [], "pose_position": None}
    ad = arm.animation_data
    index = {n: i for i, n in enumerate(rig.names)}
    for fc in ad.drivers if ad is not None else ():
        m = _BONE_CHANNEL.match(fc.data_path)
        if fc.mute or m is None or m.group(2) not in TRANSFORM_CHANNELS:
            continue
        name = re.sub(r"\\(.)", r"\1", m.group(1))  # data paths escape quotes and backslashes
        if name in index and affects[index[name]]:
            fc.mute = True
            out["muted_drivers"].append({"bone": name, "channel": f"{m.group(2)}[{fc.array_index}]",
                                         "data_path": fc.data_path, "index": fc.array_index})
    if arm.data.pose_position != "POSE":
        out["pose_position"] = arm.data.pose_position
        arm.data.pose_position = "POSE"
    return out


def give_back(arm: bpy.types.Object, taken: dict) -> None:
    """Undo :func:`take_over` (the live session's stop)."""
    unmute_constraints(arm, taken.get("muted_constraints") or [])
    ad = arm.animation_data
    for d in taken.get("muted_drivers") or []:
        fc = ad.drivers.find(d["data_path"], index=d["index"]) if ad is not None else None
        if fc is not None:
            fc.mute = False
    if taken.get("pose_position"):
        arm.data.pose_position = taken["pose_position"]


#: a pose bone's channel in a driver's data path, and the channels that place a bone
_BONE_CHANNEL = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')
TRANSFORM_CHANNELS = ("location", "rotation_quaternion", "rotation_euler", "rotation_axis_angle", "scale")


def mute_constraints(arm: bpy.types.Object, rig: Rig, affects: np.ndarray) -> list[dict]:
    """Mute the bone constraints that would override the solved pose: every enabled constraint on a
    bone that ``affects`` (a keyed bone or one of its ancestors: a control rig's IK, Copy Rotation,
    Copy Transforms...), and IK constraints elsewhere whose chain reaches one. Returns what was
    muted (bone, constraint, type), for the report and to restore it (:func:`unmute_constraints`)."""
    out = []
    for i, pb in enumerate(arm.pose.bones):
        for c in pb.constraints:
            if c.mute or not getattr(c, "enabled", True):
                continue
            hit = bool(affects[i])
            if not hit and c.type in IK_TYPES:
                b, n = int(rig.parents[i]), int(getattr(c, "chain_count", 0))
                depth = 1
                while b >= 0 and (n == 0 or depth < n) and not hit:
                    hit = bool(affects[b])
                    b, depth = int(rig.parents[b]), depth + 1
            if hit:
                c.mute = True
                out.append({"bone": pb.name, "constraint": c.name, "type": c.type})
    return out


def unmute_constraints(arm: bpy.types.Object, muted: list[dict]) -> None:
    """Undo :func:`mute_constraints`."""
    for m in muted:
        pb = arm.pose.bones.get(m["bone"])
        c = pb.constraints.get(m["constraint"]) if pb is not None else None
        if c is not None:
            c.mute = False


@contextlib.contextmanager
def object_mode():
    """Blender's Object Mode for what needs it (*Apply Scale*; an armature's bones as last edited,
    which Edit Mode keeps to itself), and the user's mode (Pose, Edit...) back afterwards."""
    view = bpy.context.view_layer
    active = view.objects.active
    mode = active.mode if active is not None else "OBJECT"
    if mode != "OBJECT":
        try:
            bpy.ops.object.mode_set(mode="OBJECT")
        except RuntimeError:  # a hidden or disabled active object: Blender cannot leave its mode
            raise RigError(f"{active.name} is in {mode.replace('_', ' ').title()} Mode and Blender cannot take it "
                           "out of it here: switch to Object Mode, then try again") from None
    try:
        yield
    finally:
        if mode != "OBJECT" and view.objects.active is active and active.name in view.objects:
            bpy.ops.object.mode_set(mode=mode)


def leave_edit_mode(arm: bpy.types.Object) -> str | None:
    """An armature in Edit Mode shows no pose: for a live session it goes to Object Mode (its edits
    written to the bones). Returns what was done, or None."""
    if arm.mode != "EDIT":
        return None
    view = bpy.context.view_layer
    keep = view.objects.active
    view.objects.active = arm
    try:
        bpy.ops.object.mode_set(mode="OBJECT")
    except RuntimeError:
        raise RigError(f"{arm.name} is in Edit Mode and Blender cannot take it out of it here: switch to "
                       "Object Mode, then try again") from None
    finally:
        view.objects.active = keep
    return "left Edit Mode (Blender shows no pose in it); the edits are kept"


def needs_scale_applied(arm: bpy.types.Object) -> bool:
    """Whether the armature's world matrix scales unevenly or mirrors (:func:`apply_object_scale`).
    The view layer is updated first: a script that has just set the object's scale or parent sees
    a stale ``matrix_world`` until then."""
    bpy.context.view_layer.update()
    lin = np.array(arm.matrix_world, dtype=np.float64)[:3, :3]
    sv = np.linalg.svd(lin, compute_uv=False)
    return not (np.linalg.det(lin) > 0 and sv.max() - sv.min() <= 1e-6 * sv.max())


def check_editable(arm: bpy.types.Object) -> None:
    """Refuse, before anything runs, an armature whose changes would be lost or cannot be made or
    seen: one outside the view layer (Blender evaluates no pose for it), one linked from another
    file (a bake or a take on it would not be saved), or one whose scale must be applied to bones
    that are linked (a library override's armature data)."""
    lib = arm.library or (arm.override_library.reference.library
                          if arm.override_library is not None and arm.override_library.reference else None)
    where = f" from {os.path.basename(lib.filepath)}" if lib is not None else ""
    bpy.context.view_layer.update()  # a collection just excluded by a script shows only then
    if arm.name not in bpy.context.view_layer.objects:
        raise RigError(f"{arm.name} is not in the view layer (its collection is excluded): Blender evaluates no "
                       "pose for it; include its collection (the checkbox in the Outliner), then try again")
    if not arm.is_editable:
        raise RigError(f"{arm.name} is linked{where}: nothing baked or recorded on it would be saved; make it a "
                       "library override (Object > Library Override > Make) or append it, then try again")
    if needs_scale_applied(arm) and not arm.data.is_editable:
        raise RigError(f"{arm.name}: its object scale {tuple(round(float(x), 4) for x in arm.matrix_world.to_scale())}"
                       f" must be applied to its bones, which are linked{where}; give it an even, positive scale "
                       "(or apply the scale in the library file), then try again")


def read_rig(arm: bpy.types.Object, name: str | None = None) -> Rig:
    """The :class:`Rig` of ``arm`` as it will be once :func:`apply_object_scale` has run, changing
    nothing: an armature whose scale must be applied is read from a twin with the scale applied,
    removed at once. So a log or a mapping that fails leaves the user's armature as it was; apply
    the scale only when the work it is for has succeeded."""
    with object_mode():
        if not needs_scale_applied(arm):
            return rig_from_object(arm, name)
        floor_top = floor_and_top(arm)  # the meshes keep their place when the armature's scale is applied
        with twin_of(arm, animated=False) as twin:
            apply_object_scale(twin)
            return rig_from_object(twin, name or arm.name, floor_top)


@contextlib.contextmanager
def twin_of(arm: bpy.types.Object, animated: bool = True):
    """A copy of the armature (object and armature data; its action shared when ``animated``) in the
    scene's own collection, to apply a transform to without touching the user's; removed after."""
    twin = arm.copy()
    twin.data = arm.data.copy()
    if not animated:
        twin.animation_data_clear()
    bpy.context.scene.collection.objects.link(twin)
    try:
        yield twin
    finally:
        data = twin.data
        bpy.data.objects.remove(twin)
        bpy.data.armatures.remove(data)


def apply_object_scale(arm: bpy.types.Object) -> str | None:
    """A rig whose world matrix scales unevenly or mirrors (a non-uniform or negative scale, its own
    or a parent's) cannot be posed to world targets: its bones would shear. Such a scale is applied
    to the armature (Blender's *Apply Scale*; an armature with such a parent is first unparented,
    keeping its place), so the bones carry it and the object scales evenly. Returns what was done,
    or None when the scale was fine. (:func:`read_rig` reads the rig as it will be, beforehand.)"""
    if not needs_scale_applied(arm):
        return None
    # its own scale as the user typed it; a parent's as the world matrix has it (a mirror shows as -1 on every axis)
    scale = arm.scale if arm.parent is None else arm.matrix_world.to_scale()
    what = f"object scale {tuple(round(float(x), 4) for x in scale)}"
    if arm.parent is not None:
        keep = arm.matrix_world.copy()
        arm.parent = None
        arm.matrix_world = keep
        what += " (from its parent; unparented, kept in place)"
    view = bpy.context.view_layer
    with object_mode(), selectable(arm):
        selected = [o for o in view.objects if o.select_get()]
        active = view.objects.active
        for o in selected:
            o.select_set(False)
        arm.select_set(True)
        view.objects.active = arm
        with quiet():
            bpy.ops.object.transform_apply(location=False, rotation=False, scale=True)
        arm.select_set(False)
        for o in selected:
            o.select_set(True)
        view.objects.active = active
    if needs_scale_applied(arm):  # Blender applied nothing (and said so only on its console)
        raise RigError(f"{arm.name}: Blender could not apply its {what}; apply it (Object > Apply > Scale), "
                       "then try again")
    return f"{what} applied to the armature"


@contextlib.contextmanager
def selectable(ob: bpy.types.Object):
    """``ob`` visible and selectable in the view layer for an operator (Blender's operators skip hidden
    objects without a word): unhidden, and linked to the scene's own collection too (its own may be
    hidden); all put back afterwards."""
    scene = bpy.context.scene
    added = ob.name not in scene.collection.objects
    if added:
        scene.collection.objects.link(ob)
    flags = (ob.hide_get(), ob.hide_viewport, ob.hide_select)
    ob.hide_set(False)
    ob.hide_viewport = False
    ob.hide_select = False
    try:
        yield
    finally:
        ob.hide_viewport, ob.hide_select = flags[1], flags[2]
        ob.hide_set(flags[0])
        if added:
            scene.collection.objects.unlink(ob)
