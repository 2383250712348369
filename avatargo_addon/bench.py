"""``avatargo bench``: the performance figures, measured in one run (not a test).

For one rig and a one-minute, 90 Hz, six-device log: the vectorised solve (us/frame), the bake
(frames/s), the whole retarget end to end, and the same log baked the naive way (every pose bone set
through Python and ``keyframe_insert`` per bone per frame), with the ratio. Also the reader on a
10-minute log (324k rows).
"""
from __future__ import annotations

import os
import sys
import tempfile
import time

import numpy as np

from .demo import CLIP, RIG


def _t(fn, repeat: int = 1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run_bench(rig: str | None = None, seconds: float = 60.0) -> int:
    import bpy

    from .blender import bake, retarget
    from .core.bvh import read_bvh
    from .core.logio import read_log, write_log
    from .core.solve import solve, to_basis
    from .core.synth import T_BLEND1, synthesize

    rig = rig or RIG
    clip = read_bvh(CLIP)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log_path = os.path.join(tmp, "bench.csv")
        log = synthesize(clip, seed=2, noise_mm=0.5, min_seconds=max(seconds - T_BLEND1, 1.0))
        write_log(log_path, log)
        big = os.path.join(tmp, "ten_minutes.csv")
        write_log(big, synthesize(clip, seed=2, min_seconds=600.0 - T_BLEND1))
        t_big, big_log = _t(lambda: read_log(big), 3)
        rows.append(("read a 10-minute 90 Hz log", f"{t_big:.2f} s", f"{big_log.rows} rows, {os.path.getsize(big) / 1e6:.0f} MB"))
        del big_log

        # end to end, as the CLI does it
        out = os.path.join(tmp, "out.blend")
        t_e2e, res = _t(lambda: retarget.run(rig, log_path, out, retarget.Options(quiet=True)), 2)
        F30 = res.report["frames"]

        # the vectorised solve on every 90 Hz sample time, with the run's own rig and calibration
        setup, r, arm = res.setup, res.rig, res.armature
        log = read_log(log_path)
        cal = setup.calib
        log_seconds = log.t1 - log.t0
        times90 = np.arange(log.t0, log.t1, 1.0 / 90.0)
        P, Q, _ = retarget.sample_devices(log, cal, times90)
        t_solve, pose = _t(lambda: solve(setup, P, Q), 3)
        t_basis, (rot, loc) = _t(lambda: to_basis(setup, pose), 3)
        F90 = len(times90)
        rows.append(("vectorised solve (body)", f"{t_solve / F90 * 1e6:.1f} us/frame", f"{F90} frames at 90 Hz, {len(r.names)} bones"))
        rows.append(("  + matrix_basis of the keyed bones", f"{(t_solve + t_basis) / F90 * 1e6:.1f} us/frame", ""))
        one = []
        for k in range(0, min(F90, 600)):
            t0 = time.perf_counter()
            to_basis(setup, solve(setup, P[k : k + 1], Q[k : k + 1]))
            one.append(time.perf_counter() - t0)
        one = np.array(one) * 1e6
        rows.append(("one frame at a time (live), body", f"{np.median(one):.0f} us median", f"p99 {np.percentile(one, 99):.0f} us"))

        # bake only (bulk F-curves), at 30 fps
        rot30, loc30 = to_basis(setup, solve(setup, res.dev_p, res.dev_q))
        hips = r.idx("hips")

        def bulk():
            return bake.bake_armature(arm, list(setup.keyed), rot30, hips, loc30, "bench bulk")

        t_bake, _ = _t(bulk, 3)
        rows.append(("bake, bulk F-curve writes", f"{F30 / t_bake:,.0f} frames/s", f"{F30} frames, {len(setup.keyed)} bones"))

        # the naive way: pose bones set through Python, keyframe_insert per bone per frame
        names = [b.name for b in arm.data.bones]
        keyed = [arm.pose.bones[names[b]] for b in setup.keyed]
        hip_pb = arm.pose.bones[names[hips]]

        def naive():
            arm.animation_data_clear()
            for pb in keyed:
                pb.rotation_mode = "QUATERNION"
            for f in range(F30):
                for k, pb in enumerate(keyed):
                    pb.rotation_quaternion = rot30[f, k]
                    pb.keyframe_insert("rotation_quaternion", frame=f + 1)
                hip_pb.location = loc30[f]
                hip_pb.keyframe_insert("location", frame=f + 1)

        t_naive_bake, _ = _t(naive)
        rows.append(("bake, naive keyframe_insert", f"{F30 / t_naive_bake:,.0f} frames/s", f"bulk is {t_naive_bake / t_bake:.0f}x faster"))
        common = t_e2e - res.timings["bake_s"]
        t_naive_e2e = common + t_naive_bake
        rows.append(("retarget end to end (CLI path)", f"{t_e2e:.2f} s", f"{log.t1 - log.t0:.0f} s log -> {F30} frames .blend"))
        rows.append(("  of which: import rig", f"{res.timings['import_rig_s']:.2f} s", ""))
        rows.append(("  of which: read log", f"{res.timings['read_log_s']:.2f} s", ""))
        rows.append(("  of which: solve + bake", f"{res.timings['solve_s'] + res.timings['bake_s']:.3f} s", ""))
        rows.append(("same log, naive bake, end to end", f"{t_naive_e2e:.2f} s", f"ratio {t_naive_e2e / t_e2e:.1f}x"))
        rows.append(("solve + bake vs naive solve + bake", "", f"ratio {(res.timings['solve_s'] + t_naive_bake) / (res.timings['solve_s'] + t_bake):.0f}x"))
    print(f"AvatarGo benchmark: bpy {bpy.app.version_string}, rig {os.path.basename(rig)}, {log_seconds:.0f} s log at 90 Hz (six devices)")
    w = max(len(a) for a, _, _ in rows)
    for a, b, c in rows:
        print(f"  {a:<{w}}  {b:>18}  {c}")
    sys.stdout.flush()
    return 0
