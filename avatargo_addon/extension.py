"""Build and validate the Blender extension zip with Blender's own extension tool (from the bpy wheel).

    avatargo build-extension [-o dist]

The manifest lives at the top of the repository and the code in ``avatargo_addon/``; both are staged
into one folder (Blender's build needs ``blender_manifest.toml`` beside ``__init__.py``), with the
``openvr`` wheel the manifest lists under ``wheels/``: downloaded once from PyPI (pinned version,
checked against its SHA-256) into ``.cache/wheels`` and bundled, so the installed extension never
runs pip.
"""
from __future__ import annotations

import glob
import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile

from .core.errors import AvatarGoError
from .core.files import make_folder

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


#: the wheels the manifest lists: (file name, SHA-256). openvr is pure Python (it carries
#: libopenvr_api for Windows, Linux and macOS), BSD-3-Clause, as is Valve's OpenVR SDK; python-osc
#: (the VMC protocol) is pure Python, public domain (the Unlicense).
WHEELS = (("openvr-2.12.1401-py3-none-any.whl", "ef761cef3162843a8025a7812d5e244fd94ab3a992ca8f5ef0d1b0188ad56cb3"),
          ("python_osc-1.10.2-py3-none-any.whl", "018b28e1cc06427c2c3d695f4e8d87d0caecfe604ff889acc45235cfd94183a2"))
WHEEL_CACHE = os.path.join(REPO, ".cache", "wheels")


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def fetch_wheels(cache: str = WHEEL_CACHE) -> list[str]:
    """The bundled wheels, downloaded from PyPI into ``cache`` when they are not there yet."""
    os.makedirs(cache, exist_ok=True)
    out = []
    for name, sha in WHEELS:
        path = os.path.join(cache, name)
        if not os.path.isfile(path) or _sha256(path) != sha:
            pkg, ver = name.split("-")[:2]
            r = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "download",
                    "--quiet",
                    "--disable-pip-version-check",
                    "--no-deps",
                    "--only-binary=:all:",
                    "-d",
                    cache,
                    f"{pkg}=={ver}",
                ],
                capture_output=True,
                text=True,
                check=False,
            )
            if r.returncode != 0 or not os.path.isfile(path):
                last = (r.stdout + r.stderr).strip().splitlines()
                raise AvatarGoError(f"cannot download {name} from PyPI ({last[-1] if last else 'no output'})")
            if _sha256(path) != sha:
                os.unlink(path)
                raise AvatarGoError(f"{name}: the download does not match its pinned SHA-256")
        out.append(path)
    return out


def stage(dst: str, manifest: str | None = None) -> str:
    """Copy the manifest, the add-on's code and its wheels into ``dst/avatargo``; return that folder."""
    root = os.path.join(dst, "avatargo")
    shutil.copytree(HERE, root, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    shutil.copy(manifest or os.path.join(REPO, "blender_manifest.toml"), os.path.join(root, "blender_manifest.toml"))
    os.makedirs(os.path.join(root, "wheels"), exist_ok=True)
    for w in fetch_wheels():
        shutil.copy(w, os.path.join(root, "wheels", os.path.basename(w)))
    return root


def validate(source: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, blender_ext_tool(), "validate", source], capture_output=True, text=True,
                          check=False)


def build(out_dir: str, manifest: str | None = None) -> str:
    """Validate and build the extension zip into ``out_dir``; returns the zip's path."""
    make_folder(out_dir)
    with tempfile.TemporaryDirectory() as tmp:
        src = stage(tmp, manifest)
        v = validate(src)
        if v.returncode != 0:
            raise AvatarGoError(f"the manifest does not validate: {(v.stdout + v.stderr).strip().splitlines()[-1]}")
        r = subprocess.run(
            [
                sys.executable,
                blender_ext_tool(),
                "build",
                "--source-dir",
                src,
                "--output-dir",
                os.path.abspath(out_dir),
            ],
            capture_output=True,
            text=True,
            check=False,
        )
        if r.returncode != 0:
            raise AvatarGoError(f"Blender's extension build failed: {(r.stdout + r.stderr).strip().splitlines()[-1]}")
    zips = sorted(glob.glob(os.path.join(out_dir, "avatargo-*.zip")), key=os.path.getmtime)
    if not zips:
        raise AvatarGoError(f"no extension zip was written to {out_dir}")
    return zips[-1]
