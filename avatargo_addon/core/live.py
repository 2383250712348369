"""The live session (no bpy): devices, the Walk-In-Avatar steps, and the per-tick solve.

One :class:`Session` holds everything between ticks. :meth:`Session.tick` is the per-tick work the
modal operator, ``avatargo live``, the tests and the benchmark all call (through
:func:`avatargo_addon.blender.live.Driver.tick`, which adds the one bulk write):

1. drain every pending sample from the source (and append it to the recording);
2. find trigger presses (the same threshold and debounce as the batch :func:`find_presses`);
   the first is the T-pose, the next the capture; the panel's buttons and a countdown schedule the
   same steps at a time;
3. once calibrated, solve body and fingers for the newest moment every role device has reached:
   each device's pose is interpolated to that time between its last two samples (lerp and slerp,
   holding the last valid pose when tracking is lost), exactly as batch retargeting samples a log,
   so a replayed log gives batch's pose at the same time;
4. write the result into a ``matrix_basis`` buffer laid out for one ``foreach_set``.

The calibration means are the batch ones too (:func:`sampling.mean_pose` over the 0.2 s before a
press), taken from the samples the session keeps.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import fingers as fg
from . import rotations as rq
from .calibration import (DEVICE_ROLES, PRESS_DEBOUNCE_S, PRESS_THRESHOLD, Calibration,
                          Identification, Placement, capture_step, tpose_step)
from .conventions import blender_to_vr_pos, blender_to_vr_quat, vr_to_blender_pos, vr_to_blender_quat
from .errors import AvatarGoError, CalibrationError, OutputError
from .logio import ALL_COLUMNS, LIVE_SOURCE, DeviceTrack, format_header
from .sampling import mean_pose
from .skeleton import Rig, TPose
from .solve import FingerOptions, GripState, Pose, SolverSetup, prepare, solve, to_basis
from .sources import Samples, Source

RING = 512  # samples kept per device (5.7 s at 90 Hz): the calibration means and the interpolation
HISTORY_S = 120.0  # raw samples kept before a recording starts (so a take includes its walk-in)
HISTORY_MAX_S = 900.0  # ... at most (a walk-in longer ago than this is not in the take: its calibration file is)
HISTORY_MERGE = 256
WINDOW = 32  # newest samples per device the tick looks at (interpolation, held poses, the trigger)
WAIT_S = 0.25
STALE_S = 0.25  # a role device silent this long is held while the others drive the avatar  # a step waits this long (source time) for every device to reach its moment
PHASES = ("devices", "walk_in", "ready")


@dataclass
class SessionOptions:
    offsets: str = "exact"  # exact | fixed
    fingers: bool = True
    controller: str | None = None  # None: the source's controller_model, else the Vive wand
    finger_curl: float = fg.CURL_DEG
    scale: float | None = None  # None: the user's eye height over the avatar's
    drive: bool = True  # drive the avatar as soon as the offsets are captured


@dataclass
class Stats:
    ticks: int = 0
    solved: int = 0  # ticks that wrote a new pose
    samples: int = 0
    invalid: int = 0  # samples with lost tracking (the last valid pose is held)
    dropped: int = 0  # samples out of time order for their device (ignored)
    late: int = 0  # ticks that came more than twice the timer period after the previous one
    tick_us: list[float] = field(default_factory=list)  # the last 1000 tick times (whole tick)
    tick_wall: list[float] = field(default_factory=list)  # when they ran (s, perf_counter)

    def add(self, dt_us: float, wall: float, period: float | None = None) -> None:
        if period and self.tick_wall and wall - self.tick_wall[-1] > 2.0 * period:
            self.late += 1
        self.tick_us.append(dt_us)
        self.tick_wall.append(wall)
        if len(self.tick_us) > 1000:
            del self.tick_us[:-1000], self.tick_wall[:-1000]

    def summary(self) -> dict:
        a = np.array(self.tick_us) if self.tick_us else np.zeros(1)
        w = np.array(self.tick_wall)
        rate = (len(w) - 1) / (w[-1] - w[0]) if len(w) > 2 and w[-1] > w[0] else 0.0
        return {"ticks": self.ticks, "solved": self.solved, "samples": self.samples, "invalid": self.invalid,
                "dropped": self.dropped, "late": self.late, "tick_us_median": float(np.median(a)),
                "tick_us_p99": float(np.percentile(a, 99)), "rate_hz": float(rate)}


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


class Recorder:
    """Writes a version-1 tracker log while the session runs: metadata and header first, then every
    sample as it arrives, flushed every tick and synced to disk every second. A recording cut short
    (Blender killed, power lost) is a readable log up to its last whole line (the reader drops a
    cut-off last line)."""

    def __init__(self, path: str, meta: dict[str, str]) -> None:
        path = check_recording_path(path)
        self.path = path
        try:
            self._fh = open(path, "x", encoding="utf-8", newline="")  # exclusive: a take made meanwhile is kept
        except FileExistsError:
            raise OutputError(f"{path}: exists already; choose another name (earlier takes are never overwritten)") from None
        except OSError as exc:
            raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
        self._fh.write(format_header(meta))
        self._fh.flush()
        self._synced = time.monotonic()
        self.rows = 0
        self.calibration_path: str | None = None
        self.t_first: float | None = None
        self.t_last: float | None = None

    def write(self, s: Samples, devices) -> None:
        if s.n == 0:
            return
        ids = [d.serial for d in devices]
        cls = [d.cls for d in devices]
        hint = [d.hint for d in devices]
        f = lambda x: "" if x != x else repr(float(x))  # noqa: E731  (NaN -> empty)
        lines = []
        for k in range(s.n):
            d = int(s.dev[k])
            p, q = s.p[k], s.q[k]
            lines.append(f"{s.t[k]!r},{ids[d]},{cls[d]},{hint[d]},{p[0]!r},{p[1]!r},{p[2]!r},{q[0]!r},{q[1]!r},"
                         f"{q[2]!r},{q[3]!r},{1 if s.valid[k] else 0},{f(s.trigger[k])},{f(s.grip[k])}\n")
        self._fh.write("".join(lines))  # one write per tick: whole lines
        self._fh.flush()
        self.rows += s.n
        if self.t_first is None:
            self.t_first = float(s.t[0])
        self.t_last = float(s.t[-1])
        now = time.monotonic()
        if now - self._synced > 1.0:
            os.fsync(self._fh.fileno())
            self._synced = now

    def write_calibration(self, calib: Calibration) -> str:
        """The session's calibration beside the take (``TAKE.calibration.json``)."""
        path = os.path.splitext(self.path)[0] + ".calibration.json"
        tmp = path + ".part"
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(calib.dumps())
        os.replace(tmp, path)
        self.calibration_path = path
        return path

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()


assert ALL_COLUMNS == ("t", "device", "class", "role", "px", "py", "pz", "qw", "qx", "qy", "qz", "valid", "trigger", "grip")


class Session:
    """A live session on one rig: devices -> T-pose -> walk-in -> capture -> driving."""

    def __init__(self, rig: Rig, tpose: TPose, source: Source, opts: SessionOptions | None = None,
                 initial_basis: np.ndarray | None = None) -> None:
        self.rig, self.tpose, self.source = rig, tpose, source
        self.opts = opts or SessionOptions()
        B = len(rig.names)
        if initial_basis is None:
            initial_basis = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        #: matrix_basis of every pose bone, each stored transposed, so ``basis.ravel()`` is what
        #: ``pose.bones.foreach_set("matrix_basis", ...)`` takes (Blender's matrices are column-major)
        self.initial = np.array(initial_basis, dtype=np.float32).reshape(B, 4, 4)
        self.basis = self.initial.copy()
        self.phase = "devices"
        self.message = "Stand in a T-pose and press a trigger (or the T-pose button)"
        self.warnings: list[str] = []
        self.stats = Stats()
        self.recorder: Recorder | None = None
        self.ident: Identification | None = None
        self.placement: Placement | None = None
        self.t_tpose: float | None = None
        self.tpose_pts: dict | None = None
        self.calib: Calibration | None = None
        self.setup: SolverSetup | None = None
        self._setup_body: SolverSetup | None = None
        self.grip_state: GripState | None = None
        self.driving = False
        self.distances: dict[str, float] = {}  # walk-in: each device to where it was at the T-pose (m)
        self.presses: list[float] = []
        self._pending: list[tuple[str, float]] = []  # (step, source time) waiting for every device
        self._last_press = -math.inf
        self._t_solved = -math.inf
        self._history: list[Samples] = []
        self._unmerged = 0
        self._capture: tuple[dict, float] | None = None  # the capture's device poses and time
        self._ctrl = np.zeros(0, dtype=bool)
        self._back = np.arange(WINDOW)[None, :]
        self._r6 = np.arange(len(DEVICE_ROLES))
        self._stale = np.zeros(len(DEVICE_ROLES), dtype=bool)
        self.held = np.zeros(len(DEVICE_ROLES), dtype=bool)  # role devices holding their last pose
        self.last_pose: Pose | None = None
        self._hand_roles = [k for k, r in enumerate(DEVICE_ROLES) if r.endswith("_hand")]
        self._alloc(len(source.devices))
        self.dirty = True  # the buffer changed since the last write

    # --- samples ------------------------------------------------------------------------------
    def _alloc(self, D: int) -> None:
        """Per-device sample rings for ``D`` devices (grown, never shrunk, as devices appear)."""
        fresh = {"_t": np.full((D, RING), -np.inf), "_p": np.zeros((D, RING, 3)),
                 "_q": np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (D, RING, 1)), "_v": np.zeros((D, RING), dtype=bool),
                 "_trig": np.full((D, RING), np.nan), "_count": np.zeros(D, dtype=np.int64), "_prev": np.zeros(D, dtype=bool)}
        for name, arr in fresh.items():
            old = getattr(self, name, None)
            if old is not None:
                arr[: old.shape[0]] = old
            setattr(self, name, arr)

    def _ingest(self, s: Samples) -> None:
        if len(self.source.devices) > self._t.shape[0]:
            self._alloc(len(self.source.devices))
        dev = s.dev
        last = self._t[dev, (self._count[dev] - 1) % RING]
        keep = s.t > last
        repeats = s.n > 1 and len(set(dev.tolist())) < s.n
        if repeats:  # within a batch, each device's samples must also move forward
            same = dev[:, None] == dev[None, :]
            earlier = np.tril(same, -1)
            prev_t = np.where(earlier, s.t[None, :], -np.inf).max(axis=1)
            keep &= s.t > prev_t
        if not keep.all():
            self.stats.dropped += int((~keep).sum())
            s = Samples(*(getattr(s, f)[keep] for f in ("t", "dev", "p", "q", "valid", "trigger", "grip")))
            dev = s.dev
        n = s.n
        if n == 0:
            return
        self.stats.samples += n
        self.stats.invalid += int((~s.valid).sum())
        slot = self._count[dev]
        if repeats:  # the k-th sample of a device in this batch goes k places further
            slot = slot + np.tril(dev[:, None] == dev[None, :], -1).sum(axis=1)
        slot = slot % RING
        self._t[dev, slot] = s.t
        self._p[dev, slot] = vr_to_blender_pos(s.p)  # the rings hold Blender space
        self._q[dev, slot] = vr_to_blender_quat(s.q)
        self._v[dev, slot] = s.valid
        self._trig[dev, slot] = s.trigger
        self._count += np.bincount(dev, minlength=self._count.shape[0])
        self._presses(s)
        if self.recorder is not None:
            self.recorder.write(s, self.source.devices)
        else:
            self._keep(s)

    def _keep(self, s: Samples) -> None:
        """Keep samples for a recording to start with: the last HISTORY_S seconds, or from a
        second before the T-pose when that is longer, never more than HISTORY_MAX_S. Every
        HISTORY_MERGE batches are merged into one, so the memory is the samples themselves."""
        h = self._history
        h.append(s)
        self._unmerged += 1
        if self._unmerged >= HISTORY_MERGE:
            tail = h[-self._unmerged:]
            h[-self._unmerged:] = [Samples(*(np.concatenate([getattr(x, f) for x in tail])
                                             for f in ("t", "dev", "p", "q", "valid", "trigger", "grip")))]
            self._unmerged = 0
        now = float(s.t[-1])
        keep_from = now - HISTORY_S
        if self.t_tpose is not None:
            keep_from = max(min(keep_from, self.t_tpose - 1.0), now - HISTORY_MAX_S)
        while len(h) > 1 and h[0].t[-1] < keep_from:
            h.pop(0)

    def _presses(self, s: Samples) -> None:
        if self._ctrl.shape[0] != len(self.source.devices):
            self._ctrl = np.array([d.cls == "controller" for d in self.source.devices])
        ctrl = self._ctrl[s.dev]
        down = ctrl & (s.trigger >= PRESS_THRESHOLD)  # NaN (no trigger) is not pressed
        if not down.any() and not self._prev.any():
            return
        for k in np.nonzero(ctrl)[0]:
            d = int(s.dev[k])
            if down[k] and not self._prev[d]:
                t = float(s.t[k])
                if t - self._last_press > PRESS_DEBOUNCE_S:
                    self._last_press = t
                    self.presses.append(t)
                    self._on_press(t)
            self._prev[d] = bool(down[k])

    def _on_press(self, t: float) -> None:
        if self.phase == "devices" and not any(k == "tpose" for k, _ in self._pending):
            self._pending.append(("tpose", t))
        elif self.phase == "walk_in" and not any(k == "capture" for k, _ in self._pending):
            self._pending.append(("capture", t))

    def track(self, row: int) -> DeviceTrack:
        """The samples kept for device ``row`` as a track (time order), for :func:`mean_pose`."""
        n = int(min(self._count[row], RING))
        idx = (np.arange(self._count[row] - n, self._count[row])) % RING
        info = self.source.devices[row]
        return DeviceTrack(info.serial, info.cls, info.hint, self._t[row, idx], blender_to_vr_pos(self._p[row, idx]),
                           blender_to_vr_quat(self._q[row, idx]),
                           self._v[row, idx], self._trig[row, idx])

    def latest(self, row: int) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """Device ``row``'s newest sample (Blender space position, quaternion, valid), or None."""
        if row >= self._count.shape[0] or not self._count[row]:
            return None
        k = (self._count[row] - 1) % RING
        return self._p[row, k], self._q[row, k], bool(self._v[row, k])

    def set_driving(self, on: bool) -> None:
        self.driving = bool(on) and self.phase == "ready"
        self._t_solved = -math.inf  # the next tick writes a pose even if no sample is new

    def newest(self, row: int) -> float:
        return float(self._t[row, (self._count[row] - 1) % RING]) if self._count[row] else -math.inf

    def now(self) -> float:
        return self.source.now()

    # --- the Walk-In-Avatar steps ---------------------------------------------------------------
    def request(self, step: str, delay: float = 0.0) -> None:
        """Schedule ``step`` ("tpose" or "capture") at the source's time now + ``delay`` seconds
        (the panel's buttons and countdown)."""
        if step not in ("tpose", "capture"):
            raise ValueError(step)
        self._pending = [p for p in self._pending if p[0] != step]
        self._pending.append((step, self.now() + delay))

    def countdown(self) -> float | None:
        """Seconds until the next scheduled step, or None."""
        if not self._pending:
            return None
        return max(0.0, self._pending[0][1] - self.now())

    def _run_pending(self) -> None:
        while self._pending:
            step, t = self._pending[0]
            rows = [r for r, d in enumerate(self.source.devices) if d.connected and self._count[r]]
            reached = all(self.newest(r) >= t for r in rows)
            if not reached and self.now() < t + WAIT_S:
                return
            self._pending.pop(0)
            try:
                if step == "tpose":
                    self.do_tpose(t)
                elif self.ident is not None:  # a capture (again, after one, keeps the same T-pose)
                    self.do_capture(t)
            except AvatarGoError as exc:
                self.message = str(exc)

    def _points(self, t: float) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
        pts = {}
        for r, d in enumerate(self.source.devices):
            if self._count[r] and self._v[r].any():
                pts[d.serial] = (d.cls,) + mean_pose(self.track(r), t)
        return pts

    def do_tpose(self, t: float) -> None:
        """The T-pose at source time ``t``: roles from the geometry, the avatar scaled and placed."""
        pts = self._points(t)
        hints = {d.serial: d.hint for d in self.source.devices if d.hint}
        ident, placement = tpose_step(pts, self.tpose, hints, self.opts.scale)
        self.ident, self.placement, self.tpose_pts, self.t_tpose = ident, placement, pts, t
        self.calib = self.setup = self._setup_body = self.grip_state = None
        self._capture = None
        self.driving = False
        self.phase = "walk_in"
        self.warnings = list(ident.warnings)
        self._show_mannequin()
        self.message = f"Scale {placement.scale:.3f}: walk into the avatar, match its pose, then press a trigger (or Capture)"

    def _show_mannequin(self) -> None:
        """The scaled, placed avatar in its T-pose (what the user walks into)."""
        zero = {r: (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])) for r in DEVICE_ROLES}
        cal = Calibration(mode="tpose", roles=dict(self.ident.roles), placement=self.placement, forward=self.ident.forward,
                          offsets=zero, w0=np.zeros(3), t_tpose=self.t_tpose, t_capture=self.t_tpose, rig_name=self.rig.name)
        st = prepare(self.rig, self.tpose, cal)
        K = st.keyed.size
        D = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (1, K + 1, 4)).copy()
        hips = st.ref_pos[st.hips][None]
        pose = Pose(st, D, hips, np.zeros((1, 6, 3)), np.zeros((1, 6, 4)), np.zeros((1, 4), dtype=bool))
        rot, loc = to_basis(st, pose)
        self.basis[:] = self.initial
        self._write(st.out_bones, rot[0], st.hips, loc[0])

    def do_capture(self, t: float) -> None:
        """The capture at source time ``t``: the exact offsets, then the solve is prepared."""
        if self.ident is None:
            raise CalibrationError("capture before the T-pose: press T-pose first")
        rows = {d.serial: r for r, d in enumerate(self.source.devices)}
        capture = {}
        for serial in self.ident.roles.values():
            capture[serial] = mean_pose(self.track(rows[serial]), t)
        calib = capture_step(self.rig, self.tpose, self.ident, self.placement, self.tpose_pts, capture,
                             self.opts.offsets, self.t_tpose, t)
        self._capture = (capture, t)
        self.use_calibration(calib)
        self.message = "Captured: the avatar follows you" if self.driving else "Captured: press Drive"

    def use_calibration(self, calib: Calibration) -> None:
        """Prepare the solve for ``calib`` (captured, loaded from a file, or rescaled)."""
        rows = {d.serial for d in self.source.devices}
        missing = [f"{r} ({s})" for r, s in calib.roles.items() if s not in rows]
        if missing:
            raise CalibrationError(f"the calibration's devices are not here: {', '.join(missing)}; calibrate again")
        fopts = None
        if self.opts.fingers:
            name = self.opts.controller or self.source.meta.get(fg.META_KEY) or fg.DEFAULT_CONTROLLER
            try:
                ctrl = fg.controller_for(name)
            except KeyError:
                raise CalibrationError(f"unknown controller model '{name}' (known: {', '.join(fg.CONTROLLERS)})") from None
            fopts = FingerOptions(controller=ctrl.name, curl_deg=self.opts.finger_curl)
        setup = prepare(self.rig, self.tpose, calib, fopts)
        if setup.grip is not None:
            setup.grip.trigger_grid()  # solved now, not on the first tick
            self.grip_state = setup.grip.initial_state()
        self.calib, self.setup = calib, setup
        self.placement = calib.placement  # a loaded or rescaled calibration moves the avatar
        self._setup_body = replace(setup, grip=None)
        self._role_rows = np.array([[d.serial for d in self.source.devices].index(calib.roles[r]) for r in DEVICE_ROLES])
        self._hand_rows = self._role_rows[self._hand_roles][:, None]
        self._hk = np.arange(len(self._hand_roles))
        self.phase = "ready"
        self.driving = self.opts.drive
        self._t_solved = -math.inf

    def set_offsets(self, mode: str) -> None:
        """Exact or fixed offsets; after a capture the solve switches at once (both come from the
        same T-pose and capture moments)."""
        self.opts.offsets = mode
        if self.phase == "ready" and self.ident is not None and self._capture is not None:
            capture, t = self._capture
            self.use_calibration(capture_step(self.rig, self.tpose, self.ident, self.placement, self.tpose_pts, capture,
                                              mode, self.t_tpose, t))

    def set_fingers(self, on: bool) -> None:
        self.opts.fingers = bool(on)
        if self.calib is not None and on and (self.setup is None or self.setup.grip is None):
            self.use_calibration(self.calib)
        if not on and self.setup is not None and self.setup.grip is not None:
            fb = self.setup.grip.hands.joint_bones
            self.basis[fb] = self.initial[fb]
            self.dirty = True

    # --- the tick ---------------------------------------------------------------------------------
    def sample_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The six role devices at source time ``t`` (Blender space), as batch samples a log:
        (1, 6, 3), (1, 6, 4), (1, 6) triggers (NaN: none) and (6,) held. The last two samples of
        each device settle almost every tick; lost tracking and sparse triggers look further back."""
        out = self._sample_last_two(t)
        return out if out is not None else self._sample(t)

    def _sample_last_two(self, t: float):
        """The common case: every device's newest sample is at ``t`` (exact) or just after it, the
        one before at or before ``t``, and the samples used are valid and carry their triggers."""
        rows = self._role_rows
        c = self._count[rows]
        i0 = (c - 1) % RING
        i1 = (c - 2) % RING
        t0, t1 = self._t[rows, i0], self._t[rows, i1]
        v0, v1 = self._v[rows, i0], self._v[rows, i1]
        exact = t0 <= t
        interp = ~exact & v0
        if not ((exact & v0) | (~exact & (t1 <= t) & v1)).all():
            return None  # lost tracking at t, or a device more than one sample ahead
        a = np.where(interp, (t - t1) / np.where(interp, t0 - t1, 1.0), 0.0)
        use = np.where(exact, i0, i1)  # the sample at or before t
        p = self._p[rows, use]
        q = self._q[rows, use]
        if interp.any():
            p = p + a[:, None] * (self._p[rows, i0] - p)
            q = np.where(interp[:, None], rq.qslerp(q, self._q[rows, i0], a), q)
        trig = np.full(rows.size, np.nan)
        h = self._hand_roles
        hr = self._hand_rows[:, 0]
        tr_use, tr_new = self._trig[hr, use[h]], self._trig[hr, i0[h]]
        ih = interp[h]
        if not (np.isfinite(tr_use).all() and (np.isfinite(tr_new) | ~ih).all()):
            return None  # a trigger missing around t: batch interpolates over the ones that exist
        v_use = np.clip(tr_use, 0.0, 1.0)
        trig[h] = np.where(ih, v_use + a[h] * (np.clip(tr_new, 0.0, 1.0) - v_use), v_use)
        return p[None], q[None], trig[None], np.zeros(rows.size, dtype=bool)

    def _sample(self, t: float):
        """The general case: the newest WINDOW samples of each device."""
        back = self._back
        rows = self._role_rows
        idx = (self._count[rows][:, None] - 1 - back) % RING  # newest first
        tt = self._t[rows[:, None], idx]
        vv = self._v[rows[:, None], idx]
        le = tt <= t
        at = np.argmax(le, axis=1)  # the latest sample at or before t
        r6 = self._r6
        vi = vv[r6, at]
        nxt = np.maximum(at - 1, 0)
        ti, tj = tt[r6, at], tt[r6, nxt]
        interp = vi & vv[r6, nxt] & (nxt < at)
        a = np.where(interp, np.clip((t - ti) / np.where(tj > ti, tj - ti, 1.0), 0.0, 1.0), 0.0)
        held = ~vi
        i_use = at
        if held.any():  # the last valid sample at or before t is held
            ok = vv & (back >= at[:, None])
            i_use = np.where(held, np.where(ok.any(axis=1), np.argmax(ok, axis=1), at), at)
        ri = idx[r6, i_use]
        p = self._p[rows, ri]
        q = self._q[rows, ri]
        if interp.any():
            rj = idx[r6, nxt]
            pj = self._p[rows, rj]
            qj = self._q[rows, rj]
            p = p + a[:, None] * (pj - p)
            q = np.where(interp[:, None], rq.qslerp(q, qj, a), q)
        trig = np.full(rows.size, np.nan)
        h = self._hand_roles
        tr = self._trig[self._hand_rows, idx[h]]
        fin = vv[h] & np.isfinite(tr)
        hk = self._hk
        at_h, nx_h = at[h], nxt[h]
        if fin[hk, at_h].all() and (fin[hk, nx_h] | (at_h == 0)).all():
            # both bracketing samples carry a trigger: batch's np.interp is this lerp
            v0, v1 = np.clip(tr[hk, at_h], 0.0, 1.0), np.clip(tr[hk, nx_h], 0.0, 1.0)
            trig[h] = np.where(interp[h], v0 + a[h] * (v1 - v0), v0)
        else:
            for j, k in enumerate(h):
                f = fin[j]
                if f.any():  # as batch: np.interp over the valid samples that carry a trigger
                    trig[k] = np.interp(t, tt[k, f][::-1], np.clip(tr[j, f][::-1], 0.0, 1.0))
        return p[None], q[None], trig[None], held

    def solve_time(self) -> float:
        """The newest moment all six role devices have reached; a device that has sent nothing
        for STALE_S (switched off, out of battery) is left out: it holds its last pose."""
        rows = self._role_rows
        newest = self._t[rows, (self._count[rows] - 1) % RING]
        devs = self.source.devices
        gone = np.array([not devs[r].connected for r in rows.tolist()])  # SteamVR says so at once
        self._stale = (newest < newest.max() - STALE_S) | gone
        if self._stale.all():
            self._stale[:] = False
        return float(newest[~self._stale].min())

    def tick(self) -> bool:
        """One tick: drain the source, run due steps, solve the newest moment. True when the
        ``basis`` buffer changed (the caller then writes it with one ``foreach_set``)."""
        self.stats.ticks += 1
        s = self.source.poll()
        if s is not None:
            self._ingest(s)
        if self._pending:
            self._run_pending()
        if self.phase == "walk_in":
            self._walk_in_distances()
        elif self.phase == "ready" and self.driving:
            t = self.solve_time()
            if t > self._t_solved:
                self._t_solved = t
                self.solve_now(t)
        changed, self.dirty = self.dirty, False
        return changed

    def solve_now(self, t: float) -> Pose:
        P, Q, trig, held = self.sample_at(t)
        fingers = self.opts.fingers and self.setup.grip is not None
        st = self.setup if fingers else self._setup_body
        state = self.grip_state if fingers else None
        skipped = state.skipped if state is not None else 0
        pose = solve(st, P, Q, trig if fingers else None, state)
        if state is not None and state.skipped > skipped:
            # the grip has not changed since the last tick: its rows of the buffer stand as they are
            body = self._setup_body
            rot, loc = to_basis(body, pose)
            self._write(body.out_bones, rot[0], body.hips, loc[0])
        else:
            rot, loc = to_basis(st, pose)
            self._write(st.out_bones, rot[0], st.hips, loc[0])
        self.held = held | self._stale
        self.last_pose = pose
        self.stats.solved += 1
        return pose

    def _write(self, bones: np.ndarray, rot: np.ndarray, hips: int, loc: np.ndarray) -> None:
        m = rq.qtomat(rot)  # (K, 3, 3)
        b = self.basis
        b[bones, :3, :3] = m.transpose(0, 2, 1)  # stored transposed: Blender's matrices are column-major
        b[bones, 3, :3] = 0.0
        b[hips, 3, :3] = loc
        self.dirty = True

    def _walk_in_distances(self) -> None:
        """How far each device is from where it was at the T-pose press. The avatar was scaled
        and placed from that moment (its eyes at the HMD, facing the user's forward), so standing
        inside it means bringing every device back there: the readout goes to zero."""
        rows = {d.serial: r for r, d in enumerate(self.source.devices)}
        out = {}
        for role, serial in self.ident.roles.items():
            r = rows[serial]
            if self._count[r] and serial in self.tpose_pts:
                k = (self._count[r] - 1) % RING
                out[role] = float(np.linalg.norm(self._p[r, k] - self.tpose_pts[serial][1]))
        self.distances = out

    # --- recording --------------------------------------------------------------------------------
    def start_recording(self, path: str) -> Recorder:
        """Record every sample from now on, and the samples kept from before (from a second before
        the T-pose, so the take includes its walk-in and replays and retargets on its own)."""
        if self.recorder is not None:
            raise OutputError("already recording")
        meta = {"source": f"{LIVE_SOURCE} ({self.source.kind})", "recorded": time.strftime("%Y-%m-%d %H:%M:%S"),
                "rig": self.rig.name}
        meta.update(self.source.meta)
        if self.opts.controller:
            meta[fg.META_KEY] = self.opts.controller
        kept_from = float(self._history[0].t[0]) if self._history else math.inf
        if self.calib is not None and kept_from <= self.calib.t_tpose - 0.2:
            meta["tpose_at"] = repr(self.calib.t_tpose)  # the walk-in is in the take
            meta["capture_at"] = repr(self.calib.t_capture)
        rec = Recorder(path, meta)
        if self.calib is not None:  # beside every take: replays with --calibration whatever it holds
            rec.write_calibration(self.calib)
        for s in self._history:
            rec.write(s, self.source.devices)
        self._history, self._unmerged = [], 0
        self.recorder = rec
        return rec

    def stop_recording(self) -> Recorder | None:
        rec, self.recorder = self.recorder, None
        if rec is not None:
            rec.close()
            if self.calib is not None:
                rec.write_calibration(self.calib)  # the calibration the take was driven with
        return rec

    def close(self) -> None:
        self.stop_recording()
        self.source.close()

    # --- for the panel ----------------------------------------------------------------------------
    def device_rows(self) -> list[dict]:
        """Every device with class, role, serial and tracking state."""
        roles = {}
        if self.ident is not None:
            roles = {s: r for r, s in self.ident.roles.items()}
        out = []
        for r, d in enumerate(self.source.devices):
            n = int(self._count[r]) if r < self._count.shape[0] else 0
            k = (n - 1) % RING
            if not d.connected:
                state = "disconnected"
            elif n == 0:
                state = "waiting"
            elif not self._v[r, k]:
                state = "lost (holding)"
            elif self._t[r, k] < self._t[self._count > 0, (self._count[self._count > 0] - 1) % RING].max() - STALE_S:
                state = "silent (holding)"
            else:
                state = "tracking"
            out.append({"serial": d.serial, "class": d.cls, "role": roles.get(d.serial, d.hint or "?"), "state": state,
                        "model": d.model})
        return out

    def needs(self) -> str:
        """What is missing for a T-pose (empty when the device set is complete)."""
        have = {c: sum(1 for d in self.source.devices if d.cls == c and d.connected) for c in ("hmd", "controller", "tracker")}
        need = {"hmd": 1, "controller": 2, "tracker": 3}
        short = [f"{need[c] - have[c]} {c}{'s' if need[c] - have[c] > 1 else ''}" for c in need if have[c] < need[c]]
        return ("missing: " + ", ".join(short)) if short else ""

