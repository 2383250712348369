"""Inputs found, tried as a new user would, to end in an internal error: each is now a result or
one line and exit 2, nothing written, no numpy warning."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import CMU_CLIP, RIGS, run_cli
from helpers import device_lost

from avatargo_addon.core.errors import LogFormatError
from avatargo_addon.core.logio import read_log, write_log
from avatargo_addon.core.synth import T_PRESS1, T_PRESS2


def _one_error_line(r, needle: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("avatargo: error:"), r.stderr
    assert needle in lines[0], lines[0]
    assert "Warning" not in r.stderr and "Traceback" not in r.stderr


def test_blank_optional_fields_read_as_missing(tmp_path):
    p = tmp_path / "w.csv"
    p.write_text("# avatargo-log: 1\nt,device,class,role,px,py,pz,qw,qx,qy,qz,valid,trigger,grip\n"
                 "0.0,A,controller,,0,1,0,1,0,0,0,1, ,  \n0.1,A,controller,,0,1,0,1,0,0,0,1,0.5,1\n")
    d = read_log(str(p)).devices["A"]
    assert np.isnan(d.trigger[0]) and np.isnan(d.grip[0]) and d.trigger[1] == 0.5


def test_a_value_of_minus_1e300_is_a_number_not_a_missing_field(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("# avatargo-log: 1\nt,device,class,role,px,py,pz,qw,qx,qy,qz,valid,trigger,grip\n"
                 "0.0,A,controller,,0,1,0,1,0,0,0,1,-1e300,\n")
    with pytest.raises(LogFormatError, match=r"outside 0\.\.1"):
        read_log(str(p))


@pytest.mark.parametrize(("column", "value", "needle"), [
    ("px", "1e20", "no tracked room"), ("pz", "-1e300", "no tracked room"), ("qx", "1e200", "not an orientation"),
    ("t", "1e15", "not a time")])
def test_values_no_room_holds_are_refused(cmu_log_path, tmp_path, column, value, needle):
    log = read_log(cmu_log_path)
    d = next(iter(log.devices.values()))
    k = {"px": 0, "py": 1, "pz": 2}.get(column)
    if column == "t":
        d.t = d.t.copy()
        d.t[-1] = float(value)
    elif k is not None:
        d.p = d.p.copy()
        d.p[5, k] = float(value)
    else:
        d.q = d.q.copy()
        d.q[5, 1] = float(value)
    p = tmp_path / "big.csv"
    write_log(p, log)
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "-q", "--no-fingers")
    _one_error_line(r, needle)
    assert not (tmp_path / "o.bvh").exists()


def test_a_device_that_never_tracked_is_named(cmu_log_path, tmp_path):
    log = read_log(cmu_log_path)
    d = next(x for x in log.devices.values() if x.cls == "tracker")
    d.valid = np.zeros(d.n, dtype=bool)
    p = tmp_path / "dead.csv"
    write_log(p, log)
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "-q", "--no-fingers")
    _one_error_line(r, "T-pose needs 1 hmd, 2 controllers, 3 trackers; found 1 hmd, 2 controllers, 2 trackers")


@pytest.mark.parametrize(("flag", "needle"), [("--fps", "--fps"), ("--scale", "--scale"),
                                             ("--finger-curl", "--finger-curl"), ("--tpose-at", "the T-pose time")])
@pytest.mark.parametrize("value", ["nan", "inf"])
def test_nan_and_inf_flags_are_refused(cmu_log_path, tmp_path, flag, needle, value):
    r = run_cli("retarget", RIGS["cmu"], cmu_log_path, "-o", str(tmp_path / "o.bvh"), "-q", flag, value)
    _one_error_line(r, needle)


@pytest.mark.parametrize(("args", "needle"), [
    (["--seed", "-1"], "--seed"), (["--seconds", "0"], "--seconds"), (["--noise-mm", "nan"], "--noise-mm"),
    (["--seconds", "nan"], "--seconds"), (["--rate", "inf"], "--rate")])
def test_synth_flags_out_of_range_are_refused(tmp_path, args, needle):
    out = tmp_path / "s.csv"
    r = run_cli("synth", CMU_CLIP, "-o", str(out), *args)
    _one_error_line(r, needle)
    assert not out.exists()


def _clip_with_frames(path, edit) -> None:
    """CMU 01_01's hierarchy with its first 40 frames, frame 11 (line 198) passed through ``edit``."""
    head, motion = open(CMU_CLIP, encoding="utf-8").read().split("MOTION", 1)
    frames = motion.strip().splitlines()[2:42]
    frames[10] = edit(frames[10])
    path.write_text(head + "MOTION\nFrames: 40\nFrame Time: 0.008333\n" + "\n".join(frames) + "\n")


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda ln: ln.replace(".", ","), ":198: frame 11: '9,3594' is not a number (commas?"),
    (lambda ln: "x " + ln.split(" ", 1)[1], ":198: frame 11: 'x' is not a number"),
    (lambda ln: " ".join(ln.split()[:50]), ":198: frame 11 has 50 values, the hierarchy's channels need 96"),
], ids=["decimal commas", "a word", "a short frame line"])
def test_a_bvh_frame_that_is_not_numbers_names_its_line(tmp_path, cmu_log_path, edit, needle):
    """A clip whose motion has a frame that is not its channels' numbers (a locale's decimal commas,
    a stray word, a line cut short) says which line and why, for synth and as a rig."""
    clip = tmp_path / "odd.bvh"
    _clip_with_frames(clip, edit)
    out = tmp_path / "s.csv"
    _one_error_line(run_cli("synth", str(clip), "-o", str(out), "--seconds", "2"), "odd.bvh" + needle)
    take = tmp_path / "take.blend"
    _one_error_line(run_cli("retarget", str(clip), cmu_log_path, "-o", str(take), "-q"), "odd.bvh" + needle)
    assert not out.exists() and not take.exists()


@pytest.mark.parametrize(("content", "needle"), [
    ("[1, 2, 3]", "a JSON object is needed"), ('{"format": "avatargo-calibration"}', "no 'scale'"),
    (None, "'scale' must be positive")])
def test_bad_calibration_files_are_one_line(cmu_log_path, tmp_path, content, needle):
    cal = tmp_path / "cal.json"
    if content is None:  # a real calibration with a zero scale
        rep = tmp_path / "r.json"
        assert run_cli("retarget", RIGS["cmu"], cmu_log_path, "-o", str(tmp_path / "a.bvh"), "--report", str(rep),
                       "-q", "--no-fingers").returncode == 0
        data = json.loads(rep.read_text())["calibration"]
        data["scale"] = 0
        content = json.dumps(data)
    cal.write_text(content)
    r = run_cli("retarget", RIGS["cmu"], cmu_log_path, "-o", str(tmp_path / "o.bvh"), "--calibration", str(cal), "-q")
    _one_error_line(r, needle)


def test_a_double_click_is_reported_and_the_run_says_what_to_do(cmu_log_path, tmp_path):
    """The capture press made as a double click 0.3 s after the T-pose's: the debounce ignores it,
    and the run says so instead of stopping with a bare 'found 1 trigger press'."""
    log = read_log(cmu_log_path)
    for c in log.by_class("controller"):  # no later presses at all
        c.trigger = np.where(c.t > 3.0, 0.0, c.trigger)
    right = next(x for x in log.devices.values() if x.role == "right_hand")
    trig = right.trigger.copy()
    t_double = T_PRESS1 + 0.3  # the press lasts 0.25 s: pressed again 50 ms after letting go
    trig[(right.t >= t_double) & (right.t < t_double + 0.1)] = 1.0
    right.trigger = trig
    p = tmp_path / "dbl.csv"
    write_log(p, log)
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "-q", "--no-fingers")
    _one_error_line(r, "found 1 trigger press")
    assert "came 0.30 s after the one before and was ignored" in r.stderr


def test_an_ignored_press_before_the_capture_is_in_the_report(cmu_log_path, tmp_path):
    log = read_log(cmu_log_path)
    right = next(x for x in log.devices.values() if x.role == "right_hand")
    trig = right.trigger.copy()
    t_double = T_PRESS2 + 0.35  # a double click on the capture press (held 0.25 s, pressed again 0.1 s later)
    trig[(right.t >= t_double) & (right.t < t_double + 0.1)] = 1.0
    right.trigger = trig
    p = tmp_path / "dbl.csv"
    write_log(p, log)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "--report", str(rep), "-q",
                "--no-fingers")
    assert r.returncode == 0, r.stderr
    assert "was ignored" in r.stderr  # on stderr even with -q
    assert any("was ignored" in w for w in json.loads(rep.read_text())["warnings"])


def test_a_finger_resting_on_the_trigger_about_the_threshold_is_one_press(cmu_log_path, tmp_path):
    """The T-pose press made as a slow squeeze held about the threshold for 1.2 s (the value crossing
    0.5 every 80 ms, by a finger or the trigger's noise): one press, not a new one each time it
    rises again after the debounce; the capture is the second press, as without the wobble."""
    rep = {}
    for name, wobble in (("plain", False), ("wobble", True)):
        log = read_log(cmu_log_path)
        right = next(x for x in log.devices.values() if x.role == "right_hand")
        trig = right.trigger.copy()
        if wobble:
            held = (right.t >= T_PRESS1) & (right.t < T_PRESS1 + 1.2)
            trig[held] = 0.5 + 0.08 * np.cos(2 * np.pi * 6.0 * (right.t[held] - T_PRESS1))
        right.trigger = trig
        p = tmp_path / f"{name}.csv"
        write_log(p, log)
        out = tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / f"{name}.bvh"), "--report", str(out), "-q",
                    "--no-fingers")
        assert r.returncode == 0, r.stderr
        assert "ignored" not in r.stderr
        rep[name] = json.loads(out.read_text())["calibration"]
    assert rep["wobble"]["t_tpose"] == rep["plain"]["t_tpose"]
    assert rep["wobble"]["t_capture"] == rep["plain"]["t_capture"]
    assert abs(rep["wobble"]["t_capture"] - T_PRESS2) < 0.05


def test_the_live_press_rule_is_the_logs_on_a_wobbling_trigger(cmu_log_path):
    """The live session's detector, fed the samples as they arrive (a few at a time), finds the
    presses the log's reader finds, on a trigger held about the threshold and one bouncing."""
    from avatargo_addon.core.presses import PressDetector, find_presses

    log = read_log(cmu_log_path)
    ctrls = log.by_class("controller")
    rng = np.random.default_rng(5)
    for c in ctrls:
        trig = c.trigger.copy()
        held = (c.t >= T_PRESS1) & (c.t < T_PRESS1 + 1.2)
        trig[held] = 0.5 + 0.08 * np.cos(2 * np.pi * 6.0 * (c.t[held] - T_PRESS1))
        late = c.t > T_PRESS2 + 2.0  # a bouncing trigger: presses at random, some too close to count
        trig[late] = (rng.random(late.sum()) < 0.02).astype(float)
        c.trigger = trig
    want = find_presses(log)
    assert len(want.used) > 3 and want.ignored
    t = np.concatenate([c.t for c in ctrls])
    dev = np.concatenate([np.full(c.t.size, k) for k, c in enumerate(ctrls)])
    trig = np.concatenate([c.trigger for c in ctrls])
    order = np.argsort(t, kind="stable")
    det = PressDetector()
    for k in range(0, order.size, 7):
        sel = order[k:k + 7]
        det.feed(t[sel], dev[sel], trig[sel], np.ones(len(ctrls), dtype=bool))
    assert det.found.used == want.used and det.found.ignored == want.ignored


@pytest.mark.parametrize("kind", ["gzip", "zip", "latin-1"])
def test_a_compressed_or_non_utf8_log_says_what_it_is(cmu_log_path, tmp_path, kind):
    """A log kept compressed (an hour's take is large) is named as such, with what to do; text
    in another encoding says where the first byte that is not UTF-8 is."""
    import gzip
    import zipfile

    raw = open(cmu_log_path, "rb").read()
    p = tmp_path / {"gzip": "take.csv.gz", "zip": "take.zip"}.get(kind, "take.csv")
    if kind == "gzip":
        p.write_bytes(gzip.compress(raw))
    elif kind == "zip":
        with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("take.csv", raw)
    else:
        p.write_bytes(raw.replace(b"# source:", "# source: Köln".encode("latin-1"), 1))
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "-q")
    want = f"a {kind} file, not a tracker log: unpack it first" if kind != "latin-1" else "not UTF-8 text (byte "
    _one_error_line(r, want)
    assert not (tmp_path / "o.bvh").exists()
    if kind == "latin-1":
        at = int(r.stderr.split("(byte ")[1].split(")")[0])
        assert raw.replace(b"# source:", "# source: Köln".encode("latin-1"), 1)[at - 1] == 0xF6  # the ö, 1-based


def test_a_mocap_clip_given_as_the_log_says_how_to_make_one(tmp_path):
    """A new user's first try, ``retarget rig.fbx clip.bvh``: the clip is named as such, with the
    command that turns it into a tracker log."""
    out = tmp_path / "o.blend"
    r = run_cli("retarget", RIGS["mixamo"], CMU_CLIP, "-o", str(out), "-q")
    _one_error_line(r, "cmu_01_01.bvh:1: a BVH motion clip, not a tracker log: `avatargo synth CLIP.bvh -o LOG.csv`")
    assert not out.exists()


def test_a_rig_and_a_log_given_the_other_way_round_say_so(cmu_log_path, tmp_path):
    """``retarget LOG RIG`` names the order, not the rig's bytes ("a binary file, not a tracker log")."""
    out = tmp_path / "o.blend"
    r = run_cli("retarget", cmu_log_path, RIGS["mixamo"], "-o", str(out), "-q")
    _one_error_line(r, "a log where the rig goes: the rig comes first, then the log (avatargo retarget RIG LOG")
    assert not out.exists()


def _refused(log, path, needle: str) -> None:
    """``log`` written to ``path`` and retargeted: one error line holding ``needle``, exit 2, no output."""
    write_log(path, log)
    out = path.with_suffix(".blend")
    r = run_cli("retarget", RIGS["mixamo"], str(path), "-o", str(out), "-q")
    _one_error_line(r, needle)
    assert not out.exists()


@pytest.mark.parametrize(("factor", "needle"), [(100.0, "this log's look like centimetres"),
                                                (39.37, "this log's look like inches"),
                                                (1000.0, "(millimetres? positions are metres)")])
def test_a_log_in_other_units_than_metres_is_one_line(cmu_log_path, tmp_path, factor, needle):
    """Positions written in centimetres made an avatar 87 times too big without a word."""
    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.p = d.p * factor
    _refused(log, tmp_path / "units.csv", needle)


def test_a_log_in_a_z_up_space_is_one_line(cmu_log_path, tmp_path):
    """A recorder that writes Blender's (Z-up) coordinates: said as such, not "the head is not
    facing the way the body faces"."""
    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.p = d.p[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # SteamVR (x, y, z) written as Blender's (x, -z, y)
    _refused(log, tmp_path / "zup.csv", "the devices stand along SteamVR's +Z, not its +Y")


def test_quaternions_written_w_last_are_one_line(cmu_log_path, tmp_path):
    """SciPy's and Unity's (x, y, z, w) written into the qw, qx, qy, qz columns retargeted without a
    word into twisted limbs: the HMD stands upside down at the T-pose, and the line says why. The
    role hints do not talk it round."""
    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.q = d.q[:, [1, 2, 3, 0]]
        d.role = {"hmd": "head"}.get(d.cls, d.role)
    _refused(log, tmp_path / "xyzw.csv", "are the quaternions in the columns as named, qw first?")


@pytest.mark.parametrize(("factor", "needle"), [(90.0, "1 apart (median), as frame numbers are"),
                                                (1000.0, "11.11 apart (median), 90 Hz if t is in milliseconds")])
def test_times_in_frames_or_milliseconds_are_one_line(cmu_log_path, tmp_path, factor, needle):
    """A log whose t counts frames (or milliseconds) was read as a take 90 (1000) times as long, a
    17 s log baked into 510,000 frames with one warning: it is refused, and the line says which."""
    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.t = np.round(d.t * factor, 4 if factor == 1000.0 else 0)
    _refused(log, tmp_path / "frames.csv", f"t is not in seconds: the devices' samples are {needle}")


def test_devices_sampled_slower_than_tracking_are_warned_of(cmu_log_path, tmp_path):
    """A log whose devices are sampled at 9 Hz (a clock in tenths of seconds, or a recorder that
    drops samples) retargets, and one warning (stderr and the report) asks whether t is in
    seconds; a log in seconds has none."""
    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.t = np.round(d.t * 10.0, 6)
    p = tmp_path / "slow.csv"
    write_log(p, log)
    rep = tmp_path / "r.json"
    r = run_cli("retarget", RIGS["cmu"], str(p), "-o", str(tmp_path / "o.bvh"), "--report", str(rep), "-q",
                "--no-fingers", "--fps", "3", "--tpose-at", str(T_PRESS1 * 10), "--capture-at", str(T_PRESS2 * 10))
    assert r.returncode == 0, r.stderr
    said = [w for w in json.loads(rep.read_text())["warnings"] if "is the log's t in seconds" in w]
    assert len(said) == 1 and "head 9 Hz" in said[0] and r.stderr.count("is the log's t in seconds") == 1
    assert "not tracked for" not in r.stderr, r.stderr  # its every interval is not a device lost
    r = run_cli("retarget", RIGS["cmu"], cmu_log_path, "-o", str(tmp_path / "p.bvh"), "-q", "--no-fingers")
    assert r.returncode == 0 and "in seconds" not in r.stderr


def _retargeted(tmp_path, logs: dict[str, str], *flags: str) -> dict[str, tuple[dict, str]]:
    """Each log retargeted onto the CMU rig (exit 0 asserted): its report and its stderr, by name."""
    out = {}
    for name, log in logs.items():
        rep = tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["cmu"], log, "-o", str(tmp_path / f"{name}.bvh"), "-q", "--report", str(rep),
                    *flags)
        assert r.returncode == 0, r.stderr
        out[name] = (json.loads(rep.read_text()), r.stderr)
    return out


def test_a_log_with_a_recorders_own_columns_is_retargeted_and_says_what_it_read_past(cmu_log_path, tmp_path):
    """A recorder's own extra columns were refused ("unknown column(s)"): they are read past, and
    stderr and the report's warnings name them; the retarget is the same as without them."""
    lines = open(cmu_log_path, encoding="utf-8").read().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("t,"))
    extra = lines[:k] + [lines[k] + ",vx,frame"] + [line + ",0.0,1" for line in lines[k + 1:]]
    path = tmp_path / "extra.csv"
    path.write_text("\n".join(extra) + "\n", encoding="utf-8")
    reports = _retargeted(tmp_path, {"plain": cmu_log_path, "extra": str(path)})
    (plain, _), (ext, err) = reports["plain"], reports["extra"]
    assert "avatargo: warning: extra.csv: columns read past (not a tracker log's): vx, frame" in err, err
    assert any("columns read past" in w for w in ext["warnings"])
    # a warning about this log, not about the calibration another log may reuse
    assert not any("columns read past" in w for w in ext["calibration"]["warnings"]), ext["calibration"]["warnings"]
    assert ext["residual_cm"] == plain["residual_cm"] and ext["scale"] == plain["scale"]


def test_a_device_lost_for_seconds_is_named_once(cmu_log_path, tmp_path):
    """A foot tracker occluded for 3 s (its rows missing) or marked lost (valid=0) for 2 s: the run
    went on without a word; it still goes on, and one warning names the role, the device and the
    stretch, on stderr and in the report; the log as recorded gets none."""
    dev = device_lost(cmu_log_path, str(tmp_path / "gap.csv"), 10.0, 13.0)  # a foot's tracker
    device_lost(cmu_log_path, str(tmp_path / "lost.csv"), 10.0, 12.0, invalid=True, device=dev)
    logs = {"plain": cmu_log_path, "gap": str(tmp_path / "gap.csv"), "lost": str(tmp_path / "lost.csv")}
    said = {name: ([w for w in rep["warnings"] if "not tracked for" in w], err.count("not tracked for"))
            for name, (rep, err) in _retargeted(tmp_path, logs, "--no-fingers", "--fps", "10").items()}
    assert said["plain"] == ([], 0), said["plain"]
    for name, seconds in (("gap", 3.0), ("lost", 2.0)):
        ws, n_err = said[name]
        assert len(ws) == 1 and n_err == 1, said[name]
        assert f"device {dev} not tracked for " in ws[0] and "1 stretch over 0.5 s" in ws[0], ws[0]
        got = float(ws[0].split("not tracked for ")[1].split(" s")[0])
        assert abs(got - seconds) < 0.05, ws[0]


@pytest.mark.parametrize(("step", "lost", "invalid"), [
    ("capture", (T_PRESS2 - 1.5, T_PRESS2 + 0.5), False), ("capture", (T_PRESS2 - 1.5, T_PRESS2 + 0.5), True),
    ("T-pose", (0.0, T_PRESS1 + 0.6), False)])
def test_a_device_lost_at_a_press_is_refused_and_the_run_says_what_to_do(cmu_log_path, tmp_path, step, lost,
                                                                         invalid):
    """A foot tracker lost at the capture (occluded, its rows missing, or marked valid=0) had its
    offset measured from a pose held or interpolated from seconds away: its foot then stood 10 cm
    off through the whole take, with a warning about lost tracking only. A tracker switched on
    after the T-pose press was identified from where it was seconds later. Each is one line naming
    the device and the flag to pass, exit 2, nothing written."""
    path = str(tmp_path / "lost.csv")
    dev = device_lost(cmu_log_path, path, *lost, invalid=invalid)
    out = tmp_path / "o.bvh"
    r = run_cli("retarget", RIGS["cmu"], path, "-o", str(out), "-q", "--no-fingers")
    _one_error_line(r, f"{dev} (no valid sample ")
    line = r.stderr.strip()
    assert f"was not tracked at the {step} (" in line, line
    assert ("--capture-at SEC" if step == "capture" else "--tpose-at SEC") in line, line
    if step == "capture":
        assert "foot device" in line, line  # by role: the T-pose has identified it
    assert not out.exists()


def test_a_hiccup_at_the_capture_is_interpolated_over(cmu_log_path, tmp_path):
    """SteamVR's own hiccups are shorter than half a second: a foot tracker missing for 0.3 s at
    the capture is interpolated over, and its offset is the one the uninterrupted log gives, within
    a millimetre."""
    path = str(tmp_path / "hiccup.csv")
    device_lost(cmu_log_path, path, T_PRESS2 - 0.25, T_PRESS2 + 0.05)
    reports = _retargeted(tmp_path, {"plain": cmu_log_path, "hiccup": path}, "--no-fingers", "--fps", "10")
    plain, hiccup = (reports[k][0]["calibration"]["offsets"] for k in ("plain", "hiccup"))
    for role in plain:
        d = np.subtract(plain[role]["position"], hiccup[role]["position"])
        assert np.linalg.norm(d) < 1e-3, (role, d)


def test_a_log_with_base_stations_is_retargeted_and_says_which_it_read_past(cmu_log_path, tmp_path):
    """A log that also holds the base stations' rows (a recorder that logs every tracked device) was
    refused; it retargets as the log without them, and stderr and the report name the stations."""
    lines = open(cmu_log_path, encoding="utf-8").read().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("t,"))
    mixed = lines[:k + 1]
    for line in lines[k + 1:]:
        mixed.append(line)
        if line.split(",")[1] == lines[k + 1].split(",")[1]:  # with the first device's samples
            mixed.append(line.split(",", 1)[0] + ",LHB-4F2A,TrackedDeviceClass_TrackingReference,,2,2.6,-2,0,0,0,0,1,,")
    path = tmp_path / "stations.csv"
    path.write_text("\n".join(mixed) + "\n", encoding="utf-8")
    reports = _retargeted(tmp_path, {"plain": cmu_log_path, "stations": str(path)})
    (plain, _), (st, err) = reports["plain"], reports["stations"]
    rows = sum(",LHB-4F2A," in s for s in mixed)
    said = f"stations.csv: base stations read past (they track the devices, not the body): LHB-4F2A ({rows} rows)"
    assert rows > 100 and f"avatargo: warning: {said}" in err, err
    assert said in st["warnings"], st["warnings"]
    assert st["residual_cm"] == plain["residual_cm"] and st["scale"] == plain["scale"]


@pytest.mark.parametrize("case", ["-o is the rig", "-o is the rig by another path", "--report is the bone map",
                                  "batch: an output is a rig", "synth: -o is the clip", "synth: -o is the avatar"])
def test_an_output_that_would_overwrite_an_input_is_refused(cmu_log_path, tmp_path, case):
    """``retarget hero.fbx take.csv -o hero.fbx`` replaced the user's rig with the baked take, without
    a word (and a .blend character, with everything else in that file). Every output that is one of
    the run's inputs is refused before anything runs: the input is left byte for byte."""
    import hashlib
    import shutil

    rig = tmp_path / "hero.fbx"
    shutil.copy(RIGS["mixamo"], rig)
    bone_map = tmp_path / "bones.json"
    bone_map.write_text("{}")
    clip = tmp_path / "clip.bvh"
    shutil.copy(CMU_CLIP, clip)
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (rig, bone_map, clip)}
    if case == "-o is the rig":
        r = run_cli("retarget", str(rig), cmu_log_path, "-o", str(rig), "-q")
        needle = "hero.fbx: the output (-o) would overwrite the rig; write it to another file"
    elif case == "-o is the rig by another path":
        r = run_cli("retarget", str(rig), cmu_log_path, "-o", "./hero.fbx", "-q", cwd=str(tmp_path))
        needle = "./hero.fbx: the output (-o) would overwrite the rig"
    elif case == "--report is the bone map":
        r = run_cli("retarget", str(rig), cmu_log_path, "-o", str(tmp_path / "o.bvh"), "--bone-map", str(bone_map),
                    "--report", str(bone_map), "-q")
        needle = "bones.json: the report would overwrite the bone map"
    elif case == "synth: -o is the clip":  # (it replaced the mocap clip with the log made from it)
        r = run_cli("synth", str(clip), "-o", str(clip), "--seconds", "2")
        needle = "clip.bvh: the log (-o) would overwrite the clip; write it to another file"
    elif case == "synth: -o is the avatar":
        r = run_cli("synth", str(clip), "--avatar", str(rig), "-o", str(rig), "--seconds", "2")
        needle = "hero.fbx: the log (-o) would overwrite the avatar"
    else:
        log = tmp_path / "hero.csv"
        shutil.copy(cmu_log_path, log)
        r = run_cli("batch", str(rig), str(log), "-o", str(tmp_path), "--format", "fbx", "-q")
        needle = "hero.fbx: an output would overwrite the rig hero.fbx"
    _one_error_line(r, needle)
    assert {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in (rig, bone_map, clip)} == before
    assert not (tmp_path / "o.bvh").exists()


def test_json_files_saved_with_a_byte_order_mark_are_read_and_a_rig_given_as_one_is_named(cmu_log_path, tmp_path):
    """An editor's UTF-8 with a byte-order mark was "not valid JSON: Unexpected UTF-8 BOM"; a rig
    given as the calibration said "'utf-8' codec can't decode byte 0xe8 in position 23"."""
    from avatargo_addon.core.files import load_bone_map

    p = tmp_path / "bones.json"
    p.write_bytes(b"\xef\xbb\xbf" + json.dumps({"left_hand": "mixamorig:LeftHand"}).encode())
    assert load_bone_map(str(p)) == {"left_hand": "mixamorig:LeftHand"}
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "o.bvh"), "--calibration",
                RIGS["mixamo"], "-q")
    _one_error_line(r, "mh_mixamo.fbx: not a calibration (JSON text): byte ")
    assert not (tmp_path / "o.bvh").exists()


def test_a_capture_at_the_wrong_moment_is_warned_of(cmu_log_path, tmp_path):
    """``--capture-at`` in the middle of the motion: the offsets are taken with the person not in
    the avatar, so the wrists stay tens of centimetres from their controllers. That ran without a
    word; now a warning names the effectors and how far they are, on stderr and in the report. The
    log's own presses give no such warning."""
    reports = {}
    for name, extra in (("wrong", ["--tpose-at", f"{T_PRESS1}", "--capture-at", f"{T_PRESS2 + 5.5}"]), ("right", [])):
        rep = tmp_path / f"{name}.json"
        r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / f"{name}.bvh"), "--report", str(rep),
                    "-q", *extra)
        assert r.returncode == 0, r.stderr
        reports[name] = (json.loads(rep.read_text()), r.stderr)
    wrong, err = reports["wrong"]
    far = [w for w in wrong["warnings"] if w.startswith("the avatar does not follow its devices (")]
    assert len(far) == 1 and "the T-pose or the capture was taken at the wrong moment" in far[0], wrong["warnings"]
    assert far[0] in err
    worst = max(wrong["residual_cm"][k]["mean"] for k in ("left_wrist", "right_wrist"))
    assert worst > 5.0 and f"{worst:.0f} cm" in far[0], (worst, far[0])
    right, err = reports["right"]
    assert not any("does not follow" in w for w in right["warnings"]) and "does not follow" not in err


def test_fixed_offsets_gap_is_blamed_on_the_fixed_offsets(cmu_log_path, tmp_path):
    """``--offsets fixed`` is the paper's baseline: its offsets are a generic body's, so the avatar's
    wrists and ankles end centimetres from their devices on a good log. The warning then says that
    (the demo runs it), not that the T-pose or the capture was taken at the wrong moment."""
    rep = tmp_path / "fixed.json"
    r = run_cli("retarget", RIGS["mixamo"], cmu_log_path, "-o", str(tmp_path / "fixed.bvh"), "--report", str(rep),
                "-q", "--offsets", "fixed")
    assert r.returncode == 0, r.stderr
    report = json.loads(rep.read_text())
    worst = max(report["residual_cm"][k]["mean"] for k in ("left_wrist", "right_wrist", "left_ankle", "right_ankle"))
    far = [w for w in report["warnings"] if w.startswith("the avatar does not follow its devices (")]
    assert worst > 5.0 and len(far) == 1, (worst, report["warnings"])
    assert "--offsets fixed (the paper's baseline)" in far[0] and "wrong moment" not in far[0], far[0]
    assert far[0] in r.stderr
