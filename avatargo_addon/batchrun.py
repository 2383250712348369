"""``avatargo batch``: many logs (and rigs) retargeted in worker processes, or as tasks on a Ray cluster.

Each task is one ``retarget`` (log, rig, output, options) run in a worker process with its own bpy
(bpy is not thread-safe; processes are spawned, never forked). A worker keeps bpy loaded between
tasks and imports each distinct rig once: the first time it imports the rig into an empty scene and
saves that scene to a private .blend; every task on that rig then opens the saved scene, which is
much cheaper than Blender's importers (and the same for every task, wherever it runs). One bad log
never stops the others: its one-line error goes into the summary and the run goes on. Outputs and
reports are written atomically by retarget; ``--resume`` skips the tasks whose output and report
exist and are complete. A summary CSV and JSON (one row per task) is written into the output
folder; a progress line goes to stderr.

With ``--cluster ADDRESS`` the same task function runs as Ray tasks (``pip install
'avatargo[cluster]'``): one Ray worker process per task slot, each with its own bpy, retried once
if its worker dies; logs, rigs and outputs must be on a path every node sees.
"""
from __future__ import annotations

import argparse
import atexit
import csv
import glob
import io
import json
import multiprocessing as mp
import os
import shlex
import shutil
import sys
import tempfile
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from typing import Any

from .core.batch import OUT_EXTENSIONS, Options
from .core.errors import AvatarGoError, counted
from .core.files import check_rig_first, make_folder, other_separator, write_text_atomic
from .core.silence import silenced

#: the summary's columns
COLUMNS = ("log", "rig", "output", "status", "error", "frames", "scale", "residual_cm_max", "blender_check_mm",
           "total_s", "startup_s", "import_rig_s", "solve_s", "bake_s", "worker")


@dataclass
class Task:
    log: str
    rig: str
    out: str
    options: Options = field(default_factory=Options)
    error: str = ""  # a manifest row whose options are wrong: reported, not run

    @property
    def report(self) -> str:
        return os.path.splitext(self.out)[0] + ".report.json"


def expand_logs(items: list[str]) -> list[str]:
    """Log files, folders (their ``*.csv``) and globs, in order, each once; a one-line error when an
    item names nothing."""
    out: list[str] = []
    for item in items:
        if os.path.isdir(item):
            found = sorted(glob.glob(os.path.join(item, "*.csv")))
        elif any(c in item for c in "*?["):
            found = sorted(glob.glob(item))
        elif os.path.isfile(item):
            found = [item]
        else:
            raise AvatarGoError(f"{item}: no such log, folder or pattern")
        if not found:
            raise AvatarGoError(f"{item}: no tracker logs (*.csv) there")
        out.extend(os.path.abspath(f) for f in found if os.path.abspath(f) not in out)
    return out


def output_for(log: str, out_dir: str, fmt: str) -> str:
    return os.path.join(out_dir, os.path.splitext(os.path.basename(log))[0] + fmt)


def read_manifest(path: str, out_dir: str, fmt: str, default: Options, parse_options) -> list[Task]:
    """A manifest CSV: a header with ``log``, ``rig`` and optionally ``output`` and ``options`` (the
    retarget flags of that row, e.g. ``--fps 24 --offsets fixed``); paths relative to the manifest.
    As a spreadsheet saves it: a byte-order mark (Excel's "CSV UTF-8") is dropped, and the column
    names are read whatever their case and spaces."""
    try:
        with open(path, encoding="utf-8-sig") as fh:
            text = fh.read()
    except OSError as exc:
        raise AvatarGoError(f"{path}: cannot read the manifest ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise AvatarGoError(f"{path}: the manifest is not UTF-8 text (byte {exc.start + 1})") from None
    try:
        reader = csv.DictReader(io.StringIO(text))
        names = reader.fieldnames or []
        reader.fieldnames = [str(c).strip().lower() for c in names]
        rows = list(reader)
    except csv.Error as exc:
        raise AvatarGoError(f"{path}: not a readable CSV manifest ({exc})") from None
    if names and not {"log", "rig"} <= set(reader.fieldnames):
        shown = other_separator(names)
        if shown is not None:
            raise AvatarGoError(f"{path}:1: the columns are separated by {shown}: a manifest separates them by commas")
        raise AvatarGoError(f"{path}:1: the manifest's header must name the columns log and rig (and optionally "
                            f"output, options); it has: {', '.join(reader.fieldnames)}")
    base = os.path.dirname(os.path.abspath(path))
    tasks = []
    for n, row in enumerate(rows, start=2):
        if not row.get("log") or not row.get("rig"):
            raise AvatarGoError(f"{path}:{n}: a manifest row needs 'log' and 'rig' (columns: log, rig, output, "
                                "options)")
        log = os.path.join(base, row["log"].strip())
        rig = os.path.join(base, row["rig"].strip())
        out = row.get("output", "").strip()
        out = os.path.join(out_dir, out) if out else output_for(log, out_dir, fmt)
        opts, error = default, ""
        if row.get("options"):
            try:
                opts = parse_options(shlex.split(row["options"]), f"{path}:{n}")
            except (AvatarGoError, ValueError) as exc:  # one bad row never stops the others
                error = str(exc)
        tasks.append(Task(log, rig, out, opts, error))
    if not tasks:
        raise AvatarGoError(f"{path}: the manifest has no rows")
    return tasks


def complete(task: Task) -> bool:
    """The task's output and report exist and the report is a whole one (retarget writes both
    atomically, the report last)."""
    if not (os.path.isfile(task.out) and os.path.isfile(task.report)):
        return False
    try:
        with open(task.report) as fh:
            rep = json.load(fh)
    except (OSError, ValueError):
        return False
    return isinstance(rep, dict) and int(rep.get("frames", 0)) > 0 and "timings" in rep


# --- in a worker ---------------------------------------------------------------------------------

_WORKER: dict = {"startup_s": None, "rigs": {}, "dir": None, "scratch": None}


def _init_worker(scratch: str | None) -> None:
    """A pool worker keeps its rig cache under the run's ``scratch`` folder (removed by the parent
    when the pool is done, even when a worker was killed)."""
    _WORKER["scratch"] = scratch


def run_task(task: Task) -> dict:
    """One retarget in this process (a pool's worker or a Ray task): a summary row, never an exception."""
    t0 = time.perf_counter()
    row = {"log": task.log, "rig": task.rig, "output": task.out, "status": "failed", "error": "",
           "worker": os.getpid()}
    startup = 0.0
    if _WORKER["startup_s"] is None:
        import bpy  # noqa: F401, PLC0415 - the worker's own Blender, loaded once

        startup = _WORKER["startup_s"] = time.perf_counter() - t0
    from .blender import retarget, rigio  # noqa: PLC0415

    try:
        t = time.perf_counter()
        arm = _open_rig(task.rig, rigio, task.options.armature)
        cached_s = time.perf_counter() - t
        opts = replace(task.options, report=task.report, quiet=True)
        res = retarget.run(None, task.log, task.out, opts, armature=arm, rig_name=os.path.basename(task.rig))
        rep = res.report
        row.update(status="ok", frames=rep["frames"], scale=round(rep["scale"], 6),
                   residual_cm_max=max(v["max"] for v in rep["residual_cm"].values()),
                   blender_check_mm=rep["blender_check"]["worst"]["mm"], solve_s=rep["timings"].get("solve_s"),
                   bake_s=rep["timings"].get("bake_s"), import_rig_s=round(cached_s, 4))
    except AvatarGoError as exc:
        row["error"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - a bug must not stop the batch: reported as one line
        row["error"] = f"internal error: {type(exc).__name__}: {exc}"
    row["startup_s"] = round(startup, 4)
    row["total_s"] = round(time.perf_counter() - t0, 4)
    return row


def _worker_dir(scratch: str | None) -> str:
    """This worker's folder for its rig cache: in the pool's ``scratch`` folder (the parent removes
    it), else (a Ray worker) in the temporary folder, named by its pid. It is removed when the
    process exits, and a folder left by a worker that was killed (Ray ends its workers so) is
    removed by the next worker that starts there."""
    prefix = f"avatargo-worker-{os.getpid()}-"
    path = tempfile.mkdtemp(prefix=prefix, dir=scratch)
    atexit.register(shutil.rmtree, path, True)
    if scratch is None:
        base = os.path.dirname(path)
        for old in glob.glob(os.path.join(glob.escape(base), "avatargo-worker-*-*")):
            pid = os.path.basename(old).split("-")[2]
            if pid.isdigit() and not _alive(int(pid)):
                shutil.rmtree(old, ignore_errors=True)
    return path


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (one of another user's counts; on Windows, where
    ``os.kill`` would end it, every one does)."""
    if os.name == "nt":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True
    return True


def _open_rig(path: str, rigio, armature: str | None = None):
    """The rig's armature (``armature`` by name, else the one with most bones), its scene opened from
    this worker's saved copy (imported into it the first time)."""
    import bpy  # noqa: PLC0415

    cache = _WORKER["rigs"]
    key = (path, armature)
    if key not in cache:
        if _WORKER["dir"] is None:
            _WORKER["dir"] = _worker_dir(_WORKER["scratch"])
        rigio.reset_scene()
        rigio.import_rig(path, armature)
        saved = os.path.join(_WORKER["dir"], f"rig{len(cache)}.blend")
        with rigio.quiet():
            bpy.ops.wm.save_as_mainfile(filepath=saved, copy=True)
        cache[key] = saved
    with rigio.quiet():
        bpy.ops.wm.open_mainfile(filepath=cache[key], load_ui=False)
    return rigio.pick_armature([o for o in bpy.data.objects if o.type == "ARMATURE"], path, armature)


# --- the pool -------------------------------------------------------------------------------------

class Progress:
    """One line on stderr: done, failed, rate, time left (a line per task when stderr is no tty)."""

    def __init__(self, total: int, quiet: bool = False) -> None:
        self.total, self.quiet = total, quiet
        self.done = self.failed = 0
        self.t0 = time.perf_counter()
        self.tty = sys.stderr.isatty()

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row["status"] == "failed"
        if self.quiet:
            return
        dt = time.perf_counter() - self.t0
        rate = self.done / dt * 60.0 if dt > 0 else 0.0
        left = (self.total - self.done) / (self.done / dt) if self.done else 0.0
        width = 24
        fill = int(width * self.done / max(self.total, 1))
        line = (f"[{'=' * fill}{' ' * (width - fill)}] {self.done}/{self.total} done, {self.failed} failed, "
                f"{rate:.1f} logs/min, {left:.0f} s left")
        if self.tty:
            print("\r" + line, end="" if self.done < self.total else "\n", file=sys.stderr, flush=True)
        else:
            name = os.path.basename(row["log"])
            what = "ok" if row["status"] == "ok" else f"failed: {row['error']}"
            print(f"avatargo batch: {line}: {name} {what}", file=sys.stderr, flush=True)


def run_pool(tasks: list[Task], workers: int, progress: Progress) -> list[dict]:
    """Every task on ``workers`` spawned processes; a worker that dies has its task retried once."""
    rows: dict[int, dict] = {}
    tries = dict.fromkeys(range(len(tasks)), 0)
    pending = list(range(len(tasks)))
    ctx = mp.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="avatargo-batch-", ignore_cleanup_errors=True) as scratch:
        while pending:
            pending = _pool_round(tasks, pending, workers, ctx, scratch, rows, tries, progress)
    return [rows[i] for i in range(len(tasks))]


def _pool_round(tasks: list[Task], pending: list[int], workers: int, ctx, scratch: str, rows: dict[int, dict],
                tries: dict[int, int], progress: Progress) -> list[int]:
    """One pool over the ``pending`` tasks, their rows into ``rows``: the tasks to run again on a
    new pool (those whose worker died, once), or none."""
    again: list[int] = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(scratch,)) as pool:
        futures = {pool.submit(run_task, tasks[i]): i for i in pending}
        todo = set(futures)
        while todo:
            done, todo = wait(todo, return_when=FIRST_COMPLETED)
            for f in done:
                i = futures[f]
                try:
                    rows[i] = f.result()
                except BrokenProcessPool:
                    tries[i] += 1
                    if tries[i] <= 1:
                        again.append(i)
                        continue
                    rows[i] = {"log": tasks[i].log, "rig": tasks[i].rig, "output": tasks[i].out,
                               "status": "failed", "error": "its worker process died twice"}
                progress.update(rows[i])
    return again


def run_ray(tasks: list[Task], address: str, progress: Progress) -> list[dict]:
    """Every task as a Ray task on the cluster at ``address`` ("local": start one here)."""
    try:
        import ray  # noqa: PLC0415 - the optional extra
    except ImportError:
        raise AvatarGoError("--cluster needs Ray: pip install 'avatargo[cluster]'") from None
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {"env_vars": {"PYTHONPATH": here + os.pathsep + os.environ.get("PYTHONPATH", "")}}
    started = False
    if not ray.is_initialized():
        try:
            quiet: dict[str, Any] = {"runtime_env": env, "log_to_driver": False, "logging_level": "warning"}
            with silenced("stderr"):  # Ray's C++ client logs a refused connection before raising it
                if address == "local":
                    ray.init(include_dashboard=False, **quiet)
                else:
                    ray.init(address=address, **quiet)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise AvatarGoError(f"--cluster {address}: cannot connect to Ray ({exc})") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=1)(run_task)
        refs = {remote.remote(t): i for i, t in enumerate(tasks)}
        rows: dict[int, dict] = {}
        todo = list(refs)
        while todo:
            done, todo = ray.wait(todo, num_returns=1)
            for ref in done:
                i = refs[ref]
                try:
                    rows[i] = ray.get(ref)
                except ray.exceptions.RayError as exc:  # its worker died twice
                    rows[i] = {"log": tasks[i].log, "rig": tasks[i].rig, "output": tasks[i].out, "status": "failed",
                               "error": f"the Ray task failed: {type(exc).__name__}"}
                progress.update(rows[i])
        return [rows[i] for i in range(len(tasks))]
    finally:
        if started:
            ray.shutdown()


def write_summary(rows: list[dict], out_dir: str) -> tuple[str, str]:
    """``batch_summary.csv`` and ``.json`` in ``out_dir`` (atomically)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in COLUMNS})
    csv_path = os.path.join(out_dir, "batch_summary.csv")
    json_path = os.path.join(out_dir, "batch_summary.json")
    write_text_atomic(csv_path, buf.getvalue())
    write_text_atomic(json_path, json.dumps(rows, indent=1) + "\n")
    return csv_path, json_path


def run(args: argparse.Namespace, default: Options, parse_options) -> int:
    """The command: plan the tasks, skip the complete ones (``--resume``), run, summarise. Exit 0
    when every task succeeded, 1 when some failed (each says why in the summary and on stderr)."""
    default.validate()  # a bad retarget flag is one line before anything runs, not a failure per task
    out_dir = os.path.abspath(args.out_dir)
    if not os.path.isdir(os.path.dirname(out_dir)):
        raise AvatarGoError(f"{args.out_dir}: its folder does not exist")
    make_folder(out_dir)
    fmt = "." + args.format.lstrip(".")
    if fmt not in OUT_EXTENSIONS:
        raise AvatarGoError(f"--format {args.format}: use " + ", ".join(e[1:] for e in OUT_EXTENSIONS))
    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if not (1 <= workers <= 256):
        raise AvatarGoError(f"--workers {workers}: must be between 1 and 256")
    if args.inputs and len(args.inputs) < 2:
        raise AvatarGoError(f"{args.inputs[0]}: give at least one log after the rig" + (
            " (a manifest's rows name their own rigs)" if args.manifest else " (or --manifest)"))
    tasks: list[Task] = []
    if args.manifest:
        tasks += read_manifest(args.manifest, out_dir, fmt, default, parse_options)
    if args.inputs:
        check_rig_first(args.inputs[0], args.inputs[1:], "avatargo batch -o OUT_DIR RIG LOG ...")
        rig = os.path.abspath(args.inputs[0])
        if not os.path.isfile(rig):
            raise AvatarGoError(f"{args.inputs[0]}: no such rig")
        tasks += [Task(log, rig, output_for(log, out_dir, fmt), default) for log in expand_logs(args.inputs[1:])]
    if not tasks:
        raise AvatarGoError("nothing to do: give a rig and logs, or --manifest")
    outs = [t.out for t in tasks]
    dup = sorted({o for o in outs if outs.count(o) > 1})
    if dup:
        raise AvatarGoError(f"two tasks would write {os.path.basename(dup[0])}: give them different outputs")
    read = {os.path.normcase(os.path.realpath(p)): f"the {what} {os.path.basename(p)}"
            for t in tasks for what, p in (("rig", t.rig), ("log", t.log))}
    for t in tasks:  # an output in the rigs' or the logs' folder must not be one of them
        hit = read.get(os.path.normcase(os.path.realpath(t.out)))
        if hit:
            raise AvatarGoError(f"{t.out}: an output would overwrite {hit}; write the outputs to another folder "
                                "(-o) or give the row another output")
    bad = [t for t in tasks if t.error]
    skipped = [t for t in tasks if not t.error and args.resume and complete(t)]
    todo = [t for t in tasks if t not in skipped and not t.error]
    progress = Progress(len(todo), quiet=args.quiet)
    if not args.quiet:
        n_workers = min(workers, max(len(todo), 1))
        print(f"avatargo batch: {counted(len(todo), 'log')} to retarget"
              + (f" ({len(skipped)} complete, skipped)" if skipped else "")
              + (f" on Ray ({args.cluster})" if args.cluster else f" on {counted(n_workers, 'worker process', 'es')}"),
              file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    if not todo:
        rows: list[dict] = []
    elif args.cluster:
        rows = run_ray(todo, args.cluster, progress)
    else:
        rows = run_pool(todo, min(workers, len(todo)), progress)
    wall = time.perf_counter() - t0
    rows += [{"log": t.log, "rig": t.rig, "output": t.out, "status": "failed", "error": t.error} for t in bad]
    rows += [{"log": t.log, "rig": t.rig, "output": t.out, "status": "skipped"} for t in skipped]
    csv_path, _ = write_summary(rows, out_dir)
    ok = sum(r["status"] == "ok" for r in rows)
    failed = [r for r in rows if r["status"] == "failed"]
    print(f"{ok} retargeted, {len(failed)} failed, {len(skipped)} skipped in {wall:.1f} s"
          + (f" ({len(todo) / wall * 60:.1f} logs/min)" if todo and wall > 0 else "") + f"; summary {csv_path}")
    for r in failed:
        print(f"avatargo: error: {os.path.basename(r['log'])}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0
