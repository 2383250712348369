"""Device poses at arbitrary times (no bpy): lerp/slerp between valid samples, hold on gaps.

Everything here works in Blender world space (see :mod:`.conventions`) on a :class:`PoseTrack`: a
log's :class:`~.logio.DeviceTrack` converts once (:meth:`~.logio.DeviceTrack.in_blender`), and the
live rings (:mod:`.rings`) keep their samples in Blender space already, so batch and live sample
the same way from the same numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import rotations as rq

#: a press is one instant; its pose is the mean over the still moment before it (seconds)
MEAN_WINDOW_S = 0.2
#: a device without a valid sample for longer than this (seconds: no rows, or rows marked valid=0)
#: was lost; SteamVR's own occlusion hiccups are shorter. The log's warnings name such stretches,
#: and a T-pose or a capture is never taken from a device lost at that moment (:func:`untracked_at`)
LOST_S = 0.5


@dataclass
class PoseTrack:
    """One device's samples in time order, Blender world space: times ``t`` (n,) in seconds,
    positions ``p`` (n, 3) in metres, orientations ``q`` (n, 4) (w, x, y, z), ``valid`` (n,) bool
    and ``trigger`` (n,) in 0..1 (NaN: none; None: the device has no trigger column)."""

    id: str
    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    valid: np.ndarray
    trigger: np.ndarray | None = None


def sample_track(track: PoseTrack, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose of ``track`` at ``times`` (F,): positions (F, 3), quaternions (F, 4), held (F,) bool.

    Between two valid samples the pose is interpolated (lerp, slerp). Where the latest sample at or
    before a time is invalid (``valid=0``), the device's last valid pose is held and ``held`` is True.
    Before the first valid sample the first valid pose is used (also ``held``).
    """
    times = np.asarray(times, dtype=np.float64)
    F = times.shape[0]
    ok = np.nonzero(track.valid)[0]
    if ok.size == 0:
        raise ValueError(f"device '{track.id}' has no valid sample")
    p_all, q_all, t = track.p, track.q, track.t
    i = np.searchsorted(t, times, side="right") - 1  # last sample at or before each time
    # index of the last valid sample at or before each sample index
    last_valid = np.full(t.shape[0], -1, dtype=np.int64)
    last_valid[ok] = ok
    last_valid = np.maximum.accumulate(last_valid)
    held = np.zeros(F, dtype=bool)
    p = np.empty((F, 3))
    q = np.empty((F, 4))
    before = i < 0
    ic = np.clip(i, 0, t.shape[0] - 1)
    j = np.minimum(ic + 1, t.shape[0] - 1)
    interp = (~before) & track.valid[ic] & track.valid[j] & (j > ic)
    # interpolated frames
    dt = np.where(interp, t[j] - t[ic], 1.0)
    a = np.where(interp, np.clip((times - t[ic]) / np.where(dt > 0, dt, 1.0), 0.0, 1.0), 0.0)
    p[:] = p_all[ic] + a[:, None] * (p_all[j] - p_all[ic])
    q[:] = rq.qslerp(q_all[ic], q_all[j], a)
    # exactly on (or after the last) valid sample: that sample
    exact = (~before) & track.valid[ic] & ~interp
    p[exact] = p_all[ic[exact]]
    q[exact] = q_all[ic[exact]]
    # invalid latest sample: hold the last valid one
    hold = (~before) & ~track.valid[ic]
    lv = last_valid[ic]
    hold_ok = hold & (lv >= 0)
    p[hold_ok] = p_all[lv[hold_ok]]
    q[hold_ok] = q_all[lv[hold_ok]]
    first = before | (hold & (lv < 0))
    p[first] = p_all[ok[0]]
    q[first] = q_all[ok[0]]
    held[hold | first] = True
    return p, q, held


def mean_pose(track: PoseTrack, t: float, window: float = MEAN_WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """Average pose over the valid samples in ``[t - window, t]`` (at least the pose at ``t``).

    A press is a single instant, but trackers jitter by millimetres: averaging the still moment
    before the press makes the capture less noisy than the single frame the original used.
    """
    sel = track.valid & (track.t >= t - window) & (track.t <= t)
    if sel.sum() >= 2:
        return track.p[sel].mean(axis=0), rq.qaverage(track.q[sel])
    p, q, _ = sample_track(track, np.array([t]))
    return p[0], q[0]


def untracked_at(track: PoseTrack, t: float, window: float = MEAN_WINDOW_S) -> tuple[float, float] | None:
    """None when ``track`` was tracked at ``t``: two valid samples in the moment before it (what
    :func:`mean_pose` averages), or valid samples either side of it no further apart than
    :data:`LOST_S` (or 2.5 of the device's own interval, for a device sampled slowly), a hiccup
    interpolated over. Else the stretch around ``t`` without a valid sample: the last valid
    sample's time before it and the first after (-inf, inf where there is none)."""
    tv = track.t[track.valid]
    if np.count_nonzero((tv >= t - window) & (tv <= t)) >= 2:
        return None
    i = int(np.searchsorted(tv, t, side="right"))
    before = float(tv[i - 1]) if i > 0 else -math.inf
    after = float(tv[i]) if i < tv.size else math.inf
    longest = max(LOST_S, 2.5 * float(np.median(np.diff(tv)))) if tv.size > 1 else LOST_S
    return None if after - before <= longest else (before, after)


def sample_trigger(track: PoseTrack, times: np.ndarray) -> np.ndarray:
    """The trigger value at ``times`` (F,), linearly interpolated between valid samples that carry
    one (held before the first and after the last); NaN everywhere when the track has none."""
    times = np.asarray(times, dtype=np.float64)
    if track.trigger is None:
        return np.full(times.shape, np.nan)
    ok = track.valid & ~np.isnan(track.trigger)
    if not ok.any():
        return np.full(times.shape, np.nan)
    return np.interp(times, track.t[ok], np.clip(track.trigger[ok], 0.0, 1.0))
