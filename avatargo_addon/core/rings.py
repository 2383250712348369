"""The live session's samples (no bpy): one ring per device, in Blender space, and the sampling of
the six role devices at a moment, exactly as batch samples a log.

Samples arrive in SteamVR space (the log's) and are converted once, on the way in; everything that
reads the rings (the per-tick sampling, the walk-in's means through :class:`~.sampling.PoseTrack`,
the device empties) reads Blender space.
"""
from __future__ import annotations

import math

import numpy as np

from . import rotations as rq
from .conventions import vr_to_blender_pos, vr_to_blender_quat
from .devices import DEVICE_ROLES, HAND_ROWS
from .sampling import PoseTrack
from .sources import Samples

RING = 512  # samples kept per device (5.7 s at 90 Hz): the calibration means and the interpolation
WINDOW = 32  # newest samples per device the general sampling looks at (held poses, sparse triggers)
#: a role device that has sent nothing for this long (seconds of source time) is left out of the
#: solve time and held at its last pose, while the others keep driving the avatar
STALE_S = 0.25
#: with prediction, a device behind the moment solved is extrapolated at most this far (seconds)
#: past its newest sample (about three samples at 90 Hz); further, it holds
PREDICT_MAX_S = 0.035


class DeviceRings:
    """Per device row (the source's device order): the newest :data:`RING` samples' times ``t``,
    positions ``p`` (Blender space), orientations ``q``, validity ``v`` and triggers ``trig``, and
    ``count``, how many samples each device has sent in all."""

    def __init__(self, devices: int = 0) -> None:
        self.t = np.full((0, RING), -np.inf)
        self.p = np.zeros((0, RING, 3))
        self.q = np.zeros((0, RING, 4))
        self.v = np.zeros((0, RING), dtype=bool)
        self.trig = np.full((0, RING), np.nan)
        self.arr = np.zeros((0, RING))  # when each sample arrived (time.perf_counter)
        self.count = np.zeros(0, dtype=np.int64)
        self.grow(devices)
        self._back = np.arange(WINDOW)[None, :]
        self._r6 = np.arange(len(DEVICE_ROLES))
        self._hand_roles = list(HAND_ROWS)
        self._hk = np.arange(len(HAND_ROWS))
        self.role_rows = np.zeros(0, dtype=np.int64)
        self.last_keep = np.zeros(0, dtype=bool)
        self._hand_rows = np.zeros((0, 1), dtype=np.int64)

    @property
    def devices(self) -> int:
        return int(self.count.shape[0])

    def grow(self, devices: int) -> None:
        """Room for ``devices`` devices (grown, never shrunk, as devices appear)."""
        D = self.devices
        if devices <= D:
            return
        n = devices - D
        self.t = np.concatenate((self.t, np.full((n, RING), -np.inf)))
        self.p = np.concatenate((self.p, np.zeros((n, RING, 3))))
        self.q = np.concatenate((self.q, np.tile(rq.IDENTITY, (n, RING, 1))))
        self.v = np.concatenate((self.v, np.zeros((n, RING), dtype=bool)))
        self.trig = np.concatenate((self.trig, np.full((n, RING), np.nan)))
        self.arr = np.concatenate((self.arr, np.zeros((n, RING))))
        self.count = np.concatenate((self.count, np.zeros(n, dtype=np.int64)))

    def ingest(self, s: Samples) -> tuple[Samples, int]:
        """Store a batch; samples not newer than their device's last one are dropped. Returns the
        samples kept (SteamVR space, as they came) and how many were dropped."""
        dev = s.dev
        last = self.t[dev, (self.count[dev] - 1) % RING]
        keep = s.t > last
        repeats = s.n > 1 and len(set(dev.tolist())) < s.n
        if repeats:  # within a batch, each device's samples must also move forward
            same = dev[:, None] == dev[None, :]
            earlier = np.tril(same, -1)
            prev_t = np.where(earlier, s.t[None, :], -np.inf).max(axis=1)
            keep &= s.t > prev_t
        dropped = int((~keep).sum())
        self.last_keep = keep  # which samples of the batch were stored
        if dropped:
            s = s.select(keep)
            dev = s.dev
        if s.n == 0:
            return s, dropped
        slot = self.count[dev]
        if repeats:  # the k-th sample of a device in this batch goes k places further
            slot = slot + np.tril(dev[:, None] == dev[None, :], -1).sum(axis=1)
        slot = slot % RING
        self.t[dev, slot] = s.t
        self.p[dev, slot] = vr_to_blender_pos(s.p)
        self.q[dev, slot] = vr_to_blender_quat(s.q)
        self.v[dev, slot] = s.valid
        self.trig[dev, slot] = s.trigger
        self.arr[dev, slot] = s.arrived
        self.count += np.bincount(dev, minlength=self.count.shape[0])
        return s, dropped

    # --- one device ------------------------------------------------------------------------------
    def newest(self, row: int) -> float:
        """Source time of device ``row``'s newest sample (-inf before its first)."""
        return float(self.t[row, (self.count[row] - 1) % RING]) if self.count[row] else -math.inf

    def latest(self, row: int) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """Device ``row``'s newest sample (Blender space position, quaternion, valid), or None."""
        if row >= self.devices or not self.count[row]:
            return None
        k = (self.count[row] - 1) % RING
        return self.p[row, k], self.q[row, k], bool(self.v[row, k])

    def track(self, row: int, device_id: str) -> PoseTrack:
        """The samples kept for device ``row`` as a track in time order (Blender space)."""
        n = int(min(self.count[row], RING))
        idx = (np.arange(self.count[row] - n, self.count[row])) % RING
        return PoseTrack(device_id, self.t[row, idx], self.p[row, idx], self.q[row, idx], self.v[row, idx],
                         self.trig[row, idx])

    def newest_times(self) -> np.ndarray:
        """(D,) every device's newest sample time (-inf for a device that sent nothing)."""
        out = self.t[np.arange(self.devices), (self.count - 1) % RING]
        return np.where(self.count > 0, out, -np.inf)

    # --- the six role devices ----------------------------------------------------------------------
    def use_roles(self, role_rows: np.ndarray) -> None:
        """The device row of each of :data:`DEVICE_ROLES` (from the calibration)."""
        self.role_rows = np.asarray(role_rows, dtype=np.int64)
        self._hand_rows = self.role_rows[self._hand_roles][:, None]

    def solve_time(self, gone: np.ndarray, predict: bool = False) -> tuple[float, np.ndarray]:
        """The newest moment all six role devices have reached (with ``predict``: the newest any has
        reached), and which role devices are left out: those that have sent nothing for
        :data:`STALE_S` and those in ``gone`` (6,) (disconnected): they hold their last pose (all of
        them stale counts as none)."""
        rows = self.role_rows
        newest = self.t[rows, (self.count[rows] - 1) % RING]
        stale = (newest < newest.max() - STALE_S) | gone
        if stale.all():
            stale[:] = False
        return float(newest[~stale].max() if predict else newest[~stale].min()), stale

    def arrivals_at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(6,) the newest sample at or before source time ``t`` of each role device: when it
        arrived (``time.perf_counter``) and its time; and how far (seconds) the newest sample of any
        role device is ahead of ``t`` (what solving the moment all six have reached costs)."""
        rows = self.role_rows
        idx = (self.count[rows][:, None] - 1 - self._back) % RING
        tt = self.t[rows[:, None], idx]
        at = np.argmax(tt <= t, axis=1)
        return self.arr[rows, idx[self._r6, at]], tt[self._r6, at], float(tt[:, 0].max() - t)

    def sample_at(self, t: float, predict: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The six role devices at source time ``t`` (Blender space), as batch samples a log:
        (1, 6, 3), (1, 6, 4), (1, 6) triggers (NaN: none) and (6,) held. The last two samples of
        each device settle almost every tick; lost tracking and sparse triggers look further back.
        With ``predict``, a device whose newest sample is before ``t`` is extrapolated from its last
        two (lerp and slerp past the newest, at most :data:`PREDICT_MAX_S`) instead of held."""
        out = self._sample_last_two(t, predict)
        return out if out is not None else self._sample(t)

    def _sample_last_two(self, t: float, predict: bool = False):
        """The common case: every device's newest sample is at ``t`` (exact) or just after it, the
        one before at or before ``t``, and the samples used are valid and carry their triggers."""
        rows = self.role_rows
        c = self.count[rows]
        i0 = (c - 1) % RING
        i1 = (c - 2) % RING
        t0, t1 = self.t[rows, i0], self.t[rows, i1]
        v0, v1 = self.v[rows, i0], self.v[rows, i1]
        exact = t0 <= t
        interp = ~exact & v0
        if not ((exact & v0) | (~exact & (t1 <= t) & v1)).all():
            return None  # lost tracking at t, or a device more than one sample ahead
        ahead = exact & (t0 < t) & v1 & (t1 < t0) if predict else np.zeros(rows.size, dtype=bool)
        if ahead.any():  # extrapolate from the sample before the newest, past it
            interp = interp | ahead
        tt = np.where(ahead, np.minimum(t, t0 + PREDICT_MAX_S), t)
        a = np.where(interp, (tt - t1) / np.where(interp, t0 - t1, 1.0), 0.0)
        use = np.where(exact & ~ahead, i0, i1)  # the sample at or before t
        p = self.p[rows, use]
        q = self.q[rows, use]
        if interp.any():
            p = p + a[:, None] * (self.p[rows, i0] - p)
            q = np.where(interp[:, None], rq.qslerp(q, self.q[rows, i0], a), q)
        trig = np.full(rows.size, np.nan)
        h = self._hand_roles
        hr = self._hand_rows[:, 0]
        tr_use, tr_new = self.trig[hr, use[h]], self.trig[hr, i0[h]]
        ih = interp[h]
        if not (np.isfinite(tr_use).all() and (np.isfinite(tr_new) | ~ih).all()):
            return None  # a trigger missing around t: batch interpolates over the ones that exist
        v_use = np.minimum(np.maximum(tr_use, 0.0), 1.0)  # (np.clip costs twice this on six values)
        v_new = np.minimum(np.maximum(tr_new, 0.0), 1.0)
        trig[h] = np.minimum(np.maximum(np.where(ih, v_use + a[h] * (v_new - v_use), v_use), 0.0), 1.0)
        return p[None], q[None], trig[None], np.zeros(rows.size, dtype=bool)

    def _sample(self, t: float):
        """The general case: the newest WINDOW samples of each device."""
        back = self._back
        rows = self.role_rows
        idx = (self.count[rows][:, None] - 1 - back) % RING  # newest first
        tt = self.t[rows[:, None], idx]
        vv = self.v[rows[:, None], idx]
        le = tt <= t
        at = np.argmax(le, axis=1)  # the latest sample at or before t
        r6 = self._r6
        vi = vv[r6, at]
        nxt = np.maximum(at - 1, 0)
        ti, tj = tt[r6, at], tt[r6, nxt]
        interp = vi & vv[r6, nxt] & (nxt < at)
        a = np.where(interp, np.clip((t - ti) / np.where(tj > ti, tj - ti, 1.0), 0.0, 1.0), 0.0)
        held = ~vi
        i_use = at
        if held.any():  # the last valid sample at or before t is held
            ok = vv & (back >= at[:, None])
            i_use = np.where(held, np.where(ok.any(axis=1), np.argmax(ok, axis=1), at), at)
        ri = idx[r6, i_use]
        p = self.p[rows, ri]
        q = self.q[rows, ri]
        if interp.any():
            rj = idx[r6, nxt]
            pj = self.p[rows, rj]
            qj = self.q[rows, rj]
            p = p + a[:, None] * (pj - p)
            q = np.where(interp[:, None], rq.qslerp(q, qj, a), q)
        trig = np.full(rows.size, np.nan)
        h = self._hand_roles
        tr = self.trig[self._hand_rows, idx[h]]
        fin = vv[h] & np.isfinite(tr)
        hk = self._hk
        at_h, nx_h = at[h], nxt[h]
        if fin[hk, at_h].all() and (fin[hk, nx_h] | (at_h == 0)).all():
            # both bracketing samples carry a trigger: batch's np.interp is this lerp
            v0, v1 = np.clip(tr[hk, at_h], 0.0, 1.0), np.clip(tr[hk, nx_h], 0.0, 1.0)
            trig[h] = np.where(interp[h], v0 + a[h] * (v1 - v0), v0)
        else:
            for j, k in enumerate(h):
                f = fin[j]
                if f.any():  # as batch: np.interp over the valid samples that carry a trigger
                    trig[k] = np.interp(t, tt[k, f][::-1], np.clip(tr[j, f][::-1], 0.0, 1.0))
        return p[None], q[None], trig[None], held
