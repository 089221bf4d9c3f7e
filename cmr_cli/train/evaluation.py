"""Run a model over a crop dataset and score it the way the release does.

:func:`predict` renders, for every image and for each of {predicted shape, learned mean
shape} x {predicted camera, SfM camera (where the image has one)}, the silhouette and the
projected keypoints; :func:`score` turns that into the release's numbers (mean mask
IoU, the IoU curve, PCK@0.1 / 0.15) and, given ``cmr synth`` ground truth
(:func:`load_ground_truth`), the camera rotation error and the 3D shape error (Chamfer
distance and 32^3 voxel IoU after a similarity fitted on the 3D keypoints) for the full
model and for the mean shape alone.

Frame alignment. The model's canonical frame is the frame of the SfM mean keypoint shape
``S`` it was trained with, which matches the true frame only up to a similarity. That
similarity is fitted once, on ``S`` against the true mean keypoints
(:func:`cmr_cli.evaluate.align_frames`), so it does not depend on how well the checkpoint
has learned anything: ``S`` comes from the checkpoint's ``options["kp_shape"]`` (runs
since this was added) or from the mean-shape / SfM file the run names. Only when neither is
found is it fitted on the model's learned mean keypoints, as before, and then the result
says so (``frame_alignment.source``) and flags a poor fit (``reliable``: an untrained
keypoint assignment gives a large residual). The SfM-camera row uses the test SfM file's
own ``S`` (or, without one, the rotation that best maps its cameras onto the true ones),
never the checkpoint.

Rotation error of image i: the angle between ``R_pred_i`` and ``R_true_i @ R_a``, ``R_a``
the alignment's rotation; also the unaligned median and the share under 30 degrees.

3D error of image i: the predicted (and the mean) mesh mapped by the same alignment into
the true mean frame, then by the similarity that maps the true mean keypoints onto image
i's true keypoints (ground truth only), against the true mesh: Chamfer distance and
32^3 voxel IoU, and on the same aligned surface samples (``chamfer_points`` of each mesh)
the F-score at 1, 2 and 5 % of the true mesh's bounding-box diagonal
(:func:`cmr_cli.evaluate.fscore`) and the extent ratios along the canonical x, y and z
(:func:`cmr_cli.evaluate.extent_ratios`) and along the true camera's axes (image x, image
y, depth: ``extent_ratio_view``, where a shape that is only right from the camera shows a
small depth ratio); and the spike measure of the mesh itself
(:func:`cmr_cli.evaluate.spike_share`, unchanged by the alignment). F-score and spike are
means over the images, the extent ratios medians. For reference the true meshes get the
spike measure as they are (their own vertex count, ``shape3d["gt"]["num_verts"]``) and
decimated to the predicted mesh's vertex count (:func:`cmr_cli.evaluate.decimate`,
``"spike_resampled"``: the measure depends on the meshing, so this is the one to compare a
prediction with), and the F-score of a second, independent sampling of themselves: the best a perfect prediction
can score with that many samples.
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
from ..evaluate import (FSCORE_THRESHOLDS, FrameAlignment, align_frames, align_rotations, apply_similarity,
                        bbox_diagonal, decimate, extent_ratios, fit_similarity, fscore_from_distances, mask_iou,
                        nearest_distances, pck, rotation_errors, sample_surface, share_under, spike_share,
                        summarise_masks, voxel_grid, voxelize)
from ..model import CMRNet
from ..model.load import load_model  # noqa: F401 (importable from here for cmr export)
from ..render import Renderer, to_render_ndc
from .data import load_training_data

__all__ = ["Predictions", "predict", "GroundTruth", "load_ground_truth", "score", "SHAPES", "CAMERAS", "load_model",
           "evaluate_checkpoint", "model_frame_shape"]

SHAPES = ("full", "mean")
CAMERAS = ("pred", "sfm")


@dataclass
class Predictions:
    """Per-image outputs over a dataset (N images, in dataset order).

    Attributes:
        index: ``(N,)`` file indices of the images.
        iou: ``{(shape, camera): (N,)}`` mask IoU (NaN where the camera or the true mask
            is missing).
        kp2d: ``{(shape, camera): (N, K, 2)}`` projected keypoints.
        kp_gt: ``(N, K, 3)`` true keypoints.
        cam: ``(N, 7)`` predicted cameras; ``sfm_cam`` ``(N, 7)``; ``has_sfm`` ``(N,)``.
        verts: ``(N, V, 3)`` predicted vertices; ``mean_verts`` ``(V, 3)``.
        kp3d: ``(N, K, 3)`` predicted 3D keypoints; ``mean_kp3d`` ``(K, 3)``.
        faces: ``(F, 3)``.
        has_mask: ``(N,)`` whether the image has a true mask (``None``: all of them).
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
    has_mask: np.ndarray | None = None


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

    The predicted mask is the mesh's hard silhouette (:meth:`Renderer.coverage`: 1 where a
    face covers the pixel centre), as the release's Neural Mesh Renderer draws it in its
    forward pass and as a ray cast sees it. The soft silhouette the mask loss trains with
    spreads past the outline (by up to about 1 px at 256 px with ``sigma`` 1e-4, more where
    many small faces meet the outline), which cost every mesh IoU: a synthetic
    collection's true meshes through its SfM cameras scored 0.849 with it against 0.874
    with the hard silhouette (docs/learning.md, "What mask IoU can reach").
    """
    from ..data.dataset import collate_crops

    net.eval()
    n = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    if n == 0:
        raise CmrError("there are no images to evaluate")
    faces = net.faces
    acc: dict = {"index": [], "kp_gt": [], "cam": [], "sfm": [], "has": [], "has_mask": [], "verts": [], "kp3d": []}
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
                              sfm=dataset.sfm, crop=CropSettings(M, padding=dataset.padding), cache=False,
                              require_masks=False)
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
                sil = renderer.coverage(to_render_ndc(verts, cam, shift), faces, M)
                iou = mask_iou(gt_mask, sil)
                iou[~(valid & b.has_mask.to(valid.device)).cpu().numpy()] = np.nan
                ious[(s, c)].append(iou)
                kps[(s, c)].append(project(kp3d, cam).cpu().numpy())
        acc["index"].append(b.index.cpu().numpy())
        acc["kp_gt"].append(b.keypoints.cpu().numpy())
        acc["cam"].append(out.cam.cpu().numpy())
        acc["sfm"].append(b.camera.cpu().numpy())
        acc["has"].append(b.has_camera.cpu().numpy())
        acc["has_mask"].append(b.has_mask.cpu().numpy())
        acc["verts"].append(out.verts.cpu().numpy())
        acc["kp3d"].append(out.kp3d.cpu().numpy())
        if on_batch:
            on_batch(B)
    cat = {k: np.concatenate(v) for k, v in acc.items()}
    return Predictions(cat["index"], {k: np.concatenate(v) for k, v in ious.items()},
                       {k: np.concatenate(v) for k, v in kps.items()}, cat["kp_gt"], cat["cam"], cat["sfm"],
                       cat["has"].astype(bool), cat["verts"], mean.cpu().numpy(), cat["kp3d"],
                       mean_kp.cpu().numpy(), net.faces.cpu().numpy(), cat["has_mask"].astype(bool))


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
          on_item: Callable[[int], None] | None = None, model_shape: np.ndarray | None = None,
          model_shape_source: str = "the training SfM mean shape", sfm_shape: np.ndarray | None = None) -> dict:
    """The release's numbers (plain dict, JSON-ready); ``grid`` has one entry per
    ``"shape/camera"`` pair of :data:`SHAPES` x :data:`CAMERAS` that has images.

    ``{"num_images", "grid": {"full/pred": {"mean_iou", "curve": [...], "pck@0.1", "pck@0.15",
    "num_images"}, ...}, "iou_thresholds": [...], "frame_alignment": {...}, "rotation": {...},
    "shape3d": {...}}``; the 3D parts only with ground truth, over at most ``max_3d`` images
    (evenly spread). ``shape3d`` has, for ``"full"`` and ``"mean"``: ``"chamfer"``,
    ``"voxel_iou"``, ``"fscore@0.01"``, ``"fscore@0.02"``, ``"fscore@0.05"``, ``"spike"``
    (means over the images), ``"extent_ratio"`` ``[x, y, z]`` and ``"extent_ratio_view"``
    ``[image x, image y, depth]`` (medians); ``"gt"``: the true meshes' ``"spike"``,
    ``"spike_resampled"`` (decimated to the predicted vertex count), ``"num_verts"`` and the ``"fscore@..."`` of a second sampling of themselves; and
    ``"num_verts"`` (of the predicted mesh), ``"num_images"``, ``"voxel_res"``.

    Args:
        model_shape: ``(K, 3)`` the SfM mean keypoint shape of the model's frame (see the
            module doc); None: fit on the model's learned mean keypoints (flagged).
        sfm_shape: ``(K, 3)`` the mean shape of the SfM file of ``pred.sfm_cam``; None: a
            rotation-only fit of the SfM cameras onto the true ones.
    """
    n_img = len(pred.index)
    has_mask = np.ones(n_img, bool) if pred.has_mask is None else np.asarray(pred.has_mask, bool)
    res: dict = {"num_images": int(n_img), "num_with_mask": int(has_mask.sum()), "grid": {}}
    for (s, c), iou in pred.iou.items():
        ok = pred.has_sfm if c == "sfm" else np.ones(n_img, bool)  # a camera to score
        if not ok.any():
            continue
        p = pck(pred.kp2d[(s, c)][ok], pred.kp_gt[ok])
        row = {"mean_iou": float("nan"), "curve": [],
               **{f"pck@{t:g}": float(v) for t, v in zip(p.thresholds, p.mean)}, "num_images": int(ok.sum()),
               "num_iou": int((ok & has_mask).sum())}
        if (ok & has_mask).any():
            m = summarise_masks(iou[ok & has_mask])
            row.update(mean_iou=m.mean_iou, curve=m.curve.tolist())
            res["iou_thresholds"] = m.thresholds.tolist()
        res["grid"][f"{s}/{c}"] = row
    if pred.has_sfm.any():
        # The predicted rotations against the SfM cameras of the same images, after one global
        # rotation from the model's frame onto the SfM file's (the supervision's own frame on
        # a training split; on photos without ground truth, the only camera to compare with).
        R_p = quat_to_rotmat(torch.from_numpy(pred.cam[pred.has_sfm, 3:7]).double()).numpy()
        R_s = quat_to_rotmat(torch.from_numpy(pred.sfm_cam[pred.has_sfm, 3:7]).double()).numpy()
        a = align_rotations(R_p, R_s, "the SfM cameras")
        e = rotation_errors(R_p, R_s @ a.sim.R)
        res["rotation_vs_sfm"] = {"median_deg": float(np.median(e)), "mean_deg": float(e.mean()),
                                  "share_under_30deg": share_under(e, 30.0),
                                  "share_over_90deg": float((e > 90.0).mean()), "num_images": int(pred.has_sfm.sum())}
    if gt is None:
        return res
    idx = pred.index
    R_pred = quat_to_rotmat(torch.from_numpy(pred.cam[:, 3:7]).double()).numpy()
    R_gt = gt.rot[idx]
    if model_shape is not None:
        frame = align_frames(model_shape, gt.mean_keypoints3d, model_shape_source)
    else:
        frame = align_frames(pred.mean_kp3d, gt.mean_keypoints3d, "the model's learned mean keypoints "
                             "(no SfM mean shape found for the checkpoint)")
        frame = frame._replace(reliable=False) if frame.reliable else frame
    res["frame_alignment"] = frame.to_dict()
    align = frame.sim
    err = rotation_errors(R_pred, R_gt @ align.R)
    raw = rotation_errors(R_pred, R_gt)
    res["rotation"] = {"median_deg": float(np.median(err)), "mean_deg": float(err.mean()),
                       "share_under_30deg": share_under(err, 30.0),
                       "median_deg_raw": float(np.median(raw)), "frame_alignment_scale": float(align.scale)}
    if pred.has_sfm.any():
        R_sfm = quat_to_rotmat(torch.from_numpy(pred.sfm_cam[pred.has_sfm, 3:7]).double()).numpy()
        sfm_frame = (align_frames(sfm_shape, gt.mean_keypoints3d, "the SfM file's mean shape")
                     if sfm_shape is not None else
                     align_rotations(R_sfm, R_gt[pred.has_sfm], "the SfM cameras against the true ones"))
        e_sfm = rotation_errors(R_sfm, R_gt[pred.has_sfm] @ sfm_frame.sim.R)
        res["rotation"]["median_deg_sfm"] = float(np.median(e_sfm))
        res["rotation"]["share_under_30deg_sfm"] = share_under(e_sfm, 30.0)
        res["frame_alignment_sfm"] = sfm_frame.to_dict()
    if gt.verts is None:
        return res
    n = len(idx)
    pick = np.arange(n) if max_3d is None or n <= max_3d else np.linspace(0, n - 1, max_3d).round().astype(int)
    fkeys = [f"fscore@{t:g}" for t in FSCORE_THRESHOLDS]
    out = {s: {"chamfer": [], "voxel_iou": [], "spike": [], "extent_ratio": [], "extent_ratio_view": [],
               **{k: [] for k in fkeys}} for s in SHAPES}
    ref = {"spike": [], "spike_resampled": [], **{k: [] for k in fkeys}}  # the true meshes themselves
    mean_spike = spike_share(pred.mean_verts, pred.faces)  # a similarity leaves it unchanged
    for j in pick:
        i = idx[j]
        gv = gt.verts[i].astype(np.float64)
        # The one frame alignment, then the true mean -> this bird (ground truth alone).
        to_bird = fit_similarity(gt.mean_keypoints3d, gt.keypoints3d[i])
        aligned = {s: apply_similarity(to_bird, apply_similarity(align, v))
                   for s, v in (("full", pred.verts[j]), ("mean", pred.mean_verts))}
        origin, spacing = voxel_grid(gv, *aligned.values(), res=voxel_res)
        occ_gt = voxelize(gv, gt.faces, origin, spacing, voxel_res)
        gt_pts = sample_surface(gv, gt.faces, chamfer_points, int(i) + 1)
        diag = bbox_diagonal(gv)
        for s, v in aligned.items():
            occ = voxelize(v, pred.faces, origin, spacing, voxel_res)
            union = np.logical_or(occ, occ_gt).sum()
            out[s]["voxel_iou"].append(float(np.logical_and(occ, occ_gt).sum() / union) if union else 1.0)
            pts = sample_surface(v, pred.faces, chamfer_points, int(i))
            d_pred, d_gt = nearest_distances(pts, gt_pts)
            out[s]["chamfer"].append(float(d_pred.mean() + d_gt.mean()))  # = chamfer_distance(pts, gt_pts)
            for k, f in zip(fkeys, fscore_from_distances(d_pred, d_gt, FSCORE_THRESHOLDS, diag).fscore):
                out[s][k].append(float(f))
            out[s]["extent_ratio"].append(extent_ratios(pts, gt_pts))
            out[s]["extent_ratio_view"].append(extent_ratios(pts @ R_gt[j].T, gt_pts @ R_gt[j].T))
            out[s]["spike"].append(spike_share(pred.verts[j], pred.faces) if s == "full" else mean_spike)
        ref["spike"].append(spike_share(gv, gt.faces))
        ref["spike_resampled"].append(spike_share(*decimate(gv, gt.faces, len(pred.mean_verts))))
        again = sample_surface(gv, gt.faces, chamfer_points, int(i) + 2)
        ceiling = fscore_from_distances(*nearest_distances(again, gt_pts), FSCORE_THRESHOLDS, diag)
        for k, f in zip(fkeys, ceiling.fscore):
            ref[k].append(float(f))
        if on_item:
            on_item(1)
    res["shape3d"] = {s: {"chamfer": _nanmean(v["chamfer"]), "voxel_iou": _nanmean(v["voxel_iou"]),
                          **{k: _nanmean(v[k]) for k in fkeys}, "spike": _nanmean(v["spike"]),
                          **{k: ([float(x) for x in np.nanmedian(np.stack(v[k]), axis=0)] if v[k]
                                 else [float("nan")] * 3)
                             for k in ("extent_ratio", "extent_ratio_view")}}
                      for s, v in out.items()}
    res["shape3d"]["gt"] = {"spike": _nanmean(ref["spike"]), "spike_resampled": _nanmean(ref["spike_resampled"]),
                            "num_verts": int(gt.verts.shape[1]),
                            **{k: _nanmean(ref[k]) for k in fkeys}}
    res["shape3d"]["num_verts"] = int(pred.mean_verts.shape[0])
    res["shape3d"]["num_images"] = int(len(pick))
    res["shape3d"]["voxel_res"] = int(voxel_res)
    return res


def model_frame_shape(ck) -> tuple[np.ndarray | None, str]:
    """The SfM mean keypoint shape ``(K, 3)`` that fixes the frame of the checkpoint ``ck``
    and where it came from: the checkpoint's ``options["kp_shape"]``, else the mean-shape
    file (its ``kp_shape``) or SfM file (its ``S``) the run names, when still readable;
    ``(None, "")`` when none is."""
    K = len(ck.category.get("keypoints") or [])
    kp = ck.options.get("kp_shape")
    if kp is not None:
        a = np.asarray(kp, np.float64)
        if a.ndim == 2 and a.shape[1] == 3 and (K == 0 or a.shape[0] == K):
            return a, "the training SfM mean shape (stored in the checkpoint)"
    files = ck.options.get("files") or {}
    ms = files.get("meanshape")
    if ms and Path(ms).is_file():
        try:
            with np.load(ms, allow_pickle=False) as z:
                a = np.asarray(z["kp_shape"], np.float64)
            if a.ndim == 2 and a.shape[1] == 3 and (K == 0 or a.shape[0] == K):
                return a, f"the training SfM mean shape ({ms})"
        except Exception:  # unreadable now: try the SfM file
            pass
    sf = files.get("sfm")
    if sf and Path(sf).is_file():
        try:
            from ..data.annotations import read_sfm

            S = read_sfm(sf).S
            if S is not None and np.asarray(S).shape == (3, K):
                return np.asarray(S, np.float64).T, f"the training SfM mean shape ({sf})"
        except CmrError:
            pass
    return None, ""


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
    ds = data.crops(files.images, CropSettings(S, padding=float(opts.get("padding", 0.05))), require_masks=False)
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

    model_shape, model_source = model_frame_shape(ck)
    sfm_shape = None
    if data.sfm is not None and getattr(data.sfm, "S", None) is not None:
        sfm_shape = np.asarray(data.sfm.S, np.float64).T
        if sfm_shape.shape != (data.spec.num_keypoints, 3):
            sfm_shape = None
    res = score(pred, gt, max_3d=max_3d, on_item=tick3, model_shape=model_shape,
                model_shape_source=model_source, sfm_shape=sfm_shape)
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
