"""The synthesiser is a person, not the tool: its own T-pose, eye point and roles; a real walk-in.

Nothing here reads the tool's calibration of a log except to make the mannequin the performer walks
into, the way a user sees it (the report's ``mannequin``)."""
import ast
import json
import os
import re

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


@pytest.mark.parametrize("prefix", ["mixamorig:", "Skeleton1_"], ids=["a namespace", "a prefix every joint shares"])
def test_a_clip_whose_names_carry_a_namespace_or_a_prefix_is_the_same_performer(tmp_path, prefix):
    """Exporters put a namespace (Mixamo's) or a skeleton's name (a capture system's) before every
    joint's: the synthesiser finds its six joints under them and writes the same log, sample for
    sample, with the devices' truth naming the prefixed joints."""
    text = open(CMU_CLIP).read()
    (tmp_path / "p").mkdir()
    named = tmp_path / "p" / os.path.basename(CMU_CLIP)  # the same name: the log names its clip
    named.write_text(re.sub(r"\b(ROOT|JOINT) (\S+)", lambda m: f"{m.group(1)} {prefix}{m.group(2)}", text))
    logs = []
    for k, clip in enumerate((CMU_CLIP, str(named))):
        out = tmp_path / f"{k}.csv"
        r = run_cli("synth", clip, "-o", str(out), "--seconds", "3")
        assert r.returncode == 0, r.stderr
        logs.append(read_log(out))
    assert list(logs[0].devices) == list(logs[1].devices)
    for a, b in zip(logs[0].devices.values(), logs[1].devices.values()):
        assert a.role == b.role and np.array_equal(a.t, b.t) and np.array_equal(a.p, b.p) and np.array_equal(a.q, b.q)
    joints = sorted(joint for _, joint, _, _ in truth_offsets(logs[1]).values())
    assert joints == sorted(prefix + j for j in ("Head", "Hips", "LeftFoot", "LeftHand", "RightFoot", "RightHand"))


def _scaled_bvh(src: str, out: str, factor: float) -> str:
    """``src`` with every offset and the root's motion scaled by ``factor`` (a smaller or taller
    performer in the same unit)."""
    lines, motion = [], False
    for ln in open(src).read().splitlines():
        s = ln.strip()
        if s.startswith("OFFSET"):
            ln = ln[: ln.index("OFFSET")] + "OFFSET " + " ".join(f"{float(v) * factor:.6f}" for v in s.split()[1:])
        elif s.startswith("Frame Time"):
            motion = True
        elif motion and s:
            vals = s.split()
            ln = " ".join([f"{float(v) * factor:.6f}" for v in vals[:3]] + vals[3:])
        lines.append(ln)
    open(out, "w").write("\n".join(lines) + "\n")
    return out


def _eyes(stdout: str) -> float:
    return float(stdout.split("the performer's eyes at ", 1)[1].split(" m", 1)[0])


def test_a_childs_clip_keeps_its_size_and_unit_sets_it(tmp_path):
    """CMU's conversion in its own unit, the performer 0.7 times the size (a child, 1.1 m): its
    unit is still CMU's (its joint names say so), not the decimetre that would make it 1.9 m tall.
    ``--unit`` sets the unit; one that makes no person is refused with one line."""
    child = _scaled_bvh(CMU_CLIP, str(tmp_path / "child.bvh"), 0.7)
    runs = {}
    for name, clip, extra in (("adult", CMU_CLIP, []), ("child", child, []), ("child, unit", child, ["--unit", "cmu"])):
        r = run_cli("synth", clip, "-o", str(tmp_path / "log.csv"), "--seconds", "2", *extra)
        assert r.returncode == 0, r.stderr
        runs[name] = r.stdout
    assert "cmu (0.056444 m per file unit), guessed" in runs["child"]
    assert _eyes(runs["child"]) == pytest.approx(0.7 * _eyes(runs["adult"]), rel=0.02)
    assert _eyes(runs["child, unit"]) == _eyes(runs["child"]) and "guessed" not in runs["child, unit"]
    # a performer whose eyes the T-pose would refuse (a toddler's, 0.7 m) is refused here, not in a log
    # the tool then cannot take
    toddler = _scaled_bvh(CMU_CLIP, str(tmp_path / "toddler.bvh"), 0.5)
    cm = "the performer's eyes are 0.26 m high, not a standing person's (0.8-2.6 m)"
    for clip, unit, needle in ((CMU_CLIP, "cm", cm),
                               (toddler, "cmu", "the performer's eyes are 0.7"),
                               (CMU_CLIP, "parsec", "--unit parsec: give one of m, cm")):
        r = run_cli("synth", clip, "-o", str(tmp_path / "bad.csv"), "--unit", unit)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and needle in r.stderr, r.stderr
        assert not (tmp_path / "bad.csv").exists()


def test_the_truth_is_measured_in_the_unit_the_log_was_played_in(cmu_clip):
    """A clip played in a unit other than the guess: the joints it is measured against are those
    the synthesiser played (the log's ``unit`` line), not the guess's."""
    from avatargo_addon.core.synth import T_BLEND1, log_unit, performer_joints

    unit = 1.1 * guess_unit(cmu_clip)[1]
    log = synthesize(cmu_clip, unit=unit, max_seconds=2.0)
    assert log_unit(log, cmu_clip) == pytest.approx(unit, rel=1e-5)
    from avatargo_addon.core.conventions import vr_to_blender_pos

    t = np.linspace(T_BLEND1, log.t1 - 0.1, 20)
    hmd = next(d for d in log.devices.values() if d.cls == "hmd")
    at_eyes = vr_to_blender_pos(hmd.p[np.searchsorted(hmd.t, t)])
    head = performer_joints(log, cmu_clip, t)["Head"]
    del log.meta["unit"]  # measured in the guessed unit instead
    guessed = performer_joints(log, cmu_clip, t)["Head"]
    d, d_guess = (np.linalg.norm(at_eyes - h, axis=-1).mean() for h in (head, guessed))
    assert d < 0.12 and d_guess > d + 0.05, (d, d_guess)  # the HMD is at the eyes of that head
