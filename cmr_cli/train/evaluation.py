"""Run a model over a crop dataset and score it the way the release does.

:func:`predict` renders, for every image and for each of {predicted shape, learned mean
shape} x {predicted camera, SfM camera (where the image has one)}, the silhouette and the
projected keypoints; :func:`score` turns that into the release's numbers (mean mask
IoU, the IoU curve, PCK@0.1 / 0.15) and, given ``cmr synth`` ground truth
(:func:`load_ground_truth`), the camera rotation error and the 3D shape error (Chamfer
distance and 32^3 voxel IoU after a similarity fitted on the 3D keypoints) for the full
model and for the mean shape alone.

Rotation error. The model's canonical frame is the SfM's, which matches the true frame
only up to a rotation. One rotation ``R_a``, the rotation of the similarity that maps the
learned mean shape's 3D keypoints onto the true mean keypoints, aligns the frames; the
error of image i is the angle between ``R_pred_i`` and ``R_true_i @ R_a``. The unaligned
error is reported too (``rot_err_raw``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..camera import project, quat_to_rotmat
from ..errors import CmrError
from ..evaluate import (apply_similarity, fit_similarity, mask_iou, mesh_chamfer, pck,
                        rotation_errors, summarise_masks, voxel_grid, voxelize)
from ..model import CMRNet
from ..model.load import load_model  # noqa: F401 (importable from here for cmr export)
from ..render import Renderer, to_render_ndc
from .data import load_training_data

__all__ = ["Predictions", "predict", "GroundTruth", "load_ground_truth", "score", "SHAPES", "CAMERAS", "load_model",
           "evaluate_checkpoint"]

SHAPES = ("full", "mean")
CAMERAS = ("pred", "sfm")


@dataclass
class Predictions:
    """Per-image outputs over a dataset (N images, in dataset order).

    Attributes:
        index: ``(N,)`` file indices of the images.
        iou: ``{(shape, camera): (N,)}`` mask IoU (NaN where the camera is missing).
        kp2d: ``{(shape, camera): (N, K, 2)}`` projected keypoints.
        kp_gt: ``(N, K, 3)`` true keypoints.
        cam: ``(N, 7)`` predicted cameras; ``sfm_cam`` ``(N, 7)``; ``has_sfm`` ``(N,)``.
        verts: ``(N, V, 3)`` predicted vertices; ``mean_verts`` ``(V, 3)``.
        kp3d: ``(N, K, 3)`` predicted 3D keypoints; ``mean_kp3d`` ``(K, 3)``.
        faces: ``(F, 3)``.
    """

    index: np.ndarray
    iou: dict
    kp2d: dict
    kp_gt: np.ndarray
    cam: np.ndarray
    sfm_cam: np.ndarray
    has_sfm: np.ndarray
    verts: np.ndarray
    mean_verts: np.ndarray
    kp3d: np.ndarray
    mean_kp3d: np.ndarray
    faces: np.ndarray


EVAL_MASK_SIZE = 256
"""The release scores masks at 256 x 256 whatever the network's input size."""


@torch.no_grad()
def predict(net: CMRNet, dataset, renderer: Renderer, device: torch.device, batch_size: int = 16,
            mask_size: int | None = EVAL_MASK_SIZE, max_images: int | None = None,
            on_batch: Callable[[int], None] | None = None) -> Predictions:
    """Predict for ``dataset`` (a :class:`~cmr_cli.data.dataset.CropDataset`, not training
    mode) and score silhouettes at ``mask_size`` x ``mask_size`` (default 256, the
    release's; None: the crop size).

    The true masks at ``mask_size`` are cut from the original images with the same crop
    boxes (a second, mask-only dataset), not upsampled from the network's small crops, and
    the renders use that size's half-pixel shift (see :func:`to_render_ndc`).
    """
    from ..data.dataset import collate_crops

    net.eval()
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    if n == 0:
        raise CmrError("there are no images to evaluate")
    faces = net.faces
    acc: dict = {"index": [], "kp_gt": [], "cam": [], "sfm": [], "has": [], "verts": [], "kp3d": []}
    ious = {(s, c): [] for s in SHAPES for c in CAMERAS}
    kps = {(s, c): [] for s in SHAPES for c in CAMERAS}
    mean = net.mean_shape()
    A = net.vert2kp()
    mean_kp = A @ mean
    S = int(dataset.crop_size)
    M = int(mask_size or S)
    mask_ds = dataset
    if M != S:
        from ..data.dataset import CropDataset, CropSettings

        # Same records, indices and boxes; one pass, so no cache of the large crops.
        mask_ds = CropDataset(dataset.records, dataset.images_dir, dataset.spec, indices=dataset.indices,
                              sfm=dataset.sfm, crop=CropSettings(M, padding=dataset.padding), cache=False)
    for start in range(0, n, batch_size):
        idx = range(start, min(n, start + batch_size))
        b = collate_crops([dataset[i] for i in idx]).to(device)
        out = net(b.image, texture=False)
        if mask_ds is dataset:
            gt_mask, shift = b.mask, S
        else:
            gt_mask, shift = torch.stack([mask_ds[i].mask for i in idx]).to(device), M
        B = b.image.shape[0]
        for s in SHAPES:
            verts = out.verts if s == "full" else mean[None].expand(B, -1, -1)
            kp3d = out.kp3d if s == "full" else mean_kp[None].expand(B, -1, -1)
            for c in CAMERAS:
                cam = out.cam if c == "pred" else b.camera
                valid = torch.ones(B, dtype=torch.bool, device=device) if c == "pred" else b.has_camera
                if c == "sfm":
                    # Keep renders finite for images without a camera (their score is NaN).
                    cam = torch.where(valid[:, None], cam, out.cam)
                sil = renderer.silhouette(to_render_ndc(verts, cam, shift), faces, M)
                iou = mask_iou(gt_mask, sil)
                iou[~valid.cpu().numpy()] = np.nan
                ious[(s, c)].append(iou)
                kps[(s, c)].append(project(kp3d, cam).cpu().numpy())
        acc["index"].append(b.index.cpu().numpy())
        acc["kp_gt"].append(b.keypoints.cpu().numpy())
        acc["cam"].append(out.cam.cpu().numpy())
        acc["sfm"].append(b.camera.cpu().numpy())
        acc["has"].append(b.has_camera.cpu().numpy())
        acc["verts"].append(out.verts.cpu().numpy())
        acc["kp3d"].append(out.kp3d.cpu().numpy())
        if on_batch:
            on_batch(B)
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    return Predictions(cat["index"], {k: np.concatenate(v) for k, v in ious.items()},
                       {k: np.concatenate(v) for k, v in kps.items()}, cat["kp_gt"], cat["cam"], cat["sfm"],
                       cat["has"].astype(bool), cat["verts"], mean.cpu().numpy(), cat["kp3d"],
                       mean_kp.cpu().numpy(), net.faces.cpu().numpy())


@dataclass
class GroundTruth:
    """``cmr synth`` ground truth of one split (file order).

    Attributes:
        rot: ``(N, 3, 3)`` true rotations; keypoints3d ``(N, K, 3)``; mean_keypoints3d
        ``(K, 3)``; verts ``(N, Vg, 3)`` and faces ``(Fg, 3)`` the true meshes (None when
        the meshes file is absent).
    """

    rot: np.ndarray
    keypoints3d: np.ndarray
    mean_keypoints3d: np.ndarray
    verts: np.ndarray | None = None
    faces: np.ndarray | None = None
    source: str = ""


def load_ground_truth(gt_dir: str | os.PathLike, split: str, num_images: int, num_keypoints: int) -> GroundTruth:
    """Read ``gt_dir/<split>.npz`` (and ``gt_dir/meshes_<split>.npz`` when present).

    Raises:
        CmrError: unreadable files, or counts that do not match the annotations.
    """
    d = Path(gt_dir)
    p = d / f"{split}.npz"
    try:
        with np.load(p, allow_pickle=False) as z:
            rot = np.asarray(z["rot"], np.float64)
            kp3 = np.asarray(z["keypoints3d"], np.float64)
            mkp = np.asarray(z["mean_keypoints3d"], np.float64)
    except FileNotFoundError as e:
        raise CmrError("no such ground-truth file", p) from e
    except Exception as e:
        raise CmrError(f"cannot read ground truth ({type(e).__name__}: {e})", p) from e
    if rot.shape != (num_images, 3, 3) or kp3.shape != (num_images, num_keypoints, 3):
        raise CmrError(f"ground truth is for {rot.shape[0]} images with {kp3.shape[1] if kp3.ndim == 3 else '?'} "
                       f"keypoints, but the annotations have {num_images} images with {num_keypoints}", p)
    verts = faces = None
    mp = d / f"meshes_{split}.npz"
    if mp.is_file():
        try:
            with np.load(mp, allow_pickle=False) as z:
                verts = np.asarray(z["verts"], np.float32)
                faces = np.asarray(z["faces"], np.int64)
        except Exception as e:
            raise CmrError(f"cannot read ground-truth meshes ({type(e).__name__}: {e})", mp) from e
        if verts.shape[0] != num_images:
            raise CmrError(f"has {verts.shape[0]} meshes but the annotations have {num_images} images", mp)
    return GroundTruth(rot, kp3, mkp, verts, faces, str(d))


def _nanmean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


def score(pred: Predictions, gt: GroundTruth | None = None, max_3d: int | None = 100,
          voxel_res: int = 32, chamfer_points: int = 5000,
          on_item: Callable[[int], None] | None = None) -> dict:
    """The release's numbers (plain dict, JSON-ready); ``grid`` has one entry per
    ``"shape/camera"`` pair of :data:`SHAPES` x :data:`CAMERAS` that has images.

    ``{"num_images", "grid": {"full/pred": {"mean_iou", "curve": [...], "pck@0.1", "pck@0.15",
    "num_images"}, ...}, "iou_thresholds": [...], "rotation": {...}, "shape3d": {...}}``;
    the 3D parts only with ground truth, over at most ``max_3d`` images (evenly spread).
    """
    res: dict = {"num_images": int(len(pred.index)), "grid": {}}
    for (s, c), iou in pred.iou.items():
        ok = np.isfinite(iou)
        if not ok.any():
            continue
        m = summarise_masks(iou[ok])
        p = pck(pred.kp2d[(s, c)][ok], pred.kp_gt[ok])
        res["grid"][f"{s}/{c}"] = {"mean_iou": m.mean_iou, "curve": m.curve.tolist(),
                                   **{f"pck@{t:g}": float(v) for t, v in zip(p.thresholds, p.mean)},
                                   "num_images": int(ok.sum())}
        res["iou_thresholds"] = m.thresholds.tolist()
    if gt is None:
        return res
    idx = pred.index
    R_pred = quat_to_rotmat(torch.from_numpy(pred.cam[:, 3:7]).double()).numpy()
    R_gt = gt.rot[idx]
    align = fit_similarity(pred.mean_kp3d, gt.mean_keypoints3d)
    err = rotation_errors(R_pred, R_gt @ align.R)
    raw = rotation_errors(R_pred, R_gt)
    res["rotation"] = {"median_deg": float(np.median(err)), "mean_deg": float(err.mean()),
                       "median_deg_raw": float(np.median(raw)), "frame_alignment_scale": align.scale}
    if pred.has_sfm.any():
        R_sfm = quat_to_rotmat(torch.from_numpy(pred.sfm_cam[pred.has_sfm, 3:7]).double()).numpy()
        e_sfm = rotation_errors(R_sfm, R_gt[pred.has_sfm] @ align.R)
        res["rotation"]["median_deg_sfm"] = float(np.median(e_sfm))
    if gt.verts is None:
        return res
    n = len(idx)
    pick = np.arange(n) if max_3d is None or n <= max_3d else np.linspace(0, n - 1, max_3d).round().astype(int)
    out = {s: {"chamfer": [], "voxel_iou": []} for s in SHAPES}
    for j in pick:
        i = idx[j]
        gv = gt.verts[i].astype(np.float64)
        cand = {"full": (pred.verts[j], pred.kp3d[j]), "mean": (pred.mean_verts, pred.mean_kp3d)}
        aligned = {}
        for s, (v, k) in cand.items():
            sim = fit_similarity(k, gt.keypoints3d[i])
            aligned[s] = apply_similarity(sim, v)
        origin, spacing = voxel_grid(gv, *aligned.values(), res=voxel_res)
        occ_gt = voxelize(gv, gt.faces, origin, spacing, voxel_res)
        for s, v in aligned.items():
            occ = voxelize(v, pred.faces, origin, spacing, voxel_res)
            union = np.logical_or(occ, occ_gt).sum()
            out[s]["voxel_iou"].append(float(np.logical_and(occ, occ_gt).sum() / union) if union else 1.0)
            out[s]["chamfer"].append(mesh_chamfer(v, pred.faces, gv, gt.faces, n=chamfer_points, seed=int(i)))
        if on_item:
            on_item(1)
    res["shape3d"] = {s: {"chamfer": _nanmean(v["chamfer"]), "voxel_iou": _nanmean(v["voxel_iou"])}
                      for s, v in out.items()}
    res["shape3d"]["num_images"] = int(len(pick))
    res["shape3d"]["voxel_res"] = int(voxel_res)
    return res


def evaluate_checkpoint(checkpoint: str | os.PathLike, files, device: str = "auto", batch_size: int = 16,
                        mask_size: int | None = EVAL_MASK_SIZE, max_images: int | None = None, max_3d: int | None = 100,
                        renderer: Renderer | None = None, on_progress: Callable[[str, int, int], None] | None = None
                        ) -> dict:
    """Score a checkpoint on a split (see :func:`score`); the result also names the files,
    the checkpoint's options and the image counts.

    Args:
        files: a :class:`~cmr_cli.train.files.RunFiles` (annotations, images, optional SfM,
            optional ``gt_dir``).
        mask_size: silhouette size for the IoU (default 256, the release's; None: the
            model's crop size).
        on_progress: ``(stage, done, total)`` callback.
    """
    from ..data.dataset import CropSettings
    from ..utils import resolve_device
    from ..render import RasterRenderer

    dev = resolve_device(device)
    net, ck = load_model(checkpoint, dev)
    data = load_training_data(files, need_sfm=False, require_camera=False)
    want = ck.category.get("keypoints")
    if want is not None and list(data.spec.keypoints) != list(want):
        raise CmrError(f"the annotations' category ({data.spec.name}, {data.spec.num_keypoints} keypoints) is not "
                       f"the model's ({ck.category.get('name')}, {len(want)} keypoints)", files.annotations)
    opts = ck.options.get("train", {})
    S = int(ck.model_config["image_size"])
    ds = data.crops(files.images, CropSettings(S, padding=float(opts.get("padding", 0.05))))
    rend = renderer or RasterRenderer(int(opts.get("faces_per_pixel", 8)), float(opts.get("sigma", 1e-4)))
    n = len(ds) if max_images is None else min(len(ds), max_images)
    done = [0]

    def tick(k):
        done[0] += k
        if on_progress:
            on_progress("predict", done[0], n)

    pred = predict(net, ds, rend, dev, batch_size, mask_size, max_images, tick)
    gt = None
    if files.gt_dir is not None:
        gt = load_ground_truth(files.gt_dir, files.split, len(data.records), data.spec.num_keypoints)
    n3 = 0 if gt is None or gt.verts is None else (len(pred.index) if max_3d is None else min(max_3d, len(pred.index)))
    done3 = [0]

    def tick3(k):
        done3[0] += k
        if on_progress:
            on_progress("3d", done3[0], n3)

    res = score(pred, gt, max_3d=max_3d, on_item=tick3)
    res["checkpoint"] = str(checkpoint)
    res["annotations"] = str(files.annotations)
    res["sfm"] = None if files.sfm is None else str(files.sfm)
    res["ground_truth"] = None if gt is None else gt.source
    res["skipped"] = data.skipped
    res["mask_size"] = int(mask_size or S)
    res["crop_size"] = S
    res["texture_loss"] = ck.options.get("texture_loss")
    res["train_steps"] = int(ck.train_state.get("step", 0))
    res["train_epochs"] = int(ck.train_state.get("epoch", 0))
    return res
