"""Trigger presses, the Walk-In-Avatar's two signals (no bpy): one rule for logs and live sessions.

A press is a controller's trigger rising through :data:`PRESS_THRESHOLD` (a sample without a
trigger value is not pressed). Presses closer than :data:`PRESS_DEBOUNCE_S` to the last one count
once, whichever controller made them (a press seen on both controllers, and the input block after
each step of the original).
"""
from __future__ import annotations

import math

import numpy as np

from .logio import TrackerLog

PRESS_THRESHOLD = 0.5
PRESS_DEBOUNCE_S = 1.0


def find_presses(log: TrackerLog, threshold: float = PRESS_THRESHOLD) -> list[float]:
    """Times of the presses in a recorded log, in order (see the module docstring)."""
    times: list[float] = []
    for d in log.by_class("controller"):
        if d.trigger is None:
            continue
        tr = np.nan_to_num(d.trigger, nan=0.0) >= threshold
        prev = np.concatenate(([False], tr[:-1]))
        times.extend(float(x) for x in d.t[tr & ~prev])
    times.sort()
    out: list[float] = []
    for t in times:
        if not out or t - out[-1] > PRESS_DEBOUNCE_S:
            out.append(t)
    return out


class PressDetector:
    """The same rule on samples as they arrive (the live session), device by device."""

    def __init__(self) -> None:
        self._down = np.zeros(0, dtype=bool)  # per device row: the trigger was down at its last sample
        self._last = -math.inf
        self.presses: list[float] = []

    def feed(self, t: np.ndarray, dev: np.ndarray, trigger: np.ndarray, is_controller: np.ndarray) -> list[float]:
        """Samples in time order (times, device rows, trigger values with NaN for none) and which
        device rows are controllers; returns the presses among them (also kept in :attr:`presses`)."""
        if self._down.shape[0] < is_controller.shape[0]:
            self._down = np.concatenate(
                (self._down, np.zeros(is_controller.shape[0] - self._down.shape[0], dtype=bool))
            )
        ctrl = is_controller[dev]
        down = ctrl & (trigger >= PRESS_THRESHOLD)  # NaN (no trigger) is not pressed
        if not down.any() and not self._down.any():
            return []
        new = []
        for k in np.nonzero(ctrl)[0]:
            d = int(dev[k])
            if down[k] and not self._down[d]:
                tk = float(t[k])
                if tk - self._last > PRESS_DEBOUNCE_S:
                    self._last = tk
                    self.presses.append(tk)
                    new.append(tk)
            self._down[d] = bool(down[k])
        return new
