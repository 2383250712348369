"""DeepMimic's clips that the joint measurements use are DeepMimic's own motion: the converted BVH,
read by the tool's BVH reader, puts every joint where DeepMimic's humanoid (its URDF offsets, its
frames) puts it; the run loops without a jump."""
from __future__ import annotations

import json

import numpy as np


def _deepmimic_joints(motion_text: str, urdf_text: str, converter) -> dict[str, np.ndarray]:
    """World positions (F, 3) in DeepMimic's axes (Y up), metres, of the original frames: the
    humanoid's forward kinematics straight from the two files."""
    from avatargo_addon.core import rotations as rq

    f = np.array(json.loads(motion_text)["Frames"])
    o = {k: v * 0.25 for k, v in converter._urdf_offsets(urdf_text).items()}  # DeepMimic's quarter scale

    def quat(c):
        return f[:, c : c + 4] / np.linalg.norm(f[:, c : c + 4], axis=-1, keepdims=True)

    def hinge(c):
        return rq.qfrom_axis_angle(np.array([0.0, 0.0, 1.0]), f[:, c])

    root, chest_w = f[:, 1:4], rq.qmul(quat(4), quat(8))
    out = {"Hips": root, "Spine": root + rq.qrot(quat(4), o["chest"])}
    out["Neck"] = out["Spine"] + rq.qrot(chest_w, o["neck"])
    for side, (hip, knee, shoulder) in {"right": (16, 20, 25), "left": (30, 34, 39)}.items():
        S = side.capitalize()
        hip_w = rq.qmul(quat(4), quat(hip))
        out[f"{S}UpLeg"] = root + rq.qrot(quat(4), o[f"{side}_hip"])
        out[f"{S}Leg"] = out[f"{S}UpLeg"] + rq.qrot(hip_w, o[f"{side}_knee"])
        out[f"{S}Foot"] = out[f"{S}Leg"] + rq.qrot(rq.qmul(hip_w, hinge(knee)), o[f"{side}_ankle"])
        sh_w = rq.qmul(chest_w, quat(shoulder))
        out[f"{S}Arm"] = out["Spine"] + rq.qrot(chest_w, o[f"{side}_shoulder"])
        out[f"{S}ForeArm"] = out[f"{S}Arm"] + rq.qrot(sh_w, o[f"{side}_elbow"])
        out[f"{S}Hand"] = out[f"{S}ForeArm"] + rq.qrot(rq.qmul(sh_w, hinge(shoulder + 4)), o[f"{side}_wrist"])
    return out


def _clip_joints(clip) -> np.ndarray:
    """(F, J, 3) the BVH clip's joints by the tool's BVH forward kinematics, metres, in the file's
    axes (DeepMimic's: the reader's turn into Blender's axes undone)."""
    from avatargo_addon.core.bvh import fk_world, local_rotations
    from avatargo_addon.core.conventions import C

    wp, _ = fk_world(clip, *local_rotations(clip), 0.01)
    return wp @ C  # C is a rotation: its transpose undoes it


def _clip_and_truth(name: str):
    from avatargo_addon.bench import deepmimic_clip, deepmimic_converter
    from avatargo_addon.core.bvh import read_bvh

    conv = deepmimic_converter()
    clip = read_bvh(deepmimic_clip(name))
    paths, urdf_path = conv.sources()
    with open(paths[name], encoding="utf-8") as fm, open(urdf_path, encoding="utf-8") as fu:
        truth = _deepmimic_joints(fm.read(), fu.read(), conv)
    return conv, clip, truth


def test_the_running_clip_is_deepmimics_motion_on_a_t_pose_skeleton():
    from avatargo_addon.core.bvh import rest_positions

    conv, clip, truth = _clip_and_truth("run")
    n = len(next(iter(truth.values()))) - 1  # frames in a cycle
    assert clip.n_frames == conv.CYCLES * n and abs(clip.frame_time - 1 / 30) < 1e-4
    wp = _clip_joints(clip)
    advance = truth["Hips"][n] - truth["Hips"][0]
    for name, x in truth.items():
        j = clip.names.index(name)
        for c in range(conv.CYCLES):  # every cycle starts on DeepMimic's first frame, moved on
            assert np.linalg.norm(wp[c * n, j] - (x[0] + c * advance)) < 1e-5, (name, c)
        # within the cycle, the seam's correction spreads the gap between the cycle's last frame and
        # its first (relative to the root) over the cycle: a joint moves at most about that far (its
        # parents' corrections add up along the chain: up to 1.38 times, at a foot)
        gap = np.linalg.norm((x[n] - truth["Hips"][n]) - (x[0] - truth["Hips"][0]))
        dev = np.linalg.norm(wp[:n, j] - x[:n], axis=-1).max()
        assert dev <= 1.5 * gap + 0.005, (name, dev, gap)

    # seamless: across each seam every joint moves (relative to the root) about as far as in the
    # steps just before and after it, as within a cycle
    step = np.linalg.norm(np.diff(wp - wp[:, :1], axis=0), axis=-1)  # (frames - 1, J)
    seam = np.arange(n - 1, len(step) - 1, n)
    assert (step[seam] <= 1.5 * np.maximum(step[seam - 1], step[seam + 1]) + 0.01).all()

    # the rest pose is a T-pose: each wrist level with and out from its shoulder, the legs straight down
    rest, _ = rest_positions(clip)
    for S, sign in (("Left", -1.0), ("Right", 1.0)):
        arm = rest[clip.names.index(f"{S}Hand")] - rest[clip.names.index(f"{S}Arm")]
        assert abs(arm[1]) < 1e-6 and sign * arm[2] > 40.0  # cm
        leg = rest[clip.names.index(f"{S}Foot")] - rest[clip.names.index(f"{S}UpLeg")]
        assert abs(leg[0]) < 1e-6 and abs(leg[2]) < 1e-6 and leg[1] < -70.0


def test_the_get_up_clip_is_deepmimics_motion_frame_for_frame():
    """A clip that does not loop is written once, as it is: every joint on every frame."""
    _, clip, truth = _clip_and_truth("getup_faceup")
    wp = _clip_joints(clip)
    assert clip.n_frames == len(truth["Hips"]) == 227
    for name, x in truth.items():
        assert np.linalg.norm(wp[:, clip.names.index(name)] - x, axis=-1).max() < 1e-5, name
    assert truth["Hips"][0, 1] < 0.3 < truth["Hips"][-1, 1] - 0.4  # from lying on the back to standing
