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
    preview: Optional[Path] = typer.Option(None, "--preview", help="PNG: A, B and the result."),
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint for both images (default: $CMR_MODEL, "
                                                               "else models/synth-birds-cpu.pt)."),
    model_b: Optional[Path] = typer.Option(None, "--model-b", help="Another checkpoint for B (same category "
                                                                   "and mesh)."),
    category: Optional[str] = typer.Option(None, "--category", help="Refuse a checkpoint of any other category "
                                                                    "(a built-in spec key such as cub, or the "
                                                                    "category's name, e.g. bird)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    atlas_size: int = typer.Option(0, "--atlas-size", help="Side of the baked texture atlas, pixels (0: "
                                                             "4 x the model's UV width, 256..1024)."),
    preview_size: int = typer.Option(256, "--preview-size", help="Panel size of the preview, 32..2048 pixels."),
):
    """Put A's predicted texture on B's predicted shape, seen from B's predicted camera."""
    from .. import ui
    from ..predict.run import OUTPUT_FORMATS, check_not_inputs, check_sizes, output_files_for, write_prediction

    # Every argument is checked here, before a model is loaded or a file written.
    check_sizes(atlas_size, preview_size)
    stem = f"{image_a.stem}_on_{image_b.stem}"
    if output is None:
        output = Path.cwd() / f"{stem}.glb"
        if preview is None:
            preview = Path.cwd() / f"{stem}.png"
    if output.suffix.lower() not in OUTPUT_FORMATS:
        raise CmrError(f"unknown output format {output.suffix or '(no extension)'!r}: use "
                       + ", ".join(OUTPUT_FORMATS), output)
    if preview is not None and preview.is_dir():
        raise CmrError("--preview names a folder; give a .png file", preview)
    for p in output_files_for(output):  # the mesh, and an OBJ's .mtl / .png
        if p.is_dir():
            raise CmrError("an output file would replace this folder; give -o another name", p)
    outs = output_files_for(output) + ([preview] if preview else [])
    if len({str(p.resolve()) for p in outs}) < len(outs):
        raise CmrError("the preview would overwrite the mesh's own files (an OBJ writes <stem>.png): give "
                       "--preview another name", preview)
    check_not_inputs(outs, [image_a, image_b] + [m for m in (model, model_b) if m])

    from ..predict.predictor import Predictor
    from ..predict.transfer import check_compatible, transfer_texture

    pa = Predictor.load(model, device)
    pb = pa if model_b is None else Predictor.load(model_b, device)
    check_compatible(pa, pb, category)
    atlas_size = atlas_size or pb.auto_atlas_size
    r = transfer_texture(pa, pb, image_a, image_b, view_size=preview_size if preview else None)
    panel = None
    if preview is not None:  # rendered before any file is written
        from ..predict.views import save_png, transfer_preview

        panel = transfer_preview(r.view_a, r.view_b, r.result, pb.device)
    written = write_prediction(r.result, output, atlas_size)
    if panel is not None:
        save_png(panel, preview)
        written.append(preview)
    for p in written:
        ui.console.print(f"wrote {p}")
    return 0


def register(app: typer.Typer) -> None:
    app.command("texture-transfer")(texture_transfer)
