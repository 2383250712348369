"""The synthesiser is a person, not the tool: its own T-pose, eye point and roles; a real walk-in.

Nothing here reads the tool's calibration of a log except to make the mannequin the performer walks
into, the way a user sees it (the report's ``mannequin``)."""
import ast
import json
import os

import numpy as np
import pytest
from conftest import CMU_CLIP, ROOT, run_cli

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.bvh import guess_unit, rig_from_bvh
from avatargo_addon.core.logio import read_log
from avatargo_addon.core.synth import (
    PERFECT,
    REALISTIC,
    T_PRESS1,
    T_PRESS2,
    T_WALK0,
    T_WALK1,
    Performer,
    synthesize,
    truth_joints,
    truth_offsets,
)
from avatargo_addon.core.walkin import walk_in_log

#: what the synthesiser must never use: the code it is used to test
TOOL_MODULES = {"calibration", "humanoid", "skeleton", "solve", "grip", "batch", "walkin", "live", "rings"}


def test_the_synthesiser_imports_none_of_the_code_it_tests():
    tree = ast.parse(open(os.path.join(ROOT, "avatargo_addon", "core", "synth.py")).read())
    used = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            used.add((node.module or "").split(".")[-1])
            used.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            used.update(a.name.split(".")[-1] for a in node.names)
    assert not used & TOOL_MODULES, used & TOOL_MODULES
    # and of fingers only the controllers' shapes (data), not the grip
    fingers = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and (n.module or "").endswith("fingers")]
    assert {a.name for f in fingers for a in f.names} <= {"CONTROLLERS", "DEFAULT_CONTROLLER", "ControllerModel"}


def test_the_performer_is_the_mocap_skeleton(cmu_clip):
    pf = Performer.of(cmu_clip)
    names = [cmu_clip.names[pf.joint[r]] for r in ("head", "waist", "left_hand", "right_foot")]
    assert names == ["Head", "Hips", "LeftHand", "RightFoot"]
    # standing on the floor, facing -Y like the clip's rest skeleton, eyes a little below the crown
    assert 0.06 < pf.tpose[pf.joint["left_foot"], 2] < 0.13
    assert pf.forward @ np.array([0.0, -1.0, 0.0]) > 0.95
    head = pf.tpose[pf.joint["head"]]
    assert 0.02 < pf.eye[2] - head[2] < 0.08 and 0.07 < (pf.eye - head) @ pf.forward < 0.1


@pytest.fixture(scope="module")
def passes(cmu_clip):
    """The performer's skeleton as the avatar, standing on the performer's floor (as a mesh would)."""
    rig = rig_from_bvh(cmu_clip, guess_unit(cmu_clip)[1])
    rig.map()
    pf = Performer.of(cmu_clip)
    rig.floor = float(rig.rest_pos[0, 2] - pf.tpose[0, 2])
    first = synthesize(cmu_clip, seed=7, max_seconds=3.0)
    perfect = walk_in_log(cmu_clip, rig, scale=1.0, misfit=PERFECT, seed=7, max_seconds=3.0)
    realistic = walk_in_log(cmu_clip, rig, misfit=REALISTIC, seed=7, max_seconds=3.0)
    return rig, first, perfect, realistic


def test_both_passes_share_the_t_pose_sample_for_sample(passes):
    _, first, perfect, _ = passes
    for dev in first.devices:
        a, b = first.devices[dev], perfect.devices[dev]
        before = a.t < T_WALK0
        assert np.array_equal(a.t, b.t) and np.array_equal(a.p[before], b.p[before])
        assert not np.allclose(a.p[~before], b.p[~before])  # and then the second one walks


def test_the_performer_walks_in_turns_round_and_stands_still_for_the_capture(passes):
    _, _, perfect, _ = passes
    hmd = perfect.by_class("hmd")[0].in_blender()
    walk = (hmd.t >= T_WALK0) & (hmd.t <= T_WALK1)
    path = np.linalg.norm(np.diff(hmd.p[walk, :2], axis=0), axis=1).sum()
    assert path > 1.2  # out and back in: metres, not a turn on the spot
    fwd = rq.qrot(hmd.q[walk], np.array([0.0, 1.0, 0.0]))
    turned = np.abs(np.diff(np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0])))).sum()
    assert turned > np.radians(300)
    still = (hmd.t > T_PRESS2 - 0.5) & (hmd.t < T_PRESS2 + 0.3)
    assert np.ptp(hmd.p[still], axis=0).max() < 1e-4
    ctrl = next(d for d in perfect.by_class("controller") if d.role == "right_hand")
    pressed = ctrl.t[np.flatnonzero(np.diff((ctrl.trigger > 0.5).astype(int)) == 1) + 1]
    assert np.allclose(pressed[:2], [T_PRESS1, T_PRESS2], atol=0.02)


def _at_capture(log, rig, scale):
    """The performer's true joints at the capture, and the mannequin the tool showed."""
    from avatargo_addon.core.batch import calibrate
    from avatargo_addon.core.calibration import shown_joints
    from avatargo_addon.core.skeleton import compute_tpose

    tp = compute_tpose(rig)
    cal = calibrate(log, rig, tp, scale=scale)
    shown = shown_joints(rig, tp, cal.placement)
    truth = truth_joints(log, np.array([T_PRESS2 - 0.05]))
    return {r: np.linalg.norm(truth[r][1][0] - shown[r]) for r in truth}


def test_a_perfect_walk_in_puts_every_joint_in_the_avatars(passes):
    rig, _, perfect, _ = passes
    err = _at_capture(perfect, rig, 1.0)
    assert max(err.values()) < 0.002, err


def test_a_realistic_walk_in_misses_by_centimetres(passes):
    rig, _, _, realistic = passes
    err = _at_capture(realistic, rig, None)
    assert 0.008 < np.mean(list(err.values())) < 0.06, err


def test_the_cli_walks_into_the_avatar_it_is_given(tmp_path):
    out = tmp_path / "log.csv"
    r = run_cli("synth", CMU_CLIP, "-o", str(out), "--seconds", "2", "--misfit", "perfect", "--scale", "1")
    assert r.returncode == 0, r.stderr
    assert "walked into cmu_01_01.bvh at scale 1" in r.stdout
    log = read_log(out)
    assert log.meta["walk_in"].startswith("into the avatar shown")
    rep = tmp_path / "r.json"
    r = run_cli("retarget", CMU_CLIP, str(out), "-o", str(tmp_path / "o.bvh"), "--scale", "1", "--report", str(rep),
                "-q")
    assert r.returncode == 0, r.stderr
    shown = json.load(open(rep))["mannequin"]
    assert set(shown) == {"head", "left_hand", "right_hand", "waist", "left_foot", "right_foot", "forward"}


def test_a_clip_with_smpl_names_is_a_performer_and_an_avatar(tmp_path):
    """Another skeleton's names, for the synthesiser (its own table) and for the tool's mapping
    (by name, not by structure): the devices sit on the wrists and ankles, and the retarget puts
    its effectors on them."""
    from helpers import smpl_named

    clip = smpl_named(CMU_CLIP, str(tmp_path / "smpl_names.bvh"))
    out = tmp_path / "log.csv"
    r = run_cli("synth", str(clip), "-o", str(out), "--seconds", "2", "--misfit", "perfect", "--scale", "1")
    assert r.returncode == 0, r.stderr
    joints = [joint for _, joint, _, _ in truth_offsets(read_log(out)).values()]
    assert sorted(joints) == ["Head", "L_Ankle", "L_Wrist", "Pelvis", "R_Ankle", "R_Wrist"], joints
    rep = tmp_path / "r.json"
    r = run_cli("retarget", str(clip), str(out), "-o", str(tmp_path / "o.bvh"), "--scale", "1", "--report", str(rep),
                "-q")
    assert r.returncode == 0, r.stderr
    report = json.load(open(rep))
    bones = report["mapping"]["bones"]
    assert (bones["left_shoulder"], bones["left_upper_arm"], bones["left_lower_arm"], bones["left_hand"]) == (
        "L_Collar", "L_Shoulder", "L_Elbow", "L_Wrist")
    assert (bones["right_upper_leg"], bones["right_lower_leg"], bones["right_foot"]) == ("R_Hip", "R_Knee", "R_Ankle")
    assert report["mapping"]["convention"] != "structure"
    for eff in ("left_wrist", "right_wrist", "left_ankle", "right_ankle"):
        assert report["residual_cm"][eff]["mean"] < 0.1, (eff, report["residual_cm"])
