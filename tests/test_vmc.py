"""The VMC protocol: Unity's frame converted by hand-computed poses, a real python-osc client over
loopback driving the avatar as batch does, faults a network makes, and the avatar sent back out."""
import math
import os
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import RIGS, ROOT, run_cli
from pythonosc import osc_bundle_builder, osc_message_builder

from avatargo_addon.core import rotations as rq
from avatargo_addon.core.errors import SourceError
from avatargo_addon.core.vmc import VMCSource, unity_to_vr, vr_to_unity

SENDER = os.path.join(ROOT, "tests", "vmc_sender.py")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def msg(address, *args) -> bytes:
    m = osc_message_builder.OscMessageBuilder(address=address)
    for a in args:
        m.add_arg(a)
    return m.build().dgram


def bundle(*messages) -> bytes:
    b = osc_bundle_builder.OscBundleBuilder(osc_bundle_builder.IMMEDIATELY)
    for address, *args in messages:
        m = osc_message_builder.OscMessageBuilder(address=address)
        for a in args:
            m.add_arg(a)
        b.add_content(m.build())
    return b.build().dgram


def test_unity_poses_convert_to_steamvr_by_hand():
    # Unity: 1 m right, 2 m up, 3 m forward (+Z), turned 90 deg about +Y (left-handed: forward -> right)
    s = math.sqrt(0.5)
    p, q = unity_to_vr(np.array([1.0, 2.0, 3.0]), np.array([0.0, s, 0.0, s]))
    assert np.allclose(p, [1.0, 2.0, -3.0])  # SteamVR: forward is -Z
    # SteamVR's forward (-Z) must turn to its right (+X): a -90 deg turn about +Y
    assert np.allclose(rq.qrot(q, np.array([0.0, 0.0, -1.0])), [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(q, [s, 0.0, -s, 0.0])
    # a pitch up by 30 deg in Unity (about +X, left-handed: forward +Z tilts to +Y) stays a pitch up
    c30, s30 = math.cos(math.radians(15)), math.sin(math.radians(15))
    _, q = unity_to_vr(np.zeros(3), np.array([-s30, 0.0, 0.0, c30]))
    f = rq.qrot(q, np.array([0.0, 0.0, -1.0]))
    assert np.allclose(f, [0.0, math.sin(math.radians(30)), -math.cos(math.radians(30))], atol=1e-12)
    # and back
    p2, q2 = vr_to_unity(*unity_to_vr(np.array([0.3, -1.0, 2.0]), np.array([0.1, 0.2, 0.3, 0.9])))
    assert np.allclose(p2, [0.3, -1.0, 2.0]) and np.allclose(q2, [0.1, 0.2, 0.3, 0.9])


def _poll_until(src, n, timeout=2.0):
    got, end = [], time.time() + timeout
    while time.time() < end and sum(s.n for s in got) < n:
        time.sleep(0.01)
        s = src.poll()
        if s is not None:
            got.append(s)
    return got


def test_the_source_reads_devices_prefers_raw_poses_and_ignores_what_it_does_not_know():
    port = free_port()
    src = VMCSource(port)
    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        to = ("127.0.0.1", port)
        out.sendto(bundle(("/VMC/Ext/T", 10.0), ("/VMC/Ext/OK", 1),
                          ("/VMC/Ext/Tra/Pos", "LHR-1", 0.9, 0.9, 0.9, 0.0, 0.0, 0.0, 1.0),
                          ("/VMC/Ext/Tra/Pos/Local", "LHR-1", 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 7, "more"),
                          ("/VMC/Ext/Hmd/Pos", "HMD-1", 0.0, 1.7, 0.0, 0.0, 0.0, 0.0, 1.0),
                          ("/VMC/Ext/Con", 1, "ClickTrigger", 0, 0, 0, 0.0, 0.0, 0.0),
                          ("/VMC/Ext/Con/Pos", "CTL-R", 0.5, 1.4, 0.0, 0.0, 0.0, 0.0, 1.0),
                          ("/VMC/Ext/Bone/Pos", "Hips", 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)), to)
        out.sendto(b"not osc at all", to)
        out.sendto(msg("/VMC/Ext/Tra/Pos", "LHR-2", 1.0, "x"), to)  # wrong arguments
        out.sendto(msg("/VMC/Ext/Tra/Pos", "LHR-3", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), to)  # zero quaternion
        got = _poll_until(src, 3)
    finally:
        out.close()
        src.close()
    s = got[0]
    assert [d.serial for d in src.devices] == ["LHR-1", "HMD-1", "CTL-R"]
    assert [d.cls for d in src.devices] == ["tracker", "hmd", "controller"]
    assert np.allclose(s.p[s.dev == 0], [1.0, 1.0, -1.0])  # the raw /Local pose, not the scaled one
    assert s.trigger[s.dev == 2][0] == 1.0  # the click, on a controller (either hand before the T-pose)
    assert np.isnan(s.trigger[s.dev == 0]).all()
    assert np.allclose(np.diff(s.t), 0.0)  # one datagram, one moment
    assert src.malformed == 3 and src.unknown == 1 and src.sender_ok == 1
    assert src.raw == {"LHR-1": True}


def test_a_port_in_use_is_one_clear_sentence_and_exit_2(tmp_path):
    port = free_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", port))
        with pytest.raises(SourceError, match=f"UDP port {port} on 127.0.0.1 is already in use"):
            VMCSource(port)
        r = run_cli("live", RIGS["mixamo"], "--vmc", str(port), "--ticks", "5")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith(f"avatargo: error: UDP port {port} on 127.0.0.1 is already")


def _drive(rig_path, log_path, sender_args, seconds_after=1.5, every=9):
    """A Driver on ``rig_path`` fed by the test sender replaying ``log_path`` over loopback in real
    time; every ``every`` solved ticks, Blender's evaluation of every bone (world heads) is kept with
    the source time it was solved for. Returns (driver, source, kept, rig before driving)."""
    import bpy

    from avatargo_addon.blender import rigio
    from avatargo_addon.blender.live import Driver
    from avatargo_addon.core.live import SessionOptions

    port = free_port()
    src = VMCSource(port)
    rigio.reset_scene()
    arm = rigio.import_rig(rig_path)
    rig0 = rigio.rig_from_object(arm)
    driver = Driver(arm, src, SessionOptions(), empties=False, period=1 / 90)
    proc = subprocess.Popen([sys.executable, SENDER, log_path, str(port), "--delay", "0.3", *sender_args])
    kept = []
    solved = 0
    next_t = time.perf_counter()
    try:
        while True:
            next_t += 1 / 90
            time.sleep(max(0.0, next_t - time.perf_counter()))
            changed = driver.tick()
            s = driver.session
            if changed and s.phase == "ready":
                solved += 1
                if solved % every == 0:
                    bpy.context.view_layer.update()
                    mw = np.array(arm.matrix_world)
                    heads = np.array([mw[:3, :3] @ np.array(pb.head) + mw[:3, 3] for pb in arm.pose.bones])
                    kept.append((s.t_solved, heads))
            quiet = src.last_arrival is not None and src.now() - src.last_arrival > seconds_after
            if proc.poll() is not None and quiet:
                break
    finally:
        proc.kill()
        driver.stop(restore=False)
    return driver, src, kept, rig0


def _batch_heads(driver, log, times):
    """Batch retargeting's calibration and pose at ``times``, written onto the same armature the
    ordinary way (one property per bone) and evaluated by Blender: every bone's world head."""
    from test_live import _heads, _set_pose_per_bone

    from avatargo_addon.core.batch import calibrate, sample_devices, sample_triggers
    from avatargo_addon.core.grip import FingerOptions
    from avatargo_addon.core.solve import prepare, solve, to_basis

    s = driver.session
    cal = calibrate(log, s.rig, s.tpose)
    setup = prepare(s.rig, s.tpose, cal, FingerOptions())
    P, Q, _ = sample_devices(log, cal, times)
    rot, loc = to_basis(setup, solve(setup, P, Q, sample_triggers(log, cal, times)))
    bones = list(setup.out_bones)
    heads = []
    for k in range(times.size):
        _set_pose_per_bone(driver.arm, bones, rot[k], setup.hips, loc[k])
        heads.append(_heads(driver.arm))
    return cal, np.array(heads)


@pytest.fixture(scope="module")
def vmc_log(tmp_path_factory, cmu_clip, performer_avatar):
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.synth import REALISTIC
    from avatargo_addon.core.walkin import walk_in_log

    path = tmp_path_factory.mktemp("vmc") / "vmc.csv"
    write_log(path, walk_in_log(cmu_clip, performer_avatar[1], misfit=REALISTIC, seed=4, max_seconds=2.5))
    return str(path)


def test_a_real_vmc_client_drives_the_avatar_as_batch_does(vmc_log):
    from avatargo_addon.core.logio import read_log

    driver, src, kept, rig0 = _drive(RIGS["mixamo"], vmc_log, [])
    s = driver.session
    log = read_log(vmc_log)
    assert s.calib is not None and len(kept) > 20, s.message
    # the sender's time is the log's time less its first sample: back onto the log's clock
    shift = log.t0 - src._offset
    assert s.calib.t_tpose + shift == pytest.approx(1.5, abs=0.02)
    assert s.calib.t_capture + shift == pytest.approx(6.5, abs=0.02)
    times = np.array([t for t, _ in kept]) + shift
    cal, batch = _batch_heads(driver, log, times)
    assert cal.roles == s.calib.roles
    live = np.array([h for _, h in kept])
    err = np.linalg.norm(live - batch, axis=-1) * 1000  # every bone, fingers included
    assert err.max() <= 1.0, (float(err.max()), rig0.names[int(np.argmax(err.max(axis=0)))])
    assert np.linalg.norm(live[-1] - live[0], axis=-1).max() > 0.2  # and the avatar moved
    assert src.malformed == 0 and s.stats.dropped == 0
    assert all(src.raw.values()) and len(src.raw) == 6  # the raw poses were used, for every device
    st = s.stats.summary()
    assert 0.0 < st["latency_ms_median"] < 100.0


def test_drops_reordering_garbage_and_a_sender_restart_hold_the_pose_and_go_on(vmc_log, tmp_path):
    from avatargo_addon.core.logio import read_log

    args = ["--drop", "0.05", "--reorder", "0.03", "--malformed", "20", "--pause", "8.0", "1.5", "--restart",
            "--seed", "3"]
    driver, src, kept, _ = _drive(RIGS["mixamo"], vmc_log, args)
    s = driver.session
    assert s.calib is not None, s.message  # the presses came through the losses
    assert src.malformed >= 20  # the garbage, counted and ignored
    sent = sum(d.n for d in read_log(vmc_log).devices.values())
    assert 0.85 * sent < s.stats.samples < 0.97 * sent  # 5 % dropped (and the pause), the rest used
    t = np.array([k[0] for k in kept])
    gaps = np.diff(t)
    assert gaps.max() > 1.0  # the pause: the pose held (nothing solved) ...
    assert (t > t[np.argmax(gaps)] + 1.0).sum() > 5  # ... then resumed after the sender's restart
    assert all(np.isfinite(h).all() for _, h in kept)


def test_avatargo_live_vmc_records_a_log_that_retargets(vmc_log, tmp_path):
    port = free_port()
    rec = tmp_path / "vmc_take.csv"
    proc = subprocess.Popen([sys.executable, SENDER, vmc_log, str(port), "--delay", "2.5", "--no-triggers"])
    try:
        r = run_cli("live", RIGS["unreal"], "--vmc", str(port), "--tpose-at", "1.6", "--capture-at", "6.6",
                    "--record", str(rec))
    finally:
        proc.kill()
    assert r.returncode == 0, r.stderr
    assert "added latency (vmc: sample arrival to bone write)" in r.stdout
    assert "device poses raw (/Local)" in r.stdout and "calibrated: scale" in r.stdout
    from avatargo_addon.core.logio import read_log

    take = read_log(rec)
    assert take.meta["source"] == "avatargo live (vmc)" and len(take.devices) == 6
    r = run_cli("retarget", RIGS["unreal"], str(rec), "-o", str(tmp_path / "take.bvh"), "-q")
    assert r.returncode == 0, r.stderr


def test_the_avatar_sent_out_reproduces_its_pose_by_forward_kinematics(cmu_log_path):
    """A receiving OSC server collects the bundles; forward kinematics of the received rotations on the
    same T-pose puts every humanoid joint where Blender shows the avatar's (within 1 mm)."""
    import threading

    from pythonosc.osc_packet import OscPacket

    from avatargo_addon.blender.live import run_headless
    from avatargo_addon.core.vmc import blender_to_unity

    port = free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(0.2)
    got = []
    stop = threading.Event()

    def receive():
        while not stop.is_set():
            try:
                got.append(rx.recv(65536))
            except TimeoutError:
                continue

    th = threading.Thread(target=receive, daemon=True)
    th.start()
    try:
        res = run_headless(RIGS["mixamo"], cmu_log_path, fast=True, ticks=1100, vmc_out=f"127.0.0.1:{port}",
                           out=lambda *_: None)
        time.sleep(0.3)
    finally:
        stop.set()
        th.join()
        rx.close()
    driver = res["driver"]
    assert driver.vmc_out.sent > 100 and len(got) >= driver.vmc_out.sent - 2
    msgs = [(m.message.address, m.message.params) for m in OscPacket(got[-1]).messages]
    bones = {p[0]: (np.array(p[1:4]), np.array(p[4:8])) for a, p in msgs if a == "/VMC/Ext/Bone/Pos"}
    assert {"Hips", "Spine", "Chest", "UpperChest", "Neck", "Head", "LeftUpperArm", "RightHand", "LeftFoot",
            "RightToes"} <= set(bones)
    assert ("/VMC/Ext/OK", [1]) in [(a, list(p)) for a, p in msgs]
    sender = driver.vmc_out
    # forward kinematics in Unity's frame: the received local rotations down the humanoid hierarchy
    world_q, world_p = {}, {}
    for k, name in enumerate(sender.names):
        p, q_xyzw = bones[name]
        q = np.array([q_xyzw[3], *q_xyzw[:3]])  # (w, x, y, z), Unity's axes (a rotation's algebra is the same)
        par = sender.parent_rows[k]
        if par < 0:
            world_q[k], world_p[k] = q, p
        else:
            world_q[k] = rq.qmul(world_q[par], q)
            world_p[k] = world_p[par] + rq.qrot(world_q[par], p)  # the same algebra in a mirrored frame
    import bpy

    arm = driver.arm
    bpy.context.view_layer.update()
    mw = np.array(arm.matrix_world)
    err = []
    for k, b in enumerate(sender.bones):
        head = mw[:3, :3] @ np.array(arm.pose.bones[int(b)].head) + mw[:3, 3]
        want, _ = blender_to_unity(head, rq.IDENTITY)
        err.append(np.linalg.norm(world_p[k] - want) * 1000)
    assert max(err) <= 1.0, dict(zip(sender.names, np.round(err, 3)))



def test_the_panel_connects_to_vmc_and_says_when_the_port_is_taken(tmp_path):
    import bpy

    import avatargo_addon
    from avatargo_addon.blender import rigio
    from avatargo_addon.blender.runtime import STATE

    avatargo_addon.register()
    try:
        rigio.reset_scene()
        arm = rigio.import_rig(RIGS["mixamo"])
        bpy.context.view_layer.objects.active = arm
        settings = bpy.context.scene.avatargo
        settings.source = "VMC"
        settings.vmc_port = free_port()
        settings.predict = True
        settings.filter_on = True
        assert bpy.ops.avatargo.session() == {"FINISHED"}
        d = STATE.driver
        assert d is not None and d.session.source.kind == "vmc" and d.session.opts.predict
        assert d.session.opts.filter is not None and d.session.opts.filter.beta == settings.filter_beta
        assert d.session.source.status.startswith("waiting for VMC data")
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:  # a second listener on the same port
            taken.bind(("127.0.0.1", free_port()))
            bpy.ops.avatargo.session_stop()
            assert STATE.driver is None
            settings.vmc_port = taken.getsockname()[1]
            with pytest.raises(RuntimeError, match="already in use"):
                bpy.ops.avatargo.session()
            assert "already in use" in STATE.message and STATE.driver is None
    finally:
        if STATE.driver is not None:
            bpy.ops.avatargo.session_stop()
        avatargo_addon.unregister()


def test_prediction_solves_the_newest_moment_a_few_mm_from_batch(cmu_log_path):
    from avatargo_addon.blender.live import run_headless
    from avatargo_addon.core.batch import sample_devices
    from avatargo_addon.core.live import SessionOptions
    from avatargo_addon.core.logio import read_log
    from avatargo_addon.core.solve import solve

    base = run_headless(RIGS["unreal"], cmu_log_path, fast=True, out=lambda *_: None)["stats"]
    res = run_headless(RIGS["unreal"], cmu_log_path, fast=True, opts=SessionOptions(predict=True),
                       out=lambda *_: None)
    st, s = res["stats"], res["driver"].session
    assert base["behind_ms_median"] > 3.0 and st["behind_ms_median"] == 0.0  # the newest sample's moment
    log = read_log(cmu_log_path)
    P, Q, _ = sample_devices(log, s.calib, np.array([s.t_solved]))
    ref = solve(s.body_setup, P, Q).pos[0]
    idx = [s.rig.idx(b) for b in ("hips", "head", "left_hand", "right_hand", "left_foot", "right_foot")]
    assert np.linalg.norm(s.last_pose.pos[0, idx] - ref[idx], axis=-1).max() < 0.01  # extrapolated, within 1 cm
