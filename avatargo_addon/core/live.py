"""The live session (no bpy): the Walk-In-Avatar steps and the per-tick solve.

One :class:`Session` holds everything between ticks. :meth:`Session.tick` is the per-tick work the
modal operator, ``avatargo live``, the tests and the benchmark all call (through
:meth:`avatargo_addon.blender.live.Driver.tick`, which adds the one bulk write):

1. drain every pending sample from the source into the rings (:mod:`.rings`, Blender space) and
   the recording (:mod:`.recorder`);
2. find trigger presses (:mod:`.presses`, the rule batch uses): the first is the T-pose, the next
   the capture; the panel's buttons and a countdown schedule the same steps at a time;
3. once calibrated, solve body and fingers for the newest moment every role device has reached:
   each device's pose is interpolated to that time between its last two samples (lerp and slerp,
   holding the last valid pose when tracking is lost), exactly as batch retargeting samples a log,
   so a replayed log gives batch's pose at the same time;
4. write the result into a ``matrix_basis`` buffer laid out for one ``foreach_set``.

The calibration means are the batch ones too (:func:`.sampling.mean_pose` over the
:data:`.sampling.MEAN_WINDOW_S` before a press), taken from the samples the rings keep.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from . import fingers as fg
from . import rotations as rq
from .calibration import Calibration, Identification, Placement, capture_poses, capture_step, tpose_from
from .devices import CLASSES, DEVICE_ROLES, needs_message
from .errors import AvatarGoError, CalibrationError, OutputError
from .filters import OneEuro, filter_samples
from .grip import FingerOptions, GripState
from .logio import CONTROLLER_KEY, LIVE_SOURCE
from .presses import PressDetector
from .recorder import Recorder, SampleHistory
from .rings import STALE_S, DeviceRings
from .sampling import MEAN_WINDOW_S, PoseTrack
from .skeleton import Rig, TPose
from .solve import Pose, SolverSetup, prepare, solve, to_basis
from .sources import Samples, Source

#: a scheduled step waits at most this long (seconds of source time) for every device to reach its moment
WAIT_S = 0.25
#: the tick rates a session runs at (Hz): the panel's, ``avatargo live --rate``'s
TICK_RATE_RANGE = (10.0, 1000.0)
STEPS = ("tpose", "capture")


def check_tick_rate(rate: float) -> float:
    """``rate`` when it is within :data:`TICK_RATE_RANGE`, else a one-line error."""
    lo, hi = TICK_RATE_RANGE
    if not (lo <= rate <= hi):
        raise AvatarGoError(f"--rate {rate:g}: must be between {lo:g} and {hi:g} Hz")
    return float(rate)


@dataclass
class SessionOptions:
    offsets: str = "exact"  # exact | fixed
    fingers: bool = True
    controller: str | None = None  # None: the source's controller_model, else the Vive wand
    finger_curl: float = fg.CURL_DEG
    scale: float | None = None  # None: the user's eye height over the avatar's
    drive: bool = True  # drive the avatar as soon as the offsets are captured
    filter: OneEuro | None = None  # the One Euro filter on every device's samples (None: off)
    #: solve the newest sample's moment, extrapolating the devices behind it (less latency), instead
    #: of the newest moment all six have reached (batch's pose exactly)
    predict: bool = False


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
    #: the last 6000 latencies added (ms): a role device's sample arriving -> the first bone write using it
    latency_ms: list[float] = field(default_factory=list)
    behind_ms: list[float] = field(default_factory=list)  # the newest sample ahead of the moment solved (ms)

    def add(self, dt_us: float, wall: float, period: float | None = None) -> None:
        if period and self.tick_wall and wall - self.tick_wall[-1] > 2.0 * period:
            self.late += 1
        self.tick_us.append(dt_us)
        self.tick_wall.append(wall)
        if len(self.tick_us) > 1000:
            del self.tick_us[:-1000], self.tick_wall[:-1000]

    def add_latency(self, ms: np.ndarray, behind_ms: float) -> None:
        self.latency_ms.extend(ms.tolist())
        self.behind_ms.append(behind_ms)
        if len(self.latency_ms) > 6000:
            del self.latency_ms[:-6000]
        if len(self.behind_ms) > 1000:
            del self.behind_ms[:-1000]

    def summary(self) -> dict:
        a = np.array(self.tick_us) if self.tick_us else np.zeros(1)
        lat = np.array(self.latency_ms) if self.latency_ms else np.full(1, np.nan)
        beh = np.array(self.behind_ms) if self.behind_ms else np.full(1, np.nan)
        w = np.array(self.tick_wall)
        rate = (len(w) - 1) / (w[-1] - w[0]) if len(w) > 2 and w[-1] > w[0] else 0.0
        return {"ticks": self.ticks, "solved": self.solved, "samples": self.samples, "invalid": self.invalid,
                "dropped": self.dropped, "late": self.late, "tick_us_median": float(np.median(a)),
                "tick_us_p99": float(np.percentile(a, 99)), "rate_hz": float(rate),
                "latency_ms_median": float(np.median(lat)), "latency_ms_p99": float(np.percentile(lat, 99)),
                "behind_ms_median": float(np.median(beh))}


class Session:
    """A live session on one rig: devices -> T-pose -> walk-in -> capture -> driving.

    ``phase`` is "devices" (waiting for the T-pose), "walk_in" (the avatar is shown; waiting for the
    capture) or "ready" (calibrated). ``basis`` holds every pose bone's ``matrix_basis``, each
    stored transposed, so ``basis.ravel()`` is what ``pose.bones.foreach_set("matrix_basis", ...)``
    takes (Blender's matrices are column-major)."""

    def __init__(self, rig: Rig, tpose: TPose, source: Source, opts: SessionOptions | None = None,
                 initial_basis: np.ndarray | None = None) -> None:
        self.rig, self.tpose, self.source = rig, tpose, source
        self.opts = opts or SessionOptions()
        B = rig.n_real  # Blender's bones (a virtual wrist is solved, never written)
        if initial_basis is None:
            initial_basis = np.broadcast_to(np.eye(4), (B, 4, 4)).copy()
        self.initial = np.array(initial_basis, dtype=np.float32).reshape(B, 4, 4)
        self.basis = self.initial.copy()
        self.phase = "devices"
        self.message = "Stand in a T-pose and press a trigger (or the T-pose button)"
        self.warnings: list[str] = []
        #: what the session says of the rig itself (a scale applied, its sides swapped): kept in the
        #: warnings through every T-pose
        self.notes: list[str] = []
        self.stats = Stats()
        self.rings = DeviceRings(len(source.devices))
        self.press = PressDetector()
        self.history = SampleHistory()
        self.recorder: Recorder | None = None
        self._filters: dict = {}  # device row -> its One Euro filter's state
        self.ident: Identification | None = None
        self.placement: Placement | None = None
        self.t_tpose: float | None = None
        self.tpose_pts: dict | None = None
        self.calib: Calibration | None = None
        self.setup: SolverSetup | None = None
        #: the setup without the grip (fingers off, or a tick whose grip has not changed)
        self.body_setup: SolverSetup | None = None
        self.grip_state: GripState | None = None
        self.driving = False
        self.distances: dict[str, float] = {}  # walk-in: each device to where it was at the T-pose (m)
        #: steps waiting for every device to reach their moment: (step, source time)
        self.pending: list[tuple[str, float]] = []
        self.t_solved = -math.inf  # the source time of the last pose solved
        self._capture: tuple[dict, float] | None = None  # the capture's device poses and time
        self._ctrl = np.zeros(0, dtype=bool)
        self._stale = np.zeros(len(DEVICE_ROLES), dtype=bool)
        self.held = np.zeros(len(DEVICE_ROLES), dtype=bool)  # role devices holding their last pose
        self.last_pose: Pose | None = None
        #: when the samples of the last pose solved arrived (perf_counter, 6) and how far the newest
        #: sample was ahead of its moment (s): the driver turns them into latencies once it has written
        self.used_arrivals: np.ndarray | None = None
        self.behind_s = 0.0
        self._counted = np.full(len(DEVICE_ROLES), -np.inf)  # the newest sample time counted, per role
        self.dirty = True  # the buffer changed since the last write
        self._fingers_due = False

    @property
    def presses(self) -> list[float]:
        return self.press.presses

    # --- samples ------------------------------------------------------------------------------
    def ingest(self, s: Samples) -> None:
        """Take one batch from the source: rings, presses, then the recording or the kept history."""
        devices = self.source.devices
        self.rings.grow(len(devices))
        raw = s
        filtered = False
        if self.opts.filter is not None and s.n > 0:
            p, q = filter_samples(self._filters, self.opts.filter, s.t, s.dev, s.p, s.q, s.valid)
            s, filtered = replace(s, p=p, q=q), True
        s, dropped = self.rings.ingest(s)
        # a recording holds the samples as they came (retargeted with the same --filter, the same pose)
        raw = raw.select(self.rings.last_keep) if filtered else s
        self.stats.dropped += dropped
        if s.n == 0:
            return
        self.stats.samples += s.n
        self.stats.invalid += int((~s.valid).sum())
        if self._ctrl.shape[0] != len(devices):
            self._ctrl = np.array([d.cls == "controller" for d in devices])
        seen = len(self.press.found.ignored)
        for t in self.press.feed(s.t, s.dev, s.trigger, self._ctrl):
            self.on_press(t)
        if len(self.press.found.ignored) > seen and self.phase != "ready":
            self.warnings.extend(self.press.found.messages()[seen:])  # the panel says a press was lost
        if self.recorder is not None:
            self.recorder.write(raw, devices)
        else:
            self.history.add(raw, self.t_tpose)

    def on_press(self, t: float) -> None:
        """A trigger press at source time ``t``: the T-pose, then the capture."""
        if self.phase == "devices" and not any(k == "tpose" for k, _ in self.pending):
            self.pending.append(("tpose", t))
        elif self.phase == "walk_in" and not any(k == "capture" for k, _ in self.pending):
            self.pending.append(("capture", t))

    def track(self, row: int):
        """The samples kept for device ``row`` (Blender space), for :func:`.sampling.mean_pose`."""
        return self.rings.track(row, self.source.devices[row].serial)

    def latest(self, row: int) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """Device ``row``'s newest sample (Blender space position, quaternion, valid), or None."""
        return self.rings.latest(row)

    def set_driving(self, on: bool) -> None:
        self.driving = bool(on) and self.phase == "ready"
        self.t_solved = -math.inf  # the next tick writes a pose even if no sample is new

    def now(self) -> float:
        return self.source.now()

    # --- the Walk-In-Avatar steps ---------------------------------------------------------------
    def request(self, step: str, delay: float = 0.0) -> None:
        """Schedule ``step`` ("tpose" or "capture") at the source's time now + ``delay`` seconds
        (the panel's buttons and countdown)."""
        if step not in STEPS:
            raise ValueError(step)
        self.pending = [p for p in self.pending if p[0] != step]
        self.pending.append((step, self.now() + delay))

    def countdown(self) -> float | None:
        """Seconds until the next scheduled step, or None."""
        if not self.pending:
            return None
        return max(0.0, self.pending[0][1] - self.now())

    def _run_pending(self) -> None:
        rings = self.rings
        while self.pending:
            step, t = self.pending[0]
            rows = [r for r, d in enumerate(self.source.devices) if d.connected and rings.count[r]]
            reached = all(rings.newest(r) >= t for r in rows)
            if not reached and self.now() < t + WAIT_S:
                return
            self.pending.pop(0)
            try:
                if step == "tpose":
                    self.do_tpose(t)
                elif self.ident is not None:  # a capture (again, after one, keeps the same T-pose)
                    self.do_capture(t)
            except AvatarGoError as exc:
                self.message = str(exc)

    def _tracks(self) -> dict[str, tuple[str, PoseTrack]]:
        """The samples kept of the devices that have tracked, by serial, for a press
        (:func:`.calibration.tpose_from`, :func:`.calibration.capture_poses`)."""
        return {d.serial: (d.cls, self.track(r)) for r, d in enumerate(self.source.devices)
                if self.rings.count[r] and self.rings.v[r].any()}

    def do_tpose(self, t: float) -> None:
        """The T-pose at source time ``t``: roles from the geometry, the avatar scaled and placed."""
        hints = {d.serial: d.hint for d in self.source.devices if d.hint}
        ident, placement, pts, left_out = tpose_from(self._tracks(), t, self.tpose, hints, self.opts.scale,
                                                     "do the T-pose again when every device is tracked")
        self.ident, self.placement, self.tpose_pts, self.t_tpose = ident, placement, pts, t
        self.source.roles_known(dict(ident.roles))
        self.calib = self.setup = self.body_setup = self.grip_state = None
        self._capture = None
        self.driving = False
        self.phase = "walk_in"
        self.warnings = [*self.notes, *ident.warnings, *self.press.found.messages()]  # presses lost so far
        self.warnings += left_out  # devices beyond the six, lost at the T-pose
        self._show_mannequin()
        self.message = (f"Scale {placement.scale:.3f}: walk into the avatar, match its pose, "
                        "then press a trigger (or Capture)")

    def _show_mannequin(self) -> None:
        """The scaled, placed avatar in its T-pose (what the user walks into)."""
        assert self.ident is not None and self.placement is not None and self.t_tpose is not None
        zero = {r: (np.zeros(3), rq.IDENTITY.copy()) for r in DEVICE_ROLES}
        cal = Calibration(
            mode="tpose",
            roles=dict(self.ident.roles),
            placement=self.placement,
            forward=self.ident.forward,
            offsets=zero,
            w0=np.zeros(3),
            t_tpose=self.t_tpose,
            t_capture=self.t_tpose,
            rig_name=self.rig.name,
        )
        st = prepare(self.rig, self.tpose, cal)
        rot, loc = to_basis(st, Pose.reference(st))
        self.basis[:] = self.initial
        self._write(st.out_bones, rot[0], st.loc_bone, loc[0])

    def do_capture(self, t: float) -> None:
        """The capture at source time ``t``: the exact offsets, then the solve is prepared."""
        if self.ident is None or self.placement is None or self.tpose_pts is None or self.t_tpose is None:
            raise CalibrationError("capture before the T-pose: press T-pose first")
        roles = self.ident.roles
        capture = capture_poses(self._tracks(), roles, t, "capture again when every device is tracked")
        calib = capture_step(
            self.rig,
            self.tpose,
            self.ident,
            self.placement,
            self.tpose_pts,
            capture,
            self.opts.offsets,
            self.t_tpose,
            t,
        )
        self._capture = (capture, t)
        self.use_calibration(calib)
        self.message = "Captured: the avatar follows you" if self.driving else "Captured: press Drive"

    def use_calibration(self, calib: Calibration) -> None:
        """Prepare the solve for ``calib`` (captured, loaded from a file, or rescaled)."""
        serials = [d.serial for d in self.source.devices]
        missing = [f"{r} ({s})" for r, s in calib.roles.items() if s not in serials]
        if missing:
            raise CalibrationError(f"the calibration's devices are not here: {', '.join(missing)}; calibrate again")
        fopts = None
        if self.opts.fingers:
            ctrl = fg.controller_for(
                self.opts.controller or self.source.meta.get(CONTROLLER_KEY) or fg.DEFAULT_CONTROLLER
            )
            fopts = FingerOptions(controller=ctrl.name, curl_deg=self.opts.finger_curl)
        setup = prepare(self.rig, self.tpose, calib, fopts)
        if setup.grip is not None:
            setup.grip.trigger_grid()  # solved now, not on the first tick
            self.grip_state = setup.grip.initial_state()
        self.calib, self.setup = calib, setup
        self.placement = calib.placement  # a loaded or rescaled calibration moves the avatar
        self.body_setup = replace(setup, grip=None)
        self.rings.use_roles(np.array([serials.index(calib.roles[r]) for r in DEVICE_ROLES]))
        self.phase = "ready"
        self.driving = self.opts.drive
        self.t_solved = -math.inf
        self._fingers_due = True  # the first pose writes the grip, even one that has not moved since prepare

    def set_offsets(self, mode: str) -> None:
        """Exact or fixed offsets; after a capture the solve switches at once (both come from the
        same T-pose and capture moments)."""
        self.opts.offsets = mode
        if (
            self.phase == "ready"
            and self.ident is not None
            and self._capture is not None
            and self.placement is not None
            and self.tpose_pts is not None
            and self.t_tpose is not None
        ):
            capture, t = self._capture
            self.use_calibration(
                capture_step(
                    self.rig, self.tpose, self.ident, self.placement, self.tpose_pts, capture, mode, self.t_tpose, t
                )
            )

    def set_fingers(self, on: bool) -> None:
        self.opts.fingers = bool(on)
        if self.calib is not None and on and (self.setup is None or self.setup.grip is None):
            self.use_calibration(self.calib)
        self._fingers_due = self._fingers_due or on
        if not on and self.setup is not None and self.setup.grip is not None:
            fb = self.setup.grip.hands.joint_bones
            self.basis[fb] = self.initial[fb]
            self.dirty = True

    # --- the tick ---------------------------------------------------------------------------------
    def solve_time(self) -> float:
        """The newest moment all six role devices have reached; a device that has sent nothing
        for :data:`.rings.STALE_S` (switched off, out of battery) or that the source reports
        disconnected is left out: it holds its last pose."""
        devs = self.source.devices
        gone = [not devs[r].connected for r in self.rings.role_rows.tolist()]
        t, self._stale = self.rings.solve_time(gone, self.opts.predict)
        return t

    def tick(self) -> bool:
        """One tick: drain the source, run due steps, solve the newest moment. True when the
        ``basis`` buffer changed (the caller then writes it with one ``foreach_set``)."""
        self.stats.ticks += 1
        s = self.source.poll()
        if s is not None:
            self.ingest(s)
        if self.pending:
            self._run_pending()
        if self.phase == "walk_in":
            self._walk_in_distances()
        elif self.phase == "ready" and self.driving:
            t = self.solve_time()
            if t > self.t_solved:
                self.t_solved = t
                self.solve_now(t)
        changed, self.dirty = self.dirty, False
        return changed

    def solve_now(self, t: float) -> Pose:
        """Solve and write the pose at source time ``t`` (the sampling of :mod:`.rings`)."""
        assert self.setup is not None and self.body_setup is not None
        P, Q, trig, held = self.rings.sample_at(t, self.opts.predict)
        fingers = self.opts.fingers and self.setup.grip is not None
        st = self.setup if fingers else self.body_setup
        state = self.grip_state if fingers else None
        skipped = state.skipped if state is not None else 0
        pose = solve(st, P, Q, trig if fingers else None, state)
        if state is not None and state.skipped > skipped and not self._fingers_due:
            # the grip has not changed since the last tick: its rows of the buffer stand as they are
            body = self.body_setup
            rot, loc = to_basis(body, pose)
            self._write(body.out_bones, rot[0], body.loc_bone, loc[0])
        else:
            rot, loc = to_basis(st, pose)
            self._write(st.out_bones, rot[0], st.loc_bone, loc[0])
            self._fingers_due = self._fingers_due and not fingers
        self.held = held | self._stale
        self.last_pose = pose
        self.stats.solved += 1
        arrived, used_t, self.behind_s = self.rings.arrivals_at(t)
        new = used_t > self._counted  # each sample counts once: at the first pose that uses it
        self._counted = np.maximum(self._counted, used_t)
        self.used_arrivals = arrived[new]
        return pose

    def _write(self, bones: np.ndarray, rot: np.ndarray, loc_bone: int, loc: np.ndarray) -> None:
        m = rq.qtomat(rot)  # (K, 3, 3)
        b = self.basis
        b[bones, :3, :3] = m.transpose(0, 2, 1)  # stored transposed: Blender's matrices are column-major
        b[bones, 3, :3] = 0.0
        b[loc_bone, 3, :3] = loc
        self.dirty = True

    def _walk_in_distances(self) -> None:
        """How far each device is from where it was at the T-pose press. The avatar was scaled
        and placed from that moment (its eyes at the HMD, facing the user's forward), so standing
        inside it means bringing every device back there: the readout goes to zero."""
        assert self.ident is not None and self.tpose_pts is not None
        rows = {d.serial: r for r, d in enumerate(self.source.devices)}
        out = {}
        for role, serial in self.ident.roles.items():
            last = self.rings.latest(rows[serial])
            if last is not None and serial in self.tpose_pts:
                out[role] = float(np.linalg.norm(last[0] - self.tpose_pts[serial][1]))
        self.distances = out

    # --- recording --------------------------------------------------------------------------------
    def start_recording(self, path: str) -> Recorder:
        """Record every sample from now on, and the samples kept from before (from a second before
        the T-pose, so the take includes its walk-in and replays and retargets on its own)."""
        if self.recorder is not None:
            raise OutputError("already recording")
        meta = {
            "source": f"{LIVE_SOURCE} ({self.source.kind})",
            "recorded": time.strftime("%Y-%m-%d %H:%M:%S"),
            "rig": self.rig.name,
        }
        meta.update(self.source.meta)
        if self.opts.controller:
            meta[CONTROLLER_KEY] = self.opts.controller
        if self.calib is not None and self.history.first_time <= self.calib.t_tpose - MEAN_WINDOW_S:
            meta["tpose_at"] = repr(self.calib.t_tpose)  # the walk-in is in the take
            meta["capture_at"] = repr(self.calib.t_capture)
        rec = Recorder(path, meta)
        if self.calib is not None:  # beside every take: replays with --calibration whatever it holds
            rec.write_calibration(self.calib)
        for s in self.history.batches:
            rec.write(s, self.source.devices)
        self.history.clear()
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
        rings = self.rings
        newest = rings.newest_times()
        latest_any = float(newest.max()) if newest.size else -math.inf
        out = []
        for r, d in enumerate(self.source.devices):
            last = rings.latest(r) if r < rings.devices else None
            if not d.connected:
                state = "disconnected"
            elif last is None:
                state = "waiting"
            elif not last[2]:
                state = "lost (holding)"
            elif newest[r] < latest_any - STALE_S:
                state = "silent (holding)"
            else:
                state = "tracking"
            out.append(
                {
                    "serial": d.serial,
                    "class": d.cls,
                    "role": roles.get(d.serial, d.hint or "?"),
                    "state": state,
                    "model": d.model,
                }
            )
        return out

    def needs(self) -> str:
        """What is missing for a T-pose (empty when the device set is complete)."""
        have = {c: sum(1 for d in self.source.devices if d.cls == c and d.connected) for c in CLASSES}
        short = needs_message(have)
        return f"missing: {short}" if short else ""
