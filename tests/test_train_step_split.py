"""The training step's objective on one intra-op thread (``objective_threads=1``): the same
gradients as one backward pass through everything, the rasterisers still sharing their
chunks between the step's threads."""

from __future__ import annotations

import copy
from dataclasses import replace

import pytest
import torch

from cmr_cli.data.dataset import CropBatch
from cmr_cli.mesh import symmetric_icosphere
from cmr_cli.model import MeshTopology
from cmr_cli.render import RasterRenderer, threads
from cmr_cli.train.objective import Objective
from cmr_cli.train.options import preset_options
from cmr_cli.train.step import _cut_outputs, build_model, make_optimizer, split_objective, train_step


def _batch(S, B=4):
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, S), torch.linspace(-1, 1, S), indexing="ij")
    mask = ((xx / 0.6) ** 2 + (yy / 0.4) ** 2 < 1).float().expand(B, S, S).contiguous()
    kp = torch.cat([torch.rand(B, 15, 2, generator=g) - 0.5, torch.ones(B, 15, 1)], -1)
    cam = torch.tensor([0.7, 0.05, -0.02, 0.9, 0.1, 0.4, 0.1])
    cam = torch.cat([cam[:3], cam[3:] / cam[3:].norm()]).expand(B, 7).contiguous()
    return CropBatch(torch.rand(B, 3, S, S, generator=g), mask, kp, cam, torch.ones(B, dtype=torch.bool),
                     torch.ones(B, dtype=torch.bool), torch.arange(B), torch.zeros(B, dtype=torch.bool),
                     torch.zeros(B, 3))


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_split_objective_gives_the_same_gradients(two_threads, monkeypatch):
    opts = preset_options("cpu", weights={"mask_chamfer": 1.0})
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(2), 2)
    torch.manual_seed(0)
    net = build_model(opts, topo, 15)
    obj = Objective(topo, opts.loss_weights, opts.texture_loss, "sfm", opts.mask_size, opts.tex_render_size,
                    RasterRenderer(opts.faces_per_pixel, opts.sigma))
    batch = _batch(opts.image_size)
    splits = []
    plain_split = threads._split
    monkeypatch.setattr(threads, "_split", lambda n, d: splits.append((torch.get_num_threads(), plain_split(n, d)))
                        or plain_split(n, d))
    grads, totals = {}, {}
    for mode in (0, 1):
        o = replace(opts, objective_threads=mode)
        assert split_objective(o, torch.device("cpu")) == (mode == 1)
        n = copy.deepcopy(net)
        optim = make_optimizer(n, o)
        monkeypatch.setattr(optim, "step", lambda *a, **k: None)  # gradients only
        splits.clear()
        r = train_step(n, obj, optim, batch, o)
        assert r.applied
        totals[mode] = r.total
        grads[mode] = {k: p.grad.clone() for k, p in n.named_parameters() if p.grad is not None}
        if mode == 1:  # the rasterisers ran on one intra-op thread, their chunks split in two
            assert splits and all(t == 1 and s == 2 for t, s in splits if s > 1) and any(s == 2 for _, s in splits)
    assert torch.get_num_threads() == 2  # restored
    assert totals[0] == totals[1]
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 50
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], rtol=1e-5, atol=1e-7 * grads[0][k].abs().max().item())


def test_cut_outputs_are_leaves_standing_for_each_output():
    opts = preset_options("cpu")
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(1), 1)
    net = build_model(opts, topo, 15)
    out = net(torch.rand(2, 3, opts.image_size, opts.image_size))
    cut, orig, leaves = _cut_outputs(out)
    assert len(orig) == len(leaves) == len({id(t) for t in orig})
    assert all(t.is_leaf and t.requires_grad for t in leaves)
    assert torch.equal(cut.verts, out.verts) and cut.verts.is_leaf and not out.verts.is_leaf
    # one tensor in two places gets one leaf
    if out.cam_head is not None and out.cam_head.cam is out.cam:
        assert cut.cam_head.cam is cut.cam
    # the derived outputs are cut too: verts does not lead back to delta's leaf
    assert cut.verts.grad_fn is None and cut.delta.grad_fn is None


def test_one_thread_ops_restores_on_error():
    before = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with threads.one_thread_ops(split=3):
            assert torch.get_num_threads() == 1 and threads._split(10, torch.device("cpu")) == 3
            raise RuntimeError("boom")
    assert torch.get_num_threads() == before and threads._SPLIT_THREADS is None
