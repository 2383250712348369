"""Headless batch retargeting: rig + tracker log -> calibrated, baked animation (.blend/.fbx/.bvh).

The same calibration and per-frame solve as the live add-on, vectorised over all frames.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..core.calibration import DEVICE_ROLES, Calibration, calibrate
from ..core.errors import AvatarGoError, MappingError, OutputError
from ..core.logio import TrackerLog, read_log
from ..core import fingers as fg
from ..core.sampling import sample_track, sample_trigger
from ..core.skeleton import Rig, compute_tpose
from ..core.solve import FingerOptions, SolverSetup, prepare, residuals, solve, to_basis
from . import bake, rigio

OUT_EXTENSIONS = (".blend", ".fbx", ".bvh")
CHUNK = 4096  # frames per solve call, for progress on long logs


@dataclass
class Options:
    offsets: str = "exact"
    fps: float = 30.0
    bone_map: str | None = None
    scale: float | None = None
    tpose_at: float | None = None
    capture_at: float | None = None
    calibration: str | None = None
    report: str | None = None
    quiet: bool = False
    fingers: bool = True
    controller: str | None = None  # None: the log's ``controller`` metadata, else the Vive wand
    finger_curl: float = 110.0
    grip_fit: str = "measured"
    finger_descent: str = "gauss-newton"
    own_scene: bool = True  # the CLI owns its scene (fps, frame range); the add-on never changes the user's


@dataclass
class Result:
    report: dict
    rig: Rig
    setup: SolverSetup
    pose: object
    armature: object
    times: np.ndarray
    dev_p: np.ndarray
    dev_q: np.ndarray
    timings: dict = field(default_factory=dict)


def _progress(opts: Options, msg: str) -> None:
    if not opts.quiet:
        print(f"avatargo: {msg}", file=sys.stderr, flush=True)


def check_output(path: str, allowed=OUT_EXTENSIONS) -> str:
    ext = os.path.splitext(path)[1].lower()
    if ext not in allowed:
        raise OutputError(f"{path}: unsupported output format '{ext or '(none)'}' (use {', '.join(allowed)})")
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise OutputError(f"{path}: the folder {d} does not exist")
    if not os.access(d, os.W_OK):
        raise OutputError(f"{path}: the folder {d} is not writable")
    return ext


def _read_json(path: str, what: str, error: type[AvatarGoError]):
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        line = getattr(exc, "lineno", None)
        raise error(f"{path}{f':{line}' if line else ''}: not valid JSON: {getattr(exc, 'msg', exc)}") from None


def load_bone_map(path: str) -> dict[str, str]:
    """``{role: bone}``, or a preset saved by the panel (``{"format": "avatargo-bone-map", "bones": {...}}``)."""
    data = _read_json(path, "bone map", MappingError)
    if isinstance(data, dict) and data.get("format") == "avatargo-bone-map":
        data = data.get("bones")
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
        raise MappingError(f"{path}: the bone map must be a JSON object of role -> bone name strings")
    from ..core.humanoid import OPTIONAL_SIDED, REQUIRED, SIDES

    known = set(REQUIRED) | {"chest", "neck"} | {f"{s}_{r}" for s in SIDES for r in OPTIONAL_SIDED}
    bad = [k for k in data if k not in known]
    if bad:
        raise MappingError(f"{path}: unknown role(s) {', '.join(bad)} (known: {', '.join(sorted(known))})")
    return data


def load_calibration(path: str) -> Calibration:
    data = _read_json(path, "calibration", AvatarGoError)
    if isinstance(data, dict) and "calibration" in data and isinstance(data["calibration"], dict):
        data = data["calibration"]  # a report holds one
    return Calibration.from_json(data, source=path)


def sample_devices(log: TrackerLog, calib: Calibration, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Device poses at ``times`` in DEVICE_ROLES order: (F, 6, 3), (F, 6, 4), held frames per role."""
    P, Q, held = [], [], {}
    for r in DEVICE_ROLES:
        dev = calib.roles[r]
        if dev not in log.devices:
            raise AvatarGoError(f"{log.path}: the calibration's {r} device '{dev}' is not in this log")
        p, q, h = sample_track(log.devices[dev], times)
        P.append(p)
        Q.append(q)
        held[r] = int(h.sum())
    return np.stack(P, 1), np.stack(Q, 1), held


def sample_triggers(log: TrackerLog, calib: Calibration, times: np.ndarray) -> np.ndarray | None:
    """(F, 6) trigger values per device role (NaN where there is none); None when no controller has any."""
    out = np.full((times.shape[0], len(DEVICE_ROLES)), np.nan)
    for k, r in enumerate(DEVICE_ROLES):
        if r.endswith("_hand"):
            out[:, k] = sample_trigger(log.devices[calib.roles[r]], times)
    return None if np.isnan(out).all() else out


def _controller(name: str, where: str) -> fg.ControllerModel:
    try:
        return fg.controller_for(name)
    except KeyError:
        raise AvatarGoError(f"{where}: unknown controller model '{name}' (known: {', '.join(fg.CONTROLLERS)})") from None


def finger_report(setup: SolverSetup, pose, trig: np.ndarray | None, opts: Options) -> dict:
    if not opts.fingers:
        return {"solved": False, "reason": "--no-fingers"}
    grip = setup.grip
    if grip is None:
        return {"solved": False, "reason": "the rig has no usable finger bones"}
    g = grip.target(trig, pose.fingers.shape[0])
    per_hand = fg.metrics(grip.hands, g, pose.fingers)
    for h, side in enumerate(grip.hands.sides):
        per_hand[side]["iterations_mean"] = round(float(pose.finger_iterations.mean()), 3)
        per_hand[side]["iterations_max"] = int(pose.finger_iterations.max())
        per_hand[side]["controller_to_palm_cm"] = round(float(grip.fit_shift[h]) * 100, 2)
    return {"solved": True, "controller": grip.ctrl.name, "curl_deg": grip.opts.curl_deg, "fit": grip.opts.fit,
            "descent": grip.opts.mode,
            "trigger": trig is not None, "joints": int(grip.hands.joint_bones.size), "hands": per_hand,
            "notes": list(grip.hands.notes)}


def frame_times(log: TrackerLog, fps: float) -> np.ndarray:
    n = int(np.floor((log.t1 - log.t0) * fps + 1e-9)) + 1
    return log.t0 + np.arange(n) / fps


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x) * 100.0
    return {"mean": round(float(x.mean()), 3), "p95": round(float(np.percentile(x, 95)), 3), "max": round(float(x.max()), 3)}


def run(rig_path: str | None, log_path: str, out_path: str | None, opts: Options, armature=None) -> Result:
    """The whole retarget. Writes nothing until everything has been solved; OUT is written to a
    temporary file and renamed, so a failure never leaves a partial OUT.

    With ``armature`` (the add-on's case) that object in the current scene is retargeted instead of
    importing ``rig_path`` into an empty scene."""
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    ext = check_output(out_path) if out_path else None
    if opts.report:
        check_output(opts.report, (".json",))
    if opts.fps <= 0 or opts.fps > 1000:
        raise AvatarGoError(f"--fps {opts.fps:g}: must be between 0 and 1000")
    if opts.scale is not None and not (0.05 < opts.scale < 20):
        raise AvatarGoError(f"--scale {opts.scale:g}: must be between 0.05 and 20")
    if not (10.0 <= opts.finger_curl <= 150.0):
        raise AvatarGoError(f"--finger-curl {opts.finger_curl:g}: must be between 10 and 150 degrees")
    if opts.controller is not None:
        _controller(opts.controller, "--controller")
    t = time.perf_counter()
    log = read_log(log_path, require_full_set=True)
    timings["read_log_s"] = time.perf_counter() - t
    _progress(opts, f"read {log.rows} samples from {len(log.devices)} devices ({log.t1 - log.t0:.1f} s)")
    overrides = load_bone_map(opts.bone_map) if opts.bone_map else None
    calib_in = load_calibration(opts.calibration) if opts.calibration else None

    t = time.perf_counter()
    if armature is None:
        rigio.reset_scene()
        arm = rigio.import_rig(rig_path)
        rig_name = os.path.basename(rig_path)
    else:
        arm = armature
        rig_name = arm.name
    rig = rigio.rig_from_object(arm, name=rig_name)
    hmap = rig.map(overrides)
    tpose = compute_tpose(rig)
    timings["import_rig_s"] = time.perf_counter() - t
    _progress(opts, f"rig {rig.name}: {len(rig.names)} bones, mapped as {hmap.convention}, eye height {tpose.eye_height:.3f} m")

    t = time.perf_counter()
    if calib_in is not None:
        calib = calib_in
        if opts.scale is not None and abs(opts.scale - calib.scale) > 1e-9:
            calib = calib.rescaled(opts.scale)
        if calib.rig_name and calib.rig_name != rig.name:
            msg = (f"the calibration was measured on {calib.rig_name}, not {rig.name}: its offsets point at that rig's "
                   "joints; calibrate again for this avatar")
            calib.warnings.append(msg)
            _progress(opts, f"warning: {msg}")
    else:
        calib = calibrate(log, rig, tpose, mode=opts.offsets, scale=opts.scale, t_tpose=opts.tpose_at, t_capture=opts.capture_at)
    timings["calibrate_s"] = time.perf_counter() - t
    _progress(opts, f"calibrated ({calib.mode} offsets): scale {calib.scale:.4f}, T-pose at {calib.t_tpose:.2f} s, capture at {calib.t_capture:.2f} s")

    finger_opts = None
    if opts.fingers:
        ctrl_name = opts.controller or log.meta.get(fg.META_KEY) or fg.DEFAULT_CONTROLLER
        ctrl = _controller(ctrl_name, f"{log_path}: metadata '{fg.META_KEY}'" if not opts.controller else "--controller")
        finger_opts = FingerOptions(controller=ctrl.name, curl_deg=opts.finger_curl, fit=opts.grip_fit,
                                    mode=opts.finger_descent)
    t = time.perf_counter()
    setup = prepare(rig, tpose, calib, finger_opts)
    timings["prepare_s"] = time.perf_counter() - t
    if opts.fingers:
        if setup.grip is None:
            _progress(opts, "fingers: the rig has no usable finger bones; hands are not closed")
        else:
            _progress(opts, f"fingers: {len(setup.grip.hands.joint_bones)} joints on {' and '.join(setup.grip.hands.sides)} "
                            f"hand, {setup.grip.ctrl.label}")
    times = frame_times(log, opts.fps)
    P, Q, held = sample_devices(log, calib, times)
    trig = sample_triggers(log, calib, times) if setup.grip is not None else None
    t = time.perf_counter()
    F = times.shape[0]
    poses = []
    for s in range(0, F, CHUNK):
        poses.append(solve(setup, P[s : s + CHUNK], Q[s : s + CHUNK], None if trig is None else trig[s : s + CHUNK]))
        if F > CHUNK:
            _progress(opts, f"solved {min(F, s + CHUNK)}/{F} frames")
    pose = poses[0] if len(poses) == 1 else _concat(poses)
    rot, loc = to_basis(setup, pose)
    timings["solve_s"] = time.perf_counter() - t
    timings["solve_us_per_frame"] = timings["solve_s"] / F * 1e6

    t = time.perf_counter()
    scene = bpy.context.scene
    if opts.own_scene:
        scene.render.fps = int(round(opts.fps))
        scene.render.fps_base = scene.render.fps / opts.fps
        scene.frame_start, scene.frame_end = 1, F
    arm.matrix_world = _scale_matrix(calib.scale) @ arm.matrix_world
    hips = rig.idx("hips")
    bake.bake_armature(arm, list(setup.out_bones), rot, hips, loc, name=f"AvatarGo {os.path.basename(log_path)}")
    arm["avatargo_calibration"] = calib.dumps()
    arm["avatargo_log"] = os.path.basename(log_path)
    arm["avatargo_mapping"] = json.dumps(hmap.as_names())
    if setup.grip is not None:
        g = setup.grip
        arm["avatargo_grip"] = json.dumps({
            "controller": g.ctrl.name, "frame": "hand bone (world metres, bone axes)",
            "hands": {side: {"bone": rig.names[int(g.hands.hand_bones[h])], "position": g.ctrl_pos[h].round(6).tolist(),
                             "rotation": g.ctrl_rot[h].round(8).tolist()} for h, side in enumerate(g.hands.sides)}})
    timings["bake_s"] = time.perf_counter() - t
    timings["bake_frames_per_s"] = F / max(timings["bake_s"], 1e-9)

    res = residuals(setup, pose)
    names = {"waist": "root", "left_foot": "left_ankle", "right_foot": "right_ankle", "left_hand": "left_wrist",
             "right_hand": "right_wrist", "head": "head"}
    invalid = {r: int((~log.devices[calib.roles[r]].valid).sum()) for r in DEVICE_ROLES}
    limb_names = [f"{lb.side}_{lb.kind}" for lb in setup.limbs]
    report = {
        "rig": rig.name, "log": os.path.basename(log_path), "frames": F, "fps": opts.fps,
        "first_sample_s": log.t0, "roles": dict(calib.roles), "scale": calib.scale, "offsets": calib.mode,
        "mapping": {"convention": hmap.convention, "bones": hmap.as_names()},
        "residual_cm": {names[r]: _stats(res[r]) for r in DEVICE_ROLES},
        "out_of_reach_frames": {n: int(pose.out_of_reach[:, k].sum()) for k, n in enumerate(limb_names)},
        "invalid_samples": invalid, "held_frames": held,
        "calibration": calib.to_json(), "warnings": list(calib.warnings),
        "fingers": finger_report(setup, pose, trig, opts),
    }
    if ext is not None:
        t = time.perf_counter()
        if ext == ".blend":
            add_device_empties(log, calib, times, P, Q)
            if setup.grip is not None:
                add_held_controllers(arm, rig, setup)
        write_output(out_path, ext, arm, F)
        timings["write_s"] = time.perf_counter() - t
        _progress(opts, f"wrote {out_path}")
    timings["total_s"] = time.perf_counter() - t_all
    report["timings"] = {k: round(v, 4) for k, v in timings.items()}
    if opts.report:
        write_json_atomic(opts.report, report)
        _progress(opts, f"wrote {opts.report}")
    return Result(report=report, rig=rig, setup=setup, pose=pose, armature=arm, times=times, dev_p=P, dev_q=Q, timings=timings)


def _concat(poses):
    from ..core.solve import Pose

    cat = lambda f: None if getattr(poses[0], f) is None else np.concatenate([getattr(p, f) for p in poses])  # noqa: E731
    return Pose(poses[0].setup, *(cat(f) for f in ("driven", "hips_pos", "targets", "target_rot", "out_of_reach")),
                fingers=cat("fingers"), finger_iterations=cat("finger_iterations"))


def _scale_matrix(s: float):
    from mathutils import Matrix

    return Matrix.Diagonal((s, s, s, 1.0))


def add_device_empties(log: TrackerLog, calib: Calibration, times: np.ndarray, P: np.ndarray, Q: np.ndarray) -> list:
    """Six animated empties showing the devices (the paper's view of the tracking devices)."""
    coll = bpy.data.collections.new("AvatarGo Devices")
    bpy.context.scene.collection.children.link(coll)
    out = []
    for k, r in enumerate(DEVICE_ROLES):
        dev = calib.roles[r]
        e = bpy.data.objects.new(f"AG {r} ({dev})", None)
        e.empty_display_type = "ARROWS"
        e.empty_display_size = 0.1
        e["avatargo_device"] = dev
        e["avatargo_role"] = r
        coll.objects.link(e)
        bake.bake_object(e, P[:, k], Q[:, k], name=f"AvatarGo device {r}")
        out.append(e)
    return out


def add_held_controllers(arm, rig: Rig, setup: SolverSetup) -> list:
    """The controllers the fingers hold, as capsule meshes parented to the hand bones (the paper's
    virtual controller, attached to the hand), so the avatar is seen holding them in any frame."""
    from mathutils import Matrix, Quaternion, Vector

    from .meshes import capsule, material

    grip = setup.grip
    mat = material("AvatarGo held controller", (0.08, 0.08, 0.09, 1.0))
    scene = bpy.context.scene
    frame = scene.frame_current
    scene.frame_set(scene.frame_start)
    out = []
    for h, side in enumerate(grip.hands.sides):
        bone = rig.names[int(grip.hands.hand_bones[h])]
        pb = arm.pose.bones[bone]
        loc, rot, _ = (arm.matrix_world @ pb.matrix).decompose()
        want = Matrix.LocRotScale(loc + rot @ Vector(grip.ctrl_pos[h].tolist()), rot @ Quaternion(grip.ctrl_rot[h].tolist()), None)
        ob = capsule(grip.ctrl, f"AG {side} controller (held)", mat)
        ob["avatargo_held"] = side
        ob.parent = arm
        ob.parent_type = "BONE"
        ob.parent_bone = bone
        # a bone parent's space sits at the bone's tail
        parent = arm.matrix_world @ pb.matrix @ Matrix.Translation((0.0, pb.bone.length, 0.0))
        ob.matrix_parent_inverse = Matrix.Identity(4)
        ob.matrix_basis = parent.inverted() @ want
        out.append(ob)
    scene.frame_set(frame)
    return out


def _tmp_beside(path: str, suffix: str) -> str:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".avatargo-", suffix=suffix, dir=d)
    os.close(fd)
    os.unlink(tmp)
    return tmp


def write_output(path: str, ext: str, arm, frames: int) -> None:
    tmp = _tmp_beside(path, ext)
    try:
        with rigio.quiet():
            if ext == ".blend":
                bpy.ops.wm.save_as_mainfile(filepath=tmp, copy=True, check_existing=False)
            else:
                for o in bpy.context.view_layer.objects:
                    o.select_set(False)
                arm.select_set(True)
                for o in bpy.data.objects:
                    if o.type == "MESH" and (o.parent == arm or any(m.type == "ARMATURE" and m.object == arm for m in o.modifiers)):
                        o.select_set(True)
                bpy.context.view_layer.objects.active = arm
                if ext == ".fbx":
                    res = bpy.ops.export_scene.fbx(filepath=tmp, use_selection=True, object_types={"ARMATURE", "MESH"},
                                                   add_leaf_bones=False, bake_anim=True, bake_anim_use_all_actions=False,
                                                   bake_anim_use_nla_strips=False, bake_anim_force_startend_keying=True,
                                                   bake_anim_simplify_factor=0.0)
                else:
                    res = bpy.ops.export_anim.bvh(filepath=tmp, frame_start=1, frame_end=frames, rotate_mode="NATIVE")
                if "FINISHED" not in res:
                    raise OutputError(f"{path}: Blender's exporter failed")
        if not os.path.isfile(tmp):
            raise OutputError(f"{path}: Blender wrote nothing")
        os.replace(tmp, path)
    finally:
        for leftover in (tmp, tmp + "1"):
            if os.path.exists(leftover):
                os.unlink(leftover)


def write_json_atomic(path: str, data: dict) -> None:
    tmp = _tmp_beside(path, ".json")
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=1)
            fh.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def joint_world_positions(arm, bone_names: list[str], frames: list[int]) -> np.ndarray:
    """Evaluated world positions of bone heads at ``frames`` (for measuring; uses frame_set)."""
    scene = bpy.context.scene
    out = np.empty((len(frames), len(bone_names), 3))
    mw = None
    for k, f in enumerate(frames):
        scene.frame_set(f)
        mw = np.array(arm.matrix_world)
        for j, n in enumerate(bone_names):
            h = np.array(list(arm.pose.bones[n].head) + [1.0])
            out[k, j] = (mw @ h)[:3]
    return out

