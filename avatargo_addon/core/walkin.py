"""A person walking into the avatar this tool shows (no bpy): the synthesiser's two passes.

:mod:`.synth` needs the avatar to walk into, and takes it only from the tool's public result, as a
user sees it: pass 1 synthesises the performer's T-pose and press (it then stays in place), the tool
calibrates that log on ``rig`` like ``avatargo retarget`` does and shows its mannequin (the
report's ``mannequin``); pass 2 is the same person (same seed: the T-pose part is the same, sample
for sample) walking into that mannequin.
"""
from __future__ import annotations

from typing import Any

from .batch import calibrate
from .bvh import BvhClip, guess_unit, rig_from_bvh
from .calibration import shown_joints
from .logio import TrackerLog
from .skeleton import Rig, compute_tpose
from .synth import PERFECT, Misfit, Performer, synthesize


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
