"""Property-based fuzzing (hypothesis) of everything a user hands the tool: tracker logs, calibration
files, bone maps and the command line's flags. Whatever comes in, the outcome is a result or one
clear error (exit 2), never an internal error, a traceback, a numpy warning or a partial file.

The budgets are bounded so the suite stays quick; ``AVATARGO_FUZZ=N`` multiplies them. The suite's
run is derandomized (the same examples on every machine, so CI does not fail by chance on an input
no one has seen, and a failure it shows is the one you get locally); a run with ``AVATARGO_FUZZ``
set explores new random examples each time, which is how new faults are looked for.
"""
from __future__ import annotations

import json
import os
import warnings

import numpy as np
import pytest
from conftest import RIGS, run_cli
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from avatargo_addon.core.errors import AvatarGoError
from avatargo_addon.core.files import load_bone_map, load_calibration
from avatargo_addon.core.logio import read_log
from avatargo_addon.core.synth import T_PRESS2

EXPLORE = "AVATARGO_FUZZ" in os.environ
SCALE = int(os.environ.get("AVATARGO_FUZZ", "1"))
_COMMON = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
                   **({} if EXPLORE else {"derandomize": True, "database": None}))
FAST = settings(_COMMON, max_examples=300 * SCALE)
SLOW = settings(_COMMON, max_examples=12 * SCALE)

HEADER = "# avatargo-log: 1\nt,device,class,role,px,py,pz,qw,qx,qy,qz,valid,trigger,grip\n"
ROW = "{t},{d},{c},,{x},1.5,0.2,1,0,0,0,{v},{tr},\n"

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12),
                    st.sampled_from(["1e20", "1e300", "-0", " ", "", "nan", "inf", "0x10", "1,5", '"3"', "1_0"]))


def _clean(fn, *args):
    """Run ``fn``: a user's error is fine, anything else (and any RuntimeWarning) fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        try:
            return fn(*args)
        except AvatarGoError as exc:
            msg = str(exc)
    assert msg and "\n" not in msg, msg  # one line, saying something
    return None


@pytest.fixture(scope="module")
def log_text(cmu_log_path):
    with open(cmu_log_path, encoding="utf-8") as fh:
        return fh.read()


@FAST
@given(data=st.data())
def test_the_log_reader_never_fails_inside_on_mutated_logs(tmp_path, log_text, data):
    """A real log with a few bytes flipped, lines cut, duplicated or dropped."""
    head = log_text[:30000]
    raw = bytearray(head.encode())
    for _ in range(data.draw(st.integers(1, 8))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete", "swapline"]))
        i = data.draw(st.integers(0, len(raw) - 1))
        if op == "flip":
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=6))
        elif op == "delete":
            del raw[i : i + data.draw(st.integers(1, 40))]
        else:
            lines = bytes(raw).split(b"\n")
            j = data.draw(st.integers(0, len(lines) - 1))
            lines.insert(data.draw(st.integers(0, len(lines))), lines[j])
            raw = bytearray(b"\n".join(lines))
    p = tmp_path / "m.csv"
    p.write_bytes(bytes(raw))
    _clean(read_log, str(p))


@pytest.fixture(scope="module")
def bvh_text():
    """CMU 01_01's hierarchy and its first five frames."""
    from conftest import CMU_CLIP

    text = open(CMU_CLIP, encoding="utf-8").read()
    head, motion = text.split("MOTION", 1)
    frames = motion.strip().splitlines()[2:7]
    return head + "MOTION\nFrames: 5\nFrame Time: 0.008333\n" + "\n".join(frames) + "\n"


@FAST
@given(data=st.data())
def test_the_bvh_reader_never_fails_inside_on_mutated_clips(tmp_path, bvh_text, data):
    """A real clip with bytes flipped, inserted or deleted: read as a clip (a performer for synth,
    a skeleton for retarget) or refused in one line."""
    from avatargo_addon.core.bvh import guess_unit, read_bvh, rig_from_bvh
    from avatargo_addon.core.synth import Performer

    raw = bytearray(bvh_text.encode())
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "insert", "delete"]))
        i = data.draw(st.integers(0, len(raw) - 1))
        if op == "flip":
            raw[i] = data.draw(st.sampled_from(list(b"0123456789.-eE{} \nxyzXYZ") + [data.draw(st.integers(0, 255))]))
        elif op == "insert":
            raw[i:i] = data.draw(st.sampled_from([b"nan", b"1e400", b"9" * 12, b"{", b"}", b"\n", b"JOINT X\n"]))
        else:
            del raw[i : i + data.draw(st.integers(1, 30))]
    p = tmp_path / "m.bvh"
    p.write_bytes(bytes(raw))

    def use():
        clip = read_bvh(str(p))
        Performer.of(clip)
        rig_from_bvh(clip, guess_unit(clip)[1]).map()

    _clean(use)


@FAST
@given(values=st.lists(st.tuples(numbers, numbers, st.sampled_from(["0", "1", "", " 1", "2"]), numbers),
                       min_size=1, max_size=8),
       cls=st.sampled_from(["hmd", "controller", "tracker", "HMD", ""]))
def test_the_log_reader_never_fails_inside_on_odd_values(tmp_path, values, cls):
    text = HEADER + "".join(ROW.format(t=t, d="D1", c=cls, x=x, v=v, tr=tr) for t, x, v, tr in values)
    p = tmp_path / "v.csv"
    p.write_text(text)
    log = _clean(read_log, str(p))
    if log is not None:  # what is read is finite and bounded
        d = log.devices["D1"]
        assert np.isfinite(d.p).all() and np.isfinite(d.q).all() and (np.abs(d.p) <= 1000).all()


@FAST
@given(values=st.lists(st.tuples(numbers, numbers, st.sampled_from(["0", "1", "", " 1", "2"]), numbers),
                       min_size=1, max_size=8),
       stations=st.lists(st.tuples(st.integers(0, 8), numbers.filter(lambda v: "," not in str(v)), st.sampled_from(
           ["TrackedDeviceClass_TrackingReference", "trackingreference", " TrackingReference", "base_station"])),
           max_size=6))
def test_base_stations_rows_never_change_what_is_read(tmp_path, values, stations):
    """Base stations' rows, whatever their values, anywhere among the rows: the reader never fails
    inside, and reads (or refuses) what it reads (or refuses) without them. (A value with a comma
    in it is two fields: a row with too many is refused whatever its class, as CSV is read first.
    The one exception, left out: a comma inside a value in every row, where it cannot be told from
    a writer's comma ending every row, which the reader accepts as an empty last field; a station's
    row without it then ends that rule and the log is refused; see the README's log format.)"""
    assume(not all("," in str(x) for _, x, _, _ in values))
    rows = [ROW.format(t=t, d="D1", c="tracker", x=x, v=v, tr=tr) for t, x, v, tr in values]
    mixed = rows[:]
    for at, x, cls in sorted(stations, key=lambda s: s[0], reverse=True):
        mixed.insert(min(at, len(mixed)), ROW.format(t=x, d="LHB", c=cls, x=x, v="1", tr=""))
    results = []
    for name, body in (("plain", rows), ("mixed", mixed)):
        p = tmp_path / f"{name}.csv"
        p.write_text(HEADER + "".join(body))
        results.append(_clean(read_log, str(p)))  # None: refused in one line
    plain, mixed_log = results
    if plain is None or mixed_log is None:
        assert plain is None and mixed_log is None, (plain, mixed_log)
        return
    a, b = plain.devices["D1"], mixed_log.devices["D1"]
    assert np.array_equal(a.t, b.t) and np.array_equal(a.p, b.p) and np.array_equal(a.valid, b.valid)
    assert list(mixed_log.skipped_devices) == (["LHB"] if stations else [])


def _calibration(cmu_log_path) -> dict:
    from conftest import CMU_CLIP

    from avatargo_addon.core.batch import calibrate
    from avatargo_addon.core.bvh import guess_unit, read_bvh, rig_from_bvh
    from avatargo_addon.core.skeleton import compute_tpose

    clip = read_bvh(CMU_CLIP)
    rig = rig_from_bvh(clip, guess_unit(clip)[1])
    rig.map()
    return calibrate(read_log(cmu_log_path), rig, compute_tpose(rig)).to_json()


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.floats(), st.integers(), st.text(max_size=5)),
                           lambda kids: st.one_of(st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=5), kids,
                                                                                                max_size=4)),
                           max_leaves=12)


@FAST
@given(data=st.data())
def test_calibration_files_load_or_say_why(tmp_path, cmu_log_path, data):
    """A real calibration with keys dropped or replaced by any JSON value, or any JSON at all."""
    good = _calibration(cmu_log_path)
    if data.draw(st.booleans()):
        d = json.loads(json.dumps(good))
        for _ in range(data.draw(st.integers(1, 3))):
            path = [data.draw(st.sampled_from(sorted(d)))]
            node = d
            while isinstance(node.get(path[-1]), dict) and data.draw(st.booleans()) and node[path[-1]]:
                node = node[path[-1]]
                path.append(data.draw(st.sampled_from(sorted(node))))
            if data.draw(st.booleans()):
                del node[path[-1]]
            else:
                node[path[-1]] = data.draw(json_values)
    else:
        d = data.draw(json_values)
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(d))
    cal = _clean(load_calibration, str(p))
    if cal is not None:
        assert cal.scale > 0 and np.isfinite(cal.placement.centre).all()


@FAST
@given(d=json_values)
def test_bone_maps_load_or_say_why(tmp_path, d):
    p = tmp_path / "map.json"
    p.write_text(json.dumps(d))
    m = _clean(load_bone_map, str(p))
    assert m is None or all(isinstance(v, str) for v in m.values())


flag_values = st.one_of(st.sampled_from(["nan", "inf", "-inf", "0", "-1", "1e9", "abc", "", "-0.0", "2"]),
                        st.floats(allow_nan=False).map(repr), st.integers(-5, 10**6).map(str))
RETARGET_FLAGS = ["--fps", "--scale", "--tpose-at", "--capture-at", "--finger-curl"]
SYNTH_FLAGS = ["--seed", "--noise-mm", "--rate", "--seconds", "--unit"]


def _only_finished_files(folder, allowed: set[str]) -> None:
    left = set(os.listdir(folder)) - allowed
    assert not any(n.startswith(".avatargo-") or n.endswith(".part") for n in left), left


@SLOW
@given(flag=st.sampled_from(RETARGET_FLAGS), value=flag_values,
       choice=st.sampled_from(["--controller", "--grip-fit", "--offsets", "--finger-descent", "--curves", None]),
       cval=st.sampled_from(["wiimote", "", "INDEX", "palm", "fixed", "paper", "nan", "samples"]))
def test_every_retarget_flag_gives_a_result_or_one_line(tmp_path_factory, cmu_log_path, flag, value, choice, cval):
    d = tmp_path_factory.mktemp("fz")
    out = d / "out.bvh"
    args = ["retarget", RIGS["cmu"], cmu_log_path, "-o", str(out), "--report", str(d / "r.json"), "--no-fingers",
            "-q", flag, value] + ([choice, cval] if choice else [])
    r = run_cli(*args)
    assert r.returncode in (0, 2), r.stderr
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr and "Warning" not in r.stderr, r.stderr
    if r.returncode == 2:
        errors = [x for x in r.stderr.strip().splitlines() if "error" in x]
        assert len(errors) == 1, r.stderr
        assert not out.exists()
    _only_finished_files(d, {"out.bvh", "r.json"})


@SLOW
@given(flag=st.sampled_from(SYNTH_FLAGS), value=flag_values)
def test_every_synth_flag_gives_a_log_or_one_line(tmp_path_factory, flag, value):
    from conftest import CMU_CLIP

    d = tmp_path_factory.mktemp("fs")
    out = d / "s.csv"
    extra = [] if flag == "--seconds" else ["--seconds", "2"]
    r = run_cli("synth", CMU_CLIP, "-o", str(out), flag, value, *extra)
    assert r.returncode in (0, 2), r.stderr
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr, r.stderr
    if r.returncode == 0:
        assert read_log(str(out)).rows > 0
    else:
        assert not out.exists() and len(r.stderr.strip().splitlines()) == 1, r.stderr
    _only_finished_files(d, {"s.csv"})


LIVE_FLAGS = ["--ticks", "--rate", "--speed", "--tpose-at", "--capture-at", "--vmc-out", "--filter"]
BATCH_FLAGS = ["--workers", "--format", "--fps", "--scale", "--finger-curl"]


def _one_line_or_success(r, ok: tuple[int, ...] = (0,)) -> None:
    assert r.returncode in (*ok, 2), r.stderr
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr and "Warning" not in r.stderr, r.stderr
    if r.returncode == 2:
        assert len([x for x in r.stderr.strip().splitlines() if "error" in x]) == 1, r.stderr


@SLOW
@given(flag=st.sampled_from(LIVE_FLAGS), value=flag_values)
@example(flag="--ticks", value=str(int(T_PRESS2 * 90) + 2))  # found on CI: stopped just after the capture
def test_every_live_flag_drives_or_is_one_line(tmp_path_factory, cmu_log_path, flag, value):
    """``avatargo live`` on a replayed log (the add-on's tick, headless), one flag fuzzed."""
    d = tmp_path_factory.mktemp("fl")
    ticks = [] if flag == "--ticks" else ["--ticks", "60"]
    r = run_cli("live", RIGS["cmu"], "--replay", cmu_log_path, "--fast", "--no-fingers", flag, value, *ticks,
                "--record", str(d / "take.csv"))
    _one_line_or_success(r)
    if (d / "take.csv").exists():  # a recording is kept whole, even when its take is too short to bake
        assert read_log(str(d / "take.csv")).rows > 0
        assert r.returncode == 0 or "nothing was baked (the recording is kept: " in r.stderr, r.stderr
    _only_finished_files(d, {"take.csv", "take.calibration.json"})


@SLOW
@given(flag=st.sampled_from(BATCH_FLAGS), value=flag_values,
       out=st.sampled_from(["new", "a file", "no parent", "the logs' folder"]))
def test_every_batch_flag_and_output_folder_runs_or_is_one_line(tmp_path_factory, cmu_log_path, flag, value, out):
    """``avatargo batch`` with one flag fuzzed and ``-o`` a new folder, a file, a folder whose parent is
    missing, or the logs' own folder: the tasks run (exit 0, or 1 naming each failed task) or one line."""
    import shutil

    d = tmp_path_factory.mktemp("fb")
    shutil.copy(cmu_log_path, d / "take.csv")
    (d / "a file").write_bytes(b"mine")
    o = {"new": d / "out", "a file": d / "a file", "no parent": d / "nope" / "out", "the logs' folder": d}[out]
    r = run_cli("batch", RIGS["cmu"], str(d / "take.csv"), "-o", str(o), "--no-fingers", "-q", "--workers", "1",
                flag, value)
    _one_line_or_success(r, ok=(0, 1))
    assert (d / "a file").read_bytes() == b"mine" and (d / "take.csv").read_bytes() == open(cmu_log_path, "rb").read()
    if r.returncode == 1:  # each failed task named on stderr, the count on stdout
        assert "avatargo: error: take.csv: " in r.stderr and " 1 failed" in r.stdout, (r.stdout, r.stderr)


@pytest.fixture(scope="module")
def vmc_source():
    from test_vmc import free_port

    from avatargo_addon.core.vmc import VMCSource

    src = VMCSource(free_port())
    yield src
    src.close()


_osc_arg = st.one_of(st.integers(-2**31, 2**31 - 1), st.floats(allow_nan=True, allow_infinity=True, width=32),
                     st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=12),
                     st.booleans())


@FAST
@given(data=st.data())
def test_no_datagram_breaks_the_vmc_source(vmc_source, data):
    """Bytes that are no OSC, OSC with every argument type in every place, bundles of them: the
    source counts what it cannot use and never raises; what it returns is finite and unit."""
    from test_vmc import bundle, msg

    address = st.sampled_from(["/VMC/Ext/Hmd/Pos", "/VMC/Ext/Con/Pos/Local", "/VMC/Ext/Tra/Pos", "/VMC/Ext/T",
                               "/VMC/Ext/Con", "/VMC/Ext/OK", "/VMC/Ext/Bone/Pos", "/x", "/VMC/Ext/Tra/Pos/Other"])
    kind = data.draw(st.sampled_from(["bytes", "message", "bundle", "cut"]))
    if kind == "bytes":
        dgram = data.draw(st.binary(max_size=200))
    else:
        msgs = data.draw(st.lists(st.tuples(address, st.lists(_osc_arg, max_size=10)), min_size=1, max_size=4))
        dgram = msg(msgs[0][0], *msgs[0][1]) if kind == "message" else bundle(*[(a, *p) for a, p in msgs])
        if kind == "cut":
            dgram = dgram[: data.draw(st.integers(0, len(dgram)))]
    vmc_source._queue.append((0.0, dgram))
    s = vmc_source.poll()
    if s is not None:
        assert (np.abs(s.p) <= 1000.0).all() and np.allclose(np.linalg.norm(s.q, axis=1), 1.0)
        assert np.isfinite(s.t).all()
