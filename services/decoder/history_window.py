"""A robot's rolling observation window, kept consistent with the training windows.

Steps must arrive one control period apart, each newer than the last (the caller drops late or
repeated stamps; admitting one is an error); a gap longer than the tolerance resets the window
(training never bridges a gap either).
"""

from __future__ import annotations

import enum
from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

from services.decoder.observation import pad_window


class Admit(enum.Enum):
    APPENDED = "appended"
    RESET = "reset"  # a gap or a new segment: the window restarted with this step


@dataclass(frozen=True)
class Step:
    stamp_ns: int
    proprio: np.ndarray
    extero: np.ndarray
    contact: np.ndarray  # (4,) bool


class HistoryWindow:
    def __init__(self, history: int, period_ns: int, gap_factor: float = 1.5):
        self.history = history
        self.max_gap_ns = int(period_ns * gap_factor)
        self.steps: deque[Step] = deque(maxlen=history)

    @property
    def newest_stamp_ns(self) -> int | None:
        return self.steps[-1].stamp_ns if self.steps else None

    def admit(self, step: Step, *, new_segment: bool = False) -> Admit:
        """Append ``step``; the window restarts with it after a gap, or when it begins a new
        segment (the robot placed anew: training windows never cross a segment start either)."""
        newest = self.newest_stamp_ns
        if newest is not None and step.stamp_ns <= newest:
            raise ValueError(f"step at {step.stamp_ns} ns is not newer than the window ({newest} ns)")
        result = Admit.APPENDED
        if newest is not None and (new_segment or step.stamp_ns - newest > self.max_gap_ns):
            self.steps.clear()
            result = Admit.RESET
        self.steps.append(step)
        return result

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Padded (T, Dp), (T, Dg) and the (T,) validity mask, as the training windows."""
        proprio, valid = pad_window(np.stack([s.proprio for s in self.steps]), self.history)
        extero, _ = pad_window(np.stack([s.extero for s in self.steps]), self.history)
        return proprio, extero, valid

    def contacts(self, last: int) -> np.ndarray:
        """(n <= last, 4) contact flags of the newest steps."""
        newest_first = [s.contact for s in islice(reversed(self.steps), last)]
        return np.stack(newest_first[::-1])

    def __len__(self) -> int:
        return len(self.steps)
