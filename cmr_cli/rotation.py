"""Rotation helpers in numpy, for the code that must not import torch (the SfM previews
and scores, the evaluation figures). :mod:`cmr_cli.camera` re-exports them next to its
torch functions.

Conventions: rotation matrices ``(..., 3, 3)`` act on column vectors (active rotations);
angles in radians unless a name says degrees.
"""

from __future__ import annotations

import numpy as np

__all__ = ["axis_entries", "axis_rotation_np", "rotation_angle_deg"]


def rotation_angle_deg(Ra, Rb) -> np.ndarray:
    """Geodesic angle in degrees ``(...)`` between rotation matrices ``(..., 3, 3)``
    (numpy): ``arccos((trace(Ra^T Rb) - 1) / 2)``, the cosine clipped to [-1, 1]."""
    rel = np.einsum("...ji,...jk->...ik", Ra, Rb)
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def axis_entries(axis: str, c, s, one, zero) -> list:
    """The nine entries, row by row, of the rotation about ``axis`` by the angle whose
    cosine and sine are ``c`` and ``s``: the right-hand rule, ``Rz = [[c, -s, 0], [s, c, 0],
    [0, 0, 1]]``, ``Rx = [[1, 0, 0], [0, c, -s], [0, s, c]]``, ``Ry = [[c, 0, s], [0, 1, 0],
    [-s, 0, c]]``."""
    if axis == "x":
        return [one, zero, zero, zero, c, -s, zero, s, c]
    if axis == "y":
        return [c, zero, s, zero, one, zero, -s, zero, c]
    if axis == "z":
        return [c, -s, zero, s, c, zero, zero, zero, one]
    raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")


def axis_rotation_np(axis: str, angle) -> np.ndarray:
    """:func:`cmr_cli.camera.axis_rotation` in numpy: ``(..., 3, 3)`` float64 from ``angle (...)`` radians
    (a number gives one ``(3, 3)`` matrix)."""
    a = np.asarray(angle, dtype=np.float64)
    entries = axis_entries(axis, np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a))
    return np.stack(entries, -1).reshape(a.shape + (3, 3))
