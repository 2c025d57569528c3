"""The paper's range-based friction error (Sec. IV-B, digital twin).

Low friction (the wet whiteboard, WB) is valid anywhere in (0.0, 0.2), high friction (GROUND) in
(0.3, 1.0): the digital-twin experiment found motions indistinguishable within each range. The
error is zero inside the range the truth lies in, else the distance to its nearest bound. A truth
in neither (between 0.2 and 0.3: mud, snow) is a range of its own: the error is the absolute one,
so a perfect prediction scores 0 there too. A prediction that is not a number lies in no range:
it errs by the most a friction in [0, 1] can. Scenes (the decoder scenarios' table rows) split
at 0.25, the middle of the gap.
"""

from __future__ import annotations

import numpy as np

from proto.messages import PHYSICAL_RANGE

FRICTION_RANGES = {"WB": (0.0, 0.2), "GROUND": (0.3, 1.0)}
SCENE_SPLIT = 0.25


def friction_scene(truth: np.ndarray) -> np.ndarray:
    """True where the truth is a WB-like (low-friction) value."""
    return np.asarray(truth) < SCENE_SPLIT


def range_error(pred: np.ndarray, low, high) -> np.ndarray:
    """Distance from the range [low, high] (scalars or arrays like ``pred``)."""
    pred = np.asarray(pred)
    lo, hi = PHYSICAL_RANGE["friction"]
    err = np.where(pred < low, low - pred, np.where(pred > high, pred - high, 0.0))
    return np.where(np.isfinite(pred), err, np.maximum(np.subtract(low, lo), np.subtract(hi, high)))


def friction_range_of(truth: np.ndarray) -> dict[str, np.ndarray]:
    """Masks of the truths in WB's range, in GROUND's, and between the two."""
    truth = np.asarray(truth)
    wb, ground = truth <= FRICTION_RANGES["WB"][1], truth >= FRICTION_RANGES["GROUND"][0]
    return {"WB": wb, "between": ~wb & ~ground, "GROUND": ground}


def friction_range_error(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    truth = np.asarray(truth)
    ranges = friction_range_of(truth)
    own = range_error(pred, truth, truth)  # a truth in the gap: its own one-point range
    return np.where(
        ranges["WB"],
        range_error(pred, *FRICTION_RANGES["WB"]),
        np.where(ranges["GROUND"], range_error(pred, *FRICTION_RANGES["GROUND"]), own),
    )
