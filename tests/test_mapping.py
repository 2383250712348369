"""Humanoid mapping across naming conventions, structural fallback, overrides and refusals (no bpy)."""
import numpy as np
import pytest

from avatargo_addon.core.errors import MappingError
from avatargo_addon.core.humanoid import REQUIRED, BoneInfo, map_humanoid

# A generic humanoid (Blender: Z up, facing -Y, its left at +X): key -> (parent key, head, tail)
L = {
    "upper_leg": ("hips", (0.1, 0, 0.95), (0.1, 0, 0.5)),
    "lower_leg": ("upper_leg", (0.1, 0, 0.5), (0.1, 0, 0.08)),
    "foot": ("lower_leg", (0.1, 0, 0.08), (0.1, -0.12, 0.02)),
    "toes": ("foot", (0.1, -0.12, 0.02), (0.1, -0.2, 0.02)),
    "shoulder": ("chest", (0.05, 0, 1.45), (0.18, 0, 1.45)),
    "upper_arm": ("shoulder", (0.18, 0, 1.45), (0.45, 0, 1.45)),
    "lower_arm": ("upper_arm", (0.45, 0, 1.45), (0.7, 0, 1.45)),
    "hand": ("lower_arm", (0.7, 0, 1.45), (0.78, 0, 1.45)),
    "index1": ("hand", (0.78, -0.02, 1.45), (0.82, -0.02, 1.45)),
    "index2": ("index1", (0.82, -0.02, 1.45), (0.85, -0.02, 1.45)),
    "index3": ("index2", (0.85, -0.02, 1.45), (0.87, -0.02, 1.45)),
    "thumb1": ("hand", (0.74, -0.04, 1.44), (0.77, -0.06, 1.44)),
    "thumb2": ("thumb1", (0.77, -0.06, 1.44), (0.79, -0.07, 1.44)),
    "thumb3": ("thumb2", (0.79, -0.07, 1.44), (0.81, -0.08, 1.44)),
}
CENTRE = {
    "hips": (None, (0, 0, 1.0), (0, 0, 1.1)),
    "spine": ("hips", (0, 0, 1.1), (0, 0, 1.3)),
    "chest": ("spine", (0, 0, 1.3), (0, 0, 1.5)),
    "neck": ("chest", (0, 0, 1.5), (0, 0, 1.6)),
    "head": ("neck", (0, 0, 1.6), (0, 0, 1.8)),
}

CONV = {
    "mixamo": (
        {
            "hips": "mixamorig:Hips",
            "spine": "mixamorig:Spine",
            "chest": "mixamorig:Spine1",
            "neck": "mixamorig:Neck",
            "head": "mixamorig:Head",
        },
        {
            "upper_leg": "mixamorig:{S}UpLeg",
            "lower_leg": "mixamorig:{S}Leg",
            "foot": "mixamorig:{S}Foot",
            "toes": "mixamorig:{S}ToeBase",
            "shoulder": "mixamorig:{S}Shoulder",
            "upper_arm": "mixamorig:{S}Arm",
            "lower_arm": "mixamorig:{S}ForeArm",
            "hand": "mixamorig:{S}Hand",
            "index1": "mixamorig:{S}HandIndex1",
            "index2": "mixamorig:{S}HandIndex2",
            "index3": "mixamorig:{S}HandIndex3",
            "thumb1": "mixamorig:{S}HandThumb1",
            "thumb2": "mixamorig:{S}HandThumb2",
            "thumb3": "mixamorig:{S}HandThumb3",
        },
        {"left": "Left", "right": "Right"},
    ),
    "unity": (
        {"hips": "Hips", "spine": "Spine", "chest": "Chest", "neck": "Neck", "head": "Head"},
        {
            "upper_leg": "{S}UpperLeg",
            "lower_leg": "{S}LowerLeg",
            "foot": "{S}Foot",
            "toes": "{S}Toes",
            "shoulder": "{S}Shoulder",
            "upper_arm": "{S}UpperArm",
            "lower_arm": "{S}LowerArm",
            "hand": "{S}Hand",
            "index1": "{S}IndexProximal",
            "index2": "{S}IndexIntermediate",
            "index3": "{S}IndexDistal",
            "thumb1": "{S}ThumbProximal",
            "thumb2": "{S}ThumbIntermediate",
            "thumb3": "{S}ThumbDistal",
        },
        {"left": "Left", "right": "Right"},
    ),
    "unreal": (
        {"hips": "pelvis", "spine": "spine_01", "chest": "spine_02", "neck": "neck_01", "head": "head"},
        {
            "upper_leg": "thigh_{S}",
            "lower_leg": "calf_{S}",
            "foot": "foot_{S}",
            "toes": "ball_{S}",
            "shoulder": "clavicle_{S}",
            "upper_arm": "upperarm_{S}",
            "lower_arm": "lowerarm_{S}",
            "hand": "hand_{S}",
            "index1": "index_01_{S}",
            "index2": "index_02_{S}",
            "index3": "index_03_{S}",
            "thumb1": "thumb_01_{S}",
            "thumb2": "thumb_02_{S}",
            "thumb3": "thumb_03_{S}",
        },
        {"left": "l", "right": "r"},
    ),
    "rigify_def": (
        {
            "hips": "DEF-spine",
            "spine": "DEF-spine.001",
            "chest": "DEF-spine.003",
            "neck": "DEF-spine.004",
            "head": "DEF-spine.006",
        },
        {
            "upper_leg": "DEF-thigh.{S}",
            "lower_leg": "DEF-shin.{S}",
            "foot": "DEF-foot.{S}",
            "toes": "DEF-toe.{S}",
            "shoulder": "DEF-shoulder.{S}",
            "upper_arm": "DEF-upper_arm.{S}",
            "lower_arm": "DEF-forearm.{S}",
            "hand": "DEF-hand.{S}",
            "index1": "DEF-f_index.01.{S}",
            "index2": "DEF-f_index.02.{S}",
            "index3": "DEF-f_index.03.{S}",
            "thumb1": "DEF-thumb.01.{S}",
            "thumb2": "DEF-thumb.02.{S}",
            "thumb3": "DEF-thumb.03.{S}",
        },
        {"left": "L", "right": "R"},
    ),
    "rigify_metarig": (
        {"hips": "spine", "spine": "spine.001", "chest": "spine.003", "neck": "spine.004", "head": "spine.006"},
        {
            "upper_leg": "thigh.{S}",
            "lower_leg": "shin.{S}",
            "foot": "foot.{S}",
            "toes": "toe.{S}",
            "shoulder": "shoulder.{S}",
            "upper_arm": "upper_arm.{S}",
            "lower_arm": "forearm.{S}",
            "hand": "hand.{S}",
            "index1": "f_index.01.{S}",
            "index2": "f_index.02.{S}",
            "index3": "f_index.03.{S}",
            "thumb1": "thumb.01.{S}",
            "thumb2": "thumb.02.{S}",
            "thumb3": "thumb.03.{S}",
        },
        {"left": "L", "right": "R"},
    ),
    "makehuman": (
        {"hips": "root", "spine": "spine05", "chest": "spine03", "neck": "neck01", "head": "head"},
        {
            "upper_leg": "upperleg01.{S}",
            "lower_leg": "lowerleg01.{S}",
            "foot": "foot.{S}",
            "toes": "toe1-1.{S}",
            "shoulder": "clavicle.{S}",
            "upper_arm": "upperarm01.{S}",
            "lower_arm": "lowerarm01.{S}",
            "hand": "wrist.{S}",
            "index1": "finger2-1.{S}",
            "index2": "finger2-2.{S}",
            "index3": "finger2-3.{S}",
            "thumb1": "finger1-1.{S}",
            "thumb2": "finger1-2.{S}",
            "thumb3": "finger1-3.{S}",
        },
        {"left": "L", "right": "R"},
    ),
    "cmu": (
        {"hips": "Hips", "spine": "LowerBack", "chest": "Spine1", "neck": "Neck", "head": "Head"},
        {
            "upper_leg": "{S}UpLeg",
            "lower_leg": "{S}Leg",
            "foot": "{S}Foot",
            "toes": "{S}ToeBase",
            "shoulder": "{S}Shoulder",
            "upper_arm": "{S}Arm",
            "lower_arm": "{S}ForeArm",
            "hand": "{S}Hand",
            "index1": "{S}FingerBase",
            "index2": "{S}HandFinger1",
            "index3": "{S}HandFinger1_end",
            "thumb1": "{s}Thumb",
            "thumb2": "{s}Thumb_2",
            "thumb3": "{s}Thumb_3",
        },
        {"left": "Left", "right": "Right", "l": "L", "r": "R"},
    ),
    "biovision": (
        {"hips": "Hips", "spine": "Ab", "chest": "Chest", "neck": "Neck", "head": "Head"},
        {
            "upper_leg": "{S}Hip",
            "lower_leg": "{S}Knee",
            "foot": "{S}Ankle",
            "toes": "{S}Toe",
            "shoulder": "{S}Collar",
            "upper_arm": "{S}Shoulder",
            "lower_arm": "{S}Elbow",
            "hand": "{S}Wrist",
            "index1": "{S}Index1",
            "index2": "{S}Index2",
            "index3": "{S}Index3",
            "thumb1": "{S}Thumb1",
            "thumb2": "{S}Thumb2",
            "thumb3": "{S}Thumb3",
        },
        {"left": "Left", "right": "Right"},
    ),
    "vrm": (
        {
            "hips": "J_Bip_C_Hips",
            "spine": "J_Bip_C_Spine",
            "chest": "J_Bip_C_Chest",
            "neck": "J_Bip_C_Neck",
            "head": "J_Bip_C_Head",
        },
        {
            "upper_leg": "J_Bip_{S}_UpperLeg",
            "lower_leg": "J_Bip_{S}_LowerLeg",
            "foot": "J_Bip_{S}_Foot",
            "toes": "J_Bip_{S}_ToeBase",
            "shoulder": "J_Bip_{S}_Shoulder",
            "upper_arm": "J_Bip_{S}_UpperArm",
            "lower_arm": "J_Bip_{S}_LowerArm",
            "hand": "J_Bip_{S}_Hand",
            "index1": "J_Bip_{S}_Index1",
            "index2": "J_Bip_{S}_Index2",
            "index3": "J_Bip_{S}_Index3",
            "thumb1": "J_Bip_{S}_Thumb1",
            "thumb2": "J_Bip_{S}_Thumb2",
            "thumb3": "J_Bip_{S}_Thumb3",
        },
        {"left": "L", "right": "R"},
    ),
}
# MikuMikuDance (PMX through mmd_tools): the standard Japanese names (full-width digits, as the
# models have them), and the English ones of its translation, where "leg" is the thigh
CONV["mmd_ja"] = (
    {"hips": "センター", "spine": "上半身", "chest": "上半身2", "neck": "首", "head": "頭"},
    {"upper_leg": "{S}足", "lower_leg": "{S}ひざ", "foot": "{S}足首", "toes": "{S}つま先", "shoulder": "{S}肩",
     "upper_arm": "{S}腕", "lower_arm": "{S}ひじ", "hand": "{S}手首", "index1": "{S}人指１", "index2": "{S}人指２",
     "index3": "{S}人指３", "thumb1": "{S}親指０", "thumb2": "{S}親指１", "thumb3": "{S}親指２"},
    {"left": "左", "right": "右"},
)
CONV["mmd_en"] = (
    {"hips": "center", "spine": "upper body", "chest": "upper body2", "neck": "neck", "head": "head"},
    {"upper_leg": "leg_{S}", "lower_leg": "knee_{S}", "foot": "ankle_{S}", "toes": "toe_{S}",
     "shoulder": "shoulder_{S}",
     "upper_arm": "arm_{S}", "lower_arm": "elbow_{S}", "hand": "wrist_{S}", "index1": "index1_{S}",
     "index2": "index2_{S}", "index3": "index3_{S}", "thumb1": "thumb0_{S}", "thumb2": "thumb1_{S}",
     "thumb3": "thumb2_{S}"},
    {"left": "L", "right": "R"},
)
# Auto-Rig Pro's deform bones (centre bones end in ".x")
CONV["autorigpro"] = (
    {"hips": "root.x", "spine": "spine_01.x", "chest": "spine_02.x", "neck": "neck.x", "head": "head.x"},
    {"upper_leg": "thigh_stretch.{S}", "lower_leg": "leg_stretch.{S}", "foot": "foot.{S}", "toes": "toes_01.{S}",
     "shoulder": "shoulder.{S}", "upper_arm": "arm_stretch.{S}", "lower_arm": "forearm_stretch.{S}",
     "hand": "hand.{S}", "index1": "index1.{S}", "index2": "index2.{S}", "index3": "index3.{S}",
     "thumb1": "thumb1.{S}", "thumb2": "thumb2.{S}", "thumb3": "thumb3.{S}"},
    {"left": "l", "right": "r"},
)
# Daz Genesis 2 (Genesis 3 and 8, with their twist bones, are tested below)
CONV["daz_genesis2"] = (
    {"hips": "hip", "spine": "abdomen", "chest": "chest", "neck": "neck", "head": "head"},
    {"upper_leg": "{s}Thigh", "lower_leg": "{s}Shin", "foot": "{s}Foot", "toes": "{s}Toe", "shoulder": "{s}Collar",
     "upper_arm": "{s}Shldr", "lower_arm": "{s}ForeArm", "hand": "{s}Hand", "index1": "{s}Index1",
     "index2": "{s}Index2", "index3": "{s}Index3", "thumb1": "{s}Thumb1", "thumb2": "{s}Thumb2",
     "thumb3": "{s}Thumb3"},
    {"left": "l", "right": "r"},
)
def _conv(centre, sided, sides):
    """A convention from its five centre names and its fourteen sided ones, in the order of ``L``."""
    return (dict(zip(CENTRE, centre)), dict(zip(L, sided)), sides)


# conventions met in the field, whose names (not the structure) must map them: a namespace most
# bones share, a numbering, fingers counted from 0, a name that means two things
NAMED = {
    "character_creator": _conv(
        ["CC_Base_Hip", "CC_Base_Waist", "CC_Base_Spine02", "CC_Base_NeckTwist01", "CC_Base_Head"],
        [f"CC_Base_{{S}}_{b}" for b in ("Thigh", "Calf", "Foot", "ToeBase", "Clavicle", "Upperarm", "Forearm", "Hand",
                                        "Index1", "Index2", "Index3", "Thumb1", "Thumb2", "Thumb3")],
        {"left": "L", "right": "R"}),
    "valve": _conv(
        [f"ValveBiped.Bip01_{b}" for b in ("Pelvis", "Spine", "Spine2", "Neck1", "Head1")],
        [f"ValveBiped.Bip01_{{S}}_{b}" for b in ("Thigh", "Calf", "Foot", "Toe0", "Clavicle", "UpperArm", "Forearm",
                                                 "Hand", "Finger1", "Finger11", "Finger12", "Finger0", "Finger01",
                                                 "Finger02")],
        {"left": "L", "right": "R"}),
    "biped_fingers": _conv(
        [f"Bip01 {b}" for b in ("Pelvis", "Spine", "Spine1", "Neck", "Head")],
        [f"Bip01 {{S}} {b}" for b in ("Thigh", "Calf", "Foot", "Toe0", "Clavicle", "UpperArm", "Forearm", "Hand",
                                      "Finger1", "Finger11", "Finger12", "Finger0", "Finger01", "Finger02")],
        {"left": "L", "right": "R"}),
    "humanik_namespace": _conv(
        [f"Character1_{b}" for b in ("Hips", "Spine", "Spine1", "Neck", "Head")],
        [f"Character1_{{S}}{b}" for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand",
                                          "HandIndex1", "HandIndex2", "HandIndex3", "HandThumb1", "HandThumb2",
                                          "HandThumb3")],
        {"left": "Left", "right": "Right"}),
    "gltf_numbered": _conv(
        [f"{b}_{i:02d}" for i, b in enumerate(("Hips", "Spine", "Spine1", "Neck", "Head"))],
        [f"{{S}}{b}_{i + 10}" for i, b in enumerate(("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm",
                                                      "Hand", "HandIndex1", "HandIndex2", "HandIndex3",
                                                      "HandThumb1", "HandThumb2", "HandThumb3"))],
        {"left": "Left", "right": "Right"}),
    "blender_copy": _conv(
        [f"{b}.001" for b in ("Hips", "Spine", "Spine1", "Neck", "Head")],
        [f"{{S}}{b}.001" for b in ("UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand",
                                   "HandIndex1", "HandIndex2", "HandIndex3", "HandThumb1", "HandThumb2", "HandThumb3")],
        {"left": "Left", "right": "Right"}),
    "rokoko": _conv(
        ["Hips", "Spine1", "Spine4", "Neck", "Head"],
        [f"{{S}}{b}" for b in ("Thigh", "Shin", "Foot", "Toe", "Shoulder", "Arm", "ForeArm", "Hand", "Index1",
                               "Index2", "Index3", "Thumb1", "Thumb2", "Thumb3")],
        {"left": "Left", "right": "Right"}),
    "xsens": _conv(
        ["Pelvis", "L3", "T8", "Neck", "Head"],
        [f"{{S}}{b}" for b in ("UpperLeg", "LowerLeg", "Foot", "Toe", "Shoulder", "UpperArm", "ForeArm", "Hand",
                               "Index1", "Index2", "Index3", "Thumb1", "Thumb2", "Thumb3")],
        {"left": "Left", "right": "Right"}),
    "smpl": _conv(
        ["pelvis", "spine1", "spine3", "neck", "head"],
        [f"{{S}}_{b}" for b in ("hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist", "index1",
                                "index2", "index3", "thumb1", "thumb2", "thumb3")],
        {"left": "left", "right": "right"}),
    "asf": _conv(
        ["root", "lowerback", "thorax", "lowerneck", "head"],
        [f"{{s}}{b}" for b in ("femur", "tibia", "foot", "toes", "clavicle", "humerus", "radius", "wrist", "index1",
                               "index2", "index3", "thumb1", "thumb2", "thumb3")],
        {"left": "l", "right": "r"}),
    "synty": _conv(
        ["Hips", "Spine_01", "Spine_03", "Neck", "Head"],
        [f"{b}_{{S}}" for b in ("UpperLeg", "LowerLeg", "Ankle", "Ball", "Clavicle", "Shoulder", "Elbow", "Hand",
                                "IndexFinger_01", "IndexFinger_02", "IndexFinger_03", "Thumb_01", "Thumb_02",
                                "Thumb_03")],
        {"left": "L", "right": "R"}),
    "second_life": _conv(
        ["mPelvis", "mTorso", "mChest", "mNeck", "mHead"],
        [f"m{b}{{S}}" for b in ("Hip", "Knee", "Ankle", "Foot", "Collar", "Shoulder", "Elbow", "Wrist", "HandIndex1",
                                "HandIndex2", "HandIndex3", "HandThumb1", "HandThumb2", "HandThumb3")],
        {"left": "Left", "right": "Right"}),
}
CONV.update(NAMED)


for marker, sides in (
    (".{S}", ("L", "R")),
    ("_{S}", ("l", "r")),
    ("{S}_", ("L", "R")),
    ("{S} ", ("left", "right")),
    ("{S}", ("left", "Right")),
):
    def fmt(base: str, marker: str = marker) -> str:
        return (marker + base) if marker.endswith(("_", " ")) or marker == "{S}" else base + marker

    CONV[f"anatomical {marker!r}"] = (
        {"hips": "pelvis", "spine": "spine", "chest": "chest", "neck": "neck", "head": "head"},
        {
            "upper_leg": fmt("hip"),
            "lower_leg": fmt("knee"),
            "foot": fmt("ankle"),
            "toes": fmt("toe"),
            "shoulder": fmt("clavicle"),
            "upper_arm": fmt("shoulder"),
            "lower_arm": fmt("elbow"),
            "hand": fmt("wrist"),
            "index1": fmt("index1"),
            "index2": fmt("index2"),
            "index3": fmt("index3"),
            "thumb1": fmt("thumb1"),
            "thumb2": fmt("thumb2"),
            "thumb3": fmt("thumb3"),
        },
        {"left": sides[0], "right": sides[1]},
    )


def build(conv, extra_root=False):
    centre, sided, sides = conv
    keys, names, parents, heads, tails = [], [], [], [], []
    for k, (par, h, t) in CENTRE.items():
        keys.append(k)
        names.append(centre[k])
        parents.append(par)
        heads.append(h)
        tails.append(t)
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        for k, (par, h, t) in L.items():
            keys.append(f"{side}_{k}")
            s_up = sides[side]
            s_lo = sides.get(side[0], s_up)
            names.append(sided[k].replace("{S}", s_up).replace("{s}", s_lo))
            parents.append(par if par in CENTRE else f"{side}_{par}")
            heads.append((sgn * h[0], h[1], h[2]))
            tails.append((sgn * t[0], t[1], t[2]))
    if extra_root:
        keys.insert(0, "root")
        names.insert(0, "root")
        parents.insert(0, None)
        heads.insert(0, (0, 0, 0))
        tails.insert(0, (0, -0.2, 0))
        parents[keys.index("hips")] = "root"
    idx = {k: i for i, k in enumerate(keys)}
    par = np.array([idx[p] if p else -1 for p in parents])
    return keys, BoneInfo(names, par, np.array(heads, float), np.array(tails, float))


EXPECT = ["hips", "head", "spine"] + [
    f"{s}_{r}"
    for s in ("left", "right")
    for r in ("upper_leg", "lower_leg", "foot", "upper_arm", "lower_arm", "hand", "shoulder")
]


@pytest.mark.parametrize("name", sorted(CONV))
def test_every_convention_maps_the_humanoid(name):
    keys, info = build(CONV[name], extra_root=name == "unreal")
    hm = map_humanoid(info, rig_name=name)
    got = {r: keys[i] for r, i in hm.roles.items()}
    for role in EXPECT:
        assert got.get(role) == role, (name, role, got.get(role), info.names)
    assert [keys[b] for b in hm.spine_chain] == ["spine", "chest", "neck"]
    for side in ("left", "right"):
        assert [keys[b] for b in hm.fingers[side]["index"]][:2] == [f"{side}_index1", f"{side}_index2"], (
            name,
            hm.fingers,
        )
        assert keys[hm.fingers[side]["thumb"][0]] == f"{side}_thumb1"
    # a hips bone that goes by a hips name is named, not inferred (it is still the legs' and the
    # spine's common ancestor); by another name the report says how it was found
    # (MakeHuman's is "root", Rigify's "spine" / "DEF-spine")
    # (MMD's is "center", センター; Auto-Rig Pro's "root.x")
    assert ("hips" in hm.inferred) == name.startswith(("makehuman", "rigify", "mmd", "autorigpro", "asf")), hm.inferred
    if name in NAMED:  # by their names: the structure infers nothing
        assert hm.convention != "structure" and not set(hm.inferred) - {"hips"}, (hm.convention, hm.inferred)


@pytest.mark.parametrize("yaw_deg", [0, 35, 90, 180, 250])
def test_structure_maps_when_names_say_nothing(yaw_deg):
    """Names that say nothing, the rig facing any way: its left is still its left."""
    keys, info = build(CONV["unity"])
    a = np.radians(yaw_deg)
    turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    info = BoneInfo([f"bone_{i:03d}" for i in range(len(info.names))], info.parents, info.heads @ turn.T,
                    info.tails @ turn.T)
    hm = map_humanoid(info)
    assert hm.convention == "structure"
    got = {r: keys[i] for r, i in hm.roles.items()}
    for role in REQUIRED:
        if role != "spine":
            assert got[role] == role, (role, got[role])
    # the fingers by their place: the thumb turns off the hand's axis, the index is in front
    for side in ("left", "right"):
        fingers = {f: [keys[b] for b in c] for f, c in hm.fingers[side].items()}
        assert fingers == {"thumb": [f"{side}_thumb{i}" for i in (1, 2, 3)],
                           "index": [f"{side}_index{i}" for i in (1, 2, 3)]}, fingers


@pytest.mark.parametrize("sockets", [1, 4])
def test_fingers_by_place_leave_a_prop_socket_out(sockets):
    """Names that say nothing and a hand that carries prop sockets (single bones) beside its
    fingers: the sockets are not fingers, one of them or enough to make more than five chains."""
    keys, info = build(CONV["unity"])
    names, par = list(info.names), list(info.parents)
    heads, tails = list(info.heads), list(info.tails)
    for side in ("left", "right"):
        hand = keys.index(f"{side}_hand")
        for k in range(sockets):
            keys.append(f"{side}_socket{k}")
            names.append("")
            par.append(hand)
            heads.append(info.heads[hand] + (0, 0, -0.01 * (k + 1)))
            tails.append(info.heads[hand] + (0, 0, -0.01 * (k + 1) - 0.05))
    info = BoneInfo([f"bone_{i:03d}" for i in range(len(names))], np.array(par), np.array(heads), np.array(tails))
    hm = map_humanoid(info)
    for side in ("left", "right"):
        fingers = {f: [keys[b] for b in c] for f, c in hm.fingers[side].items()}
        assert fingers == {"thumb": [f"{side}_thumb{i}" for i in (1, 2, 3)],
                           "index": [f"{side}_index{i}" for i in (1, 2, 3)]}, fingers


def test_structure_fills_in_roles_whose_names_are_unknown():
    keys, info = build(CONV["unity"])
    info.names[keys.index("left_hand")] = "Pfote_L"
    info.names[keys.index("right_hand")] = "Pfote_R"
    hm = map_humanoid(info)
    assert keys[hm.roles["left_hand"]] == "left_hand" and keys[hm.roles["right_hand"]] == "right_hand"


def test_unmappable_rigs_name_the_missing_roles_and_bone_map_fixes_them():
    keys, info = build(CONV["unity"])
    # arms that neither the names nor the structure can find: they hang from the hips and point down
    for side, sgn in (("left", 1.0), ("right", -1.0)):
        for k in ("shoulder", "upper_arm", "lower_arm", "hand"):
            i = keys.index(f"{side}_{k}")
            info.names[i] = f"Anhang{k.title()}{side[0]}"
        for k in L:
            if k not in ("upper_leg", "lower_leg", "foot", "toes"):
                i = keys.index(f"{side}_{k}")
                info.heads[i] = (sgn * 0.03, 0.05, 1.2 - 0.01 * i)
                info.tails[i] = info.heads[i] - (0, 0, 0.01)
    with pytest.raises(MappingError) as ei:
        map_humanoid(info, rig_name="odd.fbx")
    msg = str(ei.value)
    assert (
        msg.startswith("odd.fbx: not a humanoid rig") and "left_upper_arm (nearest:" in msg and "--bone-map" in msg
    ), msg
    over = {
        f"{s}_{k}": f"Anhang{k.title()}{s[0]}" for s in ("left", "right") for k in ("upper_arm", "lower_arm", "hand")
    }
    hm = map_humanoid(info, overrides=over)
    assert keys[hm.roles["left_hand"]] == "left_hand" and hm.convention.endswith("+map")
    with pytest.raises(MappingError, match="no such bone"):
        map_humanoid(info, overrides={"left_hand": "Nope"})


def test_a_non_humanoid_chain_is_refused():
    n = 12
    info = BoneInfo(
        [f"Bone.{i:03d}" for i in range(n)],
        np.arange(-1, n - 1),
        np.array([[0, 0, 0.1 * i] for i in range(n)], float),
        np.array([[0, 0, 0.1 * i + 0.1] for i in range(n)], float),
    )
    with pytest.raises(MappingError, match="not a humanoid rig"):
        map_humanoid(info, rig_name="snake")


def genesis8(names: bool = True) -> BoneInfo:
    """A Daz Genesis 8 skeleton: each arm and thigh split into a bend and a twist bone, the legs on
    a pelvis bone under the hip, a metatarsal between foot and toes; fingers on the hands."""
    spine = [("hip", None, 1.0, 1.05), ("pelvis", "hip", 1.0, 0.95), ("abdomenLower", "hip", 1.05, 1.15),
             ("abdomenUpper", "abdomenLower", 1.15, 1.25), ("chestLower", "abdomenUpper", 1.25, 1.35),
             ("chestUpper", "chestLower", 1.35, 1.45), ("neckLower", "chestUpper", 1.5, 1.55),
             ("neckUpper", "neckLower", 1.55, 1.6), ("head", "neckUpper", 1.6, 1.8)]
    rows = [(n, p, (0, 0, z0), (0, 0, z1)) for n, p, z0, z1 in spine]
    sided = [("Collar", "chestUpper", 0.03, 0.17, 1.45), ("ShldrBend", "Collar", 0.17, 0.30, 1.45),
             ("ShldrTwist", "ShldrBend", 0.30, 0.44, 1.45), ("ForearmBend", "ShldrTwist", 0.44, 0.57, 1.45),
             ("ForearmTwist", "ForearmBend", 0.57, 0.70, 1.45), ("Hand", "ForearmTwist", 0.70, 0.76, 1.45),
             ("Index1", "Hand", 0.76, 0.80, 1.45), ("Index2", "Index1", 0.80, 0.83, 1.45),
             ("Thumb1", "Hand", 0.72, 0.75, 1.43), ("Thumb2", "Thumb1", 0.75, 0.78, 1.42)]
    for s_, sg in (("l", 1.0), ("r", -1.0)):
        for n, p, x0, x1, z in sided:
            rows.append((s_ + n, p if p == "chestUpper" else s_ + p, (sg * x0, 0, z), (sg * x1, 0, z)))
        x = sg * 0.1
        rows += [(s_ + "ThighBend", "pelvis", (x, 0, 0.95), (x, 0, 0.75)),
                 (s_ + "ThighTwist", s_ + "ThighBend", (x, 0, 0.75), (x, 0, 0.5)),
                 (s_ + "Shin", s_ + "ThighTwist", (x, 0, 0.5), (x, 0, 0.08)),
                 (s_ + "Foot", s_ + "Shin", (x, 0, 0.08), (x, -0.08, 0.03)),
                 (s_ + "Metatarsals", s_ + "Foot", (x, -0.08, 0.03), (x, -0.12, 0.02)),
                 (s_ + "Toe", s_ + "Metatarsals", (x, -0.12, 0.02), (x, -0.2, 0.02))]
    all_names = [r[0] for r in rows]
    info = BoneInfo(all_names if names else [f"Bone.{i:03d}" for i in range(len(rows))],
                    np.array([all_names.index(r[1]) if r[1] else -1 for r in rows]),
                    np.array([r[2] for r in rows], float), np.array([r[3] for r in rows], float))
    info.daz = all_names  # type: ignore[attr-defined]
    return info


@pytest.mark.parametrize("names", [True, False], ids=["daz names", "names scrambled"])
def test_twist_bones_are_not_joints(names):
    """Daz Genesis 8: the elbow is lForearmBend, not the twist bone after it, by name and by
    structure alone (the bone that splits shoulder-to-hand as a person's arm is split)."""
    info = genesis8(names)
    hm = map_humanoid(info, rig_name="genesis8")
    got = {r: info.daz[i] for r, i in hm.roles.items()}  # type: ignore[attr-defined]
    for s_, side in (("l", "left"), ("r", "right")):
        want = {"upper_arm": "ShldrBend", "lower_arm": "ForearmBend", "hand": "Hand", "upper_leg": "ThighBend",
                "lower_leg": "Shin", "foot": "Foot", "shoulder": "Collar"}
        for role, bone in want.items():
            assert got[f"{side}_{role}"] == s_ + bone, (role, got)
    assert got["hips"] == "hip" and got["head"] == "head"
    assert [info.daz[b] for b in hm.spine_chain] == [  # type: ignore[attr-defined]
        "abdomenLower", "abdomenUpper", "chestLower", "chestUpper", "neckLower", "neckUpper"]
    assert hm.convention == ("daz" if names else "structure")


def unreal5() -> tuple[list[str], BoneInfo]:
    """Unreal Engine 5's mannequin (Manny, MetaHuman bodies): the UE4 names plus IK bones under the
    root (``ik_hand_l`` where the hand is), twist and corrective bones in the limbs, and a
    metacarpal above each finger (``index_metacarpal_l``)."""
    keys, info = build(CONV["unreal"], extra_root=True)
    names, par = list(info.names), list(info.parents)
    heads, tails = [tuple(h) for h in info.heads], [tuple(t) for t in info.tails]

    def add(name: str, parent: str, h, t) -> None:
        keys.append(name)
        names.append(name)
        par.append(names.index(parent))
        heads.append(tuple(h))
        tails.append(tuple(t))

    def at(n: str, f: float) -> np.ndarray:
        i = names.index(n)
        return np.array(heads[i]) * (1 - f) + np.array(tails[i]) * f

    add("ik_foot_root", "root", (0, 0, 0), (0, 0, 0.1))
    add("ik_hand_root", "root", (0, 0, 0), (0, 0, 0.1))
    add("ik_hand_gun", "ik_hand_root", at("hand_r", 0), at("hand_r", 0.5))
    add("center_of_mass", "root", (0, 0, 1.0), (0, 0, 1.1))
    for s in "lr":
        add(f"ik_foot_{s}", "ik_foot_root", at(f"foot_{s}", 0), at(f"foot_{s}", 1))
        add(f"ik_hand_{s}", "ik_hand_gun", at(f"hand_{s}", 0), at(f"hand_{s}", 1))
        for limb in ("upperarm", "lowerarm", "thigh", "calf"):
            add(f"{limb}_twist_01_{s}", f"{limb}_{s}", at(f"{limb}_{s}", 0.5), at(f"{limb}_{s}", 1))
        add(f"upperarm_correctiveRoot_{s}", f"upperarm_{s}", at(f"upperarm_{s}", 0), at(f"upperarm_{s}", 0.2))
        add(f"thigh_correctiveRoot_{s}", "pelvis", at(f"thigh_{s}", 0), at(f"thigh_{s}", 0.2))
        add(f"index_metacarpal_{s}", f"hand_{s}", at(f"hand_{s}", 0), at(f"index_01_{s}", 0))
        par[names.index(f"index_01_{s}")] = names.index(f"index_metacarpal_{s}")
    return keys, BoneInfo(names, np.array(par), np.array(heads, float), np.array(tails, float))


def test_unreal5_extras_are_not_joints_and_metacarpals_not_fingers():
    """UE5's IK, twist and corrective bones take no role, and a finger starts after its metacarpal
    (curling the metacarpal would fold the palm and leave the fingertip straight)."""
    keys, info = unreal5()
    hm = map_humanoid(info, rig_name="manny")
    got = {r: keys[i] for r, i in hm.roles.items()}
    for role in EXPECT:
        assert got.get(role) == role, (role, got.get(role))
    assert hm.convention == "unreal" and not hm.inferred, (hm.convention, hm.inferred)
    for side in ("left", "right"):
        assert [keys[b] for b in hm.fingers[side]["index"]] == [f"{side}_index{i}" for i in (1, 2, 3)]
        assert [keys[b] for b in hm.fingers[side]["thumb"]] == [f"{side}_thumb{i}" for i in (1, 2, 3)]


@pytest.mark.parametrize("missing", ["left_upper_leg", "right_lower_leg", "left_lower_arm", "right_upper_arm",
                                     "left_foot"])
def test_a_limb_role_the_names_miss_is_inferred_from_its_neighbours(missing):
    """Names that map every limb role but one: the missing one comes from the named bones beside
    it, and the report says how. MMD's hips ("center") sit below the hip joints, which leaves the
    whole-rig structural guess nothing to go on: the neighbours still say it."""
    keys, info = build(CONV["mmd_en"])
    info.heads[keys.index("hips")] = (0, 0, 0.8)
    info.names[keys.index(missing)] = "Bone.017"
    hm = map_humanoid(info, rig_name="mmd")
    assert keys[hm.roles[missing]] == missing
    assert missing in hm.inferred and "Bone.017" in hm.inferred[missing], hm.inferred
    assert {keys[i] for r, i in hm.roles.items() if r != missing and r.startswith(("left_", "right_"))} == {
        r for r in hm.roles if r != missing and r.startswith(("left_", "right_"))}


@pytest.mark.parametrize(("over", "message"), [
    ({"left_hand": "mixamorig:Head"}, "gives bone 'mixamorig:Head' two roles, head and left_hand"),
    ({"right_hand": "mixamorig:LeftHand"}, "gives bone 'mixamorig:LeftHand' two roles"),
    ({"left_hand": "mixamorig:RightHandIndex1"}, ("puts left_hand ('mixamorig:RightHandIndex1') where it is not"
                                                  " below left_lower_arm ('mixamorig:LeftForeArm')")),
])
def test_a_bone_map_that_breaks_the_humanoid_is_refused_with_one_line(over, message):
    _, info = build(CONV["mixamo"])
    with pytest.raises(MappingError) as ei:
        map_humanoid(info, overrides=over, rig_name="rig.fbx")
    assert message in str(ei.value) and "\n" not in str(ei.value), str(ei.value)


def test_declared_fingers_are_taken_only_where_they_are_chains_below_the_hand():
    """A VRM's finger declaration: a side's chains replace what the names found when at least two
    of them hang below its hand, each bone below the one before; a wrong one is left aside."""
    from conftest import CMU_CLIP

    from avatargo_addon.core.bvh import read_bvh, rig_from_bvh

    rig = rig_from_bvh(read_bvh(CMU_CLIP), 0.056444)
    named = rig.map().fingers
    rig.declared_fingers = {
        "left": {"thumb": ["LThumb"], "index": ["LFingers"]},  # the names give LeftFingerBase, LFingers
        "right": {"thumb": ["RThumb"], "index": ["LFingers"]},  # the other hand's finger
    }
    hm = rig.map()
    assert {f: [rig.names[b] for b in c] for f, c in hm.fingers["left"].items()} == {
        "thumb": ["LThumb"], "index": ["LFingers"]}
    assert hm.fingers["right"] == named["right"]
    rig.declared_fingers = {"left": {"thumb": ["LFingers", "LeftFingerBase"], "index": ["nope"]}}
    assert rig.map().fingers["left"] == named["left"]
    rig.declared_fingers = {"left": {"thumb": ["LThumb"], "index": ["LFingers"], "middle": ["LFingers"]}}
    assert "middle" not in rig.map().fingers["left"]  # one bone, two fingers: the second is left aside
    rig.declared_fingers = {"left": {"index": ["LFingers"], "middle": ["LFingers"]}}
    assert rig.map().fingers["left"] == named["left"]


def test_a_bone_map_names_fingers_and_a_wrong_one_is_one_line():
    """``--bone-map`` may name a finger's bones (``left_index_1`` .. ``_3``): they replace what the
    names found (another finger that had them loses them); a finger that does not hang from its
    hand (the hand itself), or one bone for two fingers, is refused with one line."""
    from conftest import CMU_CLIP

    from avatargo_addon.core.bvh import read_bvh, rig_from_bvh

    rig = rig_from_bvh(read_bvh(CMU_CLIP), 0.056444)
    named = rig.map().fingers
    hm = rig.map({"left_middle_1": "LFingers", "right_index_1": "RightFingerBase", "right_index_2": "RFingers"})
    assert {f: [rig.names[b] for b in c] for f, c in hm.fingers["left"].items()} == {
        "thumb": ["LThumb"], "middle": ["LFingers"]}  # the index (LeftFingerBase, LFingers) gave it up
    assert hm.fingers["right"] == named["right"] and hm.convention.endswith("+map")
    for over, message in (
        ({"left_index_1": "RFingers"}, "puts left_index_1 on 'RFingers', but it is not below left_hand ('LeftHand')"),
        ({"left_index_1": "LFingers", "left_index_2": "LeftFingerBase"},
         "puts left_index_2 on 'LeftFingerBase', but it is not below left_index_1 ('LFingers')"),
        ({"left_index_1": "LFingers", "left_middle_1": "LFingers"}, "'LFingers' to left_middle_1 and to left_index_1"),
        ({"left_thumb_1": "LeftHand"}, "puts left_thumb_1 on 'LeftHand', but it is not below left_hand"),
        ({"left_thumb_1": "Nope"}, "puts left_thumb_1 on 'Nope', but bone 'Nope' is not in the rig"),
    ):
        with pytest.raises(MappingError) as ei:
            rig.map(over)
        assert message in str(ei.value) and "\n" not in str(ei.value), str(ei.value)


@pytest.mark.parametrize("case", ["as named", "mirrored", "mirrored, feet that point down"])
def test_sides_come_from_where_the_limbs_stand(case):
    """The limbs named left standing on the character's right (a mirrored rig) swap sides, roles
    and fingers alike; a rig whose feet give no forward keeps its names."""
    from avatargo_addon.core.humanoid import sides_by_place

    keys, info = build(CONV["unity"])
    heads, tails = info.heads.copy(), info.tails.copy()
    if case != "as named":
        heads[:, 0] *= -1.0
        tails[:, 0] *= -1.0
    if case.endswith("point down"):  # no toes, and a foot bone's tail straight below its head
        for side in ("left", "right"):
            foot, toes = keys.index(f"{side}_foot"), keys.index(f"{side}_toes")
            tails[foot] = heads[foot] - (0.0, 0.0, 0.05)
            heads[toes] = tails[toes] = heads[foot] - (0.0, 0.0, 0.05)
    info = BoneInfo(info.names, info.parents, heads, tails)
    hm = map_humanoid(info)
    swapped = sides_by_place(info, hm)
    assert swapped == (case == "mirrored") == hm.mirrored
    got = {r: keys[i] for r, i in hm.roles.items()}
    mirror = {"left": "right", "right": "left"} if swapped else {"left": "left", "right": "right"}
    for side in ("left", "right"):
        for r in ("upper_leg", "foot", "upper_arm", "hand"):
            assert got[f"{side}_{r}"] == f"{mirror[side]}_{r}", (side, r, got)
        assert keys[hm.fingers[side]["index"][0]] == f"{mirror[side]}_index1"
