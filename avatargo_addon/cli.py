"""The ``avatargo`` command line: retarget, live, synth, demo, build-extension, bench.

Errors the user can fix print one line (``avatargo: error: ...``) and exit 2; nothing is written.
Modules that import bpy are imported by the commands that need them: importing Blender takes a
second, and ``synth`` and ``build-extension`` run without it.
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import NoReturn

import numpy as np

from .core.batch import CURVE_MODES, MIN_RATE_HZ, SAMPLED_AFTER_FRAMES, Options
from .core.bvh import guess_unit, parse_unit, read_bvh, rig_from_bvh
from .core.calibration import MAX_EYE_HEIGHT_M, MIN_EYE_HEIGHT_M, OFFSET_MODES
from .core.errors import AvatarGoError
from .core.files import check_not_overwriting
from .core.filters import PRESETS, parse_filter
from .core.fingers import CONTROLLERS, CURL_DEG, controller_for
from .core.live import SessionOptions
from .core.logio import write_log
from .core.skeleton import Rig
from .core.synth import MISFITS, Performer
from .core.vmc import VMC_PORT
from .core.walkin import walk_in_log


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors as one line like every other error (``-h`` prints the usage)."""

    def error(self, message: str) -> NoReturn:
        where = self.prog.removeprefix("avatargo").strip()
        self.exit(2, f"avatargo: error: {where + ': ' if where else ''}{message} (see {self.prog} -h)\n")


def _avatar_rig(path: str) -> Rig:
    """The rig a synthesised performer walks into: a BVH skeleton without Blender, else imported."""
    if path.lower().endswith(".bvh"):
        clip = read_bvh(path)
        return rig_from_bvh(clip, guess_unit(clip)[1], name=os.path.basename(path))
    from .blender import rigio  # noqa: PLC0415

    return rigio.load_rig(path)


def add_armature_option(p: argparse.ArgumentParser) -> None:
    """``--armature NAME`` (retarget's, batch's, a manifest row's and live's)."""
    p.add_argument("--armature", metavar="NAME",
                   help="the armature object to use, by name, when the rig file has several (default: most bones)")


def add_retarget_options(r: argparse.ArgumentParser) -> None:
    """The options of one retarget (``retarget``'s, ``batch``'s, a manifest row's)."""
    r.add_argument("--offsets", choices=OFFSET_MODES, default="exact",
                   help="exact: measured at the walk-in (default); fixed: the paper's constant-offset baseline")
    r.add_argument("--fps", type=float, default=30.0, help="frames per second of the baked action (default 30)")
    r.add_argument("--bone-map", metavar="MAP.json", help="JSON {role: bone} overriding the automatic mapping")
    add_armature_option(r)
    r.add_argument("--scale", type=float, help="avatar scale instead of eye height / avatar eye height")
    r.add_argument(
        "--tpose-at", type=float, metavar="SEC", help="time of the T-pose instead of the first trigger press"
    )
    r.add_argument(
        "--capture-at", type=float, metavar="SEC", help="time of the walk-in capture instead of the second press"
    )
    r.add_argument("--calibration", metavar="CAL.json", help="reuse a saved calibration (a report holds one)")
    r.add_argument("--no-fingers", action="store_true", help="do not close the hands on the controllers")
    r.add_argument("--filter", metavar="PRESET", default="off",
                    help=f"One Euro jitter filter on every device: off (default), {', '.join(PRESETS)}, or "
                    "MIN_CUTOFF,BETA,D_CUTOFF")
    r.add_argument(
        "--controller",
        metavar="MODEL",
        help=f"controller model for the grip: {', '.join(CONTROLLERS)} (default: the log's "
        "'controller_model' metadata, else vive_wand)",
    )
    r.add_argument(
        "--finger-curl",
        type=float,
        default=CURL_DEG,
        metavar="DEG",
        help=f"closing angle of each finger joint (default {CURL_DEG:g})",
    )
    r.add_argument(
        "--grip-fit",
        choices=("measured", "palm"),
        default="measured",
        help="measured: the hands keep the walk-in's exact offsets (default); palm: each hand moves so "
        "the real controller lies in its palm, as in the paper (short arms then stop short)",
    )
    r.add_argument(
        "--finger-descent",
        choices=("gauss-newton", "paper"),
        default="gauss-newton",
        help="gauss-newton: analytic, several steps per frame (default); paper: the original's "
        "numerical gradient, one step per joint per frame (the reference)",
    )
    r.add_argument(
        "--curves",
        choices=CURVE_MODES,
        default="auto",
        help="the baked F-curves: keys, or samples (one point a frame, Blender's baked curves: a "
        f"sixth of the memory); auto (default): samples for takes over {SAMPLED_AFTER_FRAMES:,} frames "
        "(10 minutes at 30 fps)",
    )


def retarget_options(args: argparse.Namespace, **extra) -> Options:
    """:class:`Options` from :func:`add_retarget_options`' arguments."""
    return Options(
        offsets=args.offsets,
        fps=args.fps,
        bone_map=args.bone_map,
        armature=args.armature,
        scale=args.scale,
        tpose_at=args.tpose_at,
        capture_at=args.capture_at,
        calibration=args.calibration,
        fingers=not args.no_fingers,
        controller=args.controller,
        finger_curl=args.finger_curl,
        grip_fit=args.grip_fit,
        finger_descent=args.finger_descent,
        filter=parse_filter(args.filter),
        curves=args.curves,
        **extra,
    )


class _RowParser(argparse.ArgumentParser):
    """A manifest row's retarget flags: errors raise, with the row's place."""

    where = ""

    def error(self, message: str) -> NoReturn:
        raise AvatarGoError(f"{self.where}: options: {message}")


def _row_options(argv: list[str], where: str) -> Options:
    p = _RowParser(prog="options", add_help=False)
    p.where = where
    add_retarget_options(p)
    opts = retarget_options(p.parse_args(argv))
    try:
        opts.validate()
    except AvatarGoError as exc:
        raise AvatarGoError(f"{where}: options: {exc}") from None
    return opts


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="avatargo", description="AvatarGo: plug-and-play self-avatars from VR trackers.")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("retarget", help="retarget a recorded tracker log onto a humanoid rig")
    r.add_argument("rig", help="humanoid rig: .fbx, .glb/.gltf, .vrm, .bvh or .blend")
    r.add_argument("log", help="tracker log (AvatarGo CSV, version 1)")
    r.add_argument("-o", "--out", required=True, help="output: .blend, .fbx, .bvh or .glb (by extension)")
    r.add_argument("--report", metavar="REPORT.json", help="write residuals, roles, scale and timings as JSON")
    add_retarget_options(r)
    r.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")

    s = sub.add_parser("synth", help="turn a mocap clip (BVH) into a realistic tracker log")
    s.add_argument("mocap", help="BVH clip")
    s.add_argument("-o", "--out", required=True, help="tracker log to write (.csv)")
    s.add_argument("--seed", type=int, default=0, help="random seed of the device mounting (default 0)")
    s.add_argument("--noise-mm", type=float, default=0.0, help="tracking noise, standard deviation in mm (default 0)")
    s.add_argument("--rate", type=float, default=90.0, help="device sample rate in Hz (default 90)")
    s.add_argument("--seconds", type=float, help="use at most this much of the clip")
    s.add_argument("--avatar", metavar="RIG",
                   help="the avatar the performer walks into, as this tool shows it (default: the clip's own skeleton)")
    s.add_argument("--misfit", choices=sorted(MISFITS), default="realistic",
                   help="how well the performer fits the avatar at the capture (default realistic: 1-2 cm, 1-3 deg)")
    s.add_argument("--scale", type=float, help="the avatar's scale, as given to retarget (default: eye heights)")
    s.add_argument("--unit", help="the clip's unit: m, cm, mm, dm, inch, cmu (CMU's conversion) or metres per "
                                  "file unit (default: guessed, see the README)")

    b = sub.add_parser("batch", help="retarget many logs (and rigs) on worker processes or a Ray cluster")
    b.add_argument("inputs", nargs="*", metavar="RIG LOG",
                   help="a rig, then logs: files, folders (their *.csv) or globs")
    b.add_argument("-o", "--out-dir", required=True, help="folder for the outputs, their reports and the summary")
    b.add_argument("--manifest", metavar="M.csv", help="a CSV of tasks: log, rig[, output][, options]")
    b.add_argument("--format", default="blend", help="output format: blend (default), fbx, bvh or glb")
    b.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    b.add_argument("--cluster", metavar="ADDRESS",
                   help="run the tasks on Ray at ADDRESS (ray start's address, or 'local' to start one here)")
    b.add_argument("--resume", action="store_true", help="skip the logs whose output and report are complete")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    add_retarget_options(b)

    d = sub.add_parser("demo", help="synthesise a log from a CMU clip, retarget it, render a picture")
    d.add_argument("-o", "--out-dir", default="avatargo-demo", help="folder for the results (default ./avatargo-demo)")
    d.add_argument("--rig", help="rig to use instead of the Mixamo-named sample rig")
    d.add_argument("--no-render", action="store_true", help="skip the Cycles render (plots only)")

    e = sub.add_parser("build-extension", help="validate the manifest and build the Blender extension zip")
    e.add_argument("-o", "--out-dir", default="dist", help="folder for the zip (default ./dist)")

    lv = sub.add_parser("live", help="drive a rig live from SteamVR or a replayed log, headless (the add-on's tick)")
    lv.add_argument("rig", help="humanoid rig: .fbx, .glb/.gltf, .vrm, .bvh or .blend")
    add_armature_option(lv)
    lv.add_argument("--replay", metavar="LOG", help="play this tracker log as the device source (default: SteamVR)")
    lv.add_argument("--ticks", type=int, help="stop after this many ticks (default: the end of the replay)")
    lv.add_argument("--record", metavar="OUT.csv", help="record the session as a tracker log (and bake the take)")
    lv.add_argument("--fast", action="store_true", help="as fast as possible: the replay moves one tick per tick")
    lv.add_argument("--rate", type=float, default=90.0, help="ticks per second (default 90)")
    lv.add_argument("--speed", type=float, default=1.0, help="replay speed (default 1)")
    lv.add_argument("--vmc", type=int, nargs="?", const=VMC_PORT, metavar="PORT",
                    help=f"receive device poses from a VMC sender on this UDP port (default {VMC_PORT})")
    lv.add_argument("--vmc-host", default="127.0.0.1", metavar="ADDRESS",
                    help="the address to listen on for VMC (default 127.0.0.1: this computer only)")
    lv.add_argument("--predict", action="store_true",
                    help="solve the newest sample's moment, extrapolating the devices behind it (less latency)")
    lv.add_argument("--vmc-out", metavar="HOST:PORT",
                    help="send the driven avatar to a VMC receiver (e.g. 127.0.0.1:39540 for VSeeFace or VRM4U)")
    lv.add_argument("--tpose-at", type=float, metavar="SEC",
                    help="the T-pose this many seconds after the first sample (a sender without trigger messages)")
    lv.add_argument("--capture-at", type=float, metavar="SEC",
                    help="the capture this many seconds after the first sample")
    lv.add_argument("--loop", action="store_true", help="loop the replay")
    lv.add_argument("--offsets", choices=OFFSET_MODES, default="exact", help="exact (default) or fixed offsets")
    lv.add_argument("--no-fingers", action="store_true", help="do not close the hands on the controllers")
    lv.add_argument("--filter", metavar="PRESET", default="off",
                    help=f"One Euro jitter filter on every device: off (default), {', '.join(PRESETS)}, or "
                    "MIN_CUTOFF,BETA,D_CUTOFF")
    lv.add_argument("--controller", metavar="MODEL", help=f"controller model: {', '.join(CONTROLLERS)}")

    b = sub.add_parser("bench", help="benchmark: solve, bake and end-to-end against the naive keyframe_insert path")
    b.add_argument("--rig", help="rig to use (default: the Mixamo-named sample rig)")
    b.add_argument("--seconds", type=float, default=60.0, help="log length in seconds (default 60)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if os.environ.get("AVATARGO_DEBUG"):
        return _main(args)
    # no numpy warning reaches a user: bad input is refused with one line before it can overflow,
    # and what is left (an arccos at exactly 1, a mean of nothing) is handled where it happens
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _main(args)


def _main(args: argparse.Namespace) -> int:
    try:
        if args.cmd == "retarget":
            from .blender import retarget  # noqa: PLC0415 - bpy only for the commands that need it

            # one retarget has the machine to itself: a long log is parsed on every core (at most
            # four); a batch's workers each read theirs in one
            opts = retarget_options(args, report=args.report, quiet=args.quiet,
                                    read_workers=min(os.cpu_count() or 1, 4))
            res = retarget.run(args.rig, args.log, args.out, opts)
            rep = res.report
            rc = rep["residual_cm"]
            print(
                f"{args.out}: {rep['frames']} frames at {rep['fps']:g} fps, scale {rep['scale']:.3f}, "
                f"{rep['offsets']} offsets; residual cm (mean) root {rc['root']['mean']:.2f}, "
                f"ankles {rc['left_ankle']['mean']:.2f}/{rc['right_ankle']['mean']:.2f}, "
                f"wrists {rc['left_wrist']['mean']:.2f}/{rc['right_wrist']['mean']:.2f}"
            )
            bc = rep["blender_check"]
            print(f"Blender's evaluation of the baked action: the solve's end effectors within "
                  f"{bc['worst']['mm']:.3f} mm on {bc['frames']} frames")
            fr = rep["fingers"]
            if fr["solved"]:
                print(
                    "fingers: "
                    + "; ".join(
                        f"{side} mean |SDF| {h['mean_abs_sdf_mm']:.2f} mm, max penetration "
                        f"{h['max_penetration_mm']:.2f} mm"
                        for side, h in fr["hands"].items()
                    )
                )
            else:
                print(f"fingers: not solved ({fr['reason']})")
            return 0
        if args.cmd == "batch":
            from .batchrun import run as run_batch  # noqa: PLC0415

            return run_batch(args, retarget_options(args), _row_options)
        if args.cmd == "synth":
            if not (0 <= args.noise_mm <= 100):  # written so that NaN fails too
                raise AvatarGoError(f"--noise-mm {args.noise_mm:g}: must be between 0 and 100")
            if not (0 <= args.seed < 2**63):
                raise AvatarGoError(f"--seed {args.seed}: must be 0 or more")
            if args.seconds is not None and not (0 < args.seconds <= 86400):
                raise AvatarGoError(f"--seconds {args.seconds:g}: must be more than 0 (and at most a day)")
            if not (MIN_RATE_HZ <= args.rate <= 2000.0):  # a log sampled slower is not tracking: retarget warns
                raise AvatarGoError(f"--rate {args.rate:g}: must be between {MIN_RATE_HZ:g} and 2000 Hz")
            if not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
                raise AvatarGoError(f"{args.out}: the folder does not exist")
            check_not_overwriting({"the log (-o)": args.out}, {"the clip": args.mocap, "the avatar": args.avatar})
            if args.scale is not None and not (0.05 <= args.scale <= 20.0):
                raise AvatarGoError(f"--scale {args.scale:g}: must be between 0.05 and 20")
            unit = parse_unit(args.unit) if args.unit is not None else None
            clip = read_bvh(args.mocap)
            unit = unit or guess_unit(clip)
            eyes = float(Performer.of(clip, unit[1]).eye[2])
            if not (MIN_EYE_HEIGHT_M <= eyes <= MAX_EYE_HEIGHT_M):  # the T-pose's bounds: a log the tool takes
                raise AvatarGoError(f"{args.mocap}: in {unit[0]} ({unit[1]:g} m per file unit) the performer's eyes "
                                    f"are {eyes:.2f} m high, not a standing person's ({MIN_EYE_HEIGHT_M:g}-"
                                    f"{MAX_EYE_HEIGHT_M:g} m): give the clip's --unit")
            avatar = (_avatar_rig(args.avatar) if args.avatar
                      else rig_from_bvh(clip, unit[1], name=os.path.basename(args.mocap)))
            log = walk_in_log(clip, avatar, scale=args.scale, misfit=MISFITS[args.misfit], seed=args.seed,
                              noise_mm=args.noise_mm, rate=args.rate, max_seconds=args.seconds, unit=unit[1])
            write_log(args.out, log)
            print(
                f"{args.out}: {log.rows} samples, {len(log.devices)} devices, {log.t1 - log.t0:.1f} s "
                f"(presses at {log.meta['presses']} s; walked into {log.meta['walked_into']}); the performer's "
                f"eyes at {eyes:.2f} m ({log.meta['unit']}{'' if args.unit else ', guessed: --unit sets it'})"
            )
            return 0
        if args.cmd == "demo":
            from .demo import run_demo  # noqa: PLC0415

            return run_demo(args.out_dir, rig=args.rig, render=not args.no_render)
        if args.cmd == "build-extension":
            from .extension import build  # noqa: PLC0415

            print(build(args.out_dir))
            return 0
        if args.cmd == "live":
            from .blender.live import run_headless  # noqa: PLC0415

            if args.vmc is not None and args.replay:
                raise AvatarGoError("--vmc and --replay: pick one device source")

            if args.controller is not None:
                controller_for(args.controller, "--controller")
            session = SessionOptions(offsets=args.offsets, fingers=not args.no_fingers, controller=args.controller,
                                     filter=parse_filter(args.filter), predict=args.predict)
            run_headless(
                args.rig,
                args.replay,
                ticks=args.ticks,
                record=args.record,
                fast=args.fast,
                rate=args.rate,
                speed=args.speed,
                loop=args.loop,
                opts=session,
                vmc=args.vmc,
                vmc_host=args.vmc_host,
                tpose_at=args.tpose_at,
                armature=args.armature,
                capture_at=args.capture_at,
                vmc_out=args.vmc_out,
            )
            return 0
        if args.cmd == "bench":
            from .bench import run_bench  # noqa: PLC0415

            if not (1.0 <= args.seconds <= 3600.0):  # written so that NaN fails too
                raise AvatarGoError(f"--seconds {args.seconds:g}: must be between 1 and 3600")
            return run_bench(rig=args.rig, seconds=args.seconds)
    except AvatarGoError as exc:
        print(f"avatargo: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("avatargo: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug, not bad input: still one line, the traceback on request
        if os.environ.get("AVATARGO_DEBUG"):
            raise
        print(
            f"avatargo: internal error: {type(exc).__name__}: {exc} (set AVATARGO_DEBUG=1 for the traceback; "
            "please report it)",
            file=sys.stderr,
        )
        return 1
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
