"""Blender glue of the live session: one :class:`Driver` per armature.

:meth:`Driver.tick` is the whole per-tick work: the core session's tick, then one bulk
``foreach_set`` of every pose bone's ``matrix_basis`` and one ``update_tag`` (no depsgraph update).
The modal operator calls it from its window timer; ``avatargo live``, the tests and the benchmark
call it headless. Nothing here runs the solve: that is :mod:`avatargo_addon.core.live`.
"""
from __future__ import annotations

import contextlib
import os
import time

import bpy
import numpy as np
from mathutils import Matrix

from ..core.batch import frame_times, sample_devices, sample_triggers
from ..core.calibration import Calibration
from ..core.errors import AvatarGoError, CalibrationError
from ..core.files import load_calibration, save_calibration
from ..core.live import Session, SessionOptions, check_tick_rate
from ..core.logio import read_log
from ..core.recorder import check_recording_path
from ..core.skeleton import compute_tpose
from ..core.solve import solve, to_basis
from ..core.sources import ReplaySource, Source, SteamVRSource, VirtualClock
from ..core.vmc import VMCSender, VMCSource
from . import bake, rigio, verify

DEVICES_COLLECTION = "AvatarGo Live Devices"


def _basis_now(arm) -> np.ndarray:
    pb = arm.pose.bones
    buf = np.empty(len(pb) * 16, dtype=np.float32)
    pb.foreach_get("matrix_basis", buf)
    return buf.reshape(len(pb), 4, 4)


class Driver:
    """The live session on one armature, and everything it changed, so that stop can put it back."""

    def __init__(
        self, arm, source, opts: SessionOptions | None = None, empties: bool = True, period: float | None = None
    ):
        if arm is None or arm.type != "ARMATURE":
            raise AvatarGoError("select the avatar's armature first")
        names = [b.name for b in arm.data.bones]
        if [p.name for p in arm.pose.bones] != names:
            raise AvatarGoError(f"{arm.name}: pose bones and bones differ in order; re-import the rig")
        rigio.check_editable(arm)
        rig = rigio.read_rig(arm)
        mirror_note = rig.map(rigio.mapping_overrides(arm), rigio.TABLE).mirrored_note()
        mode_note = rigio.leave_edit_mode(arm)
        self.arm = arm
        self.arm_name = arm.name
        self.period = period
        self.session = Session(rig, compute_tpose(rig), source, opts, _basis_now(arm))
        scale_note = rigio.apply_object_scale(arm)  # the rig maps: only now is the armature changed
        self.session.notes = [f"{arm.name}: {note}" for note in (mode_note, scale_note, mirror_note) if note]
        self.session.warnings = list(self.session.notes)
        self.muted: dict = {}  # what rigio.take_over switched off while driving (restored on stop)
        self.start_matrix = arm.matrix_world.copy()
        ad = arm.animation_data
        # the armature's own animation would overwrite the live pose: set it aside while driving
        self.current = ad.action if ad is not None else None  # the action the armature gets back on stop
        self.use_nla = ad.use_nla if ad is not None else True
        if ad is not None:
            ad.action = None
            ad.use_nla = False
        self._scaled_for = None
        self._checked = None  # the calibration the last Blender check was made under
        self.check: dict | None = None  # that check (verify.summary)
        self.empties: dict[str, object] = {}
        self.show_empties = empties
        self.takes: list[str] = []
        self.alive = True
        self.vmc_out: VMCSender | None = None  # the avatar sent out as a VMC performer (start_vmc_out)
        self._vmc_setup = None

    def start_vmc_out(self, target: str) -> None:
        """Send every pose to a VMC receiver at ``HOST:PORT`` (``PORT`` alone: this computer)."""
        host, _, port = target.rpartition(":")
        try:
            port_n = int(port)
        except ValueError:
            raise AvatarGoError(f"VMC output '{target}': use HOST:PORT, e.g. 127.0.0.1:39540") from None
        self.vmc_out = VMCSender(host or "127.0.0.1", port_n, None)

    # --- the tick ---------------------------------------------------------------------------------
    def tick(self) -> bool:
        """Drain, solve, write: returns True when the pose was written."""
        t0 = time.perf_counter()
        s = self.session
        changed = s.tick()
        if s.placement is not None and self._scaled_for is not s.placement:
            self._apply_scale(s.placement.scale)
        if changed:
            self.arm.pose.bones.foreach_set("matrix_basis", s.basis.ravel())
            self.arm.update_tag()
            if s.used_arrivals is not None:  # the latency this tick added, arrival to bone write
                s.stats.add_latency((time.perf_counter() - s.used_arrivals) * 1e3, s.behind_s * 1e3)
                s.used_arrivals = None
            if self.vmc_out is not None and s.last_pose is not None and s.setup is not None and s.phase == "ready":
                if self._vmc_setup is not s.setup:
                    self.vmc_out.prepare(s.setup)
                    self._vmc_setup = s.setup
                self.vmc_out.send(s.last_pose)
        if self.show_empties:
            self._update_empties()
        s.stats.add((time.perf_counter() - t0) * 1e6, t0, self.period)
        if changed and s.last_pose is not None and s.calib is not None and self._checked is not s.calib:
            if not self.muted and s.setup is not None:
                self.muted = rigio.take_over(self.arm, s.rig, s.setup.out_bones)
                what = [f"{m['bone']} {m['type']}" for m in self.muted["muted_constraints"]]
                what += [f"{d['bone']} driver {d['channel']}" for d in self.muted["muted_drivers"]]
                if what:
                    s.warnings.append(f"muted while driving: {', '.join(what)}")
                if self.muted["pose_position"]:
                    s.warnings.append(f"{self.arm.name} showed its rest position: Pose Position while driving")
                self.arm.update_tag()
            self.verify_pose()
        return changed

    def verify_pose(self) -> dict:
        """Blender's evaluation of the pose just written against the solve's (once after each
        capture or calibration; a warning joins the session's when it differs by over 1 mm)."""
        s = self.session
        assert s.last_pose is not None
        self.check = verify.check_now(self.arm, s.rig, s.last_pose)
        self._checked = s.calib
        warn = verify.warning(self.check)
        if warn:
            s.warnings.append(warn)
        return self.check

    def _apply_scale(self, scale: float) -> None:
        self.arm.matrix_world = Matrix.Diagonal((scale, scale, scale, 1.0)) @ self.start_matrix
        self._scaled_for = self.session.placement

    # --- device empties ----------------------------------------------------------------------------
    def _update_empties(self) -> None:
        s = self.session
        devs = s.source.devices
        if len(self.empties) < len(devs):
            coll = bpy.data.collections.get(DEVICES_COLLECTION)
            if coll is None:
                coll = bpy.data.collections.new(DEVICES_COLLECTION)
                bpy.context.scene.collection.children.link(coll)
            for d in devs:
                if d.serial in self.empties:
                    continue
                name = f"AG {d.cls} {d.serial}"
                e = bpy.data.objects.get(name)
                if e is None or e.type != "EMPTY":
                    e = bpy.data.objects.new(name, None)
                    coll.objects.link(e)
                e.empty_display_type = "ARROWS"
                e.empty_display_size = 0.12 if d.cls == "hmd" else 0.08
                e.show_name = True
                e.rotation_mode = "QUATERNION"
                e["avatargo_device"] = d.serial
                self.empties[d.serial] = e
        roles = {ser: r for r, ser in (s.ident.roles.items() if s.ident else ())}
        for r, d in enumerate(devs):
            e = self.empties.get(d.serial)
            last = s.latest(r)
            if e is None or last is None:
                continue
            try:
                p, q, valid = last
                if valid:
                    e.location = p.tolist()
                    e.rotation_quaternion = q.tolist()
                e.empty_display_type = "ARROWS" if valid else "SPHERE"  # lost tracking: held, shown as a ball
                label = roles.get(d.serial, d.hint or d.cls)
                if e.get("avatargo_role") != label:
                    e["avatargo_role"] = label
                    e.name = f"AG {label} {d.serial}"
            except ReferenceError:  # the user deleted it: make a new one on the next tick
                self.empties.pop(d.serial, None)

    def remove_empties(self) -> None:
        for e in list(self.empties.values()):
            with contextlib.suppress(ReferenceError):  # the user deleted it already
                bpy.data.objects.remove(e, do_unlink=True)
        self.empties.clear()
        coll = bpy.data.collections.get(DEVICES_COLLECTION)
        if coll is not None and not coll.objects:
            bpy.data.collections.remove(coll)

    # --- recording -------------------------------------------------------------------------------
    def start_recording(self, path: str) -> None:
        self.session.start_recording(path)

    def stop_recording(self, bake_take: bool = True) -> str | None:
        """Close the take's log and bake it onto the armature as an action (the earlier active
        action goes to a muted NLA track; the scene's fps is never changed). Returns the action's
        name, or None when nothing was recorded."""
        rec = self.session.stop_recording()
        if rec is None or not bake_take or rec.rows == 0 or self.session.calib is None:
            return None
        return self.bake_take(rec.path, rec.t_first, rec.t_last)

    def bake_take(self, path: str, t_from: float | None = None, t_to: float | None = None) -> str:
        """The batch solve of a recorded log with this session's calibration, at the scene's fps."""
        s = self.session
        log = read_log(path, require_full_set=True)
        scene = bpy.context.scene
        fps = scene.render.fps / scene.render.fps_base
        times = frame_times(log, fps)
        start = s.calib.t_capture if t_from is None else max(t_from, s.calib.t_capture)
        times = times[(times >= start) & (times <= (t_to if t_to is not None else log.t1))]
        if times.size < 2:
            raise AvatarGoError(f"the take after the capture is shorter than two frames: nothing was baked "
                                f"(the recording is kept: {path})")
        P, Q, _ = sample_devices(log, s.calib, times)
        st = s.setup if (s.opts.fingers and s.setup.grip is not None) else s.body_setup
        trig = sample_triggers(log, s.calib, times) if st.grip is not None else None
        rot, loc = to_basis(st, solve(st, P, Q, trig))
        arm = self.arm
        ad = arm.animation_data_create() if arm.animation_data is None else arm.animation_data
        if self.current is not None:
            bake.keep_in_nla(arm, self.current)  # the earlier take (or the armature's own action) is kept
        name = f"AvatarGo take {len(self.takes) + 1} ({os.path.basename(path)})"
        action = bake.bake_armature(arm, list(st.out_bones), rot, st.loc_bone, loc, name=name, start=scene.frame_start)
        action["avatargo_log"] = path
        action.use_fake_user = True
        self.takes.append(action.name)
        self.current = action  # while driving it stays aside; on stop it becomes the armature's action
        ad.action = None
        return action.name

    # --- calibration files -------------------------------------------------------------------------
    def save_calibration(self, path: str) -> None:
        """The session's calibration (roles keyed by device serial) as a calibration file."""
        if self.session.calib is None:
            raise CalibrationError("nothing to save: capture the offsets first")
        save_calibration(path, self.session.calib)

    def load_calibration(self, path: str, scale: float | None = None) -> Calibration:
        calib = load_calibration(path)
        if scale is not None and abs(scale - calib.scale) > 1e-9:
            calib = calib.rescaled(scale)
        self.session.use_calibration(calib)
        self._apply_scale(calib.scale)
        return calib

    def rescale(self, scale: float) -> None:
        """A new avatar scale after the capture: the calibration is rescaled, not redone."""
        s = self.session
        if s.calib is None:
            s.opts.scale = scale
            return
        s.use_calibration(s.calib.rescaled(scale))
        self._apply_scale(scale)

    # --- stop -------------------------------------------------------------------------------------
    def stop(self, restore: bool = True) -> None:
        """End the session: close the recording (baked) and the source, put the pose back."""
        if not self.alive:
            return
        self.alive = False
        try:
            if self.session.recorder is not None:
                self.stop_recording(bake_take=True)
        finally:
            self.session.close()
            if self.vmc_out is not None:
                self.vmc_out.close()
            try:
                arm = self.arm
                if restore:
                    arm.pose.bones.foreach_set("matrix_basis", self.session.initial.ravel())
                    if not self.takes:
                        arm.matrix_world = self.start_matrix
                rigio.give_back(arm, self.muted)
                if arm.animation_data is not None:
                    arm.animation_data.action = self.current
                    arm.animation_data.use_nla = self.use_nla
                arm.update_tag()
            except ReferenceError:  # the armature is gone (file loaded, object deleted)
                pass
            self.remove_empties()


def open_source(replay: str | None, speed: float = 1.0, loop: bool = False, clock=None,
                vmc: int | None = None, vmc_host: str = "127.0.0.1") -> Source:
    """A replay of ``replay`` (a tracker log), a VMC listener on port ``vmc``, else SteamVR. Raises
    one-line errors."""
    if replay:
        return ReplaySource(read_log(replay, require_full_set=True), speed=speed, loop=loop, clock=clock)
    if vmc is not None:
        return VMCSource(vmc, vmc_host)
    return SteamVRSource(clock=clock)


#: ``avatargo live --vmc`` ends once the sender has been silent this long (seconds) after sending
VMC_IDLE_STOP_S = 3.0


def run_headless(
    rig_path: str,
    replay: str | None,
    ticks: int | None = None,
    record: str | None = None,
    fast: bool = False,
    rate: float = 90.0,
    speed: float = 1.0,
    loop: bool = False,
    opts: SessionOptions | None = None,
    out=print,
    vmc: int | None = None,
    vmc_host: str = "127.0.0.1",
    tpose_at: float | None = None,
    capture_at: float | None = None,
    vmc_out: str | None = None,
    armature: str | None = None,
) -> dict:
    """``avatargo live``: the modal operator's tick, headless, on a replay, a VMC sender (``vmc``: the
    UDP port) or SteamVR in real time or, with ``fast``, as fast as possible (the replay's clock moves
    one tick period per tick). ``tpose_at``/``capture_at``: the two steps at these seconds from the
    first sample received (a sender without trigger messages)."""
    check_tick_rate(rate)
    if ticks is not None and ticks < 1:
        raise AvatarGoError(f"--ticks {ticks}: must be 1 or more")
    for name, v in (("--tpose-at", tpose_at), ("--capture-at", capture_at)):
        if v is not None and not (0.0 <= v <= 86400.0):
            raise AvatarGoError(f"{name} {v:g}: must be between 0 and 86400 seconds")
    if tpose_at is not None and capture_at is not None and capture_at <= tpose_at:
        raise AvatarGoError(f"--capture-at {capture_at:g} must come after --tpose-at {tpose_at:g}")
    if record:
        check_recording_path(record)  # before anything runs
    period = 1.0 / rate
    clock = VirtualClock() if fast else None
    if fast and vmc is not None:
        raise AvatarGoError("--fast replays a log; a VMC sender runs in real time")
    source = open_source(replay, speed=speed, loop=loop, clock=clock, vmc=vmc, vmc_host=vmc_host)
    try:
        rigio.reset_scene()
        arm = rigio.import_rig(rig_path, armature)
        note = rigio.armature_note(arm, armature)
        if note:
            out(f"avatargo: {note}")
    except BaseException:
        source.close()  # a VMC listener's port is free again
        raise
    driver = Driver(arm, source, opts, empties=False, period=period)
    if vmc_out:
        driver.start_vmc_out(vmc_out)
    if isinstance(source, ReplaySource):
        source.rewind()  # the replay starts now, not before the rig was imported
    s = driver.session
    if record:
        driver.start_recording(record)
    n = 0
    next_t = time.perf_counter()
    phase = s.phase
    first_seen = None
    steps = [(k, v) for k, v in (("tpose", tpose_at), ("capture", capture_at)) if v is not None]
    status = ""
    said: set[str] = set()  # the session's warnings printed so far (each once, as it comes)
    try:
        while ticks is None or n < ticks:
            if fast:
                clock.advance(period * speed)
            else:
                next_t += period
                source.wait(next_t - time.perf_counter())  # a VMC sender's sample wakes the tick at once
                now = time.perf_counter()
                if now < next_t:
                    next_t = now  # woken early: the next regular tick is a period after this one
            driver.tick()
            n += 1
            if first_seen is None and s.stats.samples:
                first_seen = float(s.rings.newest_times().max())
                # the steps at their times from the first sample (the presses of a sender without them)
                s.pending.extend((k, first_seen + v) for k, v in steps)
            for w in s.warnings:
                if w not in said:
                    said.add(w)
                    out(f"t={s.now():.2f} s: warning: {w}")
            if s.phase != phase:
                phase = s.phase
                out(f"t={s.now():.2f} s: {s.message}")
            if source.status != status:
                status = source.status
                if status:
                    out(f"t={s.now():.2f} s: {status}")
            if source.finished and not s.pending:
                break
            if isinstance(source, VMCSource) and source.last_arrival is not None \
                    and source.now() - source.last_arrival > VMC_IDLE_STOP_S:
                out(f"the VMC sender has been silent for {VMC_IDLE_STOP_S:g} s: stopping")
                break
    except KeyboardInterrupt:
        out("interrupted")
    take = None
    if record:
        take = driver.stop_recording(bake_take=s.calib is not None)
    driver.stop(restore=False)
    st = s.stats.summary()
    out(
        f"{st['ticks']} ticks ({st['solved']} solved) at {st['rate_hz']:.1f} Hz; "
        f"tick median {st['tick_us_median']:.0f} us, "
        f"p99 {st['tick_us_p99']:.0f} us; {st['samples']} samples, {st['invalid']} invalid, {st['dropped']} dropped, "
        f"{st['late']} late ticks"
    )
    if np.isfinite(st["latency_ms_median"]):
        out(f"added latency ({source.kind}: sample arrival to bone write) median {st['latency_ms_median']:.2f} ms, "
            f"p99 {st['latency_ms_p99']:.2f} ms; the moment solved is {st['behind_ms_median']:.1f} ms behind the "
            "newest sample (median)")
    if driver.vmc_out is not None:
        out(f"sent {driver.vmc_out.sent} poses to VMC {driver.vmc_out.addr[0]}:{driver.vmc_out.addr[1]}")
    if isinstance(source, VMCSource):
        out(f"VMC {source.host}:{source.port}: {source.datagrams} datagrams, {source.malformed} malformed, "
            f"{source.unknown} messages of other addresses; device poses "
            f"{'raw (/Local)' if source.raw and all(source.raw.get(d.serial) for d in source.devices) else 'as sent'}")
    if driver.check is not None:
        w = driver.check["worst"]
        out(f"Blender's evaluation of the pose after the capture: the solve's end effectors within {w['mm']:.3f} mm")
    if s.calib is not None:
        out(
            f"calibrated: scale {s.calib.scale:.4f}, T-pose at {s.calib.t_tpose:.2f} s, "
            f"capture at {s.calib.t_capture:.2f} s, "
            f"roles {', '.join(f'{r}={d}' for r, d in s.calib.roles.items())}"
        )
    else:
        out(f"not calibrated: {s.message}")
    if record:
        out(f"recorded {record}" + (f" (baked as '{take}')" if take else ""))
    return {"stats": st, "calibration": s.calib, "driver": driver, "take": take}
