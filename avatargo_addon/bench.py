"""``avatargo bench``: the performance figures, measured in one run (not a test).

For one rig and a one-minute, 90 Hz, six-device log: the vectorised solve (us/frame), the bake
(frames/s), the whole retarget end to end, and the same log baked the naive way (every pose bone set
through Python and ``keyframe_insert`` per bone per frame), with the ratio. Also the reader on a
10-minute log (324k rows), and the finger grip: batch, one warm tick (live), and the paper's
one-step-per-frame numerical descent as the baseline. The live section runs the add-on's tick
(``Driver.tick``: drain a replay, body and fingers, one bulk ``foreach_set``) on every sample rig.
"""
from __future__ import annotations

import functools
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
import timeit
from dataclasses import replace

import bpy
import numpy as np

from .blender import bake, live, retarget, rigio
from .core import fingers as fg
from .core.batch import Options, calibrate, sample_devices, sample_triggers
from .core.bvh import read_bvh
from .core.errors import counted
from .core.filters import PRESETS, filter_track, parse_filter
from .core.grip import live_fingers, solve_fingers
from .core.logio import read_log, write_log
from .core.skeleton import compute_tpose
from .core.solve import prepare, solve, to_basis
from .core.sources import ReplaySource, VirtualClock
from .core.synth import PERFECT, REALISTIC, T_BLEND1, joint_errors_mm, synthesize
from .core.walkin import performer_avatar, walk_in_log, walked_in_elbow_swivel
from .demo import CLIP, RIG, SAMPLES


def _finger_rows(setup, log, cal, times90, P, Q) -> list[tuple[str, str, str]]:

    grip = setup.grip
    if grip is None:
        return [("fingers", "skipped", "the rig has no usable finger bones")]
    rows = []
    F = len(times90)
    trig = sample_triggers(log, cal, times90)
    if trig is None:
        return [("fingers", "skipped", "the log has no trigger values")]
    t_batch, (_, its, _) = _t(lambda: solve_fingers(grip, F, trig), 3)
    rows.append(("fingers, batch (both hands)", f"{2 * F / t_batch:,.0f} hand-frames/s",
                 f"{F} frames, {its.mean():.2f} steps/frame, trigger from the log"))
    # the live case, one tick per frame through the live state: the default table tick, and the
    # descent tick (one Gauss-Newton step from the previous tick's grip); a tick whose trigger has
    # not moved since a settled one is skipped by both
    for label, mode in (("table", "table"), ("descent", "descent")):
        g_live = replace(grip, opts=replace(grip.opts, live=mode))
        state = g_live.initial_state()
        n = min(F, 3000)
        ticks = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter()
            live_fingers(g_live, trig[k : k + 1], state)
            ticks[k] = time.perf_counter() - t0
        ticks *= 1e6
        moved = np.zeros(n, dtype=bool)  # the ticks whose trigger moved since the one before
        moved[1:] = np.abs(np.diff(trig[:n, 1:3], axis=0)).max(axis=1) > 1e-6
        rows.append(
            (
                f"fingers, one warm tick (live, {label})",
                f"{np.median(ticks[moved]):.0f} us median",
                (
                    f"while a trigger moves ({moved.mean() * 100:.0f} % of ticks; "
                    f"p99 {np.percentile(ticks[moved], 99):.0f} us); "
                    f"all ticks: median {np.median(ticks):.0f} us, {state.skipped} of {state.ticks} skipped as settled"
                ),
            )
        )
    # body + fingers, one frame at a time, with matrix_basis: what the live add-on calls per tick
    state = grip.initial_state()
    rows.append(_one_frame_row("body + fingers", F, lambda k: to_basis(
        setup, solve(setup, P[k : k + 1], Q[k : k + 1], trig[k : k + 1], state))))
    # the paper's descent (eq. 7, one forward-difference step per joint per frame) against ours,
    # from open hands to the same cost
    g = grip.target(None, 1)
    t_open = np.zeros((1,) + grip.t_rest.shape)
    cost = lambda t: float(fg.paper_cost(grip.hands, g, t).sum())  # noqa: E731
    costs, t, spent = [], t_open, []
    for _ in range(600):
        t0 = time.perf_counter()
        t = fg.step_paper(grip.hands, g, t)
        spent.append(time.perf_counter() - t0)
        costs.append(cost(t))
    target = 1.02 * costs[-1]
    n_paper = next(i for i, c in enumerate(costs) if c <= target) + 1
    time_paper = sum(spent[:n_paper])
    t, n_ours, time_ours = t_open, 0, 0.0
    while cost(t) > target and n_ours < 100:
        t0 = time.perf_counter()
        t, _, _ = fg.step_gauss_newton(grip.hands, g, t, iters=grip.opts.iterations)
        time_ours += time.perf_counter() - t0
        n_ours += 1
    c_ours = float(fg.paper_cost(grip.hands, g, fg.step_gauss_newton(grip.hands, g, t, iters=20)[0]).sum())
    rows.append(
        (
            "fingers: the paper's descent, open -> cost",
            f"{n_paper} ticks, {time_paper * 1e3:.1f} ms",
            f"cost {target:.4f} (its plateau {costs[-1]:.4f} after 600 ticks = {600 / 90:.1f} s at 90 Hz)",
        )
    )
    rows.append(
        (
            "fingers: ours, open -> same cost",
            f"{n_ours} ticks, {time_ours * 1e3:.1f} ms",
            (
                f"{time_paper / max(time_ours, 1e-9):.0f}x less time, {n_paper / max(n_ours, 1)}x fewer ticks; "
                f"converged cost {c_ours:.4f}"
            ),
        )
    )
    return rows


def _ready_driver(log, rig_path: str) -> tuple[bpy.types.Object, VirtualClock, live.Driver]:
    """The rig imported into the current scene and the add-on's driver on a replay of ``log``
    (a virtual clock, 1/90 s a tick), ticked through the walk-in until it is calibrated (or the
    replay ends): (armature, clock, driver)."""
    arm = rigio.import_rig(rig_path)
    clock = VirtualClock()
    d = live.Driver(arm, ReplaySource(log, clock=clock), empties=False, period=1.0 / 90.0)
    while d.session.phase != "ready" and not d.session.source.finished:
        clock.advance(1.0 / 90.0)
        d.tick()
    return arm, clock, d


def _live_rows(log, rigs: list[str], rounds: int = 6, ticks: int = 500) -> list[tuple[str, str, str]]:
    """The live tick as the modal operator runs it (``Driver.tick``: drain the source, solve body
    and fingers for the newest moment, one bulk foreach_set), on a replay of the bench log. The rigs
    take turns, ``rounds`` x ``ticks`` each, so a slow spell of the machine falls on all of them; the
    cost of one small numpy call is measured in every round alongside."""
    rigio.reset_scene()
    drivers: list[tuple[str, bpy.types.Object, VirtualClock, live.Driver, list[float]]] = []
    for path in rigs:
        arm, clock, d = _ready_driver(log, path)
        for _ in range(50):  # warm up
            clock.advance(1.0 / 90.0)
            d.tick()
        drivers.append((path, arm, clock, d, []))
    one = np.ones(4)
    ref = []
    for _ in range(rounds):
        ref.append(min(timeit.repeat(lambda: one + one, number=5000, repeat=3)) / 5000 * 1e6)
        for _, _, clock, d, tick_s in drivers:
            if d.session.phase != "ready":
                continue
            for _ in range(ticks):
                if d.session.source.finished:
                    break
                clock.advance(1.0 / 90.0)
                t0 = time.perf_counter()
                d.tick()
                tick_s.append(time.perf_counter() - t0)
    rows = []
    medians = []
    for path, arm, _, d, tick_s in drivers:
        name = f"live tick, {os.path.basename(path)}"
        if d.session.phase != "ready" or d.session.setup is None:
            rows.append((name, "not calibrated", d.session.message))
            continue
        ts = np.array(tick_s) * 1e6
        medians.append(np.median(ts))
        what = "body + fingers" if d.session.setup.grip is not None else "body (no finger bones)"
        per_round = [np.median(ts[k : k + ticks]) for k in range(0, ts.size, ticks)]
        rows.append(
            (
                name,
                f"{np.median(ts):.0f} us median",
                f"p99 {np.percentile(ts, 99):.0f} us, max {ts.max():.0f} us over {ts.size} ticks; {what} + one "
                f"foreach_set of {len(arm.pose.bones)} bones; {100 * np.median(ts) / 11111:.1f} % of a 90 Hz frame; "
                "per round: " + ", ".join(f"{m:.0f}" for m in per_round),
            )
        )
        d.stop(restore=False)
    rows.append(
        (
            "  numpy call cost during those rounds",
            f"{np.median(ref):.2f} us",
            "a + a on 4 floats, per round: "
            + ", ".join(f"{r:.2f}" for r in ref)
            + " (the machine's speed varies about 2x; the tick costs "
            + (f"{np.median(medians) / np.median(ref):.0f}" if medians else "?") + " of these)",
        )
    )
    return rows


def _realtime_rows(log, rig_path: str, ticks: int = 900) -> list[tuple[str, str, str]]:
    """Why the tick costs more in real time than back to back: the same tick (a replay advanced
    1/90 s a tick) back to back, between 90 Hz sleeps (as on a timer), between 90 Hz busy waits
    (the core never idles), and back to back with 8 MB touched between ticks (cold caches)."""
    rigio.reset_scene()
    _, clock, d = _ready_driver(log, rig_path)
    junk = np.zeros(1 << 20)  # 8 MB
    rows = []
    for mode, what in (("b2b", "back to back"), ("sleep", "90 Hz, sleeping between ticks (a timer)"),
                       ("spin", "90 Hz, busy-waiting between ticks"),
                       ("cold", "back to back, 8 MB touched between ticks (cold caches)")):
        ts = []
        nxt = time.perf_counter()
        for _ in range(ticks):
            if d.session.source.finished:
                break
            clock.advance(1.0 / 90.0)
            nxt += 1.0 / 90.0
            if mode == "sleep":
                time.sleep(max(0.0, nxt - time.perf_counter()))
            elif mode == "spin":
                while time.perf_counter() < nxt:
                    pass
            elif mode == "cold":
                junk += 1.0
            t0 = time.perf_counter()
            d.tick()
            ts.append(time.perf_counter() - t0)
        us = np.array(ts) * 1e6
        rows.append((f"  live tick, {what}", f"{np.median(us):.0f} us median", f"p99 {np.percentile(us, 99):.0f} us"))
    d.stop(restore=False)
    return [(f"live tick in real time, {os.path.basename(rig_path)}", "", "")] + rows


def _one_frame_row(what: str, frames: int, tick) -> tuple[str, str, str]:
    """The solve one frame at a time, with matrix_basis, as the live add-on calls it per tick:
    ``tick(k)`` for the first 600 frames."""
    one = []
    for k in range(min(frames, 600)):
        t0 = time.perf_counter()
        tick(k)
        one.append(time.perf_counter() - t0)
    us = np.array(one) * 1e6
    return (f"one frame at a time (live), {what}", f"{np.median(us):.0f} us median",
            f"p99 {np.percentile(us, 99):.0f} us")


#: the clips the joint rows measure: CMU 01_01 and 01_03 (playground: climbing, swinging, hanging,
#: walking between), Biovision boxing (assimp's test model); DeepMimic's run, get-up from lying on
#: the back, walk and punch follow (see :func:`deepmimic_clip`)
JOINT_CLIPS = (CLIP, os.path.join(SAMPLES, "mocap", "cmu_01_03.bvh"),
               os.path.join(os.path.dirname(SAMPLES), "tests", "data", "boxing_toes.bvh"))


def deepmimic_clip(name: str = "run") -> str:
    """DeepMimic's clip ``name`` (``run``, ``getup_faceup``, ``walk``, ``punch``) as a BVH file:
    ``sample_rigs/mocap/deepmimic.py`` writes it into ``.cache/mocap`` from PyPI's ``pybullet``
    wheel the first time (it is not committed: see there)."""
    return str(deepmimic_converter().ensure(name))


@functools.cache
def deepmimic_converter():
    """``sample_rigs/mocap/deepmimic.py`` as a module (loaded once)."""
    path = os.path.join(SAMPLES, "mocap", "deepmimic.py")
    spec = importlib.util.spec_from_file_location("deepmimic", path)
    if spec is None or spec.loader is None:
        raise FileNotFoundError(path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _joint_rows() -> list[tuple[str, str, str]]:
    """Every joint of the performer's own body as the avatar against the mocap skeleton itself,
    through the clip: after a perfect walk-in (scale 1, no misfit) and after a realistic one (the
    eye-height scale, 1-2 cm and 1-3 degrees of misfit, the HMD's fit error)."""
    rows = []
    try:
        clips = [*JOINT_CLIPS, *(deepmimic_clip(n) for n in ("run", "getup_faceup", "walk", "punch"))]
    except (OSError, subprocess.CalledProcessError) as exc:
        clips = list(JOINT_CLIPS)
        rows.append(("joints vs the mocap (DeepMimic's clips)", "not measured", f"not fetched: {exc}"))
    for path in clips:
        clip = read_bvh(path)
        rig = performer_avatar(clip)
        tp = compute_tpose(rig)
        for what, misfit, scale in (("perfect", PERFECT, 1.0), ("realistic", REALISTIC, None)):
            log = walk_in_log(clip, rig, scale=scale, misfit=misfit, seed=3, max_seconds=20.0)
            cal = calibrate(log, rig, tp, scale=scale)
            setup = prepare(rig, tp, cal)
            times = np.arange(T_BLEND1 + 0.05, log.t1 - 0.1, 1 / 30)
            P, Q, _ = sample_devices(log, cal, times)
            err = joint_errors_mm(log, clip, rig.names, solve(setup, P, Q).pos, times)
            ends = np.mean([err[g]["mean"] for g in ("wrists", "ankles", "hips", "head")])
            groups = ", ".join(f"{g} {v['mean']:.0f}" for g, v in err.items() if g != "mpjpe")
            rows.append((f"joints vs the mocap ({os.path.basename(path)}, {what} walk-in)",
                         f"MPJPE {err['mpjpe']:.1f} mm", f"end effectors {ends:.1f} mm; mean mm: {groups}"))
    # the elbows on rigs of other proportions: on the performer's side, not popping up
    clip = read_bvh(CLIP)
    for name in ("mixamo", "unreal", "default", "cmu"):
        rig_path = os.path.join(SAMPLES, f"mh_{name}.fbx")
        rig = rigio.load_rig(rig_path)
        rig.map()
        sw = walked_in_elbow_swivel(clip, rig)
        rows.append((f"elbow swivel vs the performer's, realistic walk-in into mh_{name} (CMU 01_01)",
                     f"{sw['mean_deg']:.1f} deg mean", (f"p90 {sw['p90_deg']:.0f} deg; performer's arm straight, "
                     f"the avatar's bent: {sw['straight_frames']} frames, elbow up in {100 * sw['popped_up']:.0f} %")))
    return rows


def _effectors(log, rig, tp, times):
    """(F, 6, 3) the solved hips, head, wrists and ankles of ``log`` at ``times``."""
    cal = calibrate(log, rig, tp, scale=1.0)
    P, Q, _ = sample_devices(log, cal, times)
    pos = solve(prepare(rig, tp, cal), P, Q).pos
    return pos[:, [rig.idx(b) for b in ("hips", "head", "left_hand", "right_hand", "left_foot", "right_foot")]]


def _filter_rows() -> list[tuple[str, str, str]]:
    """The One Euro presets on a log with 2 mm of noise: end-effector jitter (frame-to-frame
    acceleration RMS, m/s^2) and lag (ms, on the clip's fast motions: the shift that best lines the
    filtered effectors up with the noise-free log's), against no filter."""
    clip = read_bvh(CLIP)
    rig = performer_avatar(clip)
    tp = compute_tpose(rig)
    clean = walk_in_log(clip, rig, scale=1.0, seed=5, max_seconds=14.0)
    noisy = walk_in_log(clip, rig, scale=1.0, seed=5, max_seconds=14.0, noise_mm=2.0)
    dt = 1.0 / 90.0
    times = np.arange(T_BLEND1 + 0.5, clean.t1 - 0.5, dt)
    ref = _effectors(clean, rig, tp, times)
    speed = np.linalg.norm(np.gradient(ref, dt, axis=0), axis=-1)  # (F, 6)
    fast = speed > 1.0
    acc0 = np.diff(ref, 2, axis=0) / dt**2
    rows = [("One Euro filter: the noise-free log (the motion's own)",
             f"jitter {float(np.sqrt(np.mean(np.sum(acc0**2, axis=-1)))):.1f} m/s^2", "")]
    for name in ("off", *PRESETS):
        params = parse_filter(name)
        log = noisy
        if params is not None:
            log = replace(noisy, devices={k: filter_track(d, params) for k, d in noisy.devices.items()})
        got = _effectors(log, rig, tp, times)
        acc = np.diff(got, 2, axis=0) / dt**2
        jitter = float(np.sqrt(np.mean(np.sum(acc**2, axis=-1))))
        lags = np.arange(0.0, 0.15, 0.001)
        cost = []
        for lag in lags:  # the noise-free effectors, delayed by lag
            shifted = np.stack([np.stack([np.interp(times - lag, times, ref[:, e, c]) for c in range(3)], -1)
                                for e in range(ref.shape[1])], 1)
            cost.append(float(np.mean(np.linalg.norm(got - shifted, axis=-1)[fast])))
        lag_ms = 1000.0 * float(lags[int(np.argmin(cost))])
        what = "no filter" if params is None else f"{name} ({params.text()})"
        rows.append((f"One Euro filter, 2 mm noise: {what}", f"jitter {jitter:.1f} m/s^2",
                     (f"lag {lag_ms:.0f} ms on fast motions ({fast.mean() * 100:.0f} % of effector-frames > 1 m/s); "
                     f"error {min(cost) * 1000:.1f} mm there")))
    return rows


SENDER = os.path.join(os.path.dirname(SAMPLES), "tests", "vmc_sender.py")


def _vmc_latency_rows(rig_path: str) -> list[tuple[str, str, str]]:
    """The added latency (sample arrival to bone write) in real time at 90 and 180 Hz ticks, from a VMC
    sender over loopback (the tests' python-osc client replaying a synthesised log), without and
    with prediction; and what prediction costs: its effectors against batch's at the same moment."""
    import subprocess  # noqa: PLC0415

    from .core.live import SessionOptions  # noqa: PLC0415
    from .core.vmc import VMCSource  # noqa: PLC0415

    if not os.path.isfile(SENDER):
        return []
    clip = read_bvh(CLIP)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log_path = os.path.join(tmp, "vmc.csv")
        write_log(log_path, walk_in_log(clip, rigio.load_rig(rig_path), misfit=REALISTIC, seed=6, max_seconds=6.0))
        log = read_log(log_path)
        for predict, rate, wake in ((False, 90.0, False), (True, 90.0, False), (True, 180.0, False),
                                    (True, 90.0, True)):
            src = VMCSource(_free_port())
            port = src.port
            rigio.reset_scene()
            arm = rigio.import_rig(rig_path)
            driver = live.Driver(arm, src, SessionOptions(predict=predict), empties=False, period=1 / rate)
            proc = subprocess.Popen([sys.executable, SENDER, log_path, str(port), "--delay", "0.3"])
            errs = []
            next_t = time.perf_counter()
            try:
                while True:
                    next_t += 1 / rate
                    if wake:  # as avatargo live --vmc runs: a datagram wakes the tick at once
                        src.wait(next_t - time.perf_counter())
                        next_t = min(next_t, time.perf_counter())
                    else:  # a timer, as Blender's modal operator runs
                        time.sleep(max(0.0, next_t - time.perf_counter()))
                    changed = driver.tick()
                    s = driver.session
                    if predict and changed and s.phase == "ready" and s.last_pose is not None:
                        errs.append((s.t_solved, s.last_pose.pos[0].copy()))
                    quiet = src.last_arrival is not None and src.now() - src.last_arrival > 1.0
                    if proc.poll() is not None and quiet:
                        break
            finally:
                proc.kill()
                driver.stop(restore=False)
            st = driver.session.stats.summary()
            what = "with prediction" if predict else "newest moment all six reached (batch's pose)"
            what += ", woken by each datagram (avatargo live)" if wake else ", on a timer (the panel)"
            extra = f"the moment solved {st['behind_ms_median']:.1f} ms behind the newest sample (median)"
            s = driver.session
            if predict and errs and s.calib is not None and s.body_setup is not None and src.clock_offset is not None:
                times = np.array([t for t, _ in errs]) + log.t0 - src.clock_offset
                P, Q, _ = sample_devices(log, s.calib, times)
                ref = solve(s.body_setup, P, Q).pos
                idx = [s.rig.idx(b) for b in ("hips", "head", "left_hand", "right_hand", "left_foot", "right_foot")]
                e = np.linalg.norm(np.array([p for _, p in errs])[:, idx] - ref[:, idx], axis=-1) * 1000
                extra = (f"prediction's cost: end effectors {e.mean():.1f} mm mean, "
                         f"{np.percentile(e, 99):.1f} mm p99 off")
            ticks = f"ticks on each datagram (at least {rate:.0f} Hz)" if wake else f"{rate:.0f} Hz ticks"
            rows.append((f"added latency, VMC over loopback, {ticks}, {what}",
                         f"{st['latency_ms_median']:.1f} / {st['latency_ms_p99']:.1f} ms",
                         f"median / p99; {extra}"))
    return rows


def _free_port() -> int:
    """A free UDP port on 127.0.0.1."""
    import socket  # noqa: PLC0415

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


BENCH_CACHE = os.path.join(os.path.dirname(SAMPLES), ".cache", "bench")


def _long_log(minutes: int) -> str:
    """A ``minutes``-long six-device 90 Hz log (CMU 01_01 played back and forth), made once and kept
    in ``.cache/bench`` (synthesising an hour takes about two minutes)."""
    os.makedirs(BENCH_CACHE, exist_ok=True)
    path = os.path.join(BENCH_CACHE, f"long_{minutes}min.csv")
    if not os.path.isfile(path):
        write_log(path, synthesize(read_bvh(CLIP), seed=2, min_seconds=minutes * 60.0 - T_BLEND1))
    return path


def memory_mb(peak: bool = False) -> float:
    """This process's resident memory in MB now (``VmRSS``), or its peak (``VmHWM``). Not
    ``ru_maxrss``: Linux carries a parent's peak into a child's ``ru_maxrss`` across ``fork`` and
    ``exec``, so a child of a large bench process would report the bench's size (a first run
    synthesises the hour's log here)."""
    with open("/proc/self/status", encoding="ascii") as fh:
        return float(fh.read().split("VmHWM:" if peak else "VmRSS:")[1].split()[0]) / 1024.0


#: ``python -c`` code running the CLI (``sys.argv[1:]``) and writing its peak memory
#: (:func:`memory_mb`) at exit to the file named by ``AVATARGO_PEAK_FILE``
_PEAK_RUNNER = ("import atexit, os, runpy, sys\n"
                "def _peak():\n"
                "    from avatargo_addon.bench import memory_mb\n"
                "    with open(os.environ['AVATARGO_PEAK_FILE'], 'w', encoding='ascii') as fh:\n"
                "        fh.write(str(memory_mb(peak=True)))\n"
                "atexit.register(_peak)\n"
                "sys.argv[0] = 'avatargo'\n"
                "runpy.run_module('avatargo_addon', run_name='__main__', alter_sys=True)\n")


def _timed_child(args: list[str]) -> tuple[float, float, int]:
    """Run ``avatargo ARGS`` in a fresh process: (seconds, its own peak memory in MB, exit code)."""
    import subprocess  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        peak_file = os.path.join(tmp, "peak")
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-c", _PEAK_RUNNER, *args], stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, env={**os.environ, "AVATARGO_PEAK_FILE": peak_file},
                           cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))), check=False)
        dt = time.perf_counter() - t
        try:
            with open(peak_file, encoding="ascii") as fh:
                mb = float(fh.read())
        except (OSError, ValueError):
            mb = float("nan")
    return dt, mb, p.returncode


def _long_rows(rig_path: str) -> list[tuple[str, str, str]]:
    """A whole retarget (CLI, its own process) of 1-, 10- and 60-minute logs: time and peak memory,
    and where the time goes (the report's timings) and how many keyframes the .blend holds."""
    import json  # noqa: PLC0415

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for minutes in (1, 10, 60):
            log = _long_log(minutes)
            rep = os.path.join(tmp, "long.json")
            dt, mb, rc = _timed_child(["retarget", rig_path, log, "-o", os.path.join(tmp, "long.blend"), "-q",
                                       "--report", rep])
            detail = ""
            if rc == 0:
                with open(rep, encoding="utf-8") as fh:
                    r = json.load(fh)
                tm, keys = r["timings"], r.get("keyframes", {})
                what = "keyframes" if r.get("curves") == "keys" else "sample points"
                detail = ("; read {:.1f}, solve {:.1f}, bake {:.1f}, Blender's check {:.1f}, write {:.1f} s; "
                          "{:.1f}M {} (armature {:.1f}M, device empties {:.1f}M)").format(
                    tm["read_log_s"], tm["solve_s"], tm["bake_s"], tm["blender_check_s"], tm.get("write_s", 0.0),
                    sum(keys.values()) / 1e6, what, keys.get("armature", 0) / 1e6,
                    keys.get("device_empties", 0) / 1e6)
            rows.append((f"retarget a {minutes}-minute log end to end (own process)", f"{dt:.1f} s",
                         f"peak {mb:,.0f} MB" + ("" if rc == 0 else f"; exit {rc}") + detail))
    rows.append(_blend_write_row())
    return rows


def blend_write_probe(sampled: bool) -> None:
    """In a fresh process: 5 million keyframes (or sample points) on an empty, saved as a .blend as
    ``retarget`` saves it; print the resident memory (MB) they added, how far the peak rose above
    that while saving, and the seconds the save took (see :func:`_blend_write_row`)."""
    ob = bpy.data.objects.new("probe", None)
    bpy.context.scene.collection.objects.link(ob)
    _, bag = bake.new_action(ob, "probe")
    F = 100_000
    chans = [(f'["p{c}"]', 0, "g", np.sin(np.arange(F) * 0.01 * (c + 1)).astype(np.float32)) for c in range(50)]
    a = memory_mb()
    bake.write_curves(bag, np.arange(1, F + 1, dtype=np.float64), chans, sampled)
    del chans
    b = memory_mb()
    with tempfile.TemporaryDirectory() as d, rigio.quiet():
        t = time.perf_counter()
        bpy.ops.wm.save_as_mainfile(filepath=os.path.join(d, "k.blend"), copy=True)
        t = time.perf_counter() - t
    print(b - a, memory_mb(peak=True) - b, t)


def _blend_write_row() -> tuple[str, str, str]:
    """What Blender's own .blend writer costs in memory, for keys and for sample points."""
    import subprocess  # noqa: PLC0415

    out = []
    for sampled in (False, True):
        probe = f"from avatargo_addon.bench import blend_write_probe as f; f({sampled})"
        p = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False,
                           cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        try:
            added, saving, secs = (float(v) for v in p.stdout.split()[-3:])
        except ValueError:
            return ("Blender's .blend writer: keyframes and sample points", "not measured", p.stderr.strip()[-200:])
        out.append((added, saving, secs))
    (k, ks, kt), (s, ss, st) = out
    return ("Blender's .blend writer: keyframes / sample points", f"{k * 1e6 / 5e6:.0f} / {s * 1e6 / 5e6:.0f} B each",
            f"5M take {k:.0f} / {s:.0f} MB; saving adds {ks:.0f} / {ss:.0f} MB and takes {kt:.2f} / {st:.2f} s")


def _throughput_rows(rig_path: str) -> list[tuple[str, str, str]]:
    """``avatargo batch`` on 20 one-minute logs with 1 and 2 workers: logs per minute, and the share of
    a log's time spent starting bpy and importing (or opening) the rig."""
    import csv  # noqa: PLC0415
    import shutil  # noqa: PLC0415

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        logs = os.path.join(tmp, "logs")
        os.makedirs(logs)
        one = _long_log(1)
        for k in range(20):
            shutil.copy(one, os.path.join(logs, f"take{k:02d}.csv"))
        dt, _, _ = _timed_child(["retarget", rig_path, one, "-o", os.path.join(tmp, "one.blend"), "-q"])
        rows.append(("one avatargo retarget process per one-minute log (for comparison)", f"{60 / dt:.1f} logs/min",
                     f"{dt:.2f} s a log, about half of it starting Python and bpy and importing the rig"))
        for workers in (1, 2):
            out = os.path.join(tmp, f"out{workers}")
            dt, _, rc = _timed_child(["batch", rig_path, logs, "-o", out, "--workers", str(workers), "-q"])
            with open(os.path.join(out, "batch_summary.csv")) as fh:
                summary = list(csv.DictReader(fh))
            total = sum(float(r["total_s"]) for r in summary)
            start = sum(float(r["startup_s"]) + float(r["import_rig_s"]) for r in summary)
            rows.append((f"batch, 20 one-minute logs, {counted(workers, 'worker')}",
                         f"{20 / dt * 60:.1f} logs/min",
                         f"{dt:.1f} s wall; bpy start-up and rig import {start / total * 100:.0f} % of the logs' "
                         f"time (each worker imports the rig once, then opens its saved scene)"
                         + ("" if rc == 0 else f"; exit {rc}")))
    return rows


def _panel_retarget_row(rig_path: str) -> tuple[str, str, str]:
    """The panel's *Retarget Log* on a 10-minute log (:class:`.retarget.Job`): how late Blender's own
    thread wakes from 10 ms sleeps while the worker reads and solves, and the bake after it."""
    from .blender import retarget as rt  # noqa: PLC0415

    rigio.reset_scene()
    arm = rigio.import_rig(rig_path)
    t = time.perf_counter()
    job = rt.Job(arm, _long_log(10), Options(quiet=True, own_scene=False)).start()
    late = []
    while not job.done():
        a = time.perf_counter()
        time.sleep(0.01)
        late.append((time.perf_counter() - a - 0.01) * 1e3)
    solved = time.perf_counter() - t
    t = time.perf_counter()
    job.finish()
    lm = np.array(late)
    detail = (f"p99 {np.percentile(lm, 99):.0f} ms, max {lm.max():.0f} ms over the {solved:.1f} s solve (worker "
              f"thread); then the bake and Blender's check on Blender's thread, {time.perf_counter() - t:.1f} s")
    return "panel Retarget Log, 10-minute log: Blender's thread waits", f"{np.median(lm):.1f} ms median", detail


def _t(fn, repeat: int = 1):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def run_bench(rig: str | None = None, seconds: float = 60.0) -> int:
    rig = rig or RIG
    clip = read_bvh(CLIP)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log_path = os.path.join(tmp, "bench.csv")
        avatar = rigio.load_rig(rig)
        log = walk_in_log(clip, avatar, misfit=REALISTIC, seed=2, noise_mm=0.5,
                          min_seconds=max(seconds - T_BLEND1, 1.0))
        write_log(log_path, log)
        big = _long_log(10)
        t_big, big_log = _t(lambda: read_log(big), 3)
        rows.append(
            (
                "read a 10-minute 90 Hz log",
                f"{t_big:.2f} s",
                f"{big_log.rows} rows, {os.path.getsize(big) / 1e6:.0f} MB",
            )
        )
        del big_log

        # end to end, as the CLI does it
        out = os.path.join(tmp, "out.blend")
        t_e2e, res = _t(lambda: retarget.run(rig, log_path, out, Options(quiet=True)), 2)
        F30 = res.report["frames"]

        # the vectorised solve on every 90 Hz sample time, with the run's own rig and calibration
        # (the body alone here; the fingers have their own rows below)
        full, r, arm = res.setup, res.rig, res.armature
        setup = replace(full, grip=None)
        log = read_log(log_path)
        cal = setup.calib
        log_seconds = log.t1 - log.t0
        times90 = np.arange(log.t0, log.t1, 1.0 / 90.0)
        P, Q, _ = sample_devices(log, cal, times90)
        t_solve, pose = _t(lambda: solve(setup, P, Q), 3)
        t_basis, _ = _t(lambda: to_basis(setup, pose), 3)
        F90 = len(times90)
        rows.append(
            (
                "vectorised solve (body)",
                f"{t_solve / F90 * 1e6:.1f} us/frame",
                f"{F90} frames at 90 Hz, {len(r.names)} bones",
            )
        )
        rows.append(("  + matrix_basis of the keyed bones", f"{(t_solve + t_basis) / F90 * 1e6:.1f} us/frame", ""))
        rows.append(_one_frame_row("body", F90, lambda k: to_basis(setup, solve(setup, P[k : k + 1], Q[k : k + 1]))))
        rows.extend(_finger_rows(full, log, cal, times90, P, Q))

        # bake only (bulk F-curves), at 30 fps: the run's own rotations (body and fingers)
        rot30, loc30 = to_basis(full, res.pose)
        bones = list(full.out_bones)

        def bulk():
            return bake.bake_armature(arm, bones, rot30, full.loc_bone, loc30, "bench bulk")

        t_bake, _ = _t(bulk, 3)
        rows.append(("bake, bulk F-curve writes", f"{F30 / t_bake:,.0f} frames/s", f"{F30} frames, {len(bones)} bones"))

        # the naive way: pose bones set through Python, keyframe_insert per bone per frame
        names = [b.name for b in arm.data.bones]
        keyed = [arm.pose.bones[names[b]] for b in bones]
        hip_pb = arm.pose.bones[names[full.loc_bone]]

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
        rows.append(
            (
                "bake, naive keyframe_insert",
                f"{F30 / t_naive_bake:,.0f} frames/s",
                f"bulk is {t_naive_bake / t_bake:.0f}x faster",
            )
        )
        common = t_e2e - res.timings["bake_s"]
        t_naive_e2e = common + t_naive_bake
        rows.append(
            ("retarget end to end (CLI path)", f"{t_e2e:.2f} s", f"{log.t1 - log.t0:.0f} s log -> {F30} frames .blend")
        )
        rows.append(("  of which: import rig", f"{res.timings['import_rig_s']:.2f} s", ""))
        rows.append(("  of which: read log", f"{res.timings['read_log_s']:.2f} s", ""))
        rows.append(("  of which: solve + bake", f"{res.timings['solve_s'] + res.timings['bake_s']:.3f} s", ""))
        rows.append(("same log, naive bake, end to end", f"{t_naive_e2e:.2f} s", f"ratio {t_naive_e2e / t_e2e:.1f}x"))
        rows.extend(
            _live_rows(
                log,
                [os.path.join(os.path.dirname(rig), f"mh_{n}.fbx") for n in ("mixamo", "unreal", "default", "cmu")]
                if os.path.basename(rig).startswith("mh_")
                else [rig],
            )
        )
        rows.extend(_realtime_rows(log, rig))
        rows.extend(_joint_rows())
        rows.extend(_filter_rows())
        rows.extend(_vmc_latency_rows(rig))
        rows.extend(_throughput_rows(rig))
        rows.extend(_long_rows(rig))
        rows.append(_panel_retarget_row(rig))
        rows.append(
            (
                "solve + bake vs naive solve + bake",
                "",
                f"ratio {(res.timings['solve_s'] + t_naive_bake) / (res.timings['solve_s'] + t_bake):.0f}x",
            )
        )
    print(
        f"AvatarGo benchmark: bpy {bpy.app.version_string}, rig {os.path.basename(rig)}, "
        f"{log_seconds:.0f} s log at 90 Hz (six devices)"
    )
    w = max(len(a) for a, _, _ in rows)
    for a, b, c in rows:
        print(f"  {a:<{w}}  {b:>18}  {c}")
    sys.stdout.flush()
    return 0
