"""Predicting a list of images in batches with flat memory: decode and crop a batch, run
the network once, write each image's outputs, drop everything, next batch.

An image that cannot be read (missing, corrupt, truncated, too large, bad box or mask)
or whose outputs cannot be written is recorded in :attr:`BatchResult.failed` and the run
goes on (``stop_on_error=False``), or the error is raised (``stop_on_error=True``, one
image). With several images, one xatlas atlas computed on the model's mean shape is
reused for every mesh (same topology; the texture is baked per image), which keeps
xatlas out of the per-image cost.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from ..errors import CmrError
from .preprocess import prepare_image
from .refine import predict_fitted, prepare_fits
from .result import write_prediction_json
from .run import write_prediction

__all__ = ["PredictJob", "BatchResult", "run_predictions"]


class PredictJob(NamedTuple):
    """One image of a run and the files it writes (``None``: not written).

    Attributes:
        image: the input image.
        output: the prediction (``.npz``) or mesh (``.glb`` / ``.obj`` / ``.ply``) file.
        preview: the ``--preview`` picture (PNG, JPEG or WebP by its extension).
        turntable: the ``--turntable`` animation (GIF, WebP; MP4 with an H.264 encoder).
        json: the ``--json`` file.
    """

    image: Path
    output: Path
    preview: Path | None = None
    turntable: Path | None = None
    json: Path | None = None


@dataclass
class BatchResult:
    """What :func:`run_predictions` did.

    Attributes:
        done: images predicted and written.
        written: every file written, in order.
        failed: ``(image, one-line message)`` per skipped image.
        messages: ``(image, kind, text)`` per note (``kind`` ``note``: e.g. the alpha
            channel gave the box) or warning (``warning``: the crop is far from the
            training crops), in order (:attr:`InputCrop.notes` / ``.warnings``).
        seconds: wall time of the whole run.
        timings: seconds per stage: ``decode`` (decode + crop), ``network``, ``export``
            (atlas + bake + mesh file), ``views`` (preview / turntable), ``json``.
    """

    done: int = 0
    written: list = field(default_factory=list)
    failed: list = field(default_factory=list)
    messages: list = field(default_factory=list)
    seconds: float = 0.0
    timings: dict = field(default_factory=lambda: {"decode": 0.0, "network": 0.0, "export": 0.0, "views": 0.0,
                                                   "json": 0.0})


def run_predictions(predictor, jobs: Sequence[PredictJob], *, box: np.ndarray | None = None, mask=None,
                    texture_mode: str = "predicted", batch_size: int = 16, atlas_size: int = 1024,
                    markers: bool = False, preview_size: int = 256, show_progress: bool = False,
                    stop_on_error: bool | None = None, refine=None, keypoints=None) -> BatchResult:
    """Predict and write every job.

    Args:
        predictor: a :class:`~cmr_cli.predict.predictor.Predictor`.
        jobs: the images and their outputs (:class:`PredictJob`; plain 5-tuples in that
            order work too).
        box, mask: ``--bbox`` / ``--mask`` (only with one job). With ``refine`` both may be
            given: the box cuts the crop, the mask is the fit's target.
        stop_on_error: raise on the first bad image (default: when there is one job).
        refine: a :class:`~cmr_cli.predict.refine.RefineSettings` to fit each prediction to
            its image (``--refine``), or None: one pass.
        keypoints: ``--keypoints``, a JSON file of named 2D keypoints (only with one job and
            ``refine``; :func:`cmr_cli.predict.refine.read_keypoints_json`).
    """
    from .. import ui

    t_start = time.perf_counter()
    jobs = [PredictJob(*j) for j in jobs]
    res = BatchResult()
    stop = len(jobs) == 1 if stop_on_error is None else stop_on_error
    from .predictor import SAMPLED_DETAIL_SIZE

    # a refined texture is painted from the larger crop too
    detail = SAMPLED_DETAIL_SIZE if texture_mode == "sampled" or refine is not None else None
    if refine is not None:
        refine = refine.validate()
    shared_atlas = None
    if len(jobs) > 1:
        from ..export import compute_atlas

        shared_atlas = compute_atlas(predictor.mean_verts_np, predictor.faces_np, atlas_size)
    bar = ui.progress() if show_progress else None
    task = bar.add_task("predict", total=len(jobs), info="") if bar else None
    if bar:
        bar.start()
    try:
        for start in range(0, len(jobs), batch_size):
            _run_batch(predictor, jobs[start:start + batch_size], res, stop, bar, task, box=box, mask=mask,
                       texture_mode=texture_mode, atlas_size=atlas_size, shared_atlas=shared_atlas,
                       markers=markers, preview_size=preview_size, detail=detail, refine=refine,
                       keypoints=keypoints)
    finally:
        if bar:
            bar.stop()
    res.seconds = time.perf_counter() - t_start
    return res


def _run_batch(predictor, chunk: Sequence[PredictJob], res: BatchResult, stop: bool, bar, task, *, box, mask,
               texture_mode: str, atlas_size: int, shared_atlas, markers: bool, preview_size: int,
               detail: int | None, refine=None, keypoints=None) -> None:
    """Decode, predict and write one batch into ``res``. Everything of the batch (crops,
    predictions, meshes) is local to this call, so nothing of it outlives the batch: the
    memory of a run does not grow with the number of images."""
    tm = res.timings
    t0 = time.perf_counter()
    crops, ok = [], []
    for job in chunk:
        need_view = job.preview is not None
        try:
            crop = prepare_image(job.image, predictor.crop_size, bbox=box,
                                 mask=None if (refine is not None and box is not None) else mask,
                                 view_size=preview_size if need_view else None,
                                 detail_size=detail)
            crops.append(crop)
            ok.append(job)
            res.messages += [(job.image, "note", t) for t in crop.notes]
            res.messages += [(job.image, "warning", t) for t in crop.warnings]
        except CmrError as e:
            if stop:
                raise
            res.failed.append((job.image, str(e)))
            if bar:
                bar.advance(task)
    fits: list = []
    if refine is not None and crops:
        keep = []
        made = prepare_fits(predictor, crops, [j.image for j in ok], mask=mask, keypoints=keypoints,
                            size=refine.iou_size, view_sizes=[preview_size if j.preview is not None else None
                                                              for j in ok])
        for i, (job, fit) in enumerate(zip(ok, made)):
            if isinstance(fit, CmrError):
                if stop:
                    raise fit
                res.failed.append((job.image, str(fit)))
                if bar:
                    bar.advance(task)
                continue
            res.messages += [(job.image, "warning", t) for t in fit.warnings]
            fits.append(fit)
            keep.append(i)
        crops, ok = [crops[i] for i in keep], [ok[i] for i in keep]
    t1 = time.perf_counter()
    tm["decode"] += t1 - t0
    sources = [str(j.image) for j in ok]
    if not crops:
        preds = []
    elif refine is None:
        preds = predictor.predict(crops, sources, texture_mode, errors="keep")
    else:
        preds = predict_fitted(predictor, crops, sources, fits, refine, texture_mode, errors="keep")
    tm["network"] += time.perf_counter() - t1
    for k, (crop, job, pred) in enumerate(zip(crops, ok, preds)):
        image, out, pv, tt, js = job
        fit = fits[k] if refine is not None else None
        try:
            if isinstance(pred, CmrError):  # no valid prediction for this image
                raise pred
            files = {}
            t2 = time.perf_counter()
            written = write_prediction(pred, Path(out), atlas_size, atlas=shared_atlas, markers=markers)
            files["mesh"] = str(written[0])
            if len(written) > 1:
                files["mesh_files"] = [str(p) for p in written]
            t3 = time.perf_counter()
            tm["export"] += t3 - t2
            if pv is not None or tt is not None:
                from ..export.images import save_animation, save_image
                from .views import preview_image, turntable_frames

            if pv is not None:
                save_image(preview_image(pred, crop.view, predictor.device,
                                         outline=None if fit is None else fit.view_mask), pv, "--preview", "preview")
                written.append(Path(pv))
                files["preview"] = str(pv)
            if tt is not None:
                save_animation(turntable_frames(pred, size=preview_size, device=predictor.device), tt)
                written.append(Path(tt))
                files["turntable"] = str(tt)
            t4 = time.perf_counter()
            tm["views"] += t4 - t3
            if js is not None:
                files["image"] = str(image)
                write_prediction_json(pred, js, files)
                written.append(Path(js))
            tm["json"] += time.perf_counter() - t4
            res.written.extend(written)
            res.done += 1
        except CmrError as e:
            if stop:
                raise
            res.failed.append((image, str(e)))
        if bar:
            bar.advance(task)
