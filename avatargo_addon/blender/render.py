"""Pictures for animators: a few frames of a baked result rendered with Cycles on the CPU."""
from __future__ import annotations

import json
import os
import tempfile

import bpy
import numpy as np
from mathutils import Matrix, Quaternion, Vector

from ..core.fingers import controller_for
from . import rigio
from .meshes import capsule, material


def _setup_scene(size: tuple[int, int], samples: int) -> tuple[bpy.types.Object, bpy.types.Object]:
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    if hasattr(scene.cycles, "use_denoising"):
        scene.cycles.use_denoising = False
    scene.render.resolution_x, scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    world = bpy.data.worlds.new("AvatarGo demo") if scene.world is None else scene.world
    scene.world = world
    world.color = (0.55, 0.6, 0.68)
    if world.node_tree is None:  # Blender 4.5; in 5.0 worlds are node trees already
        world.use_nodes = True
    bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None) if world.node_tree else None
    if bg is not None:
        bg.inputs["Color"].default_value = (0.55, 0.6, 0.68, 1.0)
        bg.inputs["Strength"].default_value = 0.7
    bpy.ops.mesh.primitive_plane_add(size=40.0, location=(0, 0, 0))
    floor = bpy.context.active_object
    floor.data.materials.append(material("floor", (0.30, 0.32, 0.30, 1.0)))
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    sun.data.energy = 3.5
    sun.rotation_euler = (0.7, 0.15, 0.6)
    scene.collection.objects.link(sun)
    target = bpy.data.objects.new("look-at", None)
    scene.collection.objects.link(target)
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    cam.data.lens = 40
    scene.collection.objects.link(cam)
    con = cam.constraints.new("TRACK_TO")
    con.target = target
    con.track_axis, con.up_axis = "TRACK_NEGATIVE_Z", "UP_Y"
    scene.camera = cam
    return cam, target


def _device_markers() -> None:
    """Small boxes on the device empties so the devices show in the render, as in the paper's view."""
    mat = material("device", (0.1, 0.1, 0.12, 1.0))
    for e in [o for o in bpy.data.objects if o.get("avatargo_role")]:
        bpy.ops.mesh.primitive_cube_add(size=0.06)
        box = bpy.context.active_object
        box.data.materials.append(mat)
        box.parent = e
        box.location = (0, 0, 0)


def _label(cam: bpy.types.Object, text: str) -> bpy.types.Object:
    """A caption in the camera's top-left corner (a text object parented to the camera)."""
    curve = bpy.data.curves.new("label", "FONT")
    curve.body = text
    curve.size = 0.045
    ob = bpy.data.objects.new("label", curve)
    bpy.context.scene.collection.objects.link(ob)
    ob.parent = cam
    ob.location = (-0.33, 0.36, -1.0)
    ob.data.materials.append(material("label", (0.02, 0.02, 0.03, 1.0)))
    return ob


def render_frames(blend: str, frames: list[int], forward: np.ndarray, size=(360, 480), samples: int = 8,
                  label: str | None = None) -> np.ndarray:
    """Render ``frames`` of a retargeted .blend; returns the images side by side (H, W, 4) float.
    The first frame carries ``label`` in its corner."""
    with rigio.quiet():
        bpy.ops.wm.open_mainfile(filepath=blend, load_ui=False)
    rigio.fbx_light_shim()
    cam, target = _setup_scene(size, samples)
    _device_markers()
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    hips = json.loads(arm["avatargo_mapping"])["hips"]  # written by the retarget
    caption = _label(cam, label) if label else None
    right = np.cross(forward, [0, 0, 1.0])
    scene = bpy.context.scene
    tiles = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, f in enumerate(frames):
            scene.frame_set(f)
            h = np.array(arm.matrix_world) @ np.array(list(arm.pose.bones[hips].head) + [1.0])
            target.location = (h[0], h[1], 0.85)
            c = np.array([h[0], h[1], 1.05]) + 2.7 * forward + 1.1 * right
            cam.location = tuple(c)
            if caption is not None:
                caption.hide_render = k > 0  # the caption goes on the first frame only
            tiles.append(_render_pixels(os.path.join(tmp, f"f{k}.png"), size))
    return np.concatenate(tiles, axis=1)


def _render_pixels(path: str, size: tuple[int, int]) -> np.ndarray:
    """Render the scene's camera to ``path`` and return the image as float RGBA (H, W, 4)."""
    bpy.context.scene.render.filepath = path
    with rigio.quiet():
        bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path)
    px = np.array(img.pixels[:], dtype=np.float32).reshape(size[1], size[0], 4)
    bpy.data.images.remove(img)
    return px


def save_png(pixels: np.ndarray, path: str) -> None:
    """Write float RGBA pixels (H, W, 4), bottom row first as Blender stores them, to a PNG."""
    h, w = pixels.shape[:2]
    img = bpy.data.images.new("avatargo-picture", w, h, alpha=True)
    img.pixels.foreach_set(np.ascontiguousarray(pixels, dtype=np.float32).ravel())
    img.filepath_raw = path
    img.file_format = "PNG"
    img.save()
    bpy.data.images.remove(img)


VIEW_DISTANCE = 0.42  # metres from the controller to the close-up camera


def render_hand(blend: str, frames: list[int], side: str, labels: list[str] | None = None, view_from: int = 0,
                size=(480, 360), samples: int = 16) -> np.ndarray:
    """Close-ups of one hand around its controller at ``frames`` of a retargeted .blend, side by
    side: the controller's capsule drawn where the grip holds it (attached to the hand), the camera
    at the same place relative to the controller in every tile (chosen at ``frames[view_from]``)."""

    with rigio.quiet():
        bpy.ops.wm.open_mainfile(filepath=blend, load_ui=False)
    rigio.fbx_light_shim()
    cam, target = _setup_scene(size, samples)
    cam.data.lens = 60
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    grip = json.loads(arm["avatargo_grip"])
    hand = grip["hands"][side]
    ctrl = controller_for(grip["controller"])
    scene = bpy.context.scene
    for ob in bpy.data.objects:  # the file's own held controllers: this picture draws its own
        if ob.get("avatargo_held"):
            ob.hide_render = True
    cap = capsule(ctrl, "controller capsule", material("controller", (0.08, 0.08, 0.09, 1.0)))
    # aim at the hand on the handle: a little below the trigger, where the middle finger holds it
    aim = Vector(tuple(np.asarray(ctrl.a) + (ctrl.trigger_along + 0.03) * ctrl.axis))
    caption = _label(cam, "") if labels else None
    if caption is not None:  # close to the camera so that nothing in the scene stands in front of it
        caption.data.size = 0.0044
        caption.location = (-0.046, 0.036, -0.2)
    def place(frame: int):
        scene.frame_set(frame)
        mw = arm.matrix_world @ arm.pose.bones[hand["bone"]].matrix
        loc, rot, _ = mw.decompose()
        dev = Matrix.LocRotScale(loc + rot @ Vector(hand["position"]), rot @ Quaternion(hand["rotation"]), None)
        cap.matrix_world = dev
        target.location = dev @ aim
        return dev

    dev = place(frames[view_from])
    # the camera, in the controller's frame
    cam_dev = dev.inverted() @ Vector(tuple(_clear_view(arm, hand["bone"], dev, dev @ aim, side)))
    tiles = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, frame in enumerate(frames):
            cam.location = place(frame) @ cam_dev
            if caption is not None:
                caption.data.body = labels[k]
            tiles.append(_render_pixels(os.path.join(tmp, f"hand{k}.png"), size))
    return np.concatenate(tiles, axis=1)


def _clear_view(arm, hand_bone: str, dev, centre, side: str) -> np.ndarray:
    """A camera position looking at ``centre`` from the fingers' side of the handle: of 25 views
    around that side, the one that sees the most fingertips (a ray from the camera to a fingertip
    first meets the scene within 2 cm of it: no body part, no handle in front), then the one whose
    line of sight to the hand passes farthest from the other bones."""

    scene = bpy.context.scene
    mwn = np.array(arm.matrix_world)
    hand = arm.pose.bones[hand_bone]
    own = {hand_bone} | {c.name for c in hand.children_recursive}
    others = np.array([(mwn @ np.append(np.array(pb.head), 1.0))[:3] for pb in arm.pose.bones if pb.name not in own])
    tips = [Vector(tuple((mwn @ np.append(np.array(pb.tail), 1.0))[:3]))
            for pb in hand.children_recursive if not pb.children]
    c = np.array(centre)
    R = np.array(dev.to_3x3())
    fingers_side = -R[:, 0] if side == "right" else R[:, 0]
    depsgraph = bpy.context.evaluated_depsgraph_get()

    def seen(origin: Vector, point: Vector, near: float) -> bool:
        ray = point - origin
        hit, loc, *_ = scene.ray_cast(depsgraph, origin, ray.normalized(), distance=ray.length + near)
        return not hit or (loc - point).length <= near

    best, best_score = None, -np.inf
    for u in np.linspace(-1.0, 1.0, 5):
        for v in np.linspace(-1.0, 1.0, 5):
            d = fingers_side + u * R[:, 2] + v * R[:, 1] * 0.5 + 0.3 * np.array([0.0, 0.0, 1.0])
            d /= np.linalg.norm(d)
            cam_p = c + VIEW_DISTANCE * d
            seg = cam_p - c
            a = np.clip(((others - c) @ seg) / (seg @ seg), 0.0, 1.0)
            clearance = float(np.min(np.linalg.norm(others - (c + a[:, None] * seg), axis=1)))
            origin = Vector(tuple(cam_p))
            score = clearance - 0.02 * abs(u) - 0.02 * abs(v)  # the straight view when it is as good
            score += sum(seen(origin, t, 0.02) for t in tips)  # each fingertip seen outweighs clearance
            if not seen(origin, centre, 0.09):
                score -= 10.0  # something stands between the camera and the hand
            if score > best_score:
                best, best_score = cam_p, score
    return best
