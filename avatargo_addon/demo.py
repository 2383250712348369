"""``avatargo demo``: a real CMU clip -> tracker log -> avatar, exact vs fixed offsets, with pictures.

No arguments, no network: the clip (CMU 01_01) and the rigs (MakeHuman, CC0) ship in the repository.
"""
from __future__ import annotations

import os
import sys

import numpy as np

from .blender import retarget, rigio
from .blender.live import run_headless
from .blender.render import render_frames, render_hand, save_png
from .core.batch import Options, sample_triggers
from .core.bvh import guess_unit, read_bvh, rig_from_bvh
from .core.calibration import OFFSET_MODES
from .core.errors import AvatarGoError
from .core.files import make_folder
from .core.logio import read_log, write_log
from .core.recorder import calibration_path
from .core.solve import residuals
from .core.synth import REALISTIC, T_BLEND1, truth_joints
from .core.walkin import walk_in_log

HERE = os.path.dirname(os.path.abspath(__file__))
SAMPLES = os.path.join(os.path.dirname(HERE), "sample_rigs")
CLIP = os.path.join(SAMPLES, "mocap", "cmu_01_01.bvh")
RIG = os.path.join(SAMPLES, "mh_mixamo.fbx")


def _say(msg: str) -> None:
    print(f"avatargo demo: {msg}", file=sys.stderr, flush=True)


def run_demo(out_dir: str, rig: str | None = None, render: bool = True) -> int:
    rig = rig or RIG
    try:
        import matplotlib  # noqa: F401, PLC0415 - the demo's optional extra
    except ImportError:
        raise AvatarGoError("the demo draws its plot with matplotlib: pip install -e '.[demo]'") from None
    for need in (CLIP, rig):
        if not os.path.isfile(need):
            raise AvatarGoError(f"{need}: missing (run the demo from a clone of the repository)")
    make_folder(out_dir)
    log_path = os.path.join(out_dir, "cmu_01_01.csv")
    clip = read_bvh(CLIP)
    _say(f"synthesising a tracker log from {os.path.relpath(CLIP)} (CMU mocap 01_01): a performer walking into "
         f"{os.path.basename(rig)}")
    write_log(log_path, walk_in_log(clip, rigio.load_rig(rig), misfit=REALISTIC, seed=1, noise_mm=0.5))
    log = read_log(log_path)

    results = {}
    outputs = {}
    for mode in OFFSET_MODES:
        blend = os.path.join(out_dir, f"avatar_{mode}.blend")
        rep = os.path.join(out_dir, f"report_{mode}.json")
        _say(f"retargeting onto {os.path.basename(rig)} with {mode} offsets")
        results[mode] = res = retarget.run(rig, log_path, blend, Options(offsets=mode, report=rep, quiet=True))
        outputs[f"{mode} .blend"] = blend
        outputs[f"{mode} report"] = rep
        if mode == "exact":  # the same baked scene, exported for other tools
            fbx = os.path.join(out_dir, "avatar_exact.fbx")
            retarget.write_output(fbx, ".fbx", res.armature, len(res.times))
            outputs["exact .fbx"] = fbx

    # accuracy against the performer's own joints: the performer walks into its own skeleton
    own_path = os.path.join(out_dir, "cmu_01_01_own_skeleton.csv")
    write_log(own_path, walk_in_log(clip, rig_from_bvh(clip, guess_unit(clip)[1]), misfit=REALISTIC, seed=1,
                                    noise_mm=0.5))
    own_log = read_log(own_path)
    truth_err = {}
    for mode in OFFSET_MODES:
        res = retarget.run(CLIP, own_path, None, Options(offsets=mode, quiet=True))
        errs = {role: np.linalg.norm(res.pose.pos[:, res.rig.names.index(joint)] - true, axis=-1) * 100
                for role, (joint, true) in truth_joints(own_log, res.times).items()}
        truth_err[mode] = (res.times, errs)

    plot = os.path.join(out_dir, "residuals_exact_vs_fixed.png")
    _plot(plot, results, truth_err, residuals)
    outputs["plot"] = plot
    if render:
        _say("rendering frames with Cycles (CPU)")
        ex = results["exact"]
        F = len(ex.times)
        start = int(np.searchsorted(ex.times, T_BLEND1)) + 1  # the motion, after the calibration
        frames = [int(f) for f in np.linspace(start, F, 5)[:-1].round()]
        fwd = ex.setup.calib.forward
        rows = [render_frames(outputs[f"{m} .blend"], frames, fwd, label=f"{m} offsets") for m in ("fixed", "exact")]
        pic = os.path.join(out_dir, "frames_exact_vs_fixed.png")
        save_png(np.concatenate(rows, axis=0), pic)
        outputs["picture (top: exact, bottom: fixed)"] = pic
        if ex.setup.grip is not None and "right" in ex.setup.grip.hands.sides:
            _say("rendering the right hand around its controller")
            trig = sample_triggers(log, ex.setup.calib, ex.times)
            right = trig[:, 2] if trig is not None else np.zeros(F)
            motion = np.arange(start - 1, F)
            reach = ~ex.pose.out_of_reach[
                motion, [lb.side == "right" and lb.kind == "arm" for lb in ex.setup.limbs].index(True)
            ]
            cand = motion[reach] if reach.any() else motion
            f_pressed = int(cand[np.argmax(right[cand])])
            # released: the last frame before that pull with the trigger at rest (the hand is in
            # about the same place, so the same view shows both)
            before = motion[(motion < f_pressed) & (right[motion] < 0.02)]
            f_released = int(before[-1]) if before.size else int(cand[np.argmin(right[cand])])
            pic_hand = render_hand(
                outputs["exact .blend"],
                [f_released + 1, f_pressed + 1],
                "right",
                labels=[f"trigger {right[f]:.2f}" for f in (f_released, f_pressed)],
                view_from=1,
            )
            hand_pic = os.path.join(out_dir, "hand_grip.png")
            save_png(pic_hand, hand_pic)
            outputs["hand close-up (trigger released, pressed)"] = hand_pic
    # the add-on's live tick on a replay of the same log (as fast as possible), recording a take
    _say("driving the avatar live from a replay of the log (the add-on's tick, headless)")
    take = os.path.join(out_dir, "live_take.csv")
    for old in (take, calibration_path(take)):
        if os.path.exists(old):
            os.unlink(old)
    lines: list[str] = []
    lv = run_headless(rig, log_path, record=take, fast=True, out=lines.append)
    outputs["live take (replayed, recorded)"] = take
    print("AvatarGo demo: CMU 01_01 -> synthesised HMD + 2 controllers + 3 trackers -> " + os.path.basename(rig))
    for mode in OFFSET_MODES:
        e = truth_err[mode][1]
        print(
            f"  {mode:5s} offsets: error vs the performer's joints (cm, mean): root {e['waist'].mean():.2f}, "
            f"ankles {e['left_foot'].mean():.2f}/{e['right_foot'].mean():.2f}, "
            f"wrists {e['left_hand'].mean():.2f}/{e['right_hand'].mean():.2f}"
        )
    fr = results["exact"].report["fingers"]
    if fr["solved"]:
        print(
            "  fingers ("
            + fr["controller"]
            + "): "
            + "; ".join(
                f"{side} mean |SDF| {h['mean_abs_sdf_mm']:.2f} mm, max penetration {h['max_penetration_mm']:.2f} mm"
                for side, h in fr["hands"].items()
            )
        )
    st = lv["stats"]
    same = lv["calibration"] is not None and abs(lv["calibration"].scale - results["exact"].setup.calib.scale) < 1e-9
    print(
        f"  live (the add-on's tick on the replayed log): {st['solved']} poses, "
        f"tick median {st['tick_us_median']:.0f} us, "
        f"p99 {st['tick_us_p99']:.0f} us; calibration {'the same as batch' if same else 'DIFFERENT from batch'}"
    )
    for k, v in outputs.items():
        print(f"  {k:42s} {v}")
    return 0


def _plot(path, results, truth_err, residuals) -> None:
    import matplotlib  # noqa: PLC0415 - the demo's optional extra

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415 - after choosing the headless backend

    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    colours = {"waist": "C0", "left_foot": "C1", "right_foot": "C2", "left_hand": "C3", "right_hand": "C4"}
    label = {
        "waist": "root",
        "left_foot": "left ankle",
        "right_foot": "right ankle",
        "left_hand": "left wrist",
        "right_hand": "right wrist",
    }
    for mode, ls in (("exact", "-"), ("fixed", ":")):
        t, errs = truth_err[mode]
        for role, c in colours.items():
            axes[0].plot(t, errs[role], ls, color=c, lw=1.0, label=f"{label[role]} ({mode})")
        res = results[mode]
        r = residuals(res.setup, res.pose)
        for role, c in colours.items():
            axes[1].plot(res.times, r[role] * 100, ls, color=c, lw=1.0, label=f"{label[role]} ({mode})")
    axes[0].set_title("Error against the performer's true joints (avatar = the performer's skeleton)")
    axes[0].set_ylabel("cm")
    axes[1].set_title("Tracking residual on the MakeHuman avatar: solved joint vs device + offset")
    axes[1].set_ylabel("cm")
    axes[1].set_xlabel("log time (s); solid: exact offsets, dotted: fixed offsets")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=7, frameon=False)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
