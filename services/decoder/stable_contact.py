"""Which feet get a foothold label this step: stable contact, at a bounded rate.

A foot is in stable contact when it touches now and in at least ``min_in`` of the last
``window`` steps (this one included), which rejects touch-and-slip flickers. While it stays
stable, a label is due when stability begins and then every ``period_steps`` steps.
"""

from __future__ import annotations

import numpy as np

# The rule's defaults, shared by the decoder's settings and the mission scorer's "stood on".
WINDOW, MIN_IN = 5, 3


def stable_contact(recent_contacts: np.ndarray, min_in: int) -> np.ndarray:
    """(4,) feet in stable contact, from ``recent_contacts`` (n, 4) of the window, newest last."""
    return recent_contacts[-1].astype(bool) & (recent_contacts.sum(axis=0) >= min_in)


class StableContactFilter:
    def __init__(self, window: int = WINDOW, min_in: int = MIN_IN, period_steps: int = 5, feet: int = 4):
        self.window, self.min_in, self.period_steps = window, min_in, period_steps
        self.stable_for = np.zeros(feet, dtype=np.int64)

    def update(self, recent_contacts: np.ndarray) -> np.ndarray:
        """``recent_contacts`` (n, 4), newest last. Returns the (4,) mask of labels due now."""
        stable = stable_contact(recent_contacts[-self.window :], self.min_in)
        self.stable_for = np.where(stable, self.stable_for + 1, 0)
        return stable & ((self.stable_for - 1) % self.period_steps == 0)

    def reset(self) -> None:
        self.stable_for[:] = 0
