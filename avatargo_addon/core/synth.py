"""Mocap clip -> realistic tracker log (no bpy): the test and demo data generator.

The performer first stands still in a T-pose and presses the trigger (roles, scale); then walks into
the avatar the tool shows (the tool's own placement rule, applied to an avatar of the performer's
proportions: a perfect walk-in), holds still and presses again (capture); then blends into the clip.
Devices are mounted with randomised, realistic offsets: a tracker on the lower back, trackers on top
of the feet, the HMD at the eyes (where SteamVR puts the head pose), controllers held in the palms.
The true mounting is written into the metadata (``truth.<device>``) for measuring only; the solver
never reads it. (With ``noise_mm`` the noise is added to the device poses, so joints recovered from
them and the mounting carry that noise too.)
"""
from __future__ import annotations

import numpy as np

from . import rotations as rq
from .bvh import BvhClip, fk_world, guess_unit, local_rotations, rest_positions
from .calibration import identify_roles
from .conventions import C, blender_to_vr_pos, blender_to_vr_quat, vr_to_blender_pos
from .devices import CLASS_OF, DEVICE_ROLES, JOINT_OF
from .fingers import CONTROLLERS, DEFAULT_CONTROLLER, grip_frame
from .logio import CONTROLLER_KEY, DeviceTrack, TrackerLog
from .sampling import sample_track
from .skeleton import UP, Rig, compute_tpose, fk

RATE = 90.0
T_PRESS1, T_WALK0, T_WALK1, T_PRESS2, T_BLEND0, T_BLEND1 = 1.5, 2.5, 4.0, 5.5, 6.5, 8.0


def rig_from_bvh(clip: BvhClip, unit: float, name: str = "bvh") -> Rig:
    """A :class:`Rig` for a BVH skeleton (bones along world axes at rest), Blender space, metres."""
    p, ends = rest_positions(clip)
    J = len(clip.names)
    heads = (p @ C.T) * unit
    tails = heads.copy()
    kids: dict[int, list[int]] = {}
    for j in range(J):
        if clip.parents[j] >= 0:
            kids.setdefault(int(clip.parents[j]), []).append(j)
    for j in range(J):
        if j in ends:
            tails[j] = (ends[j] @ C.T) * unit
        elif j in kids:
            tails[j] = heads[kids[j]].mean(axis=0)
        if np.linalg.norm(tails[j] - heads[j]) < 1e-6:
            tails[j] = heads[j] + np.array([0.0, 0.0, 0.01])
    rest = np.tile(np.eye(4), (J, 1, 1))
    rest[:, :3, 3] = heads
    return Rig(name=name, names=list(clip.names), parents=clip.parents, rest_local=rest, tails_local=tails,
               object_matrix=np.eye(4), floor=None)


def _mounts(
    rng: np.random.Generator, fwd: np.ndarray, right: np.ndarray, eye_off: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Device pose relative to its joint, in the T-pose body frame (world axes of the T-pose)."""
    U = rng.uniform

    def frame(forward: np.ndarray, up: np.ndarray) -> np.ndarray:
        # device axes: +Y forward, +Z up
        return rq.qfrommat(np.stack((np.cross(forward, up), forward, up), axis=-1))

    def jitter(q: np.ndarray, deg: float) -> np.ndarray:
        axis = rng.normal(size=3)
        return rq.qmul(rq.qfrom_axis_angle(axis, np.radians(U(-deg, deg))), q)

    m: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    # HMD: the head pose is the point between the eyes; worn with a little pitch and roll
    m["head"] = (eye_off.copy(), jitter(frame(fwd, UP), 6.0))
    ctrl = CONTROLLERS[DEFAULT_CONTROLLER]
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        hand_dir = sgn * right
        # the controller held in a natural power grip (see fingers.grip_frame) by a hand of typical
        # size, palm down in the T-pose: knuckles 9.5 cm from the wrist, the thumb side forward
        knuckles = U(0.09, 0.10) * hand_dir
        pos, q = grip_frame(fwd, hand_dir, -UP, knuckles, knuckles + 0.028 * fwd, ctrl)
        m[f"{side}_hand"] = (pos + rng.normal(0, 0.004, 3), jitter(q, 6.0))
        # foot tracker on the instep, looking along the foot
        pos = U(0.06, 0.12) * fwd + U(-0.015, 0.03) * UP + sgn * rng.normal(0, 0.008) * right
        m[f"{side}_foot"] = (pos, jitter(frame(fwd, UP), 8.0))
    # waist tracker on the lower back, facing backwards
    pos = -U(0.10, 0.14) * fwd + U(-0.05, 0.03) * UP + rng.normal(0, 0.008) * right
    m["waist"] = (pos, jitter(frame(-fwd, UP), 10.0))
    return m


def _serial(rng: np.random.Generator) -> str:
    return "LHR-" + "".join(rng.choice(list("0123456789ABCDEF"), 8))


def synthesize(
    clip: BvhClip,
    seed: int = 0,
    noise_mm: float = 0.0,
    rate: float = RATE,
    unit: float | None = None,
    max_seconds: float | None = None,
    min_seconds: float | None = None,
) -> TrackerLog:
    """Turn ``clip`` into a tracker log (see the module docstring).

    ``max_seconds`` cuts the clip; ``min_seconds`` plays it forwards and backwards until the motion
    lasts that long (for long benchmark logs from a short clip)."""
    rng = np.random.default_rng(seed)
    unit_name, unit_v = guess_unit(clip) if unit is None else ("given", unit)
    rig = rig_from_bvh(clip, unit_v, name="performer")
    rig.map()
    tp = compute_tpose(rig)
    J = len(clip.names)
    fwd, right = tp.forward, tp.right
    joints = {r: rig.idx(JOINT_OF[r]) for r in DEVICE_ROLES}
    mounts = _mounts(rng, fwd, right, tp.eye - tp.pos[joints["head"]])

    # clip joint world poses at its own rate; the T-pose is placed at the clip's first frame
    lq, rt = local_rotations(clip)
    wp, wq = fk_world(clip, lq, rt, unit_v)
    h = rig.idx("hips")
    f0 = rq.qrot(wq[0, h], fwd)  # BVH rest orientations are the identity
    f0[2] = 0.0
    f0 /= np.linalg.norm(f0)
    yaw0 = np.arctan2(fwd[0] * f0[1] - fwd[1] * f0[0], fwd @ f0)
    q_yaw0 = rq.qfrom_axis_angle(UP, np.array(yaw0))
    hips0 = wp[0, h]
    def place(x: np.ndarray) -> np.ndarray:
        return np.array([hips0[0], hips0[1], 0.0]) + rq.qrot(q_yaw0, x - np.array([*tp.pos[h][:2], tp.floor]))

    # T-pose world joints (at the first placement) and device poses
    tpos = place(tp.pos)
    trot = rq.qmul(q_yaw0, tp.rot)
    rest_rot = rig.rest_rot  # identity for BVH rigs

    def devices_at(jpos: np.ndarray, jrot: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """jpos (..., J, 3), jrot (..., J, 4): world joint poses -> device poses."""
        out = {}
        for r in DEVICE_ROLES:
            j = joints[r]
            mp, mq = mounts[r]
            # the mount is expressed in the T-pose body frame; carry it with the joint's delta from T-pose
            dq = rq.qmul(jrot[..., j, :], rq.qconj(tp.rot[j]))
            out[r] = (jpos[..., j, :] + rq.qrot(dq, mp), rq.qmul(dq, mq))
        return out

    dev_t = devices_at(tpos, trot)
    pts = {r: (CLASS_OF[r], dev_t[r][0], dev_t[r][1]) for r in DEVICE_ROLES}
    ident = identify_roles(pts)
    est = ident.forward
    true_f = rq.qrot(q_yaw0, fwd)
    delta = np.arctan2(true_f[0] * est[1] - true_f[1] * est[0], true_f @ est)
    # the walk-in: turn about the vertical through the eyes to face the avatar's (estimated) forward
    eye_w = dev_t["head"][0]
    pivot = np.array([eye_w[0], eye_w[1], 0.0])

    turn = rq.qfrom_axis_angle(UP, np.array(delta))

    def walk(x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose after the walk-in turn."""
        return pivot + rq.qrot(turn, x - pivot), rq.qmul(turn, q)

    tp_p, tp_r = walk(tpos, trot)

    dur_clip = (clip.n_frames - 1) * clip.frame_time
    if max_seconds is not None:
        dur_clip = min(dur_clip, max_seconds)
    dur_motion = max(dur_clip, min_seconds or 0.0)
    total = T_BLEND1 + dur_motion
    tracks: dict[str, DeviceTrack] = {}
    ids = {r: _serial(rng) for r in DEVICE_ROLES}
    for r in DEVICE_ROLES:
        phase = rng.uniform(0, 1.0 / rate)
        times = np.arange(phase, total, 1.0 / rate)
        jp = np.empty((times.size, J, 3))
        jr = np.empty((times.size, J, 4))
        # 1) still T-pose, 2) walk-in turn, 3) still, 4) blend into the clip, 5) the clip
        a_walk = np.clip((times - T_WALK0) / (T_WALK1 - T_WALK0), 0.0, 1.0)
        a_walk = 0.5 - 0.5 * np.cos(np.pi * a_walk)
        pre = times < T_BLEND0
        if pre.any():
            rr = rq.qfrom_axis_angle(UP, a_walk[pre] * delta)  # (n, 4)
            jp[pre] = pivot + rq.qrot(rr[:, None, :], tpos[None] - pivot)
            jr[pre] = rq.qmul(rr[:, None, :], trot[None])
        post = ~pre
        if post.any():
            tc = np.clip(times[post] - T_BLEND1, 0.0, dur_motion) % (2.0 * dur_clip)
            tc = np.where(tc > dur_clip, 2.0 * dur_clip - tc, tc)  # ping-pong past the clip's end
            fidx = tc / clip.frame_time
            i0 = np.clip(np.floor(fidx).astype(int), 0, clip.n_frames - 1)
            i1 = np.clip(i0 + 1, 0, clip.n_frames - 1)
            a = (fidx - i0)[:, None]
            # interpolate local rotations and root translation between mocap frames, then FK
            lq0, lq1 = lq[i0], lq[i1]
            lqi = rq.qslerp(lq0, lq1, np.broadcast_to(a, lq0.shape[:2]))
            rti = rt[i0] + a * (rt[i1] - rt[i0])
            cp, cr = fk_world(clip, lqi, rti, unit_v)
            cp, cr = walk(cp, cr)
            # blend from the walked-in T-pose to the clip's first frames
            b = np.clip((times[post] - T_BLEND0) / (T_BLEND1 - T_BLEND0), 0.0, 1.0)
            b = 0.5 - 0.5 * np.cos(np.pi * b)
            blend = b < 1.0
            if blend.any():
                bb = b[blend]
                cp_b = tp_p[None] + bb[:, None, None] * (cp[blend] - tp_p[None])
                cr_b = rq.qslerp(
                    np.broadcast_to(tp_r, cr[blend].shape), cr[blend], np.broadcast_to(bb[:, None], cr[blend].shape[:2])
                )
                # keep limbs rigid during the blend: positions from blended rotations via the hierarchy
                cp_b = _fk_from_world_rot(rig, cr_b, cp_b[:, rig.roots[0]], rest_rot)
                cp[blend], cr[blend] = cp_b, cr_b
            jp[post], jr[post] = cp, cr
        dp, dq = devices_at(jp, jr)[r]
        if noise_mm > 0:
            dp = dp + rng.normal(0.0, noise_mm * 1e-3, dp.shape)
            dq = rq.qnormalize(
                rq.qmul(
                    rq.qfrom_axis_angle(
                        rng.normal(size=(dq.shape[0], 3)), np.radians(rng.normal(0.0, noise_mm * 0.1, dq.shape[0]))
                    ),
                    dq,
                )
            )
        cls = CLASS_OF[r]
        trig = grip = None
        if cls == "controller":
            trig = np.zeros(times.size)
            grip = np.zeros(times.size)
            if r == "right_hand":
                for tpress in (T_PRESS1, T_PRESS2):
                    trig[(times >= tpress) & (times < tpress + 0.25)] = 1.0
            # during the motion the performer pulls the trigger now and then (the index follows)
            t_pull = T_BLEND1 + rng.uniform(1.0, 3.0)
            while t_pull < total - 1.0:
                length, depth = rng.uniform(0.4, 0.9), rng.uniform(0.6, 1.0)
                k = np.clip((times - t_pull) / length, 0.0, 1.0)
                trig = np.maximum(trig, depth * (0.5 - 0.5 * np.cos(2.0 * np.pi * k)) * ((k > 0) & (k < 1)))
                t_pull += length + rng.uniform(2.0, 5.0)
            trig = np.round(trig, 4)
        # float32-like precision, as SteamVR reports poses: micrometres, 1e-8 on quaternion components
        tracks[ids[r]] = DeviceTrack(
            id=ids[r],
            cls=cls,
            role=r if cls == "controller" else "",
            t=np.round(times, 6),
            p=np.round(blender_to_vr_pos(dp), 6),
            q=np.round(blender_to_vr_quat(rq.qnormalize(dq)), 8),
            valid=np.ones(times.size, dtype=bool),
            trigger=trig,
            grip=grip,
        )
    # tracks in a stable order: hmd, controllers, trackers
    order = sorted(tracks.values(), key=lambda d: ("hmd", "controller", "tracker").index(d.cls))
    meta = {
        "avatargo-log": "1",
        "source": f"synth from {clip.path.split('/')[-1] if clip.path else 'clip'} (CMU mocap data, mocap.cs.cmu.edu)",
        "rate_hz": f"{rate:g}",
        "seed": str(seed),
        "noise_mm": f"{noise_mm:g}",
        "unit": f"{unit_name} ({unit_v:g} m per file unit)",
        "presses": f"{T_PRESS1:g} {T_PRESS2:g}",
        # for measuring only: the clip's world joints are its forward kinematics turned by this
        # walk-in (about the vertical through x, y by the angle, radians), from T_BLEND1 on
        "truth_walk": f"{pivot[0]:.9g} {pivot[1]:.9g} {float(delta):.9g}",
        CONTROLLER_KEY: DEFAULT_CONTROLLER,
    }
    for r in DEVICE_ROLES:
        mp, mq = mounts[r]
        j = joints[r]
        # truth: the joint in the device's own frame (SteamVR device axes) for measuring accuracy
        # device = joint_T * (mp, mq) in the T-pose frame -> joint = device * inverse(mount)
        inv_q = rq.qconj(mq)
        off = rq.qrot(inv_q, -mp)
        rel_q = rq.qmul(inv_q, tp.rot[j])
        meta[f"truth.{ids[r]}"] = (
            f"role={r} joint={clip.names[j]} offset={' '.join(f'{v:.9g}' for v in blender_to_vr_pos(off))} "
            f"rotation={' '.join(f'{v:.9g}' for v in blender_to_vr_quat(rel_q))}"
        )
    return TrackerLog(meta=meta, devices={d.id: d for d in order}, path="<synth>")


def _fk_from_world_rot(rig: Rig, wrot: np.ndarray, root_pos: np.ndarray, rest_rot: np.ndarray) -> np.ndarray:
    """Joint positions for world joint orientations of a rig whose rest orientations are ``rest_rot``."""
    D = rq.qmul(wrot, rq.qconj(rest_rot))
    return fk(rig, rig.rest_pos, D, root_pos=root_pos[..., None, :])


def truth_offsets(log: TrackerLog) -> dict[str, tuple[str, str, np.ndarray, np.ndarray]]:
    """device id -> (role, joint name, offset (3,), rotation (4,)) from the synthesiser's metadata,
    in SteamVR device-local axes: the joint is at ``p + R offset`` with orientation ``R rotation``."""
    out = {}
    for k, v in log.meta.items():
        if not k.startswith("truth."):
            continue
        parts = {}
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


def performer_joints(log, clip: BvhClip, times: np.ndarray) -> dict[str, np.ndarray]:
    """The performer's own joints (the mocap skeleton, not the tool's) in world space at log
    ``times`` during the clip (from T_BLEND1, within the clip's length): the clip's forward
    kinematics, interpolated between frames as the synthesiser plays it, turned by the walk-in the
    synthesiser recorded (``truth_walk``). For measuring only."""
    px, py, delta = (float(v) for v in log.meta["truth_walk"].split())
    fidx = (times - T_BLEND1) / clip.frame_time
    i0 = np.clip(np.floor(fidx).astype(int), 0, clip.n_frames - 1)
    i1 = np.clip(i0 + 1, 0, clip.n_frames - 1)
    a = (fidx - i0)[:, None]
    lq, rt = local_rotations(clip)
    lqi = rq.qslerp(lq[i0], lq[i1], np.broadcast_to(a, lq[i0].shape[:2]))
    wp, _ = fk_world(clip, lqi, rt[i0] + a * (rt[i1] - rt[i0]), guess_unit(clip)[1])
    pivot = np.array([px, py, 0.0])
    turn = rq.qfrom_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(delta))
    wp = pivot + rq.qrot(turn, wp - pivot)
    return {n: wp[:, j] for j, n in enumerate(clip.names)}


#: the mocap joints whose errors the benchmark and the tests measure (CMU / MotionBuilder names)
MEASURED_JOINTS = {"elbows": ("LeftForeArm", "RightForeArm"), "knees": ("LeftLeg", "RightLeg"),
                   "shoulders": ("LeftArm", "RightArm"), "neck": ("Neck",), "wrists": ("LeftHand", "RightHand"),
                   "ankles": ("LeftFoot", "RightFoot"), "hips": ("Hips",), "head": ("Head",)}


def joint_errors_mm(log: TrackerLog, clip: BvhClip, names: list[str], pos: np.ndarray, times: np.ndarray) -> dict:
    """Per joint group (:data:`MEASURED_JOINTS`) the mean and max distance in mm between solved
    joints ``pos`` (F, B, 3) of a rig whose bones are ``names`` (the performer's own skeleton) and
    :func:`performer_joints` at ``times``, and the MPJPE over every joint the two share."""
    truth = performer_joints(log, clip, times)
    out: dict = {}
    for group, joints in MEASURED_JOINTS.items():
        e = np.concatenate([np.linalg.norm(pos[:, names.index(n)] - truth[n], axis=-1) for n in joints if n in names])
        out[group] = {"mean": float(e.mean() * 1000), "max": float(e.max() * 1000)}
    shared = [n for n in names if n in truth]
    per_joint = [np.linalg.norm(pos[:, names.index(n)] - truth[n], axis=-1).mean() for n in shared]
    out["mpjpe"] = float(np.mean(per_joint) * 1000)
    return out
