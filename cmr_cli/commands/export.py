"""``cmr export``: meshes from a checkpoint (learned mean shape, learned shape space) or
from a saved prediction.

- ``cmr export CKPT --mean-shape -o mean.glb`` -- the learned mean shape with its keypoints
  as named nodes (GLB; ``--markers`` adds small marker meshes), or ``.obj`` / ``.ply``.
- ``cmr export CKPT --shape-space DIR -o OUTDIR`` -- the paper's Fig. 6
  (:mod:`cmr_cli.export.shape_space`): the model's deformations over a collection's
  images (a ``cmr synth``-style folder, its ``--split``, or an annotation file), their
  PCA (:func:`cmr_cli.export.shapes.shape_pca`), and meshes
  along the first ``--modes`` at ``--steps`` multiples of the standard deviation from
  ``-range`` to ``+range``: ``OUTDIR/centre.glb``, ``OUTDIR/mode1_-2.0sd.glb``, ...,
  ``OUTDIR/shape_space.png`` (a grid of renders), ``shape_space.json`` (the figures and
  files) and ``shape_space.npz`` (centre, modes, sigma).
- ``cmr export PRED.npz -o OUT.glb|.obj|.ply`` -- a prediction saved by ``cmr predict``
  (:func:`cmr_cli.predict.result.prediction_mesh`: xatlas atlas, baked texture), by
  default the mesh ``cmr predict -o OUT`` writes (no keypoint markers; the atlas side
  :func:`cmr_cli.export.atlas.auto_atlas_size` picks for the model); a ``cmr predict
  --json`` file works too when the mesh it names is such an ``.npz`` (the JSON alone holds
  no mesh): a relative name is looked up from the JSON's folder first, and the ``.npz``
  must be the prediction the JSON describes (same source and camera).

This module parses the options, loads the model and the collection (with the training
code's loaders) and shows progress and results; the work is :mod:`cmr_cli.export`'s.
Every file is written atomically; the output extension, the checkpoint, the collection's
category and the ``--shape-space`` numbers are checked before any work is done. An OBJ's
implied ``.mtl`` / ``.png`` never replace the input or the prediction's source image, nor
(without ``--force``) any existing file that no earlier export of the same name wrote.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..errors import CmrError


def _mesh_kw(path: Path, markers: bool) -> dict:
    return {"markers": markers} if path.suffix.lower() == ".glb" else {}


def _load_net(checkpoint: Path, device: str):
    from ..model.load import load_model
    from ..utils import resolve_device

    dev = resolve_device(device)
    net, ck = load_model(checkpoint, dev)
    names = ck.category.get("keypoints") if isinstance(ck.category, dict) else None
    return net, ck, dev, names


def _export_mean_shape(checkpoint: Path, output: Path, device: str, markers: bool, frame: str,
                       force: bool = False) -> None:
    from ..export import export_mesh
    from ..export.shapes import mean_shape_mesh, model_mean_shape
    from ..export.writers import check_outputs
    from ..ui import console

    check_outputs(output, [(checkpoint, "the checkpoint")], textured=False, force=force)
    net, ck, _, names = _load_net(checkpoint, device)
    ms = model_mean_shape(net, names, ck.category.get("name", ""))
    written = export_mesh(mean_shape_mesh(ms), output, frame=frame, **_mesh_kw(output, markers))
    console.print(f"mean shape of {checkpoint.name} ({ms.category or 'unknown category'}): {len(ms.verts)} vertices, "
                  f"{len(ms.faces)} faces, {len(ms.keypoints)} keypoints", highlight=False)
    for p in written:
        console.print(f"wrote {p}", highlight=False)


def _collection_dataset(path: Path, split: str, images: Optional[Path], ck, checkpoint: Path):
    from ..data.dataset import CropDataset
    from ..train.files import resolve_files
    from ..train.data import load_training_data

    if path.is_dir():
        files = resolve_files(path, split, None, images, None, None, None, False, False)
    elif path.is_file():
        files = resolve_files(None, split, path, images, None, None, None, False, False)
    else:
        raise CmrError("no such collection folder or annotation file", path)
    data = load_training_data(files, need_sfm=False, with_masks=False, require_camera=False)
    want = ck.category.get("keypoints")
    if want is not None and list(data.spec.keypoints) != list(want):
        raise CmrError(f"the collection's category ({data.spec.name}, {data.spec.num_keypoints} keypoints) is not the "
                       f"model's ({ck.category.get('name')}, {len(want)} keypoints) in {checkpoint}", files.annotations)
    opts = ck.options.get("train", {}) if isinstance(ck.options, dict) else {}
    ds = CropDataset(data.records, files.images, data.spec, indices=data.indices,
                     crop_size=int(ck.model_config["image_size"]), train=False,
                     padding=float(opts.get("padding", 0.05)), cache=False, require_masks=False,
                     annotation_path=files.annotations)
    return ds, files


#: ``--grid-size``'s largest value, repeated from :mod:`cmr_cli.export.shape_space` so that
#: registering the command imports nothing heavy (a test keeps the two the same).
MAX_GRID_SIZE = 2048


def _export_shape_space(checkpoint: Path, collection: Path, outdir: Path, split: str, images: Optional[Path],
                        settings, device: str, force: bool = False) -> None:
    from ..export.shape_space import ShapeSpaceSource, export_shape_space, plan_shape_space
    from ..export.shapes import predict_deformations
    from ..ui import console, progress

    plan_shape_space(outdir, settings, [(checkpoint, "the checkpoint"), (collection, "the collection")], force)
    net, ck, dev, names = _load_net(checkpoint, device)
    ds, files = _collection_dataset(collection, split, images, ck, checkpoint)
    n = settings.num_images(len(ds), files.annotations)
    with progress() as bar:
        task = bar.add_task("predicting deformations", total=n, info="")
        deltas = predict_deformations(net, ds, dev, settings.batch_size, n, lambda k: bar.advance(task, k))
    source = ShapeSpaceSource(checkpoint, files.annotations, ck.category.get("name"), names)
    res = export_shape_space(net, deltas, outdir, settings, source, dev)
    from rich.table import Table

    space = res.space
    t = Table(title=f"shape space: {n} images, {len(space.mean_verts)} vertices", title_justify="left")
    t.add_column("mode", justify="right")
    t.add_column("sd (RMS per vertex)", justify="right")
    t.add_column("variance", justify="right")
    V = len(space.mean_verts)
    for m in range(settings.modes):
        t.add_row(str(m + 1), f"{float(space.sigma[m]) / np.sqrt(V):.4f}", f"{100 * float(space.explained[m]):.1f}%")
    console.print(t)
    console.print(f"wrote {len(res.meshes)} mesh files, {res.png.name}, {res.json.name} and {res.npz.name} to "
                  f"{outdir}; look at {res.png}", highlight=False)


def _export_prediction(source: Path, output: Path, atlas_size: int, texture: bool, markers: bool, frame: str,
                       force: bool = False) -> None:
    from ..export import export_mesh
    from ..export.atlas import auto_atlas_size, check_atlas_size
    from ..export.writers import check_outputs
    from ..predict.result import prediction_mesh
    from ..predict.source import load_prediction_source, source_images
    from ..ui import console

    check_outputs(output, [(source, "the input")], textured=texture, force=True)  # the rest once it is loaded
    check_atlas_size(atlas_size, " (0: as cmr predict picks it)")
    src = load_prediction_source(source)
    npz, pred = src.npz, src.prediction
    check_outputs(output, [(source, "the input"), (npz, "the prediction file")]
                  + [(p, "the image the prediction came from") for p in source_images(src)],
                  textured=texture, force=force)
    if texture and atlas_size == 0:  # the side cmr predict picks for the model that made it (its UV width)
        atlas_size = auto_atlas_size(np.shape(pred.uv_image)[2])
    tm = prediction_mesh(pred, atlas_size, "predicted" if texture else "none")
    written = export_mesh(tm, output, frame=frame, **_mesh_kw(output, markers))
    console.print(f"{pred.source or npz.name}: {pred.num_verts} vertices, {len(pred.faces)} faces"
                  + (f", {atlas_size} px texture" if texture else ", untextured"), highlight=False)
    for p in written:
        console.print(f"wrote {p}", highlight=False)


def export(
    source: Path = typer.Argument(..., metavar="CHECKPOINT|PRED.npz",
                                  help="A checkpoint written by `cmr train`, or a prediction saved by `cmr predict` "
                                       "(its .npz, or the --json file that names it)."),
    output: Path = typer.Option(..., "-o", "--output",
                                help="Mesh file (.glb, .obj, .ply); with --shape-space an output folder."),
    mean_shape: bool = typer.Option(False, "--mean-shape", help="Export the checkpoint's learned mean shape."),
    shape_space: Optional[Path] = typer.Option(None, "--shape-space", metavar="DIR|ANNOTATIONS.mat",
                                               help="Export the learned shape space over this collection's images "
                                                    "(PCA of the predicted deformations)."),
    split: str = typer.Option("train", "--split", help="Split of the collection folder (the paper: training set)."),
    images: Optional[Path] = typer.Option(None, "--images",
                                          help="Images folder (default: images/ beside the annotations)."),
    modes: int = typer.Option(3, "--modes", help="Principal modes to export."),
    steps: int = typer.Option(5, "--steps", help="Meshes per mode, from -range to +range standard deviations."),
    extent: float = typer.Option(2.0, "--range", help="Largest multiple of the standard deviation along a mode."),
    fmt: str = typer.Option("glb", "--format", help="Shape-space mesh format: glb, obj or ply."),
    markers: Optional[bool] = typer.Option(None, "--markers/--no-markers",
                                           help="GLB: small marker meshes at the keypoint nodes (default: on for "
                                                "--mean-shape and --shape-space; off for a prediction, as cmr "
                                                "predict writes it)."),
    atlas_size: int = typer.Option(0, "--atlas-size", help="Prediction export: texture atlas side in pixels (0: as "
                                                           "cmr predict picks it, 4 x the model's UV width, "
                                                           "256..1024)."),
    texture: bool = typer.Option(True, "--texture/--no-texture", help="Prediction export: bake the texture."),
    frame: str = typer.Option("gltf", "--frame", help="gltf (+Y up, head towards +Z) or canonical (the model's "
                                                      "frame, untransformed)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    batch_size: int = typer.Option(16, "--batch-size", help="Images per forward pass (--shape-space)."),
    max_images: Optional[int] = typer.Option(None, "--max-images", help="Use only the first N images (--shape-space)."),
    grid_size: int = typer.Option(160, "--grid-size",
                                  help=f"Pixels per render in shape_space.png (1..{MAX_GRID_SIZE})."),
    force: bool = typer.Option(False, "--force", help="Replace an existing .mtl / .png beside an OBJ output that no "
                                                      "earlier export of that name wrote (never the input or the "
                                                      "prediction's source image)."),
):
    """Meshes from a checkpoint (learned mean shape, learned shape space) or from a saved prediction.

    Examples: `cmr export run/latest.pt --mean-shape -o mean.glb`; `cmr export run/latest.pt --shape-space birds/ -o shapes/`; `cmr export bird.npz -o bird.obj`. GLB files are +Y up with the head towards +Z (--frame canonical keeps the model's frame).
    """
    if frame not in ("gltf", "canonical"):
        raise CmrError(f"unknown --frame {frame!r}: use gltf or canonical")
    if not source.exists():
        raise CmrError("no such file; expected a checkpoint written by `cmr train` or a prediction saved by "
                       "`cmr predict` (.npz, or its --json file)", source)
    is_prediction = source.suffix.lower() in (".npz", ".json") and not source.is_dir()
    if not is_prediction:
        from ..model.load import checkpoint_file, not_a_checkpoint

        what = None if source.is_dir() else not_a_checkpoint(source)
        if what is not None and what.startswith("an image"):
            raise CmrError(f"is {what}, not a checkpoint or a saved prediction: cmr export reads a checkpoint "
                           f"(--mean-shape, --shape-space) or a prediction .npz; for a mesh from a photo run "
                           f"`cmr predict {source} -o {output}`", source)
        source = checkpoint_file(source)  # a run folder gives its latest.pt; says what any other file is
    if is_prediction:
        if mean_shape or shape_space is not None:
            raise CmrError("--mean-shape and --shape-space export from a checkpoint, not from a prediction file",
                           source)
        _export_prediction(source, output, atlas_size, texture, bool(markers), frame, force)
        return 0
    if mean_shape and shape_space is not None:
        raise CmrError("give one of --mean-shape (one file) and --shape-space (a folder), not both")
    markers = True if markers is None else markers
    if mean_shape:
        _export_mean_shape(source, output, device, markers, frame, force)
    elif shape_space is not None:
        from ..export.shape_space import ShapeSpaceSettings

        settings = ShapeSpaceSettings(modes=modes, steps=steps, extent=extent, fmt=fmt, batch_size=batch_size,
                                      max_images=max_images, markers=markers, frame=frame, grid_size=grid_size)
        _export_shape_space(source, shape_space, output, split, images, settings, device, force)
    else:
        raise CmrError("say what to export from the checkpoint: --mean-shape, or --shape-space DIR", source)
    return 0


def register(app: typer.Typer) -> None:
    app.command("export")(export)
