"""Rigs as they come, judged by Blender's own evaluation.

Every variant is built here from a sample rig (re-parented, connected, flagged, constrained, scaled,
animated, exported with leaf bones and imported again), saved, and retargeted as a user would; the
report's ``blender_check`` (Blender's ``frame_set`` evaluation of the baked action against the solve)
must put every end effector within 0.5 mm.
"""
from __future__ import annotations

import json

import bpy
import numpy as np
import pytest
from conftest import RIGS, run_cli

TOL_MM = 0.5


def _fresh(rig: str):
    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    arm = rigio.import_rig(RIGS[rig])
    bpy.context.view_layer.objects.active = arm
    return arm


def _edit(arm):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    arm.select_set(True)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    return arm.data.edit_bones


def _object_mode():
    bpy.ops.object.mode_set(mode="OBJECT")


def _save(path) -> str:
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    return str(path)


def _connected_hips(arm):
    eb = _edit(arm)
    hips = eb["mixamorig:Hips"]
    root = eb.new("Root")
    root.head = (hips.head[0], hips.head[1], 0.0)
    root.tail = hips.head.copy()
    hips.parent = root
    hips.use_connect = True
    _object_mode()


def _flags(arm):
    b = arm.data.bones
    b["mixamorig:Hips"].use_local_location = False
    b["mixamorig:Spine1"].use_inherit_rotation = False
    b["mixamorig:LeftHand"].use_inherit_rotation = False
    b["mixamorig:RightForeArm"].inherit_scale = "NONE"
    b["mixamorig:Neck"].use_local_location = False


def _animated(arm):
    """An action of its own, an NLA track and a shape key with its own animation."""
    arm.animation_data_create()
    act = bpy.data.actions.new("user walk")
    arm.animation_data.action = act
    pb = arm.pose.bones["mixamorig:Spine"]
    pb.rotation_mode = "QUATERNION"
    pb.rotation_quaternion = (0.9, 0.3, 0.0, 0.0)
    pb.keyframe_insert("rotation_quaternion", frame=1)
    pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)
    track = arm.animation_data.nla_tracks.new()
    track.name = "user idle"
    track.strips.new("user idle", 1, act)
    mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    mesh.shape_key_add(name="Basis")
    key = mesh.shape_key_add(name="smile")
    key.value = 0.0
    key.keyframe_insert("value", frame=1)
    key.value = 1.0
    key.keyframe_insert("value", frame=20)


def _constrained(arm):
    """A control rig's constraints on driven bones: IK on a forearm (to an empty), Copy Rotation
    on a hand and Copy Transforms on the head."""
    target = bpy.data.objects.new("IK target", None)
    bpy.context.scene.collection.objects.link(target)
    target.location = (0.5, -0.3, 1.0)
    ik = arm.pose.bones["mixamorig:LeftForeArm"].constraints.new("IK")
    ik.target, ik.chain_count = target, 2
    cr = arm.pose.bones["mixamorig:RightHand"].constraints.new("COPY_ROTATION")
    cr.target = target
    ct = arm.pose.bones["mixamorig:Head"].constraints.new("COPY_TRANSFORMS")
    ct.target = target


def _driven_at_rest(arm):
    """An armature left in Rest Position, with drivers on two driven bones' rotations (one of them
    on a bone named with quotes, which a driver's data path escapes)."""
    arm.data.pose_position = "REST"
    arm.data.bones["mixamorig:LeftForeArm"].name = 'mixamorig:Left"Fore"Arm'
    fore = arm.pose.bones['mixamorig:Left"Fore"Arm']
    fore.rotation_mode = "XYZ"
    for pb, channel, index, expr in ((fore, "rotation_euler", 0, "0.5"),
                                     (arm.pose.bones["mixamorig:RightArm"], "rotation_quaternion", 1, "0.3")):
        fc = pb.driver_add(channel, index)
        fc.driver.type = "SCRIPTED"
        fc.driver.expression = expr


def _parented(arm):
    holder = bpy.data.objects.new("Holder", None)
    bpy.context.scene.collection.objects.link(holder)
    holder.location = (1.5, -0.5, 0.2)
    holder.rotation_euler = (0.0, 0.0, 0.7)
    arm.parent = holder


def _non_uniform(arm):
    arm.scale = (1.0, 1.15, 0.9)


def _mirrored(arm):
    arm.scale = (-1.0, 1.0, 1.0)


def _odd_core(arm):
    """Recognisable limbs, an unusual core: the hips named ``pelvis``, the head ``face``, side bones
    ``pelvis.L``/``pelvis.R`` beside the legs, and arms that end at the forearm (no hand bones)."""
    eb = _edit(arm)
    for side in ("Left", "Right"):
        hand = eb[f"mixamorig:{side}Hand"]
        for b in [hand, *hand.children_recursive]:
            eb.remove(b)
    eb["mixamorig:Hips"].name = "pelvis"
    eb["mixamorig:Head"].name = "face"
    pelvis = eb["pelvis"]
    for side, x in (("L", 1.0), ("R", -1.0)):
        b = eb.new(f"pelvis.{side}")
        b.head = pelvis.head + type(pelvis.head)((0.06 * x, 0.0, 0.0))
        b.tail = b.head + type(pelvis.head)((0.04 * x, 0.0, -0.03))
        b.parent = pelvis
    _object_mode()


#: the mixamo sample rig's bones under Daz Genesis 8's names; each ``*`` bone is split in two first,
#: its second half Genesis' twist bone
GENESIS8 = {"Hips": "hip", "Spine": "abdomenLower", "Spine1": "chestLower", "Spine2": "chestUpper",
            "Neck": "neckLower", "Head": "head", "{S}Shoulder": "{s}Collar",
            "*{S}Arm": ("{s}ShldrBend", "{s}ShldrTwist"),
            "*{S}ForeArm": ("{s}ForearmBend", "{s}ForearmTwist"), "{S}Hand": "{s}Hand",
            "*{S}UpLeg": ("{s}ThighBend", "{s}ThighTwist"), "{S}Leg": "{s}Shin", "{S}Foot": "{s}Foot",
            "{S}ToeBase": "{s}Toe"}


def _genesis8(arm):
    """Daz Genesis 8's names and its twist bones: the upper arms, forearms and thighs each split in
    two (Blender's Subdivide), the second half a twist bone that is no joint."""
    eb = _edit(arm)
    for b in eb:
        b.select = b.select_head = b.select_tail = False
    for key in GENESIS8:
        if key.startswith("*"):
            for side in ("Left", "Right"):
                b = eb[f"mixamorig:{key[1:].format(S=side)}"]
                b.select = b.select_head = b.select_tail = True
    bpy.ops.armature.subdivide(number_cuts=1)
    for key, new in GENESIS8.items():
        for side in ("Left", "Right"):
            old = f"mixamorig:{key.lstrip('*').format(S=side)}"
            if isinstance(new, tuple):
                eb[old + ".001"].name = new[1].format(s=side[0].lower())
                new_name = new[0]
            else:
                new_name = new
            if old in eb:
                eb[old].name = new_name.format(s=side[0].lower())
    _object_mode()


#: the mixamo sample rig's bones under MikuMikuDance's standard (Japanese) names
MMD = {"Hips": "センター", "Spine": "上半身", "Spine1": "上半身2", "Spine2": "上半身3", "Neck": "首", "Head": "頭",
       "{S}Shoulder": "{s}肩", "{S}Arm": "{s}腕", "{S}ForeArm": "{s}ひじ", "{S}Hand": "{s}手首", "{S}UpLeg": "{s}足",
       "{S}Leg": "{s}ひざ", "{S}Foot": "{s}足首", "{S}ToeBase": "{s}つま先"}


def _mmd(arm):
    """MikuMikuDance's Japanese bone names (side first: 左 left, 右 right)."""
    eb = _edit(arm)
    for key, new in MMD.items():
        for side, s_ in (("Left", "左"), ("Right", "右")):
            old = f"mixamorig:{key.format(S=side)}"
            if old in eb:
                eb[old].name = new.format(s=s_)
    _object_mode()


#: the mixamo sample rig's bones under Character Creator's names (the rest keep theirs, in its namespace)
CHARACTER_CREATOR = {"Hips": "Hip", "Spine": "Waist", "Spine1": "Spine01", "Spine2": "Spine02",
                     "Neck": "NeckTwist01", "Head": "Head", "{S}Shoulder": "{s}_Clavicle", "{S}Arm": "{s}_Upperarm",
                     "{S}ForeArm": "{s}_Forearm", "{S}Hand": "{s}_Hand", "{S}UpLeg": "{s}_Thigh",
                     "{S}Leg": "{s}_Calf", "{S}Foot": "{s}_Foot", "{S}ToeBase": "{s}_ToeBase"}


def _character_creator(arm):
    """Character Creator's names, all in its ``CC_Base_`` namespace (``CC_Base_L_Upperarm``),
    numbered as a glTF export numbers its nodes (``_12``)."""
    eb = _edit(arm)
    renamed = {}
    for key, new in CHARACTER_CREATOR.items():
        for side in ("Left", "Right"):
            renamed[f"mixamorig:{key.format(S=side)}"] = new.format(s=side[0])
    for i, b in enumerate(eb):
        b.name = f"CC_Base_{renamed.get(b.name, b.name.split(':')[-1])}_{i}"
    _object_mode()


@pytest.mark.parametrize("turn", [0, 150])
@pytest.mark.parametrize("rig", sorted(RIGS))
def test_a_rig_whose_names_say_nothing_maps_as_its_names_would(rig, turn):
    """Every bone renamed ``Bone.NNN`` (a rig in a language the names do not know), facing -Y or
    turned by 150 deg in its own data: the structure alone finds the roles, the spine and the
    fingers the names find on the same rig."""
    from avatargo_addon.blender import rigio

    arm = _fresh(rig)
    if turn:
        _apply_to_data(arm, rotation_euler=(0.0, 0.0, np.radians(turn)))
    named = rigio.rig_from_object(arm, rig).map()
    old = [b.name for b in arm.data.bones]
    for i, b in enumerate(arm.data.bones):
        b.name = f"Bone.{i:03d}"
    hm = rigio.rig_from_object(arm, "anonymous").map()
    assert hm.convention == "structure"
    by_name = {r: n for r, n in named.as_names().items() if not r.endswith("_eye")}
    got = {r: old[arm.data.bones.find(n)] for r, n in hm.as_names().items() if r in by_name}
    # the toes of a foot that branches (MakeHuman's) are not inferred: every role found agrees
    assert got == {r: n for r, n in by_name.items() if r in got}, (got, by_name)
    assert set(by_name) - set(got) <= {"left_toes", "right_toes", "neck"}, set(by_name) - set(got)
    assert [old[b] for b in hm.spine_chain] == [named.names[b] for b in named.spine_chain]
    for side in ("left", "right"):
        assert {f: [old[b] for b in c] for f, c in hm.fingers[side].items()} == {
            f: [named.names[b] for b in c][-3:] for f, c in named.fingers[side].items()}


def _anonymous(arm):
    """Every bone named ``Bone.NNN``: the structure maps it."""
    for i, b in enumerate(arm.data.bones):
        b.name = f"Bone.{i:03d}"


def _apply_to_data(arm, **transform) -> None:
    """Set the armature object's ``transform`` (``scale``, ``rotation_euler``) and apply it to its
    data (Blender's *Apply*; the children keep their world placement), leaving the object at rest."""
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    arm.select_set(True)
    bpy.context.view_layer.objects.active = arm
    for k, v in transform.items():
        setattr(arm, k, v)
    bpy.ops.object.transform_apply(location=False, rotation="rotation_euler" in transform, scale="scale" in transform)


def _centimetres(arm):
    """Bones in centimetres under an object scale of 0.01, as FBX files from centimetre tools come in."""
    _apply_to_data(arm, scale=(100.0, 100.0, 100.0))
    arm.scale = (0.01, 0.01, 0.01)


def _y_up(arm):
    """The armature's data lying along Y (a Y-up export read without axis conversion), stood up by
    the object's rotation of 90 degrees about X."""
    _apply_to_data(arm, rotation_euler=(-np.pi / 2, 0.0, 0.0))
    arm.rotation_euler = (np.pi / 2, 0.0, 0.0)


VARIANTS = {
    "unusual core, no hands": ("mixamo", _odd_core),
    "daz genesis 8, twist bones": ("mixamo", _genesis8),
    "mmd japanese names": ("mixamo", _mmd),
    "names that say nothing": ("default", _anonymous),
    "rest position, drivers": ("mixamo", _driven_at_rest),
    "connected hips": ("mixamo", _connected_hips),
    "local location and inheritance off": ("mixamo", _flags),
    "own action, NLA and shape keys": ("mixamo", _animated),
    "constrained": ("mixamo", _constrained),
    "parented to a moved object": ("mixamo", _parented),
    "non-uniform object scale": ("mixamo", _non_uniform),
    "negative object scale": ("mixamo", _mirrored),
}


def _retarget(rig_path: str, log: str, tmp_path, name: str) -> dict:
    out = tmp_path / f"{name}_take.blend"  # beside the rig, never onto it
    rep = tmp_path / f"{name}.json"
    r = run_cli("retarget", rig_path, log, "-o", str(out), "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    return json.loads(rep.read_text())


def _assert_blender_agrees(report: dict, moves: bool = False) -> None:
    bc = report["blender_check"]
    assert bc["frames"] >= 100 and ("armature_moves" in bc) == moves
    for eff, mm in bc["max_mm"].items():
        assert mm <= TOL_MM, (eff, bc)


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_every_sample_rig_is_where_the_solve_puts_it_in_blender(rig, cmu_log_path, tmp_path):
    _assert_blender_agrees(_retarget(RIGS[rig], cmu_log_path, tmp_path, rig))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_rig_variants_are_where_the_solve_puts_them_in_blender(variant, cmu_log_path, tmp_path):
    rig, make = VARIANTS[variant]
    arm = _fresh(rig)
    make(arm)
    path = _save(tmp_path / "variant.blend")
    rep = _retarget(path, cmu_log_path, tmp_path, "out")
    _assert_blender_agrees(rep)
    assert rep["frames"] > 300


@pytest.mark.parametrize("mirror", [(-1.0, 1.0, 1.0), (1.0, -1.0, 1.0)], ids=["across X", "across Y"])
def test_a_mirrored_rig_follows_the_user_side_by_side(mirror, cmu_log_path, tmp_path):
    """A rig mirrored by a negative scale has its bones named left on its right. The user walks
    into it and meets the hand on the avatar's left, so that hand (named RightHand) follows the
    left controller: it stays about the walk-in's offset from it through the take (in Blender, as
    the .blend's device empties and bones are evaluated), the tracking is as close as the rig's
    unmirrored, and stderr and the report say so."""
    plain = _retarget(_save_fresh("mixamo", tmp_path / "plain.blend"), cmu_log_path, tmp_path, "plain")
    arm = _fresh("mixamo")
    arm.scale = mirror
    path = _save(tmp_path / "mirrored.blend")
    out, rep_path = tmp_path / "mirrored_out.blend", tmp_path / "mirrored.json"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "--report", str(rep_path))
    assert r.returncode == 0, r.stderr
    rep = json.loads(rep_path.read_text())
    assert rep["mapping"]["mirrored"] and "a mirrored rig" in r.stderr
    assert rep["mapping"]["bones"]["left_hand"] == "mixamorig:RightHand", rep["mapping"]["bones"]
    assert not plain["mapping"]["mirrored"]
    for eff in ("left_wrist", "right_wrist", "left_ankle", "right_ankle", "head"):
        assert rep["residual_cm"][eff]["mean"] <= plain["residual_cm"][eff]["mean"] + 0.1, (eff, rep["residual_cm"])
    _assert_blender_agrees(rep)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    empty = {side: next(o for o in bpy.data.objects if o.name.startswith(f"AG {side}_hand "))
             for side in ("left", "right")}
    scene = bpy.context.scene
    gaps = {side: [] for side in empty}
    for f in range(1, scene.frame_end + 1, 10):
        scene.frame_set(f)
        for side, bone in (("left", "mixamorig:RightHand"), ("right", "mixamorig:LeftHand")):
            hand = arm.matrix_world @ arm.pose.bones[bone].head
            gaps[side].append((hand - empty[side].matrix_world.translation).length)
    for side, g in gaps.items():  # the exact offset, controller to wrist, is 7-16 cm: constant, whatever the pose
        assert max(g) < 0.25 and np.ptp(g) < 0.02, (side, min(g), max(g))


def test_live_on_a_mirrored_rig_says_so_and_keeps_saying_it_after_the_t_pose(cmu_log_path, tmp_path):
    """``avatargo live`` prints the session's warnings as they come (what the panel lists): the
    applied scale and the swapped sides, which stay among the warnings after the T-pose resets
    them; and Blender's evaluation after the capture."""
    from avatargo_addon.blender.live import run_headless

    arm = _fresh("mixamo")
    arm.scale = (-1.0, 1.0, 1.0)
    path = _save(tmp_path / "mirrored.blend")
    lines: list[str] = []
    res = run_headless(path, cmu_log_path, fast=True, out=lines.append)
    printed = "\n".join(lines)
    assert "warning: mh_mixamo: object scale (-1.0, 1.0, 1.0) applied to the armature" in printed, printed
    assert "warning: mh_mixamo: its bones named left stand on its right (a mirrored rig)" in printed, printed
    s = res["driver"].session
    assert s.calib is not None and any("a mirrored rig" in w for w in s.warnings), s.warnings
    assert "Blender's evaluation of the pose after the capture: the solve's end effectors within 0.0" in printed


def _save_fresh(rig: str, path) -> str:
    _fresh(rig)
    return _save(path)


def _left_posed(arm):
    """A rig saved in a pose (an animator's last pose): a spine bone moved up 8 cm, a forearm
    scaled, a clavicle turned; its mesh deforms with them."""
    pb = arm.pose.bones
    pb["mixamorig:Spine1"].location = (0.0, 0.08, 0.0)
    pb["mixamorig:LeftForeArm"].scale = (1.2, 1.2, 1.2)
    pb["mixamorig:RightShoulder"].rotation_quaternion = (0.9, 0.1, 0.3, 0.0)


def _props(arm):
    """Props parented to bones: a 30 cm hat on the head, a staff in the hand reaching below the soles."""
    for bone, size, at in (("mixamorig:Head", (0.2, 0.2, 0.3), (0.0, 0.3, 0.0)),
                           ("mixamorig:RightHand", (0.04, 0.04, 2.2), (0.0, 0.0, 0.0))):
        bpy.ops.mesh.primitive_cube_add(size=1.0)
        prop = bpy.context.active_object
        prop.scale = size
        prop.parent, prop.parent_type, prop.parent_bone = arm, "BONE", bone
        prop.location = at
    bpy.context.view_layer.objects.active = arm


@pytest.mark.parametrize("make", [_centimetres, _y_up, _left_posed, _props],
                         ids=["centimetres", "y-up", "left posed", "props on bones"])
def test_a_rigs_units_and_axes_change_nothing(make, cmu_log_path, tmp_path):
    """The same avatar with its bones in centimetres under an object scale of 0.01, lying along Y
    and stood up by its object's rotation, saved in a pose, or carrying props on its bones (a hat, a
    staff): the same scale (the avatar is measured at rest, by its body), the same calibration, and
    Blender puts it where the solve does."""
    arm = _fresh("mixamo")
    length = arm.data.bones["mixamorig:LeftForeArm"].length
    make(arm)
    if make is _centimetres:
        assert abs(arm.data.bones["mixamorig:LeftForeArm"].length / length - 100.0) < 1e-3
        assert abs(arm.scale[0] - 0.01) < 1e-9
    elif make is _y_up:
        assert abs(arm.rotation_euler[0] - np.pi / 2) < 1e-6
    rep = _retarget(_save(tmp_path / "variant.blend"), cmu_log_path, tmp_path, "variant")
    base = _retarget(RIGS["mixamo"], cmu_log_path, tmp_path, "base")
    _assert_blender_agrees(rep)
    assert abs(rep["scale"] / base["scale"] - 1.0) < 1e-4, (rep["scale"], base["scale"])
    for eff, r in rep["residual_cm"].items():
        assert abs(r["mean"] - base["residual_cm"][eff]["mean"]) < 0.05, (eff, r, base["residual_cm"][eff])


def test_a_take_retargeted_again_shows_the_new_takes_devices_only(cmu_log_path, tmp_path):
    """A .blend this tool wrote, used as the rig of another run (a second take on the same
    character): its device empties stood beside the new ones (as "AG head (...).001") and its
    held controllers rode on the new take's hands, two on each, and went into an FBX of it. They
    are set aside: hidden, renamed '... (earlier take)', kept, and said so; an FBX or glTF of the
    new take holds the rig's own meshes only."""
    first = tmp_path / "first.blend"
    assert run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(first), "-q").returncode == 0
    out = tmp_path / "second.blend"
    rep = tmp_path / "second.json"
    r = run_cli("retarget", str(first), cmu_log_path, "-o", str(out), "--report", str(rep))
    assert r.returncode == 0 and "set aside an earlier take's 8 device empties and held controllers" in r.stderr, (
        r.stderr)
    assert len(json.loads(rep.read_text())["rig_changes"]["earlier_take"]) == 8
    bpy.ops.wm.open_mainfile(filepath=str(out))
    tool = [o for o in bpy.data.objects if o.get("avatargo_device") is not None or o.get("avatargo_held")]
    shown = [o for o in tool if not o.hide_viewport]
    assert len(tool) == 16 and len(shown) == 8, sorted(o.name for o in tool)
    assert all(o.name.endswith("(earlier take)") for o in tool if o not in shown)
    assert not any(o.name.endswith(".001") or "earlier" in o.name for o in shown), sorted(o.name for o in shown)
    assert sorted(o["avatargo_held"] for o in shown if o.get("avatargo_held")) == ["left", "right"]
    for ext in ("fbx", "glb"):
        r = run_cli("retarget", str(first), cmu_log_path, "-o", str(tmp_path / f"second.{ext}"), "-q")
        assert r.returncode == 0, r.stderr
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(tmp_path / "second.fbx"))
    assert sorted(o.name for o in bpy.data.objects if o.type == "MESH") == ["mh_mixamo_body"]
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(tmp_path / "second.glb"))
    # (Blender's glTF importer adds an Icosphere of its own, the bones' display shape)
    assert sorted(o.name for o in bpy.data.objects if o.type == "MESH") == ["Icosphere", "mh_mixamo_body"]


def test_a_rig_that_is_animated_already_keeps_its_animation(cmu_log_path, tmp_path):
    arm = _fresh("mixamo")
    _animated(arm)
    path = _save(tmp_path / "animated.blend")
    out = tmp_path / "out.blend"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "-q")
    assert r.returncode == 0, r.stderr
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    ad = arm.animation_data
    assert ad.action.name.startswith("AvatarGo")
    kept = {s.action.name for t in ad.nla_tracks for s in t.strips}
    assert "user walk" in kept  # the armature's own action, and its NLA track, are still there
    assert all(t.mute for t in ad.nla_tracks)  # muted: they would move the avatar's bones too
    mesh = next(o for o in bpy.data.objects if o.type == "MESH" and o.data.shape_keys)
    assert mesh.data.shape_keys.animation_data.action is not None  # the face keeps its animation


def _hips_in_blender(path, frames) -> tuple[np.ndarray, np.ndarray | None]:
    """Blender's evaluation of a take's .blend: the hips' and the waist tracker's (its device
    empty's) world positions at ``frames`` (2, F, 3), and its armature's parent's world location
    there (None without one)."""
    bpy.ops.wm.open_mainfile(filepath=str(path))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    waist = next(o for o in bpy.data.objects if o.get("avatargo_role") == "waist")
    hips, parent = [], []
    for f in frames:
        bpy.context.scene.frame_set(f)
        hips.append([np.array(arm.matrix_world @ arm.pose.bones["mixamorig:Hips"].head),
                     np.array(waist.matrix_world.translation)])
        if arm.parent is not None:
            parent.append(np.array(arm.parent.matrix_world.translation))
    return np.array(hips).transpose(1, 0, 2), (np.array(parent) if parent else None)


def test_a_rig_on_a_moving_parent_carries_the_take_and_says_so(cmu_log_path, tmp_path):
    """An armature parented to an animated empty (3 m along X over 300 frames) was reported as
    "Blender's evaluation differs from the solve by 3000.0 mm ... something this tool does not
    handle": the take rides on the parent, as if the room moved with it. Blender's check judges
    the bones on the armature (within 0.5 mm), the report says how far the armature moves and
    which parent moves it, and one warning says how to keep the avatar where the person is. In
    Blender, the take's hips and the .blend's device empties are the plain rig's carried by the
    parent, frame for frame (an FBX or a BVH carries the motion too, the BVH in its keys:
    test_end_to_end)."""
    arm = _fresh("mixamo")
    mover = bpy.data.objects.new("Mover", None)
    bpy.context.scene.collection.objects.link(mover)
    arm.parent = mover
    mover.keyframe_insert("location", frame=1)
    mover.location = (3.0, 0.0, 0.0)
    mover.keyframe_insert("location", frame=300)
    rep = _retarget(_save(tmp_path / "moving.blend"), cmu_log_path, tmp_path, "moving")
    _assert_blender_agrees(rep, moves=True)
    moves = rep["blender_check"]["armature_moves"]
    assert moves["parent"] == "Mover" and abs(moves["mm"] - 3000.0) <= 1.0, moves
    said = [w for w in rep["warnings"] if "the armature moves over the take" in w]
    assert len(said) == 1 and "Keep Transform" in said[0] and "does not handle" not in said[0], rep["warnings"]
    _assert_blender_agrees(_retarget(RIGS["mixamo"], cmu_log_path, tmp_path, "plain"))
    frames = [1, 120, 250, 300, 400]
    on_parent, parent = _hips_in_blender(tmp_path / "moving_take.blend", frames)
    alone, _ = _hips_in_blender(tmp_path / "plain_take.blend", frames)
    assert parent is not None and parent[-1, 0] == pytest.approx(3.0)
    assert np.abs(on_parent - (alone + parent)).max() * 1000.0 <= TOL_MM  # the hips, and the waist tracker with them


def test_constraints_on_driven_bones_are_muted_and_reported(cmu_log_path, tmp_path):
    arm = _fresh("mixamo")
    _constrained(arm)
    rep = _retarget(_save(tmp_path / "c.blend"), cmu_log_path, tmp_path, "c")
    muted = rep["rig_changes"]["muted_constraints"]
    assert {m["bone"] for m in muted} == {"mixamorig:LeftForeArm", "mixamorig:RightHand", "mixamorig:Head"}
    assert all(m["type"] in ("IK", "COPY_ROTATION", "COPY_TRANSFORMS") for m in muted)


def test_drivers_and_rest_position_are_switched_off_and_reported(cmu_log_path, tmp_path):
    arm = _fresh("mixamo")
    _driven_at_rest(arm)
    rep = _retarget(_save(tmp_path / "driven.blend"), cmu_log_path, tmp_path, "driven")
    ch = rep["rig_changes"]
    assert {(d["bone"], d["channel"]) for d in ch["muted_drivers"]} == {
        ('mixamorig:Left"Fore"Arm', "rotation_euler[0]"), ("mixamorig:RightArm", "rotation_quaternion[1]")}
    assert ch["pose_position"] == "REST"
    _assert_blender_agrees(rep)


def test_fbx_exported_with_leaf_bones_retargets_and_keeps_its_scale(cmu_log_path, tmp_path):
    """Blender's FBX exporter adds a leaf ``_end`` bone at every chain's end ("add leaf bones"):
    imported again, those must not change the floor, the eye height or the mapping."""
    _fresh("mixamo")
    fbx = tmp_path / "leafy.fbx"
    for o in bpy.context.view_layer.objects:
        o.select_set(True)
    bpy.ops.export_scene.fbx(filepath=str(fbx), use_selection=True, add_leaf_bones=True, bake_anim=False)
    base = _retarget(RIGS["mixamo"], cmu_log_path, tmp_path, "base")
    leafy = _retarget(str(fbx), cmu_log_path, tmp_path, "leafy")
    _assert_blender_agrees(leafy)
    assert abs(leafy["scale"] - base["scale"]) / base["scale"] < 0.005
    assert not any(b.endswith("_end") for b in leafy["mapping"]["bones"].values())
    assert np.isclose(leafy["residual_cm"]["root"]["mean"], base["residual_cm"]["root"]["mean"], atol=0.05)


@pytest.mark.parametrize(("primary", "secondary", "leaves"), [("X", "-Y", False), ("-Z", "X", True)])
def test_fbx_written_with_other_bone_axes_grips_as_the_rig_does(cmu_log_path, tmp_path, primary, secondary, leaves):
    """An FBX written with X- or Z-along bones (Maya's, Unreal's conventions) and read back as
    Blender reads by default: every bone points off its child, the fingertips sideways. The body
    and the grip must be the rig's own: before the tips followed the finger's line, the hands
    closed 3-4 mm further off the controller and a fingertip sank 19 mm into it."""
    _fresh("unreal")
    fbx = tmp_path / "axes.fbx"
    for o in bpy.context.view_layer.objects:
        o.select_set(True)
    bpy.ops.export_scene.fbx(filepath=str(fbx), use_selection=True, primary_bone_axis=primary,
                             secondary_bone_axis=secondary, add_leaf_bones=leaves, bake_anim=False)
    base = _retarget(RIGS["unreal"], cmu_log_path, tmp_path, "base")
    turned = _retarget(str(fbx), cmu_log_path, tmp_path, "turned")
    _assert_blender_agrees(turned)
    assert abs(turned["scale"] - base["scale"]) / base["scale"] < 0.005
    for side in ("left", "right"):
        got, want = turned["fingers"]["hands"][side], base["fingers"]["hands"][side]
        assert got["mean_abs_sdf_mm"] <= want["mean_abs_sdf_mm"] + 0.3, (side, got, want)
        assert got["max_penetration_mm"] <= want["max_penetration_mm"] + 0.5, (side, got, want)


def test_live_driving_mutes_constraints_checks_blender_once_and_restores_them(cmu_log_path):
    """The live driver on a constrained rig: the constraints are muted while it drives, Blender's
    evaluation of the first pose after the capture agrees with the solve, and stop unmutes them.
    Drivers and Rest Position likewise."""
    from avatargo_addon.blender.live import Driver
    from avatargo_addon.core.logio import read_log
    from avatargo_addon.core.sources import ReplaySource, VirtualClock

    arm = _fresh("mixamo")
    _constrained(arm)
    _driven_at_rest(arm)
    clock = VirtualClock()
    d = Driver(arm, ReplaySource(read_log(cmu_log_path), clock=clock), empties=False, period=1 / 90)
    for _ in range(900):
        clock.advance(1 / 90)
        d.tick()
    assert d.session.phase == "ready" and d.check is not None
    assert d.check["worst"]["mm"] <= TOL_MM, d.check
    muted = d.muted["muted_constraints"]
    assert {m["bone"] for m in muted} == {'mixamorig:Left"Fore"Arm', "mixamorig:RightHand", "mixamorig:Head"}
    assert all(c.mute for m in muted for c in arm.pose.bones[m["bone"]].constraints)
    assert len(d.muted["muted_drivers"]) == 2 and all(fc.mute for fc in arm.animation_data.drivers)
    assert arm.data.pose_position == "POSE"
    assert any("muted while driving" in w and "driver" in w for w in d.session.warnings), d.session.warnings
    d.stop()
    assert not any(c.mute for pb in arm.pose.bones for c in pb.constraints)
    assert not any(fc.mute for fc in arm.animation_data.drivers) and arm.data.pose_position == "REST"


def test_a_rig_with_an_unusual_core_maps_by_role_and_says_what_it_inferred(cmu_log_path, tmp_path):
    arm = _fresh("mixamo")
    _odd_core(arm)
    rep = _retarget(_save(tmp_path / "odd.blend"), cmu_log_path, tmp_path, "odd")
    bones, inferred = rep["mapping"]["bones"], rep["mapping"]["inferred"]
    assert bones["hips"] == "pelvis" and bones["head"] == "face"
    assert bones["left_upper_leg"] == "mixamorig:LeftUpLeg" and bones["right_lower_arm"] == "mixamorig:RightForeArm"
    assert set(inferred) == {"head", "left_hand", "right_hand"}  # "pelvis" is a hips bone's name
    assert "left_hand" not in bones  # no hand bone: the wrist is the forearm's tail
    assert "mixamorig:LeftForeArm" in inferred["left_hand"]
    assert rep["residual_cm"]["left_wrist"]["mean"] < 1.0


@pytest.mark.parametrize(("make", "convention", "left_arm", "right_leg"), [
    (_genesis8, "daz", ("lShldrBend", "lForearmBend", "lHand"), ("rThighBend", "rShin")),
    (_mmd, "mmd", ("左腕", "左ひじ", "左手首"), ("右足", "右ひざ")),
    (_character_creator, "3dsmax", ("CC_Base_L_Upperarm_", "CC_Base_L_Forearm_", "CC_Base_L_Hand_"),
     ("CC_Base_R_Thigh_", "CC_Base_R_Calf_")),
], ids=["daz genesis 8", "mmd", "character creator, numbered"])
def test_other_tools_names_map_by_name(make, convention, left_arm, right_leg, cmu_log_path, tmp_path):
    """Daz Genesis 8 (names and twist bones), MikuMikuDance (Japanese names) and Character Creator
    (a namespace, and a glTF export's numbering): mapped by name; each limb's joints are the bend
    bones, not the twist bones between them; the wrists and ankles land on their targets."""
    arm = _fresh("mixamo")
    make(arm)
    rep = _retarget(_save(tmp_path / "other.blend"), cmu_log_path, tmp_path, "other")
    bones = rep["mapping"]["bones"]
    assert rep["mapping"]["convention"] == convention
    def unnumbered(names):  # the numbering is the export's
        return tuple(n.rstrip("0123456789") for n in names)

    assert unnumbered((bones["left_upper_arm"], bones["left_lower_arm"], bones["left_hand"])) == left_arm
    assert unnumbered((bones["right_upper_leg"], bones["right_lower_leg"])) == right_leg
    for eff in ("left_wrist", "right_wrist", "left_ankle", "right_ankle"):
        assert rep["residual_cm"][eff]["mean"] < 0.1, (eff, rep["residual_cm"])
    _assert_blender_agrees(rep)


def _bvh_without_head_end_site(src: str, dst: str) -> None:
    """The BVH with the Head joint's End Site taken out (it becomes a joint with no end)."""
    lines = open(src).read().split("\n")
    out, i, in_head = [], 0, False
    while i < len(lines):
        ln = lines[i]
        if ln.strip().startswith("JOINT"):
            in_head = ln.strip().split()[1] == "Head"
        if in_head and ln.strip() == "End Site":
            i += 4  # End Site, {, OFFSET, }
            continue
        out.append(ln)
        i += 1
    with open(dst, "w") as fh:
        fh.write("\n".join(out))


BARE_SKELETONS = {"CMU": "sample_rigs/mocap/cmu_01_01.bvh", "Biovision boxing": "tests/data/boxing_toes.bvh",
                  "DeepMimic (no clavicles)": "deepmimic:run"}  # see helpers.mocap_path


@pytest.mark.parametrize(("skeleton", "variant"), [
    *[(sk, v) for sk in BARE_SKELETONS for v in ("as armature-only FBX", "BVH without a head End Site")],
    ("CMU", "as BVH"), ("CMU", "long legs, as armature-only FBX")])
def test_bare_skeletons_scale_as_their_bvh_import(skeleton, variant, cmu_log_path, tmp_path):
    """A skeleton with no mesh: the floor comes from the joints (never a leaf bone's tail, which
    Blender's FBX importer invents) and the eyes from the head and shoulder joints, so the same
    skeleton scales the same whichever way it came in (within 2 %), and the report says which rule
    gave the floor and the eyes. Three skeletons: CMU's, a Biovision one, and DeepMimic's."""
    from helpers import long_legged_bvh, mocap_path

    from avatargo_addon.blender import rigio

    where = BARE_SKELETONS[skeleton]
    src = mocap_path(where)
    if variant.startswith("long legs"):
        src = str(tmp_path / "long.bvh")
        long_legged_bvh(mocap_path(where), src, 1.3)
    base = _retarget(src, cmu_log_path, tmp_path, "base")
    path = src
    if "FBX" in variant:
        rigio.reset_scene()
        arm = rigio.import_rig(src)
        for o in bpy.context.view_layer.objects:
            o.select_set(o == arm)
        path = str(tmp_path / "bare.fbx")
        bpy.ops.export_scene.fbx(filepath=path, use_selection=True, object_types={"ARMATURE"}, add_leaf_bones=False,
                                 bake_anim=False)
    elif "End Site" in variant:
        path = str(tmp_path / "nohead.bvh")
        _bvh_without_head_end_site(src, path)
    rep = _retarget(path, cmu_log_path, tmp_path, "v")
    assert abs(rep["scale"] - base["scale"]) / base["scale"] < 0.02, (rep["scale"], base["scale"])
    assert "joints" in rep["avatar"]["floor_rule"] and "head joint" in rep["avatar"]["eye_rule"]
    _assert_blender_agrees(rep)


def _two_characters(path) -> tuple[str, str]:
    """A .blend with two characters: the Mixamo-named sample rig (52 bones) and the CMU-named one (31)."""
    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    big = rigio.import_rig(RIGS["mixamo"])
    big.name = "Hero"
    bpy.ops.import_scene.fbx(filepath=RIGS["cmu"])
    small = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o != big)
    small.name = "Sidekick"
    small.location = (2.0, 0.0, 0.0)
    _save(path)
    return big.name, small.name


def test_a_file_with_two_characters_says_which_and_armature_picks_one(cmu_log_path, tmp_path):
    path = str(tmp_path / "two.blend")
    big, small = _two_characters(path)
    out = tmp_path / "o.bvh"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "--report", str(tmp_path / "a.json"))
    assert r.returncode == 0, r.stderr
    assert f"2 armatures in the file: using '{big}'" in r.stderr and "--armature NAME" in r.stderr, r.stderr
    assert json.loads((tmp_path / "a.json").read_text())["mapping"]["bones"]["left_hand"] == "mixamorig:LeftHand"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "--report", str(tmp_path / "b.json"),
                "--armature", small)
    assert r.returncode == 0, r.stderr
    rep = json.loads((tmp_path / "b.json").read_text())
    assert rep["mapping"]["bones"]["left_hand"] == "LeftHand" and "armatures in the file" not in r.stderr
    _assert_blender_agrees(rep)
    out.unlink()
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "--armature", "Nobody")
    assert r.returncode == 2 and not out.exists()
    assert r.stderr.strip().splitlines()[-1].endswith(f"no armature named 'Nobody' (the file has '{big}', '{small}')")
    r = run_cli("batch", path, cmu_log_path, "-o", str(tmp_path / "batch"), "--armature", small, "--workers", "1")
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "batch" / "batch_summary.json").read_text())
    assert [row["status"] for row in rows] == ["ok"], rows
    assert abs(rows[0]["scale"] - rep["scale"]) < 1e-5  # the sidekick's, not the hero's


def _rigify_rig(path, body: bool = False) -> None:
    """A rig generated by Rigify (Blender's own add-on) from its human meta-rig, saved alone: about
    700 bones, DEF- deform bones that copy ORG- and tweak bones, controls, mechanism bones. With
    ``body``, skinned as a user skins it: a mesh parented to the rig with an Armature modifier,
    deformed by the DEF bones only (here a tube around each, weighted to it)."""
    import addon_utils

    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    with rigio.quiet():
        addon_utils.enable("rigify", default_set=True)  # (its rig types register their parameters then)
        try:
            bpy.ops.object.armature_human_metarig_add()
            meta = bpy.context.active_object
            bpy.ops.pose.rigify_generate()
            bpy.data.objects.remove(meta)
            if body:
                _skin_deform_bones(next(o for o in bpy.data.objects if o.type == "ARMATURE"))
            _save(path)
        finally:
            addon_utils.disable("rigify", default_set=True)
            # Rigify 5.0 leaves its file-load handler behind when disabled; it then fails on every file loaded
            for h in [h for h in bpy.app.handlers.load_post if getattr(h, "__module__", "").startswith("rigify")]:
                bpy.app.handlers.load_post.remove(h)


def _skin_deform_bones(arm) -> None:
    """A body for ``arm``: an eight-sided tube along each deforming bone, weighted fully to it."""
    import bmesh
    from mathutils import Vector

    bm = bmesh.new()
    groups = []
    for b in arm.data.bones:
        if not b.use_deform:
            continue
        h, t = arm.matrix_world @ b.head_local, arm.matrix_world @ b.tail_local
        length = (t - h).length
        r = max(min(0.35 * length, 0.06), 0.008)
        first = len(bm.verts)
        made = bmesh.ops.create_cone(bm, cap_ends=True, segments=8, radius1=r, radius2=r, depth=length)
        turn = Vector((0.0, 0.0, 1.0)).rotation_difference((t - h).normalized())
        for v in made["verts"]:
            v.co = turn @ v.co + (h + t) / 2
        groups.append((b.name, list(range(first, len(bm.verts)))))
    me = bpy.data.meshes.new("body")
    bm.to_mesh(me)
    bm.free()
    ob = bpy.data.objects.new("body", me)
    bpy.context.scene.collection.objects.link(ob)
    for name, idx in groups:
        ob.vertex_groups.new(name=name).add(idx, 1.0, "REPLACE")
    ob.parent = arm
    ob.modifiers.new("Armature", "ARMATURE").object = arm


def test_a_skinned_rigify_rig_moves_its_body_with_the_deform_bones(cmu_log_path, tmp_path):
    """Rigify's generated rig skinned to its DEF bones: the floor and the eyes come from the body,
    stderr sums up the hundred muted constraints in one line (the report lists each), Blender
    puts the DEF bones where the solve does, and the body follows them: each hand's and foot's
    vertices, evaluated by Blender, keep their rest place on their bone within 0.5 mm."""
    path = tmp_path / "rigify_body.blend"
    _rigify_rig(path, body=True)
    out, rep_path = tmp_path / "rigify_body_out.blend", tmp_path / "rigify_body.json"
    r = run_cli("retarget", str(path), cmu_log_path, "-o", str(out), "--report", str(rep_path))
    assert r.returncode == 0, r.stderr
    rep = json.loads(rep_path.read_text())
    assert "mesh" in rep["avatar"]["floor_rule"], rep["avatar"]
    muted = [ln for ln in r.stderr.splitlines() if "constraints that would override" in ln]
    assert len(muted) == 1 and len(muted[0]) < 400, muted
    assert "(each in the report's rig_changes)" in muted[0]
    assert len(rep["rig_changes"]["muted_constraints"]) > 50
    _assert_blender_agrees(rep)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    body = bpy.data.objects["body"]
    to_arm = np.array(arm.matrix_world.inverted() @ body.matrix_world)  # the body's rest in armature space
    rest = np.array([list(v.co) + [1.0] for v in body.data.vertices]) @ to_arm.T
    members, on_bone = {}, {}
    for b in ("DEF-hand.L", "DEF-hand.R", "DEF-foot.L", "DEF-foot.R"):
        g = body.vertex_groups[b].index
        members[b] = [v.index for v in body.data.vertices if any(e.group == g for e in v.groups)]
        on_bone[b] = rest[members[b]] @ np.array(arm.data.bones[b].matrix_local.inverted()).T  # (n, 4)
    scene = bpy.context.scene
    worst = 0.0
    for f in range(1, scene.frame_end + 1, 50):
        scene.frame_set(f)
        ev = body.evaluated_get(bpy.context.evaluated_depsgraph_get())
        mw = np.array(ev.matrix_world)
        co = np.array([list(v.co) + [1.0] for v in ev.data.vertices]) @ mw.T
        for b, idx in members.items():
            want = on_bone[b] @ np.array(arm.matrix_world @ arm.pose.bones[b].matrix).T
            worst = max(worst, float(np.abs(co[idx, :3] - want[:, :3]).max()))
    assert worst < 5e-4, worst


def test_a_generated_rigify_rig_drives_its_deform_bones(cmu_log_path, tmp_path):
    """Rigify's generated rig: the limbs are its DEF- bones (not their ORG-, MCH- or twist copies),
    the head the ORG bone its DEF head copies, the hips the torso the legs and that spine share (not
    the root at the floor). Blender puts the DEF bones where the solve does, the DEF head follows,
    and the DEF thighs stay on the DEF pelvis."""
    path = tmp_path / "rigify.blend"
    _rigify_rig(path)
    rep = _retarget(str(path), cmu_log_path, tmp_path, "rigify")
    bones = rep["mapping"]["bones"]
    for side in ("L", "R"):
        s = "left" if side == "L" else "right"
        assert [bones[f"{s}_{r}"] for r in ("upper_arm", "lower_arm", "hand", "upper_leg", "lower_leg", "foot")] == [
            f"DEF-{b}.{side}" for b in ("upper_arm", "forearm", "hand", "thigh", "shin", "foot")]
    assert (bones["head"], bones["hips"]) == ("ORG-spine.006", "torso"), bones
    _assert_blender_agrees(rep)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "rigify_take.blend"))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    scene = bpy.context.scene
    rest = {b: arm.data.bones["DEF-spine"].matrix_local.inverted() @ arm.data.bones[b].head_local
            for b in ("DEF-thigh.L", "DEF-thigh.R")}
    for f in range(1, scene.frame_end + 1, 25):
        scene.frame_set(f)
        pb = arm.pose.bones
        assert (pb["DEF-spine.006"].head - pb["ORG-spine.006"].head).length * arm.scale[0] < 5e-4
        for b, r in rest.items():
            assert (pb["DEF-spine"].matrix.inverted() @ pb[b].head - r).length * arm.scale[0] < 5e-4


LYING = "the rig lies down (its head is 90 deg from straight above its hips; Blender's +Z is up)"
UPSIDE_DOWN = "the rig stands on its head (its head is 180 deg"


@pytest.mark.parametrize(("turn_deg", "needle"), [(90.0, LYING), (180.0, UPSIDE_DOWN)])
def test_a_rig_lying_down_or_upside_down_is_one_line(cmu_log_path, tmp_path, turn_deg, needle):
    """A character imported with the wrong axes (Y up read as Z up) or rotated onto its back was
    measured along the wrong axis: scaled 3.7 times too big, its wrists 3 cm off, without a word."""
    import math

    arm = _fresh("mixamo")
    arm.rotation_euler = (math.radians(turn_deg), 0.0, 0.0)
    path = _save(tmp_path / "lying.blend")
    out = tmp_path / "out.blend"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(out), "-q")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith("avatargo: error: lying.blend: ") and needle in r.stderr, r.stderr
    assert not out.exists()


def _skinned_to(arm, name: str, verts, faces, bone: str):
    """A mesh of its own (``name``) that ``arm`` deforms, every vertex on ``bone``."""
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(v) for v in verts], [], faces)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    vg = ob.vertex_groups.new(name=bone)
    vg.add(list(range(len(verts))), 1.0, "REPLACE")
    ob.modifiers.new("Armature", "ARMATURE").object = arm
    return ob


def _body_mesh(arm):
    return max((o for o in bpy.data.objects if o.type == "MESH"), key=lambda o: len(o.data.vertices))


def _world_z(ob) -> np.ndarray:
    co = np.empty(len(ob.data.vertices) * 3)
    ob.data.vertices.foreach_get("co", co)
    return (np.c_[co.reshape(-1, 3), np.ones(len(co) // 3)] @ np.array(ob.matrix_world).T)[:, 2]


def _cut_at(ob, z: float, keep_above: bool) -> None:
    """Delete ``ob``'s vertices below (or above) world height ``z``."""
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(ob.data)
    mw = np.array(ob.matrix_world)
    gone = [v for v in bm.verts if ((mw @ np.r_[v.co[:], 1.0])[2] < z) == keep_above]
    bmesh.ops.delete(bm, geom=gone, context="VERTS")
    bm.to_mesh(ob.data)
    bm.free()


@pytest.mark.parametrize("extra", ["a top hat", "a hair bun", "the head a mesh of its own"])
def test_a_hat_or_hair_of_its_own_does_not_make_the_avatar_smaller(cmu_log_path, tmp_path, extra):
    """The eyes come from the body's height: a hat (20 cm) or a bun of hair (8 cm) kept as a mesh of
    its own, skinned to the head, does not count for the top of the head (it used to scale the avatar
    down by the hat's height); a body whose head is a mesh of its own is measured to that head's top."""
    base = _retarget(_save_fresh("mixamo", tmp_path / "plain.blend"), cmu_log_path, tmp_path, "plain")
    arm = _fresh("mixamo")
    body = _body_mesh(arm)
    z = _world_z(body)
    top, head_z = float(z.max()), float((arm.matrix_world @ arm.data.bones["mixamorig:Head"].head_local)[2])
    if extra == "the head a mesh of its own":
        head = body.copy()
        head.data = body.data.copy()
        bpy.context.scene.collection.objects.link(head)
        _cut_at(body, head_z - 0.02, keep_above=False)  # the body ends at the neck
        _cut_at(head, head_z - 0.02, keep_above=True)
        assert _world_z(body).max() < head_z and abs(_world_z(head).max() - top) < 1e-6
    else:
        r, h = (0.11, 0.20) if extra == "a top hat" else (0.05, 0.08)
        ring = [(r * np.cos(a), r * np.sin(a)) for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
        x0, y0 = (float(c) for c in np.mean([body.matrix_world @ v.co for v in body.data.vertices
                                             if (body.matrix_world @ v.co)[2] > top - 0.05], axis=0)[:2])
        verts = [(x0 + x, y0 + y, top - 0.03) for x, y in ring] + [(x0 + x, y0 + y, top - 0.03 + h) for x, y in ring]
        faces = [(k, (k + 1) % 12, 12 + (k + 1) % 12, 12 + k) for k in range(12)] + [tuple(range(12, 24))]
        _skinned_to(arm, extra, verts, faces, "mixamorig:Head")
    rep = _retarget(_save(tmp_path / "variant.blend"), cmu_log_path, tmp_path, "variant")
    _assert_blender_agrees(rep)
    assert abs(rep["scale"] / base["scale"] - 1.0) < 0.002, (rep["scale"], base["scale"], rep["avatar"]["eye_rule"])
    assert ("left out" in rep["avatar"]["eye_rule"]) == (extra != "the head a mesh of its own"), rep["avatar"]


@pytest.mark.parametrize("where", ["at the floor", "30 cm in front"])
def test_eye_bones_where_no_eyes_are_are_left_out(cmu_log_path, tmp_path, where):
    """Eye bones an export left at the origin made the eye height 0 and the run stop ("the avatar's
    eye height is -0.000 m"); eye bones a face rig put 30 cm out (its aim controls) made the avatar
    look from there. They are left out, said so, and the eyes come from the mesh: the scale within
    1 % of the rig with its eye bones in place."""
    base = _retarget(_save_fresh("default", tmp_path / "plain.blend"), cmu_log_path, tmp_path, "plain")
    assert base["avatar"]["eye_rule"] == "the eye bones"
    arm = _fresh("default")
    eb = _edit(arm)
    for name in ("eye.L", "eye.R"):
        b = eb[name]
        shift = (0.0, 0.0, -b.head[2]) if where == "at the floor" else (0.0, -0.3, 0.0)
        for end in (b.head, b.tail):
            end += type(b.head)(shift)
    _object_mode()
    rep = _retarget(_save(tmp_path / "variant.blend"), cmu_log_path, tmp_path, "variant")
    _assert_blender_agrees(rep)
    rule = rep["avatar"]["eye_rule"]
    assert rule.startswith("0.935 of the mesh's height (the eye bones, ") and rule.endswith("left out)"), rule
    assert abs(rep["scale"] / base["scale"] - 1.0) < 0.01, (rep["scale"], base["scale"])
