"""Build and validate the Blender extension zip with Blender's own extension tool (from the bpy wheel).

    avatargo build-extension [-o dist]

The manifest lives at the top of the repository and the code in ``avatargo_addon/``; both are staged
into one folder (Blender's build needs ``blender_manifest.toml`` beside ``__init__.py``).
"""
from __future__ import annotations

import glob
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile

from .core.errors import AvatarGoError

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)


def blender_ext_tool() -> str:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise AvatarGoError("bpy is not installed: pip install bpy (Blender 4.5 LTS or 5.0)")
    for loc in spec.submodule_search_locations:
        hits = glob.glob(os.path.join(loc, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py"))
        if hits:
            return hits[0]
    raise AvatarGoError("Blender's extension tool (blender_ext.py) was not found in the bpy wheel")


def stage(dst: str, manifest: str | None = None) -> str:
    """Copy the manifest and the add-on's code into ``dst/avatargo`` and return that folder."""
    root = os.path.join(dst, "avatargo")
    shutil.copytree(HERE, root, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(manifest or os.path.join(REPO, "blender_manifest.toml"), os.path.join(root, "blender_manifest.toml"))
    return root


def validate(source: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, blender_ext_tool(), "validate", source], capture_output=True, text=True)


def build(out_dir: str, manifest: str | None = None) -> str:
    """Validate and build the extension zip into ``out_dir``; returns the zip's path."""
    os.makedirs(out_dir, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        src = stage(tmp, manifest)
        v = validate(src)
        if v.returncode != 0:
            raise AvatarGoError(f"the manifest does not validate: {(v.stdout + v.stderr).strip().splitlines()[-1]}")
        r = subprocess.run([sys.executable, blender_ext_tool(), "build", "--source-dir", src, "--output-dir", os.path.abspath(out_dir)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise AvatarGoError(f"Blender's extension build failed: {(r.stdout + r.stderr).strip().splitlines()[-1]}")
    zips = sorted(glob.glob(os.path.join(out_dir, "avatargo-*.zip")), key=os.path.getmtime)
    if not zips:
        raise AvatarGoError(f"no extension zip was written to {out_dir}")
    return zips[-1]
