"""Recording a live session (no bpy): the tracker log written as it goes, and the samples kept
before a take starts so that a take includes its walk-in.

A recording is a version-1 log (:mod:`.logio`) with ``# source: avatargo live ...`` metadata: the
reader then drops a cut-off last line, so a recording killed mid-write still reads.
"""
from __future__ import annotations

import os
import time

import numpy as np

from .calibration import Calibration
from .errors import OutputError
from .files import save_calibration
from .logio import format_header
from .sources import DeviceInfo, Samples

HISTORY_S = 120.0  # raw samples kept before a recording starts (so a take includes its walk-in)
HISTORY_MAX_S = 900.0  # ... at most (a walk-in longer ago than this is not in the take: its calibration file is)
HISTORY_MERGE = 256  # kept batches are merged into one every this many, so the memory is the samples themselves
FSYNC_S = 1.0  # a recording is synced to disk this often (it is flushed every tick)


def check_recording_path(path: str) -> str:
    """The absolute path of a new take, or a one-line error: a .csv in an existing folder, and
    never a file that is already there (earlier takes are never overwritten)."""
    path = os.path.abspath(path)
    if not path.lower().endswith(".csv"):
        raise OutputError(f"{path}: a recording is a .csv tracker log")
    if not os.path.isdir(os.path.dirname(path)):
        raise OutputError(f"{path}: the folder does not exist")
    if os.path.exists(path):
        raise OutputError(f"{path}: exists already; choose another name (earlier takes are never overwritten)")
    return path


def calibration_path(take: str) -> str:
    """Where a take's calibration is written: ``TAKE.calibration.json`` beside it."""
    return os.path.splitext(take)[0] + ".calibration.json"


class Recorder:
    """Writes a version-1 tracker log while the session runs: metadata and header first, then every
    sample as it arrives, flushed every tick and synced to disk every :data:`FSYNC_S`. A recording
    cut short (Blender killed, power lost) is a readable log up to its last whole line."""

    def __init__(self, path: str, meta: dict[str, str]) -> None:
        path = check_recording_path(path)
        self.path = path
        try:
            # exclusive: a take made meanwhile is kept; open for the whole recording, closed by close()
            self._fh = open(path, "x", encoding="utf-8", newline="")  # noqa: SIM115
        except FileExistsError:
            raise OutputError(
                f"{path}: exists already; choose another name (earlier takes are never overwritten)"
            ) from None
        except OSError as exc:
            raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
        self._fh.write(format_header(meta))
        self._fh.flush()
        self._synced = time.monotonic()
        self.rows = 0
        self.calibration_path: str | None = None
        self.t_first: float | None = None
        self.t_last: float | None = None

    def write(self, s: Samples, devices: list[DeviceInfo]) -> None:
        """One batch of samples as whole lines (``devices``: the source's, which ``s.dev`` indexes)."""
        if s.n == 0:
            return
        ids = [d.serial for d in devices]
        cls = [d.cls for d in devices]
        hint = [d.hint for d in devices]

        def f(x: float) -> str:
            return "" if x != x else repr(float(x))  # NaN -> empty

        lines = []
        for k in range(s.n):
            d = int(s.dev[k])
            p, q = s.p[k], s.q[k]
            lines.append(
                f"{s.t[k]!r},{ids[d]},{cls[d]},{hint[d]},{p[0]!r},{p[1]!r},{p[2]!r},{q[0]!r},{q[1]!r},"
                f"{q[2]!r},{q[3]!r},{1 if s.valid[k] else 0},{f(s.trigger[k])},{f(s.grip[k])}\n"
            )
        self._fh.write("".join(lines))  # one write per tick: whole lines
        self._fh.flush()
        self.rows += s.n
        if self.t_first is None:
            self.t_first = float(s.t[0])
        self.t_last = float(s.t[-1])
        now = time.monotonic()
        if now - self._synced > FSYNC_S:
            os.fsync(self._fh.fileno())
            self._synced = now

    def write_calibration(self, calib: Calibration) -> str:
        """The session's calibration beside the take (:func:`calibration_path`)."""
        path = calibration_path(self.path)
        save_calibration(path, calib)
        self.calibration_path = path
        return path

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()


class SampleHistory:
    """The samples kept for a recording to start with: the last :data:`HISTORY_S` seconds, or from a
    second before the T-pose when that is longer, never more than :data:`HISTORY_MAX_S`."""

    def __init__(self) -> None:
        self.batches: list[Samples] = []
        self._unmerged = 0

    def add(self, s: Samples, t_tpose: float | None) -> None:
        h = self.batches
        h.append(s)
        self._unmerged += 1
        if self._unmerged >= HISTORY_MERGE:
            h[-self._unmerged :] = [Samples.concat(h[-self._unmerged :])]
            self._unmerged = 0
        now = float(s.t[-1])
        keep_from = now - HISTORY_S
        if t_tpose is not None:
            keep_from = max(min(keep_from, t_tpose - 1.0), now - HISTORY_MAX_S)
        while len(h) > 1 and h[0].t[-1] < keep_from:
            h.pop(0)

    @property
    def first_time(self) -> float:
        """The time of the oldest kept sample (inf when none is kept)."""
        return float(self.batches[0].t[0]) if self.batches else np.inf

    def clear(self) -> None:
        self.batches, self._unmerged = [], 0
