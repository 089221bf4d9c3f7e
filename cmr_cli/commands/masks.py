"""``cmr masks``: foreground masks for an annotation file that has boxes and keypoints but
no masks (GrabCut seeded from them; :mod:`cmr_cli.data.masks` has the method).

Registering the command imports nothing heavy: the data layer, numpy and OpenCV are
imported in the command's body.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Optional

import typer

from ..errors import CmrError

PREVIEW_TILES = 16
"""Images drawn on the ``--preview`` contact sheet (spread evenly over the file)."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except OSError:
        return False


def masks(
    annotations: Path = typer.Argument(..., help="CUB-layout annotation file (.mat, struct array 'images')."),
    images: Path = typer.Option(..., "--images", help="Folder the images' rel_path is relative to."),
    output: Path = typer.Option(..., "-o", "--output",
                                help="Annotation file to write: a copy of the input with the masks filled in "
                                     "(.mat; not the input itself)."),
    preview: Optional[Path] = typer.Option(None, "--preview",
                                           help=f"Also draw {PREVIEW_TILES} of the images with their masks "
                                                "(red tint, yellow outline), boxes and keypoints to this picture "
                                                "(.png, .jpg, .webp), to look at."),
    overwrite_masks: bool = typer.Option(False, "--overwrite-masks",
                                         help="Also replace the masks the file already has (by default an image "
                                              "with a mask keeps it)."),
    skip_bad: bool = typer.Option(False, "--skip-bad",
                                  help="Keep going past bad images (box outside the image or too small, image "
                                       "missing or unreadable): they are listed and written without a new mask, "
                                       "which `cmr check` reports."),
    workers: int = typer.Option(min(4, os.cpu_count() or 1), "--workers", min=1,
                                help="Threads to segment on (the masks do not depend on it)."),
):
    """Make the masks `cmr train` needs from each image's box and keypoints, with GrabCut.

    Outside the box is background, the box probable foreground, small discs at the visible keypoints (and lines along a bird's head and body) certain foreground. Writes a copy of the annotation file with the masks filled in; look at --preview before training on them.
    """
    from ..data.masks import contact_sheet, make_masks_for_file, preview_indices
    from ..data.annotations import write_annotations
    from ..ui import console, err_console, progress, styled

    if annotations.is_dir():
        raise CmrError(f"is a folder, not an annotation file: give the file, e.g. {annotations / 'train.mat'}",
                       annotations)
    if not annotations.is_file():
        raise CmrError("no such annotation file", annotations)
    if output.suffix.lower() != ".mat":
        raise CmrError(f"-o: the output is an annotation file, a MATLAB .mat file, not "
                       f"{output.suffix or 'a name without an extension'}: give -o NAME.mat", output)
    if output.is_dir():
        raise CmrError("-o names a folder; give a .mat file", output)
    if _same_file(annotations, output):
        raise CmrError("-o names the input file; give another name (the input is never overwritten)", output)
    if not images.is_dir():
        raise CmrError("no such images folder (--images)", images)
    if preview is not None:
        from ..export.images import check_image_path

        check_image_path(preview, "--preview")
        if _same_file(preview, output) or _same_file(preview, annotations):
            raise CmrError("--preview names the same file as -o or the input", preview)

    from ..data.annotations import read_images_array

    n = len(read_images_array(annotations))
    tiles = preview_indices(n, PREVIEW_TILES) if preview is not None else ()
    t0 = time.perf_counter()
    if err_console.is_terminal:
        with progress() as bar:
            task = bar.add_task("masks", total=n, info="")
            res = make_masks_for_file(annotations, images, overwrite=overwrite_masks, skip_bad=skip_bad,
                                      tile_indices=tiles, num_threads=workers,
                                      progress=lambda k: bar.advance(task, k))
    else:
        res = make_masks_for_file(annotations, images, overwrite=overwrite_masks, skip_bad=skip_bad,
                                  tile_indices=tiles, num_threads=workers)
    secs = time.perf_counter() - t0
    for b in res.bad:
        console.print(styled(("bad", "yellow"), f" {b.message}"), soft_wrap=True)
    sheet = None
    if preview is not None and res.tiles:
        sheet = contact_sheet([res.tiles[i] for i in sorted(res.tiles)], columns=4)
    write_annotations(output, res.records)
    med = res.median_box_fraction
    parts = [f"{n} images", f"{len(res.made)} masks made"]
    if res.kept:
        parts.append(f"{len(res.kept)} kept")
    if res.bad:
        parts.append(f"{len(res.bad)} bad, skipped")
    if res.fallback:
        parts.append(f"{len(res.fallback)} GrabCut found nothing in (box ellipse instead)")
    line = ", ".join(parts) + f" in {secs:.0f} s; median mask area / box area "
    line += f"{med:.2f}" if med == med else "-"
    console.print(line, highlight=False, soft_wrap=True)
    console.print(f"wrote {output}", highlight=False, soft_wrap=True)
    if sheet is not None:
        from ..export.images import save_image

        save_image(sheet, preview, "--preview", "masks preview")
        console.print(f"wrote {preview}", highlight=False, soft_wrap=True)
    return 0


def register(app: typer.Typer) -> None:
    app.command("masks")(masks)
