"""``avatargo batch``: many logs on worker processes and on a Ray cluster, bad logs reported, resume."""
import csv
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import RIGS, run_cli
from helpers import blend_fcurves


@pytest.fixture(scope="module")
def logs(tmp_path_factory, cmu_clip, performer_avatar):
    """Four short synthesised logs (different seeds) and one broken one, in a folder."""
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.synth import REALISTIC
    from avatargo_addon.core.walkin import walk_in_log

    d = tmp_path_factory.mktemp("batch_logs")
    for seed in range(4):
        write_log(d / f"take{seed}.csv", walk_in_log(cmu_clip, performer_avatar[1], misfit=REALISTIC, seed=seed,
                                                     max_seconds=2.0))
    (d / "broken.csv").write_text("# avatargo-log: 1\nt,device,class\n0,x\n")
    return d


def _summary(out):
    with open(out / "batch_summary.csv") as fh:
        return {os.path.basename(r["log"]): r for r in csv.DictReader(fh)}


def _keys(path):
    """Every F-curve's keyframes of every action in a .blend, exactly as stored."""
    out = {}
    for key, fc in blend_fcurves(path).items():
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[key] = co
    return out


@pytest.fixture(scope="module")
def pool_run(tmp_path_factory, logs):
    out = tmp_path_factory.mktemp("batch_pool")
    scratch = tmp_path_factory.mktemp("batch_tmp")  # the run's temporary folder, to see what it leaves
    r = run_cli("batch", RIGS["mixamo"], str(logs), "-o", str(out), "--workers", "2", env={"TMPDIR": str(scratch)})
    return r, out, scratch


def test_a_folder_of_logs_on_two_workers_one_broken(pool_run):
    r, out, scratch = pool_run
    assert r.returncode == 1, r.stderr  # some failed: the others are done
    rows = _summary(out)
    assert {k: v["status"] for k, v in rows.items()} == {"broken.csv": "failed", **{f"take{i}.csv": "ok"
                                                                                    for i in range(4)}}
    assert "broken.csv:2: missing column(s)" in rows["broken.csv"]["error"]
    assert r.stderr.strip().splitlines()[-1].startswith("avatargo: error: broken.csv: ")
    for i in range(4):
        assert (out / f"take{i}.blend").is_file() and json.load(open(out / f"take{i}.report.json"))["frames"] > 100
        assert float(rows[f"take{i}.csv"]["blender_check_mm"]) <= 0.5
    assert not (out / "broken.blend").exists()
    assert not [f for f in os.listdir(out) if f.startswith(".avatargo")]  # nothing half-written
    assert len({rows[f"take{i}.csv"]["worker"] for i in range(4)}) == 2  # two processes did the work
    assert "done," in r.stderr and "logs/min" in r.stderr  # the progress line
    data = json.load(open(out / "batch_summary.json"))
    assert len(data) == 5 and all("total_s" in row for row in data)
    assert os.listdir(scratch) == []  # the workers' rig caches are gone with the run


def test_resume_skips_what_is_complete_and_redoes_what_is_not(tmp_path, logs, pool_run):
    _, first, _ = pool_run
    out = tmp_path / "out"
    shutil.copytree(first, out)
    os.unlink(out / "take2.report.json")  # an interrupted task: its output without its report
    before = {f: os.path.getmtime(out / f) for f in ("take0.blend", "take1.blend")}
    r = run_cli("batch", RIGS["mixamo"], str(logs), "-o", str(out), "--workers", "2", "--resume")
    assert r.returncode == 1, r.stderr
    rows = _summary(out)
    assert rows["take0.csv"]["status"] == "skipped" and rows["take3.csv"]["status"] == "skipped"
    assert rows["take2.csv"]["status"] == "ok" and (out / "take2.report.json").is_file()
    assert rows["broken.csv"]["status"] == "failed"
    assert before == {f: os.path.getmtime(out / f) for f in before}  # not touched
    assert "3 complete, skipped" in r.stderr


def test_a_manifest_mixes_rigs_and_options(tmp_path, logs):
    m = tmp_path / "m.csv"
    m.write_text("log,rig,output,options\n"
                 f"{logs / 'take0.csv'},{RIGS['unreal']},unreal0.bvh,--fps 24\n"
                 f"{logs / 'take1.csv'},{RIGS['cmu']},,--offsets fixed --no-fingers\n"
                 f"{logs / 'take2.csv'},{RIGS['cmu']},c2.blend,--fps nan\n")
    out = tmp_path / "out"
    r = run_cli("batch", "--manifest", str(m), "-o", str(out), "--workers", "1")
    assert r.returncode == 1
    rows = _summary(out)
    assert rows["take0.csv"]["status"] == "ok" and (out / "unreal0.bvh").is_file()
    assert json.load(open(out / "unreal0.report.json"))["fps"] == 24
    rep = json.load(open(out / "take1.report.json"))
    assert rep["offsets"] == "fixed" and rep["fingers"]["solved"] is False and rep["rig"] == "mh_cmu.fbx"
    assert rows["take2.csv"]["status"] == "failed" and "m.csv:4: options: --fps nan" in rows["take2.csv"]["error"]


def test_a_manifest_saved_by_a_spreadsheet_is_read(tmp_path, logs):
    """Excel's "CSV UTF-8" starts with a byte-order mark, and a user types "Log" or " rig": read
    (it said "a manifest row needs 'log' and 'rig'" of a row that has both)."""
    m = tmp_path / "m.csv"
    m.write_bytes(b"\xef\xbb\xbf" + f"Log, RIG ,Output\r\n{logs / 'take0.csv'},{RIGS['cmu']},t0.bvh\r\n".encode())
    r = run_cli("batch", "--manifest", str(m), "-o", str(tmp_path / "out"), "--workers", "1", "-q")
    assert r.returncode == 0, r.stderr
    assert _summary(tmp_path / "out")["take0.csv"]["status"] == "ok" and (tmp_path / "out" / "t0.bvh").is_file()


@pytest.mark.parametrize(("args", "expect"), [
    (["nope.fbx", "x.csv"], "nope.fbx: no such rig"),
    ([RIGS["mixamo"], "/nonexistent/*.csv"], "no tracker logs"),
    ([RIGS["mixamo"]], "give at least one log after the rig (or --manifest)"),
    ([RIGS["mixamo"], "--manifest", "m.csv"], "after the rig (a manifest's rows name their own rigs)"),
    (["--manifest", "{tmp}/latin1.csv"], "the manifest is not UTF-8 text (byte 10)"),
    (["--format", "obj", RIGS["mixamo"], "x"], "--format obj"),
    (["{tmp}/latin1.csv", RIGS["mixamo"]], "a log where the rig goes: the rig comes first, then the log"),
    ([RIGS["mixamo"], "x.csv", "--fps", "nan"], "--fps nan: must be between 0 and 1000"),
    (["--manifest", "{tmp}/semicolons.csv"], "semicolons.csv:1: the columns are separated by ';': a manifest"),
    (["--manifest", "{tmp}/other.csv"], "other.csv:1: the manifest's header must name the columns log and rig"),
])
def test_bad_batch_arguments_are_one_line(tmp_path, args, expect):
    (tmp_path / "latin1.csv").write_bytes("log,rig\nkörper.csv,rig.fbx\n".encode("latin-1"))
    (tmp_path / "semicolons.csv").write_text("log;rig\ntake.csv;rig.fbx\n")  # a locale whose list separator is ;
    (tmp_path / "other.csv").write_text("file,avatar\ntake.csv,rig.fbx\n")
    r = run_cli("batch", *[a.format(tmp=tmp_path) for a in args], "-o", str(tmp_path / "o"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert expect in r.stderr.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A local Ray cluster of two worker slots, started the way the README says, with the token Ray
    2.61 needs to start one: here a fresh one in ``RAY_AUTH_TOKEN`` (the cluster's and every run's
    environment), not the user's ``~/.ray/auth_token``."""
    ray_bin = os.path.join(os.path.dirname(sys.executable), "ray")
    from test_vmc import free_port

    port = free_port()
    tmp = tmp_path_factory.mktemp("ray")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        mp.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
        r = subprocess.run([ray_bin, "start", "--head", "--num-cpus=2", f"--port={port}", "--include-dashboard=false",
                            f"--temp-dir={tmp}", "--disable-usage-stats"], capture_output=True, text=True,
                           timeout=120, check=False)
        assert r.returncode == 0, f"ray start: {r.stderr[-2000:]}"
        yield f"127.0.0.1:{port}"
        subprocess.run([ray_bin, "stop", "--force"], capture_output=True, timeout=120, check=False)


def test_ray_runs_the_same_tasks_to_the_same_keys(tmp_path, logs, pool_run, ray_cluster):
    _, pool_out, _ = pool_run
    out = tmp_path / "ray"
    r = run_cli("batch", RIGS["mixamo"], str(logs), "-o", str(out), "--cluster", ray_cluster)
    assert r.returncode == 1, r.stderr
    rows = _summary(out)
    assert rows["broken.csv"]["status"] == "failed" and all(rows[f"take{i}.csv"]["status"] == "ok" for i in range(4))
    for i in range(4):
        a, b = _keys(pool_out / f"take{i}.blend"), _keys(out / f"take{i}.blend")
        assert a.keys() == b.keys() and len(a) > 50
        assert all(np.array_equal(a[k], b[k]) for k in a), i  # bit for bit


def test_a_cluster_refusing_the_token_is_one_line(tmp_path, logs, ray_cluster):
    """A machine without the cluster's token (Ray 2.61 requires one) gets one line and exit 2, and
    nothing is written."""
    out = tmp_path / "refused"
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    r = subprocess.run([sys.executable, "-m", "avatargo_addon", "batch", RIGS["mixamo"], str(logs / "take0.csv"),
                        "-o", str(out), "--cluster", ray_cluster], capture_output=True, text=True, env=env,
                       timeout=300, check=False)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert lines[0] == f"avatargo batch: 1 log to retarget on Ray ({ray_cluster})" and len(lines) == 2, r.stderr
    assert lines[1].startswith(f"avatargo: error: --cluster {ray_cluster}: cannot connect to Ray")
    assert "token" in lines[1]
    assert not out.exists() or not any(out.iterdir())


def test_a_private_cluster_for_the_run(tmp_path, logs, pool_run):
    """``--cluster local``: Ray starts a cluster for the run (and its token: here in a home of the
    test's own) and stops it after; the take is the pool's, bit for bit."""
    _, pool_out, _ = pool_run
    out = tmp_path / "local"
    env = {**os.environ, "HOME": str(tmp_path), "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_AUTH_TOKEN", None)
    r = subprocess.run([sys.executable, "-m", "avatargo_addon", "batch", RIGS["mixamo"], str(logs / "take0.csv"),
                        "-o", str(out), "--cluster", "local"], capture_output=True, text=True, env=env,
                       timeout=600, check=False)
    assert r.returncode == 0, r.stderr
    assert _summary(out)["take0.csv"]["status"] == "ok"
    a, b = _keys(pool_out / "take0.blend"), _keys(out / "take0.blend")
    assert a.keys() == b.keys() and len(a) > 50
    assert all(np.array_equal(a[k], b[k]) for k in a)


def _ray_workers() -> list[str]:
    """The pids of Ray worker processes running a task (Ray titles them ``ray::<function>``)."""
    return subprocess.run(["pgrep", "-f", "^ray::run_task"], capture_output=True, text=True,
                          check=False).stdout.split()


def test_a_ray_worker_killed_mid_run_is_retried(tmp_path, logs, ray_cluster):
    out = tmp_path / "killed"
    many = tmp_path / "logs"
    many.mkdir()
    for k in range(10):
        shutil.copy(logs / f"take{k % 4}.csv", many / f"t{k}.csv")
    p = subprocess.Popen([sys.executable, "-m", "avatargo_addon", "batch", RIGS["mixamo"], str(many), "-o", str(out),
                          "--cluster", ray_cluster], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed = None
    end = time.time() + 120
    while time.time() < end and killed is None and p.poll() is None:
        time.sleep(0.05)
        found = _ray_workers()
        if found and out.is_dir() and any(f.endswith(".report.json") for f in os.listdir(out)):
            killed = int(found[0])
            os.kill(killed, signal.SIGKILL)  # a worker dies in the middle of a task
    stdout, stderr = p.communicate(timeout=300)
    assert killed is not None, "no Ray task was running to kill"
    assert p.returncode == 0, stderr
    rows = _summary(out)
    assert all(r["status"] == "ok" for r in rows.values()) and len(rows) == 10
    assert "10 retargeted, 0 failed" in stdout


def test_a_killed_workers_rig_cache_is_removed_by_the_next(tmp_path, monkeypatch):
    """Ray ends its workers without running their exit handlers: the folder a killed worker leaves
    is removed by the next worker that starts, and a live worker's is kept."""
    import tempfile

    from avatargo_addon import batchrun

    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    dead = tmp_path / f"avatargo-worker-{done.stdout.strip()}-x1"
    live = tmp_path / f"avatargo-worker-{os.getppid()}-x2"
    for d in (dead, live):
        d.mkdir()
        (d / "rig0.blend").write_bytes(b"BLENDER")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    mine = batchrun._worker_dir(None)
    assert sorted(os.listdir(tmp_path)) == sorted([live.name, os.path.basename(mine)])
