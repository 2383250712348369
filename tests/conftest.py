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


def run_cli(*args: str, cwd: str | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m avatargo_addon ARGS`` as a user would; capture output."""
    return subprocess.run([sys.executable, "-m", "avatargo_addon", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=600, check=False)


@pytest.fixture(scope="session")
def cmu_clip():
    from avatargo_addon.core.bvh import read_bvh

    return read_bvh(CMU_CLIP)


@pytest.fixture(scope="session")
def cmu_log_path(tmp_path_factory, cmu_clip):
    """A noise-free 12 s tracker log synthesised from CMU clip 01_01 (calibration + 4 s of motion)."""
    from avatargo_addon.core.logio import write_log
    from avatargo_addon.core.synth import synthesize

    path = tmp_path_factory.mktemp("logs") / "cmu_01_01.csv"
    write_log(path, synthesize(cmu_clip, seed=3, max_seconds=14.0))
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
