"""The grip's policy (no bpy): which controller each hand holds and where, solved how, per frame
and per live tick. The hand model, the controllers, the cost and the descents are in
:mod:`.fingers`; the per-frame kernel :func:`.solve.solve` calls :func:`solve_fingers` (batch) or
:func:`live_fingers` (a live tick) once the body is solved.

The controller the fingers hold is fixed in the hand (the paper's virtual controller, attached to
the hand), so the grip depends on nothing but the two trigger values.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fingers as fg
from . import rotations as rq
from .calibration import Calibration
from .devices import DEVICE_ROLES
from .skeleton import Rig

#: the grip is solved to convergence once at this many trigger values (the live table, batch's warm start)
TRIGGER_LEVELS = 17
#: Gauss-Newton steps at most for each level of that table (it stops once converged)
TABLE_ITERATIONS = 40
#: Gauss-Newton steps at most per batch frame, from the table's grip at its trigger values
FRAME_ITERATIONS = 4


@dataclass
class FingerOptions:
    """How the grip is solved: ``controller`` a :data:`fingers.CONTROLLERS` key, ``curl_deg`` the
    closing angle of the four fingers' joints. The fingers always hold a controller seated in the
    palm with the measured orientation. ``fit`` says where the hand goes: "measured" (the walk-in's
    exact offset: natural arms, the real controller may be beside the palm when the avatar's
    proportions differ) or "palm" (the paper's rule: the hand moves so the real controller lies in
    its palm; arms that are too short then stop short; exact offsets and full hands only)."""

    controller: str = fg.DEFAULT_CONTROLLER
    curl_deg: float = fg.CURL_DEG
    fit: str = "measured"
    mode: str = "gauss-newton"
    iterations: int = FRAME_ITERATIONS
    #: the live tick: "table" (the grip solved at TRIGGER_LEVELS trigger values, interpolated: the
    #: grip depends on nothing else once the controller is fixed in the hand) or "descent" (one
    #: Gauss-Newton step from the previous tick's grip)
    live: str = "table"


@dataclass
class GripSetup:
    """The grip of one rig under one calibration; read-only per frame but for its lazily built tables."""

    hands: fg.Hands
    ctrl: fg.ControllerModel
    devices: np.ndarray  # (H,) row in DEVICE_ROLES of each hand's controller
    ctrl_pos: np.ndarray  # (H, 3) the controller the fingers hold, in each hand's frame (constant:
    ctrl_rot: np.ndarray  # (H, 4)  the virtual controller stays attached to the hand, as in the paper)
    t_rest: np.ndarray  # (N, 3) the grip solved without trigger input: every solve's warm start
    fit_shift: np.ndarray  # (H,) metres between the measured controller and the palm seat
    opts: FingerOptions

    _grid: tuple[np.ndarray, np.ndarray] | None = None
    _base: fg.GripTarget | None = None

    def __post_init__(self) -> None:
        self._finger_index = np.arange(self.hands.n)

    def trigger_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The grip solved to convergence at :data:`TRIGGER_LEVELS` trigger values (both hands)."""
        if self._grid is None:
            levels = np.linspace(0.0, 1.0, TRIGGER_LEVELS)
            g = self.target(np.repeat(levels[:, None], len(DEVICE_ROLES), axis=1), levels.size)
            t, _, _ = fg.step_gauss_newton(self.hands, g,
                                           np.broadcast_to(self.t_rest, (levels.size,) + self.t_rest.shape),
                                           iters=TABLE_ITERATIONS)
            self._grid = (levels, t)
        return self._grid

    def initial_state(self) -> GripState:
        """The live state before the first tick: the held grip (open hands for the paper's descent,
        which settles over frames as in the original)."""
        return GripState(t=np.zeros_like(self.t_rest) if self.opts.mode == "paper" else self.t_rest.copy())

    def from_table(self, trigger: np.ndarray | None) -> np.ndarray:
        """(F, N, 3): the grip at each frame's trigger values, interpolated between the levels of
        :meth:`trigger_grid` (within 0.05 mm of a converged solve on the sample rigs)."""
        levels, grid = self.trigger_grid()
        if trigger is None:
            return self.t_rest[None]
        v = fg.finger_triggers(self.hands, trigger[:, self.devices]) * (levels.size - 1)
        i0 = np.minimum(v.astype(np.int64), levels.size - 2)
        a = (v - i0)[..., None]
        n = self._finger_index
        return grid[i0, n] * (1.0 - a) + grid[i0 + 1, n] * a

    def target(self, trigger: np.ndarray | None, frames: int) -> fg.GripTarget:
        """The controller for ``frames`` frames (constant in the hand) with ``trigger`` (F, 6) lifts."""
        if self._base is None:
            self._base = fg.grip_target(self.hands, self.ctrl, self.ctrl_pos[None], self.ctrl_rot[None], const=True)
            self._base.cap_tables(self.hands)  # computed once, shared by every target made from it
        b = self._base
        lift = (np.zeros((frames,) + b.lift.shape[1:]) if trigger is None
                else fg.trigger_lift(self.hands, self.ctrl, trigger[:, self.devices]))
        if frames == 1:
            return b.with_lift(lift)
        return b.with_lift(lift, np.broadcast_to(b.origin, (frames,) + b.origin.shape[1:]),
                           np.broadcast_to(b.axes, (frames,) + b.axes.shape[1:]))


def prepare_grip(rig: Rig, ref_pos: np.ndarray, ref_rot: np.ndarray, calib: Calibration, offs_o: np.ndarray,
                 offs_q: np.ndarray, opts: FingerOptions) -> tuple[GripSetup | None, np.ndarray]:
    """The grip for ``rig`` placed at ``ref_pos``/``ref_rot`` (the mannequin) under ``calib``, whose
    device offsets are ``offs_o`` (6, 3) and ``offs_q`` (6, 4) in :data:`DEVICE_ROLES` order. Returns
    the grip (None without usable finger bones) and the device position offsets the solve should use:
    ``offs_o`` itself, or a new array with the hands moved so the real controller lies in the palm
    (``opts.fit == "palm"``)."""
    hands = fg.build_hands(rig, ref_pos, ref_rot, scale=calib.placement.scale, curl_deg=opts.curl_deg)
    if hands is None:
        return None, offs_o
    ctrl = fg.controller_for(opts.controller)
    devices = np.array([DEVICE_ROLES.index(f"{s}_hand") for s in hands.sides])
    # the controller in the hand frame: joint = device * offset -> device = joint * offset^-1
    q_c = rq.qconj(offs_q[devices])
    p_meas = -rq.qrot(q_c, offs_o[devices])
    # the fingers hold a (virtual) controller seated in the palm with the measured orientation: where
    # the handle passes through the palm of this hand (see fingers.grip_frame)
    gp, gq = fg.grip_in_hands(hands, ctrl)
    handle_pt = ctrl.a + ctrl.trigger_along * ctrl.axis
    p_c = gp + rq.qrot(gq, handle_pt) - rq.qrot(q_c, handle_pt)
    shift = np.linalg.norm(p_c - p_meas, axis=-1)
    four = hands.kind > 0
    full_palm = np.array([hands.present[(hands.finger_hand == h) & four].all() for h in range(len(devices))])
    if opts.fit == "palm":
        if calib.mode != "exact":
            hands.notes.append("palm fit applies to exact offsets only; the fixed offsets are kept")
        elif not full_palm.all():
            hands.notes.append("palm fit skipped: the hands do not have all four fingers (the palm is unknown)")
        else:
            # the hand moves so the real controller lies in its palm (the paper's hand rule)
            offs_o = offs_o.copy()
            offs_o[devices] = -rq.qrot(offs_q[devices], p_c)
    g = fg.grip_target(hands, ctrl, p_c[None], q_c[None])
    t_rest = fg.solve_grip(hands, g).t[0]
    return GripSetup(
        hands=hands, ctrl=ctrl, devices=devices, ctrl_pos=p_c, ctrl_rot=q_c, t_rest=t_rest, fit_shift=shift, opts=opts
    ), offs_o


@dataclass
class GripState:
    """The finger grip carried from one live tick to the next (see :func:`live_fingers`)."""

    t: np.ndarray  # (N, 3) the last grip
    trigger: np.ndarray | None = None  # the hands' trigger values it was solved for
    settled: bool = False  # the last tick stopped early: the grip is converged for those values
    ticks: int = 0
    skipped: int = 0


LIVE_ITERATIONS = 1  # Gauss-Newton steps per live tick (on all joints at once; a moving trigger is followed
#                      within a tick or two, and a settled grip is not solved again)


def live_fingers(grip: GripSetup, trigger: np.ndarray | None, state: GripState) -> tuple[np.ndarray, np.ndarray]:
    """One live tick of the grip: (1, N, 3) factors and (1,) steps; ``trigger`` (1, 6) or None.
    Nothing is solved while the trigger has not moved since a converged tick; by default
    (``live="table"``) a moving trigger reads the table, else one Gauss-Newton step is taken from
    the previous tick's grip. ``state`` is updated in place."""
    v = None if trigger is None else fg.pressed_if_missing(trigger[0, grip.devices])
    state.ticks += 1
    same = (v is None and state.trigger is None) or (
        v is not None and state.trigger is not None and abs(v - state.trigger).max() < 1e-6
    )
    if state.settled and same:
        state.skipped += 1
        return state.t[None], np.zeros(1, dtype=np.int64)
    if grip.opts.live == "table" and grip.opts.mode != "paper":
        t = grip.from_table(trigger)
        state.t, state.trigger, state.settled = t[0], v, True
        return t, np.zeros(1, dtype=np.int64)
    t, k, settled = solve_fingers(grip, 1, trigger, state.t, iters=LIVE_ITERATIONS)
    state.t, state.trigger, state.settled = t[0], v, bool(settled[0])
    return t, k


def solve_fingers(
    grip: GripSetup,
    frames: int,
    trigger: np.ndarray | None = None,
    t0: np.ndarray | None = None,
    iters: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The finger grip for ``frames`` frames: (F, N, 3) factors, (F,) steps and (F,) which frames
    converged (their last step promised little; never in the paper's mode). The controller is
    fixed in the hand (attached, as in the paper), so frames differ only by their trigger values.
    Live (``t0``, the previous frame's grip): a warm tick from there. Batch: each frame starts from
    the grip solved at the neighbouring trigger values (solved once), then descends on its own; in
    the paper's mode the frames are solved in order instead, one step each."""
    if t0 is None and trigger is not None and frames > 1 and grip.opts.mode != "paper":
        # a frame's grip depends on its hands' trigger values alone: each distinct pair is solved
        # once and shared (bit for bit what solving every frame gives; a take whose triggers rest
        # for minutes solves a few thousand grips, not one per frame)
        first, inv, _ = fg.distinct_rows(np.nan_to_num(trigger[:, grip.devices], nan=-1.0))
        if first.size < frames:
            t, steps, conv = solve_fingers(grip, first.size, trigger[first], iters=iters)
            return t[inv], steps[inv], conv[inv]
    g = grip.target(trigger, frames)
    if grip.opts.mode == "paper":
        # the paper's reference: one forward-difference step per joint per frame, each frame
        # starting from the previous one (from open hands in batch), so the grip settles over frames
        cur = np.zeros((1,) + grip.t_rest.shape) if t0 is None else np.asarray(t0, dtype=np.float64)[None]
        t = np.empty((frames,) + grip.t_rest.shape)
        for f in range(frames):
            cur = fg.step_paper(grip.hands, g.take(slice(f, f + 1)), cur)
            t[f] = cur[0]
        return t, np.ones(frames, dtype=np.int64), np.zeros(frames, dtype=bool)
    if t0 is not None:
        start = np.broadcast_to(t0, (frames,) + grip.t_rest.shape)
    elif trigger is None:
        start = np.broadcast_to(grip.t_rest, (frames,) + grip.t_rest.shape)
    else:
        start = grip.from_table(trigger)
    return fg.step_gauss_newton(grip.hands, g, start, iters=iters or grip.opts.iterations)
