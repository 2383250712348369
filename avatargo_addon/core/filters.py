"""Jitter filtering (no bpy): the One Euro filter (Casiez, Roussel and Vogel, CHI 2012) per device,
on position and on rotation, the same step for batch and live.

A first-order low-pass whose cutoff rises with speed: ``fc = min_cutoff + beta * speed`` (Hz), the
speed itself low-passed at ``d_cutoff``; ``alpha = 1 / (1 + tau / dt)`` with ``tau = 1 / (2 pi fc)``.
Holding still, the cutoff is ``min_cutoff`` and the jitter goes; moving fast, it rises and the lag
shrinks. Position: one cutoff per device from the speed of its position (m/s). Rotation: on the
quaternion manifold, never per component: the change from the last output is a rotation vector,
its angle over ``dt`` is the speed (rad/s), and the output turns by ``alpha`` of it (a slerp).

The filter runs on the log's samples (SteamVR space; both steps are frame-invariant) before anything
samples them, so batch (``--filter`` on ``retarget``) and live (``--filter`` on ``live``, the panel)
filter the same samples the same way. A sample with lost tracking passes unchanged and restarts the
filter at the next valid one.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .errors import AvatarGoError
from .logio import DeviceTrack


@dataclass(frozen=True)
class OneEuro:
    """The filter's three parameters: ``min_cutoff`` (Hz, holding still), ``beta`` (Hz per m/s, or
    per rad/s for rotations: how fast the cutoff rises with speed) and ``d_cutoff`` (Hz, the speed's
    own low-pass)."""

    min_cutoff: float = 1.0
    beta: float = 5.0
    d_cutoff: float = 1.0

    def text(self) -> str:
        return f"min_cutoff {self.min_cutoff:g} Hz, beta {self.beta:g}, d_cutoff {self.d_cutoff:g} Hz"


#: the documented presets (README, with their measured jitter and lag): ``smooth`` for recording
#: (jitter gone, some lag on fast motions), ``responsive`` for live use (less smoothing, little lag)
PRESETS = {"smooth": OneEuro(1.0, 5.0, 1.0), "responsive": OneEuro(5.0, 20.0, 2.0)}


def parse_filter(text: str | None) -> OneEuro | None:
    """``off``/None, a preset name, or ``MIN_CUTOFF,BETA,D_CUTOFF``; a one-line error otherwise."""
    if text is None or text == "off":
        return None
    if text in PRESETS:
        return PRESETS[text]
    parts = text.split(",")
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals) or vals[0] <= 0 or vals[1] < 0 or vals[2] <= 0:
        raise AvatarGoError(f"--filter {text}: use off, {', '.join(PRESETS)}, or MIN_CUTOFF,BETA,D_CUTOFF "
                            "(min_cutoff and d_cutoff > 0 Hz, beta >= 0)")
    return OneEuro(*vals)


def _alpha(fc: float, dt: float) -> float:
    return 1.0 / (1.0 + 1.0 / (2.0 * math.pi * fc * dt))


class OneEuroState:
    """The filter of one device, one sample at a time (``step``)."""

    __slots__ = ("dp", "dr", "p", "params", "q", "t")

    def __init__(self, params: OneEuro) -> None:
        self.params = params
        self.t: float | None = None
        self.p = [0.0, 0.0, 0.0]
        self.q = [1.0, 0.0, 0.0, 0.0]
        self.dp = 0.0  # low-passed speeds
        self.dr = 0.0

    def reset(self) -> None:
        self.t = None

    def step(self, t: float, p, q) -> tuple[list[float], list[float]]:
        """The filtered position and ``(w, x, y, z)`` quaternion for the sample at ``t``."""
        px, py, pz = float(p[0]), float(p[1]), float(p[2])
        qw, qx, qy, qz = float(q[0]), float(q[1]), float(q[2]), float(q[3])
        if self.t is None:
            self.t, self.p, self.q, self.dp, self.dr = t, [px, py, pz], [qw, qx, qy, qz], 0.0, 0.0
            return list(self.p), list(self.q)
        if t <= self.t:  # out of time order (a late packet): ignored here, dropped by the rings
            return list(self.p), list(self.q)
        par = self.params
        dt = t - self.t
        self.t = t
        ad = _alpha(par.d_cutoff, dt)
        # position
        hx, hy, hz = self.p
        ex, ey, ez = px - hx, py - hy, pz - hz
        speed = math.sqrt(ex * ex + ey * ey + ez * ez) / dt
        self.dp += ad * (speed - self.dp)
        a = _alpha(par.min_cutoff + par.beta * self.dp, dt)
        self.p = [hx + a * ex, hy + a * ey, hz + a * ez]
        # rotation: the change from the last output, conj(q_hat) q, as an angle about an axis
        w0, x0, y0, z0 = self.q
        dw = w0 * qw + x0 * qx + y0 * qy + z0 * qz
        dx = w0 * qx - x0 * qw - y0 * qz + z0 * qy
        dy = w0 * qy + x0 * qz - y0 * qw - z0 * qx
        dz = w0 * qz - x0 * qy + y0 * qx - z0 * qw
        if dw < 0.0:  # the short way round
            dw, dx, dy, dz = -dw, -dx, -dy, -dz
        s = math.sqrt(dx * dx + dy * dy + dz * dz)
        half = math.atan2(s, dw)  # half the angle
        self.dr += ad * (2.0 * half / dt - self.dr)
        a = _alpha(par.min_cutoff + par.beta * self.dr, dt)
        if s > 1e-15:
            k = math.sin(a * half) / s
            cw, cx, cy, cz = math.cos(a * half), dx * k, dy * k, dz * k
            # q_hat * step
            nw = w0 * cw - x0 * cx - y0 * cy - z0 * cz
            nx = w0 * cx + x0 * cw + y0 * cz - z0 * cy
            ny = w0 * cy - x0 * cz + y0 * cw + z0 * cx
            nz = w0 * cz + x0 * cy - y0 * cx + z0 * cw
            n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
            self.q = [nw / n, nx / n, ny / n, nz / n]
        return list(self.p), list(self.q)


def filter_track(track: DeviceTrack, params: OneEuro) -> DeviceTrack:
    """A copy of ``track`` with its valid samples filtered in time order (lost ones pass unchanged
    and restart the filter)."""
    st = OneEuroState(params)
    p = track.p.copy()
    q = track.q.copy()
    t = track.t.tolist()
    valid = track.valid.tolist()
    P, Q = track.p.tolist(), track.q.tolist()
    for k in range(len(t)):
        if not valid[k]:
            st.reset()
            continue
        p[k], q[k] = st.step(t[k], P[k], Q[k])
    return replace(track, p=p, q=q)


def filter_samples(states: dict[int, OneEuroState], params: OneEuro, t: np.ndarray, dev: np.ndarray, p: np.ndarray,
                   q: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A live batch of samples (time order) filtered per device, ``states`` kept between ticks."""
    p = p.copy()
    q = q.copy()
    for k in range(t.shape[0]):
        d = int(dev[k])
        st = states.get(d)
        if st is None:
            st = states[d] = OneEuroState(params)
        if not valid[k]:
            st.reset()
            continue
        p[k], q[k] = st.step(float(t[k]), p[k], q[k])
    return p, q
