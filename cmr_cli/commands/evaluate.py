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
        if "spike" in s3["full"]:
            _print_surface(s3, names)


def _print_surface(s3: dict, names: dict) -> None:
    """The second 3D table: F-scores, the spike share and the extent ratios (see
    :mod:`cmr_cli.evaluate`), with a reference row for the true meshes."""
    from rich.table import Table

    from ..evaluate import SPIKE_DEG
    from ..ui import console

    fkeys = [k for k in s3["full"] if k.startswith("fscore@")]
    t = Table(title="3D surface and thickness vs ground truth", title_justify="left")
    t.add_column("shape", justify="left")
    for k in fkeys:
        t.add_column(f"F@{100 * float(k.split('@')[1]):g}%", justify="right")
    t.add_column("spike", justify="right")
    for a in "xyz":
        t.add_column(f"extent {a}", justify="right")

    def num(x, fmt=".3f"):
        return "-" if x is None or x != x else format(x, fmt)

    for s in ("full", "mean"):
        r = s3[s]
        t.add_row(names[s], *(num(r[k]) for k in fkeys), num(r["spike"]),
                  *(num(x, ".2f") for x in r["extent_ratio"]))
    g = s3.get("gt")
    if g is not None:
        t.add_row("true mesh", *(num(g.get(k)) for k in fkeys), num(g.get("spike")), "-", "-", "-")
        if g.get("spike_resampled") is not None:
            t.add_row("resampled", *("-" for _ in fkeys), num(g["spike_resampled"]), "-", "-", "-")
    console.print(t)
    nv = s3.get("num_verts")
    verts = f" ({nv} vertices)" if nv else ""
    notes = [f"F@d: F-score of the surface samples, matched within d of the true mesh's box diagonal; spike: share "
             f"of vertices with |angle deficit| > {SPIKE_DEG:g} deg{verts}, 0 when smooth; extent: predicted / true "
             "size along the canonical axis (median; small: flat)"]
    if "extent_ratio_view" in s3["full"]:
        views = "; ".join(f"{names[s]} " + " ".join(num(x, ".2f") for x in s3[s]["extent_ratio_view"])
                          for s in ("full", "mean"))
        notes.append(f"extent along the true camera's image x, image y and depth (median): {views}")
    if g is not None:
        notes.append(f"true mesh: a second sampling of itself (the F-score a perfect shape reaches) and its own "
                     f"spike share ({g['num_verts']} vertices)"
                     + ("; resampled: the true mesh decimated to the predicted vertex count, whose spike share is the "
                        "one to compare with"
                        if g.get("spike_resampled") is not None else ""))
    for line in notes:
        console.print(line, highlight=False, soft_wrap=True)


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
