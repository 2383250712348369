"""The rig as plain arrays: rest pose, forward kinematics in "delta" form, T-pose, eye point (no bpy).

Poses are described by one world-space *delta* rotation per bone, relative to a reference pose
(the rest pose, or the computed T-pose): the bone's world rotation is ``D_b R_b`` and its head is
``p_parent + D_parent (P_b - P_parent)``. Bones that nothing drives take their parent's delta, i.e.
they follow rigidly. Every function vectorises over leading frame axes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import rotations as rq
from .errors import MappingError, RigError
from .humanoid import FINGER_ROLES, FINGERS, SIDES, BoneInfo, HumanoidMap, map_humanoid, sides_by_place

UP = np.array([0.0, 0.0, 1.0])


@dataclass
class Rig:
    """A rig in world space at its imported transform (metres, Z up).

    ``rest_pos`` (B, 3) bone heads and ``rest_rot`` (B, 4) bone orientations in world space;
    ``rest_local`` (B, 4, 4) Blender ``Bone.matrix_local`` (armature space); ``object_matrix`` (4, 4)
    the armature object's world matrix at import; ``floor`` and ``top`` the z of the soles and of the
    top of the head when a mesh says (None for a bare skeleton: :func:`compute_tpose` then finds the
    floor from the joints).
    """

    name: str
    names: list[str]
    parents: np.ndarray
    rest_local: np.ndarray
    tails_local: np.ndarray
    object_matrix: np.ndarray
    floor: float | None  # z of the soles (the mesh's bottom); None: a bare skeleton
    top: float | None = None  # z of the top of the head (the mesh's top); None: a bare skeleton
    #: z of the top of the meshes that reach the feet (the body's; a hat or hair kept as a mesh of
    #: its own is above it); None: as ``top``
    body_top: float | None = None
    hmap: HumanoidMap | None = None
    levels: list[np.ndarray] = field(default_factory=list)
    #: Blender's per-bone flags (B,): ``use_connect`` (the head is glued to the parent's tail: a
    #: location does nothing), ``use_local_location`` and ``use_inherit_rotation``; empty: Blender's
    #: defaults (not connected, local location, inherited rotation)
    #: how many of the bones are Blender's (virtual bones, :meth:`map`'s wrists, come after them)
    n_real: int = -1
    connected: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    local_location: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    inherit_rotation: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    #: the humanoid the rig file itself declares (a VRM's humanBones): role -> bone name, taken as
    #: its bone map under the user's (:meth:`map`)
    declared: dict[str, str] = field(default_factory=dict)
    #: the fingers it declares: side -> finger -> bone names from the hand out (:meth:`map` takes a
    #: side's when at least two of them are chains below its hand)
    declared_fingers: dict[str, dict[str, list[str]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        B = len(self.names)
        if self.n_real < 0:
            self.n_real = B
        self.connected = np.asarray(self.connected, bool) if len(self.connected) else np.zeros(B, bool)
        self.local_location = np.asarray(self.local_location, bool) if len(self.local_location) else np.ones(B, bool)
        self.inherit_rotation = (np.asarray(self.inherit_rotation, bool) if len(self.inherit_rotation)
                                 else np.ones(B, bool))
        m = self.object_matrix
        lin = m[:3, :3]
        self.object_scale = float(np.cbrt(abs(np.linalg.det(lin))))
        self.object_rot = rq.qfrommat(lin / self.object_scale)
        heads_l = self.rest_local[:, :3, 3]
        self.rest_pos = heads_l @ lin.T + m[:3, 3]
        self.rest_tails = self.tails_local @ lin.T + m[:3, 3]
        self.rest_local_rot = rq.qfrommat(self.rest_local[:, :3, :3])
        self.rest_rot = rq.qmul(self.object_rot, self.rest_local_rot)
        depth = np.zeros(len(self.names), dtype=np.int64)
        for i in range(len(self.names)):
            p, d = self.parents[i], 0
            while p >= 0:
                d += 1
                p = self.parents[p]
            depth[i] = d
        self.depth = depth
        self.levels = [np.nonzero(depth == d)[0] for d in range(1, int(depth.max()) + 1)] if len(depth) else []
        self.roots = np.nonzero(self.parents < 0)[0]

    @property
    def info(self) -> BoneInfo:
        return BoneInfo(self.names, self.parents, self.rest_pos, self.rest_tails)

    def map(self, overrides: dict[str, str] | None = None, given_by: str = "--bone-map") -> HumanoidMap:
        """Map the bones to humanoid roles (``overrides``: the user's bone map, over the rig's own
        :attr:`declared` one; ``given_by`` names it in messages). A hand role with no hand bone becomes a *virtual* bone
        at its forearm's tail (the wrist), appended after the rig's own bones: the solve places it
        like any bone, nothing writes it to Blender (see :attr:`n_real`)."""
        self._drop_virtual()
        overrides = overrides or {}
        finger_map = {k: v for k, v in overrides.items() if k in FINGER_ROLES}
        overrides = {k: v for k, v in overrides.items() if k not in FINGER_ROLES}
        given = {**self.declared, **overrides}
        source = given_by if not self.declared else "the rig's own humanoid (VRM)" + (
            f" and {given_by}" if overrides else "")
        hmap = map_humanoid(self.info, given or None, rig_name=self.name, source=source)
        if self.declared:
            hmap.convention = "vrm" + ("+map" if overrides else "")
        index = {n: i for i, n in enumerate(self.names)}
        for side, chains in self._declared_chains(hmap, index).items():
            hmap.fingers[side] = chains
        self._mapped_fingers(hmap, finger_map, index)
        sides_by_place(self.info, hmap)
        for role, forearm in hmap.wrists.items():
            hmap.roles[role] = self._add_virtual(forearm, f"{self.names[forearm]} (wrist)")
        hmap.names = list(self.names)
        self.hmap = hmap
        return hmap

    def _off_chain(self, hmap: HumanoidMap, side: str, bones: list[int]) -> int:
        """How many of ``bones`` (-1: no such bone) make a finger of ``side``'s hand: each below the
        one before, the first below the hand (a hand bone of the rig's own). ``len(bones)``: all."""
        hand = hmap.roles.get(f"{side}_hand")
        if hand is None or f"{side}_hand" in hmap.wrists:
            return 0
        info, above = self.info, hand
        for k, b in enumerate(bones):
            if b < 0 or above not in info.ancestors(b):
                return k
            above = b
        return len(bones)

    def _declared_chains(self, hmap: HumanoidMap, index: dict[str, int]) -> dict[str, dict[str, list[int]]]:
        """Per side, the :attr:`declared_fingers` that are fingers of its hand (:meth:`_off_chain`)
        and share no bone with another (sides with fewer than two are left out)."""
        out = {}
        for side, fingers in self.declared_fingers.items():
            chains: dict[str, list[int]] = {}
            for finger, names in fingers.items():
                bones = [index.get(n, -1) for n in names] if isinstance(names, list) else []
                taken = {b for c in chains.values() for b in c}
                if (finger in FINGERS and side in SIDES and bones and not taken & set(bones)
                        and self._off_chain(hmap, side, bones) == len(bones)):
                    chains[finger] = bones
            if len(chains) >= 2:
                out[side] = chains
        return out

    def _mapped_fingers(self, hmap: HumanoidMap, finger_map: dict[str, str], index: dict[str, int]) -> None:
        """The fingers a bone map names (``left_index_1`` .. ``_3``), in place of those found: each a
        finger of its hand (:meth:`_off_chain`), no bone in two; else one :class:`MappingError`
        line naming the bone."""
        given: dict[int, str] = {}  # bone -> the finger key the map gave it
        if finger_map and not hmap.convention.endswith("+map"):
            hmap.convention += "+map"
        for side in SIDES:
            for finger in FINGERS:
                keys = [f"{side}_{finger}_{k}" for k in (1, 2, 3) if f"{side}_{finger}_{k}" in finger_map]
                if not keys:
                    continue
                chain = [index.get(finger_map[key], -1) for key in keys]
                ok = self._off_chain(hmap, side, chain)
                if ok < len(chain):
                    key, bone = keys[ok], finger_map[keys[ok]]
                    if f"{side}_hand" not in hmap.roles or f"{side}_hand" in hmap.wrists:
                        why = f"the rig has no {side} hand bone"
                    elif chain[ok] < 0:
                        why = f"bone '{bone}' is not in the rig"
                    else:
                        up = keys[ok - 1] if ok else f"{side}_hand"
                        why = f"it is not below {up} ('{self.names[chain[ok - 1] if ok else hmap.roles[up]]}')"
                    raise MappingError(f"{self.name}: --bone-map puts {key} on '{bone}', but {why}")
                for key, b in zip(keys, chain):
                    if b in given:
                        raise MappingError(f"{self.name}: --bone-map gives bone '{finger_map[key]}' to {key} and to "
                                           f"{given[b]}")
                    given[b] = key
                fingers = hmap.fingers.setdefault(side, {})
                for other in [f for f, c in fingers.items() if f != finger and set(c) & set(chain)]:
                    del fingers[other]  # the bones the map gives this finger are not another's
                fingers[finger] = chain

    def _add_virtual(self, parent: int, name: str) -> int:
        """A bone at ``parent``'s tail, oriented like it, a quarter of its length long."""
        rest = self.rest_local[parent].copy()
        rest[:3, 3] = self.tails_local[parent]
        tail = self.tails_local[parent] + 0.25 * (self.tails_local[parent] - self.rest_local[parent][:3, 3])
        self.names = [*self.names, name]
        self.parents = np.append(self.parents, parent)
        self.rest_local = np.concatenate((self.rest_local, rest[None]))
        self.tails_local = np.concatenate((self.tails_local, tail[None]))
        for flag, v in (("connected", True), ("local_location", True), ("inherit_rotation", True)):
            setattr(self, flag, np.append(getattr(self, flag), v))
        self.__post_init__()
        return len(self.names) - 1

    def _drop_virtual(self) -> None:
        if len(self.names) == self.n_real:
            return
        n = self.n_real
        self.names, self.parents = self.names[:n], self.parents[:n]
        self.rest_local, self.tails_local = self.rest_local[:n], self.tails_local[:n]
        for flag in ("connected", "local_location", "inherit_rotation"):
            setattr(self, flag, getattr(self, flag)[:n])
        self.__post_init__()

    def idx(self, role: str) -> int:
        assert self.hmap is not None
        return self.hmap.roles[role]

    def has(self, role: str) -> bool:
        return self.hmap is not None and role in self.hmap.roles

    def subtree(self, b: int) -> np.ndarray:
        """Indices of ``b`` and all its descendants."""
        mask = np.zeros(len(self.names), dtype=bool)
        mask[b] = True
        for lvl in self.levels:
            mask[lvl] |= mask[self.parents[lvl]]
        return np.nonzero(mask)[0]


def fk(rig: Rig, ref_pos: np.ndarray, deltas: np.ndarray, root_pos: np.ndarray | None = None) -> np.ndarray:
    """Bone heads for world deltas ``deltas`` (..., B, 4) about the reference pose ``ref_pos`` (B, 3).

    Root bones sit at ``root_pos`` (..., R, 3) when given, else at their reference positions.
    Returns (..., B, 3).
    """
    lead = deltas.shape[:-2]
    pos = np.broadcast_to(ref_pos, lead + ref_pos.shape).copy()
    if root_pos is not None:
        pos[..., rig.roots, :] = root_pos
    for lvl in rig.levels:
        par = rig.parents[lvl]
        pos[..., lvl, :] = pos[..., par, :] + rq.qrot(deltas[..., par, :], ref_pos[lvl] - ref_pos[par])
    return pos


def forward_of(rig: Rig) -> np.ndarray:
    """The rig's facing direction (unit, horizontal): from the feet towards the toes, else -Y."""
    dirs = []
    for side in ("left", "right"):
        if rig.has(f"{side}_toes"):
            d = rig.rest_pos[rig.idx(f"{side}_toes")] - rig.rest_pos[rig.idx(f"{side}_foot")]
            dirs.append(d)
    if dirs:
        d = np.mean(dirs, axis=0)
        d[2] = 0.0
        if np.linalg.norm(d) > 1e-4:
            return d / np.linalg.norm(d)
    # knees bend forward: use the lateral axis from the hips (left minus right) crossed with up
    if rig.has("left_upper_leg") and rig.has("right_upper_leg"):
        lat = rig.rest_pos[rig.idx("left_upper_leg")] - rig.rest_pos[rig.idx("right_upper_leg")]
        lat[2] = 0.0
        if np.linalg.norm(lat) > 1e-4:
            # left is -right; forward = up x right... with right = -lat: forward = cross(up, -lat)... see below
            right = -lat / np.linalg.norm(lat)
            return np.cross(UP, right)
    return np.array([0.0, -1.0, 0.0])


def right_of(forward: np.ndarray) -> np.ndarray:
    """The character's right for a forward direction (Blender: right = forward x up)."""
    r = np.cross(forward, UP)
    return r / np.linalg.norm(r)


@dataclass
class TPose:
    """The computed T-pose: world deltas from rest, bone heads and orientations, frame and eye point."""

    deltas: np.ndarray  # (B, 4) from rest
    pos: np.ndarray  # (B, 3)
    rot: np.ndarray  # (B, 4)
    forward: np.ndarray
    right: np.ndarray
    eye: np.ndarray  # (3,)
    floor: float
    floor_rule: str = ""  # which rule gave the floor (for the report)
    eye_rule: str = ""  # which rule gave the eye point

    @property
    def eye_height(self) -> float:
        return float(self.eye[2] - self.floor)


#: the most the rig's spine (hips to head, in the world) may lean from Blender's +Z at rest
MAX_REST_LEAN_DEG = 45.0


def check_upright(rig: Rig) -> None:
    """Refuse a rig that lies down or stands on its head in the world (an FBX imported with the
    wrong axes, a character rotated on its back): its height, feet and facing would be measured
    along the wrong axis and the avatar scaled several times too big."""
    spine = rig.rest_pos[rig.idx("head")] - rig.rest_pos[rig.idx("hips")]
    n = float(np.linalg.norm(spine))
    if n < 1e-9:
        return
    lean = float(np.degrees(np.arccos(np.clip(spine[2] / n, -1.0, 1.0))))
    if lean > MAX_REST_LEAN_DEG:
        how = "stands on its head" if lean > 135.0 else "lies down"
        raise RigError(f"{rig.name}: the rig {how} (its head is {lean:.0f} deg from straight above its hips; "
                       "Blender's +Z is up): rotate it upright (the importer's Forward/Up axes, or the object's "
                       "rotation), then try again")


def compute_tpose(rig: Rig) -> TPose:
    """Bring arms horizontal and sideways, legs vertical, keeping hands with the forearms and feet flat.

    Rigs already in a T-pose come back unchanged (to rounding). Only joint positions and the hierarchy
    are used, so the same skeleton gives the same T-pose whatever its bone rolls.
    """
    B = len(rig.names)
    check_upright(rig)
    fwd = forward_of(rig)
    right = right_of(fwd)
    D = np.tile(rq.IDENTITY, (B, 1))
    driven = np.zeros(B, dtype=bool)
    for b in rig.roots:
        driven[b] = True

    def apply(b: int, q: np.ndarray) -> None:
        sub = rig.subtree(b)
        D[sub] = rq.qmul(q, D[sub])

    for side, sign in (("left", -1.0), ("right", 1.0)):
        chains = ((f"{side}_upper_arm", f"{side}_lower_arm", f"{side}_hand", sign * right, True),
                  (f"{side}_upper_leg", f"{side}_lower_leg", f"{side}_foot", -UP, False))
        for a, m, e, want, is_arm in chains:
            ia, im, ie = rig.idx(a), rig.idx(m), rig.idx(e)
            for j, k in ((ia, im), (im, ie)):
                pos = fk(rig, rig.rest_pos, D)
                apply(j, rq.qbetween(pos[k] - pos[j], want))
            if not is_arm:
                # feet keep their rest orientation (flat on the floor); toes follow the feet
                D[rig.subtree(ie)] = rq.IDENTITY
    pos = fk(rig, rig.rest_pos, D)
    rot = rq.qmul(D, rig.rest_rot)
    if rig.floor is not None:
        floor, floor_rule = float(rig.floor), "the bottom of the rig's mesh"
    else:
        floor, floor_rule = sole_of(rig, pos)
    eye, eye_rule = eye_point(rig, pos, fwd, floor)
    return TPose(deltas=D, pos=pos, rot=rot, forward=fwd, right=right, eye=eye, floor=floor, floor_rule=floor_rule,
                 eye_rule=eye_rule)


#: A bare skeleton (no mesh) has no sole to stand on, and its leaf bones' tails are not evidence
#: (Blender's FBX and glTF importers give a leaf bone an invented length; a BVH End Site is not the
#: skin either): the floor comes from the joints. The ankle joint is 0.039 of the stature above the
#: floor and the hip joint 0.530 (Drillis & Contini, "Body segment parameters", 1966; Winter,
#: "Biomechanics and motor control of human movement", table 4.1), so the sole is below the ankle
#: by 0.0794 of the leg (hip joint to ankle); a toe joint (the ball of the foot) is at least 2 % of
#: the leg above it.
ANKLE_SOLE_OF_LEG = 0.039 / (0.530 - 0.039)
TOE_SOLE_OF_LEG = 0.02


def sole_of(rig: Rig, pos: np.ndarray) -> tuple[float, str]:
    """The floor under a bare skeleton in its T-pose ``pos``: the lower of the soles the ankle and
    toe joints imply (see :data:`ANKLE_SOLE_OF_LEG`), never a leaf bone's tail."""
    cands = []
    for side in ("left", "right"):
        ankle, hip = pos[rig.idx(f"{side}_foot")], pos[rig.idx(f"{side}_upper_leg")]
        leg = float(hip[2] - ankle[2])
        cands.append(ankle[2] - ANKLE_SOLE_OF_LEG * leg)
        if rig.has(f"{side}_toes"):
            cands.append(pos[rig.idx(f"{side}_toes")][2] - TOE_SOLE_OF_LEG * leg)
    return float(min(cands)), "the ankle and toe joints (no mesh: the sole at 0.079 of the leg below the ankle)"


#: Without eye bones, on a rig with a mesh, the eyes are at this fraction of the avatar's height
#: (floor to the top of the mesh): the mean eye height is 0.936 of stature (Drillis & Contini 1966).
EYE_HEIGHT_FRACTION = 0.935
#: On a bare skeleton the top of the head is unknown, so the eyes are placed from the head joint and
#: the shoulders: above the head joint by this fraction of the head joint's height over the shoulder
#: joints (stature fractions: shoulder 0.818-0.84, head joint 0.90, eyes 0.936, so about 0.55; on
#: CMU 01_01 and a Biovision boxing skeleton this lands within 0.5 % of the End Site's estimate where
#: that one is plausible)
EYE_OVER_HEAD_OF_NECK = 0.55
#: either way the eyes are kept between 1 and 12 cm above the head joint, and in front of it by 4.5 %
#: of its height above the floor
EYE_ABOVE_HEAD_JOINT = (0.01, 0.12)
EYE_FORWARD_FRACTION = 0.045
#: the body's meshes (those that reach the feet) give the height when they cover the head: their top
#: is at least this fraction of the head joint's height above it (the crown is 0.09-0.14 above it
#: on the sample rigs; a body whose head is a mesh of its own ends at the neck, below the joint)
BODY_TOP_OVER_HEAD_JOINT = 0.04


#: eye bones are where eyes are when their midpoint is within these fractions of the head joint's
#: height above the floor: below or above the head joint (-, +), in front of or beside it, and the
#: two apart (the MakeHuman rig's: 0.02 above, 0.07 in front, 0.04 apart); elsewhere (an export
#: that left them at the origin, a face rig's controls) they are left out and said so
EYE_BONES_PLAUSIBLE = {"below": 0.05, "above": 0.2, "aside": 0.15, "apart": 0.1}


def _eye_bones_misplaced(rig: Rig, pos: np.ndarray, floor: float) -> str | None:
    """Why the eye bones cannot be the eyes (:data:`EYE_BONES_PLAUSIBLE`), or None."""
    h = pos[rig.idx("head")]
    left, right = pos[rig.idx("left_eye")], pos[rig.idx("right_eye")]
    size = max(float(h[2] - floor), 1e-9)
    m = 0.5 * (left + right)
    lim = EYE_BONES_PLAUSIBLE
    dz, aside, apart = float(m[2] - h[2]), float(np.linalg.norm((m - h)[:2])), float(np.linalg.norm(left - right))
    if dz < -lim["below"] * size or dz > lim["above"] * size:
        return f"{abs(dz) * 100:.0f} cm {'below' if dz < 0 else 'above'} the head joint"
    if aside > lim["aside"] * size:
        return f"{aside * 100:.0f} cm beside the head joint"
    if apart > lim["apart"] * size:
        return f"{apart * 100:.0f} cm apart"
    return None


def eye_point(rig: Rig, pos: np.ndarray, forward: np.ndarray, floor: float) -> tuple[np.ndarray, str]:
    """The point between the eyes for bone heads ``pos`` standing on ``floor``, and the rule that
    gave it: the eye bones' midpoint if the rig has both where eyes can be (:func:`_eye_bones_misplaced`),
    else :data:`EYE_HEIGHT_FRACTION` of the mesh's height (the body's meshes', when they cover the
    head and something of its own rises above them), else (a bare skeleton)
    :data:`EYE_OVER_HEAD_OF_NECK` (documented in the README)."""
    left_out = ""
    if rig.has("left_eye") and rig.has("right_eye"):
        why = _eye_bones_misplaced(rig, pos, floor)
        if why is None:
            return 0.5 * (pos[rig.idx("left_eye")] + pos[rig.idx("right_eye")]), "the eye bones"
        left_out = f" (the eye bones, {why}, left out)"
    e, rule = _eye_without_eye_bones(rig, pos, forward, floor)
    return e, rule + left_out


def _eye_without_eye_bones(rig: Rig, pos: np.ndarray, forward: np.ndarray, floor: float) -> tuple[np.ndarray, str]:
    """:func:`eye_point` from the mesh's height or the skeleton's proportions."""
    h = pos[rig.idx("head")]
    lo, hi = EYE_ABOVE_HEAD_JOINT
    if rig.top is not None:
        top, rule = rig.top, "0.935 of the mesh's height"
        body = rig.body_top
        if body is not None and body < top - 1e-4 and body - h[2] >= BODY_TOP_OVER_HEAD_JOINT * (h[2] - floor):
            # a hat, hair or a helmet of its own above the body's head: the person is the body
            top, rule = body, (f"0.935 of the body mesh's height (meshes of their own {100 * (rig.top - body):.0f} cm "
                               "above its head, a hat or hair, left out)")
        z = floor + EYE_HEIGHT_FRACTION * (top - floor)
    else:
        shoulders = 0.5 * (pos[rig.idx("left_upper_arm")][2] + pos[rig.idx("right_upper_arm")][2])
        z = h[2] + EYE_OVER_HEAD_OF_NECK * max(float(h[2] - shoulders), 0.0)
        rule = "the head joint and the shoulders (no mesh, no eye bones)"
    z = float(np.clip(z, h[2] + lo, h[2] + hi))
    e = h + forward * EYE_FORWARD_FRACTION * float(h[2] - floor)
    e[2] = z
    return e, rule
