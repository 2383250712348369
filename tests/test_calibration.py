"""Role identification, offsets (eq. 1-3), spine and two-bone IK on real CMU data (core, no bpy)."""
import numpy as np
import pytest

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.batch import calibrate
from avatargo_addon.core.calibration import identify_roles
from avatargo_addon.core.devices import DEVICE_ROLES, JOINT_OF
from avatargo_addon.core.errors import CalibrationError
from avatargo_addon.core.logio import read_log
from avatargo_addon.core.sampling import sample_track
from avatargo_addon.core.skeleton import compute_tpose
from avatargo_addon.core.solve import _limb_bend, _limb_reach, prepare, solve
from avatargo_addon.core.synth import T_PRESS1, T_PRESS2

# The original's simulator layout (Unity: x right, y up, z forward) -> Blender (x, z, y), with the
# foot trackers where a puck strapped on an instep is (10 cm up; the simulator's lie at 2 cm, on the floor)
UNITY = {"hmd": ("hmd", (0, 1.75, 0.1)), "cl": ("controller", (-0.8, 1.5, 0)), "cr": ("controller", (0.8, 1.5, 0)),
         "tw": ("tracker", (0, 1.0, -0.25)), "tl": ("tracker", (-0.2, 0.1, 0.3)), "tr": ("tracker", (0.2, 0.1, 0.3))}
EXPECT = {"head": "hmd", "left_hand": "cl", "right_hand": "cr", "waist": "tw", "left_foot": "tl", "right_foot": "tr"}


def layout(yaw_deg, head_yaw_deg=0.0, shift=(0.0, 0.0)):
    q = rq.qfrom_axis_angle(np.array([0, 0, 1.0]), np.radians(yaw_deg))
    qh = rq.qfrom_axis_angle(np.array([0, 0, 1.0]), np.radians(yaw_deg + head_yaw_deg))
    pts = {}
    for d, (cls, (x, y, z)) in UNITY.items():
        p = rq.qrot(q, np.array([x, z, y])) + np.array([shift[0], shift[1], 0.0])
        pts[d] = (cls, p, qh if cls == "hmd" else q)
    return pts


@pytest.mark.parametrize("yaw", [0, 37, 90, 180, 251, -60])
def test_plane_fit_identifies_roles_for_any_facing(yaw):
    ident = identify_roles(layout(yaw, shift=(1.3, -2.1)))
    assert ident.roles == EXPECT
    want = rq.qrot(rq.qfrom_axis_angle(np.array([0, 0, 1.0]), np.radians(yaw)), np.array([0, 1.0, 0]))
    assert np.degrees(np.arccos(np.clip(ident.forward @ want, -1, 1))) < 5.0
    assert ident.hmd_height == pytest.approx(1.75)


#: devices beyond the six (Unity layout): a tracker on a desk in front, a chest tracker, a spare
#: controller lying on the desk, knee trackers
EXTRA = {"desk": ("tracker", (0.4, 0.75, 1.0)), "chest": ("tracker", (0, 1.35, 0.12)),
         "spare": ("controller", (0.5, 0.8, 0.9)), "knee_l": ("tracker", (-0.13, 0.5, 0.12)),
         "knee_r": ("tracker", (0.13, 0.5, 0.12))}


@pytest.mark.parametrize("yaw", [0, 121, -75])
@pytest.mark.parametrize("extra", [["desk"], ["chest"], ["spare"], ["knee_l", "knee_r"], list(EXTRA)])
def test_devices_beyond_the_six_are_left_out_and_named(extra, yaw):
    """A spare tracker on the desk must not tilt the body's plane (before, it turned the forward by
    21 deg on a real log), nor a chest tracker pass for the waist's, nor a knee's for a foot's."""
    pts = layout(yaw)
    q = rq.qfrom_axis_angle(np.array([0, 0, 1.0]), np.radians(yaw))
    for d in extra:
        cls, (x, y, z) = EXTRA[d]
        pts[d] = (cls, rq.qrot(q, np.array([x, z, y])), q)
    ident = identify_roles(pts)
    assert ident.roles == EXPECT
    want = rq.qrot(q, np.array([0, 1.0, 0]))
    assert np.degrees(np.arccos(np.clip(ident.forward @ want, -1, 1))) < 5.0
    assert len(ident.warnings) == 1 and all(d in ident.warnings[0] for d in extra), ident.warnings


@pytest.mark.parametrize("floor_m", [-0.3, -0.15, 0.0, 0.1, 0.4])
def test_the_floor_comes_from_the_feet_when_the_logs_is_not_the_users(floor_m):
    """The user's floor ``floor_m`` from the log's: believed while the foot trackers sit where
    trackers on feet do above the log's floor (0.03-0.25 m), else found 0.1 m below them."""
    pts = {d: (c, p + np.array([0.0, 0.0, floor_m]), q) for d, (c, p, q) in layout(30).items()}
    ident = identify_roles(pts)
    assert ident.roles == EXPECT
    believed = -0.07 <= floor_m <= 0.15  # the feet 0.1 m above the user's floor
    said = [w for w in ident.warnings if "the floor is taken 0.1 m below them" in w]
    assert bool(said) != believed, ident.warnings
    assert ident.floor == pytest.approx(0.0 if believed else floor_m)
    assert ident.hmd_height == pytest.approx(1.75 + (floor_m if believed else 0.0))  # believed: a taller user


def test_role_hints_are_cross_checked():
    ident = identify_roles(layout(20), hints={"tl": "right_foot", "cl": "left_hand"})
    assert ident.roles == EXPECT
    assert len(ident.warnings) == 1 and "tl" in ident.warnings[0] and "right_foot" in ident.warnings[0]


def test_hints_all_on_the_other_side_say_the_log_may_be_mirrored():
    """A log in a left-handed space (Unity's positions, z not negated) is its user's mirror image:
    the geometry cannot tell, but role hints that all sit on the other side say so, in one line."""
    pts = {d: (c, p * np.array([-1.0, 1.0, 1.0]), q) for d, (c, p, q) in layout(0).items()}
    ident = identify_roles(pts, hints={d: r for r, d in EXPECT.items()})
    assert ident.roles["left_hand"] == "cr" and ident.roles["left_foot"] == "tr"  # the geometry's
    assert len(ident.warnings) == 1 and "left-handed space" in ident.warnings[0], ident.warnings
    assert "all 4 sided devices" in ident.warnings[0]


def test_head_turned_away_is_refused():
    with pytest.raises(CalibrationError, match="not facing the way the body faces"):
        identify_roles(layout(0, head_yaw_deg=80))


def test_two_trackers_on_one_foot_are_refused():
    pts = layout(0)
    cls, p, q = pts["tr"]
    pts["tr"] = (cls, p * np.array([-1, 1, 1]), q)
    with pytest.raises(CalibrationError, match="one tracker on each foot; found 2 on the left and 0 on the right"):
        identify_roles(pts)


def test_controllers_on_one_side_are_refused():
    pts = layout(0)
    cls, p, q = pts["cr"]
    pts["cr"] = (cls, p * np.array([-1, 1, 1]), q)
    with pytest.raises(CalibrationError, match="same side"):
        identify_roles(pts)


def device_poses(log, cal, times):
    """(F, 6, 3) positions and (F, 6, 4) orientations of the six devices, DEVICE_ROLES order."""
    P, Q = zip(*(sample_track(log.devices[cal.roles[r]].in_blender(), times)[:2] for r in DEVICE_ROLES))
    return np.stack(P, 1), np.stack(Q, 1)


@pytest.fixture(scope="module")
def solved(cmu_clip, cmu_log_path, performer_avatar):
    """The performer's own body as the avatar, at the scale it walked in at (1)."""
    rig = performer_avatar[1]
    rig.map()
    tp = compute_tpose(rig)
    log = read_log(cmu_log_path)
    cal = calibrate(log, rig, tp, "exact", scale=1.0)
    return rig, tp, log, cal


def test_calibration_finds_the_presses_roles_and_scale(solved):
    _, _, log, cal = solved
    assert cal.t_tpose == pytest.approx(T_PRESS1, abs=0.02) and cal.t_capture == pytest.approx(T_PRESS2, abs=0.02)
    hints = {d.role: d.id for d in log.devices.values() if d.role}
    assert cal.roles["left_hand"] == hints["left_hand"] and cal.roles["right_hand"] == hints["right_hand"]
    # the eye-height rule on the performer's own body, whose eyes are the synthesiser's own convention
    # (and whose HMD sits a few mm off them): within 3 % of 1
    rig, tp = solved[0], solved[1]
    assert 0.97 < calibrate(log, rig, tp, "exact").scale < 1.03


def test_exact_offsets_reproduce_the_mannequin_at_capture(solved):
    """Eq. 2-3 at t = 0: the joints land on the walked-in avatar, every bone within 1 mm."""
    rig, tp, log, cal = solved
    setup = prepare(rig, tp, cal)
    pose = solve(setup, *device_poses(log, cal, np.array([cal.t_capture])))
    err = np.linalg.norm(pose.pos[0] - setup.ref_pos, axis=-1)
    assert err.max() < 1e-3, (rig.names[int(err.argmax())], err.max())
    # eq. 1: w0 is the root-to-head vector of the avatar at capture
    assert np.allclose(cal.w0, setup.ref_pos[rig.idx("head")] - setup.ref_pos[rig.idx("hips")])


def test_the_user_turning_and_stepping_moves_the_whole_solved_pose_rigidly(solved):
    """Every device turned about the vertical and moved: the solve's joints (all of them, from the
    kernel) turn and move the same way, frame by frame through the motion."""
    rig, tp, log, cal = solved
    setup = prepare(rig, tp, cal)
    times = np.arange(9.0, 13.0, 0.25)
    P, Q = device_poses(log, cal, times)
    turn = rq.qfrom_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(0.9))
    move = np.array([0.4, -1.2, 0.0])
    a = solve(setup, P, Q).pos
    b = solve(setup, rq.qrot(turn, P) + move, rq.qmul(turn, Q)).pos
    err = np.linalg.norm(b - (rq.qrot(turn, a) + move), axis=-1)
    assert err.max() < 1e-6, (rig.names[int(err.max(0).argmax())], err.max())


def test_fixed_offsets_put_the_root_at_the_back_tracker(solved):
    """With fixed offsets the solved hips sit on the back tracker and each wrist 10 cm behind its
    controller, whatever the user does (measured on the solve's output through the motion)."""
    rig, tp, log, _ = solved
    cal = calibrate(log, rig, tp, "fixed")
    setup = prepare(rig, tp, cal)
    times = np.arange(9.0, 13.0, 0.1)
    P, Q = device_poses(log, cal, times)
    pose = solve(setup, P, Q)
    k = DEVICE_ROLES.index("waist")
    assert np.abs(pose.pos[:, rig.idx("hips")] - P[:, k]).max() < 1e-9
    for side in ("left", "right"):
        c = DEVICE_ROLES.index(f"{side}_hand")
        arm = [lb.side == side and lb.kind == "arm" for lb in setup.limbs].index(True)
        reach = ~pose.out_of_reach[:, arm]
        d = np.linalg.norm(pose.pos[:, rig.idx(f"{side}_hand")] - P[:, c], axis=-1)
        assert reach.mean() > 0.5 and np.abs(d[reach] - 0.10).max() < 5e-4


def test_two_bone_ik_reaches_keeps_lengths_and_bends_toward_the_pole():
    rng = np.random.default_rng(1)
    n = 500
    a = rng.normal(size=(n, 3))
    l1, l2 = 0.3, 0.25
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = a + d * rng.uniform(0.06, 0.54, size=(n, 1))
    pole = rng.normal(size=(n, 3))

    def two_bone(target):  # the elbow and wrist the solve's limb plane gives (law of cosines)
        dhat, dc, cos_a, out = _limb_reach(a, np.full(n, l1), np.full(n, l2), target)
        perp = _limb_bend(dhat, pole, pole)
        mid = a + l1 * (cos_a[:, None] * dhat + np.sqrt(1.0 - cos_a * cos_a)[:, None] * perp)
        return mid, a + dc[:, None] * dhat, out

    mid, end, out = two_bone(t)
    assert not out.any()
    assert np.allclose(end, t, atol=1e-6)
    assert np.allclose(np.linalg.norm(mid - a, axis=1), l1)
    assert np.allclose(np.linalg.norm(end - mid, axis=1), l2)
    side = np.sum((mid - a) * (pole - np.sum(pole * d, axis=1, keepdims=True) * d), axis=1)
    assert (side > 0).all()
    far = a + d * 0.7
    mid, end, out = two_bone(far)
    assert out.all()
    assert np.allclose(np.linalg.norm(end - a, axis=1), l1 + l2, atol=2e-4)
    assert np.allclose((end - a) / np.linalg.norm(end - a, axis=1, keepdims=True), d, atol=1e-6)


def test_spine_bends_the_head_onto_its_target(solved):
    rig, tp, log, cal = solved
    setup = prepare(rig, tp, cal)
    pose = solve(setup, *device_poses(log, cal, np.arange(log.t0, log.t1, 1 / 30)))
    k = DEVICE_ROLES.index("head")
    err = np.linalg.norm(pose.pos[:, rig.idx(JOINT_OF["head"])] - pose.targets[:, k], axis=-1)
    # the spine cannot stretch, but its curl shortens it: the head joint lands on its target
    # (measured 0.03-0.9 mm mean on the sample rigs; before the curl, 1.5-15 mm)
    assert np.mean(err) < 0.002 and np.percentile(err, 95) < 0.005, (np.mean(err), np.percentile(err, 95))


def test_role_hints_are_used_when_the_geometry_cannot_decide():
    pts = layout(0)
    cls, p, q = pts["tr"]
    pts["tr"] = (cls, p * np.array([-1, 1, 1]), q)  # both foot trackers on one side
    hints = {d: r for r, d in EXPECT.items()}
    ident = identify_roles(pts, hints=hints)
    assert ident.roles == EXPECT and "using the roles named in the log" in ident.warnings[0]


def test_rescaling_a_calibration_moves_the_joints_with_the_avatar(solved):
    rig, tp, log, cal = solved
    big = cal.rescaled(cal.scale * 1.1)
    assert big.scale == pytest.approx(cal.scale * 1.1)
    c = cal.placement.centre
    for role in DEVICE_ROLES:
        p, q = cal.device_poses[role]
        j0 = p + rq.qrot(q, cal.offsets[role][0])
        j1 = p + rq.qrot(q, big.offsets[role][0])
        assert np.allclose(j1 - c, 1.1 * (j0 - c), atol=1e-9)
    # and the rescaled calibration drives the rescaled avatar onto its own T-pose at capture
    setup = prepare(rig, tp, big)
    pose = solve(setup, *device_poses(log, big, np.array([big.t_capture])))
    assert np.linalg.norm(pose.pos[0] - setup.ref_pos, axis=-1).max() < 2e-3


def test_the_forearm_shares_the_hands_twist_without_moving_the_wrist(solved):
    rig, tp, log, cal = solved
    setup = prepare(rig, tp, cal)
    P, Q = device_poses(log, cal, np.array([cal.t_capture]))
    k = DEVICE_ROLES.index("left_hand")
    axis = setup.ref_pos[rig.idx("left_hand")] - setup.ref_pos[rig.idx("left_lower_arm")]
    turn = rq.qfrom_axis_angle(axis, np.array(np.radians(80.0)))
    pivot = P[0, k] + rq.qrot(Q[0, k], cal.offsets["left_hand"][0])  # turn the controller about the wrist
    Q2, P2 = Q.copy(), P.copy()
    Q2[0, k] = rq.qmul(turn, Q[0, k])
    P2[0, k] = pivot + rq.qrot(turn, P[0, k] - pivot)
    pose = solve(setup, P2, Q2)
    hand, fore, upper = rig.idx("left_hand"), rig.idx("left_lower_arm"), rig.idx("left_upper_arm")
    assert np.linalg.norm(pose.pos[0, hand] - pivot) < 1e-3
    tw = {b: np.degrees(rq.qangle(pose.deltas[0, b])) for b in (upper, fore, hand)}
    # the twist grows along the arm: the upper arm turns with the elbow's pole, the forearm takes
    # half of the rest, the hand all of it
    assert tw[hand] == pytest.approx(80.0, abs=0.5)
    assert tw[upper] < tw[fore] < tw[hand]
    assert tw[fore] - tw[upper] == pytest.approx((tw[hand] - tw[upper]) / 2, abs=1.0)


def test_one_frame_solves_equal_the_batch_solve(solved):
    """The live tick solves one frame at a time (its spine and limbs on Python floats): every
    delta and every out-of-reach flag equals the vectorised solve of the same frames within 1e-9:
    upright; with the head pulled 25 cm down and forward (a crouch: the spine curls); with the
    hands and feet thrown 60 cm out (out of reach); with every device turned at random."""
    rig, tp, log, cal = solved
    setup = prepare(rig, tp, cal)
    times = np.arange(9.0, 14.0, 0.1)
    P, Q = device_poses(log, cal, times)
    crouch = P.copy()
    crouch[:, 0] += np.array([0.0, 0.0, -0.25]) + 0.1 * rq.qrot(Q[:, 3], np.array([0.0, 1.0, 0.0]))
    rng = np.random.default_rng(7)
    far = P.copy()
    far[:, [1, 2, 4, 5]] += rng.normal(size=(len(times), 4, 3)) * 0.6
    turned = rng.normal(size=Q.shape)
    turned /= np.linalg.norm(turned, axis=-1, keepdims=True)
    out_of_reach = 0
    for P_, Q_ in ((P, Q), (crouch, Q), (far, Q), (P, turned)):
        batch = solve(setup, P_, Q_)
        ones = [solve(setup, P_[k : k + 1], Q_[k : k + 1]) for k in range(len(times))]
        assert np.abs(np.concatenate([o.driven for o in ones]) - batch.driven).max() < 1e-9
        assert np.array_equal(np.concatenate([o.out_of_reach for o in ones]), batch.out_of_reach)
        out_of_reach += int(batch.out_of_reach.sum())
    assert out_of_reach > 50
    # the crouch curls the chain: its top bone turns well away from the hips
    chain, hips = setup.slot[setup.chain], setup.slot[setup.hips]
    d = solve(setup, crouch, Q).driven
    bend = np.degrees(2 * np.arccos(np.minimum(np.abs(np.einsum("fi,fi->f", d[:, chain[-1]], d[:, hips])), 1.0)))
    assert np.median(bend) > 10.0
