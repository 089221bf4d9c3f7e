"""The 2D keypoint head's term: ``kp2d`` is the keypoint MSE of the head's own positions
(visible keypoints only), with the weight of its name; a model without the head has no
such term."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from cmr_cli.losses import LossWeights
from cmr_cli.model import ModelOutput
from cmr_cli.render import RasterRenderer
from cmr_cli.train.objective import Objective

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_objective_masks import _batch  # noqa: E402


def test_kp2d_term_is_the_heads_keypoint_mse():
    topo, verts, cam, image, mask, kp, uv, flow = _batch()
    B, V = verts.shape[:2]
    kp[1, 2, 2] = 0.0  # one keypoint not visible: its error does not count
    off = torch.zeros(B, 3, 2)
    off[..., 0] = 0.1
    off[1, 2] = 5.0
    base = dict(latent=torch.zeros(B, 4), delta=torch.zeros_like(verts), verts=verts, mean_verts=verts[0], cam=cam,
                vert2kp=torch.full((3, V), 1.0 / V), kp3d=verts[:, :3], tex_flow=flow, uv_image=uv, cam_head=None)
    obj = Objective(topo, LossWeights(), "l1-ssim", "pred", 48, 48, RasterRenderer(sigma=1e-4))
    with_head = obj(ModelOutput(**base, kp2d=kp[..., :2] + off), image, mask, kp, cam)
    without = obj(ModelOutput(**base), image, mask, kp, cam)
    # 11 of the 12 keypoints visible, each off by 0.1 in x: 11 * 0.01 over 4 * 3 * 2 entries.
    assert with_head.terms["kp2d"].item() == pytest.approx(11 * 0.01 / 24, rel=1e-5)
    assert "kp2d" not in without.terms
    assert (with_head.total - without.total).item() == pytest.approx(30.0 * 11 * 0.01 / 24, rel=1e-4)
