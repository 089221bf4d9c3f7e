"""Diagnosis: does a trained mesh fall short of (or spread past) the true masks?

For a checkpoint and a collection's held-out split (docs/learning.md, "The silhouette's sigma"):

1. at the mask loss's render size, on the first ``--images`` crops, the area inside the
   soft silhouette's 0.5 level against the hard silhouette's, for several ``sigma``, and
   the hard silhouette's area against the true masks';
2. the evaluation's mask IoU (``cmr evaluate``'s measure) with every predicted camera's
   scale multiplied by each ``--scales`` factor about the mesh's projected centre. If
   scaling up raises the IoU, the model's meshes are too small for their masks::

    python benchmarks/diag_mask_bias.py RUN/latest.pt COLLECTION [--scales 1 1.02]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.camera import project  # noqa: E402
from cmr_cli.data.dataset import CropSettings, collate_crops  # noqa: E402
from cmr_cli.model.load import load_model  # noqa: E402
from cmr_cli.render import RasterRenderer, resize_masks, to_render_ndc  # noqa: E402
from cmr_cli.train.data import load_training_data  # noqa: E402
from cmr_cli.train.evaluation import predict  # noqa: E402
from cmr_cli.train.files import resolve_files  # noqa: E402


class ScaledCamera(torch.nn.Module):
    """A trained network whose predicted cameras are scaled by ``factor`` about the mesh's
    projected centre (everything else as the network predicts it)."""

    def __init__(self, net, factor: float):
        super().__init__()
        self.net, self.factor, self.faces = net, float(factor), net.faces

    def mean_shape(self):
        return self.net.mean_shape()

    def vert2kp(self):
        return self.net.vert2kp()

    def forward(self, image, texture=False):
        out = self.net(image, texture=texture)
        centre = out.verts.mean(1, keepdim=True)
        cam = out.cam.clone()
        cam[:, 0] *= self.factor
        cam[:, 1:3] += (project(centre, out.cam) - project(centre, cam))[:, 0]
        return out._replace(cam=cam)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("collection", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--images", type=int, default=48, help="crops for the area ratios")
    ap.add_argument("--sigmas", type=float, nargs="+", default=[1e-4, 3e-5, 1e-5])
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 1.02])
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    dev = torch.device("cpu")
    net, ck = load_model(a.checkpoint, dev)
    net.eval()
    opts = ck.options.get("train", {})
    S = int(ck.model_config["image_size"])
    M = int(opts.get("mask_size", S))
    files = resolve_files(a.collection, a.split, None, None, None, None, None, False, False)
    data = load_training_data(files, need_sfm=False, require_camera=False)
    ds = data.crops(files.images, CropSettings(S, padding=float(opts.get("padding", 0.05))))
    b = collate_crops([ds[i] for i in range(min(a.images, len(ds)))])
    with torch.no_grad():
        out = net(b.image, texture=False)
    v = to_render_ndc(out.verts, out.cam, M)
    print(f"{a.checkpoint} on {len(b.index)} {a.split} crops, {M} px (the mask loss's size):")
    print()
    print("| sigma | area: soft >= 0.5 / hard | hard / true mask |")
    print("|---:|---:|---:|")
    true_area = float(resize_masks(b.mask, M).sum())
    for sg in a.sigmas:
        r = RasterRenderer(int(opts.get("faces_per_pixel", 4)), sg)
        with torch.no_grad():
            soft, hard = r.silhouette(v, net.faces, M), r.coverage(v, net.faces, M)
        print(f"| {sg:g} | {float((soft >= 0.5).sum()) / float(hard.sum()):.3f} | "
              f"{float(hard.sum()) / true_area:.3f} |")
    print()
    print("| camera scale | mask IoU full / mean (predicted camera) |")
    print("|---:|---|")
    rend = RasterRenderer(int(opts.get("faces_per_pixel", 4)), float(opts.get("sigma", 1e-4)))
    for f in a.scales:
        p = predict(ScaledCamera(net, f), ds, rend, dev)
        print(f"| {f:g} | {np.nanmean(p.iou[('full', 'pred')]):.4f} / {np.nanmean(p.iou[('mean', 'pred')]):.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
