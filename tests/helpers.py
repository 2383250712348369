"""Measuring helpers: ground truth from the synthesiser's metadata, knee angles, long-legged rigs."""
from __future__ import annotations

import os
import re

import numpy as np

from avatargo_addon.core import synth
from avatargo_addon.core.bvh import BvhClip, fk_world, guess_unit, local_rotations
from avatargo_addon.core.synth import T_BLEND1


def truth_joints(log, times: np.ndarray) -> dict[str, np.ndarray]:
    """joint name -> true world positions (F, 3) at ``times`` (device pose + true mounting)."""
    return dict(synth.truth_joints(log, times).values())


def flexion_deg(hip: np.ndarray, knee: np.ndarray, ankle: np.ndarray) -> np.ndarray:
    a = knee - hip
    b = ankle - knee
    c = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def performer_knee_flexion(clip: BvhClip, times: np.ndarray, log_t0: float) -> np.ndarray:
    """The performer's knee flexion (F, 2) [left, right] at log times (the clip starts at T_BLEND1)."""
    idx = np.clip(np.round((times - T_BLEND1) / clip.frame_time).astype(int), 0, clip.n_frames - 1)
    lq, rt = local_rotations(clip, idx)
    wp, _ = fk_world(clip, lq, rt, guess_unit(clip)[1])
    n = {k: clip.names.index(k) for k in ("LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot")}
    return np.stack(
        [flexion_deg(wp[:, n[f"{s}UpLeg"]], wp[:, n[f"{s}Leg"]], wp[:, n[f"{s}Foot"]]) for s in ("Left", "Right")], 1
    )


def long_legged_bvh(src: str, dst: str, factor: float) -> None:
    """Copy a CMU BVH with thighs and shins ``factor`` times longer (the paper's Figure 2 avatar)."""
    out, joint = [], None
    for line in open(src):
        m = re.match(r"\s*(ROOT|JOINT)\s+(\S+)", line)
        if m:
            joint = m.group(2)
        if line.strip().startswith("OFFSET") and joint in ("LeftLeg", "LeftFoot", "RightLeg", "RightFoot"):
            vals = [float(v) * factor for v in line.split()[1:4]]
            indent = line[: len(line) - len(line.lstrip())]
            line = indent + "OFFSET " + " ".join(f"{v:.6f}" for v in vals) + "\n"
        if line.strip().startswith("End Site"):
            joint = None
        out.append(line)
    with open(dst, "w") as fh:
        fh.writelines(out)


def blend_fcurves(path: str) -> dict:
    """Open a .blend; (object, data path, index) -> F-curve, for every object's active action."""
    import bpy

    from avatargo_addon.blender.bake import channelbag_for

    bpy.ops.wm.open_mainfile(filepath=str(path))
    out = {}
    for ob in bpy.data.objects:
        ad = ob.animation_data
        if ad is not None and ad.action is not None:
            for fc in channelbag_for(ad.action, ad.action_slot).fcurves:
                out[ob.name, fc.data_path, fc.array_index] = fc
    return out



#: a mocap clip the tests name: a path from the repository's root, ``deepmimic:<name>`` for one of
#: DeepMimic's clips (fetched into .cache on first use, not committed: see sample_rigs/mocap/deepmimic.py),
#: or ``smpl:<path>`` for a clip under the joint names of SMPL's BVH exports (:data:`SMPL_NAMES`)
DEEPMIMIC = "deepmimic:"
SMPL = "smpl:"
#: CMU / MotionBuilder joint names -> those of SMPL's BVH exports (the wrist is L_Wrist; L_Hand and
#: L_Foot lie beyond the wrist and the ankle; L_Shoulder is the upper arm, L_Collar the clavicle)
SMPL_NAMES = {"Hips": "Pelvis", "LowerBack": "Spine1", "Spine": "Spine2", "Spine1": "Spine3",
              **{f"{S}{k}": f"{S[0]}_{v}" for S in ("Left", "Right") for k, v in (
                  ("UpLeg", "Hip"), ("Leg", "Knee"), ("Foot", "Ankle"), ("ToeBase", "Foot"), ("Shoulder", "Collar"),
                  ("Arm", "Shoulder"), ("ForeArm", "Elbow"), ("Hand", "Wrist"), ("FingerBase", "Hand"))}}


def smpl_named(src: str, dst: str) -> str:
    """Write the BVH clip ``src`` under SMPL's joint names to ``dst``; returns ``dst``."""
    text = open(src, encoding="utf-8").read()
    with open(dst, "w", encoding="utf-8") as fh:
        fh.write(re.sub(r"\b(ROOT|JOINT) (\w+)", lambda m: f"{m.group(1)} {SMPL_NAMES.get(m.group(2), m.group(2))}",
                        text))
    return dst


def mocap_path(where: str, tmp_dir: str | None = None) -> str:
    """The file of the clip named ``where`` (see :data:`DEEPMIMIC`, :data:`SMPL`: a renamed copy
    goes into ``tmp_dir``)."""
    if where.startswith(DEEPMIMIC):
        from avatargo_addon.bench import deepmimic_clip  # (it imports bpy)

        return deepmimic_clip(where[len(DEEPMIMIC) :])
    if where.startswith(SMPL):
        src = mocap_path(where[len(SMPL):])
        assert tmp_dir is not None, "an SMPL-named copy needs a directory"
        return smpl_named(src, os.path.join(tmp_dir, "smpl_" + os.path.basename(src)))
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), where)


def z_up_bvh(src: str, dst: str) -> None:
    """``src`` (a BVH clip written Y up) written Z up, as some exporters write them: every offset
    and position turned by (x, y, z) -> (x, -z, y), and each joint's turns about Z renamed turns
    about -Y, about Y turns about Z (the same motion). For rotation channels and a root with
    its three position channels in X Y Z order."""
    out, chans, motion = [], [], False
    for ln in open(src).read().splitlines():
        s = ln.strip()
        if motion and s and not s.startswith(("Frames", "Frame Time")):
            v, res, k = [float(x) for x in s.split()], [], 0
            while k < len(chans):
                if chans[k] == "Xposition":
                    res += [v[k], -v[k + 2], v[k + 1]]
                    k += 3
                    continue
                res.append(-v[k] if chans[k] == "Zrotation" else v[k])
                k += 1
            out.append(" ".join(f"{x:.6f}" for x in res))
            continue
        if s.startswith("OFFSET"):
            x, y, z = map(float, s.split()[1:])
            ln = ln[:ln.index("OFFSET")] + f"OFFSET {x:.6f} {-z:.6f} {y:.6f}"
        elif s.startswith("CHANNELS"):
            parts = s.split()
            chans += parts[2:]
            renamed = [{"Zrotation": "Yrotation", "Yrotation": "Zrotation"}.get(c, c) for c in parts[2:]]
            ln = ln[:ln.index("CHANNELS")] + " ".join(["CHANNELS", parts[1], *renamed])
        elif s == "MOTION":
            motion = True
        out.append(ln)
    with open(dst, "w") as fh:
        fh.write("\n".join(out) + "\n")


def under_reference_root(src: str, dst: str) -> None:
    """``src`` (a BVH clip) with a still ``Reference`` root above its own, as MotionBuilder's
    exports have it: the clip's root becomes a joint, its position channels moving it under the
    still root (three rotation channels, all zero)."""
    out, motion = [], False
    for ln in open(src).read().splitlines():
        s = ln.strip()
        if s.startswith("ROOT"):
            out += ["ROOT Reference", "{", "\tOFFSET 0.000000 0.000000 0.000000",
                    "\tCHANNELS 3 Zrotation Xrotation Yrotation", ln.replace("ROOT", "JOINT", 1)]
            continue
        if s == "MOTION":
            out.append("}")
            motion = True
        elif motion and s and not s.startswith(("Frames", "Frame Time")):
            ln = "0.000000 0.000000 0.000000 " + s
        out.append(ln)
    with open(dst, "w") as fh:
        fh.write("\n".join(out) + "\n")



def device_lost(src: str, dst: str, t0: float, t1: float, invalid: bool = False, device: str | None = None) -> str:
    """The tracker log ``src`` written to ``dst`` with one device lost from ``t0`` to ``t1`` (s):
    its rows left out, or with ``invalid`` kept and marked valid=0. The device is ``device``, else
    the lowest tracker at the start (a foot's). Returns the device's id."""
    from avatargo_addon.core.logio import read_log

    if device is None:
        trackers = [d for d in read_log(src).devices.values() if d.cls == "tracker"]
        device = min(trackers, key=lambda d: d.p[0, 1]).id
    lines = open(src, encoding="utf-8").read().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("t,"))
    valid = lines[k].split(",").index("valid")
    out = lines[:k + 1]
    for line in lines[k + 1:]:
        f = line.split(",")
        if f[1] == device and t0 <= float(f[0]) < t1:
            if not invalid:
                continue
            f[valid] = "0"
        out.append(",".join(f))
    with open(dst, "w", encoding="utf-8") as fh:
        fh.write("\n".join(out) + "\n")
    return device
