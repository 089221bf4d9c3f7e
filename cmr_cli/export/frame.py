"""The one fixed transform from the canonical object frame to the viewer (glTF) frame.

Canonical frame (the release's, set by the SfM alignment; right-handed):

- ``+X``: from the object's right to its left (the symmetry plane is ``x = 0``);
- ``+Y``: from the crown to the tail, i.e. towards the back (the head is at ``-Y``);
- ``+Z``: ``X x Y``, dorsal: up, out of the bird's back.

glTF frame: ``+Y`` up, ``+Z`` towards the viewer ("front"), ``+X`` to the viewer's right.

The transform is the proper rotation (det +1; -90 degrees about X)::

    glTF +Y (up)    = canonical +Z (dorsal)
    glTF +Z (front) = canonical -Y (the head direction)
    glTF +X         = Y_gltf x Z_gltf = (+Z_c) x (-Y_c) = canonical +X

    (x, y, z)_gltf = (x, z, -y)_canonical

so the object stands upright and faces the viewer: its head points at ``+Z``, its back
(tail) at ``-Z``, its dorsal side at ``+Y`` and its left side on the viewer's right
(``+X``), as a bird facing you shows it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CANONICAL_TO_GLTF", "FRAMES", "canonical_to_gltf", "gltf_to_canonical", "to_frame"]

#: The frames a writer can write: ``gltf`` (:func:`canonical_to_gltf`) or ``canonical`` (as held).
FRAMES = ("gltf", "canonical")

#: ``(3, 3)`` rotation ``R`` with ``p_gltf = R @ p_canonical`` (rows: glTF X, Y, Z axes
#: written in canonical coordinates).
CANONICAL_TO_GLTF = np.array([[1.0, 0.0, 0.0],
                              [0.0, 0.0, 1.0],
                              [0.0, -1.0, 0.0]])
CANONICAL_TO_GLTF.setflags(write=False)


def canonical_to_gltf(points: np.ndarray) -> np.ndarray:
    """Points or directions ``(..., 3)`` in the canonical frame -> the glTF frame
    (``(x, y, z) -> (x, z, -y)``), float64. Normals transform the same way (rotation)."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got {p.shape}")
    return p @ CANONICAL_TO_GLTF.T


def gltf_to_canonical(points: np.ndarray) -> np.ndarray:
    """The inverse of :func:`canonical_to_gltf`: ``(x, y, z)_gltf -> (x, -z, y)``."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got {p.shape}")
    return p @ CANONICAL_TO_GLTF


def to_frame(points: np.ndarray, frame: str) -> np.ndarray:
    """Canonical-frame points or directions ``(..., 3)`` in the output ``frame`` (float64):
    ``"gltf"`` through :func:`canonical_to_gltf`, ``"canonical"`` as they are."""
    if frame == "gltf":
        return canonical_to_gltf(points)
    if frame == "canonical":
        return np.asarray(points, dtype=np.float64)
    raise ValueError(f"frame must be 'gltf' or 'canonical', got {frame!r}")
