"""A person walking into the avatar this tool shows (no bpy): the synthesiser's two passes.

:mod:`.synth` needs the avatar to walk into, and takes it only from the tool's public result, as a
user sees it: pass 1 synthesises the performer's T-pose and press (it then stays in place), the tool
calibrates that log on ``rig`` like ``avatargo retarget`` does and shows its mannequin (the
report's ``mannequin``); pass 2 is the same person (same seed: the T-pose part is the same, sample
for sample) walking into that mannequin.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .batch import calibrate, sample_devices
from .bvh import BvhClip, guess_unit, rig_from_bvh
from .calibration import shown_joints
from .logio import TrackerLog
from .skeleton import Rig, compute_tpose
from .solve import prepare, solve
from .synth import PERFECT, REALISTIC, T_BLEND1, Misfit, Performer, elbow_swivel, synthesize


def walk_in_log(clip: BvhClip, rig: Rig, scale: float | None = None, misfit: Misfit = PERFECT,
                **synth_args: Any) -> TrackerLog:
    """The log of ``clip``'s performer walking into ``rig`` as the tool shows it (at ``scale``, else
    the eye-height rule), with ``misfit``; ``synth_args`` go to :func:`.synth.synthesize`."""
    if rig.hmap is None:
        rig.map()
    tpose = compute_tpose(rig)
    first = synthesize(clip, **synth_args)
    calib = calibrate(first, rig, tpose, scale=scale)
    shown = shown_joints(rig, tpose, calib.placement)
    log = synthesize(clip, mannequin=shown, misfit=misfit, **synth_args)
    log.meta["walked_into"] = f"{rig.name} at scale {calib.scale:.5g}"
    return log


def performer_avatar(clip: BvhClip) -> Rig:
    """The performer's own body as an avatar, for measuring: its skeleton, with its floor where the
    performer stands (as a mesh's soles would give it), mapped."""
    rig = rig_from_bvh(clip, guess_unit(clip)[1], name=f"{clip.path.split('/')[-1] if clip.path else 'clip'} (own)")
    pf = Performer.of(clip)
    rig.floor = float(rig.rest_pos[0, 2] - pf.tpose[0, 2])
    rig.map()
    return rig


def walked_in_elbow_swivel(clip: BvhClip, rig: Rig, misfit: Misfit = REALISTIC, seed: int = 1,
                           max_seconds: float = 20.0) -> dict:
    """``clip``'s performer walks into ``rig`` (mapped) with ``misfit``; the tool calibrates and
    solves the clip (30 fps); :func:`.synth.elbow_swivel` of the avatar's arms against the
    performer's. For measuring only (the benchmark and the tests)."""
    tp = compute_tpose(rig)
    log = walk_in_log(clip, rig, misfit=misfit, seed=seed, max_seconds=max_seconds)
    cal = calibrate(log, rig, tp)
    times = np.arange(T_BLEND1 + 0.05, log.t1 - 0.1, 1 / 30)
    P, Q, _ = sample_devices(log, cal, times)
    pos = solve(prepare(rig, tp, cal), P, Q).pos
    arm = {f"{s}_{b}": pos[:, rig.idx(f"{s}_{b}")] for s in ("left", "right")
           for b in ("upper_arm", "lower_arm", "hand")}
    return elbow_swivel(log, clip, arm, times)
