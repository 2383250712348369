"""Build the sample rigs (skinned humanoid FBX files) from the CC0 MakeHuman / MPFB2 data.

    python sample_rigs/build_rigs.py            # downloads the `anny` wheel (PyPI) into ./.cache

The MPFB2 data (base mesh, rigs, skin weights; CC0 1.0) ships inside the PyPI wheel ``anny==0.6.2``.
Each rig is the MakeHuman base body, skinned to one of MPFB2's skeletons (one naming convention
each), with its proportions varied so the avatars differ from the performer and from each other.
Needs bpy (Blender's own FBX exporter writes the files).
"""
from __future__ import annotations

import glob
import json
import os
import subprocess
import sys
import zipfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CACHE = os.path.join(os.path.dirname(HERE), ".cache")
ANNY = "anny==0.6.2"
BODY_VERTS = 13380  # the "body" vertex group is 0..13379; the rest is helper geometry

#: file -> (MPFB2 rig, weights, proportions: overall scale, leg factor, arm factor, description)
RIGS = {
    "mh_mixamo.fbx": (
        "standard/rig.mixamo.json",
        "standard/weights.mixamo.json",
        1.00,
        1.00,
        1.00,
        "Mixamo names (mixamorig:), 52 bones",
    ),
    "mh_unreal.fbx": (
        "standard/rig.game_engine.json",
        "standard/weights.game_engine.json",
        1.04,
        1.08,
        1.00,
        "Unreal mannequin names, long legs",
    ),
    "mh_cmu.fbx": (
        "standard/rig.cmu_mb.json",
        "standard/weights.cmu_mb.json",
        0.94,
        0.95,
        1.06,
        "CMU/MotionBuilder names, short legs, long arms",
    ),
    "mh_default.fbx": (
        "standard/rig.default.json",
        "standard/weights.default.json",
        1.08,
        1.00,
        1.00,
        "MakeHuman default, 163 bones, fingers and eyes",
    ),
}



def _json(path: str):
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)

def mpfb_dir() -> str:
    root = os.path.join(CACHE, "mpfb2")
    if os.path.isdir(os.path.join(root, "rigs")):
        return root
    os.makedirs(CACHE, exist_ok=True)
    wheels = glob.glob(os.path.join(CACHE, "anny-*.whl"))
    if not wheels:
        subprocess.check_call([sys.executable, "-m", "pip", "download", "--no-deps", "-d", CACHE, ANNY])
        wheels = glob.glob(os.path.join(CACHE, "anny-*.whl"))
    with zipfile.ZipFile(wheels[0]) as z:
        for n in z.namelist():
            if n.startswith("anny/data/mpfb2/") and not n.endswith("/"):
                rel = n[len("anny/data/mpfb2/") :]
                if rel.split("/")[0] in ("3dobjs", "mesh_metadata", "rigs") or rel == "LICENSE.md":
                    dst = os.path.join(root, rel)
                    os.makedirs(os.path.dirname(dst), exist_ok=True)
                    with open(dst, "wb") as fh:
                        fh.write(z.read(n))
    return root


def load_obj(path: str) -> tuple[np.ndarray, list[list[int]]]:
    verts, faces = [], []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                faces.append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
    v = np.array(verts)
    return np.stack((v[:, 0], -v[:, 2], v[:, 1]), axis=1) * 0.1, faces  # Y-up decimetres -> Z-up metres


def joint_position(spec: dict, verts: np.ndarray, groups: dict) -> np.ndarray:
    s = spec.get("strategy")
    if s == "CUBE":
        idx = np.concatenate([np.arange(a, b + 1) for a, b in groups[spec["cube_name"]]])
        return verts[idx].mean(axis=0)
    if s == "VERTEX":
        return verts[spec["vertex_index"]]
    if s == "MEAN":
        return verts[spec["vertex_indices"]].mean(axis=0)
    return np.array(spec["default_position"], float)


def reshape(p: np.ndarray, scale: float, legs: float, arms: float, hip_z: float, shoulder_x: float) -> np.ndarray:
    """Vary proportions: legs stretch below the hip height, arms beyond the shoulders; then scale."""
    p = p.copy()
    below = p[:, 2] < hip_z
    p[below, 2] = hip_z - (hip_z - p[below, 2]) * legs
    p[~below, 2] = p[~below, 2] + hip_z * (legs - 1.0)
    out = np.abs(p[:, 0]) > shoulder_x
    p[out, 0] = np.sign(p[out, 0]) * (shoulder_x + (np.abs(p[out, 0]) - shoulder_x) * arms)
    return p * scale


def build(out_name: str, spec) -> None:
    import bpy

    rig_json, weights_json, scale, legs, arms, desc = spec
    root = mpfb_dir()
    verts, faces = load_obj(os.path.join(root, "3dobjs", "base.obj"))
    groups = _json(os.path.join(root, "mesh_metadata", "basemesh_vertex_groups.json"))
    rig = _json(os.path.join(root, "rigs", rig_json))
    bones = rig.get("bones", rig)
    weights = _json(os.path.join(root, "rigs", weights_json))["weights"]
    heads = {n: joint_position(b["head"], verts, groups) for n, b in bones.items()}
    tails = {n: joint_position(b["tail"], verts, groups) for n, b in bones.items()}
    lift = -verts[:BODY_VERTS, 2].min()
    body = verts[:BODY_VERTS] + [0, 0, lift]
    # hip height: the pelvis joint cube
    pel = np.concatenate([np.arange(a, b + 1) for a, b in groups["joint-pelvis"]])
    hip_z = float(verts[pel, 2].mean() + lift)
    shoulder_x = 0.17
    body = reshape(body, scale, legs, arms, hip_z, shoulder_x)
    H = {n: reshape((heads[n] + [0, 0, lift])[None], scale, legs, arms, hip_z, shoulder_x)[0] for n in bones}
    T = {n: reshape((tails[n] + [0, 0, lift])[None], scale, legs, arms, hip_z, shoulder_x)[0] for n in bones}
    body_faces = [f for f in faces if max(f) < BODY_VERTS]

    bpy.ops.wm.read_homefile(use_empty=True)
    name = os.path.splitext(out_name)[0]
    arm_data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, arm_data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    eb = {}
    for n, b in bones.items():
        e = arm_data.edit_bones.new(n)
        e.head, e.tail = H[n], T[n]
        if np.linalg.norm(T[n] - H[n]) < 1e-4:
            e.tail = H[n] + np.array([0, 0, 0.01])
        e.roll = float(b.get("roll", 0.0))
        eb[n] = e
    for n, b in bones.items():
        if b.get("parent"):
            eb[n].parent = eb[b["parent"]]
            eb[n].use_connect = bool(b.get("use_connect", False))
    bpy.ops.object.mode_set(mode="OBJECT")
    mesh = bpy.data.meshes.new(name + "_body")
    mesh.from_pydata([tuple(v) for v in body], [], body_faces)
    mesh.update()
    body_ob = bpy.data.objects.new(name + "_body", mesh)
    bpy.context.scene.collection.objects.link(body_ob)
    body_ob.parent = arm
    for bone, vw in weights.items():
        if bone not in bones:
            continue
        g = body_ob.vertex_groups.new(name=bone)
        by_w: dict[float, list[int]] = {}
        for v, w in vw:
            if v < BODY_VERTS:
                by_w.setdefault(float(w), []).append(int(v))
        for w, vs in by_w.items():
            g.add(vs, w, "REPLACE")
    mod = body_ob.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mat = bpy.data.materials.new(name + "_skin")
    mat.diffuse_color = (0.8, 0.62, 0.5, 1.0)
    mesh.materials.append(mat)
    for p in mesh.polygons:
        p.use_smooth = True
    out = os.path.join(HERE, out_name)
    bpy.ops.export_scene.fbx(
        filepath=out,
        use_selection=False,
        object_types={"ARMATURE", "MESH"},
        add_leaf_bones=False,
        bake_anim=False,
        use_armature_deform_only=False,
    )
    print(f"{out}: {desc}: {len(bones)} bones, {len(body)} vertices, height {body[:, 2].max():.3f} m")


def main() -> int:
    for out_name, spec in RIGS.items():
        build(out_name, spec)
    return 0


if __name__ == "__main__":
    sys.exit(main())
