"""The outline chamfer term (losses.mask_outline / mask_chamfer_loss): known outlines,
known values, finite-difference gradients, and its place in the objective."""

import numpy as np
import pytest
import torch

from cmr_cli.losses import LossWeights, mask_chamfer_loss, mask_outline


def _px(points, valid, S):
    """Outline points back to (row, col) pixel indices."""
    p = points[valid]
    return sorted(((int(round((y + 1) * S / 2)), int(round((x + 1) * S / 2))) for x, y in p.tolist()))


def test_outline_of_a_square_is_its_ring_of_pixels():
    S = 8
    m = torch.zeros(2, S, S)
    m[0, 2:6, 1:6] = 1  # 4 x 5 block: 4 * 5 - 2 * 3 = 14 ring pixels
    m[1, 0:3, 0:3] = 1  # touching the border: the border counts as outside, 9 - 1 = 8
    o = mask_outline(m)
    assert o.points.shape == (2, 14, 2)
    assert o.valid.sum(1).tolist() == [14, 8]
    ring0 = sorted((r, c) for r in range(2, 6) for c in range(1, 6) if r in (2, 5) or c in (1, 5))
    assert _px(o.points[0], o.valid[0], S) == ring0
    assert _px(o.points[1], o.valid[1], S) == sorted((r, c) for r in range(3) for c in range(3) if (r, c) != (1, 1))
    assert torch.equal(o.inside, m > 0.5)


def test_loss_is_zero_with_a_vertex_on_every_outline_pixel_and_none_outside():
    m = torch.zeros(1, 16, 16)
    m[0, 3:12, 4:10] = 1
    o = mask_outline(m)
    v = torch.cat([o.points[:, o.valid[0]], torch.tensor([[[2 * 7 / 16 - 1, 2 * 6 / 16 - 1]]])], 1)  # + an inner one
    assert mask_chamfer_loss(v, o).item() == 0.0


def test_known_value_one_vertex_outside():
    S = 8
    m = torch.zeros(1, S, S)
    m[0, 2:6, 2:6] = 1
    o = mask_outline(m)
    u = 2.0 / S  # one pixel in normalised units
    # one vertex on the outline pixel (row 3, col 5), one outside at (row 3, col 7)
    v = torch.tensor([[[2 * 5 / S - 1, 2 * 3 / S - 1], [2 * 7 / S - 1, 2 * 3 / S - 1]]], dtype=torch.float64)
    ring = [(r, c) for r in range(2, 6) for c in range(2, 6) if r in (2, 5) or c in (2, 5)]
    # outline -> nearest vertex: squared pixel distances to the nearer of (3, 5) and (3, 7)
    d_out = [min((r - 3) ** 2 + (c - 5) ** 2, (r - 3) ** 2 + (c - 7) ** 2) for r, c in ring]
    to_vert = np.mean(d_out) * u * u
    to_mask = (2 ** 2 * u * u) / 2  # the outside vertex is 2 px from (3, 5); mean over the 2 vertices
    assert mask_chamfer_loss(v, o).item() == pytest.approx(to_vert + to_mask, rel=1e-9)


def test_gradient_matches_finite_differences():
    torch.manual_seed(0)
    m = torch.zeros(2, 12, 12)
    m[0, 2:9, 3:7] = 1
    m[1, 5:11, 1:11] = 1
    o = mask_outline(m)
    o = o._replace(points=o.points.double())
    v = (torch.rand(2, 7, 2, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: mask_chamfer_loss(x, o), (v,), eps=1e-6, atol=1e-6)


def test_a_missing_part_pulls_the_nearest_vertex_towards_it():
    S = 32
    m = torch.zeros(1, S, S)
    m[0, 10:20, 8:20] = 1
    m[0, 14:16, 20:30] = 1  # a thin "tail" the vertices lack
    o = mask_outline(m)
    ys, xs = torch.meshgrid(torch.arange(10, 20), torch.arange(8, 20), indexing="ij")
    v = torch.stack([2 * xs.flatten() / S - 1, 2 * ys.flatten() / S - 1], -1)[None].float().requires_grad_()
    mask_chamfer_loss(v, o).backward()
    g = v.grad[0]
    tip = int(torch.argmax(v[0, :, 0] - (v[0, :, 1] - (2 * 14.5 / S - 1)).abs()).item())
    assert g[tip, 0] < 0  # descent moves it right, along the tail
    assert g[:, 0].sum() < 0


def test_empty_masks_add_nothing():
    m = torch.zeros(3, 8, 8)
    m[1, 2:5, 2:5] = 1
    o = mask_outline(m)
    v = torch.zeros(3, 4, 2, requires_grad=True)
    only = mask_outline(m[1:2])
    loss = mask_chamfer_loss(v, o)
    assert torch.isfinite(loss)
    assert loss.item() == pytest.approx(mask_chamfer_loss(v[1:2].detach(), only).item() / 3)
    loss.backward()
    assert torch.isfinite(v.grad).all() and v.grad[0].abs().sum() == 0 and v.grad[2].abs().sum() == 0


def test_objective_adds_the_term_only_with_a_weight():
    from cmr_cli.mesh import symmetric_icosphere
    from cmr_cli.model import MeshTopology
    from cmr_cli.train.objective import Objective

    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1))
    B, S = 2, 32
    verts = torch.tensor(topo.verts)[None].repeat(B, 1, 1) * 0.5
    cam = torch.tensor([[0.8, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]]).repeat(B, 1)
    mask = torch.zeros(B, S, S)
    mask[:, 8:24, 8:24] = 1

    class Out:  # the fields of ModelOutput the shape terms read
        pass

    out = Out()
    out.verts, out.delta, out.cam, out.kp3d = verts, torch.zeros_like(verts), cam, verts[:, :3]
    out.vert2kp, out.cam_head, out.uv_image, out.tex_flow = torch.full((3, topo.num_verts), 1 / topo.num_verts), None, None, None
    kp = torch.zeros(B, 3, 3)
    w0 = LossWeights(tex=0, tex_dt=0)
    assert "mask_chamfer" not in Objective(topo, w0, mask_size=S)(out, torch.rand(B, 3, S, S), mask, kp, cam).terms
    w1 = LossWeights(tex=0, tex_dt=0, mask_chamfer=1.0)
    res = Objective(topo, w1, mask_size=S)(out, torch.rand(B, 3, S, S), mask, kp, cam)
    assert res.terms["mask_chamfer"].item() > 0
    from cmr_cli.camera import project
    assert res.terms["mask_chamfer"].item() == pytest.approx(
        mask_chamfer_loss(project(verts, cam), mask_outline(mask)).item())
