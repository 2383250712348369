"""The Blender extension: manifest validation, build, install, enable, register/unregister, operators."""
import os
import subprocess
import sys
import textwrap

import pytest
from conftest import RIGS, ROOT


@pytest.fixture(scope="module")
def zip_path(tmp_path_factory):
    from avatargo_addon.extension import build

    return build(str(tmp_path_factory.mktemp("dist")))


def test_manifest_validates_and_a_broken_one_does_not(tmp_path):
    from avatargo_addon.extension import stage, validate

    ok = validate(stage(str(tmp_path / "good")))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    bad = tmp_path / "bad_manifest.toml"
    bad.write_text(
        open(os.path.join(ROOT, "blender_manifest.toml"))
        .read()
        .replace('tagline = "', 'tagline = "A tagline far too long for Blender, which allows at most sixty-four. ')
    )
    r = validate(stage(str(tmp_path / "bad"), str(bad)))
    assert r.returncode != 0


def test_cli_builds_the_zip(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "avatargo_addon", "build-extension", "-o", str(tmp_path)],
        check=False,
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith(".zip") and os.path.isfile(r.stdout.strip())


SCRIPT = textwrap.dedent("""
    import sys, bpy, addon_utils
    zip_path, rig, log = sys.argv[-3:]
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    mod = "bl_ext.user_default.avatargo"
    assert mod in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
    assert hasattr(bpy.types, "AVATARGO_PT_main") and bpy.types.AVATARGO_PT_main.bl_category == "AvatarGo"
    assert bpy.types.AVATARGO_PT_main.bl_region_type == "UI" and bpy.types.AVATARGO_PT_main.bl_space_type == "VIEW_3D"
    for _ in range(2):
        bpy.ops.preferences.addon_disable(module=mod)
        assert not hasattr(bpy.types, "AVATARGO_PT_main")
        bpy.ops.preferences.addon_enable(module=mod)
        assert hasattr(bpy.types, "AVATARGO_PT_main")
    bpy.ops.wm.read_homefile(use_empty=True)
    # openvr comes from the bundled wheel, installed beside the extension (no pip at run time)
    import glob, os
    ext = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions")
    for pkg, wheel in (("openvr", "openvr-*.whl"), ("pythonosc", "python_osc-*.whl")):
        found = [d for d, _, files in os.walk(ext)
                 if d.endswith(os.path.join("site-packages", pkg)) and "__init__.py" in files]
        assert found, (pkg, [d for d, _, _ in os.walk(ext)])
        assert glob.glob(os.path.join(ext, "user_default", "avatargo", "wheels", wheel)), wheel
    import tomllib
    with open(os.path.join(ext, "user_default", "avatargo", "blender_manifest.toml"), "rb") as fh:
        assert "VMC" in tomllib.load(fh)["permissions"]["network"]
    for name in ("AVATARGO_PT_avatar", "AVATARGO_PT_devices", "AVATARGO_PT_walkin", "AVATARGO_PT_drive",
                 "AVATARGO_PT_record"):
        assert getattr(bpy.types, name).bl_parent_id == "AVATARGO_PT_main", name
    assert bpy.ops.avatargo.import_avatar(filepath=rig) == {"FINISHED"}
    arm = bpy.context.active_object
    assert arm.type == "ARMATURE" and "avatargo_mapping" in arm
    assert arm["avatargo_fingers"] == "left 15, right 15", arm["avatargo_fingers"]
    assert bpy.ops.avatargo.retarget_log(filepath=log) == {"FINISHED"}
    act = arm.animation_data.action
    assert act is not None and abs(act.frame_range[1] - act.frame_range[0]) > 100
    assert bpy.context.scene.render.fps == 24  # the user's scene is left as it was
    bpy.context.scene.frame_set(int(act.frame_range[1]) - 20)  # the fingers hold the controller
    curl = sum(arm.pose.bones[f"mixamorig:RightHandMiddle{k}"].rotation_quaternion.angle for k in (1, 2, 3))
    assert curl > 1.0, curl  # the middle finger wraps the handle (radians over its three joints)
    res = bpy.ops.avatargo.retarget_log(filepath=log, fingers=False, controller="INDEX", grip_fit="palm")
    assert res == {"FINISHED"}
    try:  # an operator that reports an error raises in Python; in the UI the user sees the report
        bpy.ops.avatargo.retarget_log(filepath=log + ".missing")
        raise AssertionError("no error reported")
    except RuntimeError as exc:
        assert "cannot read" in str(exc), exc
    # the live session from the installed package: SteamVR is not here, so a plain message
    import importlib
    props = importlib.import_module(mod + ".blender.props")
    ops = importlib.import_module(mod + ".blender.live_ops")
    bpy.context.scene.avatargo.source = "STEAMVR"
    try:
        bpy.ops.avatargo.session()
        raise AssertionError("connected to a SteamVR that is not here")
    except RuntimeError as exc:
        assert "SteamVR is not installed" in str(exc), exc
    assert "SteamVR is not installed" in props.STATE.message and props.STATE.driver is None
    # a replay session; user data (presets) go to the extension's own user folder
    bpy.context.scene.avatargo.source = "REPLAY"
    bpy.context.scene.avatargo.replay_path = log
    assert bpy.ops.avatargo.session() == {"FINISHED"} and props.STATE.driver is not None
    presets = ops.user_dir("presets")
    assert presets.startswith(os.environ["BLENDER_USER_RESOURCES"]) and "avatargo" in presets, presets
    assert bpy.ops.avatargo.session_stop() == {"FINISHED"} and props.STATE.driver is None
    for _ in range(2):
        bpy.ops.preferences.addon_disable(module=mod)
        bpy.ops.preferences.addon_enable(module=mod)
    print("EXTENSION-OK")
""")


def test_zip_installs_enables_and_runs_the_same_code_as_the_cli(tmp_path, zip_path, cmu_log_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    script = tmp_path / "check.py"
    script.write_text(SCRIPT)
    # run from a folder where the repository's own package is not importable: the installed copy is used
    r = subprocess.run(
        [sys.executable, str(script), zip_path, RIGS["mixamo"], cmu_log_path],
        check=False,
        capture_output=True,
        text=True,
        cwd=str(tmp_path),
        env=env,
        timeout=600,
    )
    assert "EXTENSION-OK" in r.stdout, r.stdout[-3000:] + r.stderr[-3000:]
