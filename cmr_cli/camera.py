"""Camera core: unit quaternions, rotations and the weak-perspective camera.

Conventions (the release's, which the paper's camera ``pi = (s, t, q)`` follows):

- A quaternion is ``[w, x, y, z]``, unit norm, with ``w >= 0`` after canonicalisation;
  it is an *active* rotation: ``X_cam = R(q) @ X``.
- A camera is 7 numbers ``[s, tx, ty, qw, qx, qy, qz]`` (tensor ``(B, 7)``).
- Projection: ``x2d = s * (R X)[:, :2] + [tx, ty]`` in normalised crop coordinates in
  [-1, 1], x to the right, y down. The camera looks along +z: a point with smaller
  ``(R X)_z`` is nearer to the viewer.
- Horizontal flip of the image (x -> -x in normalised coordinates) maps the camera to
  ``R -> D R D`` with ``D = diag(-1, 1, 1)`` and ``tx -> -tx``; for the quaternion this
  is ``[w, x, y, z] -> [w, x, -y, -z]``.

Every function is batched over leading dimensions, differentiable (but
:func:`rotation_error_deg`, a report) and device agnostic. The numpy rotation helpers that
the torch-free code needs (SfM previews and scores, evaluation figures) live in
:mod:`cmr_cli.rotation` and are re-exported here.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from .rotation import axis_entries, axis_rotation_np, rotation_angle_deg

__all__ = [
    "Camera", "quat_normalize", "quat_canonical", "quat_mul", "quat_conj", "quat_to_rotmat",
    "rotmat_to_quat", "quat_flip", "project", "project_with_depth", "flip_camera",
    "rotation_error_deg", "rotation_angle_deg", "euler_to_rotmat", "axis_rotation", "axis_rotation_np",
    "axis_angle_to_rotmat", "random_rotations",
]


class Camera(NamedTuple):
    """A batch of weak-perspective cameras, split into named parts.

    Attributes:
        scale: ``(B,)`` scale ``s``.
        trans: ``(B, 2)`` translation ``[tx, ty]`` in normalised crop coordinates.
        quat: ``(B, 4)`` unit quaternion ``[w, x, y, z]``.
    """

    scale: Tensor
    trans: Tensor
    quat: Tensor

    @staticmethod
    def from_tensor(cam: Tensor) -> "Camera":
        """Split a ``(B, 7)`` camera tensor ``[s, tx, ty, qw, qx, qy, qz]``."""
        return Camera(cam[..., 0], cam[..., 1:3], cam[..., 3:7])

    def to_tensor(self) -> Tensor:
        """The ``(B, 7)`` tensor ``[s, tx, ty, qw, qx, qy, qz]``."""
        return torch.cat([self.scale[..., None], self.trans, self.quat], dim=-1)


def quat_normalize(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Normalise quaternions ``(..., 4)`` to unit norm."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_canonical(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` with ``w >= 0`` (q and -q are the same rotation)."""
    q = quat_normalize(q)
    sign = torch.where(q[..., :1] < 0, -torch.ones_like(q[..., :1]), torch.ones_like(q[..., :1]))
    return q * sign


def quat_conj(q: Tensor) -> Tensor:
    """Conjugate ``[w, -x, -y, -z]`` of quaternions ``(..., 4)``."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of quaternions ``(..., 4)``; ``R(a*b) = R(a) R(b)``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_to_rotmat(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (normalised first)."""
    w, x, y, z = quat_normalize(q).unbind(-1)
    r = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` with ``w >= 0`` of rotation matrices ``(..., 3, 3)``.

    Uses the numerically stable branch (largest of w, x, y, z) per matrix.
    """
    m = R.reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    # 4*w^2, 4*x^2, 4*y^2, 4*z^2
    sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                      1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    root = torch.sqrt(sq.clamp_min(1e-12))  # 2*|component|
    cands = torch.stack([
        torch.stack([root[:, 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1) / (2 * root[:, 0:1]),
        torch.stack([m21 - m12, root[:, 1] ** 2, m10 + m01, m02 + m20], -1) / (2 * root[:, 1:2]),
        torch.stack([m02 - m20, m10 + m01, root[:, 2] ** 2, m12 + m21], -1) / (2 * root[:, 2:3]),
        torch.stack([m10 - m01, m02 + m20, m21 + m12, root[:, 3] ** 2], -1) / (2 * root[:, 3:4]),
    ], dim=1)  # (N, 4 candidates, 4)
    best = sq.argmax(dim=-1)
    q = cands[torch.arange(m.shape[0], device=R.device), best]
    return quat_canonical(q).reshape(R.shape[:-2] + (4,))


def quat_flip(q: Tensor) -> Tensor:
    """Quaternion of ``D R(q) D`` with ``D = diag(-1, 1, 1)``: ``[w, x, -y, -z]``."""
    return q * q.new_tensor([1.0, 1.0, -1.0, -1.0])


def project_with_depth(points: Tensor, cam: Tensor) -> Tensor:
    """Weak-perspective projection keeping depth.

    Args:
        points: ``(B, N, 3)`` points in the canonical (object) frame.
        cam: ``(B, 7)`` cameras ``[s, tx, ty, qw, qx, qy, qz]``.

    Returns:
        ``(B, N, 3)``: ``[x, y]`` in normalised crop coordinates (x right, y down) and
        ``z = s * (R X)_z``, the depth scaled like x and y (smaller is nearer).
    """
    c = Camera.from_tensor(cam)
    R = quat_to_rotmat(c.quat)  # (B, 3, 3)
    X = torch.einsum("bij,bnj->bni", R, points) * c.scale[:, None, None]
    return torch.cat([X[..., :2] + c.trans[:, None, :], X[..., 2:]], dim=-1)


def project(points: Tensor, cam: Tensor) -> Tensor:
    """Weak-perspective projection ``s * (R X)[:, :2] + t``.

    Args:
        points: ``(B, N, 3)`` canonical-frame points.
        cam: ``(B, 7)`` cameras.

    Returns:
        ``(B, N, 2)`` normalised crop coordinates in [-1, 1] (x right, y down).
    """
    return project_with_depth(points, cam)[..., :2]


def flip_camera(cam: Tensor) -> Tensor:
    """The camera ``(B, 7)`` that sees the horizontally mirrored image.

    If ``p = project(X, cam)`` then ``project(X', flip_camera(cam))`` equals ``p`` with x
    negated, where ``X'`` is ``X`` mirrored across x = 0 (``X' = D X``) — that is, the
    mirrored image of the mirrored object. Applied with keypoint permutation by the
    category's flip pairs this keeps 3D keypoints reprojecting onto the flipped 2D ones.

    Note: this is the exact mirror ``x_n -> -x_n`` of normalised coordinates. The crop
    pipeline mirrors in pixels (``x -> W - x - 1``) and then normalises with
    ``x_n = 2x/W - 1`` (the release's formulas), which is ``x_n -> -x_n - 2/W``, a
    sub-pixel offset. The dataset applies its own pixel flip consistently; use this
    function on cameras in normalised coordinates.
    """
    s, t, q = Camera.from_tensor(cam)
    t = t * t.new_tensor([-1.0, 1.0])
    return Camera(s, t, quat_flip(q)).to_tensor()


def rotation_error_deg(Ra: Tensor, Rb: Tensor) -> Tensor:
    """:func:`rotation_angle_deg` of tensors ``(..., 3, 3)``: ``(...)`` degrees, with
    ``Ra``'s dtype and device. A report, not differentiable (computed in float64 numpy)."""
    a = Ra.detach().cpu().double().numpy()
    b = Rb.detach().cpu().double().numpy()
    return torch.from_numpy(np.asarray(rotation_angle_deg(a, b))).to(device=Ra.device, dtype=Ra.dtype)


def axis_angle_to_rotmat(axis_angle: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` from axis-angle vectors ``(..., 3)`` (radians)."""
    angle = axis_angle.norm(dim=-1, keepdim=True)
    half = angle / 2
    small = angle < 1e-8
    scale = torch.where(small, 0.5 - angle ** 2 / 48, torch.sin(half) / angle.clamp_min(1e-12))
    q = torch.cat([torch.cos(half), axis_angle * scale], dim=-1)
    return quat_to_rotmat(q)


def axis_rotation(axis: str, angle: Tensor) -> Tensor:
    """Rotations ``(..., 3, 3)`` about ``axis`` (``"x"``, ``"y"`` or ``"z"``) by ``angle
    (...)`` radians (right-hand rule: active, counter-clockwise looking down the axis)."""
    entries = axis_entries(axis, torch.cos(angle), torch.sin(angle), torch.ones_like(angle), torch.zeros_like(angle))
    return torch.stack(entries, -1).reshape(angle.shape + (3, 3))


def euler_to_rotmat(azimuth: Tensor, elevation: Tensor, roll: Tensor) -> Tensor:
    """Object-to-camera rotations ``(..., 3, 3)`` from viewing angles in radians.

    ``R = Rz(roll) @ Rx(elevation) @ Ry(azimuth)``: the object is first turned about its
    own y axis (azimuth), then tilted about the camera's x axis (elevation), then rolled
    in the image plane. With all three zero the camera looks along +z of the object.
    """
    return axis_rotation("z", roll) @ axis_rotation("x", elevation) @ axis_rotation("y", azimuth)


def random_rotations(n: int, generator: torch.Generator | None = None, dtype: torch.dtype | None = None) -> Tensor:
    """``(n, 3, 3)`` rotations drawn uniformly from SO(3) (``dtype`` default float64)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64 if dtype is None else dtype)
    return quat_to_rotmat(q)


def deg2rad(x: float) -> float:
    return x * math.pi / 180.0
