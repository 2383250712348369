"""The humanoid a VRM avatar declares (no bpy).

A VRM file (VRoid Studio's and most social-VR avatars) is a glTF 2.0 binary whose ``VRM`` (VRM 0.x)
or ``VRMC_vrm`` (VRM 1.0) extension names the node of every humanoid bone. Blender's glTF importer
reads a ``.vrm`` like a ``.glb`` and names each bone after its node, so the declaration maps the
rig exactly, whatever its bone names: it is taken as the rig's own bone map, under ``--bone-map``,
and its fingers (``leftIndexProximal`` ...) as the hands' finger chains.
"""
from __future__ import annotations

import json
import os
import re
import struct

#: VRM's humanoid bone names -> the tool's roles (VRM 0.x and 1.0 share these; 1.0's upperChest
#: and jaw have no role; the fingers are chains, :data:`FINGER_PARTS`)
_SIDED = {"UpperLeg": "upper_leg", "LowerLeg": "lower_leg", "Foot": "foot", "Toes": "toes", "Shoulder": "shoulder",
          "UpperArm": "upper_arm", "LowerArm": "lower_arm", "Hand": "hand", "Eye": "eye"}
VRM_ROLES = {"hips": "hips", "spine": "spine", "chest": "chest", "neck": "neck", "head": "head",
             **{f"{s}{k}": f"{s}_{v}" for s in ("left", "right") for k, v in _SIDED.items()}}
VRM_EXTENSIONS = (".vrm", ".glb", ".gltf")
#: a finger's bones from the hand out: VRM 0.x names the thumb's Proximal, Intermediate, Distal and
#: 1.0 its Metacarpal, Proximal, Distal (the same three bones); the other fingers are Proximal,
#: Intermediate, Distal in both
FINGER_PARTS = ("Metacarpal", "Proximal", "Intermediate", "Distal")
VRM_FINGERS = {"thumb": "Thumb", "index": "Index", "middle": "Middle", "ring": "Ring", "little": "Little"}


def _gltf_json(path: str) -> dict:
    """The glTF JSON of a .vrm/.glb (its first chunk) or .gltf file; {} when it is not one."""
    with open(path, "rb") as fh:
        head = fh.read(20)
        if len(head) == 20 and head[:4] == b"glTF":
            length, kind = struct.unpack("<II", head[12:20])
            if kind != 0x4E4F534A or length > os.path.getsize(path):  # "JSON"
                return {}
            data = fh.read(length)
        else:
            data = head + fh.read()
    doc = json.loads(data.decode("utf-8"))
    return doc if isinstance(doc, dict) else {}


def vrm_humanoid(path: str) -> dict[str, str]:
    """role -> bone (node) name of the humanoid a VRM file declares; {} for a file that declares
    none or cannot be read as one (Blender's importer then says what is wrong with it)."""
    return vrm_declaration(path)[0]


def vrm_declaration(path: str) -> tuple[dict[str, str], dict[str, dict[str, list[str]]]]:
    """The humanoid a VRM file declares: role -> bone (node) name (:func:`vrm_humanoid`), and per
    side (``left``, ``right``) each declared finger's bone names from the hand out."""
    bones = _declared_nodes(path)
    roles = {VRM_ROLES[b]: n for b, n in bones.items() if b in VRM_ROLES}
    fingers: dict[str, dict[str, list[str]]] = {}
    for side in ("left", "right"):
        for finger, vrm in VRM_FINGERS.items():
            chain = [bones[k] for k in (f"{side}{vrm}{part}" for part in FINGER_PARTS) if k in bones]
            if chain:
                fingers.setdefault(side, {})[finger] = chain
    return roles, fingers


def _declared_nodes(path: str) -> dict[str, str]:
    """VRM humanoid bone name (``hips``, ``leftIndexProximal``) -> its node's name; {} for a file
    that declares none or cannot be read as one."""
    if os.path.splitext(path)[1].lower() not in VRM_EXTENSIONS:
        return {}
    try:
        doc = _gltf_json(path)
        nodes = doc.get("nodes", [])
        ext = doc.get("extensions", {})
        if not isinstance(nodes, list):
            return {}
        pairs: list[tuple[object, object]] = []
        if isinstance(ext.get("VRMC_vrm"), dict):  # 1.0: {"hips": {"node": 3}, ...}
            bones = ext["VRMC_vrm"].get("humanoid", {}).get("humanBones", {})
            pairs = [(k, v.get("node")) for k, v in bones.items() if isinstance(v, dict)]
        elif isinstance(ext.get("VRM"), dict):  # 0.x: [{"bone": "hips", "node": 3}, ...]
            bones = ext["VRM"].get("humanoid", {}).get("humanBones", [])
            pairs = [(b.get("bone"), b.get("node")) for b in bones if isinstance(b, dict)]
    except (OSError, ValueError, UnicodeDecodeError, AttributeError, TypeError, struct.error):
        return {}
    out = {}
    for bone, node in pairs:
        if isinstance(bone, str) and isinstance(node, int) and not isinstance(node, bool) and 0 <= node < len(nodes):
            name = nodes[node].get("name") if isinstance(nodes[node], dict) else None
            if isinstance(name, str) and name and re.sub(r"\s", "", name):
                out[bone] = name
    return out
