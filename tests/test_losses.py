"""The eight loss terms on hand-made inputs with known answers."""

import importlib.util
import math

import numpy as np
import pytest
import torch

from cmr_cli.errors import CmrError
from cmr_cli.losses import (TERMS, LossWeights, camera_loss, deform_loss, dt_barrier, dt_barrier_batch,
                            keypoint_loss, l1_ssim_loss, make_texture_loss, mask_loss, ms_ssim,
                            smoothness_loss, ssim, texture_dt_loss, vert2kp_entropy, weighted_total)
from cmr_cli.mesh import Laplacian, symmetric_icosphere


def test_release_weights():
    w = LossWeights()
    # mask_chamfer, normal: not in the release; kp2d only counts for a model with the 2D keypoint head
    assert [w.to_dict()[k] for k in TERMS] == [30, 2, 2, 10, 30, 0.16, 0.5, 0.5, 0, 0, 30]
    assert LossWeights.from_dict({"kp": 3}).kp == 3.0
    with pytest.raises(CmrError, match="unknown loss term"):
        LossWeights.from_dict({"beak": 1})
    with pytest.raises(CmrError, match=">= 0"):
        LossWeights.from_dict({"mask": -1})
    terms = {"kp": torch.tensor(1.0), "mask": torch.tensor(2.0), "tex": torch.tensor(4.0)}
    assert float(weighted_total(terms, w)) == pytest.approx(30 + 4 + 2)


def test_keypoint_loss():
    pred = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    gt = torch.tensor([[[1.0, 0.0, 1.0], [5.0, 5.0, 0.0]]])  # second invisible
    assert float(keypoint_loss(pred, gt)) == pytest.approx(1.0 / 4)
    assert float(keypoint_loss(gt[..., :2], gt)) == 0.0


def test_mask_loss():
    gt = torch.zeros(1, 2, 2)
    gt[0, 0, 0] = 1
    assert float(mask_loss(torch.zeros(1, 2, 2), gt)) == pytest.approx(0.25)
    assert float(mask_loss(gt, gt)) == 0.0


def test_camera_loss():
    ident = torch.tensor([[1.0, 0.1, -0.2, 1.0, 0.0, 0.0, 0.0]])
    assert float(camera_loss(ident, ident)) == pytest.approx(0.0, abs=1e-7)
    # -q is the same rotation.
    neg = ident.clone()
    neg[:, 3:] *= -1
    assert float(camera_loss(neg, ident)) == pytest.approx(0.0, abs=1e-7)
    # 90 degrees about z: 1 - cos(45 deg); scale off by 1: (1^2 + 0 + 0) / 3.
    rot = torch.tensor([[2.0, 0.1, -0.2, math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]])
    assert float(camera_loss(rot, ident)) == pytest.approx(1 - math.cos(math.pi / 4) + 1 / 3, rel=1e-5)


def test_deform_and_entropy():
    delta = torch.zeros(2, 5, 3)
    delta[..., 1] = 2.0
    assert float(deform_loss(delta)) == pytest.approx(2.0)
    V = 7
    assert float(vert2kp_entropy(torch.full((3, V), 1.0 / V))) == pytest.approx(math.log(V), rel=1e-6)
    assert float(vert2kp_entropy(torch.eye(3, V))) == pytest.approx(0.0, abs=1e-6)


def test_smoothness_matches_dense_and_is_translation_invariant():
    m = symmetric_icosphere(1)
    lap = Laplacian(m.verts, m.faces)
    v = torch.from_numpy(m.verts).float()[None] * torch.tensor([1.0, 0.5, 2.0])
    L = lap.L.to_dense()
    want = (L @ v[0]).norm(dim=-1).mean()
    assert float(smoothness_loss(lap, v)) == pytest.approx(float(want), rel=1e-5)
    assert float(smoothness_loss(lap, v + 3.0)) == pytest.approx(float(want), rel=1e-4)
    assert float(smoothness_loss(lap, 2 * v)) == pytest.approx(2 * float(want), rel=1e-5)


def test_ssim_and_l1_ssim_known_values():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 64, 64, generator=g)
    assert torch.allclose(ssim(x, x), torch.ones(2))
    assert torch.allclose(ms_ssim(x, x), torch.ones(2))
    assert ms_ssim(x, torch.rand(2, 3, 64, 64, generator=g)).max() < 0.5
    mask = torch.ones(2, 64, 64)
    assert float(l1_ssim_loss(x, x, mask)) == pytest.approx(0.0, abs=1e-6)
    # Outside the true mask nothing counts.
    y = x.clone()
    y[..., :32] = 0.0
    half = torch.zeros(2, 64, 64)
    half[..., 32:] = 1
    assert float(l1_ssim_loss(x, y, half)) == pytest.approx(0.0, abs=1e-6)
    # Constant images 0.5 vs 0.7: L1 0.2; only the luminance of the coarsest of the 3
    # scales that fit a 64 px image with an 11 px window differs.
    a = torch.full((1, 3, 64, 64), 0.5, dtype=torch.float64)
    b = torch.full((1, 3, 64, 64), 0.7, dtype=torch.float64)
    C1 = 0.01 ** 2
    lum = (2 * 0.5 * 0.7 + C1) / (0.25 + 0.49 + C1)
    w_last = 0.3001 / (0.0448 + 0.2856 + 0.3001)
    want = 0.2 + 1 - lum ** w_last
    assert float(l1_ssim_loss(a, b, torch.ones(1, 64, 64, dtype=torch.float64))) == pytest.approx(want, rel=1e-7)


def test_texture_loss_choices():
    fn = make_texture_loss("l1-ssim")
    x = torch.rand(1, 3, 48, 48)
    assert float(fn(x, x, torch.ones(1, 48, 48))) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(CmrError, match="unknown texture loss"):
        make_texture_loss("l2")


@pytest.mark.skipif(importlib.util.find_spec("lpips") is not None, reason="lpips is installed here")
def test_perceptual_without_lpips_is_a_clear_error():
    with pytest.raises(CmrError, match="lpips.*l1-ssim"):
        make_texture_loss("perceptual")


def test_dt_barrier_known_values():
    m = np.zeros((11, 11), np.uint8)
    m[5, 5] = 1
    dt = dt_barrier(m)
    sig = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    assert dt[5, 5] == pytest.approx(sig(-50 * 1 / 11), rel=1e-5)
    assert dt[5, 8] == pytest.approx(sig(50 * 3 / 11), rel=1e-5)
    assert dt[5, 6] == pytest.approx(sig(50 * 1 / 11), rel=1e-5)
    assert np.all(dt_barrier(np.zeros((4, 6))) == 1.0)
    big = np.zeros((20, 20))
    big[5:15, 5:15] = 1
    d = dt_barrier(big)
    assert d[10, 10] < d[5, 5] < 0.5 < d[4, 4] < d[0, 0]
    bt = dt_barrier_batch(torch.from_numpy(np.stack([big, np.zeros((20, 20))])).float())
    assert bt.shape == (2, 20, 20)
    assert torch.allclose(bt[0], torch.from_numpy(d)) and torch.all(bt[1] == 1)


def test_dt_barrier_is_the_same_in_every_process():
    """The barrier does not change from one process to the next (OpenCV's exact distance
    transform, used before, gave one of two results for these masks, about half the time
    each, under any ``MALLOC_PERTURB_``), and its distances are exact: a pixel (3, 4) away
    from a one-pixel object is at 5."""
    import os
    import subprocess
    import sys

    code = ("import hashlib, numpy as np\n"
            "from cmr_cli.losses import dt_barrier\n"
            "rng = np.random.default_rng(0)\n"
            "yy, xx = np.mgrid[:64, :64]\n"
            "out = []\n"
            "for i in range(16):\n"
            "    cx, cy, rx, ry = rng.uniform(20, 44), rng.uniform(20, 44), rng.uniform(5, 20), rng.uniform(5, 20)\n"
            "    out.append(dt_barrier((((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1).astype(np.float32)))\n"
            "print(hashlib.md5(np.stack(out).tobytes()).hexdigest())\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "MALLOC_PERTURB_": str(p), "OMP_NUM_THREADS": "1"})
             for p in (0, 85, 170, 33, 0, 170)]
    outs = {p.communicate()[0] for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(outs) == 1, outs
    m = np.zeros((11, 11))
    m[5, 5] = 1
    sig = lambda z: 1 / (1 + math.exp(-z))  # noqa: E731
    assert dt_barrier(m)[8, 9] == pytest.approx(sig(50 * 5 / 11), rel=1e-6)


def test_texture_dt_loss_samples_pixel_centres():
    dt = torch.arange(12.0).view(1, 3, 4)
    # Pixel (row 1, col 2) has its centre at x = (2 * 2 + 1) / 4 - 1, y = (2 * 1 + 1) / 3 - 1.
    flow = torch.tensor([0.25, 0.0]).view(1, 1, 1, 2).expand(1, 2, 5, 2)
    assert float(texture_dt_loss(flow, dt)) == pytest.approx(6.0)
    flow.requires_grad_(True)
    texture_dt_loss(flow, dt).backward()
    assert flow.grad is not None
