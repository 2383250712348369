"""Blender's own evaluation as the judge of a result: where Blender puts the end effectors (hips,
ankles, wrists, head) once the pose is written, against where the solve put them.

The solve's forward kinematics agrees with itself by construction; what a user sees is what Blender
evaluates from the written ``matrix_basis`` (a baked action, or the live bulk write), through the
rig's own hierarchy, connections, inheritance flags and constraints. Any difference above
:data:`WARN_MM` is a bug or a rig this tool does not handle, and is said so.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core.devices import DEVICE_ROLES, EFFECTOR_OF, JOINT_OF
from ..core.skeleton import Rig
from ..core.solve import Pose

#: every frame of a bake up to this many is evaluated; longer bakes are sampled to this many (and
#: the capture frame)
ALL_FRAMES = 600
#: a difference above this (mm) is reported as a warning
WARN_MM = 1.0


def check_frames(frames: int, capture_frame: int | None) -> np.ndarray:
    """The 1-based frames of a bake of ``frames`` frames to evaluate: all of them, or an even
    sample of :data:`ALL_FRAMES`, always with the capture frame."""
    if frames <= ALL_FRAMES:
        out = np.arange(1, frames + 1)
    else:
        out = np.unique(np.linspace(1, frames, ALL_FRAMES).round().astype(np.int64))
    if capture_frame is not None and 1 <= capture_frame <= frames:
        out = np.union1d(out, [capture_frame])
    return out


def effector_bones(rig: Rig) -> list[int]:
    """The bones whose heads are the end effectors, in :data:`DEVICE_ROLES` order."""
    return [rig.idx(JOINT_OF[r]) for r in DEVICE_ROLES]


def evaluated_heads(arm, bones: list[int], rig: Rig) -> np.ndarray:
    """World positions (len(bones), 3) of the bone heads in Blender's current evaluation of ``arm``
    (a virtual wrist's head is its forearm's tail)."""
    mw = np.array(arm.matrix_world, dtype=np.float64)
    return armature_heads(arm, bones, rig) @ mw[:3, :3].T + mw[:3, 3]


def armature_heads(arm, bones: list[int], rig: Rig) -> np.ndarray:
    """:func:`evaluated_heads` in the armature's own space."""
    pb = arm.pose.bones
    buf = np.empty(len(pb) * 3, dtype=np.float32)
    pb.foreach_get("head", buf)
    pts = buf.reshape(-1, 3).astype(np.float64)
    if max(bones) >= rig.n_real:
        tails = np.empty(len(pb) * 3, dtype=np.float32)
        pb.foreach_get("tail", tails)
        pts = np.concatenate((pts, tails.reshape(-1, 3)[rig.parents[rig.n_real:]]))
    return pts[bones]


def summary(errors_m: np.ndarray, frames: np.ndarray) -> dict:
    """Per effector (report names) the mean and max difference in mm over ``frames``, and the worst."""
    mm = np.asarray(errors_m) * 1000.0  # (n, 6)
    names = [EFFECTOR_OF[r] for r in DEVICE_ROLES]
    k = np.unravel_index(int(np.argmax(mm)), mm.shape)
    return {"frames": len(frames), "mean_mm": {n: round(float(mm[:, j].mean()), 4) for j, n in enumerate(names)},
            "max_mm": {n: round(float(mm[:, j].max()), 4) for j, n in enumerate(names)},
            "worst": {"effector": names[k[1]], "frame": int(frames[k[0]]), "mm": round(float(mm[k]), 4)}}


def check_bake(arm, rig: Rig, pose: Pose, capture_frame: int | None, start: int = 1) -> dict:
    """Evaluate the action baked on ``arm`` (scene frame ``start`` = the pose's first frame;
    ``capture_frame`` counts from 1 there) with ``frame_set`` on :func:`check_frames` and compare
    with the solve; the frames reported are the scene's. Leaves the scene at its current frame."""
    scene = bpy.context.scene
    keep = scene.frame_current
    F = pose.hips_pos.shape[0]
    frames = check_frames(F, capture_frame)
    bones = effector_bones(rig)
    want = pose[frames - 1].heads(bones)
    local = np.empty_like(want)
    mw = np.empty((frames.size, 4, 4))
    for k, f in enumerate(frames):
        scene.frame_set(int(f) + start - 1)
        local[k] = armature_heads(arm, bones, rig)
        mw[k] = np.array(arm.matrix_world, dtype=np.float64)
    scene.frame_set(keep)
    got = np.einsum("fij,fbj->fbi", mw[:, :3, :3], local) + mw[:, None, :3, 3]
    if not np.allclose(mw, mw[0], rtol=0.0, atol=1e-6):
        # the armature itself moves over the take (an animated parent, its own constraints or
        # drivers): its bones are judged where they are on it, against the solve's world carried
        # by the armature where the solve had it; how far it moves is said apart
        m0 = pose.setup.out_matrix
        on_it = local @ m0[:3, :3].T + m0[:3, 3]
        out = summary(np.linalg.norm(on_it - want, axis=-1), frames + start - 1)
        moved = np.linalg.norm(got - on_it, axis=-1).max(axis=1)
        k = int(np.argmax(moved))
        out["armature_moves"] = {"mm": round(float(moved[k] * 1000.0), 1), "frame": int(frames[k] + start - 1),
                                 "parent": arm.parent.name if arm.parent is not None else None}
        return out
    return summary(np.linalg.norm(got - want, axis=-1), frames + start - 1)


def check_now(arm, rig: Rig, pose: Pose) -> dict:
    """The live case: the pose just written with ``foreach_set`` (one frame), after one depsgraph
    update."""
    bpy.context.view_layer.update()
    bones = effector_bones(rig)
    got = evaluated_heads(arm, bones, rig)
    return summary(np.linalg.norm(got - pose.heads(bones)[0], axis=-1)[None], np.array([0]))


def warning(check: dict) -> str | None:
    """A one-line warning when Blender's evaluation differs by more than :data:`WARN_MM`, or the
    armature itself moves over the take, else None."""
    w, m = check["worst"], check.get("armature_moves")
    lines = []
    if m is not None:
        what = f"its parent {m['parent']} moves, or its own" if m["parent"] else "its own"
        lines.append(f"the armature moves over the take (up to {m['mm']:.0f} mm, at frame {m['frame']}: {what} "
                     "constraints or drivers move it): the take rides on it, as if the room moved with it; clear its "
                     "parent (Alt+P, Keep Transform) or its animation to keep the avatar where the person is")
    if w["mm"] > WARN_MM:
        lines.append(f"Blender's evaluation differs from the solve by {w['mm']:.1f} mm at the "
                     f"{w['effector'].replace('_', ' ')} (frame {w['frame']}): the rig has something this tool does "
                     "not handle (constraints or drivers)")
    return "; ".join(lines) or None
