"""Humanoid bone mapping: find the roles (hips, spine, head, limbs, fingers) in any rig (no bpy).

Bone names are normalised (Unicode NFKC, so full-width letters and digits are plain ones; namespace
prefixes such as ``mixamorig1:``, Rigify's ``DEF-``, VRM's ``J_Bip_`` stripped, and so is a
namespace or a numbering most of the rig's bones share, ``CC_Base_``, ``Bip01 ``, a glTF export's
``_12``; side markers ``Left``/``L``/``.L``/``_l``/``l_``, a bare ``l``/``r`` before a known name
(ASF's ``lfemur``), and MMD's ``左``/``右``, split off), then scored
against the naming conventions below; the best one is checked against the hierarchy. When no
convention maps the limbs, the rig's structure (leaves, branch points and heights) is used. The spine
chain is always the chain of bones between the hips and the head.
"""
from __future__ import annotations

import difflib
import re
import unicodedata
from collections import Counter
from dataclasses import dataclass, field
from functools import cached_property
from itertools import pairwise

import numpy as np

from .errors import MappingError, counted

SIDES = ("left", "right")
LIMB_ROLES = ("upper_leg", "lower_leg", "foot", "upper_arm", "lower_arm", "hand")
OPTIONAL_SIDED = ("shoulder", "toes", "eye")
#: a leg's and an arm's roles from the root down (each hangs from the one before it)
LEG_CHAIN = ("upper_leg", "lower_leg", "foot", "toes")
ARM_CHAIN = ("upper_arm", "lower_arm", "hand")
FINGERS = ("thumb", "index", "middle", "ring", "little")
REQUIRED = ("hips", "spine", "head") + tuple(f"{s}_{r}" for s in SIDES for r in LIMB_ROLES)
#: every role a mapping may name (the panel's table, ``--bone-map``), in the table's order
ALL_ROLES = REQUIRED + ("neck", "chest") + tuple(f"{s}_{r}" for s in SIDES for r in OPTIONAL_SIDED)
#: a finger's bones a ``--bone-map`` may name, from the hand out (``left_index_1`` .. ``_3``)
FINGER_ROLES = tuple(f"{s}_{f}_{k}" for s in SIDES for f in FINGERS for k in (1, 2, 3))

# Per convention: role -> accepted normalised base names (sided roles). Order matters only for ties.
CONVENTIONS: dict[str, dict[str, tuple[str, ...]]] = {
    "mixamo": {
        "upper_leg": ("upleg",),
        "lower_leg": ("leg",),
        "foot": ("foot",),
        "toes": ("toebase",),
        "shoulder": ("shoulder",),
        "upper_arm": ("arm",),
        "lower_arm": ("forearm",),
        "hand": ("hand",),
    },
    "unity": {
        "upper_leg": ("upperleg",),
        "lower_leg": ("lowerleg",),
        "foot": ("foot",),
        "toes": ("toes", "toebase"),
        "shoulder": ("shoulder",),
        "upper_arm": ("upperarm",),
        "lower_arm": ("lowerarm", "forearm"),  # Xsens MVN's RightForeArm beside RightUpperArm
        "hand": ("hand",),
    },
    "unreal": {
        "upper_leg": ("thigh",),
        "lower_leg": ("calf",),
        "foot": ("foot",),
        "toes": ("ball",),
        "shoulder": ("clavicle",),
        "upper_arm": ("upperarm",),
        "lower_arm": ("lowerarm",),
        "hand": ("hand",),
    },
    "rigify": {
        "head": ("spine6", "head"),
        "upper_leg": ("thigh",),
        "lower_leg": ("shin",),
        "foot": ("foot",),
        "toes": ("toe",),
        "shoulder": ("shoulder",),
        "upper_arm": ("upperarm",),
        "lower_arm": ("forearm",),
        "hand": ("hand",),
    },
    "makehuman": {
        "upper_leg": ("upperleg1",),
        "lower_leg": ("lowerleg1",),
        "foot": ("foot",),
        "toes": ("toe",),
        "shoulder": ("clavicle",),
        "upper_arm": ("upperarm1",),
        "lower_arm": ("lowerarm1",),
        "hand": ("wrist",),
    },
    "biovision": {
        "upper_leg": ("hip",),
        "lower_leg": ("knee",),
        "foot": ("ankle",),
        "toes": ("toe", "toes"),
        "shoulder": ("collar", "clavicle"),
        "upper_arm": ("shoulder",),
        "lower_arm": ("elbow",),
        "hand": ("wrist",),
    },
    # anatomical names, and the CMU ASF skeleton's (lfemur, ltibia, lhumerus, lradius, lwrist)
    "anatomical": {
        "upper_leg": ("hip", "thigh", "femur"),
        "lower_leg": ("knee", "shin", "tibia"),
        "foot": ("ankle", "foot"),
        "toes": ("toe", "toes"),
        "shoulder": ("clavicle", "collar"),
        "upper_arm": ("shoulder", "humerus"),
        "lower_arm": ("elbow", "forearm", "radius"),
        "hand": ("wrist", "hand"),
    },
    # Daz Studio's Genesis figures (Genesis 3 and 8: lShldrBend, lForearmBend, lThighBend; Genesis
    # 1 and 2: lShldr, lForeArm, lThigh): the twist bones between them (lShldrTwist, lForearmTwist,
    # lThighTwist) are left to follow their parents
    "daz": {
        "upper_leg": ("thighbend", "thigh"),
        "lower_leg": ("shin",),
        "foot": ("foot",),
        "toes": ("toe",),
        "shoulder": ("collar",),
        "upper_arm": ("shldrbend", "shldr"),
        "lower_arm": ("forearmbend", "forearm"),
        "hand": ("hand",),
    },
    # Auto-Rig Pro's deform bones (arm_stretch.l, forearm_stretch.l, thigh_stretch.l, leg_stretch.l;
    # its centre bones end in ".x": head.x, spine_01.x)
    "autorigpro": {
        "upper_leg": ("thighstretch",),
        "lower_leg": ("legstretch",),
        "foot": ("foot",),
        "toes": ("toes1", "toes"),
        "shoulder": ("shoulder",),
        "upper_arm": ("armstretch",),
        "lower_arm": ("forearmstretch",),
        "hand": ("hand",),
    },
    # MikuMikuDance models (PMX, as mmd_tools imports them): the standard Japanese names, and the
    # English ones its translation gives (arm_L, elbow_L, leg_L: MMD's "leg" is the thigh)
    "mmd": {
        "head": ("頭", "head"),
        "upper_leg": ("足", "leg"),
        "lower_leg": ("ひざ", "膝", "knee"),
        "foot": ("足首", "ankle"),
        "toes": ("つま先", "toe"),
        "shoulder": ("肩", "shoulder"),
        "upper_arm": ("腕", "arm"),
        "lower_arm": ("ひじ", "肘", "elbow"),
        "hand": ("手首", "wrist"),
    },
    # Synty's POLYGON characters (Shoulder_L is the upper arm, Elbow_L the forearm, Ankle_L the foot)
    "synty": {
        "upper_leg": ("upperleg",),
        "lower_leg": ("lowerleg",),
        "foot": ("ankle",),
        "toes": ("ball", "toes"),
        "shoulder": ("clavicle",),
        "upper_arm": ("shoulder",),
        "lower_arm": ("elbow",),
        "hand": ("hand",),
    },
    # Second Life's avatar skeleton (mHipLeft, mElbowLeft, mWristLeft; mPelvis, mTorso, mHead)
    "secondlife": {
        "head": ("mhead",),
        "upper_leg": ("mhip",),
        "lower_leg": ("mknee",),
        "foot": ("mankle",),
        "toes": ("mfoot", "mtoe"),
        "shoulder": ("mcollar",),
        "upper_arm": ("mshoulder",),
        "lower_arm": ("melbow",),
        "hand": ("mwrist",),
    },
    "3dsmax": {
        "upper_leg": ("thigh",),
        "lower_leg": ("calf",),
        "foot": ("foot",),
        "toes": ("toe0", "toe"),
        "shoulder": ("clavicle",),
        "upper_arm": ("upperarm",),
        "lower_arm": ("forearm",),
        "hand": ("hand",),
    },
}
HEAD_NAMES = ("head", "head1")  # Valve's ValveBiped.Bip01_Head1
NECK_NAMES = ("neck", "首")  # a spine bone whose name has one is a neck (the spine's curl, the report)
#: names a hips bone goes by: the hips are always the legs' and the spine's common ancestor, and a
#: report calls them inferred only when that bone has none of these names
HIPS_NAMES = ("hips", "hip", "pelvis", "mpelvis")
EYE_NAMES = ("eye", "faceeye", "eyeball", "目")
FINGER_KEYS = {
    "thumb": ("thumb", "finger1", "pollex", "親指"),
    "index": ("index", "pointer", "finger2", "indexfinger", "findex", "fingerbase", "handfinger", "人指", "人差指"),
    "middle": ("middle", "finger3", "fmiddle", "中指"),
    "ring": ("ring", "finger4", "fring", "薬指"),
    "little": ("pinky", "little", "finger5", "small", "fpinky", "小指"),
}
#: the bases a side letter may be glued to (ASF's lfemur, CMU's lhipjoint): a sided role's names
_SIDED_BASES = frozenset(
    [b for t in CONVENTIONS.values() for r, bs in t.items() if r != "head" for b in bs]
    + [k for ks in FINGER_KEYS.values() for k in ks] + list(EYE_NAMES) + ["hipjoint", "hand", "fingers"]
)


@dataclass
class BoneInfo:
    """What the mapper needs of each bone: name, parent index (-1 root), head and tail in metres."""

    names: list[str]
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray

    @cached_property
    def norm(self) -> list[tuple[str, str]]:
        """Each bone's (side, base) (:func:`normalise`), with the rig's shared affixes dropped."""
        prefix, numbered = rig_affixes(self.names)
        return [normalise(n, prefix, numbered) for n in self.names]

    def children(self) -> list[list[int]]:
        ch: list[list[int]] = [[] for _ in self.names]
        for i, p in enumerate(self.parents):
            if p >= 0:
                ch[p].append(i)
        return ch

    def ancestors(self, i: int) -> list[int]:
        out = []
        p = int(self.parents[i])
        while p >= 0:
            out.append(p)
            p = int(self.parents[p])
        return out


@dataclass
class HumanoidMap:
    """role -> bone index. ``spine_chain`` lists the bones between hips and head, bottom up.
    ``fingers[side][finger]`` lists that finger's bones from the hand outwards."""

    roles: dict[str, int]
    spine_chain: list[int]
    fingers: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    convention: str = ""
    names: list[str] = field(default_factory=list)
    #: roles found by the rig's structure rather than by name: role -> how (for the report)
    inferred: dict[str, str] = field(default_factory=dict)
    #: hand roles with no hand bone: role -> the forearm whose tail is the wrist (see :meth:`Rig.map`)
    wrists: dict[str, int] = field(default_factory=dict)
    #: the spine chain's neck bones (:func:`is_neck`), bottom up
    necks: list[int] = field(default_factory=list)
    #: the bones named left stand on the character's right (a mirrored rig): the sides were swapped
    #: (:func:`sides_by_place`)
    mirrored: bool = False

    def name(self, role: str) -> str:
        return self.names[self.roles[role]]

    def mirrored_note(self) -> str | None:
        """The line stderr and the panel give a rig whose sides :func:`sides_by_place` swapped."""
        if not self.mirrored:
            return None
        return ("its bones named left stand on its right (a mirrored rig): they follow your right hand and foot, "
                "and those named right your left")

    def as_names(self) -> dict[str, str]:
        """role -> bone name, the rig's own bones only (not the wrists a hand role stands for)."""
        return {r: self.names[i] for r, i in self.roles.items() if r not in self.wrists}


_SIDE_SUFFIX = re.compile(
    r"^(?P<base>.+?)[\s._\-]*(?:(?P<s>left|right)|[\s._\-](?P<c>[lLrR]))(?P<num>[\s._\-]*\d+)?$", re.IGNORECASE
)
#: what a normalised base keeps: ASCII letters and digits, and Japanese (kana and kanji, for MMD)
_NOT_BASE = re.compile(r"[^0-9a-z\u3040-\u30ff\u4e00-\u9fff]+")
_SIDE_PREFIX = re.compile(r"^(?:(?P<s>[Ll]eft|[Rr]ight|LEFT|RIGHT)|(?P<c>[lLrR])(?:[\s._\-]+|(?=[A-Z])))(?P<base>.+)$")
_VRM = re.compile(r"^J_(?:Bip|Adj|Sec|Opt)_(?P<c>[CLR])_(?P<base>.+)$")
#: a namespace (``mixamorig_``, ``CC_Base_``, ``Character1_``, ``Bip01 ``, ``ValveBiped.Bip01_``)
#: or a numbering (a glTF export's ``_12``, Blender's ``.001`` on a second copy of a rig) is the
#: rig's own, and dropped, when at least this share of its bones have it
AFFIX_SHARE = 0.75
_NUMBERING = re.compile(r"[_.]\d+$")


def rig_affixes(names: list[str]) -> tuple[str, bool]:
    """The namespace prefix (ending in a separator) and whether a numbering suffix is shared by
    :data:`AFFIX_SHARE` of ``names``: ("", False) when none is."""
    if not names:
        return "", False
    counts: Counter[str] = Counter()
    for n in names:
        counts.update({n[: m.end()] for m in re.finditer(r"[\s._:\-]+", n) if m.end() < len(n)})
    need = AFFIX_SHARE * len(names)
    prefix = max((p for p, c in counts.items() if c >= need), key=len, default="")
    return prefix, sum(_NUMBERING.search(n) is not None for n in names) >= need


def _split_side(n: str, prefix: str) -> tuple[str, str]:
    """(side, the rest) of a name: namespaces dropped, the side marker split off."""
    m = _VRM.match(re.sub(r"^.*[:|]", "", n))
    if m:
        return {"C": "", "L": "left", "R": "right"}[m.group("c")], m.group("base")
    if prefix and n.startswith(prefix) and len(n) > len(prefix):
        n = n[len(prefix):]
    n = re.sub(r"^.*[:|]", "", n)
    n = re.sub(r"^(?:DEF|ORG|MCH)[-_.]", "", n)
    n = re.sub(r"\.x$", "", n)  # Auto-Rig Pro's centre bones: head.x, spine_01.x
    n = re.sub(r"^(?:Bip\d*|Bone)[\s_]+(?=[LR][\s_])", "", n)
    if n[:1] in ("左", "右") and len(n) > 1:  # MMD: 左腕, 右ひじ
        return ("left" if n[0] == "左" else "right"), n[1:]
    m = _SIDE_PREFIX.match(n)
    if m and len(m.group("base")) >= 2:
        s = m.group("s") or m.group("c")
        return ("left" if s.lower().startswith("l") else "right"), m.group("base")
    m = _SIDE_SUFFIX.match(n)
    if m:
        s = m.group("s") or m.group("c")
        return ("left" if s.lower().startswith("l") else "right"), m.group("base") + (m.group("num") or "")
    return "", n


def normalise(name: str, prefix: str = "", numbered: bool = False) -> tuple[str, str]:
    """Split a bone name into (side, base): side in {'left', 'right', ''}, base lower-case alphanumerics.
    ``prefix`` and ``numbered`` are the rig's shared affixes (:func:`rig_affixes`), dropped first.

    >>> normalise("mixamorig:LeftUpLeg"), normalise("thigh_l"), normalise("DEF-upper_arm.L.001")
    (('left', 'upleg'), ('left', 'thigh'), ('left', 'upperarm1'))
    >>> normalise("CC_Base_L_Upperarm", "CC_Base_"), normalise("LeftForeArm_22", numbered=True)
    (('left', 'upperarm'), ('left', 'forearm'))
    """
    n = unicodedata.normalize("NFKC", name).strip()
    if numbered:
        n = _NUMBERING.sub("", n) or n
    side, n = _split_side(n, prefix)
    base = _NOT_BASE.sub("", n.lower())
    base = re.sub(r"(?<![0-9])0+(?=[0-9])", "", base)
    if not side and base[:1] in ("l", "r") and re.sub(r"\d+$", "", base[1:]) in _SIDED_BASES:  # ASF: lfemur, rthumb1
        side, base = ("left" if base[0] == "l" else "right"), base[1:]
    return side, base


def is_neck(base: str) -> bool:
    """Whether a spine bone's normalised base says it is a neck (:data:`NECK_NAMES`: ``neck_01``,
    ``NeckTwist01``, ASF's ``lowerneck``)."""
    return any(k in base for k in NECK_NAMES)


def _deform(name: str) -> bool:
    """Whether a name marks a deform bone (Rigify's ``DEF-``), the copy the mesh follows."""
    return re.match(r"^(?:.*[:|])?DEF[-_.]", name.strip()) is not None


def _chain_ok(info: BoneInfo, a: int, b: int) -> bool:
    return a in info.ancestors(b)


def _by_names(info: BoneInfo, table: dict[str, tuple[str, ...]]) -> dict[str, int]:
    norm = info.norm
    found: dict[str, int] = {}

    def first(i: int) -> tuple[bool, int]:
        # when a name repeats: a deform bone (Rigify's DEF- against its ORG- and MCH- copies), then
        # the one nearest the root (twist copies come later)
        return not _deform(info.names[i]), len(info.ancestors(i))

    for want in table.get("head", HEAD_NAMES):
        hits = [i for i, (side, base) in enumerate(norm) if not side and base == want]
        if hits:
            found["head"] = min(hits, key=first)
            break
    for role, bases in table.items():
        if role == "head":
            continue
        for side in SIDES:
            key = f"{side}_{role}"
            for want in bases:
                hits = [i for i, (s, b) in enumerate(norm) if s == side and b == want]
                if hits:
                    found[key] = min(hits, key=first)
                    break
    return found


def _validate_limbs(info: BoneInfo, found: dict[str, int]) -> dict[str, int]:
    """Drop roles that break the hierarchy (upper -> lower -> end). A shoulder that does not carry
    its upper arm (Rigify's DEF-shoulder beside DEF-upper_arm), or toes not below their foot, are
    dropped, not the limb."""
    out = dict(found)
    for side in SIDES:
        for chain in (LEG_CHAIN, ARM_CHAIN):
            keys = [f"{side}_{r}" for r in chain]
            prev = None
            for k in keys:
                if k not in out:
                    continue
                if prev is not None and not _chain_ok(info, out[prev], out[k]):
                    del out[k]
                    continue
                prev = k
        sh, ua = f"{side}_shoulder", f"{side}_upper_arm"
        if sh in out and ua in out and not _chain_ok(info, out[sh], out[ua]):
            del out[sh]
    return out


def _named_between(info: BoneInfo, found: dict[str, int]) -> None:
    """A name that means two things, read by its place (in place): when a limb's upper bone has a
    name other conventions give the bone above it (a shoulder's, a pelvis's) and a bone between it
    and the middle one has an upper bone's name, that bone is the upper one. Rokoko's LeftShoulder
    (the clavicle) above LeftArm is, by anatomical names, the upper arm. The arm's bone so
    displaced is its shoulder."""
    def names(role: str) -> set[str]:
        return {b for t in CONVENTIONS.values() for b in t.get(role, ())}

    above = {"upper_arm": names("shoulder"), "upper_leg": set(HIPS_NAMES)}
    upper = {r: names(r) for r in above}
    for side in SIDES:
        for up, mid in (("upper_arm", "lower_arm"), ("upper_leg", "lower_leg")):
            U, M = f"{side}_{up}", f"{side}_{mid}"
            if U not in found or M not in found or not _chain_ok(info, found[U], found[M]):
                continue
            if info.norm[found[U]][1] not in above[up]:
                continue
            between = info.ancestors(found[M])
            between = between[: between.index(found[U])]
            hit = next((b for b in between if info.norm[b][0] == side and info.norm[b][1] in upper[up]
                        and not _twisty(info, b)), -1)
            if hit >= 0:
                if up == "upper_arm" and f"{side}_shoulder" not in found:
                    found[f"{side}_shoulder"] = found[U]
                found[U] = hit


def _score(found: dict[str, int]) -> int:
    return sum(1 for r in REQUIRED if r in found) * 10 + len(found)


def _lca(info: BoneInfo, bones: list[int]) -> int:
    paths = [[b] + info.ancestors(b) for b in bones]
    common = set(paths[0]).intersection(*map(set, paths[1:]))
    for b in paths[0]:
        if b in common:
            return b
    return -1


def _facing(info: BoneInfo) -> np.ndarray:
    """The rig's forward (unit, horizontal) from its structure alone: square to the widest spread
    of its bones (the arms'), towards where its two lowest leaves (the toes) point; -Y when that
    says nothing."""
    xy = info.heads[:, :2] - np.median(info.heads[:, :2], axis=0)
    if len(xy) < 3:
        return np.array([0.0, -1.0, 0.0])
    w, v = np.linalg.eigh(xy.T @ xy)
    fwd = np.array([-v[1, 1], v[0, 1], 0.0])  # square to the widest spread
    ch = info.children()
    leaves = sorted((i for i in range(len(info.names)) if not ch[i]), key=lambda i: info.tails[i][2])[:2]
    toes = sum((info.tails[i] - info.heads[i] for i in leaves), np.zeros(3))
    if w[1] < 1.5 * w[0] or abs(float(toes @ fwd)) < 1e-6:
        return np.array([0.0, -1.0, 0.0])
    return fwd if float(toes @ fwd) > 0 else -fwd


def _structural(info: BoneInfo) -> dict[str, int]:
    """Find the limbs from structure when names fail: leaves, heights and lateral extent. A rig that
    faces another way than -Y (its left at +X, as Blender's characters stand) is turned to it
    first (:func:`_facing`)."""
    fwd = _facing(info)
    if fwd[1] > -0.9:
        a = np.arctan2(-fwd[0], -fwd[1])  # the turn about Z that takes fwd to -Y
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        info = BoneInfo(info.names, info.parents, info.heads @ R.T, info.tails @ R.T)
    heads = info.heads
    pts = np.concatenate((heads, info.tails))
    zmin, zmax = float(pts[:, 2].min()), float(pts[:, 2].max())
    stature = zmax - zmin
    if stature <= 1e-6:
        return {}
    ch = info.children()
    leaves = [i for i in range(len(info.names)) if not ch[i]]
    if len(leaves) < 5:
        return {}
    tip = {i: info.tails[i] for i in leaves}
    cx = float(np.median(heads[:, 0]))
    rel = lambda v: (v[2] - zmin) / stature  # noqa: E731
    low = sorted(leaves, key=lambda i: tip[i][2])
    feet_l = [i for i in low if tip[i][0] > cx + 0.02 * stature and rel(tip[i]) < 0.1]
    feet_r = [i for i in low if tip[i][0] < cx - 0.02 * stature and rel(tip[i]) < 0.1]
    tops = [
        i
        for i in sorted(leaves, key=lambda i: -tip[i][2])
        if abs(tip[i][0] - cx) < 0.05 * stature and rel(tip[i]) > 0.85
    ]
    if not (feet_l and feet_r and tops):
        return {}
    hips = _lca(info, [feet_l[0], feet_r[0], tops[0]])
    if hips < 0:
        return {}
    out: dict[str, int] = {"hips": hips}
    for side, cand in (("left", feet_l), ("right", feet_r)):
        path = [b for b in [cand[0]] + info.ancestors(cand[0]) if hips in info.ancestors(b)][::-1]
        legs = _leg(info, path, cx, zmin, stature)
        if not legs:
            return {}
        out.update({f"{side}_{r}": b for r, b in zip(("upper_leg", "lower_leg", "foot"), legs)})
    head = _top_of_spine(info, out)
    if head < 0:
        return {}
    out["head"] = head
    head_anc = set(info.ancestors(head))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        lat = [i for i in leaves if sign * (tip[i][0] - cx) > 0.25 * stature and rel(tip[i]) > 0.4]
        if not lat:
            return {}
        far = max(lat, key=lambda i: sign * (tip[i][0] - cx))
        path = [far, *info.ancestors(far)][::-1]
        root = next((b for b in path[::-1] if b in head_anc), -1)
        if root < 0:
            return {}
        arm = path[path.index(root) + 1 :]
        if len(arm) < 3:
            return {}
        def dist(b: int, base: np.ndarray = heads[arm[0]]) -> float:
            return float(np.linalg.norm(heads[b] - base)) / stature

        ua = min(arm, key=lambda b: abs(dist(b) - 0.09))
        # the hand is where the arm branches into fingers, else the bone about 42 % of stature out;
        # the elbow is the bone between that splits the arm as a person's does (:data:`ELBOW_SHARE`:
        # twist bones between them are not joints)
        rest = arm[arm.index(ua) + 2 :]
        forks = [b for b in rest if len(ch[b]) >= 2]
        hd = forks[0] if forks else min(rest, key=lambda b: abs(dist(b) - 0.42), default=-1)
        la = _split(info, ua, hd, ELBOW_SHARE) if hd >= 0 else -1
        if la < 0 or hd < 0:
            return {}
        out.update({f"{side}_upper_arm": ua, f"{side}_lower_arm": la, f"{side}_hand": hd})
        if arm.index(ua) > 0:  # the first bone off the spine: the clavicle (a scapula may follow it)
            out[f"{side}_shoulder"] = arm[0]
    return out


#: the hip joints' centres are 0.05 of stature either side of the midline, the ankle 0.039 of it
#: above the floor (Drillis & Contini, as tabulated in Winter, ch. 4); a leg's upper bone is the
#: first one on the way down whose head is at least this share of stature off the midline (a CMU
#: LHipJoint or a MakeHuman pelvis.L, from the middle to the hip joint, is not)
HIP_OFF_MIDLINE = 0.025
ANKLE_HEIGHT = 0.039


def _leg(info: BoneInfo, path: list[int], cx: float, zmin: float, stature: float) -> tuple[int, int, int] | None:
    """A leg's (upper, lower, foot) bones on ``path``, the bones from the hips down to a foot's
    leaf: the upper one the first off the midline (:data:`HIP_OFF_MIDLINE`); the foot the first
    below it that runs more along the ground than up and down (ankle to ball), else the one whose
    head is nearest ankle height; the lower one the bone between that splits the leg as a
    person's does (:data:`KNEE_SHARE`)."""
    h, t = info.heads, info.tails
    lateral = [b for b in path if abs(h[b][0] - cx) > HIP_OFF_MIDLINE * stature]
    if len(lateral) < 3:
        return None
    ul = lateral[0]
    below = path[path.index(ul) + 2:]
    flat = [b for b in below if (h[b][2] - zmin) < 0.15 * stature
            and abs(t[b][2] - h[b][2]) < np.linalg.norm((t[b] - h[b])[:2]) and not _twisty(info, b)]
    ft = flat[0] if flat else min(below, key=lambda b: abs((h[b][2] - zmin) / stature - ANKLE_HEIGHT), default=-1)
    if ft < 0:
        return None
    ll = _split(info, ul, ft, KNEE_SHARE)
    if ll < 0:
        return None
    return ul, ll, ft


#: where a limb's middle joint splits it, as a share of the root-to-end distance: the upper arm
#: and forearm are 0.186 and 0.146 of stature, the thigh and shank 0.245 and 0.246 (Drillis &
#: Contini, "Body segment parameters", 1966, as tabulated in Winter, "Biomechanics and Motor
#: Control of Human Movement", ch. 4)
ELBOW_SHARE = 0.186 / (0.186 + 0.146)
KNEE_SHARE = 0.245 / (0.245 + 0.246)
#: names of the helper bones a limb's segment may be split into (Daz's lShldrTwist, Unreal's
#: upperarm_twist_01_l, MMD's 左腕捩): never one of the limb's joints
TWIST_MARKS = ("twist", "roll", "捩")


def _twisty(info: BoneInfo, b: int) -> bool:
    return any(m in info.norm[b][1] for m in TWIST_MARKS)


def _split(info: BoneInfo, top: int, end: int, share: float) -> int:
    """The bone strictly between ``top`` and its descendant ``end`` whose head splits the distance
    from top's head to end's nearest ``share`` (not a twist bone); -1 when there is none."""
    between = [b for b in info.ancestors(end) if b != top and top in info.ancestors(b) and not _twisty(info, b)]
    h = info.heads

    def off(b: int) -> float:
        up, low = float(np.linalg.norm(h[b] - h[top])), float(np.linalg.norm(h[end] - h[b]))
        return abs(up / max(up + low, 1e-12) - share)

    return min(between, key=off, default=-1)


def _fill_gaps(info: BoneInfo, found: dict[str, int]) -> dict[str, str]:
    """Infer, in place, a limb role the names missed from its named neighbours: the upper bone as
    the lower one's first ancestor (not a twist bone) that is not shared with the other side; the
    middle one as the bone between upper and end that splits the limb as a person's does
    (:data:`ELBOW_SHARE`, :data:`KNEE_SHARE`); a foot as the lower leg's descendant one thigh's
    length from the knee. Returns role -> how, for the report."""
    how: dict[str, str] = {}
    h = info.heads
    for side, other in (("left", "right"), ("right", "left")):
        for up, mid, end, share in (("upper_leg", "lower_leg", "foot", KNEE_SHARE),
                                    ("upper_arm", "lower_arm", "hand", ELBOW_SHARE)):
            U, M, E = (f"{side}_{r}" for r in (up, mid, end))
            shared = {a for r, b in found.items() if r.startswith(other + "_") for a in [b, *info.ancestors(b)]}
            if U not in found and M in found:
                b = next((a for a in info.ancestors(found[M]) if not _twisty(info, a)), -1)
                if b >= 0 and b not in shared and b not in found.values():
                    found[U] = b
                    how[U] = f"{info.names[b]}, the parent of {info.names[found[M]]}"
            if M not in found and U in found and E in found and _chain_ok(info, found[U], found[E]):
                b = _split(info, found[U], found[E], share)
                if b >= 0:
                    found[M] = b
                    how[M] = f"{info.names[b]}, between {info.names[found[U]]} and {info.names[found[E]]}"
            if up == "upper_leg" and E not in found and U in found and M in found:
                thigh = float(np.linalg.norm(h[found[M]] - h[found[U]]))
                below = [b for b in range(len(info.names)) if found[M] in info.ancestors(b) and not _twisty(info, b)]
                if below:
                    b = min(below, key=lambda b: abs(float(np.linalg.norm(h[b] - h[found[M]])) - thigh))
                    found[E] = b
                    how[E] = f"{info.names[b]}, a thigh's length below {info.names[found[M]]}"
    return how


def _fingers(info: BoneInfo, hand: int) -> dict[str, list[int]]:
    ch = info.children()
    out: dict[str, list[int]] = {}
    # fingers numbered from 0 (3ds Max Biped's and Valve's Finger0, the thumb, to Finger4)
    below = [b for b in range(len(info.names)) if hand in info.ancestors(b)]
    zero_based = any(info.norm[b][1] == "finger0" for b in below)
    stack = list(ch[hand])
    while stack:
        b = stack.pop()
        base = info.norm[b][1]
        numbered = re.fullmatch(r"finger([0-4])", base) if zero_based else None
        kind = FINGERS[int(numbered.group(1))] if numbered else next(
            (
                f
                for f, keys in FINGER_KEYS.items()
                if any(
                    base.startswith(k) or ("hand" in base and k in base and not k.startswith("finger")) for k in keys
                )
            ),
            None,
        )
        if any(k in base for k in ("carpal", "palm")):  # a metacarpal ("index_metacarpal_l": UE5) is the hand's
            kind = None
        if kind is None:
            stack.extend(ch[b])
            continue
        chain = _only_children(ch, b)
        # drop end/nub bones without deformation meaning (e.g. '..._end', '4')
        chain = [c for c in chain if not info.norm[c][1].endswith("end")][:4]
        out.setdefault(kind, chain)
    return out or _fingers_by_place(info, hand)


def _only_children(ch: list[list[int]], b: int) -> list[int]:
    """``b`` and the line of only children below it (a finger's bones)."""
    chain = [b]
    while len(ch[chain[-1]]) == 1:
        chain.append(ch[chain[-1]][0])
    return chain


def _fingers_by_place(info: BoneInfo, hand: int) -> dict[str, list[int]]:
    """The fingers when no name says which is which: each of the hand's children starts a chain (a
    line of only children; of four bones or more, the first is a metacarpal and left out). The
    thumb is the chain that turns furthest from the hand's own axis; the others are, from the
    front (:func:`_facing`) to the back, the index, middle, ring and little fingers. A single bone
    beside fingers of three or more (a prop socket on the hand) is not one; of more than five chains,
    the five with most bones, when they have more than the rest. Fewer than two chains, or more than
    five that their bones do not tell apart: no fingers."""
    ch = info.children()
    lines = sorted((_only_children(ch, b) for b in ch[hand]), key=len, reverse=True)
    if lines and len(lines[0]) >= 3:
        lines = [c for c in lines if len(c) > 1]
    if len(lines) > 5:
        lines = lines[:5] if len(lines[4]) > len(lines[5]) else []
    chains = [(c[1:] if len(c) >= 4 else c)[:3] for c in lines]
    if not 2 <= len(chains) <= 5:
        return {}
    h, t = info.heads, info.tails
    axis = t[hand] - h[hand]
    axis = axis / max(float(np.linalg.norm(axis)), 1e-12)

    def turn(c: list[int]) -> float:
        d = t[c[-1]] - h[c[0]]
        return -float(d @ axis) / max(float(np.linalg.norm(d)), 1e-12)

    thumb = max(chains, key=turn)
    fwd = _facing(info)
    rest = sorted((c for c in chains if c is not thumb), key=lambda c: -float(h[c[0]] @ fwd))
    return {"thumb": thumb, **dict(zip(FINGERS[1:], rest))}


def _spine_chain(info: BoneInfo, hips: int, head: int) -> list[int]:
    anc = info.ancestors(head)
    if hips not in anc:
        return []
    return anc[: anc.index(hips)][::-1]


def map_humanoid(info: BoneInfo, overrides: dict[str, str] | None = None, rig_name: str = "rig",
                 source: str = "--bone-map") -> HumanoidMap:
    """Map ``info`` to humanoid roles. ``overrides`` is {role: bone name} from ``source`` (the
    ``--bone-map``, the panel's table, a VRM's declared humanoid), named in its errors.

    Raises :class:`MappingError` naming the missing roles and the nearest candidate bones.
    """
    name_index = {n: i for i, n in enumerate(info.names)}
    best: dict[str, int] = {}
    best_conv = ""
    for conv, table in CONVENTIONS.items():
        found = _validate_limbs(info, _by_names(info, table))
        if _score(found) > _score(best):
            best, best_conv = found, conv
    _named_between(info, best)
    if best_conv == "mixamo" and any(b in ("lowerback", "hipjoint") for _, b in info.norm):
        best_conv = "cmu"  # MotionBuilder / CMU names share Mixamo's limb names
    limb_roles = [f"{s}_{r}" for s in SIDES for r in LIMB_ROLES]
    named = sum(r in best for r in limb_roles)
    inferred: dict[str, str] = {}
    if named < len(limb_roles):
        struct = _structural(info)
        if named < len(limb_roles) // 2:  # the names say little: the structure maps the rig
            if struct and _score(struct) > _score(best):
                best, best_conv = struct, "structure"
        else:  # the names map most roles: the structure only fills in the ones they missed
            for role, b in struct.items():  # limbs only: the core comes from the limbs found (below)
                if role.startswith(("left_", "right_")) and role not in best and b not in best.values():
                    best[role] = b
                    inferred[role] = f"{info.names[b]}, from the rig's structure"
            inferred.update(_fill_gaps(info, best))
            best = _validate_limbs(info, best)
            inferred = {r: v for r, v in inferred.items() if r in best}
    if overrides:
        for role, bone in overrides.items():
            if bone not in name_index:
                raise MappingError(
                    f"{rig_name}: {source} names bone '{bone}' for role '{role}', but the rig has no such bone"
                )
            best[role] = name_index[bone]
        best_conv = (best_conv + "+map") if best_conv else "map"
    if "head" not in best and not (overrides and "head" in overrides):
        h = _top_of_spine(info, best)
        if h >= 0:
            best["head"] = h
            inferred["head"] = f"{info.names[h]}, the top of the spine chain"
    if not (overrides and ("head" in overrides or "hips" in overrides)):
        _head_over_a_pelvis(info, best, inferred)
    had_hips = "hips" in best
    # hips = lowest common ancestor of the legs and the head (handles Root -> pelvis and Rigify)
    if (
        "head" in best
        and "left_upper_leg" in best
        and "right_upper_leg" in best
        and not (overrides and "hips" in overrides)
    ):
        lca = _lca(info, [best["left_upper_leg"], best["right_upper_leg"], best["head"]])
        if lca >= 0:
            best["hips"] = lca
            if not had_hips and info.norm[lca] not in [("", n) for n in HIPS_NAMES]:
                inferred["hips"] = f"{info.names[lca]}, the common ancestor of the legs and the spine"
    chain: list[int] = []
    necks: list[int] = []
    if "hips" in best and "head" in best:
        chain = _spine_chain(info, best["hips"], best["head"])
        if overrides and "spine" in overrides:
            s = best["spine"]
            if s in chain:
                chain = chain[chain.index(s) :]
        if chain:
            best["spine"] = chain[0]
            necks = [b for b in chain if is_neck(info.norm[b][1])]
            if necks and (overrides is None or "neck" not in overrides):
                best["neck"] = necks[0]
            arms = [best.get(f"{s}_upper_arm") for s in SIDES]
            if all(a is not None for a in arms):
                c = _lca(info, arms)  # type: ignore[arg-type]
                if c in chain and c != chain[0]:
                    best["chest"] = c
    wrists: dict[str, int] = {}  # a hand role with no hand bone: the wrist is that forearm's tail
    for side in SIDES:
        la = best.get(f"{side}_lower_arm")
        if f"{side}_hand" not in best and la is not None:
            wrists[f"{side}_hand"] = la
            inferred[f"{side}_hand"] = f"the tail of {info.names[la]} (no hand bone: the wrist, without a hand)"
    missing = [r for r in REQUIRED if r not in best and r not in wrists]
    if missing:
        raise MappingError(_missing_message(info, missing, rig_name))
    if overrides:
        _check_overrides(info, best, set(overrides), rig_name, source)
    norm = info.norm
    for side in SIDES:
        # shoulders and toes when the convention did not name them: the bone between chest and upper arm
        ua = best[f"{side}_upper_arm"]
        p = int(info.parents[ua])
        if f"{side}_shoulder" not in best and p >= 0 and p not in chain and p != best["hips"]:
            best[f"{side}_shoulder"] = p
        ft = best[f"{side}_foot"]
        kids = info.children()[ft]
        if f"{side}_toes" not in best and len(kids) == 1:
            best[f"{side}_toes"] = kids[0]
        eyes = [
            i for i, (s, b) in enumerate(norm) if s == side and b in EYE_NAMES and best["head"] in info.ancestors(i)
        ]
        if eyes:
            best[f"{side}_eye"] = eyes[0]
    fingers = {side: _fingers(info, best[f"{side}_hand"]) for side in SIDES if f"{side}_hand" in best}
    return HumanoidMap(roles=best, spine_chain=chain, fingers=fingers, convention=best_conv, names=list(info.names),
                       inferred=inferred, wrists=wrists, necks=necks)


#: a side is swapped only when the limbs named left stand this share of a leg's length on the right
MIRRORED_MIN_LEG_SHARE = 0.1


def _other_side(key: str) -> str:
    for a, b in (("left", "right"), ("right", "left")):
        if key == a or key.startswith(a + "_"):
            return b + key[len(a):]
    return key


def sides_by_place(info: BoneInfo, hmap: HumanoidMap) -> bool:
    """Give the sides by where the limbs stand, not by their names: when the legs and the arms
    named left both stand on the character's right (a rig mirrored by a negative scale, or one
    named from the viewer's side), swap every sided role, finger and wrist, so that the user's
    left hand drives the hand on the avatar's left, the one it meets when walking in. The
    character's right is its forward (heel to toes: toes joints, else the feet's tails) crossed
    with up. Returns whether it swapped; a rig whose feet give no forward is left as named."""
    r = hmap.roles
    ends = [(r[f"{s}_foot"], r.get(f"{s}_toes")) for s in SIDES if f"{s}_foot" in r]
    fwd = np.zeros(3)
    for foot, toes in ends:
        fwd += (info.heads[toes] if toes is not None else info.tails[foot]) - info.heads[foot]
    fwd[2] = 0.0
    legs = [r.get(f"{s}_{b}") for s in SIDES for b in ("upper_leg", "foot")]
    arms = [r.get(f"{s}_{b}") for s in SIDES for b in ("upper_arm", "lower_arm")]
    if any(b is None for b in legs + arms):
        return False
    leg = float(np.linalg.norm(info.heads[legs[0]] - info.heads[legs[1]]))  # the left hip to its ankle
    if leg <= 0.0 or np.linalg.norm(fwd) < MIRRORED_MIN_LEG_SHARE * leg:
        return False
    right = np.cross(fwd / np.linalg.norm(fwd), (0.0, 0.0, 1.0))

    def left_on_right(pair: list) -> bool:  # (left upper, left lower, right upper, right lower)
        d = info.heads[pair[0]] + info.heads[pair[1]] - info.heads[pair[2]] - info.heads[pair[3]]
        return float(d @ right) > 2.0 * MIRRORED_MIN_LEG_SHARE * leg

    if not (left_on_right(legs) and left_on_right(arms)):
        return False
    hmap.roles = {_other_side(k): v for k, v in hmap.roles.items()}
    hmap.inferred = {_other_side(k): v for k, v in hmap.inferred.items()}
    hmap.wrists = {_other_side(k): v for k, v in hmap.wrists.items()}
    hmap.fingers = {_other_side(k): v for k, v in hmap.fingers.items()}
    hmap.mirrored = True
    return True


#: each role above the next in a humanoid's hierarchy: (upper, lower)
_ABOVE = [(f"{s}_{a}", f"{s}_{b}") for s in SIDES for chain in (LEG_CHAIN, ("shoulder", *ARM_CHAIN))
          for a, b in pairwise(chain)] + [("hips", f"{s}_upper_leg") for s in SIDES] + [
    ("hips", "head"), ("spine", "head")]


def _check_overrides(info: BoneInfo, roles: dict[str, int], given: set[str], rig_name: str, source: str) -> None:
    """Refuse a bone map (``source``) that breaks the humanoid it names: one bone for two roles, or a role
    not below the one above it (a hand that is not below its forearm)."""
    by_bone: dict[int, str] = {}
    for role, b in roles.items():
        if b in by_bone and (role in given or by_bone[b] in given):
            raise MappingError(f"{rig_name}: {source} gives bone '{info.names[b]}' two roles, "
                               f"{by_bone[b]} and {role}")
        by_bone.setdefault(b, role)
    for up, low in _ABOVE:
        named = up in given or low in given
        if named and up in roles and low in roles and not _chain_ok(info, roles[up], roles[low]):
            raise MappingError(f"{rig_name}: {source} puts {low} ('{info.names[roles[low]]}') where it is not below "
                               f"{up} ('{info.names[roles[up]]}'); a humanoid's {low} hangs from its {up}")


def _head_over_a_pelvis(info: BoneInfo, found: dict[str, int], inferred: dict[str, str]) -> None:
    """The hips are where the legs and the spine meet. When the head found shares no bone with the
    legs short of one far below the hip joints (a generated Rigify rig: its DEF spine hangs from the
    root at the floor, its DEF legs from the control rig's torso), another head candidate whose
    spine meets the legs at the pelvis is taken instead (Rigify's ORG-spine.006, which its DEF
    head copies); in place, said in ``inferred``."""
    legs = [found[f"{s}_upper_leg"] for s in SIDES if f"{s}_upper_leg" in found]
    if "head" not in found or len(legs) < len(SIDES):
        return
    pts = np.concatenate((info.heads, info.tails))
    hip_z = float(np.mean(info.heads[legs, 2]))
    reach = hip_z - float(pts[:, 2].min())

    def gap(h: int) -> float:
        lca = _lca(info, [*legs, h])
        return float("inf") if lca < 0 else abs(float(info.heads[lca, 2]) - hip_z)

    now = gap(found["head"])
    if now <= 0.25 * reach:
        return
    cands = [i for i, (s, b) in enumerate(info.norm) if not s and b in HEAD_NAMES + ("spine6",)]
    alt = min(cands, key=gap, default=-1)
    if alt >= 0 and gap(alt) <= 0.25 * reach:
        found["head"] = alt
        inferred["head"] = f"{info.names[alt]}, the head whose spine meets the legs at the pelvis"


def _top_of_spine(info: BoneInfo, found: dict[str, int]) -> int:
    """The head when no name says which bone it is: from the bone the arms hang from (else the
    hips, else the one the legs do) up the central chain (away from the limbs, towards the highest point), its last
    real bone: not an end nub at the top of the skull (named ..end, ..nub, ..top or ..tip, or
    starting above 97 % of the stature, or shorter than 2 % of it), nor a bone that hangs down
    from the skull (MakeHuman's face bones hang from its crown)."""
    arms = [found.get(f"{s}_upper_arm") for s in SIDES]
    legs = [found.get(f"{s}_upper_leg") for s in SIDES]
    groups = [arms, [found.get("hips")], legs]  # (the legs may hang from a pelvis below the hips)
    base = next((_lca(info, [b for b in group if b is not None]) for group in groups
                 if all(b is not None for b in group)), -1)
    if base < 0:
        return -1
    pts = np.concatenate((info.heads, info.tails))
    zmin, zmax = float(pts[:, 2].min()), float(pts[:, 2].max())
    stature = max(zmax - zmin, 1e-6)
    ch = info.children()
    # the limbs' branches (a shoulder, a hip joint) are not the spine
    off_limb = set()
    for role, b in found.items():
        if role.startswith(("left_", "right_")):
            off_limb.update([b, *info.ancestors(b)])

    def top(b: int) -> float:
        stack, best = [b], -np.inf
        while stack:
            x = stack.pop()
            best = max(best, float(info.heads[x][2]), float(info.tails[x][2]))
            stack.extend(ch[x])
        return best

    path, b = [], base
    while ch[b]:
        # not into a bone that hangs down from the skull (a face bone from its crown)
        kids = [k for k in ch[b] if k not in off_limb and info.tails[k][2] >= info.heads[k][2] - 0.01 * stature]
        if not kids:
            break
        b = max(kids, key=top)
        path.append(b)
    length = np.linalg.norm(info.tails - info.heads, axis=-1) / stature
    while path and (info.norm[path[-1]][1].endswith(("end", "nub", "top", "tip"))
                    or (info.heads[path[-1]][2] - zmin) / stature > 0.97 or length[path[-1]] < 0.02):
        path.pop()  # an end nub at the top of the skull (an exporter's leaf bone)
    return path[-1] if path else -1


#: the fewest bones a humanoid can be mapped from: hips, spine, head, each leg's thigh, shin and
#: foot, each arm's upper arm and forearm (a missing hand's wrist is the forearm's tail)
MIN_HUMANOID_BONES = 13


def _missing_message(info: BoneInfo, missing: list[str], rig_name: str) -> str:
    if len(info.names) < MIN_HUMANOID_BONES:  # nothing to suggest: a prop's, a camera rig's, one bone's
        shown = ", ".join(info.names[:5]) + (" ..." if len(info.names) > 5 else "")
        return (f"{rig_name}: not a humanoid rig: it has {counted(len(info.names), 'bone')} "
                f"({shown}), and a humanoid has at least {MIN_HUMANOID_BONES} (hips, spine, head, each leg's "
                "thigh, shin and foot, each arm's upper arm and forearm)")
    norm = {n: b for n, (_, b) in zip(info.names, info.norm)}
    hints = []
    for role in missing[:4]:
        base = role.split("_", 1)[1] if role.startswith(("left_", "right_")) else role
        want = [base.replace("_", "")] + [b for t in CONVENTIONS.values() for b in t.get(base, ())]
        scored = sorted(info.names, key=lambda n: -max(difflib.SequenceMatcher(None, norm[n], w).ratio() for w in want))
        hints.append(f"{role} (nearest: {', '.join(scored[:3]) if scored else 'none'})")
    more = f" and {len(missing) - 4} more ({', '.join(missing[4:])})" if len(missing) > 4 else ""
    return (
        f"{rig_name}: not a humanoid rig this tool can map; missing roles: "
        + "; ".join(hints)
        + more
        + ". Pass --bone-map MAP.json ({role: bone}) to name them"
    )
