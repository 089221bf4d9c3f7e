"""``cmr train``: learn the CMR model from an annotated collection (see :mod:`cmr_cli.train`)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import typer

from ..errors import CmrError

__all__ = ["train_command", "register"]

_PRESET_HELP = ("cpu: 64 px crops, batch 16, Adam 1e-3 with a cosine decay, 55 minutes whatever the collection's size (1,000 epochs at most), anchors camera head, 32 x 64 UV "
                "texture, 64 px renders - sized for a 2-core machine; paper: the release's 256 px, batch 16, Adam 1e-4, 500 epochs, 128 x 256 UV.")


def _uv(value: Optional[str]) -> tuple[int, int] | None:
    if value is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX,]\s*(\d+)\s*", value)
    if not m:
        raise CmrError(f"--uv-size must be HEIGHTxWIDTH (e.g. 128x256), got {value!r}")
    return int(m.group(1)), int(m.group(2))


def _weights(weight: list[str]) -> dict:
    """``--weight TERM=VALUE`` flags as ``{term: value}``."""
    from ..losses import TERMS

    weights = {}
    for w in weight:
        if "=" not in w:
            raise CmrError(f"--weight must be TERM=VALUE, got {w!r}")
        k, v = w.split("=", 1)
        if k.strip() not in TERMS:
            raise CmrError(f"--weight: unknown term {k!r} (terms: {', '.join(TERMS)})")
        try:
            weights[k.strip()] = float(v)
        except ValueError as e:
            raise CmrError(f"--weight {k}: {v!r} is not a number") from e
    return weights


def _given_options(params: dict) -> dict:
    """The :class:`~cmr_cli.train.options.TrainOptions` fields that the command's
    parameters ``params`` set (None: not given). A parameter named like a field sets it;
    the flags that are not one value of one field are converted here."""
    from dataclasses import fields

    from ..train.options import TrainOptions

    p = dict(params)
    weights = _weights(p.pop("weight"))
    uv = _uv(p.pop("uv_size"))
    if p["checkpoint_every_steps"] is not None and p["checkpoint_every_steps"] < 1:
        raise CmrError(f"--checkpoint-every-steps must be at least 1, got {p['checkpoint_every_steps']}")
    p.update(weights=weights or None, uv_height=uv[0] if uv else None, uv_width=uv[1] if uv else None,
             texture=False if p.pop("no_texture") else None, amp=True if p["amp"] else None,
             allow_missing_masks=True if p["allow_missing_masks"] else None,
             backbone_weights=str(p["backbone_weights"]) if p["backbone_weights"] else None,
             init=str(p["init"]) if p["init"] else None)
    not_options = {"preset"}  # a field, given to preset_options by name
    names = [f.name for f in fields(TrainOptions) if f.name not in not_options]
    return {k: p[k] for k in names if k in p}


def train_command(
    collection: Optional[Path] = typer.Argument(None, metavar="[DIR]",
                                                help="Collection folder (as `cmr synth` writes it, with the "
                                                     "outputs of `cmr sfm` and `cmr init-meanshape`)."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (checkpoints, metrics.jsonl, vis/)."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="Training annotations (.mat)."),
    images: Optional[Path] = typer.Option(None, "--images", help="Images folder."),
    sfm: Optional[Path] = typer.Option(None, "--sfm", help="SfM cameras of the training images (.mat)."),
    meanshape: Optional[Path] = typer.Option(None, "--meanshape", help="Mean shape from `cmr init-meanshape`."),
    category: Optional[str] = typer.Option(None, "--category", help="cub | aeroplane | car | SPEC.json."),
    preset: str = typer.Option("cpu", "--preset", help=_PRESET_HELP),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epochs (default: cpu 1000, ended first by its 55-minute budget; paper 500)."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="Batch size (default: 16)."),
    image_size: Optional[int] = typer.Option(None, "--image-size", help="Crop size in pixels (default: cpu 64, paper 256)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (default: cpu 1e-3, paper 1e-4)."),
    lr_schedule: Optional[str] = typer.Option(None, "--lr-schedule",
                                              help="constant (the release's) or cosine (warm-up, then a cosine decay "
                                                   "to 2% that ends with the run or its time budget) "
                                                   "(default: cpu cosine, paper constant)."),
    uv_size: Optional[str] = typer.Option(None, "--uv-size", help="UV texture HxW (default: cpu 32x64, paper 128x256)."),
    tex_upconv: Optional[int] = typer.Option(None, "--tex-upconv", help="Upsampling blocks of the texture head."),
    mask_size: Optional[int] = typer.Option(None, "--mask-size", help="Silhouette render size of the mask loss."),
    tex_render_size: Optional[int] = typer.Option(None, "--tex-render-size", help="Render size of the texture loss."),
    sigma: Optional[float] = typer.Option(None, "--sigma", help="Sharpness of the mask loss's soft silhouette, in "
                                          "squared NDC distance (PyTorch3D's unit; cpu preset 1e-5, paper 1e-4). "
                                          "Smaller is sharper: the silhouette spreads less past the outline but "
                                          "reaches less far."),
    subdivisions: Optional[int] = typer.Option(None, "--subdivisions",
                                               help="Check that the mean shape has this icosphere level."),
    render_camera: Optional[str] = typer.Option(None, "--render-camera",
                                                help="Camera of the keypoint, mask and texture losses: sfm "
                                                     "(the release), pred, or both (sfm for the shape, and "
                                                     "the predicted camera also fitted through the keypoint "
                                                     "and mask terms with the shape held fixed)."),
    camera_head: Optional[str] = typer.Option(None, "--camera-head",
                                              help="Rotation of the camera head (default: cpu anchors, paper quat): quat (the paper's), 6d "
                                                   "(continuous 6-D, geodesic loss) or anchors (scores over "
                                                   "anchor rotations fitted to the SfM cameras, plus a "
                                                   "residual each)."),
    num_anchors: Optional[int] = typer.Option(None, "--num-anchors", help="Anchor rotations of --camera-head "
                                              "anchors, an even number (default: 32)."),
    shape_smoothing: Optional[float] = typer.Option(None, "--shape-smoothing", metavar="LAMBDA",
                                                    help="Smooth shape basis: the predicted deformation and "
                                                         "the mean shape's updates pass through (I + LAMBDA L)^-1, "
                                                         "L the mesh's graph Laplacian; 0: none, the release "
                                                         "(default: cpu 2, paper 0)."),
    texture_loss: Optional[str] = typer.Option(None, "--texture-loss",
                                               help="l1-ssim (needs nothing) or perceptual (LPIPS, the paper's; "
                                                    "needs the lpips package and local weights) (default: l1-ssim)."),
    jitter: Optional[float] = typer.Option(None, "--jitter", help="Move each side of a training crop's box by up "
                                           "to this share of the box's size (0 to below 0.5) (default: 0.05, the "
                                           "release's)."),
    roll: Optional[float] = typer.Option(None, "--roll", help="Turn each training crop in its plane by up to this "
                                         "many degrees, the SfM camera with it (not in the release; 0 to 45) "
                                         "(default: 0)."),
    color: Optional[float] = typer.Option(None, "--color", help="Scale each training crop's brightness, contrast "
                                          "and saturation by up to 1 +- this (not in the release; 0 to below 1) "
                                          "(default: 0)."),
    occlude: Optional[float] = typer.Option(None, "--occlude", metavar="P",
                                            help="With probability P, paint one rectangle of a random colour "
                                                 "(sides 10-40% of the crop) over a training crop; its mask, "
                                                 "keypoints and camera stay (not in the release) (default: 0)."),
    anchor_target_width: Optional[float] = typer.Option(None, "--anchor-target-width",
                                                        help="The anchors camera head's soft target over the "
                                                             "anchors, as a multiple of their spacing (above 1: "
                                                             "a smoother label) (default: 1)."),
    latent_dropout: Optional[float] = typer.Option(None, "--latent-dropout", metavar="P",
                                                   help="Dropout on the image's latent before the shape, camera "
                                                        "and texture heads, in training only (not in the release; "
                                                        "0 to below 1) (default: 0)."),
    kp2d_head: Optional[bool] = typer.Option(None, "--kp2d-head/--no-kp2d-head",
                                             help="A head that regresses the 2D keypoints (loss term kp2d); "
                                                  "with the anchors camera head the model's camera at "
                                                  "prediction is the anchor hypothesis that fits them (not in "
                                                  "the release) (default: off)."),
    trunk_lr_mult: Optional[float] = typer.Option(None, "--trunk-lr-mult",
                                                  help="The ResNet trunk learns at this multiple of --lr (0: "
                                                       "frozen; for fine-tuning a model on few images with "
                                                       "--init) (default: 1)."),
    weight_decay: Optional[float] = typer.Option(None, "--weight-decay",
                                                 help="Decoupled (AdamW) weight decay of the conv and linear "
                                                      "layers' weights; not the mean shape, keypoint "
                                                      "assignment, biases or norms (default: 0)."),
    no_texture: bool = typer.Option(False, "--no-texture", help="Train shape and camera only."),
    weight: list[str] = typer.Option([], "--weight", help="Loss weight TERM=VALUE (kp, mask, mask_chamfer, cam, "
                                                          "deform, smooth, vert2kp, tex, tex_dt, normal, kp2d); repeatable."),
    mask_chamfer_from: Optional[float] = typer.Option(None, "--mask-chamfer-from",
                                                      help="Share of the run, 0 to 1, before which the "
                                                           "mask_chamfer term is off; it then ramps up to its "
                                                           "--weight over the next tenth (cpu preset 0.5, paper 0).", metavar="FRACTION"),
    backbone_weights: Optional[Path] = typer.Option(None, "--backbone-weights",
                                                    help="torchvision resnet18 state_dict file to start the "
                                                         "encoder from (nothing is downloaded)."),
    init: Optional[Path] = typer.Option(None, "--init", metavar="CKPT",
                                        help="Start from this checkpoint's weights (a model of the same category "
                                             "and mesh, e.g. one trained on synthetic images; a run folder gives "
                                             "its latest.pt), with a fresh optimiser and this run's own "
                                             "schedule. Its mean shape, camera anchors and texture head come "
                                             "with it; --meanshape then fixes only the mesh's topology."),
    val_annotations: Optional[Path] = typer.Option(None, "--val-annotations",
                                                   help="Validation annotations: mask IoU and PCK every few "
                                                        "epochs (with DIR: --val uses DIR/test.mat)."),
    val: bool = typer.Option(False, "--val", help="Validate on the collection folder's test split."),
    val_sfm: Optional[Path] = typer.Option(None, "--val-sfm", help="SfM cameras of the validation images."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from latest.pt."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a run in --out."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of initialisation, data order, augmentation (default: 0)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop after this many steps in all (default: no limit)."),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes",
                                                help="Stop after this many minutes of training in all (a "
                                                     "checkpoint is written; --resume continues) "
                                                     "(default: cpu 55, paper none)."),
    num_workers: Optional[int] = typer.Option(None, "--num-workers", help="DataLoader worker processes (default: 0)."),
    amp: bool = typer.Option(False, "--amp", help="Mixed precision for the network (CUDA only)."),
    allow_missing_masks: bool = typer.Option(False, "--allow-missing-masks",
                                             help="Train images without a mask on their keypoints, camera and "
                                                  "the shape priors alone (the mask and texture terms see only "
                                                  "the images with one). Without it such an image is an error; "
                                                  "`cmr masks` makes masks from the boxes and keypoints."),
    objective_threads: Optional[int] = typer.Option(None, "--objective-threads",
                                                    help="1: run the renderer and losses on one intra-op thread "
                                                         "(their chunks still split between the threads); faster "
                                                         "when other work keeps the cores busy; 0: all threads "
                                                         "(default: 0)."),
    val_every: Optional[int] = typer.Option(None, "--val-every", help="Validate every N epochs, and after the last (default: 10)."),
    val_max_images: Optional[int] = typer.Option(None, "--val-max-images", help="Validation images (default: 200)."),
    vis_every: Optional[int] = typer.Option(None, "--vis-every", help="Write a vis/ grid every N epochs, after the first and the last, and at a --max-steps / --max-minutes stop (default: 10)."),
    save_every: Optional[int] = typer.Option(None, "--save-every", help="Keep epoch_NNNN.pt every N epochs and after the last; 0: keep "
                                                      "none, only latest.pt. A checkpoint (weights and optimiser "
                                                      "state) is about 170 MB with the cpu preset; an epoch file "
                                                      "equal to latest.pt is a hard link to it, so it takes no more "
                                                      "space until latest.pt moves on (default: cpu 0, paper 20)."),
    checkpoint_minutes: Optional[float] = typer.Option(None, "--checkpoint-minutes",
                                                       help="Also refresh latest.pt every N minutes (default: 10)."),
    checkpoint_every_steps: Optional[int] = typer.Option(None, "--checkpoint-every-steps",
                                                         help="Also refresh latest.pt every N steps (default: off)."),
):
    """Train the CMR model on an annotated image collection."""
    given = _given_options(locals())
    from ..train.files import resolve_files
    from ..train.loop import RESUME_OVERRIDABLE, resume_flags, run_training
    from ..train.options import preset_options

    files = resolve_files(collection, "train", annotations, images, sfm, meanshape, category, True, True)
    if subdivisions is not None:
        from ..train.data import load_meanshape_topology

        topo, _ = load_meanshape_topology(files.meanshape)
        if topo.subdivisions != subdivisions:
            raise CmrError(f"the mean shape has subdivision {topo.subdivisions}, not {subdivisions} "
                           "(make one with `cmr init-meanshape --subdivisions N`)", files.meanshape)
    val_files = None
    if val_annotations is not None or val:
        va = val_annotations
        if va is None and collection is None:
            raise CmrError("--val needs a collection folder; otherwise give --val-annotations")
        val_files = resolve_files(collection if va is None else None, "test", va,
                                  images if va is not None else None, val_sfm, None, category, False, False)
    if resume:
        over = {k: v for k, v in given.items() if v is not None}
        not_ok = [k for k in over if k not in RESUME_OVERRIDABLE]
        if not_ok:
            raise CmrError(f"--resume continues the run with its own options; drop --{not_ok[0].replace('_', '-')}"
                           f" (changeable: {resume_flags()})")
        if preset != "cpu":
            raise CmrError("--resume continues the run with its own preset; drop --preset")
        result = run_training(files, None, out, resume=True, resume_overrides=over, device=device,
                              val_files=val_files)
    else:
        opts = preset_options(preset, **{k: v for k, v in given.items() if v is not None})
        result = run_training(files, opts, out, overwrite=overwrite, device=device, val_files=val_files)
    from ..ui import console, plural

    latest = Path(out) / "latest.pt"
    if result.new_steps == 0:
        console.print(f"nothing to do: the run had already finished ({plural(result.steps, 'step')}, "
                      f"{plural(result.epochs, 'epoch')}; give --epochs or --max-steps to go further); "
                      f"checkpoint {latest}", highlight=False)
        return
    console.print(f"done: {plural(result.steps, 'step')}, {plural(result.epochs, 'epoch')} in "
                  f"{result.seconds / 60:.1f} min ({result.images_per_s:.1f} images/s); checkpoint {latest}"
                  + (f"; {plural(result.nan_skipped, 'step')} skipped (NaN)" if result.nan_skipped else ""),
                  highlight=False)


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
