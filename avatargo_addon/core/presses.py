"""Trigger presses, the Walk-In-Avatar's two signals (no bpy): one rule for logs and live sessions.

A press is a controller's trigger rising through :data:`PRESS_THRESHOLD` (a sample without a
trigger value is not pressed); it is let go when the trigger falls below :data:`RELEASE_THRESHOLD`,
so a finger resting on the trigger about the threshold, or its noise there, is one press however
long it lasts, not one per crossing. A press less than :data:`PRESS_DEBOUNCE_S` after the last one that
counted, on any controller, is ignored: a double click, a trigger that bounces about the threshold,
or both triggers pulled together for one step. The debounce is the shortest that rejects a double
click: desktop systems take two clicks up to 500 ms apart as one double click (Windows' default
double-click time is 500 ms; people's own double clicks are about 100-300 ms apart), while the two
steps of the walk-in are seconds apart (the user walks into the avatar between them). An ignored
press that was not simultaneous with the counted one (more than :data:`SIMULTANEOUS_S` after it) is
kept in :attr:`Presses.ignored`, so that the user is told instead of the press vanishing.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .logio import TrackerLog

PRESS_THRESHOLD = 0.5
#: the trigger must fall below this before it can press again (hysteresis: a real trigger's value
#: jitters by a few hundredths at rest and wherever a finger holds it)
RELEASE_THRESHOLD = 0.35
PRESS_DEBOUNCE_S = 0.5
#: presses this close to the counted one are the same press (both triggers pulled at once): not reported
SIMULTANEOUS_S = 0.05


@dataclass
class Presses:
    """The presses that counted (times, in order) and the ones the debounce ignored: (time, seconds
    after the press that counted before it)."""

    used: list[float] = field(default_factory=list)
    ignored: list[tuple[float, float]] = field(default_factory=list)

    def add(self, t: float) -> bool:
        """One rising edge at ``t`` (in time order): True when it counts as a press."""
        if self.used and t - self.used[-1] <= PRESS_DEBOUNCE_S:
            gap = t - self.used[-1]
            if gap > SIMULTANEOUS_S:
                self.ignored.append((t, gap))
            return False
        self.used.append(t)
        return True

    def messages(self) -> list[str]:
        """One line per ignored press, for stderr, the report and the panel."""
        return [f"a trigger press at {t:.2f} s came {gap:.2f} s after the one before and was ignored "
                f"(presses less than {PRESS_DEBOUNCE_S:g} s apart count once: press again, a moment later)"
                for t, gap in self.ignored]


def find_presses(log: TrackerLog, threshold: float = PRESS_THRESHOLD) -> Presses:
    """The presses in a recorded log (see the module docstring)."""
    times: list[float] = []
    release = min(RELEASE_THRESHOLD, threshold)
    for d in log.by_class("controller"):
        if d.trigger is None or d.trigger.size == 0:
            continue
        v = np.nan_to_num(d.trigger, nan=0.0)
        # down from a sample at the threshold until one below the release; between them as before
        state = np.where(v >= threshold, 1, np.where(v < release, 0, -1))
        last = np.where(state >= 0, np.arange(v.size), -1)
        np.maximum.accumulate(last, out=last)
        down = (last >= 0) & (state[np.maximum(last, 0)] == 1)
        prev = np.concatenate(([False], down[:-1]))
        times.extend(float(x) for x in d.t[down & ~prev])
    out = Presses()
    for t in sorted(times):
        out.add(t)
    return out


class PressDetector:
    """The same rule on samples as they arrive (the live session), device by device."""

    def __init__(self) -> None:
        self._down = np.zeros(0, dtype=bool)  # per device row: the trigger was down at its last sample
        self.found = Presses()

    @property
    def presses(self) -> list[float]:
        return self.found.used

    def feed(self, t: np.ndarray, dev: np.ndarray, trigger: np.ndarray, is_controller: np.ndarray) -> list[float]:
        """Samples in time order (times, device rows, trigger values with NaN for none) and which
        device rows are controllers; returns the presses among them that count."""
        if self._down.shape[0] < is_controller.shape[0]:
            more = is_controller.shape[0] - self._down.shape[0]
            self._down = np.concatenate((self._down, np.zeros(more, dtype=bool)))
        ctrl = is_controller[dev]
        if not (ctrl & (trigger >= PRESS_THRESHOLD)).any() and not self._down.any():
            return []  # nothing down and nothing pressing: nothing can change
        new = []
        for k in np.nonzero(ctrl)[0]:
            d = int(dev[k])
            v = float(trigger[k])  # NaN (no trigger) is not pressed, and lets go
            down = v >= PRESS_THRESHOLD or (bool(self._down[d]) and v >= RELEASE_THRESHOLD)
            if down and not self._down[d] and self.found.add(float(t[k])):
                new.append(float(t[k]))
            self._down[d] = down
        return new

