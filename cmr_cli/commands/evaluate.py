"""``cmr evaluate``: score a trained model the way the release does (see :mod:`cmr_cli.train.evaluation`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ..errors import CmrError

__all__ = ["evaluate_command", "print_scores", "register"]


def print_scores(res: dict) -> None:
    """The rich tables of an evaluation result."""
    from rich.table import Table

    from ..ui import console, styled

    t = Table(title=f"cmr evaluate: {res['num_images']} images ({res['annotations']})", title_justify="left")
    for c in ("shape", "camera", "mask IoU", "PCK@0.1", "PCK@0.15", "images"):
        t.add_column(c, justify="right" if c not in ("shape", "camera") else "left")
    names = {"full": "predicted", "mean": "mean shape", "pred": "predicted", "sfm": "SfM"}
    for key, v in res["grid"].items():
        s, c = key.split("/")
        iou = f"{v['mean_iou']:.3f}" if v.get("num_iou", 1) else "-"
        t.add_row(names[s], names[c], iou, f"{v['pck@0.1']:.3f}", f"{v['pck@0.15']:.3f}", str(v["num_images"]))
    console.print(t)
    n_mask = res.get("num_with_mask", res["num_images"])
    if n_mask < res["num_images"]:
        console.print(f"mask IoU needs true masks, and none of the {res['num_images']} images has one (`cmr masks` "
                      "makes them from the boxes and keypoints)" if n_mask == 0 else
                      f"mask IoU is over the {n_mask} of {res['num_images']} images that have a true mask",
                      highlight=False, soft_wrap=True)
    if "rotation_vs_sfm" in res:
        r = res["rotation_vs_sfm"]
        console.print(f"camera rotation against the SfM cameras (one global rotation between the frames): median "
                      f"{r['median_deg']:.1f} deg, mean {r['mean_deg']:.1f} deg, "
                      f"{100 * r['share_under_30deg']:.0f}% under 30 deg ({r['num_images']} images)",
                      highlight=False, soft_wrap=True)
    fa = res.get("frame_alignment")
    if "rotation" in res:
        r = res["rotation"]
        line = (f"camera rotation error: median {r['median_deg']:.1f} deg, mean {r['mean_deg']:.1f} deg, "
                f"{100 * r['share_under_30deg']:.0f}% under 30 deg (predicted)")
        if "median_deg_sfm" in r:
            line += (f"; SfM cameras: median {r['median_deg_sfm']:.1f} deg, "
                     f"{100 * r['share_under_30deg_sfm']:.0f}% under 30 deg")
        console.print(line, highlight=False)
    if fa is not None:
        console.print(f"frames aligned on {fa['source']} (fit residual {100 * fa['residual']:.0f}% of the true "
                      f"shape's spread)", highlight=False)
        if not fa["reliable"]:
            console.print(styled(("warning:", "bold yellow"), " the frame alignment is unreliable, and with it "
                                 "the rotation errors and 3D scores above and below: they measure the alignment, "
                                 "not the model"), highlight=False)
    if "shape3d" in res:
        s3 = res["shape3d"]
        t3 = Table(title=f"3D shape vs ground truth ({s3['num_images']} images, in the aligned frame)",
                   title_justify="left")
        for c in ("shape", "Chamfer", f"voxel IoU {s3['voxel_res']}^3"):
            t3.add_column(c, justify="left" if c == "shape" else "right")
        for s in ("full", "mean"):
            t3.add_row(names[s], f"{s3[s]['chamfer']:.4f}", f"{s3[s]['voxel_iou']:.3f}")
        console.print(t3)


def evaluate_command(
    checkpoint: Path = typer.Argument(..., metavar="CHECKPOINT", help="A checkpoint written by `cmr train`."),
    collection: Optional[Path] = typer.Argument(None, metavar="[DIR]", help="Collection folder (test split)."),
    annotations: Optional[Path] = typer.Option(None, "--annotations", help="Test annotations (.mat)."),
    images: Optional[Path] = typer.Option(None, "--images", help="Images folder."),
    sfm: Optional[Path] = typer.Option(None, "--sfm", help="SfM cameras of the test images (adds the SfM-camera "
                                                           "rows)."),
    split: str = typer.Option("test", "--split", help="Split of the collection folder to score."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the figures to this JSON file."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the IoU-threshold curve to this picture (.png, .jpg or .webp)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    batch_size: int = typer.Option(16, "--batch-size", help="Images per batch."),
    mask_size: int = typer.Option(256, "--mask-size", help="Silhouette size for the IoU (the release's 256; "
                                                           "the true masks are cut at this size)."),
    max_images: Optional[int] = typer.Option(None, "--max-images", help="Score only the first N images."),
    max_3d: int = typer.Option(100, "--max-3d", help="Images for the 3D measures (spread evenly; 0: none)."),
):
    """Score a trained model the way the release does (mask IoU, PCK; 3D errors with ground truth)."""
    from ..ui import console, progress
    from ..utils import atomic_write_text
    from ..train.evaluation import evaluate_checkpoint
    from ..train.files import resolve_files
    from ..train.plot import plot_curves
    from ..model.load import checkpoint_file

    checkpoint = checkpoint_file(checkpoint)  # a run folder gives its latest.pt; says what a wrong file is
    if plot is not None:
        from ..export.images import check_image_path

        check_image_path(plot, "--plot")  # before any work: .png, .jpg or .webp
    files = resolve_files(collection, split, annotations, images, sfm, None, None, False, False)
    if max_3d == 0:
        files.gt_dir = None
    with progress() as bar:
        tasks = {}

        def on(stage, done, total):
            if stage not in tasks:
                tasks[stage] = bar.add_task("predicting" if stage == "predict" else "3D measures", total=total,
                                            info="")
            bar.update(tasks[stage], completed=done)

        res = evaluate_checkpoint(checkpoint, files, device=device, batch_size=batch_size, mask_size=mask_size,
                                  max_images=max_images, max_3d=max_3d or None, on_progress=on)
    print_scores(res)
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(res, indent=2, allow_nan=True) + "\n")
        console.print(f"wrote {json_out}", highlight=False)
    if plot is not None:
        names = {"full": "predicted shape", "mean": "mean shape", "pred": "predicted cam", "sfm": "SfM cam"}
        curves = {f"{names[k.split('/')[0]]}, {names[k.split('/')[1]]}": v["curve"] for k, v in res["grid"].items()}
        plot_curves(plot, res["iou_thresholds"], curves, title="fraction of instances with mask IoU >= threshold")
        console.print(f"wrote {plot}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_command)
