"""Mocap clip -> the tracker log of a person calibrating and moving (no bpy): test, demo and bench data.

**Independent of what it tests.** This module never calls the tool's mapping, calibration, solve or
grip code: it uses only the BVH reader and its forward kinematics, quaternion maths, the log format
and the tables of device roles and controller shapes. The performer is the mocap skeleton itself:

- its T-pose is the BVH rest pose (CMU and Biovision clips are authored in a T-pose), standing with
  its ankles as high as they are when it stands in the clip (the clip's floor is z = 0);
- the joints that carry the six devices come from the clip's joint names (:data:`ROLE_JOINTS`:
  MotionBuilder/CMU, Biovision, SMPL, Unreal, Bandai Namco, Biped, Daz and ASF names, also under a
  namespace or a prefix every joint shares); its right from its hips, its forward from its right;
- its eye point from its head (:data:`EYE_ALONG`);
- its devices are mounted with seeded, realistic offsets: the HMD at the eye point with a fit error
  (``hmd_fit_mm``), controllers held in a power grip, trackers on the lower back and the insteps.

**A person's timeline.** A T-pose and a trigger press (``T_PRESS1``); then (``T_WALK0`` ..
``T_WALK1``) the arms come down, the performer steps out, turns round to look at the avatar the
tool now shows, walks back into it and turns to face its way, puts feet, hips and head where the
avatar's are and raises its arms into the avatar's hands; it holds still and presses again (the
capture, ``T_PRESS2``); then it blends into the clip from where it now stands (``T_BLEND0`` ..
``T_BLEND1``) and plays it.

The avatar to walk into is an input, ``mannequin``: where the tool shows the avatar's joints (its
public result: the ``mannequin`` of a retarget report), so a log is made in two passes
(:mod:`.walkin`): the tool calibrates the first pass's T-pose, the second pass walks into what it
showed. The T-pose part of both passes is the same, sample for sample (separate random streams).
Without a mannequin the performer stays where it stood (the first pass). :class:`Misfit` says how
well it fits.

Ground truth, written into the metadata for measuring only (the solver never reads it):
``truth.<device>`` (the device's mounting on its joint) and ``truth_motion`` (where the clip was
placed in the world).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from . import rotations as rq
from .bvh import UNIT_CANDIDATES, BvhClip, fk_world, guess_unit, local_rotations, rest_positions
from .conventions import C_Q, C, blender_to_vr_pos, blender_to_vr_quat, vr_to_blender_pos
from .devices import CLASS_OF, DEVICE_ROLES
from .errors import RigError
from .fingers import CONTROLLERS, DEFAULT_CONTROLLER, ControllerModel
from .logio import CONTROLLER_KEY, DeviceTrack, TrackerLog
from .sampling import sample_track

RATE = 90.0
#: the timeline (seconds): T-pose press; walk-in; capture press; blend into the clip; the clip
T_PRESS1, T_WALK0, T_WALK1, T_PRESS2, T_BLEND0, T_BLEND1 = 1.5, 2.5, 5.5, 6.5, 7.5, 9.0
PRESS_S = 0.25  # how long the trigger stays down

#: the clip joints that carry the devices, by role: the first name the clip has (MotionBuilder/CMU,
#: Biovision, SMPL's BVH exports, Unreal's, Bandai Namco's dataset, 3ds Max Biped's, Daz's, ASF/AMC
#: conversions'), as written or without a namespace or a prefix every joint shares
#: (:func:`_role_names`). The upper arm and thigh are the wrist's and ankle's grandparents. (SMPL's
#: L_Hand and L_Foot lie beyond the wrist and ankle; ASF's lhand likewise, its lwrist is the wrist.)
ROLE_JOINTS = {
    "head": ("Head", "head"),
    "waist": ("Hips", "hips", "Pelvis", "pelvis", "hip", "root"),
    "left_hand": ("LeftHand", "LeftWrist", "L_Wrist", "left_wrist", "hand_l", "Hand_L", "L Hand", "lHand", "lwrist"),
    "right_hand": ("RightHand", "RightWrist", "R_Wrist", "right_wrist", "hand_r", "Hand_R", "R Hand", "rHand",
                   "rwrist"),
    "left_foot": ("LeftFoot", "LeftAnkle", "L_Ankle", "left_ankle", "foot_l", "Foot_L", "L Foot", "lFoot", "lfoot"),
    "right_foot": ("RightFoot", "RightAnkle", "R_Ankle", "right_ankle", "foot_r", "Foot_R", "R Foot", "rFoot",
                   "rfoot"),
}
#: what may end a prefix every joint's name shares (``Bip01 ``, ``Character1_``, ``Skeleton.``)
_PREFIX_ENDS = ("_", " ", ".", "|")


def _role_names(names: list[str]) -> list[list[str]]:
    """The clip's joint names as :data:`ROLE_JOINTS` may know them, in order of trust: as written;
    without a namespace (``mixamorig:Hips``); and without, besides, a prefix every joint but the
    root shares, cut at a separator (``Bip01 L Hand`` under a root ``Bip01``)."""
    bare = [n.rsplit(":", 1)[-1] for n in names]
    rest = bare[1:] or bare
    common = min(rest, key=len)
    for n in rest:  # the characters every name begins with
        while not n.startswith(common):
            common = common[:-1]
    cut = max((common.rfind(c) for c in _PREFIX_ENDS), default=-1) + 1
    short = [n[cut:] if n.startswith(common[:cut]) else n for n in bare] if cut else bare
    return [list(names), bare, short]

#: The eye point (SteamVR's head pose is the point between the eyes): level with the middle of the
#: head segment, from the head joint (the top of the neck, near the ear canal) to the crown (the
#: head's End Site), and EYE_FORWARD in front of the head's axis (eyes about 8-9 cm in front of the
#: ear canal: head length glabella-opisthocranion about 19-20 cm, ANSUR II, Gordon et al. 2014).
#: Without an End Site the crown is HEAD_TOP_M above the head joint. This is the synthesiser's own
#: convention, deliberately not the tool's estimate: the two differ by a few per cent, as a real
#: skeleton and a real person's eyes do.
EYE_ALONG, EYE_FORWARD, HEAD_TOP_M = 0.5, 0.085, 0.17
#: a foot tracker strapped on the instep has its centre at least this high above the floor (the
#: puck's half-height over the top of a foot); a skeleton with low ankles (DeepMimic's, 3-4 cm) has
#: its trackers raised to it
FOOT_TRACKER_MIN_Z = 0.05
#: the HMD's seeded fit error on the face (mm, per axis, standard deviation)
HMD_FIT_MM = 4.0


@dataclass(frozen=True)
class Misfit:
    """How well the performer fits the avatar at the capture: where it stands is off by a distance in
    ``position_m`` (uniform, random horizontal direction), its heading by an angle in ``angle_deg``
    (random sign), and each hand and foot by a distance in ``position_m`` (random direction)."""

    position_m: tuple[float, float] = (0.0, 0.0)
    angle_deg: tuple[float, float] = (0.0, 0.0)


PERFECT = Misfit()
#: a person who walks in with care: 1-2 cm and 1-3 degrees off
REALISTIC = Misfit((0.01, 0.02), (1.0, 3.0))
MISFITS = {"perfect": PERFECT, "realistic": REALISTIC}

_UP = np.array([0.0, 0.0, 1.0])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _to_file(q: np.ndarray) -> np.ndarray:
    """A rotation in Blender axes -> the same rotation in the clip's file axes (for local rotations)."""
    return rq.qmul(rq.qmul(rq.qconj(C_Q), q), C_Q)


def _yaw_q(a: np.ndarray) -> np.ndarray:
    return rq.qfrom_axis_angle(_UP, np.asarray(a, dtype=np.float64))


def _heading(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


@dataclass
class Performer:
    """The mocap skeleton as a person: its joints, T-pose, eye point and device joints."""

    clip: BvhClip
    unit: float
    unit_name: str
    joint: dict[str, int]  # role -> clip joint
    rt_tpose: np.ndarray  # (M, 3) the movers' translations in the standing T-pose (file units; see local_rotations)
    tpose: np.ndarray  # (J, 3) T-pose joint positions, Blender space, metres
    forward: np.ndarray
    right: np.ndarray
    eye: np.ndarray

    @classmethod
    def of(cls, clip: BvhClip, unit: float | None = None) -> Performer:
        unit_name, unit_v = guess_unit(clip) if unit is None else (
            next((n for n, v in UNIT_CANDIDATES if v == unit), "given"), float(unit))
        readings = [{role: next((known.index(n) for n in names if n in known), -1)
                     for role, names in ROLE_JOINTS.items()} for known in _role_names(clip.names)]
        # the first reading that names the most roles (every one, when any does)
        joint = max(readings, key=lambda found: sum(j >= 0 for j in found.values()))
        for role, j in joint.items():
            if j < 0:
                names = ROLE_JOINTS[role]
                raise RigError(f"{clip.path or 'clip'}: no joint named {' or '.join(names)} (the {role}'s)")
        par = clip.parents

        def grand(j: int) -> int:
            g = int(par[par[j]]) if par[j] >= 0 and par[par[j]] >= 0 else -1
            if g < 0:
                raise RigError(f"{clip.path or 'clip'}: joint {clip.names[j]} has no grandparent")
            return g

        for side in ("left", "right"):
            joint[f"{side}_upper_arm"] = grand(joint[f"{side}_hand"])
            joint[f"{side}_upper_leg"] = grand(joint[f"{side}_foot"])
        rest, ends = rest_positions(clip)
        rest = (rest @ C.T) * unit_v
        right = rest[joint["right_upper_leg"]] - rest[joint["left_upper_leg"]]
        right[2] = 0.0
        if np.linalg.norm(right) < 1e-6:
            raise RigError(f"{clip.path or 'clip'}: the hips have no width at rest")
        right = _unit(right)
        forward = np.cross(_UP, right)
        # stand the T-pose on the clip's floor with the ankles as high as when the clip stands
        lq, rt = local_rotations(clip)
        wp, _ = fk_world(clip, lq[:: max(1, clip.n_frames // 400)], rt[:: max(1, clip.n_frames // 400)], unit_v)
        feet = [joint["left_foot"], joint["right_foot"]]
        ankle_h = float(np.percentile(wp[:, feet, 2].min(axis=1), 10))
        lift = ankle_h - rest[feet, 2].min()
        rt_tpose = np.zeros((len(clip.movers), 3))
        rt_tpose[0, 1] = lift / unit_v  # the root's, file axes: Y up
        tpose = rest + np.array([0.0, 0.0, lift])
        h = joint["head"]
        top = (ends[h] @ C.T) * unit_v + np.array([0.0, 0.0, lift]) if h in ends else tpose[h] + HEAD_TOP_M * _UP
        eye = tpose[h] + EYE_ALONG * (top - tpose[h]) + EYE_FORWARD * forward
        return cls(clip, unit_v, unit_name, joint, rt_tpose, tpose, forward, right, eye)

    def pose(self, lq_file: np.ndarray, rt: np.ndarray, yaw: np.ndarray, txy: np.ndarray, dz: np.ndarray):
        """World joint positions (n, J, 3) and orientations (n, J, 4) of the clip's forward kinematics
        for local rotations (file axes) and root translations, turned by ``yaw`` about the vertical
        through the origin, then moved by ``(txy, dz)``."""
        wp, wq = fk_world(self.clip, lq_file, rt, self.unit)
        qy = _yaw_q(yaw)[:, None, :]
        shift = np.concatenate([txy, dz[:, None]], axis=1)[:, None, :]
        return rq.qrot(qy, wp) + shift, rq.qmul(qy, wq)


def _mounts(rng: np.random.Generator, pf: Performer, hmd_fit_mm: float,
            ctrl: ControllerModel) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each device's pose relative to its joint, in the T-pose (where every joint's orientation is
    the identity, so these are also the mounts in the joints' own frames)."""
    U = rng.uniform
    fwd, right = pf.forward, pf.right

    def frame(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
        # device axes (Blender device frame): +Y forward, +Z up
        return rq.qfrommat(np.stack((np.cross(forward, up), forward, up), axis=-1))

    def tilt(q: np.ndarray, deg: float) -> np.ndarray:
        return rq.qmul(rq.qfrom_axis_angle(rng.normal(size=3), np.radians(U(-deg, deg))), q)

    m: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    h = pf.joint["head"]
    fit = rng.normal(0.0, hmd_fit_mm * 1e-3, 3)
    m["head"] = (pf.eye - pf.tpose[h] + fit, tilt(frame(fwd, _UP), 5.0))
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        out = sgn * right  # wrist -> knuckles in the T-pose, palm down, thumb forward
        # A power grip: the handle runs across the palm from the index (its top) to the little
        # finger, its bottom a little towards the wrist, the buttons facing the wrist; it lies just
        # proximal of the knuckles (7.5-9 cm from the wrist joint: palm length 10-11 cm, ANSUR II),
        # its axis a radius plus the palm's depth below the hand's mid-plane; the middle finger,
        # about 2 cm below the trigger, is on the hand's mid-line.
        lean = np.radians(U(8.0, 22.0))
        axis_w = _unit(-np.cos(lean) * fwd - np.sin(lean) * out)
        to_wrist = _unit(-out - (-out @ axis_w) * axis_w)
        ax_d = ctrl.axis
        up_d = np.array([0.0, 0.0, 1.0])
        up_d = _unit(up_d - (up_d @ ax_d) * ax_d)
        src = np.stack((ax_d, up_d, np.cross(ax_d, up_d)), axis=-1)
        dst = np.stack((axis_w, to_wrist, np.cross(axis_w, to_wrist)), axis=-1)
        R = dst @ src.T
        c_dev = ctrl.a + (ctrl.trigger_along + U(0.015, 0.025)) * ax_d
        c_w = U(0.075, 0.09) * out - (ctrl.radius + U(0.012, 0.018)) * _UP + rng.normal(0, 0.002, 3)
        m[f"{side}_hand"] = (c_w - R @ c_dev, tilt(rq.qfrommat(R), 3.0))
        # foot tracker on the instep, looking along the foot
        pos = U(0.06, 0.12) * fwd + U(-0.015, 0.03) * _UP + sgn * rng.normal(0, 0.008) * right
        pos[2] = max(pos[2], FOOT_TRACKER_MIN_Z - pf.tpose[pf.joint[f"{side}_foot"]][2])  # on the foot, not the floor
        m[f"{side}_foot"] = (pos, tilt(frame(fwd, _UP), 8.0))
    # waist tracker on the lower back, facing backwards
    pos = -U(0.10, 0.14) * fwd + U(-0.05, 0.03) * _UP + rng.normal(0, 0.008) * right
    m["waist"] = (pos, tilt(frame(-fwd, _UP), 10.0))
    return m


@dataclass
class _Fit:
    """The performer inside the avatar at the capture: its placement and limb adjustments."""

    yaw: float
    txy: np.ndarray
    limbs: dict[int, np.ndarray]  # clip joint -> local rotation (file axes) at the capture


def _fit(pf: Performer, mannequin: dict[str, np.ndarray] | None, misfit: Misfit, rng: np.random.Generator) -> _Fit:
    """Where the performer stands, turned how, with which arm and leg rotations, to fit ``mannequin``
    (role -> the avatar's joint, world; ``forward``: the way it faces): it faces the avatar's way with
    its hips on the avatar's (a person turns and steps; it cannot change its height), then turns
    each arm at the shoulder towards the avatar's hand and each leg at the hip towards its ankle."""
    if mannequin is None:
        return _Fit(0.0, np.zeros(2), {})
    # face the way the avatar faces, hips on the avatar's hips
    yaw = float(_heading(np.asarray(mannequin["forward"], float)) - _heading(pf.forward))
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s], [s, c]])
    pc = pf.tpose[pf.joint["waist"], :2]
    txy = np.asarray(mannequin["waist"], float)[:2] - Rz @ pc
    lo, hi = misfit.position_m
    if hi > 0:
        d = rng.uniform(0, 2 * np.pi)
        txy = txy + rng.uniform(lo, hi) * np.array([np.cos(d), np.sin(d)])
    alo, ahi = misfit.angle_deg
    if ahi > 0:
        dyaw = np.radians(rng.uniform(alo, ahi)) * rng.choice([-1.0, 1.0])
        pivot = Rz @ pc + txy  # turning on the spot where its hips are
        yaw += float(dyaw)
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[c, -s], [s, c]])
        txy = pivot - Rz @ pc
    qy = _yaw_q(np.array(yaw))

    def world(x: np.ndarray) -> np.ndarray:
        return np.array([*(Rz @ x[:2] + txy), x[2]])

    limbs: dict[int, np.ndarray] = {}
    for side in ("left", "right"):
        for root, _end, role in (("upper_arm", "hand", f"{side}_hand"), ("upper_leg", "foot", f"{side}_foot")):
            j0, j1 = pf.joint[f"{side}_{root}"], pf.joint[role]
            s0, e0 = world(pf.tpose[j0]), world(pf.tpose[j1])
            target = np.asarray(mannequin[role], float).copy()
            if hi > 0:
                target = target + rng.uniform(lo, hi) * _unit(rng.normal(size=3))
            length = np.linalg.norm(e0 - s0)
            if root == "upper_leg":  # a foot stays on the floor: only where it is placed changes
                flat = target[:2] - s0[:2]
                reach = min(np.linalg.norm(flat), 0.95 * length)
                flat = flat / max(np.linalg.norm(flat), 1e-9) * reach
                target = np.array([*(s0[:2] + flat), s0[2] - np.sqrt(length**2 - reach**2)])
            R = rq.qbetween(e0 - s0, target - s0)  # world; the parents are at the T-pose (identity)
            limbs[j0] = _to_file(rq.qmul(rq.qconj(qy), rq.qmul(R, qy)))
    return _Fit(yaw, txy, limbs)


def _ease(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * x)


def _arms_down(pf: Performer) -> dict[int, np.ndarray]:
    """Local rotations (file axes) that lower both arms by the side (walking about)."""
    out = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        q = rq.qbetween(sgn * pf.right, _unit(-_UP + 0.15 * sgn * pf.right))
        out[pf.joint[f"{side}_upper_arm"]] = _to_file(q)
    return out


def _serial(rng: np.random.Generator) -> str:
    return "LHR-" + "".join(rng.choice(list("0123456789ABCDEF"), 8))


def _clip_frames(clip: BvhClip, lq: np.ndarray, rt: np.ndarray, tc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations and root translations at clip times ``tc``, interpolated between frames."""
    fidx = tc / clip.frame_time
    i0 = np.clip(np.floor(fidx).astype(int), 0, clip.n_frames - 1)
    i1 = np.clip(i0 + 1, 0, clip.n_frames - 1)
    a = np.clip(fidx - i0, 0.0, 1.0)[:, None]
    return rq.qslerp(lq[i0], lq[i1], np.broadcast_to(a, lq[i0].shape[:2])), rt[i0] + a[..., None] * (rt[i1] - rt[i0])


def synthesize(
    clip: BvhClip,
    seed: int = 0,
    noise_mm: float = 0.0,
    rate: float = RATE,
    unit: float | None = None,
    max_seconds: float | None = None,
    min_seconds: float | None = None,
    mannequin: dict[str, np.ndarray] | None = None,
    misfit: Misfit = PERFECT,
    hmd_fit_mm: float = HMD_FIT_MM,
    controller: str = DEFAULT_CONTROLLER,
) -> TrackerLog:
    """Turn ``clip`` into a tracker log (see the module docstring).

    ``max_seconds`` cuts the clip; ``min_seconds`` plays it forwards and backwards until the motion
    lasts that long (for long benchmark logs from a short clip). ``mannequin``: role -> world
    position (Blender space) of the avatar's joint for that role, as the tool shows it (and
    ``forward``, the way it faces). ``controller``: the model the performer holds (a name in the
    controllers' table)."""
    rng_body = np.random.default_rng([seed, 0])  # mounts, serials, phases: the same in both passes
    rng_fit = np.random.default_rng([seed, 1])
    pf = Performer.of(clip, unit)
    J = len(clip.names)
    mounts = _mounts(rng_body, pf, hmd_fit_mm, CONTROLLERS[controller])
    fit = _fit(pf, mannequin, misfit, rng_fit)
    lq_clip, rt_clip = local_rotations(clip)

    dur_clip = (clip.n_frames - 1) * clip.frame_time
    if max_seconds is not None:
        dur_clip = min(dur_clip, max_seconds)
    dur_motion = max(dur_clip, min_seconds or 0.0)
    total = T_BLEND1 + dur_motion

    # the fitted pose (the capture) and the clip's placement so that its first frame starts there
    ident = np.tile(rq.IDENTITY, (J, 1))
    lq_fit = ident.copy()
    for j, q in fit.limbs.items():
        lq_fit[j] = q
    hips = pf.joint["waist"]
    p0, q0 = pf.pose(lq_clip[:1], rt_clip[:1], np.zeros(1), np.zeros((1, 2)), np.zeros(1))
    h_clip = p0[0, hips]
    f_clip = rq.qrot(q0[0, hips], pf.forward)
    yaw_m = fit.yaw + float(_heading(pf.forward) - _heading(f_clip))
    c, s = np.cos(fit.yaw), np.sin(fit.yaw)
    h_fit = np.array([[c, -s], [s, c]]) @ pf.tpose[hips, :2] + fit.txy
    c, s = np.cos(yaw_m), np.sin(yaw_m)
    t_m = h_fit - np.array([[c, -s], [s, c]]) @ h_clip[:2]

    # the walk-in path: hips position and heading at key moments (step out, turn round, come back)
    walks = mannequin is not None
    hips_t = pf.tpose[hips, :2]
    out_spot = hips_t + 0.8 * pf.forward[:2]
    down = _arms_down(pf)

    def timeline(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = times.size
        lq = np.broadcast_to(ident, (n, J, 4)).copy()
        rt = np.broadcast_to(pf.rt_tpose, (n, *pf.rt_tpose.shape)).copy()
        yaw = np.zeros(n)
        spot = np.broadcast_to(hips_t, (n, 2)).copy()  # where the hips are (world xy)
        dz = np.zeros(n)
        walk = (times >= T_WALK0) & (times < T_BLEND0)
        if walks and walk.any():
            u = np.clip((times[walk] - T_WALK0) / (T_WALK1 - T_WALK0), 0.0, 1.0)
            a_out, a_back = _ease(u / 0.4), _ease((u - 0.55) / 0.4)
            spot[walk] = np.where((u < 0.55)[:, None], hips_t + a_out[:, None] * (out_spot - hips_t),
                                  out_spot + a_back[:, None] * (h_fit - out_spot))
            # a turn round on the way out, and round again on the way back, to face the avatar's way
            yaw[walk] = np.pi * a_out + (np.pi + np.angle(np.exp(1j * fit.yaw))) * a_back
            moving = (u < 0.4) | ((u > 0.55) & (u < 0.95))
            dz[walk] = np.where(moving, -0.012 * np.sin(2.0 * np.pi * 1.8 * (times[walk] - T_WALK0)) ** 2, 0.0)
            # arms: down while walking, then raised into the avatar's hands; legs set at the end
            a_down = _ease((u - 0.02) / 0.12) * (1.0 - _ease((u - 0.8) / 0.18))
            a_fit = _ease((u - 0.8) / 0.18)
            one = np.broadcast_to(rq.IDENTITY, (u.size, 4))
            for j in {*down, *fit.limbs}:
                q = rq.qslerp(one, np.broadcast_to(down[j], (u.size, 4)), a_down) if j in down else one
                if j in fit.limbs:
                    q = rq.qslerp(q, np.broadcast_to(fit.limbs[j], (u.size, 4)), a_fit)
                lq[walk, j] = q
        post = times >= T_BLEND0
        if post.any():
            tc = np.clip(times[post] - T_BLEND1, 0.0, dur_motion) % (2.0 * dur_clip)
            tc = np.where(tc > dur_clip, 2.0 * dur_clip - tc, tc)  # ping-pong past the clip's end
            lqc, rtc = _clip_frames(clip, lq_clip, rt_clip, tc)
            b = _ease((times[post] - T_BLEND0) / (T_BLEND1 - T_BLEND0))
            bb = b[:, None]
            lq_from = np.broadcast_to(lq_fit, lqc.shape)
            lq[post] = rq.qslerp(lq_from, lqc, np.broadcast_to(bb, lqc.shape[:2]))
            rt[post] = pf.rt_tpose + bb[..., None] * (rtc - pf.rt_tpose)
            dyaw = np.angle(np.exp(1j * (yaw_m - fit.yaw)))
            yaw[post] = fit.yaw + b * dyaw
            spot[post] = np.nan  # placed by the translation below
        # translation: the hips at ``spot`` for the T-pose and walk, blended into the clip's placement
        c, s = np.cos(yaw), np.sin(yaw)
        rot_h = np.stack([c * hips_t[0] - s * hips_t[1], s * hips_t[0] + c * hips_t[1]], axis=1)
        txy = spot - rot_h
        if post.any():
            b = _ease((times[post] - T_BLEND0) / (T_BLEND1 - T_BLEND0))
            c0, s0 = np.cos(fit.yaw), np.sin(fit.yaw)
            t_fit = h_fit - np.array([c0 * hips_t[0] - s0 * hips_t[1], s0 * hips_t[0] + c0 * hips_t[1]])
            txy[post] = t_fit + b[:, None] * (t_m - t_fit)
        return pf.pose(lq, rt, yaw, txy, dz)

    tracks: dict[str, DeviceTrack] = {}
    ids = {r: _serial(rng_body) for r in DEVICE_ROLES}
    phases = {r: rng_body.uniform(0, 1.0 / rate) for r in DEVICE_ROLES}
    for k, r in enumerate(DEVICE_ROLES):
        rng_dev = np.random.default_rng([seed, 2, k])
        times = np.arange(phases[r], total, 1.0 / rate)
        jp, jr = timeline(times)
        j = pf.joint[r]
        mp, mq = mounts[r]
        dp = jp[:, j] + rq.qrot(jr[:, j], mp)
        dq = rq.qmul(jr[:, j], mq)
        if noise_mm > 0:
            dp = dp + rng_dev.normal(0.0, noise_mm * 1e-3, dp.shape)
            turn = rq.qfrom_axis_angle(rng_dev.normal(size=(times.size, 3)),
                                       np.radians(rng_dev.normal(0.0, noise_mm * 0.1, times.size)))
            dq = rq.qnormalize(rq.qmul(turn, dq))
        cls = CLASS_OF[r]
        trig = grip = None
        if cls == "controller":
            trig = np.zeros(times.size)
            grip = np.zeros(times.size)
            if r == "right_hand":
                for tpress in (T_PRESS1, T_PRESS2):
                    trig[(times >= tpress) & (times < tpress + PRESS_S)] = 1.0
            # during the motion the performer pulls the trigger now and then (the index follows)
            t_pull = T_BLEND1 + rng_dev.uniform(1.0, 3.0)
            while t_pull < total - 1.0:
                length, depth = rng_dev.uniform(0.4, 0.9), rng_dev.uniform(0.6, 1.0)
                x = np.clip((times - t_pull) / length, 0.0, 1.0)
                trig = np.maximum(trig, depth * (0.5 - 0.5 * np.cos(2.0 * np.pi * x)) * ((x > 0) & (x < 1)))
                t_pull += length + rng_dev.uniform(2.0, 5.0)
            trig = np.round(trig, 4)
        # float32-like precision, as SteamVR reports poses: micrometres, 1e-8 on quaternion components
        tracks[ids[r]] = DeviceTrack(
            id=ids[r],
            cls=cls,
            role=r if cls == "controller" else "",
            t=np.round(times, 6),
            p=np.round(blender_to_vr_pos(dp), 6),
            q=np.round(blender_to_vr_quat(rq.qnormalize(rq.qcontinuous(dq))), 8),
            valid=np.ones(times.size, dtype=bool),
            trigger=trig,
            grip=grip,
        )
    order = sorted(tracks.values(), key=lambda d: ("hmd", "controller", "tracker").index(d.cls))
    meta = {
        "avatargo-log": "1",
        "source": f"synth from {clip.path.split('/')[-1] if clip.path else 'clip'} (mocap)",
        "rate_hz": f"{rate:g}",
        "seed": str(seed),
        "noise_mm": f"{noise_mm:g}",
        "unit": f"{pf.unit_name} ({pf.unit:g} m per file unit)",
        "presses": f"{T_PRESS1:g} {T_PRESS2:g}",
        "walk_in": (f"into the avatar shown, misfit {misfit.position_m[0]:g}-{misfit.position_m[1]:g} m, "
                    f"{misfit.angle_deg[0]:g}-{misfit.angle_deg[1]:g} deg") if walks else "none (stays in place)",
        # for measuring only: the clip's world joints are its forward kinematics turned by yaw
        # (radians, about the vertical through the origin) and moved by x, y, from T_BLEND1 on
        "truth_motion": f"{yaw_m:.12g} {t_m[0]:.12g} {t_m[1]:.12g}",
        CONTROLLER_KEY: controller,
    }
    for r in DEVICE_ROLES:
        mp, mq = mounts[r]
        # truth: the joint in the device's own frame (SteamVR device axes): joint = device * mount^-1
        inv_q = rq.qconj(mq)
        meta[f"truth.{ids[r]}"] = (
            f"role={r} joint={clip.names[pf.joint[r]]} "
            f"offset={' '.join(f'{v:.9g}' for v in blender_to_vr_pos(rq.qrot(inv_q, -mp)))} "
            f"rotation={' '.join(f'{v:.9g}' for v in blender_to_vr_quat(inv_q))}"
        )
    return TrackerLog(meta=meta, devices={d.id: d for d in order}, path="<synth>")


def truth_offsets(log: TrackerLog) -> dict[str, tuple[str, str, np.ndarray, np.ndarray]]:
    """device id -> (role, joint name, offset (3,), rotation (4,)) from the synthesiser's metadata,
    in SteamVR device-local axes: the joint is at ``p + R offset`` with orientation ``R rotation``
    (the joint's orientation relative to its T-pose, which is the identity in a BVH clip)."""
    out = {}
    for k, v in log.meta.items():
        if not k.startswith("truth."):
            continue
        parts: dict[str, list[str]] = {}
        cur = None
        for tok in v.split():
            if "=" in tok:
                cur, val = tok.split("=", 1)
                parts[cur] = [val]
            elif cur:
                parts[cur].append(tok)
        out[k[len("truth.") :]] = (
            parts["role"][0],
            parts["joint"][0],
            np.array(parts["offset"], float),
            np.array(parts["rotation"], float),
        )
    return out


def truth_joints(log: TrackerLog, times: np.ndarray) -> dict[str, tuple[str, np.ndarray]]:
    """role -> (joint name, true world positions (F, 3) at ``times``): each device's pose carried
    through its true mounting from the metadata. For measuring only."""
    out = {}
    for dev, (role, joint, off, _) in truth_offsets(log).items():
        p, q, _ = sample_track(log.devices[dev].in_blender(), times)
        out[role] = (joint, p + rq.qrot(q, vr_to_blender_pos(off)))
    return out


def log_unit(log: TrackerLog, clip: BvhClip) -> float:
    """Metres per file unit of ``clip`` as the synthesiser played it into ``log`` (its ``unit``
    line, "cmu (0.056444 m per file unit)"), else :func:`.bvh.guess_unit`'s."""
    m = re.search(r"\(([0-9.eE+-]+) m per file unit\)", str(log.meta.get("unit", "")))
    try:
        return float(m.group(1)) if m else guess_unit(clip)[1]
    except ValueError:
        return guess_unit(clip)[1]


def performer_joints(log: TrackerLog, clip: BvhClip, times: np.ndarray) -> dict[str, np.ndarray]:
    """The performer's own joints (the mocap skeleton, not the tool's) in world space at log
    ``times`` during the clip (from T_BLEND1, within the clip's length): the clip's forward
    kinematics, interpolated between frames as the synthesiser plays it, placed where the
    synthesiser recorded (``truth_motion``). For measuring only."""
    yaw, tx, ty = (float(v) for v in log.meta["truth_motion"].split())
    lq, rt = _clip_frames(clip, *local_rotations(clip), times - T_BLEND1)
    wp, _ = fk_world(clip, lq, rt, log_unit(log, clip))
    return {n: rq.qrot(_yaw_q(np.array(yaw)), wp[:, j]) + np.array([tx, ty, 0.0]) for j, n in enumerate(clip.names)}


#: the mocap joints whose errors the benchmark and the tests measure (CMU / MotionBuilder names,
#: Biovision names, then SMPL's)
MEASURED_JOINTS = {"elbows": ("LeftForeArm", "RightForeArm", "LeftElbow", "RightElbow", "L_Elbow", "R_Elbow"),
                   "knees": ("LeftLeg", "RightLeg", "LeftKnee", "RightKnee", "L_Knee", "R_Knee"),
                   "shoulders": ("LeftArm", "RightArm", "LeftShoulder", "RightShoulder", "L_Shoulder", "R_Shoulder"),
                   "neck": ("Neck",),
                   "wrists": ("LeftHand", "RightHand", "LeftWrist", "RightWrist", "L_Wrist", "R_Wrist"),
                   "ankles": ("LeftFoot", "RightFoot", "LeftAnkle", "RightAnkle", "L_Ankle", "R_Ankle"),
                   "hips": ("Hips", "Pelvis"), "head": ("Head",)}


def joint_errors_mm(log: TrackerLog, clip: BvhClip, names: list[str], pos: np.ndarray, times: np.ndarray) -> dict:
    """Per joint group (:data:`MEASURED_JOINTS`) the mean and max distance in mm between solved
    joints ``pos`` (F, B, 3) of a rig whose bones are ``names`` (the performer's own skeleton) and
    :func:`performer_joints` at ``times``, and the MPJPE over every joint the two share."""
    truth = performer_joints(log, clip, times)
    out: dict = {}
    for group, joints in MEASURED_JOINTS.items():
        have = [n for n in joints if n in names and n in truth]
        if not have:
            continue
        # Biovision's LeftShoulder is the upper arm; MotionBuilder's is the collar: measure by role
        if group == "shoulders" and "LeftArm" in names:
            have = [n for n in have if n in ("LeftArm", "RightArm")]
        e = np.concatenate([np.linalg.norm(pos[:, names.index(n)] - truth[n], axis=-1) for n in have])
        out[group] = {"mean": float(e.mean() * 1000), "max": float(e.max() * 1000)}
    shared = [n for n in names if n in truth]
    per_joint = [np.linalg.norm(pos[:, names.index(n)] - truth[n], axis=-1).mean() for n in shared]
    out["mpjpe"] = float(np.mean(per_joint) * 1000)
    return out


#: the performer's arm joints (shoulder, elbow, wrist) per side: CMU / MotionBuilder names, Biovision's, SMPL's
_ARM_JOINTS = ((("LeftArm", "LeftForeArm", "LeftHand"), ("RightArm", "RightForeArm", "RightHand")),
               (("LeftShoulder", "LeftElbow", "LeftWrist"), ("RightShoulder", "RightElbow", "RightWrist")),
               (("L_Shoulder", "L_Elbow", "L_Wrist"), ("R_Shoulder", "R_Elbow", "R_Wrist")))


def _swivel(shoulder: np.ndarray, elbow: np.ndarray, wrist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An arm's elbow offset from its shoulder-wrist line (F, 3) and the line's unit direction."""
    d = wrist - shoulder
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    o = elbow - shoulder
    return o - np.sum(o * d, axis=-1, keepdims=True) * d, d


def elbow_swivel(log: TrackerLog, clip: BvhClip, rig_pos: dict[str, np.ndarray], times: np.ndarray) -> dict:
    """Whether the avatar's elbows are on the performer's side, whatever the avatar's proportions:
    the angle (deg) between the avatar's elbow offset from its shoulder-wrist line and the
    performer's (the mocap skeleton's), over the frames where the performer's elbow is at least
    5 cm off that line (weighted by the offset: a straight arm has no swivel); and, over the frames
    where the performer's arm is straight (under 3 cm) but the avatar's is bent (over 4 cm, an arm
    longer than the person's), the share where the avatar's elbow points up (> 0.3 of its offset).
    ``rig_pos`` maps ``{side}_upper_arm``, ``{side}_lower_arm``, ``{side}_hand`` to the avatar's
    solved joints (F, 3). For measuring only."""
    truth = performer_joints(log, clip, times)
    names = next(n for n in _ARM_JOINTS if n[0][0] in truth)
    angs, weights, ups = [], [], []
    for side, (js, je, jw) in zip(("left", "right"), names):
        o_t, d_t = _swivel(truth[js], truth[je], truth[jw])
        o_a, _ = _swivel(rig_pos[f"{side}_upper_arm"], rig_pos[f"{side}_lower_arm"], rig_pos[f"{side}_hand"])
        o_p = o_a - np.sum(o_a * d_t, axis=-1, keepdims=True) * d_t  # in the plane square to the performer's line
        w = np.linalg.norm(o_t, axis=-1)
        c = np.sum(o_t * o_p, axis=-1) / np.maximum(w * np.linalg.norm(o_p, axis=-1), 1e-12)
        bent = w > 0.05
        angs.append(np.degrees(np.arccos(np.clip(c[bent], -1.0, 1.0))))
        weights.append(w[bent])
        straight = (w < 0.03) & (np.linalg.norm(o_a, axis=-1) > 0.04)
        ups.append(o_a[straight, 2] / np.linalg.norm(o_a[straight], axis=-1) > 0.3)
    ang, wt, up = np.concatenate(angs), np.concatenate(weights), np.concatenate(ups)
    return {"mean_deg": float(np.average(ang, weights=wt)) if ang.size else 0.0,
            "p90_deg": float(np.percentile(ang, 90)) if ang.size else 0.0,
            "straight_frames": int(up.size), "popped_up": float(up.mean()) if up.size else 0.0}
