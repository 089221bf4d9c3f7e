"""The objective on batches where some images have no true mask (photos with boxes and
keypoints only): the mask-reading terms are the means over the images with one, the
others see every image, and a batch without any mask adds 0 with a zero gradient."""

from __future__ import annotations

import torch

from cmr_cli.losses import LossWeights
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import MeshTopology, ModelOutput
from cmr_cli.render import RasterRenderer
from cmr_cli.train.objective import Objective

MASKED = ("mask", "mask_chamfer", "tex", "tex_dt")


def _batch(B=4, S=48, seed=0):
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 3)
    g = torch.Generator().manual_seed(seed)
    V = topo.verts.shape[0]
    verts = torch.as_tensor(topo.verts).float()[None] * 0.6 + 0.03 * torch.randn(B, V, 3, generator=g)
    q = torch.nn.functional.normalize(torch.randn(B, 4, generator=g), dim=-1)
    cam = torch.cat([torch.full((B, 1), 0.7), 0.05 * torch.randn(B, 2, generator=g), q], -1)
    image, mask = torch.rand(B, 3, S, S, generator=g), (torch.rand(B, S, S, generator=g) > 0.5).float()
    kp = torch.cat([torch.rand(B, 3, 2, generator=g) - 0.5, torch.ones(B, 3, 1)], -1)
    uv = torch.rand(B, 3, 16, 32, generator=g)
    flow = torch.rand(B, 16, 32, 2, generator=g) * 2 - 1
    return topo, verts, cam, image, mask, kp, uv, flow


def _run(has_mask, keep=None, seed=0, w=None):
    topo, verts, cam, image, mask, kp, uv, flow = _batch(seed=seed)
    if keep is not None:
        verts, cam, image, mask, kp, uv, flow = (t[keep] for t in (verts, cam, image, mask, kp, uv, flow))
    B, V = verts.shape[:2]
    v = verts.clone().requires_grad_(True)
    out = ModelOutput(latent=torch.zeros(B, 4), delta=v - verts, verts=v, mean_verts=verts[0], cam=cam,
                      vert2kp=torch.full((3, V), 1.0 / V), kp3d=v[:, :3], tex_flow=flow, uv_image=uv, cam_head=None)
    w = w or LossWeights(mask_chamfer=10.0)
    obj = Objective(topo, w, "l1-ssim", "pred", 48, 48, RasterRenderer(sigma=1e-4))
    res = obj(out, image, mask, kp, cam, None, has_mask)
    res.total.backward()
    return res, v.grad


def test_all_masks_is_the_plain_objective():
    a, ga = _run(None)
    b, gb = _run(torch.ones(4, dtype=torch.bool))
    assert all(torch.equal(a.terms[k], b.terms[k]) for k in a.terms) and torch.equal(ga, gb)


def test_some_masks_mask_terms_over_those_images_other_terms_over_all():
    keep = torch.tensor([True, False, True, False])
    part, g = _run(keep)
    full, _ = _run(None)
    sub, _ = _run(None, keep=keep)
    for k in part.terms:
        want = sub.terms[k] if k in MASKED else full.terms[k]
        assert torch.allclose(part.terms[k], want, rtol=1e-6, atol=1e-7), k
    # the gradient is the whole batch's through the unmasked terms plus the subset's
    # through the masked ones
    w = LossWeights(mask_chamfer=10.0)
    only_unmasked = LossWeights(**{**w.to_dict(), **{k: 0.0 for k in MASKED}})
    only_masked = LossWeights(**{k: (v if k in MASKED else 0.0) for k, v in w.to_dict().items()})
    _, g_all = _run(None, w=only_unmasked)
    _, g_sub = _run(None, keep=keep, w=only_masked)
    want = g_all.clone()
    want[keep] += g_sub
    assert torch.allclose(g, want, rtol=1e-5, atol=1e-8)


def test_no_mask_at_all_adds_zero_with_a_zero_gradient():
    none = torch.zeros(4, dtype=torch.bool)
    res, g = _run(none)
    for k in MASKED:
        assert float(res.terms[k].detach()) == 0.0
    w = LossWeights(mask_chamfer=10.0)
    _, want = _run(None, w=LossWeights(**{**w.to_dict(), **{k: 0.0 for k in MASKED}}))
    assert torch.isfinite(g).all() and torch.allclose(g, want, rtol=1e-6, atol=1e-9)
