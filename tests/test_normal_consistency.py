"""The normal-consistency term (``--weight normal=W``; 10 in the cpu preset, off in the paper one): its face pairs,
its value where the answer is known, and its gradient against finite differences."""

from __future__ import annotations

import numpy as np
import torch
import trimesh

from cmr_cli.losses import face_adjacency, normal_consistency_loss
from cmr_cli.mesh import symmetric_icosphere


def _grid(n=5):
    """A flat ``n x n`` vertex grid (z = 0), two triangles a cell."""
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            f += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return v, np.array(f)


def test_face_pairs_match_trimesh():
    m = symmetric_icosphere(2)
    faces = np.asarray(m.faces)
    got = {tuple(sorted(p)) for p in face_adjacency(faces).tolist()}
    want = {tuple(sorted(p)) for p in trimesh.Trimesh(np.asarray(m.verts), faces, process=False).face_adjacency.tolist()}
    assert got == want and len(got) == len(faces) * 3 // 2


def test_zero_on_a_plane_small_on_a_sphere_large_with_needles():
    v, f = _grid()
    flat = normal_consistency_loss(torch.tensor(v)[None], torch.tensor(f), face_adjacency(f))
    assert float(flat) < 1e-10  # 0 up to the normalisation's eps
    m = symmetric_icosphere(3)
    faces = torch.as_tensor(np.asarray(m.faces))
    pairs = face_adjacency(np.asarray(m.faces))
    sphere = torch.as_tensor(np.asarray(m.verts), dtype=torch.float64)[None]
    smooth = float(normal_consistency_loss(sphere, faces, pairs))
    # an icosphere of level 3: neighbouring normals about 9 degrees apart, 1 - cos ~ 0.012
    assert 0.002 < smooth < 0.02
    rng = np.random.default_rng(0)
    spiky = sphere.clone()
    tips = rng.choice(sphere.shape[1], size=sphere.shape[1] // 20, replace=False)
    spiky[0, tips] *= 1.5
    assert float(normal_consistency_loss(spiky, faces, pairs)) > 5 * smooth
    assert abs(float(normal_consistency_loss(sphere * 7.0, faces, pairs)) - smooth) < 1e-9  # scale-free (up to eps)


def test_gradient_matches_finite_differences():
    m = symmetric_icosphere(1)
    faces = torch.as_tensor(np.asarray(m.faces))
    pairs = face_adjacency(np.asarray(m.faces))
    g = torch.Generator().manual_seed(0)
    v = (torch.as_tensor(np.asarray(m.verts), dtype=torch.float64)
         + 0.05 * torch.randn(len(m.verts), 3, generator=g, dtype=torch.float64))[None].requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: normal_consistency_loss(x, faces, pairs), (v,), eps=1e-6, atol=1e-6)
    # on the flat grid the gradient is finite (zero: a minimum)
    vg, fg = _grid()
    x = torch.tensor(vg)[None].requires_grad_(True)
    normal_consistency_loss(x, torch.tensor(fg), face_adjacency(fg)).backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().max() < 1e-9
