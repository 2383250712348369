"""The live add-on: registration, every panel state, the Walk-In-Avatar flow through a replay
against batch retargeting, SteamVR without a runtime, recordings (whole and killed mid-way)."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import bpy
import numpy as np
import pytest
from conftest import NON_HUMANOID, RIGS, ROOT, run_cli

import avatargo_addon
from avatargo_addon.core.batch import calibrate
from avatargo_addon.core.devices import DEVICE_ROLES
from avatargo_addon.core.logio import read_log


@pytest.fixture(scope="module")
def addon():
    avatargo_addon.register()
    yield
    avatargo_addon.unregister()


def _heads(arm) -> np.ndarray:
    """World positions of every bone head, as Blender evaluates them."""
    bpy.context.view_layer.update()
    mw = np.array(arm.matrix_world)
    pb = arm.pose.bones
    h = np.array([list(p.head) for p in pb])
    return h @ mw[:3, :3].T + mw[:3, 3]


def _set_pose_per_bone(arm, bones, rot, hips, loc) -> None:
    """Batch's pose written the ordinary way (one property per bone, as baked F-curves do)."""
    for pb in arm.pose.bones:
        pb.matrix_basis.identity()
    names = [b.name for b in arm.data.bones]
    for k, b in enumerate(bones):
        pb = arm.pose.bones[names[b]]
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = rot[k].tolist()
    arm.pose.bones[names[hips]].location = loc.tolist()


def test_register_unregister_twice():
    for _ in range(2):
        avatargo_addon.register()
        assert hasattr(bpy.types, "AVATARGO_PT_walkin") and hasattr(bpy.types.Scene, "avatargo")
        assert hasattr(bpy.ops.avatargo, "session")
        avatargo_addon.unregister()
        assert not hasattr(bpy.types, "AVATARGO_PT_walkin") and not hasattr(bpy.types.Scene, "avatargo")


@pytest.fixture(scope="module")
def replay_run(addon, cmu_log_path):
    """The panel's flow on a replay: Import Avatar, Connect (Replay), the log's trigger presses do
    the T-pose and the capture, then the avatar is driven; Blender's evaluation of the live pose is
    kept at every third solved tick."""
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.sources import VirtualClock

    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"]) == {"FINISHED"}
    arm = bpy.context.active_object
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path = "REPLAY", cmu_log_path
    assert bpy.ops.avatargo.session() == {"FINISHED"}
    d = STATE.driver
    clock = VirtualClock()
    d.session.source.use_clock(clock)
    s = d.session
    phases, times, heads, held = [], [], [], []
    while not s.source.finished:
        clock.advance(1.0 / 90.0)
        wrote = d.tick()
        if not phases or phases[-1] != s.phase:
            phases.append(s.phase)
        if wrote and s.phase == "ready" and s.stats.solved % 3 == 0:
            times.append(s.solve_time())
            heads.append(_heads(arm))
            held.append(s.held.copy())
    out = {"driver": d, "arm": arm, "phases": phases, "times": np.array(times), "heads": np.array(heads),
           "calib": s.calib, "rig": s.rig, "tpose": s.tpose, "stats": s.stats.summary()}
    yield out
    if STATE.driver is not None:
        bpy.ops.avatargo.session_stop()


def test_replay_walk_in_gives_batch_calibration(replay_run, cmu_log_path):
    r = replay_run
    assert r["phases"] == ["devices", "walk_in", "ready"]
    log = read_log(cmu_log_path)
    batch = calibrate(log, r["rig"], r["tpose"])
    live = r["calib"]
    assert live is not None and live.roles == batch.roles
    assert abs(live.scale - batch.scale) < 1e-9
    assert abs(live.t_tpose - batch.t_tpose) < 1e-9 and abs(live.t_capture - batch.t_capture) < 1e-9
    for role in DEVICE_ROLES:
        assert np.abs(live.offsets[role][0] - batch.offsets[role][0]).max() < 1e-6, role  # metres: under a micron
        assert np.abs(live.offsets[role][1] - batch.offsets[role][1]).max() < 1e-6, role


def test_replay_pose_matches_batch_per_frame(replay_run, cmu_log_path):
    """Every bone head, fingers included, where batch retargeting puts it at the same time (< 1 mm)."""
    from avatargo_addon.core.batch import sample_devices, sample_triggers
    from avatargo_addon.core.grip import FingerOptions
    from avatargo_addon.core.solve import prepare, solve, to_basis

    r = replay_run
    log = read_log(cmu_log_path)
    times = r["times"]
    assert times.size > 100 and r["stats"]["invalid"] == 0
    batch_cal = calibrate(log, r["rig"], r["tpose"])
    setup = prepare(r["rig"], r["tpose"], batch_cal, FingerOptions())
    P, Q, _ = sample_devices(log, batch_cal, times)
    rot, loc = to_basis(setup, solve(setup, P, Q, sample_triggers(log, batch_cal, times)))
    arm = r["arm"]
    bones = list(setup.out_bones)
    err = []
    for k in range(0, times.size, 4):
        _set_pose_per_bone(arm, bones, rot[k], setup.hips, loc[k])
        err.append(np.linalg.norm(_heads(arm) - r["heads"][k], axis=-1))
    err = np.array(err) * 1000.0
    assert err.max() < 1.0, f"largest difference {err.max():.3f} mm"
    # and the avatar moved: this is not a still pose compared with itself
    assert np.linalg.norm(r["heads"][-1] - r["heads"][0], axis=-1).max() > 0.2


def test_switching_offsets_after_the_capture_gives_batch_fixed_offsets(addon, cmu_log_path):
    from avatargo_addon.blender.runtime import STATE

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path, sc.offsets = "REPLAY", cmu_log_path, "exact"
    d = _drive(700)
    s = d.session
    assert s.phase == "ready" and s.calib.mode == "exact"
    sc.offsets = "fixed"  # the panel's switch, after the capture
    assert s.calib.mode == "fixed" and s.driving
    batch = calibrate(read_log(cmu_log_path), s.rig, s.tpose, mode="fixed")
    for role in DEVICE_ROLES:
        assert np.abs(s.calib.offsets[role][0] - batch.offsets[role][0]).max() < 1e-6, role
    sc.offsets = "exact"
    assert s.calib.mode == "exact"
    assert STATE.driver is d
    bpy.ops.avatargo.session_stop()


def test_button_steps_give_batch_calibration_at_their_times(addon, cmu_log_path):
    """T-pose and Capture from the panel's buttons at chosen moments == batch --tpose-at/--capture-at."""
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.sources import VirtualClock

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["unreal"])
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path, sc.offsets = "REPLAY", cmu_log_path, "exact"
    assert bpy.ops.avatargo.session() == {"FINISHED"}
    d = STATE.driver
    clock = VirtualClock()
    d.session.source.use_clock(clock)
    s = d.session
    s.presses.clear()
    s.on_press = lambda t: None  # the log's own presses are not used here: only the buttons
    marks = {}
    while s.now() < 9.0:
        clock.advance(1.0 / 90.0)
        d.tick()
        if "tpose" not in marks and s.now() >= 2.0:
            assert bpy.ops.avatargo.tpose(countdown=False) == {"FINISHED"}
            marks["tpose"] = s.now()
        if "capture" not in marks and s.phase == "walk_in" and s.now() >= 6.0:
            assert bpy.ops.avatargo.capture() == {"FINISHED"}
            marks["capture"] = s.now()
    assert s.phase == "ready", s.message
    batch = calibrate(read_log(cmu_log_path), s.rig, s.tpose, t_tpose=marks["tpose"], t_capture=marks["capture"])
    for role in DEVICE_ROLES:
        assert np.abs(s.calib.offsets[role][0] - batch.offsets[role][0]).max() < 1e-6, role
    assert abs(s.calib.scale - batch.scale) < 1e-9
    assert bpy.ops.avatargo.session_stop() == {"FINISHED"}


class _Stub:
    """A recording stand-in for ``UILayout``: every call is kept; ``prop`` checks the property exists."""

    def __init__(self, log):
        self._log = log

    def __getattr__(self, name):
        def call(*args, **kw):
            self._log.append((name, args, kw))
            if name in ("prop", "prop_search"):
                data, prop = args[0], args[1]
                assert prop in data.bl_rna.properties, f"{type(data).__name__} has no property {prop}"
            if name == "operator":
                idname = args[0]
                mod, op = idname.split(".")
                assert hasattr(getattr(bpy.ops, mod), op), idname
            return _Stub(self._log)
        return call

    def __setattr__(self, name, value):
        if name == "_log":
            object.__setattr__(self, name, value)


def _draw_all(context) -> list[str]:
    from avatargo_addon.blender import ui

    texts = []
    for panel in ui.PANELS:
        log = []
        fake = type("P", (), {"layout": _Stub(log)})()
        panel.draw(fake, context)
        texts += [kw.get("text", "") for name, _, kw in log if name == "label"]
    return texts


def test_every_panel_state_draws(addon, cmu_log_path, tmp_path):
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.sources import VirtualClock

    bpy.ops.wm.read_homefile(use_empty=True)
    ctx = bpy.context
    texts = _draw_all(ctx)  # nothing selected
    assert any("Import or select an avatar" in t for t in texts)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = ctx.active_object
    assert any("Every required role is mapped" in t for t in _draw_all(ctx))
    arm.avatargo_roles[0].bone = ""  # hips missing: flagged
    assert any(t.startswith("Missing: hips") for t in _draw_all(ctx))
    bpy.ops.avatargo.map_bones()
    sc = ctx.scene.avatargo
    sc.source = "REPLAY"
    _draw_all(ctx)
    sc.replay_path = cmu_log_path
    bpy.ops.avatargo.session()
    d = STATE.driver
    s = d.session
    clock = VirtualClock()
    s.source.use_clock(clock)
    seen = set()
    recorded = False
    while not s.source.finished:
        clock.advance(1.0 / 90.0)
        d.tick()
        if s.phase not in seen or (s.phase == "ready" and not recorded):
            seen.add(s.phase)
            texts = _draw_all(ctx)
            if s.phase == "walk_in":
                assert any("from its place in the avatar" in t for t in texts) or not s.distances
            if s.phase == "ready" and not recorded:
                assert any(t.startswith("Tick ") for t in texts)
                sc.record_dir = str(tmp_path)
                assert bpy.ops.avatargo.record() == {"FINISHED"}
                assert " samples to " in " ".join(_draw_all(ctx))
                recorded = True
    assert seen == {"devices", "walk_in", "ready"}
    # the device empties, labelled with their roles once the T-pose has named them
    labels = sorted(o["avatargo_role"] for o in bpy.data.collections["AvatarGo Live Devices"].objects)
    empties = bpy.data.collections["AvatarGo Live Devices"].objects
    assert labels == sorted(DEVICE_ROLES) and all(o.show_name for o in empties)
    sc.overlay = True
    assert arm.show_in_front
    sc.overlay = False
    assert not arm.show_in_front
    # lost tracking: the device shows it and the last pose is held
    s.rings.v[0, (s.rings.count[0] - 1) % 512] = False
    s.source.status = "SteamVR stopped answering"
    texts = _draw_all(ctx)
    assert any("lost (holding)" in t for t in texts) and "SteamVR stopped answering" in " ".join(texts)
    assert bpy.ops.avatargo.record() == {"FINISHED"}  # stop recording: the take is baked
    assert d.takes and arm.animation_data is not None
    assert any(t.startswith("Takes: ") for t in _draw_all(ctx))
    bpy.ops.avatargo.session_stop()
    STATE.message = "SteamVR is not running: start SteamVR, then press Connect"
    assert STATE.message in " ".join(_draw_all(ctx))
    STATE.message = ""


def _drive(ticks, record_at=None):
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.sources import VirtualClock

    assert bpy.ops.avatargo.session() == {"FINISHED"}
    d = STATE.driver
    clock = VirtualClock()
    d.session.source.use_clock(clock)
    for k in range(ticks):
        clock.advance(1.0 / 90.0)
        d.tick()
        if k == record_at:
            assert bpy.ops.avatargo.record() == {"FINISHED"}
    return d


def _calibrated_replay(cmu_log_path):
    """A replay session on the Mixamo-named rig, driven until the log's presses have calibrated it."""
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path = "REPLAY", cmu_log_path
    d = _drive(700)
    assert d.session.phase == "ready"
    return d, sc


def test_a_capture_with_a_device_lost_is_refused_in_the_panel(addon, cmu_log_path, tmp_path):
    """The live capture with a foot tracker lost (no samples for seconds): the offsets are batch's
    refusal, said in the panel, and the session stays in the walk-in, ready to capture again."""
    from helpers import device_lost

    from avatargo_addon.core.synth import T_PRESS2

    path = str(tmp_path / "lost.csv")
    dev = device_lost(cmu_log_path, path, T_PRESS2 - 1.5, T_PRESS2 + 0.5)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path = "REPLAY", path
    d = _drive(700)
    s = d.session
    assert s.phase == "walk_in" and s.calib is None, s.phase
    assert f"foot device {dev} (no valid sample " in s.message and "not tracked at the capture" in s.message, s.message
    assert "capture again" in s.message
    # a sentence this long is cut at the sidebar's width as one label: it is drawn as several
    from avatargo_addon.blender import ui

    lines = [t for t in _draw_all(bpy.context) if t and t in s.message]
    width = int((ui.SIDEBAR_PX - 40) / ui.CHAR_PX)
    assert len(lines) >= 3 and max(map(len, lines)) <= width and s.message in " ".join(lines), lines
    bpy.ops.avatargo.session_stop()


def test_stop_restores_the_pose_and_keeps_the_take_as_the_action(addon, cmu_log_path, tmp_path):
    from avatargo_addon.blender.runtime import STATE

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["default"])
    arm = bpy.context.active_object
    before = _heads(arm)
    m_before = np.array(arm.matrix_world)
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path, sc.record_dir = "REPLAY", cmu_log_path, str(tmp_path)
    fps = bpy.context.scene.render.fps
    old = bpy.data.actions.new("users own")  # the user's earlier animation
    arm.animation_data_create().action = old
    # a session without a take: the pose, the object and the action are put back as they were
    d = _drive(900)
    assert d.session.phase == "ready" and np.abs(_heads(arm) - before).max() > 0.05  # it was driven
    assert bpy.ops.avatargo.session_stop() == {"FINISHED"} and STATE.driver is None
    assert np.abs(_heads(arm) - before).max() < 1e-5
    assert np.allclose(np.array(arm.matrix_world), m_before) and arm.animation_data.action == old
    # a session with a take: the take becomes the action, the earlier one a (muted) NLA track
    d = _drive(900, record_at=20)
    assert bpy.ops.avatargo.record() == {"FINISHED"}  # stop recording: baked
    bpy.ops.avatargo.session_stop()
    take = arm.animation_data.action
    assert take is not None and take.name.startswith("AvatarGo take 1")
    assert [t.strips[0].action.name for t in arm.animation_data.nla_tracks] == ["users own"]
    assert all(t.mute for t in arm.animation_data.nla_tracks)
    assert bpy.context.scene.render.fps == fps  # never changed
    assert take.frame_range[1] - take.frame_range[0] > fps * 3  # seconds of motion, at the scene's fps
    assert not np.allclose(np.array(arm.matrix_world), m_before)  # scaled to the user: the take needs it
    bpy.context.scene.frame_set(int(take.frame_range[0]) + 60)
    assert np.abs(_heads(arm) - before).max() > 0.05  # and it plays


def test_steamvr_without_a_runtime_gives_a_plain_message(addon, tmp_path):
    from avatargo_addon.core.errors import SourceError
    from avatargo_addon.core.sources import SteamVRSource

    with pytest.raises(SourceError, match="SteamVR is not installed"):
        SteamVRSource()  # the real openvr package, no SteamVR here
    r = run_cli("live", RIGS["mixamo"], "--ticks", "5")
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().startswith("avatargo: error: SteamVR is not installed") and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_live_fast_prints_statistics_and_records_a_log_that_retargets(cmu_log_path, tmp_path):
    rec = tmp_path / "take.csv"
    r = run_cli("live", RIGS["mixamo"], "--replay", cmu_log_path, "--fast", "--record", str(rec))
    assert r.returncode == 0, r.stderr
    assert "ticks (" in r.stdout and "tick median" in r.stdout and "calibrated: scale" in r.stdout
    assert "Blender's evaluation of the pose after the capture: the solve's end effectors within 0.0" in r.stdout
    assert "warning:" not in r.stdout, r.stdout  # a clean log on a clean rig: nothing to warn of
    assert "baked as 'AvatarGo take 1" in r.stdout
    log = read_log(str(rec), require_full_set=True)
    src = read_log(cmu_log_path)
    assert log.rows == src.rows  # every sample, in order
    assert (tmp_path / "take.calibration.json").is_file()  # the session's calibration beside the take
    for dev in src.devices:
        assert np.array_equal(log.devices[dev].p, src.devices[dev].p) and np.array_equal(
            log.devices[dev].t, src.devices[dev].t
        )
    out = tmp_path / "take.blend"
    r2 = run_cli("retarget", RIGS["mixamo"], str(rec), "-o", str(out))
    assert r2.returncode == 0, r2.stderr
    assert out.is_file()
    # the same calibration: the recording names its moments, and batch takes them
    rep = tmp_path / "take.json"
    assert run_cli("retarget", RIGS["mixamo"], str(rec), "-o", str(tmp_path / "t2.blend"), "--report", str(rep),
                   "-q").returncode == 0
    got = json.loads(rep.read_text())["calibration"]
    live = json.loads((tmp_path / "take.calibration.json").read_text())
    assert got["roles"] == live["roles"] and abs(got["scale"] - live["scale"]) < 1e-9
    assert abs(got["t_tpose"] - live["t_tpose"]) < 1e-9 and abs(got["t_capture"] - live["t_capture"]) < 1e-9
    r3 = run_cli("live", RIGS["mixamo"], "--replay", cmu_log_path, "--fast", "--record", str(rec))
    assert r3.returncode == 2 and "exists already" in r3.stderr  # an earlier take is never overwritten


def test_a_killed_recording_leaves_a_readable_log_that_retargets(cmu_log_path, tmp_path):
    rec = tmp_path / "killed.csv"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "avatargo_addon",
            "live",
            RIGS["mixamo"],
            "--replay",
            cmu_log_path,
            "--record",
            str(rec),
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.time() + 120
        # kill it hard once it has been driving for a while (the capture is at about 5.5 s of the log)
        while time.time() < deadline:
            if rec.exists() and rec.stat().st_size > 600_000:
                break
            time.sleep(0.2)
        assert p.poll() is None, p.communicate()
        os.kill(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    # a cut-off last line, as a power cut mid-write would leave
    with open(rec, "a") as fh:
        fh.write("7.4,LHR-0,tracker,,0.1,0.2")
    log = read_log(str(rec), require_full_set=True)
    assert log.meta.get("cut_last_line") and log.t1 - log.t0 > 6.0
    out = tmp_path / "killed.blend"
    r = run_cli("retarget", RIGS["mixamo"], str(rec), "-o", str(out), "--report", str(tmp_path / "rep.json"))
    assert r.returncode == 0, r.stderr
    import json

    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["frames"] > 150 and rep["residual_cm"]["left_wrist"]["mean"] < 3.0


def test_steamvr_source_on_fake_hardware_keys_devices_by_serial(addon, cmu_log_path):
    """SteamVRSource's real code path on a stand-in IVRSystem fed from the log: the walk-in gives
    batch's calibration, the pose follows batch per frame, a tracker that power-cycles and comes
    back under another index keeps its role, and lost tracking holds the last pose."""
    from fake_openvr import LogBackedVRSystem

    from avatargo_addon.blender import rigio
    from avatargo_addon.core.batch import sample_devices, sample_triggers
    from avatargo_addon.core.grip import FingerOptions
    from avatargo_addon.core.live import Session
    from avatargo_addon.core.skeleton import compute_tpose
    from avatargo_addon.core.solve import prepare, solve
    from avatargo_addon.core.sources import SteamVRSource, VirtualClock

    log = read_log(cmu_log_path)
    t0 = log.t0
    clock = VirtualClock(t0)
    hw = LogBackedVRSystem(log, clock)
    src = SteamVRSource(system=hw, clock=clock)
    src._start = 0.0  # source time = log time, so batch can be asked about the same moments
    bpy.ops.wm.read_homefile(use_empty=True)
    arm = rigio.import_rig(RIGS["mixamo"])
    rig = rigio.rig_from_object(arm)
    rig.map()
    tpose = compute_tpose(rig)
    s = Session(rig, tpose, src)
    batch = calibrate(log, rig, tpose)
    foot, hand = batch.roles["left_foot"], batch.roles["right_hand"]
    times, poses, held, targets = [], [], [], []
    cycled = False
    while clock.t < log.t1 - 0.05:
        clock.advance(1.0 / 90.0)
        if s.phase == "ready" and not cycled and clock.t > s.calib.t_capture + 1.0:
            hw.power_cycle(foot, new_index=11)  # a tracker that reconnects under a new index
            cycled = True
        solved = s.stats.solved
        left = batch.roles["left_hand"]
        if cycled and 9.5 <= clock.t < 10.5:
            hw.offline.add(left)  # switched off for a second: the rest of the body goes on
        else:
            hw.offline.discard(left)
        if cycled and 8.0 <= clock.t < 8.3:
            _tick_with_lost(s, hw, hand)
        else:
            s.tick()
        if s.stats.solved > solved:
            times.append(s.t_solved)
            poses.append(s.last_pose.pos[0])
            targets.append(s.last_pose.targets[0])
            held.append(s.held.copy())
    assert cycled and len(src.devices) == 6  # the power-cycled tracker is the same device, not a seventh
    assert s.calib.roles == batch.roles
    assert s.calib.roles["left_foot"] == foot and src.devices[[d.serial for d in src.devices].index(foot)].index == 11
    for role in DEVICE_ROLES:
        assert np.abs(s.calib.offsets[role][0] - batch.offsets[role][0]).max() < 2e-3, (
            role
        )  # polled, not logged, samples
    times = np.array(times)
    held = np.array(held)
    setup = prepare(rig, tpose, s.calib, FingerOptions())
    P, Q, _ = sample_devices(log, s.calib, times)
    pose = solve(setup, P, Q, sample_triggers(log, s.calib, times))
    err = np.linalg.norm(pose.pos - np.array(poses), axis=-1)[:, setup.keyed] * 1000.0
    tracked = ~held.any(axis=1)
    assert tracked.sum() > 200 and err[tracked].max() < 1.0, err[tracked].max()
    k = DEVICE_ROLES.index("right_hand")
    lost = held[:, k]
    assert 20 <= lost.sum() <= 30  # 0.3 s at 90 Hz
    during = np.array(targets)[lost][:, k]
    assert np.abs(during - during[0]).max() < 1e-9  # the last pose is held while tracking is lost
    assert np.abs(np.array(targets)[~lost][:, k] - during[0]).max() > 0.01  # and it moves otherwise
    # a controller switched off: held (no samples at all), while the avatar keeps following the others
    kl = DEVICE_ROLES.index("left_hand")
    off = held[:, kl] & (times >= 9.5) & (times < 10.5)
    assert off.sum() > 60, off.sum()
    tg = np.array(targets)
    assert np.abs(tg[off][:, kl] - tg[off][0, kl]).max() < 1e-9
    assert np.abs(tg[off][:, k] - tg[off][0, k]).max() > 0.01  # the right hand still moves
    assert not held[times > 10.8, kl].any()  # and the left one is back


def _tick_with_lost(s, hw, serial):
    """One tick while ``serial`` reports an invalid pose (out of range)."""
    real = hw.getDeviceToAbsoluteTrackingPose

    def lost(universe, predicted, buf):
        real(universe, predicted, buf)
        buf[hw.index[serial]].bPoseIsValid = False
        return buf

    hw.getDeviceToAbsoluteTrackingPose = lost
    try:
        s.tick()
    finally:
        hw.getDeviceToAbsoluteTrackingPose = real


def test_loading_a_file_or_disabling_the_addon_ends_the_session(addon, cmu_log_path):
    from avatargo_addon.blender.runtime import STATE

    for end in ("load", "unregister"):
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
        sc = bpy.context.scene.avatargo
        sc.source, sc.replay_path = "REPLAY", cmu_log_path
        assert bpy.ops.avatargo.session() == {"FINISHED"} and STATE.driver is not None
        src = STATE.driver.session.source
        if end == "load":
            bpy.ops.wm.read_homefile(use_empty=True)  # load_pre: the session stops without touching the old file
        else:
            avatargo_addon.unregister()
            avatargo_addon.register()
        assert STATE.driver is None and src.finished is False
        assert STATE.stop_requested


def test_mapping_presets_save_and_load(addon, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["unreal"])
    arm = bpy.context.active_object
    want = {it.role: it.bone for it in arm.avatargo_roles}
    assert want["hips"] == "pelvis" and want["left_hand"] == "hand_l"
    preset = tmp_path / "unreal_names.json"
    assert bpy.ops.avatargo.preset_save(filepath=str(preset)) == {"FINISHED"}
    for it in arm.avatargo_roles:
        it.bone = ""
    assert bpy.ops.avatargo.preset_load(filepath=str(preset)) == {"FINISHED"}
    assert {it.role: it.bone for it in arm.avatargo_roles} == want
    # the same file is a --bone-map for the CLI
    from avatargo_addon.core.files import load_bone_map

    assert load_bone_map(str(preset))["right_foot"] == "foot_r"
    # a preset written by hand with a finger's bones: the table shows the roles, the session gets both
    from avatargo_addon.blender.rigio import mapping_overrides

    data = json.loads(preset.read_text())
    data["bones"]["left_index_1"] = "middle_01_l"
    preset.write_text(json.dumps(data))
    assert bpy.ops.avatargo.preset_load(filepath=str(preset)) == {"FINISHED"}
    assert {it.role: it.bone for it in arm.avatargo_roles} == want
    assert mapping_overrides(arm) == {**{r: b for r, b in want.items() if b}, "left_index_1": "middle_01_l"}
    # a preset for another rig: the bones it names that this rig lacks are reported, not applied
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    other = bpy.context.active_object
    bpy.ops.avatargo.preset_load(filepath=str(preset))
    missing = [it.role for it in other.avatargo_roles if it.required and not it.bone]
    assert "hips" in missing  # flagged in the panel, to be picked by hand
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(RuntimeError, match=r"bad\.json"):
        bpy.ops.avatargo.preset_load(filepath=str(bad))


def test_calibration_saved_and_loaded_by_serial_and_rescaled(addon, cmu_log_path, tmp_path):
    import json

    from avatargo_addon.blender.runtime import STATE

    d, sc = _calibrated_replay(cmu_log_path)
    cal = tmp_path / "cal.json"
    assert bpy.ops.avatargo.calibration_save(filepath=str(cal)) == {"FINISHED"}
    data = json.loads(cal.read_text())
    # one shape for every calibration file: the roles are keyed by device serial
    assert data["roles"] == d.session.calib.roles and all(v.startswith("LHR-") for v in data["roles"].values())
    first = d.session.calib
    bpy.ops.avatargo.session_stop()
    # a new session: load it instead of walking in again
    d = _drive(5)
    assert d.session.phase == "devices"
    assert bpy.ops.avatargo.calibration_load(filepath=str(cal)) == {"FINISHED"}
    assert d.session.phase == "ready"
    for r in DEVICE_ROLES:
        assert np.abs(d.session.calib.offsets[r][0] - first.offsets[r][0]).max() < 1e-9
    # the avatar's scale changed: the offsets move with the joints, scaled about the floor point
    sc.scale = first.scale * 1.1
    assert bpy.ops.avatargo.rescale() == {"FINISHED"}
    assert abs(d.session.calib.scale - first.scale * 1.1) < 1e-6  # the panel keeps floats in single precision
    assert (
        abs(np.array(STATE.driver.arm.matrix_world)[0, 0] / np.array(d.start_matrix)[0, 0] - first.scale * 1.1) < 1e-6
    )
    sc.scale = 0.0
    bpy.ops.avatargo.session_stop()
    # devices that are not here: refused with the serials named
    data["roles"]["head"] = "LHR-NOTHERE"
    cal.write_text(json.dumps(data))
    d = _drive(5)
    with pytest.raises(RuntimeError, match="LHR-NOTHERE"):
        bpy.ops.avatargo.calibration_load(filepath=str(cal))
    bpy.ops.avatargo.session_stop()


def test_every_calibration_file_has_one_shape_and_loads_back(addon, cmu_log_path, tmp_path):
    """The panel's Save Calibration and the file beside a take are written by one writer: the same
    JSON, and each loads back to the session's calibration."""
    import json

    from avatargo_addon.core.files import load_calibration

    d, _ = _calibrated_replay(cmu_log_path)
    take = tmp_path / "take.csv"
    d.start_recording(str(take))
    d.stop_recording(bake_take=False)
    panel = tmp_path / "panel.json"
    assert bpy.ops.avatargo.calibration_save(filepath=str(panel)) == {"FINISHED"}
    beside = tmp_path / "take.calibration.json"
    assert json.loads(panel.read_text()) == json.loads(beside.read_text())
    want = d.session.calib
    for path in (panel, beside):
        got = load_calibration(str(path))
        assert got.roles == want.roles and got.mode == want.mode and abs(got.scale - want.scale) < 1e-12
        for r in DEVICE_ROLES:
            assert np.abs(got.offsets[r][0] - want.offsets[r][0]).max() < 1e-12
            assert np.abs(got.offsets[r][1] - want.offsets[r][1]).max() < 1e-12
    bpy.ops.avatargo.session_stop()


def test_samples_kept_for_a_recording_stay_bounded(cmu_log_path):
    """An hour of devices before anyone presses Record costs at most HISTORY_MAX_S of samples."""
    from avatargo_addon.blender import rigio
    from avatargo_addon.core import live, recorder
    from avatargo_addon.core.skeleton import compute_tpose
    from avatargo_addon.core.sources import ReplaySource, Samples, VirtualClock

    bpy.ops.wm.read_homefile(use_empty=True)
    arm = rigio.import_rig(RIGS["cmu"])
    rig = rigio.rig_from_object(arm)
    rig.map()
    src = ReplaySource(read_log(cmu_log_path), clock=VirtualClock())
    s = live.Session(rig, compute_tpose(rig), src)
    D = len(src.devices)
    one = lambda t: Samples(
        np.full(D, t),
        np.arange(D),
        np.zeros((D, 3)),
        np.tile([1.0, 0, 0, 0], (D, 1)),
        np.ones(D, dtype=bool),
        np.full(D, np.nan),
        np.full(D, np.nan),
    )
    for k in range(36000):  # an hour at 10 Hz
        s.ingest(one(k / 10.0))
        if k == 100:
            s.t_tpose = 9.0  # a walk-in long ago
    span = s.history.batches[-1].t[-1] - s.history.batches[0].t[0]
    assert recorder.HISTORY_MAX_S <= span < recorder.HISTORY_MAX_S + 60.0
    assert len(s.history.batches) < 2 * recorder.HISTORY_MERGE
    assert sum(x.n for x in s.history.batches) <= (recorder.HISTORY_MAX_S + 60.0) * 10 * D


class _Event:
    def __init__(self, type, value="NOTHING"):
        self.type, self.value = type, value


def test_the_modal_operator_ticks_on_timer_events_passes_others_through_and_esc_restores(addon, cmu_log_path):
    """The operator's own modal() on the events Blender sends it (no window here to send them)."""
    import types

    from avatargo_addon.blender.live_ops import AVATARGO_OT_session
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.sources import VirtualClock

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    before = _heads(arm)
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path = "REPLAY", cmu_log_path
    assert bpy.ops.avatargo.session() == {"FINISHED"}
    clock = VirtualClock()
    STATE.driver.session.source.use_clock(clock)
    op = types.SimpleNamespace(_timer=None, _n=0, report=lambda *a: None)
    op._finish = types.MethodType(AVATARGO_OT_session._finish, op)
    modal = lambda ev: AVATARGO_OT_session.modal(op, bpy.context, ev)
    for _ in range(700):
        clock.advance(1.0 / 90.0)
        assert modal(_Event("TIMER")) == {"PASS_THROUGH"}
        assert modal(_Event("MOUSEMOVE")) == {"PASS_THROUGH"}  # the user keeps working
    s = STATE.driver.session
    assert s.phase == "ready" and s.stats.ticks == 700
    assert np.abs(_heads(arm) - before).max() > 0.05
    assert modal(_Event("ESC", "PRESS")) == {"CANCELLED"}  # nothing to keep: no undo step
    assert STATE.driver is None
    assert np.abs(_heads(arm) - before).max() < 1e-5  # the pose is back
    # a tick that fails stops the session with a message instead of raising into Blender
    assert bpy.ops.avatargo.session() == {"FINISHED"}
    STATE.driver.session.tick = lambda: 1 / 0
    assert modal(_Event("TIMER")) in ({"CANCELLED"}, {"FINISHED"})
    assert STATE.driver is None and "ZeroDivisionError" in STATE.message
    STATE.message = ""


def test_the_live_driver_checks_blender_s_evaluation_once_after_the_capture(replay_run):
    d = replay_run["driver"]
    assert d.check is not None and d.check["frames"] == 1
    assert d.check["worst"]["mm"] <= 0.5, d.check


def test_map_bones_and_apply_scale_report_errors_instead_of_raising(addon, cmu_log_path):
    """An operator's error is a report (in Python, bpy.ops raises it as a RuntimeError carrying the
    message), never a Python traceback out of the operator."""
    bpy.ops.wm.read_homefile(use_empty=True)
    data = bpy.data.armatures.new("empty")
    ob = bpy.data.objects.new("Empty rig", data)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.objects.active = ob
    with pytest.raises(RuntimeError) as err:
        bpy.ops.avatargo.map_bones()
    assert "has no bones" in str(err.value) and "Traceback" not in str(err.value)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    sc = bpy.context.scene.avatargo
    sc.source, sc.replay_path = "REPLAY", cmu_log_path
    d = _drive(700)
    assert d.session.phase == "ready"
    d.session.calib.device_poses.clear()  # a calibration that cannot be rescaled
    sc.scale = 1.3
    with pytest.raises(RuntimeError) as err:
        bpy.ops.avatargo.rescale()
    assert "cannot be rescaled" in str(err.value) and "Traceback" not in str(err.value)
    sc.scale = 0.0
    bpy.ops.avatargo.session_stop()


def test_retarget_log_on_a_constrained_armature_in_the_scene_mutes_and_reports(addon, cmu_log_path, capfd):
    """The panel's Retarget Log on the user's own armature: the constraint that would override the
    pose is muted, the rig's own action kept in a muted NLA track, and both are said in the UI."""
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    arm.animation_data_create()
    arm.animation_data.action = bpy.data.actions.new("the user's own")
    c = arm.pose.bones["mixamorig:RightHand"].constraints.new("COPY_ROTATION")
    c.target = arm
    assert bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False) == {"FINISHED"}
    assert c.mute and arm.animation_data.action.name.startswith("AvatarGo")
    assert any(s.action.name == "the user's own" for t in arm.animation_data.nla_tracks for s in t.strips)
    out = capfd.readouterr()
    text = out.out + out.err
    assert "muted 1 constraint that" in text and "kept its action" in text, text[-2000:]


def _as_it_stands(arm) -> tuple:
    """What the user has on the armature: its action, NLA tracks, object scale and bones' rest."""
    bones = arm.data.bones
    rest = np.empty(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("matrix_local", rest)
    ad = arm.animation_data
    return (ad.action.name if ad and ad.action else None, [t.name for t in ad.nla_tracks] if ad else [],
            tuple(round(x, 6) for x in arm.scale), rest)


def test_the_panels_retarget_solves_beside_blender_and_bakes_on_its_thread(addon, cmu_log_path):
    """*Retarget Log* reads and solves the log on a worker thread (Blender's thread stays free, here
    evaluating frames meanwhile) and bakes on Blender's: Blender's evaluation agrees with the solve.
    An armature deleted, or one whose bones change, while its log is solved is baked onto not at all."""
    from avatargo_addon.blender import retarget
    from avatargo_addon.core.batch import Options
    from avatargo_addon.core.errors import AvatarGoError

    def job(arm):
        return retarget.Job(arm, cmu_log_path, Options(quiet=True, own_scene=False, fingers=False)).start()

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    j = job(arm)
    while not j.done():
        bpy.context.scene.frame_set(1)  # Blender's thread is free while the log is solved
    res = j.finish()
    check = res.report["blender_check"]
    assert check["frames"] > 100 and check["worst"]["mm"] <= 0.5, check
    assert arm.animation_data.action.name == "AvatarGo cmu_01_01.csv"
    assert arm.animation_data.action.frame_range[0] == 1 == res.report["first_frame"]
    # a scene that starts at frame 1001 (a film's convention) gets the take from there, as live takes
    bpy.context.scene.frame_start = 1001
    res = job(arm).wait().finish()
    check = res.report["blender_check"]
    assert arm.animation_data.action.frame_range[0] == 1001 == res.report["first_frame"]
    assert check["worst"]["mm"] <= 0.5 and check["worst"]["frame"] >= 1001, check
    arm.animation_data.action = None
    j = job(arm)
    arm.data.bones[0].name = "renamed while solving"
    with pytest.raises(AvatarGoError, match="its bones changed while the log was solved; nothing was baked"):
        j.wait().finish()
    assert arm.animation_data.action is None
    with pytest.raises(AvatarGoError, match="the panel's bone table names bone 'mixamorig:Hips' for role 'hips', "
                                            "but the rig has no such bone"):
        job(arm).wait().finish()  # the table still names the bone as it was
    arm.data.bones[0].name = "mixamorig:Hips"
    j = job(arm)
    arm.location.x += 0.5
    with pytest.raises(AvatarGoError, match="it was moved, turned or scaled while the log was solved"):
        j.wait().finish()
    assert arm.animation_data.action is None
    j = job(arm)
    bpy.data.objects.remove(arm)
    with pytest.raises(AvatarGoError, match="the armature was deleted or renamed while the log was solved"):
        j.wait().finish()


def test_the_retarget_operators_modal_steps_bake_cancel_and_give_way_to_a_file_load(addon, cmu_log_path):
    """The operator's modal steps as Blender calls them in a window (a headless Blender has none, so
    its methods run on a stand-in): timer events wait for the worker, then bake and report; Esc
    ends it with nothing changed; a file loaded meanwhile (the load handler) ends it too."""
    from types import SimpleNamespace

    from avatargo_addon.blender import operators, registration, retarget
    from avatargo_addon.blender.runtime import STATE
    from avatargo_addon.core.batch import Options

    cls = operators.AVATARGO_OT_retarget_log

    class Op:  # the operator's own methods (Blender makes an operator only when it runs one)
        _timer = None
        _say = staticmethod(cls._say)
        _end, _finish, modal = cls._end, cls._finish, cls.modal

        def __init__(self, arm):
            self.reports: list[tuple[str, str]] = []
            self._job = STATE.retarget_job = retarget.Job(
                arm, cmu_log_path, Options(quiet=True, own_scene=False, fingers=False)).start()

        def report(self, kind, msg):
            self.reports.append((next(iter(kind)), msg))

    timer, esc = SimpleNamespace(type="TIMER", value="NOTHING"), SimpleNamespace(type="ESC", value="PRESS")
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    op = Op(arm)
    assert not cls.poll(bpy.context)  # one at a time: the button is greyed out meanwhile
    while (r := op.modal(bpy.context, timer)) == {"PASS_THROUGH"}:
        time.sleep(0.05)
    assert r == {"FINISHED"} and STATE.retarget_job is None, op.reports
    assert op.reports[0][0] == "INFO" and op.reports[0][1].startswith("Baked "), op.reports
    assert arm.animation_data.action.name == "AvatarGo cmu_01_01.csv"
    arm.animation_data.action = None
    op = Op(arm)
    assert op.modal(bpy.context, esc) == {"CANCELLED"} and STATE.retarget_job is None
    assert op.reports == [("WARNING", "Retarget of cmu_01_01.csv cancelled; nothing was changed")]
    op._job.wait()
    assert arm.animation_data.action is None and cls.poll(bpy.context)
    op = Op(arm)
    registration._on_load_pre()  # another file is loaded
    assert op.modal(bpy.context, timer) == {"CANCELLED"}
    op._job.wait()
    assert arm.animation_data.action is None


def test_retarget_and_live_from_pose_mode_and_edit_mode(addon, cmu_log_path):
    """Animators work in Pose Mode and rigs are fixed in Edit Mode. The panel's Retarget Log on a
    rig whose scale is applied ended in a traceback in either (Blender applies a scale only in
    Object Mode), and from Edit Mode Blender's check of the bake was metres off (it evaluates no
    pose there). Now both bake, the user's mode comes back, a bone moved in Edit Mode is the rig
    retargeted, and Blender agrees with the solve. A live session leaves Edit Mode and says so."""
    from avatargo_addon.blender import retarget
    from avatargo_addon.blender.live import Driver, open_source
    from avatargo_addon.core.batch import Options

    def scaled_rig(mode):
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
        arm = bpy.context.active_object
        arm.scale = (1.0, 1.0, 1.3)
        bpy.ops.object.mode_set(mode=mode)
        return arm

    arm = scaled_rig("POSE")
    assert bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False) == {"FINISHED"}
    assert arm.mode == "POSE" and arm.animation_data.action.name.startswith("AvatarGo")
    arm = scaled_rig("EDIT")
    forearm = arm.data.edit_bones["mixamorig:LeftForeArm"]
    for b in [forearm, *forearm.children_recursive]:  # a longer upper arm, edited and not yet left
        b.head.x += 0.05
        b.tail.x += 0.05
    res = retarget.Job(arm, cmu_log_path, Options(quiet=True, own_scene=False, fingers=False)).start().wait().finish()
    assert arm.mode == "EDIT", arm.mode
    k = res.rig.names.index("mixamorig:LeftForeArm")
    assert res.rig.rest_local[k, 0, 3] == pytest.approx(arm.data.bones[k].head_local.x, abs=1e-6)
    assert res.rig.rest_local[k, 0, 3] > 0.35  # the edit (0.31 m before it)
    check = res.report["blender_check"]
    assert check["worst"]["mm"] <= 0.5, check
    arm = scaled_rig("EDIT")
    source = open_source(cmu_log_path)
    d = Driver(arm, source)
    try:
        assert arm.mode == "OBJECT"
        assert "mh_mixamo: left Edit Mode (Blender shows no pose in it); the edits are kept" in d.session.notes
    finally:
        d.stop()


def test_a_linked_character_is_refused_and_its_library_override_is_baked_and_saved(addon, cmu_log_path, tmp_path):
    """A studio links its characters from a library file. Baking onto a linked armature "worked" and
    was gone on reopening the file (linked data is not saved); now it is refused, naming the file
    and the fix, and so is an override whose uneven scale would have to be applied to the linked
    bones. A library override is baked, Blender agrees with the solve, and the take is there after
    saving and reopening."""
    from avatargo_addon.blender.live import Driver, open_source
    from avatargo_addon.core.errors import AvatarGoError

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    coll = bpy.data.collections.new("Character")
    bpy.context.scene.collection.children.link(coll)
    for o in list(bpy.context.scene.collection.objects):
        bpy.context.scene.collection.objects.unlink(o)
        coll.objects.link(o)
    library = str(tmp_path / "characters.blend")
    bpy.ops.wm.save_as_mainfile(filepath=library)

    def linked():
        bpy.ops.wm.read_homefile(use_empty=True)
        with bpy.data.libraries.load(library, link=True) as (_, dst):
            dst.collections = ["Character"]
        inst = bpy.data.objects.new("Character", None)
        inst.instance_type, inst.instance_collection = "COLLECTION", dst.collections[0]
        bpy.context.scene.collection.objects.link(inst)
        return dst.collections[0], inst

    coll, inst = linked()
    arm = next(o for o in coll.objects if o.type == "ARMATURE")
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    with pytest.raises(RuntimeError, match=re.escape("mh_mixamo is linked from characters.blend: nothing baked or "
                                                     "recorded on it would be saved; make it a library override")):
        bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False)
    assert arm.animation_data is None
    source = open_source(cmu_log_path)
    try:
        with pytest.raises(AvatarGoError, match=re.escape("is linked from characters.blend")):
            Driver(arm, source)
    finally:
        source.close()

    coll, inst = linked()
    over = coll.override_hierarchy_create(bpy.context.scene, bpy.context.view_layer, reference=inst)
    bpy.data.objects.remove(inst)
    arm = next(o for o in over.objects if o.type == "ARMATURE")
    bpy.context.view_layer.objects.active = arm
    arm.scale = (1.0, 1.0, 1.3)
    with pytest.raises(RuntimeError, match=re.escape("its object scale (1.0, 1.0, 1.3) must be applied to its bones, "
                                                     "which are linked from characters.blend")):
        bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False)
    arm.scale = (1.0, 1.0, 1.0)
    assert bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False) == {"FINISHED"}
    hand = "mixamorig:LeftHand"
    bpy.context.scene.frame_set(200)
    before = np.array(arm.matrix_world @ arm.pose.bones[hand].head)
    shot = str(tmp_path / "shot.blend")
    bpy.ops.wm.save_as_mainfile(filepath=shot)
    bpy.ops.wm.open_mainfile(filepath=shot)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library is not None)
    assert arm.animation_data.action.name == "AvatarGo cmu_01_01.csv"
    bpy.context.scene.frame_set(200)
    after = np.array(arm.matrix_world @ arm.pose.bones[hand].head)
    assert np.linalg.norm(after - before) < 1e-6  # the take, as baked
    rest = np.array(arm.matrix_world @ arm.data.bones[hand].head_local)
    assert np.linalg.norm(before - rest) > 0.1  # and not the rest pose


def test_retarget_log_uses_the_bones_picked_in_the_panels_table(addon, cmu_log_path, tmp_path):
    """The panel's role table is where a user picks bones by hand (the live session drives them).
    *Retarget Log* ignored it and mapped the rig afresh; it now bakes the bones picked, and so does
    ``retarget`` on the .blend saved from the panel."""
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    picked = {"spine": "mixamorig:Spine1", "chest": "mixamorig:Spine2"}
    for it in arm.avatargo_roles:
        it.bone = picked.get(it.role, it.bone)
    saved = str(tmp_path / "picked.blend")
    bpy.ops.wm.save_as_mainfile(filepath=saved, copy=True)
    assert bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False) == {"FINISHED"}
    baked = json.loads(arm["avatargo_mapping"])  # the mapping the bake used
    assert {r: baked[r] for r in picked} == picked, baked
    # the .blend saved from the panel, retargeted headless (as batch's workers do): the same bones
    rep = tmp_path / "r.json"
    r = run_cli("retarget", saved, cmu_log_path, "-o", str(tmp_path / "o.bvh"), "--report", str(rep), "-q",
                "--no-fingers")
    assert r.returncode == 0, r.stderr
    bones = json.loads(rep.read_text())["mapping"]["bones"]
    assert {k: bones[k] for k in picked} == picked, bones


def test_retarget_log_refuses_the_armature_a_live_session_drives(addon, cmu_log_path):
    """A bake onto the armature a live session is driving would be overwritten by the next tick and
    its action taken back on stop: refused with one line, the session untouched."""
    from avatargo_addon.blender.live import Driver, open_source
    from avatargo_addon.blender.runtime import STATE, stop_session

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    STATE.driver = Driver(arm, open_source(cmu_log_path))
    try:
        with pytest.raises(RuntimeError, match="mh_mixamo: a live session drives it; stop the session, then "
                                               "retarget the log"):
            bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False)
        assert STATE.driver is not None and STATE.driver.alive
    finally:
        stop_session()
    assert arm.animation_data is None or arm.animation_data.action is None


@pytest.mark.parametrize("how", ["scaled by a script", "evenly scaled by a script", "hidden", "hidden in viewports",
                                 "unselectable", "in a hidden collection", "in an excluded collection"])
def test_retarget_onto_an_armature_as_a_scene_holds_it(addon, cmu_log_path, how):
    """The armature as users' scenes and scripts leave it. A scale set by a script just before
    (Blender's matrix_world still stale) was taken for no scale: the bake was 0.4-1.2 m off what
    Blender showed. A hidden or unselectable armature kept its uneven scale (Blender's Apply Scale
    skips such objects without a word) and was baked sheared. Now each is baked and Blender agrees
    with the solve, its flags and collections as they were; one in an excluded collection (Blender
    evaluates no pose for it) is refused with one line, unchanged."""
    from avatargo_addon.blender import retarget
    from avatargo_addon.core.batch import Options
    from avatargo_addon.core.errors import RigError

    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    arm.scale = (1.3, 1.3, 1.3) if how == "evenly scaled by a script" else (1.0, 1.0, 1.3)
    if how == "hidden":
        arm.hide_set(True)
    elif how == "hidden in viewports":
        arm.hide_viewport = True
    elif how == "unselectable":
        arm.hide_select = True
    elif how.endswith("collection"):
        coll = bpy.data.collections.new("Characters")
        bpy.context.scene.collection.children.link(coll)
        bpy.context.scene.collection.objects.unlink(arm)
        coll.objects.link(arm)
        layer = bpy.context.view_layer.layer_collection.children["Characters"]
        if how == "in an excluded collection":
            layer.exclude = True
        else:
            layer.hide_viewport = True
    flags = (arm.hide_viewport, arm.hide_select, [c.name for c in arm.users_collection])
    opts = Options(quiet=True, own_scene=False, fingers=False)
    if how == "in an excluded collection":
        with pytest.raises(RigError, match=re.escape("mh_mixamo is not in the view layer (its collection is "
                                                     "excluded): Blender evaluates no pose for it")):
            retarget.run(None, cmu_log_path, None, opts, armature=arm)
        assert tuple(arm.scale) == pytest.approx((1.0, 1.0, 1.3)) and arm.animation_data is None
        return
    res = retarget.run(None, cmu_log_path, None, opts, armature=arm)
    assert res.report["blender_check"]["worst"]["mm"] <= 0.5, res.report["blender_check"]
    s = np.array(arm.scale)
    kept = 1.3 if how == "evenly scaled by a script" else 1.0  # an even scale is kept, an uneven one applied
    assert np.ptp(s) < 1e-6 and s[0] == pytest.approx(kept * res.report["scale"], rel=1e-6)  # times eye height's
    assert (arm.hide_viewport, arm.hide_select, [c.name for c in arm.users_collection]) == flags
    assert arm.hide_get() == (how == "hidden")


def test_a_bug_in_an_operator_is_one_report_not_a_traceback(addon, cmu_log_path, monkeypatch, capfd):
    """Blender shows an operator's uncaught exception as a traceback popup. A bug (not bad input) is
    one report naming it, with the traceback on the console for the bug report."""
    from avatargo_addon.blender import retarget

    def broken(self):
        raise TypeError("a bug")

    monkeypatch.setattr(retarget.Job, "finish", broken)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    with pytest.raises(RuntimeError) as err:
        bpy.ops.avatargo.retarget_log(filepath=cmu_log_path, fingers=False)
    assert str(err.value).strip() == ("Error: AvatarGo internal error: TypeError: a bug (the traceback is on the "
                                      "console; please report it)"), str(err.value)
    assert "Traceback" in capfd.readouterr().err


def test_a_log_or_a_rig_that_fails_leaves_the_users_armature_as_it_was(addon, cmu_log_path, tmp_path):
    """The panel's Retarget Log with a log that fails calibration (centimetres), and the live
    session on a rig that does not map, on an animated armature whose scale must be applied: both
    refuse, and the armature keeps its action (not set aside), its scale (not applied) and its
    bones. Before, the refusal came after the action had gone to a muted NLA track and the scale
    had been applied."""
    from avatargo_addon.blender import rigio
    from avatargo_addon.blender.live import Driver, open_source
    from avatargo_addon.core.errors import AvatarGoError
    from avatargo_addon.core.logio import write_log

    log = read_log(cmu_log_path)
    for d in log.devices.values():
        d.p = d.p * 100.0
    cm = tmp_path / "centimetres.csv"
    write_log(cm, log)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.avatargo.import_avatar(filepath=RIGS["mixamo"])
    arm = bpy.context.active_object
    arm.animation_data_create()
    arm.animation_data.action = bpy.data.actions.new("the user's own")
    arm.scale = (1.0, 1.0, 1.3)
    before = _as_it_stands(arm)
    objects = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="look like centimetres"):
        bpy.ops.avatargo.retarget_log(filepath=str(cm), fingers=False)
    after = _as_it_stands(arm)
    assert after[:3] == before[:3] and np.array_equal(after[3], before[3]), (before[:3], after[:3])
    assert len(bpy.data.objects) == objects  # the twin the rig was read from is gone
    # a skeleton that is not a humanoid's, scaled unevenly: the live session refuses it
    bpy.ops.wm.read_homefile(use_empty=True)
    arm = rigio.import_rig(NON_HUMANOID[1])
    arm.scale = (1.0, 1.0, 1.3)
    before = _as_it_stands(arm)
    source = open_source(cmu_log_path)
    try:
        with pytest.raises(AvatarGoError, match="humanoid"):
            Driver(arm, source)
    finally:
        source.close()
    after = _as_it_stands(arm)
    assert after[:3] == before[:3] and np.array_equal(after[3], before[3]), (before[:3], after[:3])
