"""A short learning test of the camera heads: a few hundred steps of the camera term alone
on a tiny synthetic collection, after which the predicted rotations of the training images
are far better than chance (the camera must learn at all).

The loop is the camera part of training without the renderer (the other terms are off
anyway), so the test takes seconds: the network, the anchors fitted to the SfM cameras,
the crops and the loss are the ones ``cmr train`` uses.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmr_cli.camera import quat_to_rotmat, rotation_error_deg, rotmat_to_quat
from cmr_cli.data.dataset import CropSettings, collate_crops
from cmr_cli.model import fit_anchors
from cmr_cli.model.camera_head import camera_head_loss
from cmr_cli.train.data import load_meanshape_topology, load_training_data
from cmr_cli.train.files import resolve_files
from cmr_cli.train.options import preset_options
from cmr_cli.train.step import build_model, make_optimizer

from conftest import synth_training_folder


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """All 48 px crops of a 32-bird collection seen from all around, with SfM cameras."""
    folder = synth_training_folder(tmp_path_factory.mktemp("camlearn"), 32, 2, 96, 3, 2)
    files = resolve_files(folder, "train", None, None, None, None, None, True, True)
    data = load_training_data(files, need_sfm=True, with_masks=False)
    ds = data.crops(files.images, CropSettings(48, train=False), require_masks=False)
    topo, _ = load_meanshape_topology(files.meanshape)
    return collate_crops([ds[i] for i in range(len(ds))]), data, topo


def _fit(batch, head: str, steps: int = 150, seed: int = 0) -> np.ndarray:
    """Train the camera term alone; the final rotation errors (deg) against SfM."""
    cb, data, topo = batch
    torch.manual_seed(seed)
    opts = preset_options("cpu", camera_head=head, num_anchors=16, image_size=48, texture=False)
    net = build_model(opts, topo, data.spec.num_keypoints)
    if head == "anchors":
        rot = torch.from_numpy(np.asarray(data.sfm.rot, np.float64)[data.indices])
        net.cam_predictor.set_anchors(fit_anchors(rotmat_to_quat(rot), 16, seed=seed))
    opt = make_optimizer(net, opts)  # fused Adam, as training uses
    g = torch.Generator().manual_seed(seed)
    n = cb.image.shape[0]
    for _ in range(steps):
        idx = torch.randperm(n, generator=g)[:8]
        out = net(cb.image[idx], texture=False)
        loss = camera_head_loss(out.cam_head, cb.camera[idx]).total
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        out = net(cb.image, texture=False)
    q = cb.camera[:, 3:].double()
    return rotation_error_deg(quat_to_rotmat(out.cam[:, 3:].double()), quat_to_rotmat(q)).numpy()


def test_chance_is_far_above_the_bar(batch):
    # The bar below means something: the best constant rotation (the chordal mean of the
    # SfM rotations) is far off for birds seen from all azimuths.
    cb = batch[0]
    R = quat_to_rotmat(cb.camera[:, 3:].double())
    U, _, Vt = torch.linalg.svd(R.sum(0))
    M = U @ Vt
    if torch.det(M) < 0:
        M = U @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=M.dtype)) @ Vt
    assert float(rotation_error_deg(M.expand_as(R), R).median()) > 60.0


def test_anchor_head_learns_the_cameras_of_a_tiny_collection(batch):
    err = _fit(batch, "anchors")
    assert np.median(err) < 30.0, np.median(err)
