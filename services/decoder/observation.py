"""The decoder's observation: the one function both training and the live service use.

Dataset rows and live messages carry the same field names (``proto.messages.Proprioception``),
so :func:`observation` takes a mapping of those names to arrays (an open HDF5 episode, or
:func:`live_fields` of a message pair) and returns the proprioceptive vector o^p and the
exteroceptive vector o^g with any leading (time) dimensions preserved.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from proto.messages import HeightSamples, Proprioception

# Order defines the layout of o^p. foot_position_world is left out on purpose: a world
# position is not something terrain properties can be read from, and it does not generalise.
PROPRIO_FIELDS = (
    "command",
    "base_linear_velocity",
    "base_angular_velocity",
    "projected_gravity",
    "joint_position",
    "joint_velocity",
    "joint_target",
)
PHASE_FIELD = "leg_phase"
CONTACT_FIELD = "foot_contact"
HEIGHTS_FIELD = "heights"

# A ray that hit nothing reads as "far below the foot"; clipping keeps a cliff edge or a
# missing sample from dominating the input statistics.
HEIGHT_CLIP_M = 1.0
HEIGHT_NO_HIT_M = -HEIGHT_CLIP_M


def proprio_dim() -> int:
    # 4x3 body + 3x12 joints + 2x4 phase (sin, cos) + 4 contacts. The paper lists command, joint,
    # body and leg phase; the contact flags are added, as a real robot's state estimator has them.
    return 12 + 36 + 8 + 4


CONTACT_COLUMNS = slice(-4, None)  # o^p ends with the four feet's contact flags


def observation(fields: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """o^p (..., proprio_dim()) and o^g (..., 4 * N) as float32 from Proprioception-named arrays
    plus ``heights`` (..., 4, N)."""
    parts = [np.asarray(fields[name], dtype=np.float32) for name in PROPRIO_FIELDS]
    # The phase is cyclic: sin/cos keeps 0.99 next to 0.0.
    phase = 2.0 * np.pi * np.asarray(fields[PHASE_FIELD], dtype=np.float32)
    parts += [np.sin(phase), np.cos(phase), np.asarray(fields[CONTACT_FIELD], dtype=np.float32)]
    proprio = np.concatenate(parts, axis=-1).astype(np.float32, copy=False)
    heights = np.asarray(fields[HEIGHTS_FIELD], dtype=np.float32)
    heights = np.clip(np.nan_to_num(heights, nan=HEIGHT_NO_HIT_M), -HEIGHT_CLIP_M, HEIGHT_CLIP_M)
    extero = heights.reshape(*heights.shape[:-2], heights.shape[-2] * heights.shape[-1])
    return proprio, extero


def live_fields(proprioception: Proprioception, heights: HeightSamples) -> dict[str, np.ndarray]:
    """The same named arrays a dataset row has, from one live message pair."""
    fields = {name: np.asarray(getattr(proprioception, name)) for name in (*PROPRIO_FIELDS, PHASE_FIELD)}
    fields[CONTACT_FIELD] = np.asarray(proprioception.foot_contact, dtype=np.uint8)
    fields[HEIGHTS_FIELD] = heights.heights.to_numpy()
    return fields


def pad_window(rows: np.ndarray, history: int) -> tuple[np.ndarray, np.ndarray]:
    """Front-zero-pad the newest ``history`` rows (n, D) to (history, D) plus a validity mask.

    The current step is always the last row, as in training (paper: zero padding for missing
    history)."""
    rows = rows[-history:]
    n = rows.shape[0]
    out = np.zeros((history, rows.shape[1]), dtype=np.float32)
    valid = np.zeros(history, dtype=bool)
    if n:
        out[history - n :] = rows
        valid[history - n :] = True
    return out, valid
