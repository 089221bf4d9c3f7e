"""Diagnosis: how high can mask IoU go on a synthetic collection, for a given camera error?

Scores *known* shapes through the evaluation's own mask measure (``cmr evaluate``: the
true masks cropped at 256 px as the release does, the mesh's hard silhouette, the soft
IoU formula) on a ``cmr synth`` collection's ground truth:

- each image's true mesh under its true camera, and under that camera turned by a fixed
  angle about a random axis (one axis per image, seeded), the projected centre kept;
- the template mesh (the category's mean shape) under the true camera;
- the true mesh and the template under the SfM camera (``sfm_<split>.mat``), mapped into
  the SfM frame by the similarity that takes the template's keypoints onto the SfM mean
  shape.

These are reference points, not bounds: they say how fast a *rigid* true shape's IoU
falls with the camera's error. A trained model fits the masks through its own camera, so
its deformation can make up for part of that camera's error (the birds model of
docs/learning.md ("What mask IoU can reach") scores above the "turned 10 deg" row with a 10-degree median
error). The SfM rows use a camera fitted to the image's keypoints with one mean shape for
all, while each true shape has its own proportions, so the template can score above the
true mesh there::

    python benchmarks/diag_iou_ceiling.py COLLECTION [--split test] [--max-images 150]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.camera import axis_angle_to_rotmat, project, quat_mul, rotmat_to_quat  # noqa: E402
from cmr_cli.data.annotations import SfmAnnotations, read_sfm, write_sfm  # noqa: E402
from cmr_cli.data.dataset import CropSettings  # noqa: E402
from cmr_cli.evaluate import fit_similarity, mask_iou, rotation_errors  # noqa: E402
from cmr_cli.render import RasterRenderer, to_render_ndc  # noqa: E402
from cmr_cli.train.data import load_training_data  # noqa: E402
from cmr_cli.train.evaluation import EVAL_MASK_SIZE  # noqa: E402
from cmr_cli.train.files import resolve_files  # noqa: E402


def crops(folder: Path, split: str, sfm: Path):
    """The evaluation's 256 px mask crops of ``split`` with the cameras of ``sfm``."""
    files = resolve_files(folder, split, None, None, sfm, None, None, True, False)
    data = load_training_data(files, need_sfm=True, require_camera=False)
    return data.crops(files.images, CropSettings(EVAL_MASK_SIZE, padding=0.05))


def turned(cam: torch.Tensor, verts: torch.Tensor, axis: torch.Tensor, deg: float) -> torch.Tensor:
    """``cam (7,)`` turned by ``deg`` about ``axis (3,)`` (applied after its rotation), the
    projection of the mesh's centre kept."""
    if deg == 0:
        return cam
    dq = rotmat_to_quat(axis_angle_to_rotmat(axis * math.radians(deg)))
    out = cam.clone()
    out[3:] = quat_mul(dq, cam[3:])
    c = verts.mean(0, keepdim=True)[None]
    out[1:3] += (project(c, cam[None]) - project(c, out[None]))[0, 0]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("collection", type=Path, help="a `cmr synth` collection after `cmr sfm` of the split")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-images", type=int, default=None)
    ap.add_argument("--degrees", type=float, nargs="+", default=[0, 5, 10, 20])
    ap.add_argument("--seed", type=int, default=0, help="seed of the turning axes")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    d = a.collection
    gt = np.load(d / "gt" / f"{a.split}.npz")
    me = np.load(d / "gt" / f"meshes_{a.split}.npz")
    sfm_path = d / f"sfm_{a.split}.mat"
    sfm = read_sfm(sfm_path)
    with tempfile.TemporaryDirectory() as tmp:  # the true cameras, as an SfM file
        true_path = Path(tmp) / "true.mat"
        write_sfm(true_path, SfmAnnotations(gt["rot"], gt["scale"], gt["trans"],
                                            S=gt["mean_keypoints3d"].T.copy()))
        ds_true = crops(d, a.split, true_path)
    ds_sfm = crops(d, a.split, sfm_path)
    n = len(ds_true) if a.max_images is None else min(len(ds_true), a.max_images)
    sim = fit_similarity(gt["mean_keypoints3d"], sfm.S.T)  # canonical frame -> SfM frame
    faces = torch.as_tensor(me["faces"].astype(np.int64))
    rend = RasterRenderer()
    M = EVAL_MASK_SIZE

    def to_sfm(X):
        return torch.as_tensor(sim.scale * X @ sim.R.T + sim.t, dtype=torch.float32)

    template = torch.as_tensor(me["mean_verts"], dtype=torch.float32)
    template_sfm = to_sfm(me["mean_verts"].astype(np.float64))
    rows: dict[str, list[float]] = {f"true mesh, true camera turned {g:g} deg": [] for g in a.degrees}
    rows.update({"template, true camera": [], "true mesh, SfM camera": [], "template, SfM camera": []})
    gen = torch.Generator().manual_seed(a.seed)
    with_sfm: list[int] = []
    for i in range(n):
        st, ss = ds_true[i], ds_sfm[i]
        j = int(st.index)
        assert int(ss.index) == j
        X = torch.as_tensor(me["verts"][j], dtype=torch.float32)
        axis = torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=torch.float32), dim=0)
        gt_mask = st.mask[None]

        def score(verts, cam):
            sil = rend.coverage(to_render_ndc(verts[None], cam[None].float(), M), faces, M)
            return float(mask_iou(gt_mask, sil)[0])

        for g in a.degrees:
            rows[f"true mesh, true camera turned {g:g} deg"].append(score(X, turned(st.camera, X, axis, g)))
        rows["template, true camera"].append(score(template, st.camera))
        if bool(ss.has_camera):  # SfM rows: images with a valid SfM camera only
            rows["true mesh, SfM camera"].append(score(to_sfm(me["verts"][j].astype(np.float64)), ss.camera))
            rows["template, SfM camera"].append(score(template_sfm, ss.camera))
            with_sfm.append(j)
    err = rotation_errors(sfm.rot[with_sfm] @ sim.R, gt["rot"][with_sfm])  # SfM cameras in the canonical frame
    print(f"{d} ({a.split}, {n} images, {len(with_sfm)} with an SfM camera): the SfM camera's rotation "
          f"error, median {np.median(err):.1f} deg")
    print()
    print("| shape, camera | mask IoU (mean) | median |")
    print("|---|---:|---:|")
    for k, v in rows.items():
        print(f"| {k} | {np.mean(v):.3f} | {np.median(v):.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
