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
_REC = 10  # a sample's record in the rings: t, p (3), q (4), trigger, arrival
#: with prediction, a device behind the moment solved is extrapolated at most this far (seconds)
#: past its newest sample (about three samples at 90 Hz); further, it holds
PREDICT_MAX_S = 0.035


class DeviceRings:
    """Per device row (the source's device order): the newest :data:`RING` samples' times ``t``,
    positions ``p`` (Blender space), orientations ``q``, validity ``v`` and triggers ``trig``, and
    ``count``, how many samples each device has sent in all."""

    def __init__(self, devices: int = 0) -> None:
        # one record per sample: t, p (3), q (4), trigger, arrival (time.perf_counter); t, p, q,
        # trig and arr are views of it, so that the two newest samples of the six role devices
        # come out in one gather (the per-tick sampling works on them as Python floats)
        self.rec = np.zeros((0, RING, _REC))
        self.v = np.zeros((0, RING), dtype=bool)
        self.count = np.zeros(0, dtype=np.int64)
        self._views()
        self._last: tuple[list, list] | None = None  # the role devices' two newest samples (see _two)
        self._arrivals: tuple | None = None  # what the last fast sampling found for arrivals_at
        self.grow(devices)
        self._back = np.arange(WINDOW)[None, :]
        self._newest_two = np.array([[1, 2]])
        self._role_col = np.zeros((0, 1), dtype=np.int64)
        self._r6 = np.arange(len(DEVICE_ROLES))
        self._hand_roles = list(HAND_ROWS)
        self._hk = np.arange(len(HAND_ROWS))
        self.role_rows = np.zeros(0, dtype=np.int64)
        self.last_keep = np.zeros(0, dtype=bool)
        self._hand_rows = np.zeros((0, 1), dtype=np.int64)

    @property
    def devices(self) -> int:
        return int(self.count.shape[0])

    def _views(self) -> None:
        self.t = self.rec[..., 0]
        self.p = self.rec[..., 1:4]
        self.q = self.rec[..., 4:8]
        self.trig = self.rec[..., 8]
        self.arr = self.rec[..., 9]

    def grow(self, devices: int) -> None:
        """Room for ``devices`` devices (grown, never shrunk, as devices appear)."""
        D = self.devices
        if devices <= D:
            return
        n = devices - D
        new = np.zeros((n, RING, _REC))
        new[..., 0] = -np.inf
        new[..., 4] = 1.0  # identity orientations
        new[..., 8] = np.nan
        self.rec = np.concatenate((self.rec, new))
        self._views()
        self.v = np.concatenate((self.v, np.zeros((n, RING), dtype=bool)))
        self.count = np.concatenate((self.count, np.zeros(n, dtype=np.int64)))
        self._last = None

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
        self._last = self._arrivals = None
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
        self._role_col = self.role_rows[:, None]
        self._last = None

    def _two(self) -> tuple[list, list]:
        """The two newest samples of each role device, newest first, as Python floats: records
        (6, 2, 10) (see ``rec``) and validity (6, 2); one gather, kept until the next ingest."""
        if self._last is None:
            rows = self._role_col
            idx = (self.count[rows] - self._newest_two) % RING
            self._last = (self.rec[rows, idx].tolist(), self.v[rows, idx].tolist())
        return self._last

    def solve_time(self, gone: list[bool], predict: bool = False) -> tuple[float, np.ndarray]:
        """The newest moment all six role devices have reached (with ``predict``: the newest any has
        reached), and which role devices are left out: those that have sent nothing for
        :data:`STALE_S` and those in ``gone`` (6,) (disconnected): they hold their last pose (all of
        them stale counts as none)."""
        newest = [r[0][0] for r in self._two()[0]]  # -inf for a device that sent nothing
        old = max(newest) - STALE_S
        stale = [n < old or g for n, g in zip(newest, gone)]
        if all(stale):
            stale = [False] * len(stale)
        kept = [n for n, s in zip(newest, stale) if not s]
        return float(max(kept) if predict else min(kept)), np.array(stale)

    def arrivals_at(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(6,) the newest sample at or before source time ``t`` of each role device: when it
        arrived (``time.perf_counter``) and its time; and how far (seconds) the newest sample of any
        role device is ahead of ``t`` (what solving the moment all six have reached costs)."""
        if self._arrivals is not None and self._arrivals[0] == t:  # the fast sampling's, at this t
            return self._arrivals[1]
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
        self._arrivals = None
        out = self._sample_last_two(t, predict)
        return out if out is not None else self._sample(t)

    def _sample_last_two(self, t: float, predict: bool = False):
        """The common case: every device's newest sample is at ``t`` (exact) or just after it, the
        one before at or before ``t``, and the samples used are valid and carry their triggers.
        Six devices, on Python floats (a numpy call costs a microsecond whatever its size)."""
        recs, valid = self._two()
        P, Q, trig, arrived, used_t = [], [], [math.nan] * len(recs), [], []
        hands = self._hand_roles
        for k, ((r0, r1), (v0, v1)) in enumerate(zip(recs, valid)):
            t0, t1 = r0[0], r1[0]
            exact = t0 <= t
            if not ((exact and v0) or (not exact and t1 <= t and v1)):
                return None  # lost tracking at t, or a device more than one sample ahead
            ahead = predict and exact and t0 < t and v1 and t1 < t0  # extrapolate past the newest
            interp = (not exact and v0) or ahead
            use = r0 if exact and not ahead else r1  # the sample at or before t
            a = (min(t, t0 + PREDICT_MAX_S) - t1) / (t0 - t1) if interp else 0.0
            if interp:
                P.append([x + a * (y - x) for x, y in zip(use[1:4], r0[1:4])])
                Q.append(rq.qslerp_py(use[4:8], r0[4:8], a))
            else:
                P.append(use[1:4])
                Q.append(use[4:8])
            if k in hands:
                tr_use, tr_new = use[8], r0[8]
                if not (math.isfinite(tr_use) and (math.isfinite(tr_new) or not interp)):
                    return None  # a trigger missing around t: batch interpolates over the ones that exist
                v_use = min(max(tr_use, 0.0), 1.0)
                v_new = min(max(tr_new, 0.0), 1.0) if interp else v_use
                trig[k] = min(max(v_use + a * (v_new - v_use), 0.0), 1.0) if interp else v_use
            at = r0 if exact else r1  # the newest sample at or before t
            arrived.append(at[9])
            used_t.append(at[0])
        behind = max(r[0][0] for r in recs) - t
        self._arrivals = (t, (np.array(arrived), np.array(used_t), float(behind)))
        n = len(recs)
        return np.array(P)[None], np.array(Q)[None], np.array(trig)[None], np.zeros(n, dtype=bool)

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
