"""The finger grip (paper 3.4): hands built from real rigs close onto the controller's capsule.

Contact and penetration are measured with the capsule SDF (finger thickness included) at the joints
the grip moves (middle and distal joints, fingertip), in millimetres.
"""
import json

import numpy as np
import pytest
from conftest import RIGS, run_cli

from avatargo_addon.core import fingers as fg
from avatargo_addon.core import rotations as rq
from avatargo_addon.core.skeleton import compute_tpose

FULL_HANDS = ("mixamo", "unreal", "default")
WAND = fg.CONTROLLERS["vive_wand"]


def _load(name: str, roll_deg: float = 0.0):
    """A sample rig as a Rig; with ``roll_deg`` every finger bone is re-rolled in edit mode first."""
    import bpy

    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    arm = rigio.import_rig(RIGS[name])
    if roll_deg:
        rig0 = rigio.rig_from_object(arm)
        rig0.map()
        finger_names = {rig0.names[b] for side in rig0.hmap.fingers.values() for ch in side.values() for b in ch}
        bpy.context.view_layer.objects.active = arm
        bpy.ops.object.mode_set(mode="EDIT")
        for eb in arm.data.edit_bones:
            if eb.name in finger_names:
                eb.roll += np.radians(roll_deg)
        bpy.ops.object.mode_set(mode="OBJECT")
    rig = rigio.rig_from_object(arm)
    rig.map()
    return rig, arm


@pytest.fixture(scope="module")
def hands_of():
    cache = {}

    def get(name):
        if name not in cache:
            rig, _ = _load(name)
            tp = compute_tpose(rig)
            cache[name] = (rig, fg.build_hands(rig, tp.pos, tp.rot))
        return cache[name]

    return get


def _perturbed_grips(hands, rng, n):
    """Controllers held at ``n`` orientations in each hand: the natural grip rolled about the handle
    by up to 20 deg, tilted by up to 8 deg and shifted by up to 3 mm."""
    p0, q0 = fg.grip_in_hands(hands, WAND)
    P, Q = [], []
    centre = WAND.a + WAND.trigger_along * WAND.axis
    for _ in range(n):
        roll = rq.qfrom_axis_angle(WAND.axis, np.radians(rng.uniform(-20, 20)))
        tilt = rq.qfrom_axis_angle(rng.normal(size=3), np.radians(rng.uniform(-8, 8)))
        dq = rq.qmul(tilt, roll)  # in the device frame, about the handle point level with the index
        q = rq.qmul(q0, dq)
        p = p0 + rq.qrot(q0, centre) - rq.qrot(q, centre) + rng.uniform(-0.003, 0.003, p0.shape)
        P.append(p)
        Q.append(q)
    return np.array(P), np.array(Q)


@pytest.mark.parametrize("name", FULL_HANDS)
def test_both_hands_hold_the_controller_at_several_orientations(hands_of, name):
    _, hands = hands_of(name)
    assert hands.sides == ("left", "right") and hands.joint_bones.size == 30
    P, Q = _perturbed_grips(hands, np.random.default_rng(7), 12)
    g = fg.grip_target(hands, WAND, P, Q)
    res = fg.solve_grip(hands, g)  # from open hands
    d = fg.point_sdf(hands, g, res.t)[:, hands.live]  # (frames, moved joints of both hands)
    for k in range(len(P)):
        assert np.mean(np.abs(d[k])) * 1000 <= 2.0, (name, k, np.round(d[k] * 1000, 2))
        assert -d[k].min() * 1000 <= 1.0, (name, k, np.round(d[k] * 1000, 2))
    # the whole hand is used: every joint of the four fingers ends on the handle, not just on average
    four = fg.point_sdf(hands, g, res.t)[:, hands.live & (hands.kind > 0)[:, None]]
    assert np.abs(four).max() * 1000 < 5.0, np.abs(four).max() * 1000


@pytest.mark.parametrize("name", FULL_HANDS)
def test_fingers_close_towards_the_palm_and_limits_hold(hands_of, name):
    _, hands = hands_of(name)
    p, q = fg.grip_in_hands(hands, WAND)
    t = fg.solve_grip(hands, fg.grip_target(hands, WAND, p[None], q[None])).t
    assert np.all((t >= 0.0) & (t <= 1.0))
    ang = np.degrees(fg.angles(hands, t[0]))
    four = hands.kind > 0
    lo, hi = np.degrees(hands.theta_lo), np.degrees(hands.theta_lo + hands.theta_range)
    assert np.all(ang >= lo - 1e-9) and np.all(ang <= hi + 1e-9)
    assert np.all(hi[four][hands.live[four]] <= fg.CURL_DEG + 1e-9) and np.all(lo[four] == 0.0)
    # the four fingers flex (never backwards) and their tips move towards the palm's side
    assert np.all(ang[four][hands.live[four]] >= 0.0)
    assert np.mean(ang[four][hands.live[four]]) > 10.0
    open_tip = fg.finger_points(hands, np.zeros_like(t[0]))[:, 2]
    closed_tip = fg.finger_points(hands, t[0])[:, 2]
    n = hands.palm_normal[hands.finger_hand]
    gain = np.sum((closed_tip - open_tip) * n, axis=-1)
    assert np.all(gain[four & hands.present] > 0.01), gain
    # limits: a controller behind the back of the hand would need the fingers bent backwards; they
    # stay straight at their limit instead
    behind = fg.grip_target(hands, WAND, p[None] - 0.09 * hands.palm_normal[None], q[None])
    tb = fg.solve_grip(hands, behind, iters=20).t[0]
    assert np.all((tb >= 0.0) & (tb <= 1.0))
    assert np.all(np.degrees(fg.angles(hands, tb))[four] >= 0.0)
    assert np.mean(tb[four]) < np.mean(t[0][four])


def test_a_different_bone_roll_gives_the_same_grip_in_blender():
    """Re-rolling every finger bone by 90 deg changes every local axis; the grip must not change:
    the axes come from the hand's geometry. Checked on Blender's own evaluation of the pose."""
    import bpy

    results = []
    for roll in (0.0, 90.0):
        rig, arm = _load("mixamo", roll)
        hands = fg.build_hands(rig, rig.rest_pos, rig.rest_rot)  # rest pose: Blender can check it directly
        p, q = fg.grip_in_hands(hands, WAND)
        t = fg.solve_grip(hands, fg.grip_target(hands, WAND, p[None], q[None])).t[0]
        quats = fg.basis_quats(hands, t)
        for b, qb in zip(hands.joint_bones, quats, strict=True):
            pb = arm.pose.bones[rig.names[b]]
            pb.rotation_mode = "QUATERNION"
            pb.rotation_quaternion = qb
        bpy.context.view_layer.update()
        mw = np.array(arm.matrix_world)
        heads = {}
        for f in range(hands.n):
            for j in range(fg.NJ):
                b = hands.bones[f, j]
                if b >= 0:
                    heads[(f, j)] = (mw @ np.append(np.array(arm.pose.bones[rig.names[b]].head), 1.0))[:3]
        # our own forward kinematics, in world space, for the joints Blender evaluated
        pts = fg.finger_points(hands, t)
        ours = {}
        for h, hb in enumerate(hands.hand_bones):
            for f in np.nonzero(hands.finger_hand == h)[0]:
                for j in range(1, fg.NJ):
                    if hands.bones[f, j] >= 0:
                        ours[(f, j)] = rig.rest_pos[hb] + rq.qrot(rig.rest_rot[hb], pts[f, j - 1])
        err = max(np.linalg.norm(heads[k] - ours[k]) for k in ours)
        assert err < 1e-4, err  # Blender's evaluation of the baked rotations is our geometry
        # and on Blender's evaluation, every distal joint of the four fingers moved palm-wards
        for f in np.nonzero(hands.kind > 0)[0]:
            b = hands.bones[f, 2]
            h = hands.finger_hand[f]
            n_world = rq.qrot(rig.rest_rot[hands.hand_bones[h]], hands.palm_normal[h])
            assert (heads[(f, 2)] - rig.rest_pos[b]) @ n_world > 0.005, (roll, rig.names[b])
        results.append((t, np.array([heads[k] for k in sorted(heads)])))
    (t0, h0), (t1, h1) = results
    assert np.abs(t0 - t1).max() < 1e-6
    assert np.linalg.norm(h0 - h1, axis=-1).max() < 1e-4


def test_the_index_follows_the_trigger(hands_of):
    _, hands = hands_of("mixamo")
    p, q = fg.grip_in_hands(hands, WAND)
    levels = np.linspace(0.0, 1.0, 6)
    F = levels.size
    g = fg.grip_target(hands, WAND, np.broadcast_to(p, (F,) + p.shape), np.broadcast_to(q, (F,) + q.shape),
                       np.repeat(levels[:, None], 2, axis=1))
    t = fg.solve_grip(hands, g, iters=20).t
    index = hands.kind == 1
    ang = np.degrees(fg.angles(hands, t))[:, index].sum(axis=-1)  # (F, 2 hands) total index flexion
    assert np.all(np.diff(ang, axis=0) > 0.5), ang  # curls onto the handle as the trigger is pressed
    tip = fg.point_sdf(hands, g, t)[:, index, 2] * 1000  # fingertip off the handle, mm
    assert np.all(tip[0] > 0.6 * WAND.trigger_travel * 1000) and np.all(np.abs(tip[-1]) < 1.5)
    # the other fingers do not care
    others = (hands.kind > 1)
    assert np.abs(t[:, others] - t[0, others]).max() < 0.02


def test_gauss_newton_reaches_a_lower_cost_than_the_papers_descent_in_fewer_ticks(hands_of):
    _, hands = hands_of("unreal")
    p, q = fg.grip_in_hands(hands, WAND)
    g = fg.grip_target(hands, WAND, p[None], q[None])
    t_open = np.zeros((1, hands.n, fg.NJ))
    c_open = fg.paper_cost(hands, g, t_open).sum()
    t_paper = t_open
    for _ in range(60):  # 60 ticks of the paper's one step per joint per frame
        t_paper = fg.step_paper(hands, g, t_paper)
    c_paper = fg.paper_cost(hands, g, t_paper).sum()
    t_gn, steps, _ = fg.step_gauss_newton(hands, g, t_open, iters=10)
    c_gn = fg.paper_cost(hands, g, t_gn).sum()
    assert c_paper < 0.7 * c_open  # the reference does descend ...
    assert c_gn < c_paper and steps[0] <= 10  # ... but ten steps of ours end lower than sixty of it


def test_the_solve_is_deterministic(hands_of):
    _, hands = hands_of("default")
    P, Q = _perturbed_grips(hands, np.random.default_rng(1), 5)
    a = fg.solve_grip(hands, fg.grip_target(hands, WAND, P, Q)).t
    b = fg.solve_grip(hands, fg.grip_target(hands, WAND, P, Q)).t
    assert np.array_equal(a, b)


def test_controller_models_and_names():
    assert fg.controller_for(None) is WAND
    assert fg.controller_for("Valve Index").name == "index" and fg.controller_for("quest").name == "quest_touch"
    with pytest.raises(KeyError):
        fg.controller_for("wiimote")
    for c in fg.CONTROLLERS.values():
        # handles run backwards (-Y, Blender device axes) from near the tracking head, in the mid-plane
        assert c.axis[1] < -0.95 and abs(c.a[0]) < 1e-12 and abs(c.b[0]) < 1e-12
        assert 0.08 < np.linalg.norm(c.b - c.a) < 0.16 and 0.015 <= c.radius <= 0.025


@pytest.fixture(scope="module")
def retargeted(tmp_path_factory, cmu_log_path):
    d = tmp_path_factory.mktemp("fingers")
    out, rep = d / "out.blend", d / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(out), "--report", str(rep))
    assert r.returncode == 0, r.stderr
    return out, json.load(open(rep)), r


def test_retarget_solves_both_hands_and_reports_them(retargeted):
    _, rep, r = retargeted
    fr = rep["fingers"]
    assert fr["solved"] and fr["controller"] == "vive_wand" and fr["trigger"] and fr["joints"] == 30
    for side in ("left", "right"):
        h = fr["hands"][side]
        assert h["mean_abs_sdf_mm"] <= 2.0 and h["max_penetration_mm"] <= 1.0, h
        assert 0.0 < h["jitter_deg"] < 0.5 and 1 <= h["iterations_max"] <= 4
    assert "fingers: left mean |SDF|" in r.stdout


def test_the_baked_fingers_hold_the_controller_in_blender(retargeted):
    """Blender's evaluation of the saved .blend: the finger joints are on the capsule that the
    file records for each hand, at frames all through the clip."""
    import bpy

    out, rep, _ = retargeted
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    grip = json.loads(arm["avatargo_grip"])
    ctrl = fg.controller_for(grip["controller"])
    mapping = rep["mapping"]["bones"]
    action = arm.animation_data.action
    assert action is not None
    scene = bpy.context.scene
    held = {o["avatargo_held"]: o for o in bpy.data.objects if o.get("avatargo_held")}
    assert sorted(held) == ["left", "right"]  # the held controllers are in the file, on the hands
    d_all = []
    for frame in range(1, rep["frames"] + 1, 25):
        scene.frame_set(frame)
        mw = np.array(arm.matrix_world)
        for side, h in grip["hands"].items():
            m = mw @ np.array(arm.pose.bones[h["bone"]].matrix)
            rot = m[:3, :3] / np.linalg.norm(m[:3, 0])
            dev_p = m[:3, 3] + rot @ np.array(h["position"])
            dev_r = rot @ rq.qtomat(np.array(h["rotation"]))
            hm = np.array(held[side].matrix_world)
            assert np.linalg.norm(hm[:3, 3] - dev_p) < 1e-5 and np.abs(hm[:3, :3] - dev_r).max() < 1e-5
            a, b = dev_p + dev_r @ ctrl.a, dev_p + dev_r @ ctrl.b
            prefix = "mixamorig:" + side.capitalize() + "Hand"
            for finger in ("Index", "Middle", "Ring", "Pinky"):
                for j in (2, 3):  # the middle and distal joints' heads
                    pb = arm.pose.bones[f"{prefix}{finger}{j}"]
                    p = (mw @ np.append(np.array(pb.head), 1.0))[:3]
                    d_all.append(fg.capsule_sdf(p, a, b, ctrl.radius + fg.THICKNESS)[0])
    d_all = np.array(d_all) * 1000
    assert mapping["left_hand"].endswith("LeftHand")
    # index joints rest on a released trigger part of the time, so allow their lift on average
    assert np.mean(np.abs(d_all)) < 3.0 and d_all.min() > -1.0, (np.mean(np.abs(d_all)), d_all.min())
    # finger rotations are keyed
    from avatargo_addon.blender.bake import channelbag_for

    paths = {fc.data_path for fc in channelbag_for(action, arm.animation_data.action_slot).fcurves}
    assert 'pose.bones["mixamorig:RightHandIndex2"].rotation_quaternion' in paths


def test_no_fingers_flag_and_bad_controller_names(tmp_path, cmu_log_path, cmu_clip, performer_avatar):
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "out.blend"), "--report", str(rep),
                "--no-fingers")
    assert r.returncode == 0, r.stderr
    fr = json.load(open(rep))["fingers"]
    assert fr == {"solved": False, "reason": "--no-fingers"}
    assert "fingers: not solved (--no-fingers)" in r.stdout
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "bad.blend"), "--controller", "wiimote")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("avatargo: error: --controller: unknown "
                                                                               "controller model 'wiimote'")
    assert not (tmp_path / "bad.blend").exists() and "Traceback" not in r.stderr
    # a log naming an unknown controller in its metadata
    text = open(cmu_log_path).read().replace("# controller_model: vive_wand", "# controller_model: joycon")
    log = tmp_path / "joycon.csv"
    log.write_text(text)
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(tmp_path / "j.blend"))
    assert r.returncode == 2 and "metadata 'controller_model': unknown controller model 'joycon'" in r.stderr
    # another model from the table: a performer holding Index controllers
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.walkin import walk_in_log

    index_log = tmp_path / "index.csv"
    write_log(index_log, walk_in_log(cmu_clip, performer_avatar[1], scale=1.0, seed=3, max_seconds=4.0,
                                     controller="index"))
    r = run_cli("retarget", RIGS["unreal"], str(index_log), "-o", str(tmp_path / "i.blend"), "--report", str(rep),
                "--controller", "index")
    assert r.returncode == 0, r.stderr
    fr = json.load(open(rep))["fingers"]
    assert fr["controller"] == "index"
    assert all(h["max_penetration_mm"] <= 1.0 for h in fr["hands"].values()), fr


def test_rigs_without_usable_fingers_are_reported_not_failed(tmp_path, cmu_log_path):
    import bpy

    from avatargo_addon.blender import rigio

    rigio.reset_scene()
    arm = rigio.import_rig(RIGS["mixamo"])
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for eb in list(arm.data.edit_bones):
        if any(k in eb.name for k in ("Thumb", "Index", "Middle", "Ring", "Pinky")):
            arm.data.edit_bones.remove(eb)
    bpy.ops.object.mode_set(mode="OBJECT")
    path = tmp_path / "no_fingers.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", str(path), cmu_log_path, "-o", str(tmp_path / "out.blend"), "--report", str(rep))
    assert r.returncode == 0, r.stderr
    assert json.load(open(rep))["fingers"] == {"solved": False, "reason": "the rig has no usable finger bones"}
    assert "fingers: the rig has no usable finger bones" in r.stderr
    # the mitten-handed CMU rig (one finger and a thumb per hand) is solved, with notes
    r = run_cli("retarget", RIGS["cmu"], cmu_log_path, "-o", str(tmp_path / "cmu.blend"), "--report", str(rep))
    fr = json.load(open(rep))["fingers"]
    assert r.returncode == 0 and fr["solved"] and any("no middle, ring, little" in n for n in fr["notes"])


def test_live_ticks_follow_the_trigger_like_the_batch_solve(tmp_path, cmu_log_path):
    """The live path (one tick per frame through a GripState: the table by default, or one descent
    step per tick) against the batch solve of the same frames, on a log whose triggers move."""
    from dataclasses import replace

    from avatargo_addon.blender import retarget
    from avatargo_addon.core.batch import Options, sample_triggers
    from avatargo_addon.core.grip import live_fingers, solve_fingers
    from avatargo_addon.core.logio import read_log

    res = retarget.run(RIGS["mixamo"], cmu_log_path, None, Options(quiet=True, fps=90))
    grip = res.setup.grip
    trig = sample_triggers(read_log(cmu_log_path), res.setup.calib, res.times)
    assert trig is not None and np.ptp(trig[:, 2]) > 0.5  # the synthesised performer pulls the trigger
    batch, _, _ = solve_fingers(grip, len(res.times), trig)
    p_batch = fg.finger_points(grip.hands, batch)
    for live in ("table", "descent"):
        g_live = replace(grip, opts=replace(grip.opts, live=live))
        state = g_live.initial_state()
        out = np.array([live_fingers(g_live, trig[k : k + 1], state)[0][0] for k in range(len(res.times))])
        err = np.linalg.norm(fg.finger_points(grip.hands, out) - p_batch, axis=-1) * 1000
        # the table is the converged grip to a twentieth of a millimetre; one descent step per tick
        # lags a moving trigger by a little (and starts from the held grip)
        if live == "table":
            assert err.max() < 0.1, err.max()
        else:
            assert err.mean() < 0.5 and np.percentile(err, 99) < 5.0, (err.mean(), np.percentile(err, 99))
        assert state.skipped > 0.5 * state.ticks  # most ticks: the trigger is still, nothing to do


def test_the_papers_descent_is_available_as_the_reference(tmp_path, cmu_log_path):
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "p.blend"), "--report", str(rep),
                "--finger-descent", "paper")
    assert r.returncode == 0, r.stderr
    fr = json.load(open(rep))["fingers"]
    assert fr["descent"] == "paper" and fr["solved"]
    # it converges over frames from open hands, to a worse grip than the default's
    assert all(h["mean_abs_sdf_mm"] > 2.0 for h in fr["hands"].values()), fr


@pytest.mark.parametrize("fit", ["palm", "measured"])
def test_grip_fit_palm_puts_the_real_controller_in_the_hand_blender_shows(tmp_path, cmu_log_path, fit):
    """``--grip-fit palm`` with the fingers on: in the saved .blend, as Blender evaluates it, the
    controller the fingers hold (parented to the hand) is where the real controller is (the device
    empty), on every frame the arm reaches; with ``measured`` it is the report's
    ``controller_to_palm_cm`` away."""
    import json

    import bpy

    out = tmp_path / "p.blend"
    rep = tmp_path / "p.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(out), "--report", str(rep), "--grip-fit", fit, "-q")
    assert r.returncode == 0, r.stderr
    data = json.loads(rep.read_text())
    assert data["fingers"]["solved"] and data["fingers"]["fit"] == fit
    bpy.ops.wm.open_mainfile(filepath=str(out))
    scene = bpy.context.scene
    for side in ("left", "right"):
        held = next(o for o in bpy.data.objects if o.get("avatargo_held") == side)
        dev = next(o for o in bpy.data.objects if o.get("avatargo_role") == f"{side}_hand")
        d = []
        for f in range(int(scene.frame_start) + 200, int(scene.frame_end), 15):
            scene.frame_set(f)
            d.append((held.matrix_world.translation - dev.matrix_world.translation).length)
        d = np.array(d) * 100
        want = 0.0 if fit == "palm" else data["fingers"]["hands"][side]["controller_to_palm_cm"]
        assert np.median(np.abs(d - want)) < 0.3, (side, want, d.round(2))
