"""``cmr texture-transfer A B``: B's predicted shape and camera with A's predicted texture
(the paper's Fig. 8). See :func:`cmr_cli.predict.transfer.transfer_texture`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import CmrError


def texture_transfer(
    image_a: Path = typer.Argument(..., metavar="A", help="The image whose texture is taken."),
    image_b: Path = typer.Argument(..., metavar="B", help="The image whose shape and camera are kept."),
    output: Optional[Path] = typer.Option(None, "-o", "--output",
                                          help="Output mesh (.glb, .obj, .ply or .npz; default <a>_on_<b>.glb "
                                               "in the current folder, with a preview <a>_on_<b>.png)."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Picture (.png, .jpg, .webp): A, B and the "
                                                                   "result."),
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint for both images (default: $CMR_MODEL, "
                                                               "else models/cub-photos-cpu.pt)."),
    model_b: Optional[Path] = typer.Option(None, "--model-b", help="Another checkpoint for B (same category "
                                                                   "and mesh)."),
    category: Optional[str] = typer.Option(None, "--category", help="Refuse a checkpoint of any other category "
                                                                    "(a built-in spec key such as cub, or the "
                                                                    "category's name, e.g. bird)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    atlas_size: int = typer.Option(0, "--atlas-size", help="Side of the baked texture atlas, pixels (0: "
                                                             "4 x the model's UV width, 256..1024)."),
    preview_size: int = typer.Option(256, "--preview-size", help="Panel size of the preview, 32..2048 pixels."),
    force: bool = typer.Option(False, "--force", help="Replace existing files that cmr did not write: an OBJ's "
                                                      ".mtl / .png, the default-named preview (never A or B)."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Fit each prediction to its image first (as "
                                                                   "cmr predict --refine)."),
    refine_steps: int = typer.Option(40, "--refine-steps", help="Optimiser steps of --refine."),
):
    """Put A's predicted texture on B's predicted shape, seen from B's predicted camera."""
    from .. import ui
    from ..export.images import check_image_path, written_by_cmr
    from ..export.writers import foreign_companions
    from ..predict.run import (OUTPUT_FORMATS, check_not_inputs, check_sizes, output_files_for, report_messages,
                               write_prediction)

    # Every argument is checked here, before a model is loaded or a file written.
    check_sizes(atlas_size, preview_size)
    settings = None
    if refine:
        from ..predict.refine import RefineSettings

        settings = RefineSettings(steps=refine_steps).validate()
    stem = f"{image_a.stem}_on_{image_b.stem}"
    default_preview = False
    if output is None:
        output = Path.cwd() / f"{stem}.glb"
        if preview is None:
            preview, default_preview = Path.cwd() / f"{stem}.png", True
    if output.suffix.lower() not in OUTPUT_FORMATS:
        raise CmrError(f"unknown output format {output.suffix or '(no extension)'!r}: use "
                       + ", ".join(OUTPUT_FORMATS), output)
    if preview is not None:
        check_image_path(preview, "--preview")
    for p in output_files_for(output):  # the mesh, and an OBJ's .mtl / .png
        if p.is_dir():
            raise CmrError("an output file would replace this folder; give -o another name", p)
    outs = output_files_for(output) + ([preview] if preview else [])
    if len({str(p.resolve()) for p in outs}) < len(outs):
        raise CmrError("the preview would overwrite the mesh's own files (an OBJ writes <stem>.png): give "
                       "--preview another name", preview)
    check_not_inputs(outs, [image_a, image_b] + [m for m in (model, model_b) if m])  # even with --force
    if not force:  # files the user did not name: an OBJ's .mtl / .png, the default preview
        implied = foreign_companions(output) if output.suffix.lower() == ".obj" else []
        if default_preview and preview.exists() and not written_by_cmr(preview):
            implied.append(preview)
        for p in implied:
            raise CmrError(f"writing {output.name} would replace {p.name}, which cmr did not write; choose another "
                           "-o / --preview name, move that file, or give --force", p)

    from ..predict.predictor import Predictor
    from ..predict.transfer import check_compatible, transfer_texture

    pa = Predictor.load(model, device)
    pb = pa if model_b is None else Predictor.load(model_b, device)
    check_compatible(pa, pb, category)
    atlas_size = atlas_size or pb.auto_atlas_size
    pa.mirror_scores = pb.mirror_scores = refine  # with the fit, the anchor from the mirrored scores (as cmr predict)
    r = transfer_texture(pa, pb, image_a, image_b, view_size=preview_size if preview else None, refine=settings)
    panel = None
    report_messages(r.messages)
    if preview is not None:  # rendered before any file is written
        from ..predict.views import transfer_preview

        panel = transfer_preview(r.view_a, r.view_b, r.result, pb.device)
    written = write_prediction(r.result, output, atlas_size)
    if panel is not None:
        from ..export.images import save_image

        save_image(panel, preview, "--preview", "texture-transfer preview")
        written.append(preview)
    for p in written:
        ui.console.print(f"wrote {p}")
    return 0


def register(app: typer.Typer) -> None:
    app.command("texture-transfer")(texture_transfer)
