"""The command line as a user meets it: sample rigs, refusals and bad input (exit 2, one line, no OUT)."""
import json
import os

import pytest
from conftest import CMU_CLIP, NON_HUMANOID, RIGS, run_cli
from test_logio import BAD, HEADER

from avatargo_addon.core.logio import read_log
from avatargo_addon.core.synth import T_BLEND0, T_PRESS1, T_PRESS2, T_WALK0

CONVENTION = {"mixamo": "mixamo", "unreal": "unreal", "cmu": "cmu", "default": "makehuman"}


def rewrite_log(src, dst, edit):
    """Copy a log, passing each row's fields (a list) through ``edit``; rows it returns None for are dropped."""
    lines = open(src).read().splitlines()
    head = [line for line in lines if line.startswith("#")]
    cols = lines[len(head)].split(",")
    rows = [edit(line.split(","), cols) for line in lines[len(head) + 1:]]
    with open(dst, "w") as fh:
        fh.write("\n".join(head + [lines[len(head)]] + [",".join(f) for f in rows if f is not None]) + "\n")


def no_trigger(f, cols):
    i = cols.index("trigger")
    if f[i]:
        f[i] = "0.0"
    return f


def assert_clean_failure(r, out_dir, expect):
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("avatargo: error: ") and expect in last, last
    assert [f for f in os.listdir(out_dir) if f.startswith(("out", ".avatargo"))] in ([], ["out.blend"])


@pytest.mark.parametrize("name", sorted(RIGS))
def test_every_sample_rig_retargets(tmp_path, cmu_log_path, name):
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS[name], cmu_log_path, "-o", str(tmp_path / "out.blend"), "--report", str(rep))
    assert r.returncode == 0, r.stderr
    assert "out.blend" in r.stdout
    data = json.load(open(rep))
    assert data["mapping"]["convention"] == CONVENTION[name]
    res = data["residual_cm"]
    # the root is placed on its target by construction: Blender's evaluation is what can fail
    assert data["blender_check"]["max_mm"]["root"] <= 0.5, data["blender_check"]
    for k in ("left_ankle", "right_ankle", "left_wrist", "right_wrist"):
        assert res[k]["mean"] < 1.0, (k, res[k])
    assert 0.7 < data["scale"] < 1.3
    assert os.path.getsize(tmp_path / "out.blend") > 100_000


@pytest.mark.parametrize("rig", NON_HUMANOID, ids=os.path.basename)
def test_non_humanoid_rigs_are_refused(tmp_path, cmu_log_path, rig):
    r = run_cli("retarget", rig, cmu_log_path, "-o", str(tmp_path / "out.blend"))
    assert_clean_failure(r, tmp_path, "not a humanoid rig")
    # too few bones to be one, said with the count; else the roles missing and their nearest bones
    assert ("and a humanoid has at least 13 (hips, spine, head" in r.stderr
            or "not a humanoid rig this tool can map; missing roles: hips (nearest: " in r.stderr), r.stderr
    assert not (tmp_path / "out.blend").exists()


@pytest.mark.parametrize("case", sorted(BAD))
def test_every_bad_log_exits_2_and_leaves_no_out(tmp_path, case):
    text, expect = BAD[case]
    log = tmp_path / f"{case}.csv"
    log.write_text(text)
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(tmp_path / "out.blend"))
    assert_clean_failure(r, tmp_path, expect)
    assert str(log) in r.stderr
    assert not (tmp_path / "out.blend").exists()


def test_too_few_devices_and_a_failed_run_keeps_the_old_out(tmp_path):
    log = tmp_path / "few.csv"
    log.write_text(HEADER + "0,H,hmd,,0,1.6,0,1,0,0,0,1,,\n")
    out = tmp_path / "out.blend"
    out.write_bytes(b"the user's earlier result")
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(out))
    assert_clean_failure(r, tmp_path, "too few devices")
    assert out.read_bytes() == b"the user's earlier result"


def test_no_presses_and_no_still_tpose_asks_for_times(tmp_path, cmu_log_path):
    log = tmp_path / "nopress.csv"
    # drop the whole calibration phase: no presses, no still T-pose
    rewrite_log(cmu_log_path, log, lambda f, cols: None if float(f[0]) < T_BLEND0 + 0.5 else no_trigger(f, cols))
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(tmp_path / "out.blend"))
    assert_clean_failure(r, tmp_path, "pass --tpose-at SEC")
    # with the times given, the same stripped log retargets (at the start of the blend into the clip,
    # the performer is still close to the T-pose) and calibrates at exactly those times
    rep = tmp_path / "given.json"
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(tmp_path / "out.blend"), "--tpose-at", "8.1",
                "--capture-at", "8.2", "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    cal = json.load(open(rep))["calibration"]
    assert cal["t_tpose"] == 8.1 and cal["t_capture"] == 8.2


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["--bone-map", "{missing}"], "cannot read the bone map"),
        (["--bone-map", "{badjson}"], "not valid JSON"),
        (["--bone-map", "{badrole}"], "unknown role(s) \"elbow_thing\""),
        (["--calibration", "{badjson}"], "not valid JSON"),
        (["--calibration", "{badrole}"], "not a valid avatargo calibration"),
        (["--fps", "0"], "--fps 0: must be between 0 and 1000"),
        (["--tpose-at", "999"], "outside the log"),
    ],
)
def test_bad_options_exit_2(tmp_path, cmu_log_path, args, expect):
    (tmp_path / "bad.json").write_text("{ nope")
    (tmp_path / "role.json").write_text(json.dumps({"elbow_thing": "Bone"}))
    args = [
        a.format(
            missing=str(tmp_path / "nope.json"), badjson=str(tmp_path / "bad.json"), badrole=str(tmp_path / "role.json")
        )
        for a in args
    ]
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "out.blend"), *args)
    assert_clean_failure(r, tmp_path, expect)


@pytest.mark.parametrize(
    ("rig", "out", "expect"),
    [
        ("missing.fbx", "out.blend", "no such file"),
        ("folder.fbx", "out.blend", "is a folder, not a rig file"),
        (CMU_CLIP, "out.txt", "unsupported output format '.txt'"),
        (CMU_CLIP, "out.gltf", "a .gltf file keeps its data in other files beside it: write a .glb"),
        (CMU_CLIP, "nodir/out.blend", "does not exist"),
    ],
)
def test_bad_paths_exit_2(tmp_path, cmu_log_path, rig, out, expect):
    (tmp_path / "folder.fbx").mkdir()
    r = run_cli(
        "retarget", str(tmp_path / rig) if rig in ("missing.fbx", "folder.fbx") else rig, cmu_log_path,
        "-o", str(tmp_path / out)
    )
    assert_clean_failure(r, tmp_path, expect)


def test_a_bone_map_names_a_hands_fingers(tmp_path, cmu_log_path):
    """Finger bones in the bone map (``left_index_1`` .. ``_3``) are the fingers the grip closes,
    in the report's ``mapping.fingers``; a finger key the map does not know is one line."""
    m = tmp_path / "map.json"
    m.write_text(json.dumps({f"left_index_{k}": f"mixamorig:LeftHandMiddle{k}" for k in (1, 2, 3)}))
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "out.blend"), "--bone-map", str(m),
                "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    got = json.load(open(rep))
    left = got["mapping"]["fingers"]["left"]
    assert left["index"] == [f"mixamorig:LeftHandMiddle{k}" for k in (1, 2, 3)] and "middle" not in left, left
    assert got["mapping"]["convention"] == "mixamo+map" and got["fingers"]["joints"] == 27, got["fingers"]
    m.write_text(json.dumps({"left_index_4": "mixamorig:LeftHandIndex3"}))
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "out.blend"), "--bone-map", str(m))
    assert_clean_failure(r, tmp_path, 'unknown role(s) "left_index_4"')


def _damaged(kind: str, tmp_path) -> str:
    """A rig file as a user may have one: half downloaded, saved as ASCII FBX, not what it says, empty."""
    if kind == "truncated.fbx":
        raw = open(RIGS["cmu"], "rb").read()
        data = raw[: len(raw) // 2]
    elif kind == "ascii.fbx":
        data = b"; FBX 7.4.0 project file\nFBXHeaderExtension:  {\n}\n"
    elif kind.startswith("empty"):
        data = b""
    else:
        data = b"hello"
    p = tmp_path / kind
    p.write_bytes(data)
    return str(p)


@pytest.mark.parametrize(("kind", "expect"), [
    ("truncated.fbx", "Blender could not import it: Couldn't open file"),
    ("ascii.fbx", "ASCII FBX files are not supported"),
    ("text.blend", "Blender could not import it"),
    ("text.glb", "Blender could not import it"),
    ("empty.fbx", "empty.fbx: the file is empty"),
    ("empty.blend", "empty.blend: the file is empty"),
])
def test_a_rig_file_blender_cannot_import_is_one_line(tmp_path, cmu_log_path, kind, expect):
    r = run_cli("retarget", _damaged(kind, tmp_path), cmu_log_path, "-o", str(tmp_path / "out.blend"))
    assert_clean_failure(r, tmp_path, expect)
    if kind == "ascii.fbx":
        assert "export it again as binary FBX" in r.stderr


def test_bone_map_json_overrides(tmp_path, cmu_log_path):
    m = tmp_path / "map.json"
    m.write_text(json.dumps({"left_hand": "mixamorig:LeftHand", "right_hand": "mixamorig:RightHand"}))
    rep = tmp_path / "r.json"
    r = run_cli(
        "retarget",
        RIGS["mixamo"],
        cmu_log_path,
        "-o",
        str(tmp_path / "out.blend"),
        "--bone-map",
        str(m),
        "--report",
        str(rep),
        "-q",
    )
    assert r.returncode == 0, r.stderr
    assert json.load(open(rep))["mapping"]["convention"] == "mixamo+map"


def test_synth_cli_writes_a_log_with_truth_and_presses(tmp_path):
    out = tmp_path / "s.csv"
    r = run_cli("synth", CMU_CLIP, "-o", str(out), "--seed", "5", "--noise-mm", "2", "--seconds", "3")
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert text.startswith("# avatargo-log: 1\n") and "# noise_mm: 2" in text and text.count("# truth.") == 6
    r = run_cli("synth", str(tmp_path / "nope.bvh"), "-o", str(out))
    assert r.returncode == 2 and "cannot read" in r.stderr and "Traceback" not in r.stderr


def test_invalid_samples_mid_session_are_held_and_counted(tmp_path, cmu_log_path):
    victim = read_log(cmu_log_path).by_class("tracker")[0].id
    dropped = []

    def lose(f, cols):
        if f[cols.index("device")] == victim and 9.0 < float(f[0]) < 9.5:  # half a second of lost tracking
            f[cols.index("valid")] = "0"
            f[4:7] = ["99", "99", "99"]  # garbage the solver must not use
            dropped.append(f[0])
        return f

    log = tmp_path / "lost.csv"
    rewrite_log(cmu_log_path, log, lose)
    dropped = len(dropped)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["mixamo"], str(log), "-o", str(tmp_path / "out.blend"), "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    data = json.load(open(rep))
    role = next(k for k, v in data["roles"].items() if v == victim)
    assert data["invalid_samples"][role] == dropped > 30
    assert 10 <= data["held_frames"][role] <= 16  # 0.5 s at 30 fps
    assert all(v["max"] < 50 for v in data["residual_cm"].values())  # nothing flew off to (99, 99, 99)


def test_without_presses_a_still_t_pose_is_found(tmp_path, cmu_log_path):
    log = tmp_path / "nopress.csv"
    rewrite_log(cmu_log_path, log, no_trigger)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", CMU_CLIP, str(log), "-o", str(tmp_path / "out.blend"), "--report", str(rep), "-q")
    assert r.returncode == 0, r.stderr
    data = json.load(open(rep))
    cal = data["calibration"]
    assert 0.0 <= cal["t_tpose"] < cal["t_capture"] <= T_WALK0  # inside the still T-pose before the walk-in
    assert any("still T-pose" in w for w in data["warnings"])  # and the run says so
    # the same roles and scale as the presses give
    rep2 = tmp_path / "r2.json"
    r = run_cli("retarget", CMU_CLIP, cmu_log_path, "-o", str(tmp_path / "p.blend"), "--report", str(rep2), "-q")
    pressed = json.load(open(rep2))
    assert data["roles"] == pressed["roles"] and abs(data["scale"] - pressed["scale"]) < 0.005


def test_a_spare_tracker_on_the_desk_is_left_out_and_named(tmp_path, cmu_log_path):
    """A seventh device, a tracker lying on a desk a metre in front of the user: the run names it,
    and the roles and the forward are those of the six (before, it turned the forward by 21 deg)."""
    lines = open(cmu_log_path).read().splitlines()
    head = [line for line in lines if line.startswith("#")]
    truth = {line.split()[1].removeprefix("truth.").rstrip(":"): line.split("role=")[1].split()[0]
             for line in head if line.startswith("# truth.")}
    waist = next(d for d, r in truth.items() if r == "waist")
    out = head + [lines[len(head)]]
    for line in lines[len(head) + 1:]:
        out.append(line)
        f = line.split(",")
        if f[1] == waist:  # SteamVR: y up, -z forward
            out.append(",".join(f[:1] + ["LHR-DESK", "tracker", ""] + ["0.4", "0.75", "-1.0", "1", "0", "0", "0"]
                                + f[11:]))
    log = tmp_path / "desk.csv"
    log.write_text("\n".join(out) + "\n")
    reps = []
    for name, path in (("desk", str(log)), ("six", cmu_log_path)):
        rep = tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["mixamo"], path, "-o", str(tmp_path / f"{name}.bvh"), "--report", str(rep))
        assert r.returncode == 0, r.stderr
        reps.append((r, json.loads(rep.read_text())))
    (r, desk), (_, six) = reps
    assert "1 device beyond the six, not used: LHR-DESK (tracker, 0.75 m high)" in r.stderr, r.stderr
    assert desk["roles"] == {r_: d for d, r_ in truth.items()}
    assert abs(desk["calibration"]["yaw"] - six["calibration"]["yaw"]) < 1e-3


@pytest.mark.parametrize("off_m", [-0.15, 0.05, 0.2])
def test_a_floor_that_is_not_the_users_is_found_from_the_feet(cmu_log_path, tmp_path, off_m):
    """SteamVR's floor off by ``off_m`` (every device that much higher: the floor measured low).
    Within a foot tracker's height range the log's floor is kept and the scale follows it (a taller
    or shorter user). Beyond it the floor is taken below the foot trackers, stderr and the report
    say so, the avatar scales within 3 % of the true floor's and stands on the user's floor: its
    ankles, where the tool shows it to be walked into, that much higher."""
    def lift(f, cols):
        i = cols.index("py")
        f[i] = repr(float(f[i]) + off_m)
        return f

    shifted = tmp_path / "shifted.csv"
    rewrite_log(cmu_log_path, shifted, lift)
    runs = {}
    for name, log in (("true", cmu_log_path), ("shifted", str(shifted))):
        out, rep = tmp_path / f"{name}.blend", tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["mixamo"], log, "-o", str(out), "--report", str(rep))
        assert r.returncode == 0, r.stderr
        runs[name] = (r.stderr, json.loads(rep.read_text()))
    (_, true), (stderr, got) = runs["true"], runs["shifted"]
    moved = abs(off_m) > 0.12  # the synthesised performer's foot trackers sit 12-14 cm above its floor
    said = [w for w in got["warnings"] if "the floor is taken" in w]
    assert bool(said) == moved and ("the floor is taken" in stderr) == moved, got["warnings"]
    assert not [w for w in true["warnings"] if "floor" in w]
    ratio = got["scale"] / true["scale"]
    if moved:
        assert abs(ratio - 1.0) < 0.03, ratio  # the feet say where the floor is to a few cm
        for foot in ("left_foot", "right_foot"):
            lifted = got["mannequin"][foot][2] - true["mannequin"][foot][2]
            assert abs(lifted - off_m) < 0.05, (foot, lifted)
    else:  # the log's floor is believed: a user that much taller
        assert abs(ratio - (1.0 + off_m / (true["scale"] * true["avatar"]["eye_height_m"]))) < 0.01, ratio


def test_a_log_in_unix_time_retargets_as_one_from_zero(cmu_log_path, tmp_path):
    """A recorder of one's own that writes ``time.time()``: the same take in Unix seconds gives the
    same calibration and residuals; ``--tpose-at`` counts from its first sample as well as in its
    own clock; Unix milliseconds are one line."""
    def clock(offset, scale=1.0):
        def edit(f, cols):
            i = cols.index("t")
            f[i] = f"{float(f[i]) * scale + offset:.6f}"
            return f
        return edit

    unix, ms = tmp_path / "unix.csv", tmp_path / "ms.csv"
    rewrite_log(cmu_log_path, unix, clock(1_781_683_200.0))
    rewrite_log(cmu_log_path, ms, clock(1_781_683_200_000.0, 1000.0))
    reps = {}
    for name, log, extra in (("zero", cmu_log_path, ()), ("unix", str(unix), ()),
                             ("given", str(unix), ("--tpose-at", str(T_PRESS1), "--capture-at", str(T_PRESS2)))):
        rep = tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["mixamo"], log, "-o", str(tmp_path / f"{name}.bvh"), "--report", str(rep),
                    "--no-fingers", "-q", *extra)
        assert r.returncode == 0, r.stderr
        reps[name] = json.loads(rep.read_text())
    for name in ("unix", "given"):
        got, want = reps[name], reps["zero"]
        assert abs(got["scale"] - want["scale"]) < 1e-3 and got["frames"] == want["frames"], name
        assert got["calibration"]["roles"] == want["calibration"]["roles"]
        for eff, v in want["residual_cm"].items():
            assert abs(got["residual_cm"][eff]["mean"] - v["mean"]) < 0.05, (name, eff)
    r = run_cli("retarget", RIGS["mixamo"], str(ms), "-o", str(tmp_path / "ms.bvh"), "-q")
    assert r.returncode == 2 and "not a time in seconds (milliseconds?)" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
