"""Rig import through Blender's importers (FBX, glTF, BVH, .blend) and the computed T-pose."""
import json
import os

import numpy as np
import pytest
from conftest import CMU_CLIP, RIGS, run_cli
from helpers import under_reference_root, z_up_bvh


def load(path):
    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    arm = rigio.import_rig(path)
    rig = rigio.rig_from_object(arm)
    rig.map()
    return arm, rig


@pytest.mark.parametrize("name", sorted(RIGS))
def test_a_pose_rigs_get_a_t_pose_arms_level_legs_straight(name):
    from avatargo_addon.core.skeleton import UP, compute_tpose

    _, rig = load(RIGS[name])
    tp = compute_tpose(rig)
    for side, sign in (("left", -1.0), ("right", 1.0)):
        ua, la, hd = (tp.pos[rig.idx(f"{side}_{r}")] for r in ("upper_arm", "lower_arm", "hand"))
        rest_arm = rig.rest_pos[rig.idx(f"{side}_lower_arm")] - rig.rest_pos[rig.idx(f"{side}_upper_arm")]
        assert np.degrees(np.arcsin(abs(rest_arm[2]) / np.linalg.norm(rest_arm))) > 20  # an A-pose at rest
        for a, b in ((ua, la), (la, hd)):
            d = (b - a) / np.linalg.norm(b - a)
            assert np.degrees(np.arccos(np.clip(d @ (sign * tp.right), -1, 1))) < 0.5
        ul, ll, ft = (tp.pos[rig.idx(f"{side}_{r}")] for r in ("upper_leg", "lower_leg", "foot"))
        for a, b in ((ul, ll), (ll, ft)):
            d = (b - a) / np.linalg.norm(b - a)
            assert np.degrees(np.arccos(np.clip(-d @ UP, -1, 1))) < 0.5
    # bone lengths are kept
    for b in range(len(rig.names)):
        p = rig.parents[b]
        if p >= 0:
            assert np.linalg.norm(tp.pos[b] - tp.pos[p]) == pytest.approx(
                np.linalg.norm(rig.rest_pos[b] - rig.rest_pos[p]), abs=1e-6
            )
    assert 1.3 < tp.eye_height < 1.8


def test_a_t_pose_rig_is_left_as_it_is():
    from avatargo_addon.core.skeleton import compute_tpose

    _, rig = load(CMU_CLIP)
    tp = compute_tpose(rig)
    arms = [rig.idx(f"{s}_{r}") for s in ("left", "right") for r in ("upper_arm", "lower_arm", "hand")]
    assert np.abs(tp.pos[arms] - rig.rest_pos[arms]).max() < 0.01


@pytest.mark.parametrize("ext", [".glb", ".blend"])
def test_gltf_and_blend_rigs_import_and_retarget(tmp_path, cmu_log_path, ext):
    import bpy

    load(RIGS["unreal"])
    path = str(tmp_path / f"rig{ext}")
    if ext == ".glb":
        bpy.ops.export_scene.gltf(filepath=path, export_format="GLB")
    else:
        bpy.ops.wm.save_as_mainfile(filepath=path)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(tmp_path / "out.blend"), "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    base = tmp_path / "fbx.json"
    assert run_cli("retarget", RIGS["unreal"], cmu_log_path, "-o", str(tmp_path / "fbx.blend"), "--report", str(base),
                   "-q").returncode == 0
    got, want = json.load(open(rep)), json.load(open(base))
    # the same rig through another format: the same mapping, scale and motion, as Blender evaluates it
    assert got["mapping"]["bones"] == want["mapping"]["bones"]
    assert abs(got["scale"] - want["scale"]) < 1e-3 * want["scale"]
    assert max(got["blender_check"]["max_mm"].values()) <= 0.5, got["blender_check"]
    for eff in ("left_wrist", "right_ankle", "head"):
        assert abs(got["residual_cm"][eff]["mean"] - want["residual_cm"][eff]["mean"]) < 0.2, eff


def test_mixamo_prefixes_of_any_number_map(tmp_path):
    from avatargo_addon.core.humanoid import map_humanoid

    _, rig = load(RIGS["mixamo"])
    info = rig.info
    info.names = [n.replace("mixamorig:", "mixamorig12:") for n in info.names]
    hm = map_humanoid(info)
    assert hm.convention == "mixamo" and info.names[hm.roles["left_hand"]] == "mixamorig12:LeftHand"


def test_demo_runs_without_rendering(tmp_path):
    r = run_cli("demo", "-o", str(tmp_path), "--no-render")
    assert r.returncode == 0, r.stderr
    assert "exact offsets: error vs the performer's joints" in r.stdout
    assert "live (the add-on's tick on the replayed log)" in r.stdout and "calibration the same as batch" in r.stdout
    for f in (
        "avatar_exact.blend",
        "avatar_fixed.blend",
        "avatar_exact.fbx",
        "report_exact.json",
        "report_fixed.json",
        "residuals_exact_vs_fixed.png",
        "live_take.csv",
        "live_take.calibration.json",
    ):
        assert (tmp_path / f).stat().st_size > 1000, f


@pytest.mark.parametrize("cmd", [["demo", "--no-render"], ["batch", RIGS["mixamo"], "take.csv"], ["build-extension"]])
def test_an_output_folder_that_is_a_file_is_one_line(tmp_path, cmd):
    """``demo -o hero.fbx`` (a file where the folder goes), and the same for batch and
    build-extension, ended in an internal error; the file is left as it was."""
    f = tmp_path / "hero.fbx"
    f.write_bytes(b"mine")
    (tmp_path / "take.csv").write_text("")
    r = run_cli(*cmd, "-o", str(f), cwd=str(tmp_path))
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1] == (
        f"avatargo: error: {f}: a file, not a folder (-o names the folder to write into)"), r.stderr
    assert f.read_bytes() == b"mine"


def test_bench_seconds_out_of_range_is_one_line():
    r = run_cli("bench", "--seconds", "-5")
    assert r.returncode == 2 and "--seconds -5: must be between 1 and 3600" in r.stderr, r.stderr


def test_an_armature_object_with_rotation_and_centimetre_scale_gives_the_same_motion(tmp_path, cmu_log_path):
    """Like an FBX from a Y-up, centimetre tool: the object is rotated 90 degrees and scaled 0.01."""
    import bpy
    from mathutils import Matrix

    from avatargo_addon.blender import retarget
    from avatargo_addon.blender.retarget import joint_world_positions
    from avatargo_addon.core.batch import Options

    arm, _ = load(RIGS["mixamo"])
    m = Matrix.Rotation(np.radians(90.0), 4, "X") @ Matrix.Diagonal((0.01, 0.01, 0.01, 1.0))
    arm.data.transform(m.inverted())  # bone data in centimetres, Y up ...
    arm.matrix_world = m  # ... and the object puts it back: the world is unchanged
    bpy.context.view_layer.update()
    for ob in bpy.data.objects:
        if ob.type == "MESH":
            ob.data.transform(m.inverted())
            ob.matrix_world = m
    odd = str(tmp_path / "cm_rig.blend")
    bpy.ops.wm.save_as_mainfile(filepath=odd)
    runs = {}
    for name, rig in (("plain", RIGS["mixamo"]), ("cm", odd)):
        out = str(tmp_path / f"{name}.blend")
        runs[name] = retarget.run(rig, cmu_log_path, out, Options(quiet=True))
        bpy.ops.wm.open_mainfile(filepath=out)
        a = next(o for o in bpy.data.objects if o.type == "ARMATURE")
        bones = [
            a.data.bones[i].name for i in (runs[name].rig.idx(r) for r in ("hips", "left_hand", "right_foot", "head"))
        ]
        runs[name] = (runs[name], joint_world_positions(a, bones, [1, 200, 400]))
    assert runs["cm"][0].report["scale"] == pytest.approx(runs["plain"][0].report["scale"], rel=1e-4)
    assert np.abs(runs["cm"][1] - runs["plain"][1]).max() < 1e-3


@pytest.mark.parametrize(("root_offset", "reference"), [(None, False), ("12.5 20.0 -7.25", False), (None, True)],
                         ids=["as CMU ships it", "root OFFSET not zero", "hips under a still Reference root"])
def test_our_bvh_reader_agrees_with_blenders_bvh_importer(cmu_clip, root_offset, reference, tmp_path):
    """The synthesiser's forward kinematics and Blender's importer put every joint at the same place,
    also when the root's OFFSET is not zero (its position channels then still give its place: a
    reader adding the two puts the performer a metre up in the air), and when the hips, with their
    position channels, hang under a still root (a reader moving the root alone never moves them)."""
    import bpy

    from avatargo_addon.blender import rigio
    from avatargo_addon.blender.retarget import joint_world_positions
    from avatargo_addon.core.bvh import fk_world, guess_unit, local_rotations, read_bvh

    path = CMU_CLIP
    clip = cmu_clip
    if root_offset is not None:
        text = open(CMU_CLIP).read()
        first = text.index("OFFSET")
        end = text.index("\n", first)
        path = str(tmp_path / "shifted_root.bvh")
        with open(path, "w") as fh:
            fh.write(text[:first] + "OFFSET " + root_offset + text[end:])
        clip = read_bvh(path)
        assert np.allclose(clip.offsets[0], [float(x) for x in root_offset.split()])
    if reference:
        path = str(tmp_path / "reference_root.bvh")
        under_reference_root(CMU_CLIP, path)
        clip = read_bvh(path)
        assert clip.names[:2] == ["Reference", "Hips"] and clip.movers == [0, 1]
    rigio.reset_scene()
    unit = guess_unit(cmu_clip)[1]
    bpy.ops.import_anim.bvh(filepath=path, global_scale=unit, rotate_mode="NATIVE", use_fps_scale=False)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    frames = [1, 500, 1400, 2700]
    got = joint_world_positions(arm, clip.names, frames)
    lq, rt = local_rotations(clip, np.array(frames) - 1)
    want, _ = fk_world(clip, lq, rt, unit)
    assert np.abs(got - want).max() < 1e-4


def _with_vrm_humanoid(glb: str, out: str, bones: dict[str, str], version: str) -> None:
    """Write the GLB ``glb`` to ``out`` with a VRM humanoid (``version`` "0.x" or "1.0") that names
    ``bones`` (VRM bone -> node name), as VRoid Studio's exports carry it."""
    import struct

    data = open(glb, "rb").read()
    n = struct.unpack("<I", data[12:16])[0]
    doc, rest = json.loads(data[20:20 + n]), data[20 + n:]
    node = {nd.get("name"): i for i, nd in enumerate(doc["nodes"])}
    if version == "0.x":
        ext = {"VRM": {"humanoid": {"humanBones": [{"bone": b, "node": node[v]} for b, v in bones.items()]}}}
    else:
        ext = {"VRMC_vrm": {"specVersion": "1.0", "humanoid": {"humanBones": {b: {"node": node[v]} for b, v in
                                                                               bones.items()}}}}
    doc.setdefault("extensions", {}).update(ext)
    doc.setdefault("extensionsUsed", []).extend(ext)
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<I", len(js)) + b"JSON" + js + rest
    with open(out, "wb") as fh:
        fh.write(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)


@pytest.mark.parametrize("version", ["0.x", "1.0"])
def test_a_vrm_avatar_maps_by_the_humanoid_it_declares(tmp_path, cmu_log_path, version):
    """A VRM file (a glTF binary whose extension names each humanoid bone's node, VRM 0.x or 1.0),
    its bones under names no convention knows: the tool maps it by its declaration, roles the VRM
    leaves out by the rig's structure, and bakes it where Blender puts it. Its fingers too: each
    hand also carries a prop rigged like a finger (a sixth chain as long as the fingers), so their
    place alone would give none."""
    import bpy

    from avatargo_addon.core.vrm import FINGER_PARTS, VRM_FINGERS, VRM_ROLES

    arm, rig = load(RIGS["mixamo"])
    truth = rig.hmap.as_names()
    fingers = {side: {f: [rig.names[b] for b in c] for f, c in chains.items()}
               for side, chains in rig.hmap.fingers.items()}
    assert all(len(fingers[side]) == 5 for side in ("left", "right"))
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for side in ("left", "right"):
        parent = hand = arm.data.edit_bones[truth[f"{side}_hand"]]
        step = (hand.tail - hand.head) * 0.3
        for k in range(len(fingers[side]["index"])):  # as many bones as a finger
            prop = arm.data.edit_bones.new(f"prop_{side}_{k}")
            prop.head, prop.tail, prop.parent = hand.head + step * k, hand.head + step * (k + 1), parent
            parent = prop
    bpy.ops.object.mode_set(mode="OBJECT")
    old_names = [b.name for b in arm.data.bones]
    for i, b in enumerate(arm.data.bones):
        b.name = f"Knochen{i:03d}"  # (German for bone)
    renamed = {old: b.name for old, b in zip(old_names, arm.data.bones)}
    glb = str(tmp_path / "avatar.glb")
    bpy.ops.export_scene.gltf(filepath=glb, export_format="GLB")
    vrm_name = {role: name for name, role in VRM_ROLES.items()}
    declared = {vrm_name[r]: renamed[b] for r, b in truth.items() if r in vrm_name and not r.endswith("toes")}
    for side, chains in fingers.items():
        for f, chain in chains.items():
            parts = FINGER_PARTS[1:] if f != "thumb" or version == "0.x" else FINGER_PARTS[:2] + FINGER_PARTS[3:]
            declared.update({f"{side}{VRM_FINGERS[f]}{part}": renamed[b] for part, b in zip(parts, chain)})
    path = str(tmp_path / "avatar.vrm")
    _with_vrm_humanoid(glb, path, declared, version)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", path, cmu_log_path, "-o", str(tmp_path / "out.blend"), "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    got = json.load(open(rep))
    assert got["mapping"]["convention"] == "vrm"
    want = {r: renamed[b] for r, b in truth.items()}
    assert {r: b for r, b in got["mapping"]["bones"].items() if r in want} == want
    assert got["mapping"]["fingers"] == {side: {f: [renamed[b] for b in c] for f, c in chains.items()}
                                         for side, chains in fingers.items()}
    assert got["fingers"]["solved"] and got["fingers"]["joints"] == 30, got["fingers"]
    assert max(got["blender_check"]["max_mm"].values()) <= 0.5, got["blender_check"]


def test_a_vrm_declaration_that_cannot_be_read_is_left_aside(tmp_path):
    """A damaged or odd declaration gives no bone map (the names and the structure then map the rig),
    never an error of its own."""
    import struct

    from avatargo_addon.core.vrm import vrm_humanoid

    def glb(doc) -> str:
        js = json.dumps(doc).encode()
        p = tmp_path / f"a{len(list(tmp_path.iterdir()))}.vrm"
        p.write_bytes(b"glTF" + struct.pack("<II", 2, 20 + len(js)) + struct.pack("<I", len(js)) + b"JSON" + js)
        return str(p)

    nodes = [{"name": "Hips"}, {"name": "Head"}]
    assert vrm_humanoid(glb({"nodes": nodes, "extensions": {"VRM": {"humanoid": {"humanBones": [
        {"bone": "hips", "node": 0}, {"bone": "head", "node": 7}, {"bone": "tail", "node": 1},
        {"bone": "neck", "node": True}, "x"]}}}})) == {"hips": "Hips"}
    for odd in ({"nodes": nodes, "extensions": {"VRM": {"humanoid": {"humanBones": {"hips": 0}}}}},
                {"nodes": {"0": "Hips"},
                 "extensions": {"VRMC_vrm": {"humanoid": {"humanBones": {"hips": {"node": 0}}}}}},
                {"nodes": nodes, "extensions": []}, [1, 2]):
        assert vrm_humanoid(glb(odd)) == {}
    for raw in (b"glTF\x02\x00\x00\x00", b"glTF" + b"\xff" * 40, b"{not json", b""):
        p = tmp_path / "raw.vrm"
        p.write_bytes(raw)
        assert vrm_humanoid(str(p)) == {}
    assert vrm_humanoid(str(tmp_path / "missing.vrm")) == {}


@pytest.mark.parametrize("layout", ["z_up", "reference_root"])
def test_a_clip_as_other_exporters_write_it_is_the_same_clip(tmp_path, layout):
    """A BVH clip written Z up, or with its hips under a still ``Reference`` root (as some exporters
    write them) is the same clip: the synthesiser makes the same log from it as from the original,
    byte for byte, and as a rig Blender's importer (told Z up for the first) puts every joint where
    it puts the original's; the original is not taken for a Z-up clip."""
    from avatargo_addon.blender import rigio
    from avatargo_addon.blender.retarget import joint_world_positions
    from avatargo_addon.core.bvh import read_bvh

    (tmp_path / "v").mkdir()
    other = str(tmp_path / "v" / os.path.basename(CMU_CLIP))  # the same name: the logs name their clip
    (z_up_bvh if layout == "z_up" else under_reference_root)(CMU_CLIP, other)
    assert read_bvh(other).up == ("Z" if layout == "z_up" else "Y") and read_bvh(CMU_CLIP).up == "Y"
    logs = []
    for k, clip in enumerate((CMU_CLIP, other)):
        out = tmp_path / f"{k}.csv"
        r = run_cli("synth", clip, "-o", str(out), "--seconds", "4")
        assert r.returncode == 0, r.stderr
        logs.append(out.read_text())
    assert logs[0] == logs[1]
    frames = [1, 500, 1400]
    bones = read_bvh(CMU_CLIP).names
    got = []
    for clip in (CMU_CLIP, other):
        rigio.reset_scene()
        got.append(joint_world_positions(rigio.import_rig(clip), bones, frames))
    assert np.abs(got[0] - got[1]).max() < 1e-4
    assert 1.4 < got[1][0, :, 2].max() < 1.9  # standing: the head a person's height above the floor
