"""Batch retargeting without Blender: a recorded log and a rig in, the solved animation and its
report out. :func:`avatargo_addon.blender.retarget.run` adds what needs Blender (importing the rig,
baking, writing the output files); everything it computes comes from here.

The walk-in's two moments come from the log: its ``tpose_at``/``capture_at`` metadata (a live
recording), else its trigger presses (:mod:`.presses`), else ``--tpose-at``/``--capture-at``, else a
still T-pose found in the motion.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from . import fingers as fg
from .calibration import Calibration, capture_poses, capture_step, check_offsets_mode, shown_joints, tpose_from
from .devices import DEVICE_ROLES, EFFECTOR_OF
from .errors import AvatarGoError, CalibrationError, counted
from .files import check_output, load_bone_map, load_calibration
from .filters import OneEuro, filter_track
from .grip import FingerOptions
from .humanoid import HumanoidMap
from .logio import CONTROLLER_KEY, TrackerLog, median_interval, read_log
from .presses import PRESS_DEBOUNCE_S, find_presses
from .sampling import LOST_S, sample_track, sample_trigger
from .skeleton import Rig, TPose, compute_tpose
from .solve import Pose, SolverSetup, prepare, residuals, solve, to_basis

#: what ``avatargo retarget`` writes, by extension
OUT_EXTENSIONS = (".blend", ".fbx", ".bvh", ".glb")
#: and why it writes no other file of these kinds
OUT_REFUSED = {".gltf": "a .gltf file keeps its data in other files beside it: write a .glb (one file)"}
CHUNK = 4096  # frames per solve call, for progress on long logs


#: ``--curves``: how the baked F-curves hold the take
CURVE_MODES = ("auto", "keys", "samples")
#: with ``--curves auto``, takes of more frames than this (ten minutes at the default 30 fps) are
#: baked as sample points: an hour's take holds 13.8 million keys at 70 bytes each, and Blender
#: holds them twice while saving. The memory goes with the frames, not the minutes: a take at 120
#: fps holds four times the keys of the same minutes at 30
SAMPLED_AFTER_FRAMES = 18_000


@dataclass
class Options:
    """``avatargo retarget``'s options (the panel's *Retarget Log* sets some of them)."""

    offsets: str = "exact"
    fps: float = 30.0
    bone_map: str | None = None
    armature: str | None = None  # the armature object to retarget, by name (None: the one with most bones)
    scale: float | None = None
    tpose_at: float | None = None
    capture_at: float | None = None
    calibration: str | None = None
    report: str | None = None
    quiet: bool = False
    fingers: bool = True
    controller: str | None = None  # None: the log's ``controller_model`` metadata, else the Vive wand
    finger_curl: float = fg.CURL_DEG
    grip_fit: str = "measured"
    finger_descent: str = "gauss-newton"
    own_scene: bool = True  # the CLI owns its scene (fps, frame range); the add-on never changes the user's
    filter: OneEuro | None = None  # the One Euro filter on every device's samples (None: off)
    curves: str = "auto"  # the baked F-curves: keys, samples, or auto (see :meth:`sampled`)
    read_workers: int = 1  # processes that parse a long log (read_log's workers; the CLI's retarget: the cores)

    def validate(self) -> None:
        """One-line errors for values no run can use."""
        if not (0 < self.fps <= 1000):  # written so that NaN fails too
            raise AvatarGoError(f"--fps {self.fps:g}: must be between 0 and 1000")
        if self.scale is not None and not (0.05 < self.scale < 20):
            raise AvatarGoError(f"--scale {self.scale:g}: must be between 0.05 and 20")
        if not (10.0 <= self.finger_curl <= 150.0):
            raise AvatarGoError(f"--finger-curl {self.finger_curl:g}: must be between 10 and 150 degrees")
        if self.controller is not None:
            fg.controller_for(self.controller, "--controller")
        if self.curves not in CURVE_MODES:
            raise AvatarGoError(f"--curves {self.curves}: must be one of {', '.join(CURVE_MODES)}")

    def sampled(self, frames: int) -> bool:
        """Whether a take of ``frames`` frames is baked as sample points rather than keys: with
        ``--curves auto``, takes of more than :data:`SAMPLED_AFTER_FRAMES` frames (their keys would hold
        gigabytes while Blender edits and saves them; an animator turns samples back into keys
        with the Graph Editor's *Channel > Samples to Keys*)."""
        return self.curves == "samples" or (self.curves == "auto" and frames > SAMPLED_AFTER_FRAMES)

    def say(self, msg: str) -> None:
        """Progress on stderr, unless quiet."""
        if not self.quiet:
            print(f"avatargo: {msg}", file=sys.stderr, flush=True)

    def warn(self, msg: str) -> None:
        """A warning on stderr, quiet or not."""
        print(f"avatargo: warning: {msg}", file=sys.stderr, flush=True)


@dataclass
class Inputs:
    """Everything read before the rig: the log, the bone map and a calibration to reuse."""

    log: TrackerLog
    overrides: dict[str, str] | None
    calibration: Calibration | None
    out_ext: str | None
    overrides_from: str = "--bone-map"  # what ``overrides`` came from, for messages


def load_inputs(log_path: str, out_path: str | None, opts: Options, timings: dict[str, float]) -> Inputs:
    """Check the options and the output paths, read the log, the bone map and the calibration."""
    ext = check_output(out_path, OUT_EXTENSIONS, OUT_REFUSED) if out_path else None
    if opts.report:
        check_output(opts.report, (".json",))
    opts.validate()
    t = time.perf_counter()
    log = read_log(log_path, require_full_set=True, workers=opts.read_workers)
    timings["read_log_s"] = time.perf_counter() - t
    opts.say(f"read {log.rows} samples from {len(log.devices)} devices ({log.t1 - log.t0:.1f} s)")
    if opts.filter is not None:
        t = time.perf_counter()
        log.devices = {k: filter_track(d, opts.filter) for k, d in log.devices.items()}
        timings["filter_s"] = time.perf_counter() - t
        opts.say(f"filtered every device (One Euro: {opts.filter.text()})")
    overrides = load_bone_map(opts.bone_map) if opts.bone_map else None
    calib = load_calibration(opts.calibration) if opts.calibration else None
    return Inputs(log, overrides, calib, ext)


@dataclass
class Solved:
    """A solved log: the rig and its mapping, the calibration and the setup, the frame times, the
    device poses per frame (Blender space, DEVICE_ROLES order), the pose and its ``matrix_basis``."""

    rig: Rig
    hmap: HumanoidMap
    tpose: TPose
    calib: Calibration
    setup: SolverSetup
    times: np.ndarray  # (F,)
    dev_p: np.ndarray  # (F, 6, 3)
    dev_q: np.ndarray  # (F, 6, 4)
    held: dict[str, int]  # frames each role's device was held (lost tracking)
    invalid: dict[str, int]  # samples of each role's device with lost tracking
    trigger: np.ndarray | None  # (F, 6) or None
    pose: Pose
    rot: np.ndarray  # (F, K, 4) in setup.out_bones order
    loc: np.ndarray  # (F, 3) the hips' location
    #: each role's end effector's distance from its device per frame (m; :func:`.solve.residuals`)
    residuals: dict[str, np.ndarray]
    timings: dict[str, float] = field(default_factory=dict)
    #: this run's warnings: the calibration's own, then the log's and the run's (kept out of the
    #: calibration, which a later run may reuse on another log)
    warnings: list[str] = field(default_factory=list)


def solve_log(inputs: Inputs, rig: Rig, opts: Options, timings: dict[str, float]) -> Solved:
    """Map the rig, calibrate from the log (or reuse the calibration), prepare and solve every frame."""
    log = inputs.log
    t = time.perf_counter()
    hmap = rig.map(inputs.overrides, inputs.overrides_from)
    tpose = compute_tpose(rig)
    timings["map_rig_s"] = time.perf_counter() - t
    opts.say(f"rig {rig.name}: {rig.n_real} bones, mapped as {hmap.convention}, "
             f"eye height {tpose.eye_height:.3f} m")
    for role, how in hmap.inferred.items():
        opts.say(f"rig {rig.name}: {role} inferred: {how}")
    mirror_note = hmap.mirrored_note()
    if mirror_note:
        opts.say(f"rig {rig.name}: {mirror_note}")
    opts.say(f"rig {rig.name}: the floor from {tpose.floor_rule}; the eyes from {tpose.eye_rule}")

    t = time.perf_counter()
    calib = inputs.calibration
    run_warnings = []
    if calib is not None:
        if opts.scale is not None and abs(opts.scale - calib.scale) > 1e-9:
            calib = calib.rescaled(opts.scale)
        if calib.rig_name and calib.rig_name != rig.name:
            msg = (
                f"the calibration was measured on {calib.rig_name}, not {rig.name}: its offsets point at that rig's "
                "joints; calibrate again for this avatar"
            )
            run_warnings.append(msg)
            opts.say(f"warning: {msg}")
    else:
        calib = calibrate(
            log, rig, tpose, mode=opts.offsets, scale=opts.scale, t_tpose=opts.tpose_at, t_capture=opts.capture_at
        )
    timings["calibrate_s"] = time.perf_counter() - t
    run_warnings += rate_warnings(log, calib) + lost_tracking_warnings(log, calib)
    if log.ignored_columns:
        run_warnings.append(f"{os.path.basename(log.path)}: columns read past (not a tracker log's): "
                            f"{', '.join(log.ignored_columns)}")
    if log.skipped_devices:
        left_out = ", ".join(f"{d} ({counted(n, 'row')})" for d, n in log.skipped_devices.items())
        run_warnings.append(f"{os.path.basename(log.path)}: base stations read past (they track the devices, "
                            f"not the body): {left_out}")
    warnings = [*calib.warnings, *run_warnings]
    for w in warnings:
        opts.warn(w)
    opts.say(
        f"calibrated ({calib.mode} offsets): scale {calib.scale:.4f}, T-pose at {calib.t_tpose:.2f} s, "
        f"capture at {calib.t_capture:.2f} s"
    )

    t = time.perf_counter()
    setup = prepare(rig, tpose, calib, finger_options(log, opts))
    timings["prepare_s"] = time.perf_counter() - t
    if opts.fingers:
        if setup.grip is None:
            opts.say("fingers: the rig has no usable finger bones; hands are not closed")
        else:
            opts.say(
                f"fingers: {len(setup.grip.hands.joint_bones)} joints on {' and '.join(setup.grip.hands.sides)} "
                f"hand, {setup.grip.ctrl.label}"
            )
    times = frame_times(log, opts.fps)
    P, Q, held = sample_devices(log, calib, times)
    trig = sample_triggers(log, calib, times) if setup.grip is not None else None
    t = time.perf_counter()
    F = times.shape[0]
    poses, rots, locs = [], [], []
    for s in range(0, F, CHUNK):  # a chunk at a time, its matrix_basis too (while its arrays are in cache)
        poses.append(solve(setup, P[s : s + CHUNK], Q[s : s + CHUNK], None if trig is None else trig[s : s + CHUNK]))
        r, lc = to_basis(setup, poses[-1])
        rots.append(r)
        locs.append(lc)
        if F > CHUNK:
            opts.say(f"solved {min(F, s + CHUNK)}/{F} frames")
    pose = Pose.concat(poses)
    rot, loc = (np.concatenate(rots), np.concatenate(locs)) if len(rots) > 1 else (rots[0], locs[0])
    timings["solve_s"] = time.perf_counter() - t
    timings["solve_us_per_frame"] = timings["solve_s"] / F * 1e6
    invalid = {r: int((~log.devices[calib.roles[r]].valid).sum()) for r in DEVICE_ROLES}
    res = residuals(setup, pose)
    for w in far_warnings(res, calib.mode):
        warnings.append(w)
        opts.warn(w)
    return Solved(rig, hmap, tpose, calib, setup, times, P, Q, held, invalid, trig, pose, rot, loc, res, timings,
                  warnings)


#: an end effector farther than this from its device on average (cm): the avatar is not following
#: the person (on a good walk-in they are 0-2 cm apart: only a limb out of reach leaves a gap)
FAR_RESIDUAL_CM = 5.0


def far_warnings(res: dict[str, np.ndarray], mode: str = "exact") -> list[str]:
    """One warning naming the end effectors more than :data:`FAR_RESIDUAL_CM` from their devices
    on average, or none. With ``mode`` "fixed" (the paper's baseline) the cause it names is the
    fixed offsets themselves: they are a generic body's, so a gap is what that baseline gives."""
    far = [(EFFECTOR_OF[r], 100.0 * float(np.mean(res[r]))) for r in DEVICE_ROLES if res[r].size]
    far = [(name, cm) for name, cm in far if cm > FAR_RESIDUAL_CM]
    if not far:
        return []
    names = ", ".join(f"{n.replace('_', ' ')} {cm:.0f} cm" for n, cm in far)
    cause = (
        "--offsets fixed (the paper's baseline) puts each joint where a generic body's would be, not where this "
        "person's is; --offsets exact captures the person's"
        if mode == "fixed"
        else "the T-pose or the capture was taken at the wrong moment (--tpose-at, --capture-at), the bone map names "
        "the wrong bones, or the avatar's limbs are too short for the person's reach"
    )
    return [f"the avatar does not follow its devices ({names} from them on average): {cause}"]


#: a device sampled less often than this is not being tracked in real time: its log's ``t`` is
#: likely not in seconds; SteamVR samples at 90-250 Hz (a log whose every device is a second apart
#: or more is refused by the reader: :data:`.logio.MAX_SAMPLE_INTERVAL_S`)
MIN_RATE_HZ = 10.0


def rate_warnings(log: TrackerLog, calib: Calibration) -> list[str]:
    """One warning naming the role devices sampled less often than :data:`MIN_RATE_HZ` (median
    interval), or none."""
    slow = []
    for role, dev in calib.roles.items():
        dt = median_interval(log.devices[dev].t)
        if dt is not None and dt > 1.0 / MIN_RATE_HZ:
            slow.append(f"{role.replace('_', ' ')} {1.0 / dt:.3g} Hz")
    if not slow:
        return []
    msg = (f"devices sampled slower than any tracking (SteamVR's: 90-250 Hz): {', '.join(slow)}: is the log's t "
           "in seconds?")
    return [msg]


def lost_tracking_warnings(log: TrackerLog, calib: Calibration) -> list[str]:
    """One warning per role device with stretches longer than :data:`LOST_S` between its
    valid samples within the log's span (from its first sample to its last, any device's):
    the longest, how many and how long in all. Across a stretch without rows the device's pose is
    interpolated between the samples either side; where rows say valid=0 it is held. A device
    sampled slower than :data:`MIN_RATE_HZ` is left to :func:`rate_warnings` (its every interval
    would count)."""
    out = []
    t0, t1 = log.t0, log.t1
    for role, dev in calib.roles.items():
        d = log.devices[dev]
        tv = d.t[d.valid]
        dt = median_interval(d.t)
        if not tv.size or (dt is not None and dt > 1.0 / MIN_RATE_HZ):
            continue
        starts = np.concatenate(([t0], tv))
        lengths = np.concatenate((tv, [t1])) - starts
        long = lengths > LOST_S
        if not long.any():
            continue
        k = int(np.argmax(lengths))  # the longest, over LOST_S as some is
        out.append(f"{role.replace('_', ' ')} device {dev} not tracked for {lengths[k]:.1f} s from "
                   f"{starts[k]:.2f} s ({counted(int(long.sum()), 'stretch', 'es')} over {LOST_S:g} s, "
                   f"{lengths[long].sum():.1f} s in all): its pose is interpolated across missing rows and held "
                   "where valid=0")
    return out


def finger_options(log: TrackerLog, opts: Options) -> FingerOptions | None:
    """The grip's options for this log (None with ``--no-fingers``): the controller model from
    ``--controller``, else the log's ``controller_model`` metadata, else the Vive wand."""
    if not opts.fingers:
        return None
    if opts.controller:
        ctrl = fg.controller_for(opts.controller, "--controller")
    else:
        ctrl = fg.controller_for(
            log.meta.get(CONTROLLER_KEY) or fg.DEFAULT_CONTROLLER, f"{log.path}: metadata '{CONTROLLER_KEY}'"
        )
    return FingerOptions(controller=ctrl.name, curl_deg=opts.finger_curl, fit=opts.grip_fit, mode=opts.finger_descent)


#: the most frames one retarget bakes (92 hours at 30 fps): longer logs are split first
MAX_FRAMES = 10_000_000


def frame_times(log: TrackerLog, fps: float) -> np.ndarray:
    """The times of the baked frames: the log's first sample, then every 1/fps to its last."""
    n = int(np.floor((log.t1 - log.t0) * fps + 1e-9)) + 1
    if n > MAX_FRAMES:
        raise AvatarGoError(f"{log.path}: {log.t1 - log.t0:.0f} s at {fps:g} fps is {n} frames, "
                            f"more than {MAX_FRAMES}: split the log or lower --fps")
    return log.t0 + np.arange(n) / fps


def sample_devices(
    log: TrackerLog, calib: Calibration, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Device poses at ``times`` in DEVICE_ROLES order: (F, 6, 3), (F, 6, 4), held frames per role."""
    P, Q, held = [], [], {}
    for r in DEVICE_ROLES:
        dev = calib.roles[r]
        if dev not in log.devices:
            raise AvatarGoError(f"{log.path}: the calibration's {r} device '{dev}' is not in this log")
        track = log.devices[dev]
        if not track.valid.any():
            raise AvatarGoError(f"{log.path}: the {r} device '{dev}' has no valid sample (valid=0 on every row)")
        p, q, h = sample_track(track.in_blender(), times)
        P.append(p)
        Q.append(q)
        held[r] = int(h.sum())
    return np.stack(P, 1), np.stack(Q, 1), held


def sample_triggers(log: TrackerLog, calib: Calibration, times: np.ndarray) -> np.ndarray | None:
    """(F, 6) trigger values per device role (NaN where there is none); None when no controller has any."""
    out = np.full((times.shape[0], len(DEVICE_ROLES)), np.nan)
    for k, r in enumerate(DEVICE_ROLES):
        if r.endswith("_hand"):
            out[:, k] = sample_trigger(log.devices[calib.roles[r]].in_blender(), times)
    return None if np.isnan(out).all() else out


def finger_report(setup: SolverSetup, pose: Pose, trig: np.ndarray | None, opts: Options) -> dict:
    """The report's ``fingers``: per hand the grip's distances, penetration, jitter and steps."""
    if not opts.fingers:
        return {"solved": False, "reason": "--no-fingers"}
    grip = setup.grip
    if grip is None or pose.fingers is None or pose.finger_iterations is None:
        return {"solved": False, "reason": "the rig has no usable finger bones"}
    g = grip.target(trig, pose.fingers.shape[0])
    per_hand = fg.metrics(grip.hands, g, pose.fingers)
    for h, side in enumerate(grip.hands.sides):
        per_hand[side]["iterations_mean"] = round(float(pose.finger_iterations.mean()), 3)
        per_hand[side]["iterations_max"] = int(pose.finger_iterations.max())
        per_hand[side]["controller_to_palm_cm"] = round(float(grip.fit_shift[h]) * 100, 2)
    return {
        "solved": True,
        "controller": grip.ctrl.name,
        "curl_deg": grip.opts.curl_deg,
        "fit": grip.opts.fit,
        "descent": grip.opts.mode,
        "trigger": trig is not None,
        "joints": int(grip.hands.joint_bones.size),
        "hands": per_hand,
        "notes": list(grip.hands.notes),
    }


def _stats_cm(x: np.ndarray) -> dict:
    x = np.asarray(x) * 100.0
    return {
        "mean": round(float(x.mean()), 3),
        "p95": round(float(np.percentile(x, 95)), 3),
        "max": round(float(x.max()), 3),
    }


def make_report(solved: Solved, log_path: str, opts: Options) -> dict:
    """The report of a solved log (the timings are added by the caller once everything is written)."""
    calib, setup, pose = solved.calib, solved.setup, solved.pose
    res = solved.residuals
    limb_names = [f"{lb.side}_{lb.kind}" for lb in setup.limbs]
    return {
        "rig": solved.rig.name,
        "log": os.path.basename(log_path),
        "frames": int(solved.times.shape[0]),
        "fps": opts.fps,
        "first_sample_s": float(solved.times[0]),
        "roles": dict(calib.roles),
        "scale": calib.scale,
        "offsets": calib.mode,
        "mapping": {"convention": solved.hmap.convention, "bones": solved.hmap.as_names(),
                    "fingers": {side: {f: [solved.hmap.names[b] for b in c] for f, c in chains.items()}
                                for side, chains in solved.hmap.fingers.items() if chains},
                    "inferred": dict(solved.hmap.inferred), "mirrored": solved.hmap.mirrored},
        "avatar": {"floor_rule": solved.tpose.floor_rule, "eye_rule": solved.tpose.eye_rule,
                   "eye_height_m": round(solved.tpose.eye_height, 5)},
        "residual_cm": {EFFECTOR_OF[r]: _stats_cm(res[r]) for r in DEVICE_ROLES},
        "out_of_reach_frames": {n: int(pose.out_of_reach[:, k].sum()) for k, n in enumerate(limb_names)},
        "invalid_samples": dict(solved.invalid),
        "held_frames": dict(solved.held),
        "calibration": calib.to_json(),
        # where the avatar stood to be walked into: its joints by role, world metres
        "mannequin": {r: [round(float(v), 6) for v in p]
                      for r, p in shown_joints(solved.rig, solved.tpose, calib.placement).items()},
        "warnings": list(solved.warnings),
        "fingers": finger_report(setup, pose, solved.trigger, opts),
    }


def find_still_tpose(log: TrackerLog, min_duration: float = 1.0) -> tuple[float, float] | None:
    """A window where every device is still and the arms are out (a T-pose), or None."""
    rate = 30.0
    times = np.arange(log.t0, log.t1, 1.0 / rate)
    if times.size < int(min_duration * rate) + 2:
        return None
    pos = {}
    for d in log.devices.values():
        if d.valid.any():
            pos[d.id] = sample_track(d.in_blender(), times)[0]
    speed = np.zeros(times.size)
    for p in pos.values():
        v = np.linalg.norm(np.gradient(p, 1.0 / rate, axis=0), axis=1)
        speed = np.maximum(speed, v)
    hmd = [d for d in log.by_class("hmd") if d.id in pos]
    ctrls = [d for d in log.by_class("controller") if d.id in pos]
    if not hmd or len(ctrls) < 2:
        return None
    h = pos[hmd[0].id][:, 2]
    a, b = pos[ctrls[0].id], pos[ctrls[1].id]
    span = np.linalg.norm((a - b)[:, :2], axis=1)
    armsout = (span > 0.75 * h) & (np.abs(a[:, 2] - 0.8 * h) < 0.2 * h) & (np.abs(b[:, 2] - 0.8 * h) < 0.2 * h)
    ok = (speed < 0.05) & armsout & (h > 0.8)
    need = int(min_duration * rate)
    run = 0
    for k, flag in enumerate(ok):
        run = run + 1 if flag else 0
        if run >= need:
            start = k - run + 1
            end = k
            while end + 1 < ok.size and ok[end + 1]:
                end += 1
            return float(times[start]), float(times[end])
    return None


def calibrate(
    log: TrackerLog,
    rig: Rig,
    tpose: TPose,
    mode: str = "exact",
    scale: float | None = None,
    t_tpose: float | None = None,
    t_capture: float | None = None,
) -> Calibration:
    """Run the whole walk-in on a recorded log: presses -> roles, scale, placement -> offsets."""
    check_offsets_mode(mode)
    log.require_full_set()
    # times given on the command line are the log's; a log whose clock did not start with the take
    # (Unix time, a recorder's uptime) also takes them from its first sample, which its own times never are
    span = log.t1 - log.t0
    t_tpose, t_capture = (t + log.t0 if t is not None and log.t0 > span and 0.0 <= t <= span else t
                          for t in (t_tpose, t_capture))
    if t_tpose is None and t_capture is None and "tpose_at" in log.meta and "capture_at" in log.meta:
        # a live recording names the moments its session calibrated at (buttons or triggers)
        try:
            t_tpose, t_capture = float(log.meta["tpose_at"]), float(log.meta["capture_at"])
        except ValueError:
            raise CalibrationError(f"{log.path}: metadata tpose_at/capture_at are not numbers") from None
    found = find_presses(log)
    presses = found.used
    notes: list[str] = []
    timed = t_tpose is not None and t_capture is not None  # both moments given: the presses are not used
    if t_tpose is None or t_capture is None:
        if t_tpose is None and t_capture is None and len(presses) >= 2:
            t_tpose, t_capture = presses[0], presses[1]
        elif t_tpose is not None and t_capture is None:
            later = [p for p in presses if p > t_tpose + 0.5]
            t_capture = later[0] if later else t_tpose
        elif t_capture is not None and t_tpose is None:
            earlier = [p for p in presses if p < t_capture - 0.5]
            t_tpose = earlier[0] if earlier else t_capture
        else:
            n = len(presses)
            what = f"found {counted(n, 'trigger press', 'es')} (needs 2: T-pose, then capture)"
            if presses or found.ignored:  # the user pressed: never guess around their presses
                ignored = "".join(f"; {m}" for m in found.messages()[:2])
                raise CalibrationError(f"{log.path}: {what}{ignored}; pass --tpose-at SEC and --capture-at SEC "
                                       "with the times of the T-pose and of the capture")
            win = find_still_tpose(log)
            if win is None:
                raise CalibrationError(f"{log.path}: {what} and no still T-pose; pass --tpose-at SEC "
                                       "(and --capture-at SEC) with the times of the T-pose")
            a, b = win
            t_tpose, t_capture = a + (b - a) / 3.0, a + 2.0 * (b - a) / 3.0
            notes.append(f"no trigger presses: the T-pose and the capture were taken from a still T-pose "
                         f"at {a:.2f}-{b:.2f} s")
    for name, t in (("T-pose", t_tpose), ("capture", t_capture)):
        if not (log.t0 - 1e-9 <= t <= log.t1 + 1e-9):
            raise CalibrationError(
                f"{log.path}: the {name} time {t:.3f} s is outside the log ({log.t0:.3f} .. {log.t1:.3f} s"
                + (f", or 0 .. {span:.3f} s from its first sample)" if log.t0 > span else ")")
            )
    if t_capture < t_tpose:
        raise CalibrationError(f"{log.path}: capture ({t_capture:g} s) comes before the T-pose ({t_tpose:g} s)")
    # devices that never tracked (valid=0 throughout) have no pose, and one lost at a press has none
    # that counts there: the T-pose names what is missing, and why
    tracks = {d.id: (d.cls, d.in_blender()) for d in log.devices.values() if d.valid.any()}
    ident, placement, pts, left_out = tpose_from(
        tracks, t_tpose, tpose, {d.id: d.role for d in log.devices.values() if d.role}, scale,
        "pass --tpose-at SEC with a time of the T-pose when every device is tracked")
    capture = capture_poses(tracks, ident.roles, t_capture, "its offset cannot be measured; pass --capture-at SEC "
                            "with a moment after the walk-in when every device is tracked")
    calib = capture_step(rig, tpose, ident, placement, pts, capture, mode, float(t_tpose), float(t_capture))
    notes += left_out
    # the presses the debounce ignored up to the capture (the ones the walk-in may have lost)
    calib.warnings.extend(notes + [m for (t, _), m in zip(found.ignored, found.messages())
                                   if t <= t_capture + PRESS_DEBOUNCE_S and not timed])
    return calib
