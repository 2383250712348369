"""The per-frame solve (paper 3.4), one kernel for batch, live, tests and benchmark (no bpy).

``solve(setup, dev_p, dev_q)`` takes device poses for F frames (F may be 1) and returns every bone's
world delta, head position and the ``matrix_basis`` rotations Blender needs. Root and feet follow
their trackers through the calibrated offsets (eq. 2-3); the spine bends so the head joint reaches
its HMD target (eq. 4, spread over the spine chain and refined twice); the head turns with the HMD;
arms and legs use analytic two-bone IK with elbow and knee pole directions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fingers as fg
from . import rotations as rq
from .calibration import DEVICE_ROLES, JOINT_OF, Calibration, mannequin
from .humanoid import normalise
from .skeleton import UP, Rig, TPose

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
FOREARM_TWIST = 0.5  # share of the hand's twist about the forearm that the forearm takes (skinning)
REACH_SLACK = 1e-3  # metres beyond full extension before a frame counts as out of reach
SPINE_ITERATIONS = 3
SHRUG_MAX_DEG = 20.0  # how far a clavicle may turn to bring a hand target within reach


@dataclass
class Limb:
    side: str
    kind: str  # "arm" | "leg"
    a: int
    m: int
    e: int
    l1: float
    l2: float
    device: int  # index into DEVICE_ROLES
    xl0: np.ndarray  # unit lower segment direction in the reference pose
    f0u: np.ndarray
    f0l: np.ndarray
    pole0: np.ndarray


@dataclass
class SolverSetup:
    """Everything precomputed from the rig, its T-pose and the calibration; read-only per frame."""

    rig: Rig
    calib: Calibration
    ref_pos: np.ndarray  # (B, 3) the placed mannequin
    ref_rot: np.ndarray  # (B, 4)
    offs_o: np.ndarray  # (6, 3)
    offs_q: np.ndarray  # (6, 4)
    hips: int
    head: int
    chain: np.ndarray
    chain_frac: np.ndarray
    chest: int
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
    limb_arrays: dict  # the four limbs stacked along one axis, for one vectorised IK pass
    forward0: np.ndarray
    # matrix_basis conversion
    out_rot: np.ndarray  # armature object rotation (4,)
    out_scale: float
    out_loc: np.ndarray
    rest_local_rot: np.ndarray
    rest_local_pos: np.ndarray
    grip: "GripSetup | None" = None
    #: to_basis's constants: each keyed bone's driving parent slot and the (K, 4, 4) map taking
    #: ``conj(D_parent) D_bone`` to its matrix_basis rotation (see :func:`_basis_maps`)
    basis_maps: tuple[np.ndarray, np.ndarray] | None = None
    #: the hips' location: 4x4 maps of its parent's delta to that parent's and its own rest frames,
    #: and the parent's fixed head in armature space (unused when the hips are a root)
    hips_maps: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def __post_init__(self) -> None:
        self.ref_rot_c = rq.qconj(self.ref_rot)

    @property
    def out_bones(self) -> np.ndarray:
        """Bones :func:`to_basis` returns rotations for: the keyed body bones, then the fingers."""
        return self.keyed if self.grip is None else np.concatenate((self.keyed, self.grip.hands.joint_bones))


@dataclass
class FingerOptions:
    """How the grip is solved: ``controller`` a :data:`fingers.CONTROLLERS` key, ``curl_deg`` the
    closing angle of the four fingers' joints. The fingers always hold a controller seated in the
    palm with the measured orientation. ``fit`` says where the hand goes: "measured" (the walk-in's
    exact offset: natural arms, the real controller may be beside the palm when the avatar's
    proportions differ) or "palm" (the paper's rule: the hand moves so the real controller lies in
    its palm; arms that are too short then stop short; exact offsets and full hands only)."""

    controller: str = fg.DEFAULT_CONTROLLER
    curl_deg: float = fg.CURL_DEG
    fit: str = "measured"
    mode: str = "gauss-newton"
    iterations: int = 4
    #: the live tick: "table" (the grip solved at TRIGGER_LEVELS trigger values, interpolated: the
    #: grip depends on nothing else once the controller is fixed in the hand) or "descent" (one
    #: Gauss-Newton step from the previous tick's grip)
    live: str = "table"


@dataclass
class GripSetup:
    hands: fg.Hands
    ctrl: fg.ControllerModel
    devices: np.ndarray  # (H,) row in DEVICE_ROLES of each hand's controller
    ctrl_pos: np.ndarray  # (H, 3) the controller the fingers hold, in each hand's frame (constant:
    ctrl_rot: np.ndarray  # (H, 4)  the virtual controller stays attached to the hand, as in the paper)
    t_rest: np.ndarray  # (N, 3) the grip solved without trigger input: every solve's warm start
    fit_shift: np.ndarray  # (H,) metres between the measured controller and the palm seat
    opts: FingerOptions

    _grid: tuple[np.ndarray, np.ndarray] | None = None
    _base: fg.GripTarget | None = None

    def __post_init__(self) -> None:
        self._finger_index = np.arange(self.hands.n)

    def trigger_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The grip solved to convergence at :data:`TRIGGER_LEVELS` trigger values (both hands)."""
        if self._grid is None:
            levels = np.linspace(0.0, 1.0, TRIGGER_LEVELS)
            g = self.target(np.repeat(levels[:, None], len(DEVICE_ROLES), axis=1), levels.size)
            t, _ = fg.step_gauss_newton(self.hands, g, np.broadcast_to(self.t_rest, (levels.size,) + self.t_rest.shape),
                                        iters=40)
            self._grid = (levels, t)
        return self._grid

    def initial_state(self) -> "GripState":
        """The live state before the first tick: the held grip (open hands for the paper's descent,
        which settles over frames as in the original)."""
        return GripState(t=np.zeros_like(self.t_rest) if self.opts.mode == "paper" else self.t_rest.copy())

    def from_table(self, trigger: np.ndarray | None) -> np.ndarray:
        """(F, N, 3): the grip at each frame's trigger values, interpolated between the levels of
        :meth:`trigger_grid` (within 0.05 mm of a converged solve on the sample rigs)."""
        levels, grid = self.trigger_grid()
        if trigger is None:
            return self.t_rest[None]
        v = fg.finger_triggers(self.hands, trigger[:, self.devices]) * (levels.size - 1)
        i0 = np.minimum(v.astype(np.int64), levels.size - 2)
        a = (v - i0)[..., None]
        n = self._finger_index
        return grid[i0, n] * (1.0 - a) + grid[i0 + 1, n] * a

    def target(self, trigger: np.ndarray | None, frames: int) -> fg.GripTarget:
        """The controller for ``frames`` frames (constant in the hand) with ``trigger`` (F, 6) lifts."""
        if self._base is None:
            self._base = fg.grip_target(self.hands, self.ctrl, self.ctrl_pos[None], self.ctrl_rot[None], const=True)
            self._base.cap_tables(self.hands)  # computed once, shared by every target made from it
        b = self._base
        lift = (np.zeros((frames,) + b.lift.shape[1:]) if trigger is None
                else fg.trigger_lift(self.hands, self.ctrl, trigger[:, self.devices]))
        if frames == 1:
            return b.with_lift(lift)
        return b.with_lift(lift, np.broadcast_to(b.origin, (frames,) + b.origin.shape[1:]),
                           np.broadcast_to(b.axes, (frames,) + b.axes.shape[1:]))


def _prepare_grip(rig: Rig, ref_pos: np.ndarray, ref_rot: np.ndarray, calib: Calibration, offs_o: np.ndarray,
                  offs_q: np.ndarray, opts: FingerOptions) -> GripSetup | None:
    hands = fg.build_hands(rig, ref_pos, ref_rot, scale=calib.placement.scale, curl_deg=opts.curl_deg)
    if hands is None:
        return None
    ctrl = fg.controller_for(opts.controller)
    devices = np.array([DEVICE_ROLES.index(f"{s}_hand") for s in hands.sides])
    # the controller in the hand frame: joint = device * offset -> device = joint * offset^-1
    q_c = rq.qconj(offs_q[devices])
    p_meas = -rq.qrot(q_c, offs_o[devices])
    # the fingers hold a (virtual) controller seated in the palm with the measured orientation: where
    # the handle passes through the palm of this hand (see fingers.grip_frame)
    gp, gq = fg.grip_in_hands(hands, ctrl)
    handle_pt = ctrl.a + ctrl.trigger_along * ctrl.axis
    p_c = gp + rq.qrot(gq, handle_pt) - rq.qrot(q_c, handle_pt)
    shift = np.linalg.norm(p_c - p_meas, axis=-1)
    full_palm = np.array([hands.present[(hands.finger_hand == h) & (hands.kind > 0)].all() for h in range(len(devices))])
    if opts.fit == "palm":
        if calib.mode != "exact":
            hands.notes.append("palm fit applies to exact offsets only; the fixed offsets are kept")
        elif not full_palm.all():
            hands.notes.append("palm fit skipped: the hands do not have all four fingers (the palm is unknown)")
        else:
            # the hand moves so the real controller lies in its palm (the paper's hand rule)
            offs_o[devices] = -rq.qrot(offs_q[devices], p_c)
    g = fg.grip_target(hands, ctrl, p_c[None], q_c[None])
    t_rest = fg.solve_grip(hands, g).t[0]
    return GripSetup(hands=hands, ctrl=ctrl, devices=devices, ctrl_pos=p_c, ctrl_rot=q_c, t_rest=t_rest,
                     fit_shift=shift, opts=opts)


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
    chain = np.array(rig.hmap.spine_chain, dtype=np.int64)
    w = np.array([0.6 if normalise(rig.names[b])[1].startswith("neck") else 1.0 for b in chain])
    frac = np.cumsum(w) / w.sum() if w.size else w
    chest = rig.idx("chest") if rig.has("chest") else (int(chain[-1]) if chain.size else hips)
    driven = np.zeros(len(rig.names), dtype=bool)
    driven[[hips, head]] = True
    driven[chain] = True
    # clavicles the solve may turn for reach: each side's shoulder bone, when it is not on the spine
    shoulder_of = {side: rig.idx(f"{side}_shoulder") for side in ("left", "right")
                   if rig.has(f"{side}_shoulder") and rig.idx(f"{side}_shoulder") not in (hips, head)}
    driven[list(shoulder_of.values())] = True
    limbs = []
    for side in ("left", "right"):
        for kind, (ra, rm, re_), dev in (("arm", ("upper_arm", "lower_arm", "hand"), f"{side}_hand"),
                                          ("leg", ("upper_leg", "lower_leg", "foot"), f"{side}_foot")):
            a, m, e = rig.idx(f"{side}_{ra}"), rig.idx(f"{side}_{rm}"), rig.idx(f"{side}_{re_}")
            driven[[a, m, e]] = True
            if kind == "leg":
                pole0 = fwd0.copy()
            else:
                pole0 = -0.5 * fwd0 - 0.85 * UP
                pole0 /= np.linalg.norm(pole0)
            xu = ref_pos[m] - ref_pos[a]
            xl = ref_pos[e] - ref_pos[m]
            fu = rq.basis_to_quat(xu, pole0)
            nz = rq.qrot(fu, np.array([0.0, 0.0, 1.0]))
            fl = rq.basis_to_quat(xl, rq.cross(nz, xl / np.linalg.norm(xl)))
            limbs.append(Limb(side, kind, a, m, e, float(np.linalg.norm(xu)), float(np.linalg.norm(xl)),
                              DEVICE_ROLES.index(dev), xl / np.linalg.norm(xl), fu, fl, pole0))
    offs_o = np.array([calib.offsets[r][0] for r in DEVICE_ROLES])
    offs_q = np.array([calib.offsets[r][1] for r in DEVICE_ROLES])
    grip = _prepare_grip(rig, ref_pos, ref_rot, calib, offs_o, offs_q, fingers) if fingers is not None else None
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
    is_leg = np.array([lb.kind == "leg" for lb in limbs])
    limb_arrays = {
        "rows": np.array([pre_row[lb.a] for lb in limbs]),
        "dev": np.array([lb.device for lb in limbs]),
        "sa": slot[[lb.a for lb in limbs]], "sm": slot[[lb.m for lb in limbs]], "se": slot[[lb.e for lb in limbs]],
        "l1": np.array([lb.l1 for lb in limbs]), "l2": np.array([lb.l2 for lb in limbs]),
        "f0u_c": rq.qconj(np.array([lb.f0u for lb in limbs])), "f0l_c": rq.qconj(np.array([lb.f0l for lb in limbs])),
        "pole0": np.array([lb.pole0 for lb in limbs]), "xl0": np.array([lb.xl0 for lb in limbs]),
        # knees: 0.75 along the foot, 0.25 along the hips; elbows: half chest, half hand
        "w_end": np.where(is_leg, 0.75, 0.5)[:, None], "w_ref": np.where(is_leg, 0.25, 0.5)[:, None],
        "ref": np.where(is_leg, 0, 1),  # 0: the hips' delta, 1: the chest's
        "alt": np.where(is_leg[:, None], fwd0, -UP),
        "twist": np.where(is_leg, 0.0, FOREARM_TWIST)[:, None],
        "ref_rot_end_c": rq.qconj(ref_rot[[lb.e for lb in limbs]]),
    }
    limb_arrays["ref_is_chest"] = (limb_arrays["ref"] == 1)[:, None]
    limb_arrays["pole_alt"] = np.stack((limb_arrays["pole0"], limb_arrays["alt"]), axis=1)  # (4, 2, 3)
    arms = [(k, shoulder_of[lb.side]) for k, lb in enumerate(limbs) if lb.kind == "arm" and lb.side in shoulder_of]
    bones = np.array([b for _, b in arms], dtype=np.int64)
    limb_arrays["shrug"] = {
        "limbs": np.array([k for k, _ in arms], dtype=np.int64),
        "rows": np.array([pre_row[b] for b in bones], dtype=np.int64),
        "slots": slot[bones],
        "parent_slots": slot_pre[rig.parents[bones]],
    }
    spine_pts = np.concatenate(([hips], chain, [head]))
    s = calib.placement.scale
    maps = _basis_maps(rig, keyed, slot[_drivers(rig, driven, hips_sub)], ref_rot)
    hp = int(rig.parents[hips])
    hips_maps = None
    if hp >= 0:
        ro_c = rq.qconj(rig.object_rot)
        c1 = rq.qmul(ref_rot[hp], rq.qconj(rig.rest_local_rot[hp]))
        s_out = s * rig.object_scale
        hips_maps = (rq.qleft(ro_c) @ rq.qright(c1), rq.qleft(ro_c) @ rq.qright(rq.qmul(c1, rig.rest_local_rot[hips])),
                     rq.qrot(ro_c, ref_pos[hp] - s * rig.object_matrix[:3, 3]) / s_out)
    return SolverSetup(rig=rig, calib=calib, ref_pos=ref_pos, ref_rot=ref_rot, offs_o=offs_o, offs_q=offs_q,
                       hips=hips, head=head, chain=chain, chain_frac=frac, chest=chest, limbs=limbs, driven=driven,
                       keyed=keyed, slot=slot, slot_pre=slot_pre, spine_rel=ref_pos[spine_pts[1:]] - ref_pos[spine_pts[:-1]],
                       slot_fin=slot[_drivers(rig, driven, hips_sub)], pre_paths=pre_paths, pre_row=pre_row,
                       limb_arrays=limb_arrays, forward0=fwd0, out_rot=rig.object_rot, out_scale=s * rig.object_scale,
                       out_loc=s * rig.object_matrix[:3, 3], rest_local_rot=rig.rest_local_rot,
                       rest_local_pos=rig.rest_local[:, :3, 3], grip=grip, basis_maps=maps,
                       hips_maps=hips_maps)


def _basis_maps(rig: Rig, keyed: np.ndarray, slot_fin: np.ndarray, ref_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A keyed bone's matrix_basis rotation is ``conj(X) A``: ``A = o* D_k r_k`` its armature-space
    orientation (``o`` the object's rotation, ``r_k`` its reference orientation) and ``X`` where its
    parent's pose puts its rest frame, ``o* D_p r_p l_p* l_k`` (``l`` the rest orientations in the
    armature; a root's is ``l_k``). The constants fold into one 4x4 map ``M_k`` per bone:
    ``basis_k = M_k (conj(D_p) D_k)``, with ``D_p`` the identity for a root. One matmul per frame."""
    K = keyed.size
    rl = rig.rest_local_rot
    par = rig.parents[keyed]
    par_slot = np.full(K, K, dtype=np.int64)  # K: the identity slot of the solve's delta array
    c = np.empty((K, 4))
    for k, (b, p) in enumerate(zip(keyed, par)):
        if p >= 0:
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

    setup: "SolverSetup"
    driven: np.ndarray  # (F, K + 1, 4) world deltas of the driven bones (setup.keyed order), then identity
    hips_pos: np.ndarray  # (F, 3)
    targets: np.ndarray  # (F, 6, 3) joint targets from the devices, DEVICE_ROLES order
    target_rot: np.ndarray  # (F, 6, 4)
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

    @property
    def rot(self) -> np.ndarray:
        """(F, B, 4) bone orientations, world."""
        return rq.qmul(self.deltas, self.setup.ref_rot)

    def __getitem__(self, frames) -> "Pose":
        sub = lambda x: None if x is None else x[frames]  # noqa: E731
        return Pose(self.setup, self.driven[frames], self.hips_pos[frames], self.targets[frames], self.target_rot[frames],
                    self.out_of_reach[frames], sub(self._pos), sub(self.fingers), sub(self.finger_iterations))


def joint_targets(setup: SolverSetup, dev_p: np.ndarray, dev_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2-3 for all six devices: joint positions (F, 6, 3) and orientations (F, 6, 4)."""
    pj = dev_p + rq.qrot(dev_q, setup.offs_o)
    qj = rq.qmul(dev_q, setup.offs_q)
    return pj, qj


def _fk_anchor(rig: Rig, ref: np.ndarray, D: np.ndarray, anchor: int, anchor_pos: np.ndarray) -> np.ndarray:
    lead = D.shape[:-2]
    pos = np.broadcast_to(ref, lead + ref.shape).copy()
    if rig.parents[anchor] < 0:
        pos[..., anchor, :] = anchor_pos
    for lvl in rig.levels:
        par = rig.parents[lvl]
        pos[..., lvl, :] = pos[..., par, :] + rq.qrot(D[..., par, :], ref[lvl] - ref[par])
        if rig.depth[anchor] > 0 and anchor in lvl:
            pos[..., anchor, :] = anchor_pos
    return pos


def _two_bone(a, l1, l2, t, pole, alt_pole):
    """Analytic two-bone IK. ``a`` root, ``t`` target, ``pole`` and ``alt_pole`` (used when the pole
    is along the limb) bend directions, all (..., 3); ``l1``, ``l2`` segment lengths broadcasting
    against the leading axes. Returns the middle joint, the end, the bend direction and out-of-reach."""
    l1 = np.asarray(l1, dtype=np.float64)
    l2 = np.asarray(l2, dtype=np.float64)
    d = t - a
    dist = rq.norm(d)
    dhat = d / np.maximum(dist, 1e-9)[..., None]
    reach = l1 + l2
    out = dist > reach + REACH_SLACK
    dc = np.clip(dist, abs(l1 - l2) + 1e-4, reach * (1.0 - 1e-6))
    perp = pole - rq.dot(pole, dhat) * dhat
    pn = rq.norm(perp, keepdims=True)
    if (pn <= 1e-3).any():
        alt = alt_pole - rq.dot(alt_pole, dhat) * dhat
        perp = np.where(pn > 1e-3, perp, alt)
        pn = rq.norm(perp, keepdims=True)
    perp = perp / np.maximum(pn, 1e-9)
    cos_a = np.clip((l1 * l1 + dc * dc - l2 * l2) / (2.0 * l1 * dc), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    mid = a + l1[..., None] * (cos_a[..., None] * dhat + sin_a[..., None] * perp)
    end = a + dc[..., None] * dhat
    return mid, end, perp, out


@dataclass
class GripState:
    """The finger grip carried from one live tick to the next (see :func:`solve`)."""

    t: np.ndarray  # (N, 3) the last grip
    trigger: np.ndarray | None = None  # the hands' trigger values it was solved for
    settled: bool = False  # the last tick stopped early: the grip is converged for those values
    ticks: int = 0
    skipped: int = 0


LIVE_ITERATIONS = 1  # Gauss-Newton steps per live tick (on all joints at once; a moving trigger is followed
#                      within a tick or two, and a settled grip is not solved again)


def solve(setup: SolverSetup, dev_p: np.ndarray, dev_q: np.ndarray, trigger: np.ndarray | None = None,
          fingers_from: "np.ndarray | GripState | None" = None) -> Pose:
    """Solve F frames at once. ``dev_p`` (F, 6, 3) and ``dev_q`` (F, 6, 4): device poses in Blender
    world space, in :data:`DEVICE_ROLES` order (head, left_hand, right_hand, waist, left_foot,
    right_foot). ``trigger`` (F, 6) trigger values (NaN: none) for the finger grip. ``fingers_from``
    is the live case (F = 1): a :class:`GripState`, updated in place, warm-starts the grip from the
    previous tick and skips it when the trigger has not moved since a converged tick (the grip
    depends on nothing else: the controller is fixed in the hand); an (N, 3) array is a plain warm
    start. Pure numpy; nothing else is kept between calls."""
    F = dev_p.shape[0]
    pj, qj = joint_targets(setup, dev_p, dev_q)
    S = setup.slot
    K = setup.keyed.size
    D = np.empty((F, K + 1, 4))  # deltas of the driven bones only; the last slot is the identity
    D[:, K] = IDENTITY
    h = setup.hips
    d_hips = rq.qmul(qj[:, 3], setup.ref_rot_c[h])
    D[:, S[h]] = d_hips
    chain = setup.chain
    cs = S[chain]
    p_hips = pj[:, 3]
    if chain.size:
        D[:, cs] = d_hips[:, None, :]
        head_t = pj[:, 0]
        rel = setup.spine_rel
        # the chain's first joint hangs off the hips (fixed here); the swing turns the rest
        base = p_hips + rq.qrot(d_hips, rel[0])
        to_head = head_t - base
        for _ in range(SPINE_ITERATIONS):
            reach = rq.qrot(D[:, cs], rel[1:]).sum(axis=1)  # chain[0] -> head for the current deltas
            swing = rq.qbetween(reach, to_head)
            steps = rq.qpow(swing[:, None, :], setup.chain_frac[None, :])
            D[:, cs] = rq.qmul(steps, D[:, cs])
    D[:, S[setup.head]] = rq.qmul(qj[:, 0], setup.ref_rot_c[setup.head])
    # place the limb roots: FK only along the paths from the hips to the shoulders and hip joints
    seg_slots, segs, path = setup.pre_paths
    pos = p_hips[:, None, :] + path @ rq.qrot(D[:, seg_slots], segs)
    # the four limbs at once: analytic two-bone IK with pole directions
    L = setup.limb_arrays
    d_chest = D[:, setup.slot_pre[setup.chest]]
    a = pos[:, L["rows"]]  # (F, 4, 3)
    t = pj[:, L["dev"]]
    sh = L["shrug"]
    if sh["limbs"].size:
        # a hand target beyond the arm's length: the shoulder follows, turning the clavicle toward
        # the target just enough to bring it within reach (at most SHRUG_MAX_DEG)
        k = sh["limbs"]
        ps = pos[:, sh["rows"]]
        v = a[:, k] - ps
        w = t[:, k] - ps
        R = (L["l1"] + L["l2"])[k] * (1.0 - 1e-6)
        nv, nw = rq.norm(v), rq.norm(w)
        theta = np.arccos(np.clip(rq.dot(v, w)[..., 0] / np.maximum(nv * nw, 1e-12), -1.0, 1.0))
        c = (nw * nw + nv * nv - R * R) / np.maximum(2.0 * nv * nw, 1e-12)
        need = theta - np.arccos(np.clip(c, -1.0, 1.0))
        phi = np.clip(need, 0.0, np.radians(SHRUG_MAX_DEG))
        q_sh = rq.qfrom_axis_angle(rq.cross(v, w), phi)  # towards the target, by phi (none when phi is 0)
        D[:, sh["slots"]] = rq.qmul(q_sh, D[:, sh["parent_slots"]])
        a = a.copy()
        a[:, k] = ps + rq.qrot(q_sh, v)
    d_end = rq.qmul(qj[:, L["dev"]], L["ref_rot_end_c"])
    d_ref = np.where(L["ref_is_chest"], d_chest[:, None, :], d_hips[:, None, :])  # (F, 4, 4)
    # one rotation each: the end's pole, and the reference's pole and fallback pole
    e_pole = rq.qrot(d_end, L["pole0"])
    r_both = rq.qrot(d_ref[:, :, None, :], L["pole_alt"])  # (F, 4, 2, 3)
    pole = L["w_end"] * e_pole + L["w_ref"] * r_both[:, :, 0]
    alt = r_both[:, :, 1]
    mid, end, perp, out = _two_bone(a, L["l1"], L["l2"], t, pole, alt)
    fu = rq.basis_to_quat(mid - a, perp)
    D[:, L["sa"]] = rq.qmul(fu, L["f0u_c"])
    nz = rq.qrot(fu, np.array([0.0, 0.0, 1.0]))
    xl = end - mid
    xl_n = xl / np.maximum(rq.norm(xl, keepdims=True), 1e-9)
    d_low = rq.qmul(rq.basis_to_quat(xl, rq.cross(nz, xl_n)), L["f0l_c"])
    # the forearm takes part of the hand's twist about its own axis, as the radius does (the wrist
    # and the hand's orientation stay exactly where they are); legs take none
    rel = rq.qmul(rq.qconj(d_low), d_end)
    ax = L["xl0"]
    # the twist part of rel is (w, (v.ax) ax): the forearm turns by its share of that angle about ax
    tw_w, tw_s = rel[..., 0], rq.dot(rel[..., 1:], ax)[..., 0]
    sg = np.where(tw_w < 0, -1.0, 1.0)
    half = (np.arctan2(tw_s * sg, tw_w * sg) * L["twist"][..., 0])[..., None]
    D[:, L["sm"]] = rq.qmul(d_low, np.concatenate((np.cos(half), np.sin(half) * ax), axis=-1))
    D[:, L["se"]] = d_end
    pose = Pose(setup=setup, driven=D, hips_pos=p_hips, targets=pj, target_rot=qj, out_of_reach=out)
    if setup.grip is not None:
        if isinstance(fingers_from, GripState):
            pose.fingers, pose.finger_iterations = _live_fingers(setup.grip, trigger, fingers_from)
        else:
            pose.fingers, pose.finger_iterations = solve_fingers(setup.grip, F, trigger, fingers_from)
    return pose


def _live_fingers(grip: GripSetup, trigger: np.ndarray | None, state: GripState) -> tuple[np.ndarray, np.ndarray]:
    v = None if trigger is None else trigger[0, grip.devices]
    if v is not None and np.isnan(v).any():
        v = np.where(np.isnan(v), 1.0, v)
    state.ticks += 1
    same = (v is None and state.trigger is None) or (v is not None and state.trigger is not None
                                                     and abs(v - state.trigger).max() < 1e-6)
    if state.settled and same:
        state.skipped += 1
        return state.t[None], np.zeros(1, dtype=np.int64)
    if grip.opts.live == "table" and grip.opts.mode != "paper":
        t = grip.from_table(trigger)
        state.t, state.trigger, state.settled = t[0], v, True
        return t, np.zeros(1, dtype=np.int64)
    t, k, settled = solve_fingers(grip, 1, trigger, state.t, iters=LIVE_ITERATIONS, settled=True)
    state.t, state.trigger, state.settled = t[0], v, bool(settled[0])
    return t, k


TRIGGER_LEVELS = 17  # batch warm start: the grip solved at this many trigger values


def solve_fingers(grip: GripSetup, frames: int, trigger: np.ndarray | None = None,
                  t0: np.ndarray | None = None, iters: int | None = None, settled: bool = False):
    """The finger grip for ``frames`` frames: (F, N, 3) factors and (F,) steps. The controller is
    fixed in the hand (attached, as in the paper), so frames differ only by their trigger values.
    Live (``t0``, the previous frame's grip): a warm tick from there. Batch: each frame starts from
    the grip solved at the neighbouring trigger values (solved once), then descends on its own; in
    the paper's mode the frames are solved in order instead, one step each.
    With ``settled`` a third array says which frames converged (their last step promised little)."""
    g = grip.target(trigger, frames)
    if grip.opts.mode == "paper":
        # the paper's reference: one forward-difference step per joint per frame, each frame
        # starting from the previous one (from open hands in batch), so the grip settles over frames
        cur = np.zeros((1,) + grip.t_rest.shape) if t0 is None else np.asarray(t0, dtype=np.float64)[None]
        t = np.empty((frames,) + grip.t_rest.shape)
        for f in range(frames):
            cur = fg.step_paper(grip.hands, g.take(slice(f, f + 1)), cur)
            t[f] = cur[0]
        out = (t, np.ones(frames, dtype=np.int64))
        return out + (np.zeros(frames, dtype=bool),) if settled else out
    if t0 is not None:
        start = np.broadcast_to(t0, (frames,) + grip.t_rest.shape)
    elif trigger is None:
        start = np.broadcast_to(grip.t_rest, (frames,) + grip.t_rest.shape)
    else:
        start = grip.from_table(trigger)
    out = fg.step_gauss_newton(grip.hands, g, start, iters=iters or grip.opts.iterations, settled=settled)
    return out


def to_basis(setup: SolverSetup, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Blender ``matrix_basis`` of the keyed bones: rotations (F, K, 4) in ``setup.out_bones`` order
    (the body's keyed bones, then the finger joints when the grip is solved) and the hips' location (F, 3). The armature object keeps its imported rotation and location, scaled by
    the calibration scale; the other bones keep an identity basis (they follow their parents)."""
    rig = setup.rig
    keyed = setup.keyed
    ro_c = rq.qconj(setup.out_rot)
    rl = setup.rest_local_rot
    D = pose.driven
    fin = setup.slot_fin
    par_slot, M = setup.basis_maps
    rel = rq.qmul(rq.qconj(D[:, par_slot]), D[:, : keyed.size])
    rot = (M @ rel[..., None])[..., 0]
    rot = rot * np.where(rot[..., :1] < 0, -1.0, 1.0)
    # the hips' location: its head relative to where its parent's pose puts its rest head
    h = setup.hips
    hl = setup.rest_local_pos
    a_h = rq.qrot(ro_c, pose.hips_pos - setup.out_loc) / setup.out_scale
    p = int(rig.parents[h])
    if p < 0:
        loc = rq.qrot(rq.qconj(rl[h]), a_h - hl[h])
    else:
        # ancestors of the hips stay at their reference pose: mp = o* D_p r_p l_p* places the
        # parent's rest frame, the hips' rest frame is mp l_h
        m_p, m_h, a_p = setup.hips_maps
        Dp = D[:, fin[p]]
        mp = (m_p @ Dp[..., None])[..., 0]
        Xr_h = (m_h @ Dp[..., None])[..., 0]
        loc = rq.qrot(rq.qconj(Xr_h), a_h - (a_p + rq.qrot(mp, hl[h] - hl[p])))
    if setup.grip is not None and pose.fingers is not None:
        rot = np.concatenate((rot, fg.basis_quats(setup.grip.hands, pose.fingers)), axis=1)
    return rot, loc


def residuals(setup: SolverSetup, pose: Pose) -> dict[str, np.ndarray]:
    """Distance (m, per frame) between each end effector and where its device puts it."""
    out = {}
    for k, role in enumerate(DEVICE_ROLES):
        j = setup.rig.idx(JOINT_OF[role])
        out[role] = np.linalg.norm(pose.pos[:, j] - pose.targets[:, k], axis=-1)
    return out
