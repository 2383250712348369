"""The per-frame solve (paper 3.4), one kernel for batch, live, tests and benchmark (no bpy).

``solve(setup, dev_p, dev_q)`` takes device poses for F frames (F may be 1) and returns every bone's
world delta, head position and the ``matrix_basis`` rotations Blender needs. Root and feet follow
their trackers through the calibrated offsets (eq. 2-3); the spine bends so the head joint lands
on its HMD target (eq. 4: a curl forwards to the target's distance, then a swing at its base,
:func:`_spine_swing`); the head turns with the HMD; each clavicle turns so its
shoulder is an upper arm's length from the elbow the hand's orientation gives; arms and legs use
analytic two-bone IK, the elbows' swivel from the hands and the knees' from the feet and the hips.
The fingers, when the rig has them, are :mod:`.grip`'s.

Frames: every position and orientation here is in Blender world space; a bone's pose is its world
*delta* from the placed mannequin (see :mod:`.skeleton`).
"""
from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, field

import numpy as np

from . import fingers as fg
from . import rotations as rq
from .calibration import Calibration, mannequin
from .devices import DEVICE_ROLES, JOINT_OF
from .grip import FingerOptions, GripSetup, GripState, live_fingers, prepare_grip, solve_fingers
from .humanoid import SIDES
from .skeleton import UP, Rig, TPose

FOREARM_TWIST = 0.5  # share of the hand's twist about the forearm that the forearm takes (skinning)
REACH_SLACK = 1e-3  # metres beyond full extension before a frame counts as out of reach
SPINE_NEWTON_STEPS = 2  # Newton steps on the spine's curl per frame (see :func:`_spine_swing`)
SPINE_CURL_MAX = 1.2  # the spine's largest curl (radians at the top of the chain: about 70 deg)
SPINE_CURL_STEP = 0.25  # the most a Newton step may change it
NECK_WEIGHT = 0.6  # a neck bone's share of the spine's curl, against 1 for the other spine bones
#: how far a clavicle may turn (either way) to put its shoulder an upper arm's length from the elbow
#: the hand's orientation gives (a raised arm lifts the shoulder by up to about 5 cm)
CLAVICLE_MAX_DEG = 20.0
CLAVICLE_MAX_RAD = math.radians(CLAVICLE_MAX_DEG)
#: the elbows' bend direction in the mannequin's body frame: (forward, up) components, normalised
ELBOW_POLE = (-0.5, -0.85)
#: the pole of each limb is a blend of the end's (foot, hand) pole and the reference's (hips, chest)
#: knees: 0.75 along the foot, 0.25 along the hips' forward swung with the leg (:func:`_swung`;
#: measured, perfect walk-in, knees mean over eighteen clips (CMU's two, boxing, DeepMimic's
#: fifteen): 25.5 mm projecting the forward square to the line, 24.6 swinging it; 25.0 / 25.3 at
#: 0.65 / 0.85 along the foot (their worst clip 50 / 45 mm, against 44)
KNEE_POLE_WEIGHTS = (0.75, 0.25)
#: the foot's cue for its knee: this share from its lateral axis (the knee bends square to it, as
#: a hinge parallel to the ankle's), the rest from its forward. The forward alone fails when the
#: toes point along the hip-ankle line (a pointed foot, lying on the back, crawling, kneeling), the
#: lateral axis when the leg is splayed sideways; their sum, each weighted by how square it is to
#: the line, holds in both. Measured (perfect walk-in, knees mean): 0 / 0.5 / 1 gives 14 / 14 / 17
#: mm on CMU 01_01, 16 / 23 / 39 on DeepMimic's run, 80 / 42 / 43 on its get-up from lying on the
#: back (max 744 / 167 / 129), 55 / 42 / 35 on its crawl
KNEE_FROM_LATERAL = 0.5
ELBOW_POLE_WEIGHTS = (0.5, 0.5)  # elbows: half the hand's, half the chest's
#: the elbows follow the hands (see :func:`solve`): the weight of the fixed pole above against the
#: hand's cue (at most 1). Measured with the performer walking into each sample rig (1-2 cm of
#: misfit, three clips): 0.1 puts the elbow on the performer's side within 8.7 deg on average and
#: lets it pop up in 6 % of the frames where the performer's arm is straight and the avatar's bent
#: (0.05, before the spine's curl: 8.2 deg, 17 %); into the performer's own body, elbows 10 / 12 /
#: 50 mm on CMU 01_01 / 01_03 / boxing
ELBOW_FROM_HAND_BIAS = 0.1


@dataclass
class Limb:
    """One two-bone limb: bone indices ``a`` (upper: shoulder or hip joint), ``m`` (middle: elbow,
    knee) and ``e`` (end: wrist, ankle); segment lengths ``l1`` (a to m) and ``l2`` (m to e) in
    metres at the avatar's scale; the row in :data:`DEVICE_ROLES` of the device that drives ``e``.
    Directions and orientations are in the placed mannequin's world frame."""

    side: str
    kind: str  # "arm" | "leg"
    a: int
    m: int
    e: int
    l1: float
    l2: float
    device: int
    xl0: np.ndarray  # (3,) unit lower segment direction (m to e)
    d0: np.ndarray  # (3,) unit direction from a to e
    f0u: np.ndarray  # (4,) the upper segment's IK frame (x along it, y the bend) in the mannequin
    f0l: np.ndarray  # (4,) the lower segment's IK frame
    pole0: np.ndarray  # (3,) unit bend direction in the mannequin


@dataclass
class SolverSetup:
    """Everything precomputed from the rig, its T-pose and the calibration; read-only per frame."""

    rig: Rig
    calib: Calibration
    ref_pos: np.ndarray  # (B, 3) the placed mannequin's bone heads, world
    ref_rot: np.ndarray  # (B, 4) its bone orientations, world
    offs_o: np.ndarray  # (6, 3) each device's joint in its device frame (DEVICE_ROLES order)
    offs_q: np.ndarray  # (6, 4) the joint's orientation relative to its device
    hips: int
    head: int
    chain: np.ndarray  # (n,) the spine chain, hips (excluded) to head (excluded), bottom up
    chain_frac: np.ndarray  # (n,) the share of the spine's curl each chain bone has reached (cumulative)
    chest: int  # the bone the arms hang from (their common ancestor on the spine)
    limbs: list[Limb]
    driven: np.ndarray  # (B,) bool: bones whose delta the solve sets
    keyed: np.ndarray  # indices of bones to key (rotation)
    slot: np.ndarray  # (B + 1,) slot of each driven bone in the solve's delta array; K = identity
    slot_pre: np.ndarray  # (B,) slot each bone takes its delta from before the limbs are solved
    spine_rel: np.ndarray  # (n + 1, 3) reference segments hips -> spine chain -> head
    slot_fin: np.ndarray  # (B,) the same once the limbs are solved
    #: FK towards the limb roots as one product: each row's head is the hips plus the sum of its
    #: path's rotated reference segments, (slot of each segment's rotation (E,), segments (E, 3), rows x E path matrix)
    pre_paths: tuple[np.ndarray, np.ndarray, np.ndarray]
    pre_row: dict[int, int]  # bone -> row in the limb-root FK array (the hips are row 0)
    #: the four limbs (setup.limbs order) stacked along a leading axis of 4, for one vectorised IK
    #: pass (see :func:`_limb_arrays`)
    limb_arrays: dict
    forward0: np.ndarray  # (3,) the placed mannequin's forward
    # matrix_basis conversion
    out_rot: np.ndarray  # (4,) the armature object's rotation
    out_scale: float  # the armature object's scale once scaled by the calibration
    out_loc: np.ndarray  # (3,) its location, likewise
    rest_local_rot: np.ndarray  # (B, 4) Bone.matrix_local rotations (armature space)
    rest_local_pos: np.ndarray  # (B, 3) Bone.matrix_local heads (armature space)
    #: to_basis's constants: each keyed bone's driving parent slot and the (K, 4, 4) map taking
    #: ``conj(D_parent) D_bone`` to its matrix_basis rotation (see :func:`_basis_maps`)
    basis_maps: tuple[np.ndarray, np.ndarray]
    grip: GripSetup | None = None
    #: the bone whose location moves the hips (:func:`_location_bone`) and the conjugate of the
    #: frame (4,) its location is written in
    loc_bone: int = -1
    loc_frame_c: np.ndarray = field(default_factory=rq.IDENTITY.copy)
    #: (K,) which keyed bones are Blender's (None: all of them; a virtual wrist is solved, not written)
    keyed_real: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.ref_rot_c = rq.qconj(self.ref_rot)
        # the deltas the devices give directly (hips, head, the four limb ends): a device's rotation
        # times one constant each (its joint's offset, then the mannequin's orientation undone)
        L = self.limb_arrays
        self.delta_dev = np.concatenate(([DEVICE_ROLES.index("waist"), DEVICE_ROLES.index("head")], L["dev"]))
        ref_c = np.concatenate((self.ref_rot_c[[self.hips, self.head]], L["ref_rot_end_c"]))
        self.delta_q = rq.qmul(self.offs_q[self.delta_dev], ref_c)
        self.chain_dfr2 = (self.chain_frac[:, None] - self.chain_frac[None, :]) ** 2  # the spine's curl
        # the same constants as Python floats, for one frame's spine and limbs (:func:`_spine_swing_one`,
        # :func:`_solve_limbs_one`)
        self.spine_py = (self.spine_rel.tolist(), self.chain_frac.tolist(), self.forward0.tolist(),
                         self.chain_dfr2.tolist())
        sh = L["shrug"]
        self.limbs_py = {name: np.asarray(v).tolist() for name, v in (
            ("rows", L["rows"]), ("dev", L["dev"]), ("end_vecs", L["end_vecs"]), ("pole_alt", L["pole_alt"]),
            ("ref_is_chest", L["ref_is_chest"][:, 0]), ("w_end", L["w_end"][:, 0]), ("w_ref", L["w_ref"][:, 0]),
            ("l1", L["l1"]), ("l2", L["l2"]), ("is_arm", L["is_arm"][:, 0]), ("f0_cz", L["f0_cz"]),
            ("twist", L["twist"][:, 0]), ("sh_limbs", sh["limbs"]), ("sh_rows", sh["rows"]),
            ("sh_slots", sh["slots"]), ("sh_parent_slots", sh["parent_slots"]), ("sh_l1", sh["l1"]),
            ("knee_w", np.stack((L["w_end"][:, 0] * (1.0 - KNEE_FROM_LATERAL),
                                 L["w_end"][:, 0] * KNEE_FROM_LATERAL * L["lateral_inv"], L["w_ref"][:, 0]), axis=1)),
            ("sh_l2", sh["l2_col"][:, 0]))}
        self.limbs_py["chest_slot"] = int(self.slot_pre[self.chest])
        # to_basis: the hips' world position into the armature, then into the frame of the bone that
        # carries their location, less its rest head there
        self.loc_rot = rq.qmul(self.loc_frame_c, rq.qconj(self.out_rot))
        self.loc_rest = rq.qrot(self.loc_frame_c, self.rest_local_pos[self.hips])

    @property
    def out_matrix(self) -> np.ndarray:
        """(4, 4) the armature object's world matrix as the solve has it (rotation, the calibrated
        scale, location): where its bones' armature space is in the world."""
        m = np.eye(4)
        m[:3, :3] = self.out_scale * rq.qtomat(self.out_rot)
        m[:3, 3] = self.out_loc
        return m

    @property
    def out_bones(self) -> np.ndarray:
        """Bones :func:`to_basis` returns rotations for: the keyed body bones that Blender has (not
        a virtual wrist), then the fingers."""
        body = self.keyed if self.keyed_real is None else self.keyed[self.keyed_real]
        return body if self.grip is None else np.concatenate((body, self.grip.hands.joint_bones))


def _drivers(rig: Rig, driven: np.ndarray, hips_sub: set[int]) -> np.ndarray:
    """For each bone, the nearest driven ancestor-or-self whose delta it takes; B (identity) for bones
    outside the hips' subtree (e.g. a Root bone above the pelvis) or with no driven ancestor."""
    B = len(rig.names)
    out = np.full(B, B, dtype=np.int64)
    for b in range(B):
        if b not in hips_sub:
            continue
        a = b
        while a >= 0 and not driven[a]:
            a = int(rig.parents[a])
        out[b] = a if a >= 0 else B
    return out


def prepare(rig: Rig, tpose: TPose, calib: Calibration, fingers: FingerOptions | None = None) -> SolverSetup:
    """Precompute the solve for ``rig`` in its T-pose ``tpose`` under ``calib``; with ``fingers``
    (and finger bones in the rig) the solve also closes the hands on the controllers."""
    ref_pos, ref_rot = mannequin(tpose, calib.placement)
    fwd0 = rq.qrot(calib.placement.rotation(), tpose.forward)
    hips, head = rig.idx("hips"), rig.idx("head")
    assert rig.hmap is not None, "map the rig first (Rig.map)"
    chain = np.array(rig.hmap.spine_chain, dtype=np.int64)
    w = np.array([NECK_WEIGHT if b in rig.hmap.necks else 1.0 for b in chain])
    frac = np.cumsum(w) / w.sum() if w.size else w
    chest = rig.idx("chest") if rig.has("chest") else (int(chain[-1]) if chain.size else hips)
    driven = np.zeros(len(rig.names), dtype=bool)
    driven[[hips, head]] = True
    driven[chain] = True
    # clavicles the solve turns with the arms: each side's shoulder bone, when it is not on the spine
    shoulder_of = {side: rig.idx(f"{side}_shoulder") for side in SIDES
                   if rig.has(f"{side}_shoulder") and rig.idx(f"{side}_shoulder") not in (hips, head)}
    driven[list(shoulder_of.values())] = True
    limbs = _limbs(rig, ref_pos, fwd0)
    for lb in limbs:
        driven[[lb.a, lb.m, lb.e]] = True
    offs_o = np.array([calib.offsets[r][0] for r in DEVICE_ROLES])
    offs_q = np.array([calib.offsets[r][1] for r in DEVICE_ROLES])
    grip = None
    if fingers is not None:
        grip, offs_o = prepare_grip(rig, ref_pos, ref_rot, calib, offs_o, offs_q, fingers)
    keyed = np.nonzero(driven)[0]
    pre = driven.copy()  # what is driven before the limbs are solved
    for lb in limbs:
        pre[[lb.a, lb.m, lb.e]] = False
    pre[list(shoulder_of.values())] = False
    hips_sub = set(rig.subtree(hips).tolist())
    # bones needed to place the limb roots: the limb roots and their ancestors below the hips
    need = set()
    for lb in limbs:
        b = lb.a
        while b >= 0 and b != hips:
            need.add(b)
            b = int(rig.parents[b])
    pre_row = {hips: 0}
    pre_levels = []
    for lvl in rig.levels:
        sel = [int(b) for b in lvl if int(b) in need]
        if sel:
            for b in sel:
                pre_row[b] = len(pre_row)
            par = [int(rig.parents[b]) for b in sel]
            pre_levels.append((np.array([pre_row[b] for b in sel]), np.array([pre_row[p] for p in par]),
                               np.array(par), ref_pos[sel] - ref_pos[par]))
    B = len(rig.names)
    slot = np.full(B + 1, keyed.size, dtype=np.int64)
    slot[keyed] = np.arange(keyed.size)
    slot_pre = slot[_drivers(rig, pre, hips_sub)]
    # segment e leads into row e + 1; a row's path is its own segment and its ancestors'
    edges = [(int(r), int(pr), int(pa), o) for rows, prows, par, off in pre_levels
             for r, pr, pa, o in zip(rows, prows, par, off)]
    edges.sort()
    path = np.zeros((len(pre_row), len(edges)))
    into = {r: e for e, (r, _, _, _) in enumerate(edges)}
    for r, _, _, _ in edges:
        row = r
        while row != 0:
            path[r, into[row]] = 1.0
            row = edges[into[row]][1]
    pre_paths = (slot_pre[np.array([pa for _, _, pa, _ in edges], dtype=np.int64)],
                 np.array([o for _, _, _, o in edges]).reshape(-1, 3), path)
    limb_arrays = _limb_arrays(rig, limbs, ref_rot, fwd0, pre_row, slot, slot_pre, shoulder_of)
    spine_pts = np.concatenate(([hips], chain, [head]))
    s = calib.placement.scale
    maps = _basis_maps(rig, keyed, slot[_drivers(rig, driven, hips_sub)], ref_rot, hips_sub)
    loc_bone, loc_frame = _location_bone(rig, hips)
    return SolverSetup(
        rig=rig,
        calib=calib,
        ref_pos=ref_pos,
        ref_rot=ref_rot,
        offs_o=offs_o,
        offs_q=offs_q,
        hips=hips,
        head=head,
        chain=chain,
        chain_frac=frac,
        chest=chest,
        limbs=limbs,
        driven=driven,
        keyed=keyed,
        slot=slot,
        slot_pre=slot_pre,
        spine_rel=ref_pos[spine_pts[1:]] - ref_pos[spine_pts[:-1]],
        slot_fin=slot[_drivers(rig, driven, hips_sub)],
        pre_paths=pre_paths,
        pre_row=pre_row,
        limb_arrays=limb_arrays,
        forward0=fwd0,
        out_rot=rig.object_rot,
        out_scale=s * rig.object_scale,
        out_loc=s * rig.object_matrix[:3, 3],
        rest_local_rot=rig.rest_local_rot,
        rest_local_pos=rig.rest_local[:, :3, 3],
        grip=grip,
        basis_maps=maps,
        loc_bone=loc_bone,
        loc_frame_c=rq.qconj(loc_frame),
        keyed_real=None if (keyed < rig.n_real).all() else keyed < rig.n_real,
    )


def _limbs(rig: Rig, ref_pos: np.ndarray, fwd0: np.ndarray) -> list[Limb]:
    """The four limbs (left arm, left leg, right arm, right leg) in the placed mannequin, whose
    forward is ``fwd0``: knees bend forward, elbows down and back (:data:`ELBOW_POLE`)."""
    limbs = []
    for side in SIDES:
        for kind, (ra, rm, re_), dev in (
            ("arm", ("upper_arm", "lower_arm", "hand"), f"{side}_hand"),
            ("leg", ("upper_leg", "lower_leg", "foot"), f"{side}_foot"),
        ):
            a, m, e = rig.idx(f"{side}_{ra}"), rig.idx(f"{side}_{rm}"), rig.idx(f"{side}_{re_}")
            if kind == "leg":
                pole0 = fwd0.copy()
            else:
                pole0 = ELBOW_POLE[0] * fwd0 + ELBOW_POLE[1] * UP
                pole0 /= np.linalg.norm(pole0)
            xu = ref_pos[m] - ref_pos[a]
            xl = ref_pos[e] - ref_pos[m]
            d0 = (xu + xl) / max(float(np.linalg.norm(xu + xl)), 1e-12)
            fu = rq.basis_to_quat(xu, pole0)
            nz = rq.qrot(fu, np.array([0.0, 0.0, 1.0]))
            fl = rq.basis_to_quat(xl, rq.cross(nz, xl / np.linalg.norm(xl)))
            limbs.append(
                Limb(
                    side,
                    kind,
                    a,
                    m,
                    e,
                    float(np.linalg.norm(xu)),
                    float(np.linalg.norm(xl)),
                    DEVICE_ROLES.index(dev),
                    xl / np.linalg.norm(xl),
                    d0,
                    fu,
                    fl,
                    pole0,
                )
            )
    return limbs


#: the half angles' sine signs of the upper (+alpha) and lower (-gamma) segments, (2, 1)
_UPPER_LOWER_SIGN = np.array([[1.0], [-1.0]])


def _turned_frames(c: np.ndarray, ax: np.ndarray) -> np.ndarray:
    """(4, 2, 4) conjugated mannequin frames of each limb's two segments and (4, 3) its twist axis
    -> (4, 2, 4, 4): ``C``, ``z (x) C`` (the unit quaternion along z times it: a turn about z by
    an angle is their blend), and both times ``(0, ax)`` on the right (for the forearm's twist)."""
    z = np.array([0.0, 0.0, 0.0, 1.0])
    zc = rq.qmul(z, c)
    axq = np.concatenate((np.zeros((ax.shape[0], 1, 1)), ax[:, None, :]), axis=-1)  # (4, 1, 4)
    return np.stack((c, zc, rq.qmul(c, axq), rq.qmul(zc, axq)), axis=-2)


def _limb_arrays(
    rig: Rig,
    limbs: list[Limb],
    ref_rot: np.ndarray,
    fwd0: np.ndarray,
    pre_row: dict[int, int],
    slot: np.ndarray,
    slot_pre: np.ndarray,
    shoulder_of: dict[str, int],
) -> dict:
    """The limbs' constants stacked along a leading axis of 4 (``limbs`` order), so that the four
    two-bone IKs of a frame are one vectorised pass. Keys, each (4, ...) unless said:

    ``rows`` each limb root's row in the limb-root FK (``pre_row``); ``dev`` its device's row in
    DEVICE_ROLES; ``sa``, ``sm``, ``se`` the delta slots of its upper, middle and end bones;
    ``l1``, ``l2`` segment lengths (m); ``f0_cz`` (4, 2, 4, 4) the conjugated IK frames of the
    upper and lower segments in the mannequin with their turned and twist twins (:func:`_turned_frames`);
    ``pole0`` the mannequin's bend directions and ``xl0`` its unit lower segments (4, 3);
    ``w_end``, ``w_ref`` (4, 1) the pole's blend of the end's and the reference's (hips for legs,
    chest for arms: ``ref_is_chest`` (4, 1)); ``pole_alt`` (4, 3, 3) the reference pole, the
    fallback used when the pole lies along the limb and the limb's own direction (root to end);
    ``twist`` (4, 1) the forearm's share of the hand's twist; ``ref_rot_end_c`` (4, 4) the end
    bones' conjugated mannequin orientations;
    ``shrug`` the arms whose clavicle turns with the arm (their limb index, FK row, delta slot,
    parent's delta slot and segment lengths ``l1``, ``l2_col``); ``l2_col`` (4, 1) the lower
    lengths as a column, ``end_vecs`` (4, 2, 3) the mannequin's pole and lower segment carried by the
    end's rotation (their cross product, times ``lateral_inv`` (4,), is the end's hinge axis), and
    ``is_arm`` (4, 1) (the elbows' swivel from the hands)."""
    is_leg = np.array([lb.kind == "leg" for lb in limbs])
    w_end = np.where(is_leg, KNEE_POLE_WEIGHTS[0], ELBOW_POLE_WEIGHTS[0])[:, None]
    w_ref = np.where(is_leg, KNEE_POLE_WEIGHTS[1], ELBOW_POLE_WEIGHTS[1])[:, None]
    pole0 = np.array([lb.pole0 for lb in limbs])
    xl0 = np.array([lb.xl0 for lb in limbs])
    # a knee's hinge in the mannequin is lower segment x pole (right for a leg straight down); a
    # rotation keeps cross products, so the turned hinge is the turned vectors' cross product
    lateral_inv = 1.0 / np.maximum(np.linalg.norm(np.cross(xl0, pole0), axis=-1), 1e-12)
    alt = np.where(is_leg[:, None], fwd0, -UP)
    arms = [(k, shoulder_of[lb.side]) for k, lb in enumerate(limbs) if lb.kind == "arm" and lb.side in shoulder_of]
    bones = np.array([b for _, b in arms], dtype=np.int64)
    out = {
        "rows": np.array([pre_row[lb.a] for lb in limbs]),
        "dev": np.array([lb.device for lb in limbs]),
        "sa": slot[[lb.a for lb in limbs]],
        "sm": slot[[lb.m for lb in limbs]],
        "se": slot[[lb.e for lb in limbs]],
        "l1": np.array([lb.l1 for lb in limbs]),
        "l2": np.array([lb.l2 for lb in limbs]),
        "l2_col": np.array([lb.l2 for lb in limbs])[:, None],
        "f0_cz": _turned_frames(rq.qconj(np.array([[lb.f0u, lb.f0l] for lb in limbs])), xl0),
        "pole0": pole0,
        "xl0": xl0,
        "w_end": w_end,
        "w_ref": w_ref,
        "ref_is_chest": ~is_leg[:, None],
        "pole_alt": np.stack((pole0, alt, np.array([lb.d0 for lb in limbs])), axis=1),
        "end_vecs": np.stack((pole0, xl0), axis=1),
        "is_arm": ~is_leg[:, None],
        "arms": np.flatnonzero(~is_leg),
        "legs": np.flatnonzero(is_leg),
        "lateral_inv": lateral_inv,
        "lateral_inv_legs": lateral_inv[is_leg][:, None],
        "twist": np.where(is_leg, 0.0, FOREARM_TWIST)[:, None],
        "ref_rot_end_c": rq.qconj(ref_rot[[lb.e for lb in limbs]]),
        "shrug": {
            "limbs": np.array([k for k, _ in arms], dtype=np.int64),
            "rows": np.array([pre_row[b] for b in bones], dtype=np.int64),
            "slots": slot[bones],
            "parent_slots": slot_pre[rig.parents[bones]],
        },
    }
    k = out["shrug"]["limbs"]
    out["shrug"]["l1"], out["shrug"]["l2_col"] = out["l1"][k], out["l2_col"][k]  # their segment lengths
    return out


def _location_bone(rig: Rig, hips: int) -> tuple[int, np.ndarray]:
    """Where Blender applies the hips' motion: the hips, or, when they are connected to their parent
    (``use_connect``: Blender ignores a connected bone's location), the first ancestor that is not,
    with the chain between them at rest. Returns that bone and the frame its location is expressed
    in: its own rest orientation (``use_local_location``, Blender's default), else its parent's (the
    armature's for a root)."""
    b = hips
    while rig.connected[b] and rig.parents[b] >= 0:
        b = int(rig.parents[b])
    if rig.local_location[b]:
        frame = rig.rest_local_rot[b]
    else:
        p = int(rig.parents[b])
        frame = rig.rest_local_rot[p] if p >= 0 else rq.IDENTITY
    return b, np.asarray(frame, dtype=np.float64)


def _basis_maps(
    rig: Rig, keyed: np.ndarray, slot_fin: np.ndarray, ref_rot: np.ndarray, hips_sub: set[int]
) -> tuple[np.ndarray, np.ndarray]:
    """A keyed bone's matrix_basis rotation is ``conj(X) A``: ``A = o* D_k r_k`` its armature-space
    orientation (``o`` the object's rotation, ``r_k`` its reference orientation) and ``X`` where its
    parent's pose puts its rest frame, ``o* D_p r_p l_p* l_k`` (``l`` the rest orientations in the
    armature). Where the bone's orientation does not follow a solved parent, ``X = l_k``: a root, a
    bone whose parent is outside the hips' subtree (the ancestors of the hips are never keyed, so
    Blender keeps them at rest), and a bone that does not inherit its parent's rotation
    (``use_inherit_rotation`` off). The constants fold into one 4x4 map ``M_k`` per bone:
    ``basis_k = M_k (conj(D_p) D_k)``, with ``D_p`` the identity in those cases. One matmul per frame."""
    K = keyed.size
    rl = rig.rest_local_rot
    par = rig.parents[keyed]
    par_slot = np.full(K, K, dtype=np.int64)  # K: the identity slot of the solve's delta array
    c = np.empty((K, 4))
    for k, (b, p) in enumerate(zip(keyed, par)):
        if p >= 0 and p in hips_sub and rig.inherit_rotation[b]:
            par_slot[k] = slot_fin[p]
            c[k] = rq.qmul(ref_rot[p], rq.qmul(rq.qconj(rl[p]), rl[b]))
        else:
            c[k] = rq.qmul(rig.object_rot, rl[b])  # X = l_k: conj(X) o* = conj(o l_k)
    M = rq.qleft(rq.qconj(c)) @ rq.qright(ref_rot[keyed])
    return par_slot, M


@dataclass
class Pose:
    """Solve output for F frames. ``pos`` and ``rot`` (every bone, world) are computed on first use:
    Blender needs only :func:`to_basis`, so the hot path never pays for a full forward pass."""

    setup: SolverSetup
    driven: np.ndarray  # (F, K + 1, 4) world deltas of the driven bones (setup.keyed order), then identity
    hips_pos: np.ndarray  # (F, 3)
    targets: np.ndarray  # (F, 6, 3) joint targets from the devices, DEVICE_ROLES order
    out_of_reach: np.ndarray  # (F, 4) bool, limbs in setup.limbs order
    _pos: np.ndarray | None = None
    fingers: np.ndarray | None = None  # (F, N, 3) grip interpolation factors (setup.grip.hands order)
    finger_iterations: np.ndarray | None = None  # (F,) descent steps per frame

    @property
    def deltas(self) -> np.ndarray:
        """(F, B, 4) world deltas from the mannequin, every bone (undriven bones take their driver's)."""
        return self.driven[:, self.setup.slot_fin]

    @property
    def pos(self) -> np.ndarray:
        """(F, B, 3) bone heads, world."""
        if self._pos is None:
            self._pos = _fk_anchor(self.setup.rig, self.setup.ref_pos, self.deltas, self.setup.hips, self.hips_pos)
        return self._pos

    def heads(self, bones: list[int]) -> np.ndarray:
        """(F, len(bones), 3) the heads of ``bones`` only, world: forward kinematics along their
        chains alone (the report's residuals and Blender's check want six joints, not every bone)."""
        if self._pos is not None:
            return self._pos[:, bones]
        rig = self.setup.rig
        need = np.zeros(len(rig.parents), dtype=bool)
        for b in bones:
            while b >= 0 and not need[b]:
                need[b] = True
                b = int(rig.parents[b])
        return _fk_anchor(rig, self.setup.ref_pos, self.deltas, self.setup.hips, self.hips_pos, need)[:, bones]

    @property
    def rot(self) -> np.ndarray:
        """(F, B, 4) bone orientations, world."""
        return rq.qmul(self.deltas, self.setup.ref_rot)

    @classmethod
    def reference(cls, setup: SolverSetup) -> Pose:
        """One frame of the placed mannequin itself (every delta the identity): the T-pose the
        user walks into."""
        K = setup.keyed.size
        D = np.broadcast_to(rq.IDENTITY, (1, K + 1, 4)).copy()
        return cls(
            setup,
            D,
            setup.ref_pos[setup.hips][None],
            np.zeros((1, 6, 3)),
            np.zeros((1, 4), dtype=bool),
        )

    @classmethod
    def concat(cls, poses: list[Pose]) -> Pose:
        """The poses of consecutive chunks of frames as one (the same setup)."""
        if len(poses) == 1:
            return poses[0]

        def cat(f: str) -> np.ndarray | None:
            return None if getattr(poses[0], f) is None else np.concatenate([getattr(p, f) for p in poses])

        def req(f: str) -> np.ndarray:
            return np.concatenate([getattr(p, f) for p in poses])

        return cls(
            poses[0].setup,
            req("driven"),
            req("hips_pos"),
            req("targets"),
            req("out_of_reach"),
            fingers=cat("fingers"),
            finger_iterations=cat("finger_iterations"),
        )

    def __getitem__(self, frames) -> Pose:
        sub = lambda x: None if x is None else x[frames]  # noqa: E731
        return Pose(
            self.setup,
            self.driven[frames],
            self.hips_pos[frames],
            self.targets[frames],
            self.out_of_reach[frames],
            sub(self._pos),
            sub(self.fingers),
            sub(self.finger_iterations),
        )


def _fk_anchor(rig: Rig, ref: np.ndarray, D: np.ndarray, anchor: int, anchor_pos: np.ndarray,
               need: np.ndarray | None = None) -> np.ndarray:
    """Bone heads (..., B, 3) from the deltas ``D``, the ``anchor`` bone's head at ``anchor_pos``;
    with ``need`` (B,) only those bones (and they must include their ancestors) are placed."""
    lead = D.shape[:-2]
    pos = np.broadcast_to(ref, lead + ref.shape).copy()
    if rig.parents[anchor] < 0:
        pos[..., anchor, :] = anchor_pos
    for lvl in rig.levels:
        if need is not None:
            lvl = lvl[need[lvl]]
            if not lvl.size:
                continue
        par = rig.parents[lvl]
        pos[..., lvl, :] = pos[..., par, :] + rq.qrot(D[..., par, :], ref[lvl] - ref[par])
        if rig.depth[anchor] > 0 and anchor in lvl:
            pos[..., anchor, :] = anchor_pos
    return pos


def _spine_swing(setup: SolverSetup, d_hips: np.ndarray, p_hips: np.ndarray, head_t: np.ndarray) -> np.ndarray:
    """The spine chain's deltas (F, n, 4) that bend it (eq. 4) so the head joint lands on its
    target ``head_t`` (F, 3), from the chain's first joint (which hangs off the hips, fixed here).

    Two turns. A curl forwards, in the body's own sagittal plane (the chain's reach, first joint to
    head as the hips carry it, and the hips' forward square to it): every bone by ``b`` times its
    cumulative share ``chain_frac``, about the hips' lateral axis. It sets the reach's length: a
    target nearer than the chain reaches curls it (a slouch, a crouch: flexion), found by
    Newton's method on the squared length from its quadratic estimate; a target as far or farther
    leaves it as the hips carry it. Then a swing at the base, the shortest turn from the curled
    reach onto the target. So the head joint lands on its target unless the target is beyond the
    chain's reach (then it points at it), and a spine the person holds straight turns as a whole
    at the hips, as the mocap's do. Both turns change smoothly with the target: curling in the
    plane of the reach and the target instead flips the curl from one side to the other as a
    target beside the body (a lean to the side) crosses the reach (the chest jumped 13 cm in a
    frame on boxing)."""
    if d_hips.shape[0] == 1:  # the live tick: one frame, on Python floats
        return np.array(_spine_swing_one(setup, d_hips[0].tolist(), p_hips[0].tolist(), head_t[0].tolist()))[None]
    frac = setup.chain_frac
    r = rq.qrot(d_hips[:, None, :], setup.spine_rel)  # (F, n + 1, 3): the segments as the hips carry them
    to_head = head_t - (p_hips + r[:, 0])
    r = r[:, 1:]
    reach = r.sum(axis=1)
    e1 = reach / np.maximum(rq.norm(reach, keepdims=True), 1e-12)
    fwd = rq.qrot(d_hips, setup.forward0)  # the body's forward, square to its spine at rest
    f = fwd - rq.dot(fwd, e1) * e1
    e2 = f / np.maximum(rq.norm(f, keepdims=True), 1e-12)
    k = rq.cross(e1, e2)  # a turn about k by +b takes the reach towards the front
    # each segment in the sagittal plane as a complex number (real along the reach, imaginary
    # forwards); turning segment i by a_i multiplies it by exp(i a_i)
    z = (r @ e1[:, :, None])[..., 0] + 1j * (r @ e2[:, :, None])[..., 0]  # (F, n)
    length2 = np.einsum("fc,fc->f", to_head, to_head)
    Z = z.sum(axis=1)
    need = (Z * np.conj(Z)).real - length2  # how much shorter the reach must get (squared)
    b = np.zeros(need.shape)
    curl = need > 0
    if curl.any():
        # |Z(b)|^2 = sum_ij z_i conj(z_j) exp(i b (f_i - f_j)) ~ |Z|^2 - C b^2 / 2 near b = 0, with
        # C = sum_ij Re(z_i conj(z_j)) (f_i - f_j)^2: the start
        x, y = z.real, z.imag
        C = np.einsum("fi,fi->f", x @ setup.chain_dfr2, x) + np.einsum("fi,fi->f", y @ setup.chain_dfr2, y)
        on = curl.astype(np.float64)  # frames whose reach is as long as the target's stay uncurled
        # the curl b kept in [0, SPINE_CURL_MAX] and moving at most SPINE_CURL_STEP a step (the
        # length is not monotonic far from the start)
        c = np.minimum(np.sqrt(np.maximum(need, 0.0) / np.maximum(0.5 * C, 1e-12)), SPINE_CURL_MAX)
        ifrac = 1j * frac
        for _ in range(SPINE_NEWTON_STEPS):
            w = z * np.exp(c[:, None] * ifrac)
            Zb = w.sum(axis=1)
            g = (Zb * np.conj(Zb)).real - length2
            slope = 2.0 * (np.conj(Zb) * (ifrac * w).sum(axis=1)).real
            step = np.minimum(np.maximum(g / (slope + (slope == 0.0)), -SPINE_CURL_STEP), SPINE_CURL_STEP)
            c = np.minimum(np.maximum(c - on * step, 0.0), SPINE_CURL_MAX)
        b = on * c
        Z = (z * np.exp(b[:, None] * ifrac)).sum(axis=1)
    swing = rq.qbetween(Z.real[:, None] * e1 + Z.imag[:, None] * e2, to_head)  # (F, 4)
    half = 0.5 * b[:, None] * frac  # (F, n)
    curls = np.concatenate((np.cos(half)[..., None], np.sin(half)[..., None] * k[:, None, :]), axis=-1)
    return rq.qmul(swing[:, None, :], rq.qmul(curls, d_hips[:, None, :]))


def _spine_swing_one(setup: SolverSetup, dh: list, ph: list, ht: list) -> list:
    """:func:`_spine_swing` for one frame, step for step on Python floats: about 190 numpy calls
    become a few dozen float operations (a numpy call costs a microsecond whatever its size). The
    same results within rounding (tested against the vectorised path on mocap frames)."""
    rel, frac, fwd0, dfr2 = setup.spine_py
    r = [rq.qrot_py(dh, v) for v in rel]
    th = [ht[i] - (ph[i] + r[0][i]) for i in range(3)]
    r = r[1:]
    reach = [sum(seg[i] for seg in r) for i in range(3)]
    nr = max(math.sqrt(rq.dot_py(reach, reach)), 1e-12)
    e1 = [c / nr for c in reach]
    fwd = rq.qrot_py(dh, fwd0)
    fe = rq.dot_py(fwd, e1)
    f = [fwd[i] - fe * e1[i] for i in range(3)]
    nf = max(math.sqrt(rq.dot_py(f, f)), 1e-12)
    e2 = [c / nf for c in f]
    k = rq.cross_py(e1, e2)
    z = [complex(rq.dot_py(seg, e1), rq.dot_py(seg, e2)) for seg in r]
    length2 = rq.dot_py(th, th)
    Z = sum(z)
    need = (Z * Z.conjugate()).real - length2
    b = 0.0
    if need > 0:
        x, y = [v.real for v in z], [v.imag for v in z]
        C = sum(x[i] * dfr2[i][j] * x[j] + y[i] * dfr2[i][j] * y[j] for i in range(len(z)) for j in range(len(z)))
        c = min(math.sqrt(need / max(0.5 * C, 1e-12)), SPINE_CURL_MAX)
        ifrac = [1j * fr for fr in frac]
        for _ in range(SPINE_NEWTON_STEPS):
            w = [v * cmath.exp(c * fi) for v, fi in zip(z, ifrac)]
            Zb = sum(w)
            g = (Zb * Zb.conjugate()).real - length2
            slope = 2.0 * (Zb.conjugate() * sum(fi * wi for fi, wi in zip(ifrac, w))).real
            step = min(max(g / (slope if slope != 0.0 else 1.0), -SPINE_CURL_STEP), SPINE_CURL_STEP)
            c = min(max(c - step, 0.0), SPINE_CURL_MAX)
        b = c
        Z = sum(v * cmath.exp(b * fi) for v, fi in zip(z, ifrac))
    swing = rq.qbetween_py([Z.real * e1[i] + Z.imag * e2[i] for i in range(3)], th)
    out = []
    for fr in frac:
        half = 0.5 * b * fr
        sn = math.sin(half)
        out.append(rq.qmul_py(swing, rq.qmul_py([math.cos(half), sn * k[0], sn * k[1], sn * k[2]], dh)))
    return out


def _limb_reach(a, l1, l2, t):
    """The reach of a two-bone limb from root ``a`` to target ``t`` (..., 3), segment lengths ``l1``,
    ``l2`` broadcasting against the leading axes: the unit direction to the target, the distance
    (clamped to what the limb reaches), the cosine of the upper segment's angle from that
    direction (law of cosines) and out-of-reach."""
    d = t - a
    dist = rq.norm(d)
    dhat = d / np.maximum(dist, 1e-9)[..., None]
    reach = l1 + l2
    out = dist > reach + REACH_SLACK
    dc = np.minimum(np.maximum(dist, abs(l1 - l2) + 1e-4), reach * (1.0 - 1e-6))  # (np.clip costs twice this)
    cos_a = np.minimum(np.maximum((l1 * l1 + dc * dc - l2 * l2) / (2.0 * l1 * dc), -1.0), 1.0)
    return dhat, dc, cos_a, out


def _swung(p, u, v):
    """``p`` turned by the shortest turn from the unit ``u`` to the unit ``v`` (..., 3): a knee's
    neutral bend, the hips' forward carried by the leg's swing from its rest direction ``u`` (as
    the hips carry it) to the hip-ankle line ``v``. Projecting the forward square to the line
    instead tilts the bend as the thigh rises (a high step, a squat, lying with the knees up).
    Bounded where ``v`` is opposite ``u`` (a leg straight up), where the turn is not defined."""
    w = rq.cross(u, v)
    wp = rq.cross(w, p)
    return p + wp + rq.cross(w, wp) / np.maximum(1.0 + rq.dot(u, v), 1e-3)


def _limb_bend(dhat, pole, alt_pole):
    """The unit bend direction square to ``dhat``: ``pole``'s part square to it, or ``alt_pole``'s
    where the pole lies along the limb."""
    perp = pole - rq.dot(pole, dhat) * dhat
    pn = rq.norm(perp, keepdims=True)
    if (pn <= 1e-3).any():
        alt = alt_pole - rq.dot(alt_pole, dhat) * dhat
        perp = np.where(pn > 1e-3, perp, alt)
        pn = rq.norm(perp, keepdims=True)
    return perp / np.maximum(pn, 1e-9)


def _solve_limbs_one(setup: SolverSetup, D: np.ndarray, pos: np.ndarray, pj: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """:func:`_solve_limbs` for one frame, step for step on Python floats: its 190-odd numpy calls on
    four limbs become float operations (a numpy call costs a microsecond whatever its size). The
    same results within rounding (tested against the vectorised path on mocap frames)."""
    c = setup.limbs_py
    P, J, Q = pos[0].tolist(), pj[0].tolist(), dd[0].tolist()
    d_hips, d_end = Q[0], Q[2:]
    d_chest = D[0, c["chest_slot"]].tolist()
    a = [P[r] for r in c["rows"]]
    t = [J[d] for d in c["dev"]]
    n_limbs = len(c["rows"])
    e = [[rq.qrot_py(d_end[k], c["end_vecs"][k][0]), rq.qrot_py(d_end[k], c["end_vecs"][k][1])] for k in range(n_limbs)]
    for j, k in enumerate(c["sh_limbs"]):  # the shoulder follows the arm (see _solve_limbs)
        ps = P[c["sh_rows"][j]]
        v = [a[k][i] - ps[i] for i in range(3)]
        w = [t[k][i] - c["sh_l2"][j] * e[k][1][i] - ps[i] for i in range(3)]
        R = c["sh_l1"][j]
        nv, nw = math.sqrt(rq.dot_py(v, v)), math.sqrt(rq.dot_py(w, w))
        theta = math.acos(min(max(rq.dot_py(v, w) / max(nv * nw, 1e-12), -1.0), 1.0))
        cc = (nw * nw + nv * nv - R * R) / max(2.0 * nv * nw, 1e-12)
        phi = min(max(theta - math.acos(min(max(cc, -1.0), 1.0)), -CLAVICLE_MAX_RAD), CLAVICLE_MAX_RAD)
        ax = rq.cross_py(v, w)
        n = max(math.sqrt(rq.dot_py(ax, ax)), rq.EPS)
        sn = math.sin(0.5 * phi) / n
        q_sh = [math.cos(0.5 * phi), sn * ax[0], sn * ax[1], sn * ax[2]]
        D[0, c["sh_slots"][j]] = rq.qmul_py(q_sh, D[0, c["sh_parent_slots"][j]].tolist())
        rv = rq.qrot_py(q_sh, v)
        a[k] = [ps[i] + rv[i] for i in range(3)]
    upper, mid, out = [], [], []
    for k in range(n_limbs):
        l1, l2 = c["l1"][k], c["l2"][k]
        d_ref = d_chest if c["ref_is_chest"][k] else d_hips
        r0, r1 = rq.qrot_py(d_ref, c["pole_alt"][k][0]), rq.qrot_py(d_ref, c["pole_alt"][k][1])
        pole = [c["w_end"][k] * e[k][0][i] + c["w_ref"][k] * r0[i] for i in range(3)]
        d = [t[k][i] - a[k][i] for i in range(3)]  # the reach (_limb_reach)
        dist = math.sqrt(rq.dot_py(d, d))
        dhat = [x / max(dist, 1e-9) for x in d]
        out.append(dist > l1 + l2 + REACH_SLACK)
        dc = min(max(dist, abs(l1 - l2) + 1e-4), (l1 + l2) * (1.0 - 1e-6))
        cos_a = min(max((l1 * l1 + dc * dc - l2 * l2) / (2.0 * l1 * dc), -1.0), 1.0)
        if c["is_arm"][k]:  # the elbow's swivel from the hand's axis
            h = e[k][1]
            hd = rq.dot_py(h, dhat)
            sin_f = min(l1 * math.sqrt(1.0 - cos_a * cos_a) / l2, 1.0)
            pole = [sin_f * (hd * dhat[i] - h[i]) + ELBOW_FROM_HAND_BIAS * pole[i] for i in range(3)]
        else:  # the knee's from the foot's forward and its lateral axis, the rotated lower segment x
            # pole (a rotation keeps cross products), and the hips' forward swung with the leg
            # (_swung), weights in knee_w
            x = rq.cross_py(rq.cross_py(e[k][1], e[k][0]), dhat)
            u = rq.qrot_py(d_ref, c["pole_alt"][k][2])
            w = rq.cross_py(u, dhat)
            wp = rq.cross_py(w, r0)
            wwp = rq.cross_py(w, wp)
            inv = 1.0 / max(1.0 + rq.dot_py(u, dhat), 1e-3)
            wf, wx, wr = c["knee_w"][k]
            pole = [wf * e[k][0][i] + wx * x[i] + wr * (r0[i] + wp[i] + inv * wwp[i]) for i in range(3)]
        pd = rq.dot_py(pole, dhat)  # the bend (_limb_bend)
        perp = [pole[i] - pd * dhat[i] for i in range(3)]
        pn = math.sqrt(rq.dot_py(perp, perp))
        if pn <= 1e-3:
            ad = rq.dot_py(r1, dhat)
            perp = [r1[i] - ad * dhat[i] for i in range(3)]
            pn = math.sqrt(rq.dot_py(perp, perp))
        perp = [x / max(pn, 1e-9) for x in perp]
        cos_g = min(max((dc - l1 * cos_a) / l2, -1.0), 1.0)
        hw = (math.sqrt(0.5 * (1.0 + cos_a)), math.sqrt(0.5 * (1.0 + cos_g)))
        hz = (math.sqrt(0.5 * (1.0 - cos_a)), -math.sqrt(0.5 * (1.0 - cos_g)))
        B = rq.frame_quat_py(dhat, perp)
        (u0, u1, _, _), (w0, w1, x0, x1) = c["f0_cz"][k]  # B (x) (hw C + hz z (x) C), the product being linear
        upper.append(rq.qmul_py(B, [hw[0] * x + hz[0] * y for x, y in zip(u0, u1)]))
        d_low = rq.qmul_py(B, [hw[1] * x + hz[1] * y for x, y in zip(w0, w1)])
        d_low_ax = rq.qmul_py(B, [hw[1] * x + hz[1] * y for x, y in zip(x0, x1)])
        de = d_end[k]
        tw_w = d_low[0] * de[0] + d_low[1] * de[1] + d_low[2] * de[2] + d_low[3] * de[3]
        tw_s = d_low_ax[0] * de[0] + d_low_ax[1] * de[1] + d_low_ax[2] * de[2] + d_low_ax[3] * de[3]
        sgn = -1.0 if tw_w < 0 else 1.0
        half = math.atan2(tw_s * sgn, tw_w * sgn) * c["twist"][k]
        ch, sh = math.cos(half), math.sin(half)
        mid.append([ch * x + sh * y for x, y in zip(d_low, d_low_ax)])
    L = setup.limb_arrays
    D[0, L["sa"]] = upper
    D[0, L["sm"]] = mid
    D[0, L["se"]] = d_end
    return np.array([out])


def _solve_limbs(setup: SolverSetup, D: np.ndarray, pos: np.ndarray, pj: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """The four limbs at once (F frames): their deltas written into ``D`` (the clavicles' too),
    from the limb roots' FK ``pos``, the device joints ``pj`` and the device-given deltas ``dd``
    (see :func:`solve`). Returns (F, 4) out of reach."""
    d_hips = dd[:, 0]
    L = setup.limb_arrays
    d_chest = D[:, setup.slot_pre[setup.chest]]
    a = pos[:, L["rows"]]  # (F, 4, 3)
    t = pj[:, L["dev"]]
    d_end = dd[:, 2:]
    # one rotation each: the end's pole and its lower segment (the reference's below)
    e_both = rq.qrot(d_end[:, :, None, :], L["end_vecs"])  # (F, 4, 2, 3)
    sh = L["shrug"]
    if sh["limbs"].size:
        # the shoulder follows the arm: each clavicle turns (at most CLAVICLE_MAX_DEG either way) so
        # that the shoulder is an upper arm's length from the elbow the hand's orientation gives
        # (the wrist target less the forearm carried by the hand's rotation). A raised arm lifts
        # its shoulder, a hand reaching out brings it forward, and a hand target beyond the arm's
        # length comes within reach.
        k = sh["limbs"]
        ps = pos[:, sh["rows"]]
        v = a[:, k] - ps
        w = t[:, k] - sh["l2_col"] * e_both[:, k, 1] - ps
        R = sh["l1"]
        nv, nw = rq.norm(v), rq.norm(w)
        theta = np.arccos(np.minimum(np.maximum(rq.dot(v, w)[..., 0] / np.maximum(nv * nw, 1e-12), -1.0), 1.0))
        c = (nw * nw + nv * nv - R * R) / np.maximum(2.0 * nv * nw, 1e-12)
        need = theta - np.arccos(np.minimum(np.maximum(c, -1.0), 1.0))
        phi = np.minimum(np.maximum(need, -CLAVICLE_MAX_RAD), CLAVICLE_MAX_RAD)
        q_sh = rq.qfrom_axis_angle(rq.cross(v, w), phi)  # towards the target, by phi (none when phi is 0)
        D[:, sh["slots"]] = rq.qmul(q_sh, D[:, sh["parent_slots"]])
        a = a.copy()
        a[:, k] = ps + rq.qrot(q_sh, v)
    d_ref = np.where(L["ref_is_chest"], d_chest[:, None, :], d_hips[:, None, :])  # (F, 4, 4)
    r_both = rq.qrot(d_ref[:, :, None, :], L["pole_alt"])  # (F, 4, 3, 3)
    arms, legs = L["arms"], L["legs"]
    # an elbow's swivel is the one that bends the wrist least: of the elbows on the circle the
    # shoulder, the wrist target and the arm's lengths allow, the one whose forearm is closest to the
    # hand's own axis (the mannequin's forearm carried by the hand's rotation), that is the circle's
    # point opposite that axis. How much the swivel changes the wrist's bend is the sine of the hand
    # axis' angle to the shoulder-wrist line times the sine of the forearm's: that weighs the hand's
    # cue against the fixed pole's (ELBOW_FROM_HAND_BIAS), so a hand along the line or a nearly
    # straight arm (an avatar whose arm is longer than the person's) bends down and back
    dhat, dc, cos_a, out = _limb_reach(a, L["l1"], L["l2"], t)
    pole = np.empty_like(dhat)
    ea, ra, da = e_both[:, arms], r_both[:, arms], dhat[:, arms]
    h_ax = ea[:, :, 1]
    away = rq.dot(h_ax, da) * da - h_ax  # its length: the sine of the hand axis' angle to the line
    ca = cos_a[:, arms]
    sin_f = np.minimum(L["l1"][arms] * np.sqrt(1.0 - ca * ca) / L["l2"][arms], 1.0)[..., None]
    fixed = L["w_end"][arms] * ea[:, :, 0] + L["w_ref"][arms] * ra[:, :, 0]
    pole[:, arms] = sin_f * away + ELBOW_FROM_HAND_BIAS * fixed
    # a knee bends as the foot says: along its forward and square to its lateral axis (KNEE_FROM_LATERAL)
    el, rl, dl = e_both[:, legs], r_both[:, legs], dhat[:, legs]
    hinge = rq.cross(el[:, :, 1], el[:, :, 0]) * L["lateral_inv_legs"]
    foot = (1.0 - KNEE_FROM_LATERAL) * el[:, :, 0] + KNEE_FROM_LATERAL * rq.cross(hinge, dl)
    pole[:, legs] = L["w_end"][legs] * foot + L["w_ref"][legs] * _swung(rl[:, :, 0], rl[:, :, 2], dl)
    perp = _limb_bend(dhat, pole, r_both[:, :, 1])
    # each segment's frame is the limb plane's (x to the target, y the bend, z their normal) turned
    # about its z: the upper one by +alpha (law of cosines), the lower one by -gamma, where the
    # lower segment runs (dc - l1 cos_a, -l1 sin_a) / l2 in the plane. A turn about z is
    # (cos, 0, 0, sin) of the half angle, so plane (x) turn (x) mannequin^-1 is
    # cos * (plane (x) C) + sin * (plane (x) z (x) C) with the constants C, z (x) C of :func:`_limb_arrays`
    cos_g = np.minimum(np.maximum((dc - L["l1"] * cos_a) / L["l2"], -1.0), 1.0)
    c2 = np.stack((cos_a, cos_g), axis=-1)[..., None]  # (F, 4, 2, 1)
    hw = np.sqrt(0.5 * (1.0 + c2))
    hz = np.sqrt(0.5 * (1.0 - c2)) * _UPPER_LOWER_SIGN
    bc = rq.qmul(rq.basis_to_quat(dhat, perp)[:, :, None, None, :], L["f0_cz"])  # (F, 4, 2, 4, 4)
    ul = hw * bc[..., 0, :] + hz * bc[..., 1, :]  # (F, 4, 2, 4): the upper and lower segments' deltas
    D[:, L["sa"]] = ul[:, :, 0]
    d_low = ul[:, :, 1]
    d_low_ax = (hw * bc[..., 2, :] + hz * bc[..., 3, :])[:, :, 1]  # d_low (x) (0, ax), likewise
    # the forearm takes part of the hand's twist about its own axis ax, as the radius does (the
    # wrist and the hand's orientation stay exactly where they are); legs take none. The twist
    # part of conj(d_low) (x) d_end is (w, s ax) with w = <d_low, d_end>, s = <d_low (x) ax, d_end>;
    # the forearm turns by its share of that angle: d_low (x) (cos, sin ax) = cos d_low + sin d_low (x) ax
    tw_w = np.einsum("...i,...i->...", d_low, d_end)
    tw_s = np.einsum("...i,...i->...", d_low_ax, d_end)
    sg = np.where(tw_w < 0, -1.0, 1.0)
    half = (np.arctan2(tw_s * sg, tw_w * sg) * L["twist"][..., 0])[..., None]
    D[:, L["sm"]] = np.cos(half) * d_low + np.sin(half) * d_low_ax
    D[:, L["se"]] = d_end
    return out


def solve(
    setup: SolverSetup,
    dev_p: np.ndarray,
    dev_q: np.ndarray,
    trigger: np.ndarray | None = None,
    grip_state: GripState | None = None,
) -> Pose:
    """Solve F frames at once. ``dev_p`` (F, 6, 3) and ``dev_q`` (F, 6, 4): device poses in Blender
    world space, in :data:`DEVICE_ROLES` order (head, left_hand, right_hand, waist, left_foot,
    right_foot). ``trigger`` (F, 6) trigger values (NaN: none) for the finger grip. ``grip_state``
    is the live case (F = 1): the grip carried between ticks, updated in place (see
    :func:`.grip.live_fingers`). Vectorised numpy (one frame: the spine and limbs on Python
    floats, the same steps); nothing else is kept between calls."""
    F = dev_p.shape[0]
    # eq. 2-3: each device's joint, and the deltas of the joints the devices turn
    pj = dev_p + rq.qrot(dev_q, setup.offs_o)
    dd = rq.qmul(dev_q[:, setup.delta_dev], setup.delta_q)  # (F, 6, 4): hips, head, limb ends
    S = setup.slot
    K = setup.keyed.size
    D = np.empty((F, K + 1, 4))  # deltas of the driven bones only; the last slot is the identity
    D[:, K] = rq.IDENTITY
    h = setup.hips
    d_hips = dd[:, 0]
    D[:, S[h]] = d_hips
    chain = setup.chain
    cs = S[chain]
    p_hips = pj[:, 3]
    if chain.size:
        D[:, cs] = _spine_swing(setup, d_hips, p_hips, pj[:, 0])
    D[:, S[setup.head]] = dd[:, 1]
    # place the limb roots: FK only along the paths from the hips to the shoulders and hip joints
    seg_slots, segs, path = setup.pre_paths
    pos = p_hips[:, None, :] + path @ rq.qrot(D[:, seg_slots], segs)
    # the four limbs: analytic two-bone IK with pole directions (one frame: on Python floats)
    out = (_solve_limbs_one if F == 1 else _solve_limbs)(setup, D, pos, pj, dd)
    pose = Pose(setup=setup, driven=D, hips_pos=p_hips, targets=pj, out_of_reach=out)
    if setup.grip is not None:
        if grip_state is not None:
            pose.fingers, pose.finger_iterations = live_fingers(setup.grip, trigger, grip_state)
        else:
            pose.fingers, pose.finger_iterations, _ = solve_fingers(setup.grip, F, trigger)
    return pose


def to_basis(setup: SolverSetup, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Blender ``matrix_basis`` of the keyed bones: rotations (F, K, 4) in ``setup.out_bones`` order
    (the body's keyed bones, then the finger joints when the grip is solved) and the location (F, 3)
    of ``setup.loc_bone`` (the hips, or the ancestor that moves connected hips). The armature
    object keeps its imported rotation and location, scaled by
    the calibration scale; the other bones keep an identity basis (they follow their parents)."""
    keyed = setup.keyed
    D = pose.driven
    par_slot, M = setup.basis_maps
    rel = rq.qmul(rq.qconj(D[:, par_slot]), D[:, : keyed.size])
    rot = (M @ rel[..., None])[..., 0]
    rot = rot * np.where(rot[..., :1] < 0, -1.0, 1.0)
    if setup.keyed_real is not None:
        rot = rot[:, setup.keyed_real]
    # the hips' location: its head's displacement in the armature from its rest head (everything
    # above the hips stays at rest), written on the bone Blender moves it with (setup.loc_bone)
    loc = rq.qrot(setup.loc_rot, pose.hips_pos - setup.out_loc) / setup.out_scale - setup.loc_rest
    if setup.grip is not None and pose.fingers is not None:
        fingers = pose.fingers
        if fingers.shape[0] > 1:  # frames holding the same grip (the same trigger values) share it
            first, inv, _ = fg.distinct_rows(fingers.reshape(fingers.shape[0], -1))
            fq = fg.basis_quats(setup.grip.hands, fingers[first])[inv]
        else:
            fq = fg.basis_quats(setup.grip.hands, fingers)
        rot = np.concatenate((rot, fq), axis=1)
    return rot, loc


#: frames whose forward kinematics :func:`residuals` evaluates at a time (an hour's take at once
#: would hold every bone's position of every frame)
RESIDUAL_CHUNK = 8192


def residuals(setup: SolverSetup, pose: Pose) -> dict[str, np.ndarray]:
    """Distance (m, per frame) between each end effector and where its device puts it."""
    joints = [setup.rig.idx(JOINT_OF[role]) for role in DEVICE_ROLES]
    F = pose.driven.shape[0]
    d = np.empty((F, len(DEVICE_ROLES)))
    for a in range(0, F, RESIDUAL_CHUNK):
        part = pose if F <= RESIDUAL_CHUNK else pose[a : a + RESIDUAL_CHUNK]
        d[a : a + RESIDUAL_CHUNK] = np.linalg.norm(part.heads(joints) - part.targets, axis=-1)
    return {role: d[:, k] for k, role in enumerate(DEVICE_ROLES)}
