"""``cmr predict``: images in, textured meshes (and cameras, keypoints, previews) out.

See :mod:`cmr_cli.predict`. One image: ``-o`` is the output file (``.glb``, ``.obj``,
``.ply`` or ``.npz``). Several images or a folder: ``-o`` is a folder (created) holding
``<stem>.<format>`` per image, and ``--preview`` / ``--json`` / ``--turntable`` name folders
too (``<stem>.png`` / ``.json`` / ``.gif``). With one image, a ``-o`` without an extension is
refused (it is not taken for a folder unless it is one or ends with ``/``); ``--preview``
and ``--turntable`` write the format their extension names (``.png`` / ``.jpg`` /
``.webp``; ``.gif`` / ``.webp``) or are refused. Pictures cmr wrote (they carry a marker,
:mod:`cmr_cli.export.images`) are left out of a folder input, and may be replaced by an
OBJ's texture of the same name. Images that cannot be read are skipped, listed
at the end, and make the exit status 1; the others are written.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ..errors import CmrError

TEXTURE_MODE_HELP = ("predicted: the model's texture flow; sampled: the paper's appendix baseline (visible "
                     "pixels painted onto the mesh, mirrored, holes magenta).")


def _targets(flag: Optional[Path], stem: str, ext: str, many: bool) -> Optional[Path]:
    """The file for one image of ``--preview`` / ``--turntable`` / ``--json`` (a folder with several images)."""
    if flag is None:
        return None
    return flag / f"{stem}{ext}" if many else flag


def predict(
    images: List[Path] = typer.Argument(..., metavar="IMAGE...", help="Image files or folders of images."),
    # A str, not a Path: a trailing "/" says "a folder", which Path drops (typer 0.28 made a
    # Path of a custom parser's result too).
    output: str = typer.Option(..., "-o", "--output", metavar="PATH",
                               help="Output file (.glb, .obj with .mtl and .png, .ply, or .npz: the prediction); "
                                    "with several images, a folder (with one, end it with / for a folder)."),
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint, or a run folder (its latest.pt) "
                                                               "(default: $CMR_MODEL, else "
                                                               "models/cub-photos-cpu.pt)."),
    bbox: Optional[str] = typer.Option(None, "--bbox", help="x1,y1,x2,y2: the object's box, 0-indexed inclusive "
                                                            "pixels (one image only)."),
    mask: Optional[Path] = typer.Option(None, "--mask", help="The object's mask, the size of the image (one image "
                                                             "only): its box is used."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Picture (.png, .jpg, .webp): input, shape and "
                                                                   "texture from the predicted camera, three novel "
                                                                   "views."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="JSON: camera, 2D and 3D keypoints, file paths."),
    turntable: Optional[Path] = typer.Option(None, "--turntable", help="Animation (.gif, .webp; .mp4 where an "
                                                                       "H.264 encoder is installed): a 360-degree "
                                                                       "turntable."),
    texture_mode: str = typer.Option("predicted", "--texture-mode", help=TEXTURE_MODE_HELP),
    output_format: str = typer.Option("glb", "--format", help="With several images: glb | obj | ply | npz."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    batch_size: int = typer.Option(16, "--batch-size", help="Images per network batch."),
    atlas_size: int = typer.Option(0, "--atlas-size", help="Side of the baked texture atlas, pixels (0: "
                                                             "4 x the model's UV width, 256..1024)."),
    markers: bool = typer.Option(False, "--markers", help="GLB: show the keypoints as small red markers."),
    preview_size: int = typer.Option(256, "--preview-size", help="Panel size of --preview and --turntable."),
    force: bool = typer.Option(False, "--force", help="Replace an existing .mtl / .png beside an OBJ output that cmr "
                                                      "did not write (never an input)."),
    refine: bool = typer.Option(True, "--refine/--no-refine",
                                help="Fit the mesh and camera to the photo (about a second an image on a CPU): "
                                     "a few dozen steps on the silhouette of a target mask (--mask, else GrabCut "
                                     "from the box, as cmr masks makes them), with the training priors; the "
                                     "texture is taken again after. --no-refine: the network's one pass."),
    refine_steps: int = typer.Option(40, "--refine-steps", help="Optimiser steps of --refine (more: a closer "
                                                                "fit, slower)."),
    keypoints: Optional[Path] = typer.Option(None, "--keypoints", help="With --refine (one image): a JSON "
                                                                       "object of named 2D keypoints in the "
                                                                       "image's 0-indexed pixels (a name such "
                                                                       "as beak with its x and y); they also pick "
                                                                       "the camera's hypothesis."),
    mirror_scores: Optional[bool] = typer.Option(None, "--mirror-scores/--no-mirror-scores",
                                                 help="Choose the camera's anchor by the scores of the image "
                                                      "and its mirror averaged (one more encoder pass; "
                                                      "anchors camera head only; default: with --refine)."),
):
    """Predict a textured 3D mesh and a camera for each image.

    Without --bbox or --mask the whole image is the object's box (padded white to a square), as in the release's demo. By default the prediction is then fitted to the photo (--refine; --no-refine for the network's one pass). The mesh gets an xatlas UV atlas with the predicted texture baked into it; glTF is +Y up with the object's head towards +Z. With several images (or a folder) -o, --preview, --json and --turntable are folders; images that cannot be read are skipped and listed at the end, and the exit status is then 1.
    """
    import os

    from .. import ui
    from ..export.images import check_animation_path, check_image_path
    from ..predict.preprocess import parse_bbox
    from ..predict.run import OUTPUT_FORMATS, check_sizes, collect_images, single_output, unique_stems

    if texture_mode not in ("predicted", "sampled"):
        raise CmrError(f"--texture-mode must be predicted or sampled, got {texture_mode!r}")
    if batch_size < 1:
        raise CmrError(f"--batch-size must be at least 1, got {batch_size}")
    check_sizes(atlas_size, preview_size)
    folder = output.endswith(("/", os.sep))  # -o out/: a folder, also with one image
    output = Path(output)
    files, skipped = collect_images(images)
    many = len(files) > 1 or any(Path(p).is_dir() for p in images)
    box = parse_bbox(bbox) if bbox is not None else None
    if many and (box is not None or mask is not None or keypoints is not None):
        raise CmrError("--bbox, --mask and --keypoints describe one image; give a single image with them")
    if box is not None and mask is not None and not refine:
        raise CmrError("give --bbox or --mask, not both (with --refine, --bbox cuts the crop and --mask is the "
                       "target)")
    if keypoints is not None and not refine:
        raise CmrError("--keypoints is for --refine: drop --no-refine")
    settings = None
    if refine:
        from ..predict.refine import RefineSettings

        settings = RefineSettings(steps=refine_steps).validate()
    fmt = "." + output_format.lower().lstrip(".")
    if fmt not in OUTPUT_FORMATS:
        raise CmrError(f"--format must be one of {', '.join(f[1:] for f in OUTPUT_FORMATS)}, got {output_format!r}")
    if not many:
        many_out = [single_output(output, unique_stems(files)[0], fmt, folder)]
    else:
        if output.is_file() or (not output.exists() and output.suffix.lower() in OUTPUT_FORMATS):
            raise CmrError(f"with several images ({len(files)}) -o must be a folder; --format picks the files' "
                           "format", output)
        many_out = [output / f"{s}{fmt}" for s in unique_stems(files)]
    if not many:
        if preview is not None:
            check_image_path(preview, "--preview")  # the format its extension names, or a refusal
        if turntable is not None:
            check_animation_path(turntable, "--turntable")
    for flag, name, exts in ((preview, "--preview", (".png", ".jpg", ".jpeg", ".webp")),
                             (turntable, "--turntable", (".gif", ".webp", ".mp4")), (json_out, "--json", (".json",))):
        if flag is not None and not many and flag.is_dir():
            raise CmrError(f"{name} names a folder; give a {exts[0]} file", flag)
        if flag is not None and many and flag.exists() and not flag.is_dir():
            raise CmrError(f"with several images {name} must be a folder, and this is a file", flag)
        if flag is not None and many and not flag.exists() and flag.suffix.lower() in exts:
            raise CmrError(f"with several images {name} names a folder (of <stem>{exts[0]} files), not a "
                           f"{flag.suffix} file", flag)

    from ..predict.batch import PredictJob, run_predictions
    from ..predict.predictor import Predictor
    from ..predict.run import check_not_inputs, output_files_for, report_messages

    stems = unique_stems(files)
    jobs = [PredictJob(f, o, _targets(preview, s, ".png", many), _targets(turntable, s, ".gif", many),
                       _targets(json_out, s, ".json", many)) for f, s, o in zip(files, stems, many_out)]
    inputs = list(files) + ([mask] if mask else []) + ([model] if model else []) + ([keypoints] if keypoints else [])
    seen: dict = {}
    all_outs = []
    for job in jobs:
        outs = output_files_for(job.output) + [p for p in (job.preview, job.turntable, job.json) if p is not None]
        for p in outs:
            key = str(p.resolve())
            if key in seen:
                raise CmrError(f"two outputs would be the same file (for {seen[key]} and {job.image.name}): give "
                               "--preview / --json / --turntable other names or folders", p)
            seen[key] = job.image.name
        all_outs.extend(outs)
    check_not_inputs(all_outs, inputs)  # once: linear in the number of images
    from ..export.writers import foreign_companions

    for job in jobs if not force else ():
        o = job.output
        foreign = foreign_companions(o) if o.suffix.lower() == ".obj" else []
        if foreign:
            raise CmrError(f"writing {o.name} would replace {foreign[0].name}, which cmr did not write; "
                           "choose another output name, move that file, or give --force", foreign[0])
    if skipped:
        names = ", ".join(p.name for p in skipped[:3]) + (f" and {len(skipped) - 3} more" if len(skipped) > 3 else "")
        ui.err_console.print(ui.styled(("note:", "bold"), f" left out {len(skipped)} picture(s) cmr wrote "
                                                         f"(previews, textures): {names}"), soft_wrap=True)

    if keypoints is not None and not keypoints.is_file():
        raise CmrError("no such keypoints file" if not keypoints.is_dir() else "--keypoints names a folder",
                       keypoints)
    pr = Predictor.load(model, device)
    pr.mirror_scores = refine if mirror_scores is None else mirror_scores
    atlas_size = atlas_size or pr.auto_atlas_size
    res = run_predictions(pr, jobs, box=box, mask=mask, texture_mode=texture_mode, batch_size=batch_size,
                          atlas_size=atlas_size, markers=markers, preview_size=preview_size, show_progress=many,
                          stop_on_error=not many, refine=settings, keypoints=keypoints)
    report_messages(res.messages)
    if not many:
        for p in res.written:
            ui.console.print(f"wrote {p}")
    else:
        ui.console.print(ui.styled((f"{res.done} of {len(files)} images", "bold"),
                                   f" predicted with {pr.path.name} into {output}"
                                   + (f" ({res.seconds:.1f} s, {res.done / max(res.seconds, 1e-9):.1f} images/s)"
                                      if res.done else "")))
    if res.failed:
        ui.err_console.print(ui.styled((f"{len(res.failed)} image(s) failed", "bold red"),
                                       " and were skipped:"))
        for path, msg in res.failed:
            ui.err_console.print(f"  {msg}", soft_wrap=True)
        return 1
    return 0


def register(app: typer.Typer) -> None:
    app.command("predict")(predict)
