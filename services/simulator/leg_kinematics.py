"""Closed-form kinematics of the A1 leg (abduction, hip, knee) in the hip frame.

Geometry from pybullet_data's a1.urdf: a lateral hip offset of 0.08505 m, thigh and calf 0.2 m.
Frames: x forward, y left, z up; the hip frame is parallel to the base frame.
"""

from __future__ import annotations

import numpy as np

THIGH = 0.2
CALF = 0.2
HIP_OFFSET = 0.08505
# Leg order FR, FL, RR, RL (proto.messages.FOOT_NAMES): right legs have the offset to -y.
SIDE = np.array([-1.0, 1.0, -1.0, 1.0])
# Hip joint origins in the base's URDF frame; pybullet reports the base at its centre of mass.
HIP_URDF = np.array([[0.183, -0.047, 0.0], [0.183, 0.047, 0.0], [-0.183, -0.047, 0.0], [-0.183, 0.047, 0.0]])
BASE_COM_URDF = np.array([0.012731, 0.002186, 0.000515])
HIP_FROM_COM = HIP_URDF - BASE_COM_URDF
KNEE_MIN, KNEE_MAX = -2.69653369433, -0.916297857297
_COS_KNEE_MIN, _COS_KNEE_MAX = np.cos(-KNEE_MIN), np.cos(-KNEE_MAX)


def inverse(foot_hip: np.ndarray) -> np.ndarray:
    """Joint angles (4, 3) putting each foot at `foot_hip` (4, 3), hip-frame positions.

    Out-of-reach targets are pulled back to the reachable shell instead of producing NaN.
    """
    x, y, z = foot_hip[:, 0], foot_hip[:, 1], foot_hip[:, 2]
    l_hip = HIP_OFFSET * SIDE
    cos_knee = (x * x + y * y + z * z - l_hip**2 - THIGH**2 - CALF**2) / (2 * THIGH * CALF)
    knee = -np.arccos(np.minimum(np.maximum(cos_knee, _COS_KNEE_MIN), _COS_KNEE_MAX))
    leg = np.sqrt(THIGH**2 + CALF**2 + 2 * THIGH * CALF * np.cos(knee))
    hip = np.arcsin(np.minimum(np.maximum(-x / leg, -1.0), 1.0)) - knee / 2
    c = leg * np.cos(hip + knee / 2)
    abduction = np.arctan2(c * y + l_hip * z, l_hip * y - c * z)
    return np.column_stack([abduction, hip, knee])


def forward(q: np.ndarray) -> np.ndarray:
    """Hip-frame foot positions (4, 3) for joint angles (4, 3)."""
    a, h, k = q[:, 0], q[:, 1], q[:, 2]
    l_hip = HIP_OFFSET * SIDE
    # Sagittal-plane foot position of the thigh/calf chain, then rotate about x by abduction.
    x = -THIGH * np.sin(h) - CALF * np.sin(h + k)
    zs = -THIGH * np.cos(h) - CALF * np.cos(h + k)
    y = l_hip * np.cos(a) - zs * np.sin(a)
    z = l_hip * np.sin(a) + zs * np.cos(a)
    return np.stack([x, y, z], axis=1)
