"""Camera core: quaternions, projection by hand, and the mirror of a camera."""

from __future__ import annotations

import math

import numpy as np
import torch

from cmr_cli.camera import (Camera, flip_camera, project, project_with_depth, quat_canonical, quat_conj,
                            quat_flip, quat_mul, quat_to_rotmat, random_rotations, rotation_error_deg,
                            rotmat_to_quat)

G = lambda s: torch.Generator().manual_seed(s)  # noqa: E731


def _rand_quats(n, seed=0):
    return quat_canonical(torch.randn(n, 4, generator=G(seed), dtype=torch.float64))


def test_quat_rotmat_round_trip_and_w_nonnegative():
    q = _rand_quats(500)
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=torch.float64).expand(500, 3, 3)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(500, dtype=torch.float64))
    q2 = rotmat_to_quat(R)
    assert torch.all(q2[:, 0] >= 0)
    torch.testing.assert_close(q2, q, atol=1e-10, rtol=0)
    torch.testing.assert_close(quat_to_rotmat(q2), R, atol=1e-10, rtol=0)
    # q and -q are one rotation; canonical form has w >= 0.
    torch.testing.assert_close(quat_to_rotmat(-q), R)
    # Near-180-degree rotations (w ~ 0) take the stable branches.
    special = torch.tensor([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1e-9, 0.6, 0.8, 0]], dtype=torch.float64)
    back = rotmat_to_quat(quat_to_rotmat(special))
    torch.testing.assert_close(quat_to_rotmat(back), quat_to_rotmat(special), atol=1e-9, rtol=0)
    assert torch.all(back[:, 0] >= 0)
    # Batched over extra leading dims.
    assert rotmat_to_quat(R.reshape(5, 100, 3, 3)).shape == (5, 100, 4)


def test_quat_mul_composes_rotations():
    a, b = _rand_quats(50, 1), _rand_quats(50, 2)
    torch.testing.assert_close(quat_to_rotmat(quat_mul(a, b)), quat_to_rotmat(a) @ quat_to_rotmat(b),
                               atol=1e-12, rtol=0)
    ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(50, 4)
    torch.testing.assert_close(quat_mul(a, quat_conj(a)), ident, atol=1e-12, rtol=0)
    # Known case: 90 degrees about z twice is 180 about z.
    qz = torch.tensor([[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]], dtype=torch.float64)
    torch.testing.assert_close(quat_canonical(quat_mul(qz, qz)), torch.tensor([[0.0, 0, 0, 1]], dtype=torch.float64),
                               atol=1e-12, rtol=0)


def test_projection_by_hand():
    # 90 degrees about z: R [x, y, z] = [-y, x, z].
    q = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    cam = torch.tensor([[2.0, 0.1, -0.2] + q], dtype=torch.float64)
    X = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [-1.0, 0.5, 0.25]]], dtype=torch.float64)
    want = torch.tensor([[[2 * -2.0 + 0.1, 2 * 1.0 - 0.2], [0.1, -0.2], [2 * -0.5 + 0.1, 2 * -1.0 - 0.2]]],
                        dtype=torch.float64)
    torch.testing.assert_close(project(X, cam), want, atol=1e-12, rtol=0)
    d = project_with_depth(X, cam)
    torch.testing.assert_close(d[..., 2], 2 * X[..., 2], atol=1e-12, rtol=0)
    c = Camera.from_tensor(cam)
    assert c.scale.shape == (1,) and c.trans.shape == (1, 2) and c.quat.shape == (1, 4)
    torch.testing.assert_close(c.to_tensor(), cam)


def test_flip_camera_consistency():
    B, N = 8, 20
    q = _rand_quats(B, 3)
    s = torch.rand(B, 1, dtype=torch.float64, generator=G(4)) + 0.5
    t = torch.rand(B, 2, dtype=torch.float64, generator=G(5)) - 0.5
    cam = torch.cat([s, t, q], 1)
    X = torch.randn(B, N, 3, dtype=torch.float64, generator=G(6))
    D = X.new_tensor([-1.0, 1.0, 1.0])
    fc = flip_camera(cam)
    # The mirrored object seen by the flipped camera is the mirrored image.
    torch.testing.assert_close(project(X * D, fc), project(X, cam) * X.new_tensor([-1.0, 1.0]),
                               atol=1e-12, rtol=0)
    # R -> D R D, w stays >= 0, flipping twice is the identity.
    Dm = torch.diag(D)
    torch.testing.assert_close(quat_to_rotmat(fc[:, 3:]), Dm @ quat_to_rotmat(q) @ Dm, atol=1e-12, rtol=0)
    torch.testing.assert_close(quat_flip(q), fc[:, 3:])
    assert torch.all(fc[:, 3] >= 0)
    torch.testing.assert_close(flip_camera(fc), cam)


def test_differentiable_and_rotation_error():
    q = _rand_quats(4, 7).requires_grad_(True)
    X = torch.randn(4, 5, 3, dtype=torch.float64, generator=G(8))
    cam = torch.cat([torch.ones(4, 1, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64), q], 1)
    project(X, cam).sum().backward()
    assert torch.isfinite(q.grad).all()
    assert torch.autograd.gradcheck(lambda qq: quat_to_rotmat(qq), (q.detach().clone().requires_grad_(True),))
    R = random_rotations(10, generator=G(9))
    assert rotation_error_deg(R, R).max() < 1e-5
    qz = torch.tensor([[math.cos(math.pi / 12), 0, 0, math.sin(math.pi / 12)]], dtype=torch.float64)
    err = rotation_error_deg(R[:1], R[:1] @ quat_to_rotmat(qz))
    np.testing.assert_allclose(err.numpy(), [30.0], atol=1e-6)
