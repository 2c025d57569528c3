"""The paper's range-based friction error (Sec. IV-B, digital twin).

Low friction (the wet whiteboard, WB) is valid anywhere in (0.0, 0.2), high friction (GROUND) in
(0.3, 1.0): the digital-twin experiment found motions indistinguishable within each range. The
error is zero inside the range of the scene the truth belongs to, else the distance to its
nearest bound. A truth value is assigned to WB below 0.25, the middle of the gap. A prediction
that is not a number lies in no range: it errs by the most a friction in [0, 1] can.
"""

from __future__ import annotations

import numpy as np

from proto.messages import PHYSICAL_RANGE

FRICTION_RANGES = {"WB": (0.0, 0.2), "GROUND": (0.3, 1.0)}
SCENE_SPLIT = 0.25


def friction_scene(truth: np.ndarray) -> np.ndarray:
    """True where the truth is a WB-like (low-friction) value."""
    return np.asarray(truth) < SCENE_SPLIT


def range_error(pred: np.ndarray, low: float, high: float) -> np.ndarray:
    pred = np.asarray(pred)
    lo, hi = PHYSICAL_RANGE["friction"]
    err = np.where(pred < low, low - pred, np.where(pred > high, pred - high, 0.0))
    return np.where(np.isfinite(pred), err, max(low - lo, hi - high))


def friction_range_error(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    low_scene = friction_scene(truth)
    wb = range_error(pred, *FRICTION_RANGES["WB"])
    ground = range_error(pred, *FRICTION_RANGES["GROUND"])
    return np.where(low_scene, wb, ground)
