"""The evaluation scores a mesh's own (hard) silhouette, not the blurred one the mask loss
trains with: against ray casts, and end to end on a synthetic collection's true meshes."""

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
from test_render import VIEWS, cameras, one_thread, project, raycast_mask  # noqa: E402,F401  (one_thread: autouse)

from cmr_cli.data.annotations import SfmAnnotations, write_sfm  # noqa: E402
from cmr_cli.evaluate import mask_iou  # noqa: E402
from cmr_cli.render import RasterRenderer  # noqa: E402


def _many_small_faces():
    """A sphere of 5,120 faces and an overlapping thin capsule: like a synthetic object,
    many small faces meet the outline, where a soft silhouette spreads most."""
    a = trimesh.creation.icosphere(4, 0.6)
    b = trimesh.creation.capsule(1.2, 0.15, count=[24, 24])
    b.apply_translation([0.5, 0.0, 0.0])
    v = np.concatenate([a.vertices, b.vertices])
    f = np.concatenate([a.faces, b.faces + len(a.vertices)])
    return v, f


def test_coverage_is_the_ray_cast_silhouette_where_the_soft_one_spreads():
    v, f = _many_small_faces()
    pv = project(v, cameras(VIEWS, scale=0.7, trans=(0.05, -0.03), dtype=torch.float32))
    r = RasterRenderer(faces_per_pixel=4, sigma=1e-4)
    hard = r.coverage(pv, torch.as_tensor(f), 256)
    soft = r.silhouette(pv, torch.as_tensor(f), 256)
    assert set(torch.unique(hard).tolist()) <= {0.0, 1.0} and not hard.requires_grad
    for k in range(len(VIEWS)):
        ref = raycast_mask(pv[k].double().numpy(), f, 256, 256)[None].astype(np.float64)
        assert ref.sum() > 5000
        assert mask_iou(ref, hard[k:k + 1].numpy())[0] >= 0.995
        # What the evaluation scored before: the same mesh against its own ray cast.
        assert mask_iou(ref, soft[k:k + 1].detach().numpy())[0] < 0.95


class _TrueMeshes(torch.nn.Module):
    """Stands in for a trained network: every image's true mesh (the collection's ground
    truth) under its true camera; the "mean shape" is the template mesh. ``index`` and
    ``cam`` are the batch's, set as the batch is collated."""

    def __init__(self, gt_dir: Path, split: str, num_keypoints: int):
        super().__init__()
        me = np.load(gt_dir / f"meshes_{split}.npz")
        self.verts = torch.as_tensor(me["verts"], dtype=torch.float32)
        self.template = torch.as_tensor(me["mean_verts"], dtype=torch.float32)
        self.faces = torch.as_tensor(me["faces"].astype(np.int64))
        self.k = num_keypoints
        self.index = self.cam = None

    def mean_shape(self):
        return self.template

    def vert2kp(self):
        return torch.full((self.k, self.template.shape[0]), 1.0 / self.template.shape[0])

    def forward(self, image, texture=False):
        v = self.verts[self.index]
        return SimpleNamespace(verts=v, kp3d=self.vert2kp() @ v, cam=self.cam)


class _SoftScored(RasterRenderer):
    """The evaluation as it was: the soft silhouette scored as the predicted mask."""

    def coverage(self, verts, faces, size):
        return self.silhouette(verts, faces, size)


def test_the_evaluation_scores_true_meshes_as_their_ray_cast_masks(tmp_path, monkeypatch):
    """With the true meshes under the true cameras, the only loss left is the true masks'
    crop from the original pixels (bilinear, so soft at the edges): an IoU near 1. The soft silhouette scored the same
    meshes clearly lower, so it lowered every model's IoU through its renderer, not its
    shape."""
    import cmr_cli.data.dataset as dsmod
    from cmr_cli.cli import main
    from cmr_cli.data.dataset import CropSettings
    from cmr_cli.train.data import load_training_data
    from cmr_cli.train.evaluation import predict
    from cmr_cli.train.files import resolve_files

    d = tmp_path / "birds"
    assert main(["synth", str(d), "--n-train", "1", "--n-test", "6", "--image-size", "256", "--seed", "5",
                 "--workers", "1"]) == 0
    z = np.load(d / "gt" / "test.npz")
    write_sfm(d / "sfm_test.mat", SfmAnnotations(z["rot"], z["scale"], z["trans"],
                                                 S=z["mean_keypoints3d"].T.copy()))
    files = resolve_files(d, "test", None, None, None, None, None, False, False)
    data = load_training_data(files, need_sfm=False, require_camera=False)
    ds = data.crops(files.images, CropSettings(64, padding=0.05))
    net = _TrueMeshes(d / "gt", "test", data.spec.num_keypoints)
    collate = dsmod.collate_crops

    def collate_and_tell(samples):
        b = collate(samples)
        net.index, net.cam = b.index.long(), b.camera
        return b

    monkeypatch.setattr(dsmod, "collate_crops", collate_and_tell)
    scores = {}
    for name, r in (("hard", RasterRenderer(4, 1e-4)), ("soft", _SoftScored(4, 1e-4))):
        p = predict(net, ds, r, torch.device("cpu"), batch_size=3, mask_size=256)
        assert len(p.index) == 6
        scores[name] = {k: float(np.mean(v)) for k, v in p.iou.items()}
    # Measured: 0.960 scored hard, 0.893 soft (the soft gt crop's edges are what is left).
    assert scores["hard"][("full", "sfm")] >= 0.94
    assert scores["soft"][("full", "sfm")] < scores["hard"][("full", "sfm")] - 0.03
    # The template under the true cameras is a worse fit than each image's own mesh.
    assert scores["hard"][("mean", "sfm")] < scores["hard"][("full", "sfm")] - 0.02
