"""Tracker log format v1: exact round trip, holding invalid samples, every bad input named."""
import re

import numpy as np
import pytest

from avatargo_addon.core.errors import LogFormatError
from avatargo_addon.core.logio import read_log, write_log
from avatargo_addon.core.sampling import sample_track

HEADER = "# avatargo-log: 1\nt,device,class,role,px,py,pz,qw,qx,qy,qz,valid,trigger,grip\n"


def write(tmp_path, text, name="log.csv"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return str(p)


def test_round_trip_is_exact(tmp_path, cmu_log_path):
    log = read_log(cmu_log_path, require_full_set=True)
    out = tmp_path / "again.csv"
    write_log(out, log)
    again = read_log(out)
    assert list(again.devices) == list(log.devices)
    assert again.meta == log.meta
    for k, d in log.devices.items():
        e = again.devices[k]
        for f in ("t", "p", "q", "valid"):
            assert np.array_equal(getattr(d, f), getattr(e, f)), (k, f)
        assert (d.cls, d.role) == (e.cls, e.role)
        if d.trigger is not None:
            assert np.array_equal(d.trigger, e.trigger, equal_nan=True)
    assert out.read_text() == open(cmu_log_path).read()


def test_devices_at_different_rates_and_non_unit_quaternions(tmp_path):
    text = HEADER + "\n".join([
        "0.0,A,tracker,,0,1,0,2,0,0,0,1,,",
        "0.004,B,tracker,,1,1,0,1,0,0,0,1,,",
        "0.011,A,tracker,,0,1,1,0,0,0,3,1,,",
    ]) + "\n"
    log = read_log(write(tmp_path, text))
    a = log.devices["A"]
    assert a.n == 2 and log.devices["B"].n == 1
    assert np.allclose(np.linalg.norm(a.q, axis=1), 1.0)
    assert np.allclose(a.q[0], [1, 0, 0, 0]) and np.allclose(a.q[1], [0, 0, 0, 1])


def test_invalid_samples_hold_the_last_valid_pose(tmp_path):
    text = HEADER + "\n".join([
        "0.0,A,tracker,,0,1,0,1,0,0,0,1,,",
        "0.1,A,tracker,,1,1,0,1,0,0,0,1,,",
        "0.2,A,tracker,,9,9,9,1,0,0,0,0,,",
        "0.3,A,tracker,,3,1,0,1,0,0,0,1,,",
    ]) + "\n"
    log = read_log(write(tmp_path, text))
    p, _, held = sample_track(log.devices["A"].in_blender(), np.array([0.05, 0.1, 0.25, 0.3]))
    # SteamVR x stays x in Blender
    assert np.allclose(p[:, 0], [0.5, 1.0, 1.0, 3.0])
    assert held.tolist() == [False, False, True, False]


BAD = {
    "empty": ("", "empty file"),
    "no_version": ("t,device\n", "first line must be '# avatargo-log: 1'"),
    "version_2": ("# avatargo-log: 2\nt\n", "unsupported log version '2'"),
    "missing_column": (
        "# avatargo-log: 1\nt,device,class,px,py,pz,qw,qx,qy\n0,A,hmd,0,0,0,1,0,0\n",
        ":2: missing column(s): qz",
    ),
    "typo_column": (
        "# avatargo-log: 1\nt,device,class,px,py,pz,qw,qx,qy,q_z\n",
        ":2: missing column(s): qz (and unknown ones: q_z)",
    ),
    "no_version_partial_header": ("t,device,class,px\n0,A,hmd,0\n", "first line must be '# avatargo-log: 1'"),
    # a spreadsheet saving "CSV" where the list separator is not a comma
    "semicolons": (HEADER.replace(",", ";") + "0;A;hmd;;0;0;0;1;0;0;0;1;;\n", ":2: the columns are separated by ';'"),
    "tabs": (HEADER.replace(",", "\t") + "0\tA\thmd\t\t0\t0\t0\t1\t0\t0\t0\t1\t\t\n",
             ":2: the columns are separated by tabs"),
    "bad_number": (HEADER + "0,A,hmd,,0,abc,0,1,0,0,0,1,,\n", ":3: column 'py': cannot parse 'abc' as a number"),
    "nan": (
        HEADER + "0,A,hmd,,0,0,0,1,0,0,0,1,,\n0.1,A,hmd,,nan,0,0,1,0,0,0,1,,\n",
        ":4: column 'px': non-finite value 'nan'",
    ),
    "inf": (HEADER + "0,A,hmd,,0,0,inf,1,0,0,0,1,,\n", ":3: column 'pz': non-finite value 'inf'"),
    "zero_quat": (HEADER + "0,A,hmd,,0,0,0,0,0,0,0,1,,\n", ":3: zero quaternion"),
    "time_backwards": (
        HEADER + "1,A,hmd,,0,0,0,1,0,0,0,1,,\n0.5,A,hmd,,0,0,0,1,0,0,0,1,,\n",
        ":4: time goes backwards for device 'A'",
    ),
    "unknown_class": (HEADER + "0,A,phone,,0,0,0,1,0,0,0,1,,\n", ":3: unknown class 'phone'"),
    "only_base_stations": (HEADER + "0,LHB-1,TrackedDeviceClass_TrackingReference,,0,0,0,1,0,0,0,1,,\n",
                           "only base stations' rows (LHB-1): no HMD, controller or tracker"),
    "unknown_role": (HEADER + "0,A,hmd,nose,0,0,0,1,0,0,0,1,,\n", ":3: unknown role 'nose'"),
    "short_row": (HEADER + "0,A,hmd,,0,0,0,1,0\n", ":3: expected 14 fields, got 9"),
    # a copy or a recording that stopped part way through its last row
    "cut_short": (HEADER + "0,A,hmd,,0,0,0,1,0,0,0,1,,\n0.1,A,hmd,,0,0.0",
                  ":4: expected 14 fields, got 6 (the file's last line, which ends part way: is the file cut short?)"),
    "trigger_range": (HEADER + "0,A,controller,,0,0,0,1,0,0,0,1,1.5,\n", ":3: column 'trigger': 1.5 is outside 0..1"),
    "header_only": (HEADER, "no samples after the header"),
    # one row too long and the next too short: the totals agree, the lines do not
    # rows that end in a comma, one of them with a value there: nothing is read past unsaid
    "a_field_past_the_end": (HEADER + "0,A,hmd,,0,0,0,1,0,0,0,1,,,\n0.1,A,hmd,,0,0,0,1,0,0,0,1,,,7\n",
                             ":3: expected 14 fields, got 15"),
    # a writer in a locale whose decimal mark is a comma: the hint says so
    "decimal_comma": (HEADER + "0,5,A,hmd,,0,0,0,1,0,0,0,1,,\n",
                      (":3: expected 14 fields, got 15 ('0,5' in column 't': numbers written with a decimal comma? "
                       "a tracker log writes 0.5)")),
    "decimal_commas": (HEADER + "0,5,A,hmd,,0,1,1,5,0,2,1,0,0,0,1,,\n",
                       ":3: expected 14 fields, got 18 ('0,5' in column 't'"),
    "hidden_misalignment": (
        HEADER + "0,A,hmd,,0,0,0,1,0,0,0,1,,,\n0.1,A,hmd,0,0,0,1,0,0,0,1,,\n",
        ":3: expected 14 fields, got 15",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_named_with_file_and_line(tmp_path, case):
    text, expect = BAD[case]
    path = write(tmp_path, text, f"{case}.csv")
    with pytest.raises(LogFormatError) as ei:
        read_log(path)
    msg = str(ei.value)
    assert msg.startswith(path), msg
    assert expect in msg, msg
    assert "\n" not in msg
    if case != "cut_short":
        assert "cut short" not in msg, msg


@pytest.mark.parametrize("encoding", ["utf-8", "utf-16"])
@pytest.mark.parametrize("ends", ["part way", "with a line end"])
def test_a_short_last_row_is_called_cut_short_only_when_the_file_ends_inside_it(tmp_path, encoding, ends):
    text = HEADER + "0,A,hmd,,0,0,0,1,0,0,0,1,,\n0.1,A,hmd,,0,0.0" + ("\n" if ends == "with a line end" else "")
    p = tmp_path / "take.csv"
    p.write_text(text, encoding=encoding)
    with pytest.raises(LogFormatError) as ei:
        read_log(str(p))
    assert ":4: expected 14 fields, got 6" in str(ei.value)
    assert ("is the file cut short?" in str(ei.value)) == (ends == "part way"), str(ei.value)


ROWS = ["0.0,A,hmd,,0,1.6,0,1,0,0,0,1,,", "0.1,A,hmd,,0.5,1.6,0,0.7071068,0,0.7071068,0,0,,",
        "0.0,C,controller,left_hand,0.3,1.2,0,1,0,0,0,1,0.25,1"]


@pytest.mark.parametrize("how", ["extra columns", "pandas' index", "quoted", "no version line", "capitals",
                                 "a comma ending every line", "a comma ending every row", "quoted, commas ending rows"])
def test_logs_a_recorder_of_ones_own_writes_are_read_the_same(tmp_path, how):
    """What other recorders write around the same samples: their own extra columns (velocities) and
    pandas' unnamed index are read past and named (a warning in retarget); quoted fields and names
    (pandas' QUOTE_ALL) are CSV; a header row without the version line is version 1's; the
    table's names in capitals (``T,Device,PX``, refused as ten missing columns) are its names; a
    writer that ends every line (or every row) with a comma adds no column (its empty last field
    was "expected 14 fields, got 15", or in the header "an unnamed one (pandas' index?)")."""
    names = HEADER.splitlines()[1].split(",")
    if how == "extra columns":
        text = HEADER.replace(",grip", ",grip,vx,frame") + "".join(r + ",0.1,7\n" for r in ROWS)
        ignored = ["vx", "frame"]
    elif how == "pandas' index":
        text = HEADER.replace("\nt,", "\n,t,") + "".join(f"{k},{r}\n" for k, r in enumerate(ROWS))
        ignored = ["an unnamed one (pandas' index? write with index=False)"]
    elif how == "quoted":
        text = HEADER.splitlines()[0] + "\n" + ",".join(f'"{n}"' for n in names) + "\n" + "".join(
            ",".join(f'"{f}"' for f in r.split(",")) + "\n" for r in ROWS)
        ignored = []
    elif how.startswith("a comma ending"):
        head = HEADER.replace(",grip", ",grip,") if how.endswith("line") else HEADER
        text = head + "".join(r + ",\n" for r in ROWS)
        ignored = []
    elif how == "quoted, commas ending rows":
        text = HEADER + "".join(",".join(f'"{f}"' for f in r.split(",")) + ",\n" for r in ROWS)
        ignored = []
    elif how == "capitals":
        text = HEADER.replace(",".join(names), ",".join(n.title() if k % 2 else n.upper() for k, n in enumerate(names)))
        text += "".join(r + "\n" for r in ROWS)
        ignored = []
    else:
        text = "".join(line + "\n" for line in HEADER.splitlines()[1:] + ROWS)
        ignored = []
    want = read_log(write(tmp_path, HEADER + "".join(r + "\n" for r in ROWS), "plain.csv"))
    got = read_log(write(tmp_path, text))
    assert got.ignored_columns == ignored and want.ignored_columns == []
    assert list(got.devices) == list(want.devices) == ["A", "C"]
    for k, d in want.devices.items():
        g = got.devices[k]
        assert (g.cls, g.role) == (d.cls, d.role)
        for a in ("t", "p", "q", "valid", "trigger", "grip"):
            x, y = getattr(g, a), getattr(d, a)
            assert (x is None and y is None) or np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (k, a)


def test_a_utf16_log_is_read_and_a_binary_file_is_named(tmp_path):
    """Windows PowerShell's Out-File writes UTF-16 with a byte-order mark and CRLF: read as the UTF-8
    log. A binary file given as a log (a rig, say) is named as one, not "not UTF-8 text (byte 24)"."""
    text = HEADER + "".join(r + "\n" for r in ROWS)
    want = read_log(write(tmp_path, text, "plain.csv"))
    u16 = tmp_path / "u16.csv"
    u16.write_bytes(text.replace("\n", "\r\n").encode("utf-16"))
    got = read_log(str(u16))
    assert list(got.devices) == list(want.devices)
    for k, d in want.devices.items():
        assert np.array_equal(got.devices[k].p, d.p) and np.array_equal(got.devices[k].q, d.q)
    binary = tmp_path / "rig.fbx"
    binary.write_bytes(b"Kaydara FBX Binary  \x00\x1a\x00\xe8\x1c\x00\x00" + bytes(range(256)))
    with pytest.raises(LogFormatError, match=r"rig\.fbx: a binary file, not a tracker log"):
        read_log(str(binary))


def test_too_few_devices(tmp_path):
    text = HEADER + "0,H,hmd,,0,1.6,0,1,0,0,0,1,,\n0,C1,controller,,0,1,0,1,0,0,0,1,0,0\n"
    with pytest.raises(
        LogFormatError,
        match="too few devices: needs 1 hmd, 2 controllers, 3 trackers; found 1 hmd, 1 controllers, 0 trackers",
    ):
        read_log(write(tmp_path, text), require_full_set=True)


def _same_log(a, b):
    assert list(a.devices) == list(b.devices) and a.meta == b.meta
    for k, d in a.devices.items():
        e = b.devices[k]
        assert (d.cls, d.role) == (e.cls, e.role)
        for f in ("t", "p", "q", "valid", "trigger", "grip", "lines"):
            x, y = getattr(d, f), getattr(e, f)
            assert (x is None and y is None) or np.array_equal(x, y, equal_nan=True), (k, f)


def test_a_long_log_read_in_parallel_is_the_same_log(tmp_path, cmu_log_path, monkeypatch):
    """``read_log(workers=3)`` parses a long log's parts in spawned processes: the same arrays, the
    same device order (a device that first appears in a later part included), the same errors."""
    import avatargo_addon.core.logio as logio

    serial = read_log(cmu_log_path)
    monkeypatch.setattr(logio, "PARALLEL_READ_BYTES", 1000)  # the real log is far below two million rows
    monkeypatch.setattr(logio, "PARALLEL_HEAD_START_CHARS", 0)
    rows_here = []  # the rows this process parses itself
    real = logio._parse_rows
    monkeypatch.setattr(logio, "_parse_rows", lambda *a: rows_here.append(len(a[3])) or real(*a))
    lines = open(cmu_log_path, encoding="utf-8").read().split("\n")
    body = [i for i, s in enumerate(lines) if s and not s.startswith("#")][1:]
    assert len(body) > 3000
    rows_here.clear()
    _same_log(serial, read_log(cmu_log_path, workers=3))
    assert 0.3 < sum(rows_here) / len(body) < 0.36  # a third here, two in spawned processes
    # a late device: its first row in the last third of the file
    late = lines[:]
    j = body[-10]
    late[j] = late[j].split(",", 2)[0] + ",LATE," + late[j].split(",", 2)[2]
    p = write(tmp_path, "\n".join(late), "late.csv")
    a, b = read_log(p), read_log(p, workers=3)
    assert list(b.devices)[-1] == "LATE"
    _same_log(a, b)
    # Windows line ends (the text is not the file's bytes: the parts are sent to the workers)
    p = tmp_path / "crlf.csv"
    p.write_bytes("\r\n".join(lines).encode("utf-8"))
    rows_here.clear()
    _same_log(serial, read_log(str(p), workers=3))
    assert 0.3 < sum(rows_here) / len(body) < 0.36
    # blank lines (skipped, the rows keeping their line numbers): read in one
    blank = lines[:]
    blank.insert(body[-15], "")
    p = write(tmp_path, "\n".join(blank), "blank.csv")
    _same_log(read_log(p), read_log(p, workers=3))
    # a bad value in the last part: the serial reader's message, line and all
    bad = lines[:]
    j = body[-20]
    f = bad[j].split(",")
    f[5] = "1.2.3"
    bad[j] = ",".join(f)
    p = write(tmp_path, "\n".join(bad), "bad.csv")
    with pytest.raises(LogFormatError) as e1:
        read_log(p)
    with pytest.raises(LogFormatError) as e2:
        read_log(p, workers=3)
    assert str(e1.value) == str(e2.value) and f":{j + 1}: column 'py'" in str(e2.value)


def _with_base_stations(lines: list[str], every: int) -> list[str]:
    """The log's lines with two base stations' rows after every ``every``-th body row, their poses
    as a recorder may write a base station's (no rotation, a word for a value)."""
    out, body = [], False
    for k, line in enumerate(lines):
        out.append(line)
        if line.startswith("t,"):
            body = True
        elif body and line and k % every == 0:
            t = line.split(",", 1)[0]
            out += [f"{t},LHB-1,TrackedDeviceClass_TrackingReference,,1,2.5,0,0,0,0,0,1,,",
                    f"{t},LHB-2,trackingreference,,off,2.5,-3,1,0,0,0,0,,"]
    return out


def test_base_stations_rows_are_read_past_serial_and_parallel(tmp_path, cmu_log_path, monkeypatch):
    """A recorder that logs every tracked device writes the base stations too: their rows were
    refused; now they are read past unparsed (their values may be anything), the log is the same
    as without them, its rows keep their own line numbers, and the log says which it left out.
    Read serially and in parallel; a bad row among them still names its own line."""
    import avatargo_addon.core.logio as logio

    plain = read_log(cmu_log_path)
    lines = open(cmu_log_path, encoding="utf-8").read().split("\n")
    mixed = _with_base_stations(lines, 7)
    p = write(tmp_path, "\n".join(mixed), "mixed.csv")
    monkeypatch.setattr(logio, "PARALLEL_READ_BYTES", 1000)
    monkeypatch.setattr(logio, "PARALLEL_HEAD_START_CHARS", 0)
    for workers in (1, 3):
        got = read_log(p, workers=workers)
        assert list(got.devices) == list(plain.devices)
        for k, d in plain.devices.items():
            e = got.devices[k]
            for f in ("t", "p", "q", "valid", "trigger", "grip"):
                x, y = getattr(d, f), getattr(e, f)
                assert (x is None and y is None) or np.array_equal(x, y, equal_nan=True), (workers, k, f)
            # each row's line is its own in the new file
            assert all(mixed[n - 1].split(",")[1] == k for n in e.lines.tolist()), (workers, k)
        n_base = sum(",LHB-1," in s for s in mixed)
        assert n_base > 500 and got.skipped_devices == {"LHB-1": n_base, "LHB-2": n_base}, got.skipped_devices
    assert plain.skipped_devices == {}
    bad = mixed[:]
    j = max(i for i, s in enumerate(bad) if ",LHB-2," in s) - 5
    assert ",LHB-" not in bad[j]
    f = bad[j].split(",")
    f[4] = "1.2.3"
    bad[j] = ",".join(f)
    p = write(tmp_path, "\n".join(bad), "bad.csv")
    for workers in (1, 3):
        with pytest.raises(LogFormatError, match=f":{j + 1}: column 'px': cannot parse '1.2.3'"):
            read_log(p, workers=workers)


def test_openvr_class_names_read_as_the_logs_own(tmp_path):
    """A recorder of one's own writing OpenVR's device classes (any case, with or without the
    ``TrackedDeviceClass_`` prefix) reads as hmd, controller and tracker."""
    rows = [("TrackedDeviceClass_HMD", "hmd"), ("Controller", "controller"), ("GenericTracker", "tracker"),
            ("TRACKEDDEVICECLASS_GENERICTRACKER", "tracker"), ("generic_tracker", "tracker")]
    text = HEADER + "".join(f"0,D{k},{c},,0,1,0,1,0,0,0,1,,\n" for k, (c, _) in enumerate(rows))
    log = read_log(write(tmp_path, text, "openvr.csv"))
    assert [log.devices[f"D{k}"].cls for k in range(len(rows))] == [want for _, want in rows]


def test_valid_written_as_a_bool_reads_as_one_or_zero(tmp_path):
    text = HEADER + "0,A,hmd,,0,1,0,1,0,0,0,True,,\n0.1,A,hmd,,0,1,0,1,0,0,0,false,,\n0.2,A,hmd,,0,1,0,1,0,0,0,1,,\n"
    assert read_log(write(tmp_path, text, "bools.csv")).devices["A"].valid.tolist() == [True, False, True]
    with pytest.raises(LogFormatError, match="expected 1 or 0"):
        read_log(write(tmp_path, HEADER + "0,A,hmd,,0,1,0,1,0,0,0,maybe,,\n", "maybe.csv"))


def _through_a_pipe(text: str, fn):
    """``fn(path)`` on a pipe that a writer thread fills with ``text``, as a shell's
    ``<(zcat take.csv.gz)`` hands the tool (a path that can be read only once)."""
    import contextlib
    import os
    import threading

    r, w = os.pipe()

    def feed():
        with contextlib.suppress(BrokenPipeError), os.fdopen(w, "wb") as fh:  # the reader may stop early
            fh.write(text.encode("utf-8"))

    th = threading.Thread(target=feed)
    th.start()
    try:
        return fn(f"/dev/fd/{r}")
    finally:
        th.join()
        os.close(r)


def test_a_log_through_a_pipe_reads_as_the_file_and_its_errors_name_the_line(tmp_path, cmu_log_path, monkeypatch):
    """A pipe is read once: the second pass over a bad log (for its line's message) uses the text
    already read, not an empty re-read ("empty file"); a long one parsed in parallel likewise."""
    import avatargo_addon.core.logio as logio

    text = open(cmu_log_path, encoding="utf-8").read()
    _same_log(read_log(cmu_log_path), _through_a_pipe(text, read_log))
    cut = text[: len(text) // 3]
    cut = cut[: cut.rfind(",")]  # cut off in the middle of a row
    line = cut.count("\n") + 1
    p = write(tmp_path, cut, "cut.csv")
    with pytest.raises(LogFormatError) as from_file:
        read_log(p)
    with pytest.raises(LogFormatError) as from_pipe:
        _through_a_pipe(cut, read_log)
    assert f":{line}: expected 14 fields" in str(from_pipe.value)
    assert str(from_pipe.value).split(":", 1)[1] == str(from_file.value).split(":", 1)[1]
    monkeypatch.setattr(logio, "PARALLEL_READ_BYTES", 1000)
    monkeypatch.setattr(logio, "PARALLEL_HEAD_START_CHARS", 0)
    _same_log(read_log(cmu_log_path), _through_a_pipe(text, lambda path: read_log(path, workers=3)))
    with pytest.raises(LogFormatError) as parallel:
        _through_a_pipe(cut, lambda path: read_log(path, workers=3))
    assert f":{line}: expected 14 fields" in str(parallel.value)


def test_two_logs_joined_into_one_are_named_as_such_serial_and_parallel(tmp_path, cmu_log_path, monkeypatch):
    """``cat a.csv b.csv > c.csv`` gave "expected 14 fields, got 1" at the second log's first line
    (or "cannot parse 't' as a number" at a header row alone): the line now says what it is."""
    from avatargo_addon.core import logio

    lines = open(cmu_log_path, encoding="utf-8").read().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("t,"))
    monkeypatch.setattr(logio, "PARALLEL_READ_BYTES", 1000)
    for name, second, at in (("cat", lines, len(lines) + 1), ("header", lines[k:], len(lines) + 1)):
        p = write(tmp_path, "\n".join(lines + second) + "\n", f"{name}.csv")
        what = "a metadata line among the rows" if name == "cat" else "the header row again"
        for workers in (1, 3):
            with pytest.raises(LogFormatError, match=rf"{name}\.csv:{at}: {what}: two logs joined into one"):
                read_log(p, workers=workers)


@pytest.mark.parametrize(("factor", "needle"), [(1000.0, "11.11 apart (median), 90 Hz if t is in milliseconds"),
                                                (90.0, "1 apart (median), as frame numbers are"),
                                                (1e6, "11,111 apart (median), 90 Hz if t is in microseconds"),
                                                (3e4, "333.3 apart (median); t must be seconds")])
def test_a_log_whose_t_is_not_seconds_is_refused(tmp_path, factor, needle):
    """A recorder that wrote milliseconds made a take 1000 times as long (a 17 s log baked 510,000
    frames into a 285 MB .blend, with only a warning): every device sampled a second apart or more
    is no tracking, and the line says which unit t looks like."""
    t = np.arange(40) / 90.0 * factor

    def rows(times):
        return "".join(f"{float(x)!r},{d},tracker,,0,1,0,1,0,0,0,1,,\n" for x in times for d in ("A", "B"))

    with pytest.raises(LogFormatError, match=r"log\.csv: t is not in seconds: .*" + re.escape(needle)):
        read_log(write(tmp_path, HEADER + rows(np.round(t) if factor == 90.0 else t)))
    # the same at 2 Hz is read (the run warns: see test_bad_input), and so is a device with two samples
    assert read_log(write(tmp_path, HEADER + rows(t / factor * 45.0), "slow.csv")).devices["A"].t.size == 40
    two = "0,A,tracker,,0,1,0,1,0,0,0,1,,\n5,A,tracker,,0,1,0,1,0,0,0,1,,\n"
    assert read_log(write(tmp_path, HEADER + two, "two.csv")).devices["A"].t.size == 2
