"""Mesh core: icosphere counts, exact bilateral symmetry, face order, Laplacian, UV seam."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmr_cli.mesh import (Laplacian, cotangent_laplacian, expand_free, icosphere, sample_uv_texture,
                          smoothness_energy, sphere_uv, symmetric_icosphere, symmetric_mesh, to_free)

MIRROR = np.array([-1.0, 1.0, 1.0])


@pytest.mark.parametrize("level,nv,nf", [(3, 642, 1280), (4, 2562, 5120)])
def test_icosphere_counts(level, nv, nf):
    v, f = icosphere(level)
    assert v.shape == (nv, 3) and f.shape == (nf, 3)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    m = symmetric_icosphere(level)
    assert (m.num_verts, m.num_faces) == (nv, nf)
    assert m.num_indep + 2 * m.num_sym == nv
    assert m.num_self_faces + 2 * m.num_sym_faces == nf


def test_level3_symmetry_counts_and_exactness():
    m = symmetric_icosphere(3)
    assert m.num_indep == 32 and m.num_sym == 305 and m.num_free == 337
    assert np.all(m.verts[:32, 0] == 0.0)
    assert np.all(m.verts[32:32 + 305, 0] > 0)
    # Exact (bitwise) mirror: right half is the left half with x negated.
    np.testing.assert_array_equal(m.verts[m.mirror], m.verts * MIRROR)
    np.testing.assert_array_equal(m.verts[32 + 305:], m.verts[32:32 + 305] * MIRROR)
    assert np.all(m.mirror[m.mirror] == np.arange(m.num_verts))
    np.testing.assert_array_equal(m.mirror[:32], np.arange(32))


def test_expand_free_round_trip():
    m = symmetric_icosphere(3)
    v = torch.from_numpy(m.verts)
    free = to_free(v, m.num_free)
    assert free.shape == (337, 3)
    torch.testing.assert_close(expand_free(free, m.num_indep), v, atol=0, rtol=0)
    # Batched, and any free vertices give an exactly symmetric mesh.
    f = torch.randn(2, 337, 3, dtype=torch.float64)
    full = expand_free(f, m.num_indep)
    assert full.shape == (2, 642, 3)
    assert torch.all(full[:, :32, 0] == 0)
    torch.testing.assert_close(full[:, m.mirror], full * full.new_tensor(MIRROR), atol=0, rtol=0)
    torch.testing.assert_close(to_free(full, 337)[:, 32:], f[:, 32:])


def test_faces_outward_and_twin_order():
    m = symmetric_icosphere(3)
    v, f = m.verts, m.faces
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert vol > 0 and vol == pytest.approx(4 / 3 * np.pi, rel=0.02)
    normals = np.cross(b - a, c - a)
    assert np.all(np.einsum("ij,ij->i", normals, (a + b + c) / 3) > 0)
    s, n = m.num_self_faces, m.num_sym_faces
    fto = m.faces_twin_order
    left, right = np.arange(s, s + n), np.arange(s + n, s + 2 * n)
    np.testing.assert_array_equal(m.mirror[fto[left]], fto[right])
    # Outward right faces are the twin-order ones with the winding reversed.
    np.testing.assert_array_equal(f[right], fto[right][:, [0, 2, 1]])
    assert np.all(m.face_mirror[m.face_mirror] == np.arange(m.num_faces))
    # Self-symmetric faces map onto themselves (as vertex sets).
    for t in f[:s]:
        assert sorted(m.mirror[t]) == sorted(t)
    # Every face, left/right: centroid side.
    cx = v[f].mean(1)[:, 0]
    assert np.all(cx[left] > 0) and np.all(cx[right] < 0)


def test_symmetric_mesh_rejects_asymmetric():
    v, f = icosphere(1)
    v = v.copy()
    v[0] += 0.05
    with pytest.raises(ValueError, match="not symmetric"):
        symmetric_mesh(v, f)


def _plane_patch(n=6, seed=0):
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], 1)
    interior = (xs.ravel() > 0) & (xs.ravel() < n - 1) & (ys.ravel() > 0) & (ys.ravel() < n - 1)
    pts[interior, :2] += rng.uniform(-0.25, 0.25, (interior.sum(), 2))
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, b, d], [a, d, c]]
    return pts, np.array(faces), interior


def test_laplacian_zero_on_plane_patch_and_rows_sum_to_zero():
    pts, faces, interior = _plane_patch()
    L = Laplacian(pts, faces)
    out = L(torch.from_numpy(pts).float())
    assert out[torch.from_numpy(interior)].abs().max() < 1e-5
    assert out[torch.from_numpy(~interior)].abs().max() > 1e-3  # boundary rows are not zero
    m = symmetric_icosphere(3)
    Ls = cotangent_laplacian(m.verts, m.faces)
    np.testing.assert_allclose(Ls @ np.ones(m.num_verts), 0, atol=1e-12)
    # On the sphere, L V points along the (inward) normal: parallel to -v.
    lv = Ls @ m.verts
    cos = np.einsum("ij,ij->i", lv, m.verts) / np.linalg.norm(lv, axis=1)
    assert np.all(cos > 0.99)


def test_torch_laplacian_equals_the_scipy_matrix():
    """Laplacian builds its tensor from the weights' triplets without SciPy: the same matrix
    as cotangent_laplacian, on a jittered mesh (unequal weights) and a plane patch with a
    boundary."""
    m = symmetric_icosphere(2)
    jit = m.verts + 0.05 * np.random.default_rng(0).standard_normal(m.verts.shape)
    for verts, faces in ((jit, m.faces), _plane_patch()[:2]):
        dense = Laplacian(verts, faces).L.to_dense().double().numpy()
        np.testing.assert_allclose(dense, cotangent_laplacian(verts, faces).toarray(), atol=1e-6)


def test_laplacian_gradients():
    m = symmetric_icosphere(3)
    lap = m.laplacian()
    v = torch.from_numpy(m.verts).float()[None].repeat(2, 1, 1).requires_grad_(True)
    e = smoothness_energy(lap, v)
    e.backward()
    assert torch.isfinite(v.grad).all() and v.grad.norm() > 0
    assert lap(v.detach()).shape == (2, 642, 3) and lap(v.detach()[0]).shape == (642, 3)
    # Finite differences on a small mesh in float64.
    m1 = symmetric_icosphere(1)
    lap1 = m1.laplacian()
    x = (torch.from_numpy(m1.verts) + 0.05 * torch.randn(m1.num_verts, 3, dtype=torch.float64,
                                                        generator=torch.Generator().manual_seed(0)))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: smoothness_energy(lap1, t), (x,), eps=1e-6, atol=1e-5)
    assert torch.autograd.gradcheck(lambda t: lap1(t), (x,), eps=1e-6, atol=1e-5)


def test_uv_range_and_seam():
    m = symmetric_icosphere(3)
    uv = sphere_uv(m.verts)
    assert uv.min() >= -1 and uv.max() <= 1
    tuv = sphere_uv(torch.from_numpy(m.verts))
    np.testing.assert_allclose(tuv.numpy(), uv, atol=1e-12)
    fu = m.face_uvs
    assert fu.shape == (1280, 3, 2)
    assert fu[..., 1].min() >= -1 and fu[..., 1].max() <= 1
    assert np.all(fu[..., 0].max(1) - fu[..., 0].min(1) <= 1.0)  # no face spans half the texture
    assert fu[..., 0].min() >= -1 and fu[..., 0].max() < 3
    # Texture value = distance of the texel column from the texture's middle (|u|).
    H, W = 128, 256
    u_cols = (np.arange(W) + 0.5) / W * 2 - 1
    tex = torch.from_numpy(np.abs(u_cols)).float().expand(1, 1, H, W).contiguous()
    raw = uv[m.faces]  # (F, 3, 2) without the seam fix
    crossing = (raw[..., 0].max(1) - raw[..., 0].min(1)) > 1
    assert crossing.sum() >= 4
    cen_fixed = torch.from_numpy(fu[crossing].mean(1)).float()[None]
    cen_naive = torch.from_numpy(raw[crossing].mean(1)).float()[None]
    near = sample_uv_texture(tex, cen_fixed)[0, 0]
    naive = sample_uv_texture(tex, cen_naive)[0, 0]
    assert near.min() > 0.85, near   # samples next to the seam
    assert naive.max() < 0.5         # what a seam-blind lookup would read: the middle
    # Wrapping: u and u + 2 read the same texel; across the seam the lookup blends the edges.
    rnd = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    pts = torch.rand(1, 50, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    a = sample_uv_texture(rnd, pts)
    b = sample_uv_texture(rnd, pts + torch.tensor([2.0, 0.0]))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)
    edge = sample_uv_texture(rnd, torch.tensor([[[1.0, 0.0]]]))[0, :, 0]
    left, right = rnd[0, :, H // 2 - 1:H // 2 + 1, 0].mean(1), rnd[0, :, H // 2 - 1:H // 2 + 1, -1].mean(1)
    torch.testing.assert_close(edge, (left + right) / 2, atol=1e-5, rtol=0)
