"""Tracker log format, version 1: a reader and a writer (no bpy).

A log is UTF-8 CSV. Leading ``# key: value`` lines are metadata, the first being
``# avatargo-log: 1`` (a log without it whose first row is a full header is version 1). Then one
header row and one row per device per sample (other columns are read past and named in
:attr:`TrackerLog.ignored_columns`)::

    t,device,class,role,px,py,pz,qw,qx,qy,qz,valid,trigger,grip

``t`` seconds; ``device`` a stable id (the serial); ``class`` hmd | controller | tracker; ``role``
optional (head, left_hand, right_hand, waist, left_foot, right_foot or empty); ``px, py, pz`` metres
and ``qw..qz`` orientation, both in the SteamVR standing universe; ``valid`` 1/0 (default 1);
``trigger`` and ``grip`` 0..1 (controllers, optional). Devices may be sampled at different times.

Positions and orientations are kept here as written (SteamVR space); see
:mod:`avatargo_addon.core.conventions` for Blender space.
"""
from __future__ import annotations

import csv
import io
import os
import stat
from dataclasses import dataclass, field

import numpy as np

from .conventions import vr_to_blender_pos, vr_to_blender_quat
from .devices import CLASSES, DEVICE_ROLES, NEEDED, counts_text
from .errors import LogFormatError
from .files import other_separator, write_text_atomic
from .sampling import PoseTrack

#: compressed files a log may come in, by their first bytes (refused with what to do)
PACKED = ((b"\x1f\x8b", "gzip"), (b"PK\x03\x04", "zip"), (b"BZh", "bzip2"), (b"\xfd7zXZ\x00", "xz"),
          (b"7z\xbc\xaf\x27\x1c", "7-Zip"))
VERSION = "1"
REQUIRED_COLUMNS = ("t", "device", "class", "px", "py", "pz", "qw", "qx", "qy", "qz")
#: the bounds beyond which a value is refused: positions (metres from the play area's origin), the
#: components of a quaternion (written unit or close to it), times (seconds: a recorder's own
#: clock, SteamVR's since boot, or Unix time, whose seconds reach 1e10 in the year 2286; its
#: milliseconds, 1.8e12 today, are refused). float64 keeps Unix seconds to 0.24 us.
MAX_POSITION_M = 1000.0
MAX_QUATERNION = 1000.0
MAX_TIME_S = 1.0e10
ALL_COLUMNS = ("t", "device", "class", "role", "px", "py", "pz", "qw", "qx", "qy", "qz", "valid", "trigger", "grip")
#: the device classes a recorder of one's own may write, lower-cased: OpenVR's ETrackedDeviceClass
#: names (``TrackedDeviceClass_GenericTracker``), with or without their prefix
CLASS_ALIASES = {**{c: c for c in CLASSES}, **{
    f"{pre}{name}": cls for pre in ("", "trackeddeviceclass_")
    for name, cls in (("hmd", "hmd"), ("controller", "controller"), ("generictracker", "tracker"),
                      ("generic_tracker", "tracker"), ("tracker", "tracker"))}}
#: the classes of base stations (OpenVR's ``TrackedDeviceClass_TrackingReference``, in any case):
#: a recorder that logs every tracked device writes them too; they track the others, not the
#: body, so their rows are read past (not parsed: a base station's pose may be anything) and the
#: run says which were left out
BASE_STATION_CLASSES = frozenset(f"{pre}{name}" for pre in ("", "trackeddeviceclass_")
                                 for name in ("trackingreference", "tracking_reference", "base_station",
                                              "basestation"))
#: ``valid`` as a bool written by Python (OpenVR's ``bPoseIsValid``), in any case
VALID_ALIASES = {"true": "1", "false": "0"}
#: the ``source`` metadata of logs recorded by the live add-on (they are written line by line)
LIVE_SOURCE = "avatargo live"
#: the metadata key naming the controller model the user held (:data:`.fingers.CONTROLLERS`)
CONTROLLER_KEY = "controller_model"


@dataclass
class DeviceTrack:
    """The samples of one device, in time order. Arrays share the first axis (n samples)."""

    id: str
    cls: str
    role: str = ""
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    p: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    valid: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    trigger: np.ndarray | None = None
    grip: np.ndarray | None = None
    lines: np.ndarray | None = None  # source line numbers (1-based), for messages
    #: the Blender-space cache of :meth:`in_blender`; not an init field, so ``dataclasses.replace``
    #: (a filtered copy with other poses) starts without it instead of carrying the old poses
    _blender: PoseTrack | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def in_blender(self) -> PoseTrack:
        """The samples in Blender world space (converted once), for :mod:`.sampling`."""
        if self._blender is None:
            self._blender = PoseTrack(
                self.id, self.t, vr_to_blender_pos(self.p), vr_to_blender_quat(self.q), self.valid, self.trigger
            )
        return self._blender


@dataclass
class TrackerLog:
    """A whole log: metadata (ordered), devices keyed by id (in first-seen order)."""

    meta: dict[str, str]
    devices: dict[str, DeviceTrack]
    path: str = "<memory>"
    #: columns the reader read past (a recorder's own extras: not a tracker log's; not written back)
    ignored_columns: list[str] = field(default_factory=list)
    #: base stations whose rows the reader read past (:data:`BASE_STATION_CLASSES`): id -> rows
    skipped_devices: dict[str, int] = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return sum(d.n for d in self.devices.values())

    @property
    def t0(self) -> float:
        return min(float(d.t[0]) for d in self.devices.values() if d.n)

    @property
    def t1(self) -> float:
        return max(float(d.t[-1]) for d in self.devices.values() if d.n)

    def by_class(self, cls: str) -> list[DeviceTrack]:
        return [d for d in self.devices.values() if d.cls == cls]

    def require_full_set(self) -> None:
        """Raise unless the log has at least 1 HMD, 2 controllers and 3 trackers."""
        have = {c: len(self.by_class(c)) for c in CLASSES}
        if any(have[c] < NEEDED[c] for c in CLASSES):
            raise LogFormatError(
                f"{self.path}: too few devices: needs {counts_text(NEEDED)}; found {counts_text(have)}"
            )


def _column_names(names: list[str]) -> list[str]:
    """Column names as a message shows them (an unnamed one is most often pandas' index)."""
    return [n or "an unnamed one (pandas' index? write with index=False)" for n in dict.fromkeys(names)]


def _fail(path: str, line: int | None, msg: str) -> LogFormatError:
    where = f"{path}:{line}" if line else path
    err = LogFormatError(f"{where}: {msg}")
    err.line, err.detail = line, msg
    return err


def _cut_short(path: str, exc: LogFormatError, text: str | None) -> LogFormatError:
    """``exc``, saying so when its line is the file's last and the file ends inside it (no line
    end): a copy or a recording that stopped part way."""
    line = exc.line
    if not line:
        return exc
    if text is None:
        try:
            text = _decoded(path)[0]  # its line ends made \n, whatever the encoding
        except LogFormatError:
            return exc
    if text.endswith("\n") or line != text.count("\n") + 1:
        return exc
    return _fail(path, line, f"{exc.detail} (the file's last line, which ends part way: is the file cut short?)")


def _parse_float_column(path: str, name: str, col: list[str], lines: np.ndarray, optional: bool) -> np.ndarray:
    """Strings -> float64 in one C-level pass; on failure find the first offending line for the message.

    Empty (or blank) fields of optional columns become NaN (missing); NaN or inf written in the
    file are errors.
    """
    try:
        if optional:
            uniq = set(col)
            if 4 * len(uniq) < len(col):
                # few distinct values (the trackers' empty fields, a trigger at rest): each is
                # converted once, the column looked up
                table = {u: float(u) if u.strip() else np.nan for u in uniq}
                vals = np.fromiter(map(table.__getitem__, col), dtype=np.float64, count=len(col))
                bad_u = {u for u, v in table.items() if u.strip() and not np.isfinite(v)}
                if bad_u:
                    i = next(i for i, x in enumerate(col) if x in bad_u)
                    raise _fail(path, int(lines[i]), f"column '{name}': non-finite value '{col[i].strip()}'")
                return vals
            vals = np.array([float(x) if x else np.nan for x in col], dtype=np.float64)
        else:
            vals = np.fromiter(map(float, col), dtype=np.float64, count=len(col))
    except ValueError:
        vals = np.empty(len(col))
        for i, x in enumerate(col):
            if not x.strip():
                if optional:
                    vals[i] = np.nan
                    continue
                raise _fail(path, int(lines[i]), f"column '{name}': empty value") from None
            try:
                vals[i] = float(x)
            except ValueError:
                if x.strip().strip('"') == name:
                    raise _fail(path, int(lines[i]), f"the header row again: {JOINED}") from None
                raise _fail(path, int(lines[i]), f"column '{name}': cannot parse '{x.strip()}' as a number") from None
    bad = ~np.isfinite(vals)
    if optional and bad.any():
        # NaN from an empty field is fine (the lengths first: a C-level pass; only the few
        # non-empty fields among the NaNs are looked at for blanks)
        bad &= np.fromiter(map(len, col), dtype=np.int64, count=len(col)) > 0
        for i in np.flatnonzero(bad).tolist():
            if not col[i].strip():
                bad[i] = False
    if bad.any():
        i = int(np.argmax(bad))
        raise _fail(path, int(lines[i]), f"column '{name}': non-finite value '{col[i].strip()}'")
    return vals


def read_log(path: str | os.PathLike, require_full_set: bool = False, workers: int = 1) -> TrackerLog:
    """Read a version-1 tracker log. Raises :class:`LogFormatError` with file and line on bad input.

    Vectorised: the body is split once and every numeric column is converted in one C-level pass.
    Non-unit quaternions are normalised; zero quaternions, NaN/inf, time going backwards for a
    device, unknown classes or roles and missing columns are errors (columns the format does not
    know are read past: :attr:`TrackerLog.ignored_columns`). With ``workers``
    above 1, a log of more than :data:`PARALLEL_READ_BYTES` is parsed in that many parts at
    once, in spawned processes (the headless command line: inside Blender's UI an add-on's
    modules cannot be imported by a fresh interpreter, so it reads in one); the result is the
    same, array for array. As with any spawned process, a script that asks for workers must
    guard its entry point (``if __name__ == "__main__":``).
    """
    path = os.fspath(path)
    # a pipe (a shell's ``<(zcat take.csv.gz)``) can be read only once: its text is kept for a
    # second pass; a file is read again from disk instead (no second copy of its text held)
    once = None if _rereadable(path) else _decoded(path, seekable=False)
    try:
        return _read_log(path, require_full_set, verify_fields=False, workers=workers, decoded=once)
    except LogFormatError:
        pass
    # the fast path counts fields per line only when the total is off; a bad line can hide
    # behind another one, so on any error read again, checking every line, for the right message
    try:
        return _read_log(path, require_full_set, verify_fields=True, decoded=once)
    except LogFormatError as exc:
        raise _cut_short(path, exc, None if once is None else once[0]) from None


def _rereadable(path: str) -> bool:
    """Whether ``path`` can be read again (a regular file; a missing one fails when it is opened)."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return True


#: bytes of body from which ``read_log(..., workers=N)`` parses in parallel (about 300,000 rows,
#: 9 minutes of six devices at 90 Hz; below, starting a process costs more than it saves: about
#: 0.3 s against 3 us a row)
PARALLEL_READ_BYTES = 32 << 20
#: characters this process parses beyond its share while a worker starts and sends its part back
#: (about 0.4 s of parsing)
PARALLEL_HEAD_START_CHARS = 16 << 20
#: characters of body parsed at a time (about 1,100 rows). Their fields are Python strings until
#: converted; in chunks this small they stay in the CPU's caches: a 10-minute log (324,000 rows)
#: read in 1.8 s against 3.2 s in 8 MB chunks (the fastest of 64 KB to 8 MB, measured). It also
#: bounds how long one C-level call holds the GIL, which Blender's own thread waits for while the
#: panel's Retarget Log reads on a worker thread
READ_CHUNK_CHARS = 128 << 10


class _ReadInOneError(Exception):
    """The body cannot be read in parallel (a part has blank lines, no process can be started or
    one died): it is read in one instead (blank lines are skipped, the rows keep their numbers)."""


def _parse_part(path: str, header: list[str], box: list[str], line_no: np.ndarray | int, verify_fields: bool,
                dev_index: dict[str, int], no_blanks: bool = False) -> list[dict]:
    """Body rows (one string, in a one-item list ``box``, taken from it so that it is freed as it
    is parsed) -> their chunks' columns (:func:`_parse_rows`, READ_CHUNK_CHARS at a time).
    ``line_no``: the file line of each row, or of the first (the rows follow one another)."""
    text = box.pop()
    if no_blanks and ("\n\n" in text or text.startswith("\n") or text.endswith("\n")):
        raise _ReadInOneError
    out, pos, row = [], 0, 0
    while pos < len(text):
        end = text.find("\n", pos + READ_CHUNK_CHARS)
        end = len(text) if end < 0 else end
        chunk = text[pos:end]
        n = chunk.count("\n") + 1
        lines = (np.arange(line_no + row, line_no + row + n) if isinstance(line_no, int)
                 else line_no[row : row + n])
        out.append(_parse_rows(path, header, chunk, lines, verify_fields, dev_index))
        pos, row = end + 1, row + n
    return out


def _parse_part_apart(path: str, header: list[str], text: str, first_line: int) -> tuple[list[dict], list[str]]:
    """:func:`_parse_part` in a worker process: its chunks, and its device ids in the order its
    codes number them."""
    dev_index: dict[str, int] = {}
    parts = _parse_part(path, header, [text], first_line, False, dev_index, no_blanks=True)
    return parts, list(dev_index)


def _parse_file_part(path: str, header: list[str], a: int, b: int, first_line: int) -> tuple[list[dict], list[str]]:
    """:func:`_parse_part_apart` of the file's bytes ``[a, b)`` (ASCII), read by the worker itself
    (no copy of the text goes through a pipe)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(a)
            text = fh.read(b - a).decode("ascii")
    except (OSError, UnicodeDecodeError) as exc:  # the file changed under us: the caller reads again
        raise LogFormatError(f"{path}: cannot read: {exc}") from None
    return _parse_part_apart(path, header, text, first_line)


def _parse_parallel(path: str, header: list[str], box: list[str], start: int, end: int, first_line: int,
                    dev_index: dict[str, int], workers: int, byte_base: int | None = None) -> list[dict]:
    """The body ``text[start:end]`` (the file's text, in a one-item list ``box``, taken from it)
    parsed in ``workers`` parts at once: this process parses the first, spawned processes the
    others. The chunks in file order, device codes through ``dev_index`` (first appearance).
    Raises :class:`_ReadInOneError` if a part has blank lines, and LogFormatError on any bad row (the
    caller reads again in one, for the message); the line numbers of the later parts are not
    known here (the caller numbers the rows once all are read). With ``byte_base`` (where the
    text starts in the file, its characters being its bytes), each worker reads its part itself.
    This process's part is the larger by :data:`PARALLEL_HEAD_START_CHARS`, what a worker spends
    starting and sending its result back."""
    import concurrent.futures as cf  # noqa: PLC0415 - only long logs on the command line get here
    import multiprocessing as mp  # noqa: PLC0415

    text = box.pop()
    head = min(PARALLEL_HEAD_START_CHARS, (end - start) // 2)
    cuts, pos = [start], start
    for k in range(1, workers):  # at line ends near equal shares of the text
        c = text.find("\n", max(pos, start + head + (end - start - head) * k // workers), end)
        if c < 0:
            break
        cuts.append(c + 1)
        pos = c + 1
    cuts.append(end + 1)
    if byte_base is None:
        texts = [text[cuts[k] : cuts[k + 1] - 1] for k in range(len(cuts) - 1)]
    else:
        texts = [text[cuts[0] : cuts[1] - 1]]
    del text
    try:
        pool = cf.ProcessPoolExecutor(max_workers=len(cuts) - 2, mp_context=mp.get_context("spawn"))
    except (OSError, ValueError):
        raise _ReadInOneError from None  # no processes here: read in one
    try:
        try:
            if byte_base is None:
                futures = [pool.submit(_parse_part_apart, path, header, texts[k], first_line)
                           for k in range(1, len(texts))]
            else:
                futures = [pool.submit(_parse_file_part, path, header, byte_base + cuts[k],
                                       byte_base + cuts[k + 1] - 1, first_line) for k in range(1, len(cuts) - 1)]
        except (OSError, RuntimeError):  # no process could start (or not from here): read in one
            raise _ReadInOneError from None
        mine = texts[:1]
        del texts[:]
        out = _parse_part(path, header, mine, first_line, False, dev_index, no_blanks=True)
        for fut in futures:
            try:
                chunks, ids = fut.result()
            except cf.process.BrokenProcessPool:
                raise _ReadInOneError from None  # a worker died (out of memory?): read in one
            remap = np.array([dev_index.setdefault(u, len(dev_index)) for u in ids] or [0], dtype=np.int64)
            for ch in chunks:
                ch["dev"] = remap[ch["dev"]]
            out.extend(chunks)
        return out
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _decoded(path: str, seekable: bool = True) -> tuple[str, int | None]:
    """The file's text: UTF-8 (a byte-order mark dropped) or UTF-16 with its mark, its line ends made ``\\n``; and the
    byte at which the text starts in the file, when its characters are its bytes (ASCII, line
    ends as they were) and the file ``seekable`` (its parts can be read by offset), else None."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror or exc}") from None
    bom: int | None = None  # where the text starts in the file, when its characters are its bytes
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):  # UTF-16 with its mark (Windows PowerShell's Out-File)
        try:
            text = raw.decode("utf-16")
        except UnicodeDecodeError:
            raise LogFormatError(f"{path}: not UTF-16 text, though it starts as such") from None
    else:
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            packed = next((kind for magic, kind in PACKED if raw.startswith(magic)), None)
            if packed:
                raise LogFormatError(f"{path}: a {packed} file, not a tracker log: unpack it first") from None
            if b"\x00" in raw[:4096]:  # text has no NUL bytes: a rig, an image, a recording of another tool's
                raise LogFormatError(f"{path}: a binary file, not a tracker log (a text CSV)") from None
            raise LogFormatError(f"{path}: not UTF-8 text (byte {exc.start + 1})") from None
        bom = 3 if raw.startswith(b"\xef\xbb\xbf") else 0
    del raw
    if not text or text.isspace():
        raise LogFormatError(f"{path}: empty file")
    if "\r" in text:
        return text.replace("\r\n", "\n").replace("\r", "\n"), None
    return text, (bom if seekable and bom is not None and text.isascii() else None)


def _read_log(path: str, require_full_set: bool, verify_fields: bool, workers: int = 1,
              decoded: tuple[str, int | None] | None = None) -> TrackerLog:
    """See :func:`read_log`; ``decoded``: the text of a file that cannot be read again."""
    text, byte_base = _decoded(path) if decoded is None else decoded
    # metadata and header are at the top: split only those lines, keep the body as one string
    head_end = 0
    while True:
        nl = text.find("\n", head_end)
        line = text[head_end:] if nl < 0 else text[head_end:nl]
        head_end = len(text) if nl < 0 else nl + 1
        if not (line.startswith("#") or not line.strip()) or nl < 0:
            break
    all_lines = text[:head_end].split("\n")
    if all_lines and all_lines[-1] == "":
        all_lines.pop()
    body_end = len(text)

    meta: dict[str, str] = {}
    i = 0
    while i < len(all_lines) and (all_lines[i].startswith("#") or not all_lines[i].strip()):
        s = all_lines[i]
        if s.startswith("#"):
            entry = s[1:].strip()
            if ":" in entry:
                key, value = entry.split(":", 1)
                meta[key.strip()] = value.strip()
            elif entry:
                raise _fail(path, i + 1, f"metadata line is not '# key: value': {s!r}")
        i += 1
    header_line = i + 1
    # the header's names as CSV has them (a writer may quote them, pandas' to_csv with QUOTE_ALL)
    # the table's names in any case (a recorder's ``T,Device,PX``), a recorder's own columns as written
    header = [h.strip() for h in next(csv.reader([all_lines[i]]), [])] if i < len(all_lines) else []
    header = [h.lower() if h.lower() in ALL_COLUMNS else h for h in header]
    if len(header) > 1 and not header[-1]:  # a comma at the end of the line (a writer's own), no column
        header.pop()
    if meta.get("avatargo-log") is None:
        # a recorder of one's own that wrote no version line: its header row says what it is
        if not header or any(c not in header for c in REQUIRED_COLUMNS):
            if text[:256].lstrip().startswith("HIERARCHY"):  # a mocap clip: the tool makes a log from one
                raise _fail(path, 1, "a BVH motion clip, not a tracker log: `avatargo synth CLIP.bvh -o LOG.csv` "
                                     "makes one from it")
            raise _fail(path, 1, "not an avatargo tracker log (the first line must be '# avatargo-log: 1')")
        meta = {"avatargo-log": VERSION, **meta}
    if meta["avatargo-log"] != VERSION:
        raise _fail(path, 1, f"unsupported log version '{meta['avatargo-log']}' (this reader knows version {VERSION})")
    if next(iter(meta)) != "avatargo-log":
        raise _fail(path, 1, "'# avatargo-log: 1' must be the first metadata line")
    if i >= len(all_lines):
        raise _fail(path, None, "no header row and no samples")
    unknown = [h for h in header if h not in ALL_COLUMNS]
    if len(header) == 1 and unknown:
        shown = other_separator(header)
        if shown is not None:
            raise _fail(path, header_line,
                        f"the columns are separated by {shown}: a tracker log separates them by commas")
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise _fail(path, header_line, f"missing column(s): {', '.join(missing)}" + (
            f" (and unknown ones: {', '.join(_column_names(unknown))})" if unknown else ""))
    dup = sorted({h for h in header if h in ALL_COLUMNS and header.count(h) > 1})
    if dup:
        raise _fail(path, header_line, f"duplicated column(s): {', '.join(dup)}")
    ignored = _column_names(unknown)  # a recorder's own extras (velocities, a frame number, pandas' index)

    if not text.endswith("\n") and meta.get("source", "").startswith(LIVE_SOURCE):
        # a live recording ends every row with a newline: a last line without one was cut off
        # when the recording was killed; it is dropped, the rows before it are whole
        body_end = max(text.rfind("\n", head_end) + 1, head_end)
        meta["cut_last_line"] = "dropped (the recording was interrupted)"
    while body_end > head_end and text[body_end - 1] == "\n":
        body_end -= 1
    dev_index: dict[str, int] = {}
    parts: list[dict] | None = None
    if workers > 1 and not verify_fields and body_end - head_end >= PARALLEL_READ_BYTES:
        box = [text]
        del text
        try:
            parts = _parse_parallel(path, header, box, head_end, body_end, header_line + 1, dev_index, workers,
                                    byte_base)
        except _ReadInOneError:
            dev_index.clear()
            text = box.pop() if box else (_decoded(path) if decoded is None else decoded)[0]
        else:
            line_no = np.arange(header_line + 1, header_line + 1 + sum(pt["n_raw"] for pt in parts))
    if parts is None:
        body_text = text[head_end:body_end]  # the one copy of the body (the text is freed)
        del text
        if "\n\n" in body_text or (body_text and body_text.isspace()):
            body = body_text.split("\n")  # blank lines (rare) are skipped; the rows keep their lines
            keep = np.array([bool(x.strip()) for x in body], dtype=bool)
            line_no = np.arange(header_line + 1, header_line + 1 + len(body))[keep]
            body_text = "\n".join(x for x, k in zip(body, keep) if k)
        else:
            line_no = np.arange(header_line + 1, header_line + 2 + body_text.count("\n"))
        if not body_text:
            raise _fail(path, None, "no samples after the header")
        box = [body_text]
        del body_text
        parts = _parse_part(path, header, box, line_no, verify_fields, dev_index)
    skipped: dict[str, int] = {}
    if any(pt["kept"] is not None for pt in parts):  # base stations read past: the other rows' lines
        firsts = np.cumsum([0] + [pt["n_raw"] for pt in parts])
        line_no = line_no[np.concatenate([first + (np.arange(pt["n_raw"]) if pt["kept"] is None else pt["kept"])
                                          for first, pt in zip(firsts, parts)])]
        for pt in parts:
            for d, rows in pt["skipped"].items():
                skipped[d] = skipped.get(d, 0) + rows
        if not line_no.size:
            raise _fail(path, None, f"only base stations' rows ({', '.join(skipped)}): no HMD, controller or tracker")
    t = np.concatenate([pt["t"] for pt in parts])
    p = np.concatenate([pt["p"] for pt in parts])
    q = np.concatenate([pt["q"] for pt in parts])
    valid = np.concatenate([pt["valid"] for pt in parts])
    analog = {k: np.concatenate([pt["analog"][k] for pt in parts]) for k in parts[0]["analog"]}
    dev_c = np.concatenate([pt["dev"] for pt in parts])
    cls_c = np.concatenate([pt["cls"] for pt in parts])
    role_c = np.concatenate([pt["role"] for pt in parts]) if "role" in header else None
    del parts
    dev_u = list(dev_index)

    order = np.argsort(dev_c, kind="stable")
    bounds = np.searchsorted(dev_c[order], np.arange(len(dev_u) + 1))
    devices: dict[str, DeviceTrack] = {}
    for k, did in enumerate(dev_u):
        sel = order[bounds[k] : bounds[k + 1]]
        cs = cls_c[sel]
        if (cs != cs[0]).any():
            j = int(sel[int(np.argmax(cs != cs[0]))])
            raise _fail(path, int(line_no[j]),
                        f"device '{did}' changes class from '{CLASSES[cs[0]]}' to '{CLASSES[cls_c[j]]}'")
        roles = [] if role_c is None else sorted(ROLE_VALUES[r] for r in set(role_c[sel].tolist()) if ROLE_VALUES[r])
        if len(roles) > 1:
            raise _fail(path, int(line_no[sel[0]]), f"device '{did}' has several roles: {', '.join(roles)}")
        tt = t[sel]
        back = np.diff(tt) < 0
        if back.any():
            j = int(np.argmax(back)) + 1
            raise _fail(
                path,
                int(line_no[sel[j]]),
                f"time goes backwards for device '{did}' ({tt[j]:g} s after {tt[j - 1]:g} s)",
            )
        devices[did] = DeviceTrack(
            id=did,
            cls=CLASSES[cs[0]],
            role=roles[0] if roles else "",
            t=tt,
            p=p[sel],
            q=q[sel],
            valid=valid[sel],
            trigger=analog["trigger"][sel] if "trigger" in analog else None,
            grip=analog["grip"][sel] if "grip" in analog else None,
            lines=line_no[sel],
        )
    _check_seconds(path, devices)
    log = TrackerLog(meta=meta, devices=devices, path=path, ignored_columns=ignored, skipped_devices=skipped)
    if require_full_set:
        log.require_full_set()
    return log


ROLE_VALUES = (*DEVICE_ROLES, "")

#: what a second log's metadata or header among a log's rows means
JOINED = "two logs joined into one (cat a.csv b.csv)? Keep each log in a file of its own"
#: the longest median interval (s) between a device's samples that can be tracking (SteamVR samples
#: at 90-250 Hz): when every device's samples are this far apart or more, t is in another unit
#: than seconds (milliseconds; frame numbers, 1 apart whatever the rate). A role's device sampled
#: slower than :data:`.batch.MIN_RATE_HZ` but faster than this gets a warning
MAX_SAMPLE_INTERVAL_S = 1.0


def median_interval(t: np.ndarray) -> float | None:
    """The median time between a device's samples ``t`` (None with fewer than three)."""
    return float(np.median(np.diff(t))) if t.shape[0] >= 3 else None


def _check_seconds(path: str, devices: dict[str, DeviceTrack]) -> None:
    """Refuse a log whose ``t`` is not in seconds: every device's :func:`median_interval` (of
    those with one) :data:`MAX_SAMPLE_INTERVAL_S` or more."""
    gaps = [g for g in (median_interval(d.t) for d in devices.values()) if g is not None]
    if not gaps or min(gaps) < MAX_SAMPLE_INTERVAL_S:
        return
    dt = min(gaps)
    per_s = [(name, k / dt) for name, k in (("milliseconds", 1e3), ("microseconds", 1e6), ("nanoseconds", 1e9))
             if 10.0 <= k / dt <= 2000.0]  # a rate trackers have, in that unit
    if all(np.array_equal(d.t, np.round(d.t)) for d in devices.values()) and dt < 10.0:
        unit = ", as frame numbers are"
    elif per_s:
        unit = f", {per_s[0][1]:.3g} Hz if t is in {per_s[0][0]}"
    else:
        unit = ""
    apart = f"{dt:.4g}" if dt < 1000.0 else f"{dt:,.0f}"
    raise _fail(path, None, f"t is not in seconds: the devices' samples are {apart} apart (median){unit}; "
                            "t must be seconds (trackers sample 90-250 times a second)")


def _split_number(a: str, b: str) -> bool:
    """Whether two neighbouring fields are one number split at its decimal comma (``-0``, ``5``)."""
    return a.strip().lstrip("-").isdigit() and b.strip().isdigit()


def _decimal_comma_hint(header: list[str], row: str, too_many: bool) -> str:
    """For a row with too many fields: a hint when its time looks written with a decimal comma
    (``0,0047`` read as the fields ``0`` and ``0047``, as a writer in a locale whose decimal mark is
    a comma writes it), else nothing."""
    if not too_many or "t" not in header:
        return ""
    k = header.index("t")
    fields = row.split(",")
    if len(fields) > k + 1 and _split_number(fields[k], fields[k + 1]):
        t = f"{fields[k].strip()},{fields[k + 1].strip()}"
        return (f" ('{t}' in column 't': numbers written with a decimal comma? "
                f"a tracker log writes {t.replace(',', '.')})")
    return ""


def _parse_rows(path: str, header: list[str], text: str, line_no: np.ndarray, verify_fields: bool,
                dev_index: dict[str, int]) -> dict:
    """One chunk of body rows (``text``, one row a line, ``line_no`` their file lines) -> its
    columns as arrays: times, positions and (unit) quaternions checked; device ids coded through
    ``dev_index`` (shared by the chunks, in order of first appearance), classes and roles as
    small codes."""
    ncol = len(header)
    n = line_no.shape[0]
    rows: list[list[str]] | None = None
    if '"' in text:
        # line by line: a stray quote must not join lines into one row
        rows = [next(csv.reader([line]), []) for line in text.split("\n")]
        lens = np.fromiter((len(r) for r in rows), dtype=np.int64, count=n)
        flat = [f for r in rows for f in r] if (lens == ncol).all() else []
    else:
        flat = text.replace("\n", ",").split(",")
        if verify_fields or len(flat) != n * ncol:
            codes = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)
            ends = np.concatenate((np.flatnonzero(codes == 10), [codes.size]))
            commas = np.flatnonzero(codes == 44)
            lens = np.diff(np.concatenate(([0], np.searchsorted(commas, ends)))) + 1
            del codes
        else:
            lens = np.full(n, ncol)
    stride = ncol
    if (lens == ncol + 1).all():  # a comma at the end of every row (a writer's own): an empty last field
        last = [r[-1] for r in rows] if rows is not None else flat[ncol :: ncol + 1]
        hint = _decimal_comma_hint(header, text.split("\n", 1)[0], True)
        if hint:  # unless every row's time is two whole numbers: a decimal comma
            k = header.index("t")
            pairs = ((r[k], r[k + 1]) for r in rows) if rows is not None else zip(flat[k :: ncol + 1],
                                                                                  flat[k + 1 :: ncol + 1])
            if all(_split_number(a, b) for a, b in pairs):
                raise _fail(path, int(line_no[0]), f"expected {ncol} fields, got {ncol + 1}{hint}")
        if not any(x.strip() for x in last):
            stride = ncol + 1
            if rows is not None:
                flat = [f for r in rows for f in r]
    if stride == ncol and (lens != ncol).any():
        j = int(np.argmax(lens != ncol))
        if text.split("\n", j + 1)[j].startswith("#"):
            raise _fail(path, int(line_no[j]), f"a metadata line among the rows: {JOINED}")
        raise _fail(path, int(line_no[j]), f"expected {ncol} fields, got {int(lens[j])}"
                    + _decimal_comma_hint(header, text.split("\n", j + 1)[j], int(lens[j]) > ncol))
    del text
    col = {h: flat[k::stride] for k, h in enumerate(header)}
    del flat
    n_raw, kept = n, None
    skipped: dict[str, int] = {}
    base = {u for u in set(col["class"]) if u.strip().lower() in BASE_STATION_CLASSES}
    if base:  # base stations' rows: read past, not parsed (see BASE_STATION_CLASSES)
        is_base = [v in base for v in col["class"]]
        for d, b in zip(col["device"], is_base):
            if b:
                skipped[d.strip()] = skipped.get(d.strip(), 0) + 1
        kept = np.flatnonzero(~np.array(is_base, dtype=bool))
        ids = kept.tolist()
        col = {h: [v[i] for i in ids] for h, v in col.items()}
        line_no = line_no[kept]
        n = kept.size

    def text_column(name: str, allowed: tuple[str, ...] | None, aliases: dict[str, str] | None = None) -> list[str]:
        """A text column, stripped, values other than ``allowed`` read through ``aliases`` (lower-cased
        keys), then every value checked against ``allowed``."""
        vals = col[name]
        uniq = set(vals)
        if any(u != u.strip() for u in uniq):
            vals = col[name] = [v.strip() for v in vals]
            uniq = set(vals)
        if aliases and allowed is not None and uniq - set(allowed):
            vals = col[name] = [aliases.get(v.lower(), v) for v in vals]
            uniq = set(vals)
        if allowed is not None:
            for u in sorted(uniq - set(allowed)):
                j = vals.index(u)
                what = {
                    "class": f"unknown class '{u}' (expected hmd, controller or tracker, or OpenVR's names)",
                    "role": f"unknown role '{u}' (expected one of {', '.join(DEVICE_ROLES)} or empty)",
                    "valid": f"column 'valid': expected 1 or 0 (or true, false), got '{u}'",
                }[name]
                raise _fail(path, int(line_no[j]), what)
        return vals

    def coded(vals: list[str], table: tuple[str, ...]) -> np.ndarray:
        idx = {v: k for k, v in enumerate(table)}
        return np.fromiter(map(idx.__getitem__, vals), dtype=np.int8, count=n)

    num = {name: _parse_float_column(path, name, col[name], line_no, optional=False)
           for name in ("t", "px", "py", "pz", "qw", "qx", "qy", "qz")}
    for names, bound, what in ((("px", "py", "pz"), MAX_POSITION_M,
                                " m: no tracked room is that large (millimetres? positions are metres)"),
                               (("qw", "qx", "qy", "qz"), MAX_QUATERNION, ": not an orientation"),
                               (("t",), MAX_TIME_S, " s: not a time in seconds (milliseconds?)")):
        for name in names:
            big = np.abs(num[name]) > bound
            if big.any():
                j = int(np.argmax(big))
                raise _fail(path, int(line_no[j]), f"column '{name}': {num[name][j]:g} is beyond ±{bound:g}{what}")
    q = np.stack((num["qw"], num["qx"], num["qy"], num["qz"]), axis=-1)
    qn = np.sqrt(num["qw"] ** 2 + num["qx"] ** 2 + num["qy"] ** 2 + num["qz"] ** 2)
    if (qn < 1e-9).any():
        j = int(np.argmax(qn < 1e-9))
        raise _fail(path, int(line_no[j]), "zero quaternion (qw, qx, qy, qz are all 0)")
    off = np.abs(qn - 1.0) > 1e-6  # leave (nearly) unit quaternions bit-exact, so logs round-trip
    q[off] = q[off] / qn[off, None]
    p = np.stack((num["px"], num["py"], num["pz"]), axis=-1)
    valid = np.ones(n, dtype=bool)
    if "valid" in col:
        vv = text_column("valid", ("1", "0", ""), VALID_ALIASES)
        if "0" in set(vv):
            valid = np.fromiter(map("0".__ne__, vv), dtype=bool, count=n)
    analog = {}
    for name in ("trigger", "grip"):
        if name in col:
            vals = _parse_float_column(path, name, col[name], line_no, optional=True)
            bad = np.isfinite(vals) & ((vals < 0.0) | (vals > 1.0))
            if bad.any():
                j = int(np.argmax(bad))
                raise _fail(path, int(line_no[j]), f"column '{name}': {col[name][j].strip()} is outside 0..1")
            analog[name] = vals
    devs = text_column("device", None)
    for u in dict.fromkeys(devs):
        if u == "":
            raise _fail(path, int(line_no[devs.index("")]), "empty device id")
        dev_index.setdefault(u, len(dev_index))
    dev = np.fromiter(map(dev_index.__getitem__, devs), dtype=np.int64, count=n)
    cls = coded(text_column("class", CLASSES, CLASS_ALIASES), CLASSES)
    role = coded(text_column("role", ROLE_VALUES), ROLE_VALUES) if "role" in col else np.zeros(0, np.int8)
    return {"t": num["t"], "p": p, "q": q, "valid": valid, "analog": analog, "dev": dev, "cls": cls, "role": role,
            "n_raw": n_raw, "kept": kept, "skipped": skipped}


def _fmt(a: np.ndarray) -> list[str]:
    """Shortest strings that read back to exactly the same float64 values."""
    return [repr(float(x)) for x in a]


def write_log(path: str | os.PathLike, log: TrackerLog) -> None:
    """Write ``log`` as a version-1 CSV, atomically (temporary file, then rename).

    Rows are ordered by time, then by device order. Values are written with Python's shortest
    round-trip representation, so :func:`read_log` returns exactly the same arrays.
    """
    write_text_atomic(os.fspath(path), format_log(log))


def format_header(meta: dict[str, str], has_analog: bool = True) -> str:
    """Metadata lines and the header row of a log."""
    buf = io.StringIO()
    buf.write(f"# avatargo-log: {VERSION}\n")
    for k, v in meta.items():
        if k == "avatargo-log":
            continue
        if "\n" in str(v) or ":" in k:
            raise ValueError(f"metadata {k!r} cannot be written on one line")
        buf.write(f"# {k}: {v}\n")
    cols = list(ALL_COLUMNS) if has_analog else [c for c in ALL_COLUMNS if c not in ("trigger", "grip")]
    buf.write(",".join(cols) + "\n")
    return buf.getvalue()


def format_log(log: TrackerLog) -> str:
    """The whole log as text (see :func:`write_log`)."""
    for d in log.devices.values():
        if any(c in d.id for c in ',"\n\r'):
            raise ValueError(f"device id {d.id!r} contains a comma, quote or newline")
    parts = [format_header(log.meta)]
    recs = []
    for k, d in enumerate(log.devices.values()):
        n = d.n
        trig = d.trigger if d.trigger is not None else np.full(n, np.nan)
        grip = d.grip if d.grip is not None else np.full(n, np.nan)
        cols = [
            _fmt(d.t),
            [d.id] * n,
            [d.cls] * n,
            [d.role] * n,
            _fmt(d.p[:, 0]),
            _fmt(d.p[:, 1]),
            _fmt(d.p[:, 2]),
            _fmt(d.q[:, 0]),
            _fmt(d.q[:, 1]),
            _fmt(d.q[:, 2]),
            _fmt(d.q[:, 3]),
            ["1" if v else "0" for v in d.valid],
            ["" if not np.isfinite(x) else repr(float(x)) for x in trig],
            ["" if not np.isfinite(x) else repr(float(x)) for x in grip],
        ]
        lines = [",".join(r) for r in zip(*cols)]
        recs.append((d.t, np.full(n, k), lines))
    t = np.concatenate([r[0] for r in recs])
    kk = np.concatenate([r[1] for r in recs])
    lines = [s for r in recs for s in r[2]]
    order = np.lexsort((kk, t))
    parts.append("\n".join(lines[i] for i in order))
    parts.append("\n")
    return "".join(parts)
