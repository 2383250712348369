"""Shared fixtures: real data paths, a synthesised log from a real CMU clip, a CLI runner."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE_RIGS = os.path.join(ROOT, "sample_rigs")
CMU_CLIP = os.path.join(SAMPLE_RIGS, "mocap", "cmu_01_01.bvh")
DATA = os.path.join(ROOT, "tests", "data")
RIGS = {name: os.path.join(SAMPLE_RIGS, f"mh_{name}.fbx") for name in ("mixamo", "unreal", "cmu", "default")}
NON_HUMANOID = [os.path.join(DATA, "animation_with_skeleton.fbx"), os.path.join(DATA, "huesitos.fbx")]


def run_cli(*args: str, cwd: str | None = None, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m avatargo_addon ARGS`` as a user would (``env``: variables set on top of
    this process'); capture output."""
    return subprocess.run([sys.executable, "-m", "avatargo_addon", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=600, check=False, env={**os.environ, **(env or {})})


@pytest.fixture(scope="session")
def cmu_clip():
    from avatargo_addon.core.bvh import read_bvh

    return read_bvh(CMU_CLIP)


def build_performer_avatar(clip_path: str, out: str):
    """The performer's own body as an avatar, saved as .blend: the clip's skeleton (Blender's BVH
    importer) and a box mesh from the performer's soles to its crown (the floor and the height an
    avatar's mesh gives). Returns the tool's :class:`Rig` of it, as retarget reads the file."""
    import bpy

    from avatargo_addon.blender import rigio
    from avatargo_addon.core.bvh import read_bvh, rest_positions
    from avatargo_addon.core.conventions import C
    from avatargo_addon.core.synth import HEAD_TOP_M, Performer

    clip = read_bvh(clip_path)
    pf = Performer.of(clip)
    rest, ends = rest_positions(clip)
    rest = (rest @ C.T) * pf.unit
    lift = pf.tpose[0, 2] - rest[0, 2]  # the performer stands this much above the rest skeleton
    h = pf.joint["head"]
    crown = ((ends[h] @ C.T) * pf.unit)[2] if h in ends else rest[h, 2] + HEAD_TOP_M
    rigio.reset_scene()
    arm = rigio.import_rig(clip_path)
    lo, hi = -lift, crown
    x0, x1 = rest[:, 0].min(), rest[:, 0].max()
    y0, y1 = rest[:, 1].min() - 0.05, rest[:, 1].max() + 0.05
    verts = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (lo, hi)]
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    mesh = bpy.data.meshes.new("body")
    mesh.from_pydata(verts, [], faces)
    body = bpy.data.objects.new("body", mesh)
    bpy.context.scene.collection.objects.link(body)
    body.parent = arm
    bpy.ops.wm.save_as_mainfile(filepath=out)
    return rigio.rig_from_object(arm, name=os.path.basename(out))


@pytest.fixture(scope="session")
def performer_avatar(tmp_path_factory):
    """(path, rig): CMU 01_01's performer as an avatar (see :func:`build_performer_avatar`)."""
    path = str(tmp_path_factory.mktemp("avatar") / "performer_01_01.blend")
    return path, build_performer_avatar(CMU_CLIP, path)


@pytest.fixture(scope="session")
def cmu_log_path(tmp_path_factory, cmu_clip, performer_avatar):
    """A noise-free tracker log synthesised from CMU clip 01_01: T-pose, press, a perfect walk-in
    into the performer's own body at scale 1 (retarget it with ``scale=1``), capture, 14 s of motion."""
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.walkin import walk_in_log

    path = tmp_path_factory.mktemp("logs") / "cmu_01_01.csv"
    write_log(path, walk_in_log(cmu_clip, performer_avatar[1], scale=1.0, seed=3, max_seconds=14.0))
    return str(path)


@pytest.fixture(scope="session")
def realistic_log_path(tmp_path_factory, cmu_clip, performer_avatar):
    """The same performer walking into the same body as a person does: the tool's own scale (eye
    heights), 1-2 cm and 1-3 degrees of misfit, the HMD's fit error (seed 5)."""
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.synth import REALISTIC
    from avatargo_addon.core.walkin import walk_in_log

    path = tmp_path_factory.mktemp("logs") / "cmu_01_01_realistic.csv"
    write_log(path, walk_in_log(cmu_clip, performer_avatar[1], misfit=REALISTIC, seed=5, max_seconds=14.0))
    return str(path)


_EXIT = {"status": 0}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """bpy 4.5's wheel can deadlock in its own C exit handlers (its delayed-close thread waits on a
    lock the exit holds) after a session that saved and opened .blend files; the results are printed
    by now, so the test process leaves without running them."""
    bpy = sys.modules.get("bpy")
    if bpy is not None and bpy.app.version < (5, 0, 0):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
