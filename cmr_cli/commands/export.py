"""``cmr export``: meshes from a checkpoint (learned mean shape, learned shape space) or
from a saved prediction.

- ``cmr export CKPT --mean-shape -o mean.glb`` -- the learned mean shape with its keypoints
  as named nodes (GLB; ``--markers`` adds small marker meshes), or ``.obj`` / ``.ply``.
- ``cmr export CKPT --shape-space DIR -o OUTDIR`` -- the paper's Fig. 6: the model's
  deformations over a collection's images (a ``cmr synth``-style folder, its ``--split``,
  or an annotation file), their PCA (:func:`cmr_cli.export.shapes.shape_pca`), and meshes
  along the first ``--modes`` at ``--steps`` multiples of the standard deviation from
  ``-range`` to ``+range``: ``OUTDIR/centre.glb``, ``OUTDIR/mode1_-2.0sd.glb``, ...,
  ``OUTDIR/shape_space.png`` (a grid of renders), ``shape_space.json`` (the figures and
  files) and ``shape_space.npz`` (centre, modes, sigma).
- ``cmr export PRED.npz -o OUT.glb|.obj|.ply`` -- a prediction saved by ``cmr predict``
  (:func:`cmr_cli.predict.result.prediction_mesh`: xatlas atlas, baked texture); a
  ``cmr predict --json`` file works too when the mesh it names is such an ``.npz`` (the
  JSON alone holds no mesh).

Every file is written atomically; the output extension, the checkpoint and the
collection's category are checked before any work is done.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..errors import CmrError


def _mesh_kw(path: Path, markers: bool) -> dict:
    return {"markers": markers} if path.suffix.lower() == ".glb" else {}


def _check_outputs(output: Path, source: Path, textured: bool) -> list[Path]:
    from ..export import output_files

    files = output_files(output, textured)  # raises on an unknown extension
    src = source.resolve()
    for p in files:
        if p.resolve() == src:
            raise CmrError("the output would overwrite the input", p)
    return files


def _load_net(checkpoint: Path, device: str):
    from ..train.evaluation import load_model
    from ..utils import resolve_device

    dev = resolve_device(device)
    net, ck = load_model(checkpoint, dev)
    names = ck.category.get("keypoints") if isinstance(ck.category, dict) else None
    return net, ck, dev, names


def _export_mean_shape(checkpoint: Path, output: Path, device: str, markers: bool, frame: str) -> None:
    from ..export import export_mesh
    from ..export.shapes import mean_shape_mesh, model_mean_shape
    from ..ui import console

    _check_outputs(output, checkpoint, textured=False)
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
    from ..train.loop import load_training_data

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


def _step_name(mode: int, k: float, ext: str) -> str:
    """``mode1_-2.0sd.glb``: mode ``mode + 1`` (1-based) at ``k`` standard deviations."""
    return f"mode{mode + 1}_{k:+.1f}sd{ext}"


def _export_shape_space(checkpoint: Path, collection: Path, outdir: Path, split: str, images: Optional[Path],
                        modes: int, steps: int, extent: float, fmt: str, device: str, batch_size: int,
                        max_images: Optional[int], markers: bool, frame: str, grid_size: int) -> None:
    from ..export import EXPORT_FORMATS, TexturedMesh, export_mesh
    from ..export.shapes import mode_steps, predict_deformations, render_shape_grid, shape_pca
    from ..ui import console, progress
    from ..utils import atomic_path, atomic_write_text

    ext = "." + fmt.lower().lstrip(".")
    if ext not in EXPORT_FORMATS:
        raise CmrError(f"unknown mesh format {fmt!r}: use " + ", ".join(e[1:] for e in EXPORT_FORMATS))
    if modes < 1:
        raise CmrError(f"--modes must be at least 1, got {modes}")
    if batch_size < 1:
        raise CmrError(f"--batch-size must be at least 1, got {batch_size}")
    ks = mode_steps(steps, extent)
    if outdir.exists() and not outdir.is_dir():
        raise CmrError("is a file; the shape space needs an output folder", outdir)
    net, ck, dev, names = _load_net(checkpoint, device)
    ds, files = _collection_dataset(collection, split, images, ck, checkpoint)
    n = len(ds) if max_images is None else min(len(ds), max(int(max_images), 0))
    if n < modes + 1:
        raise CmrError(f"{modes} modes need the deformations of at least {modes + 1} images; "
                       f"the collection gives {n}", files.annotations)
    with progress() as bar:
        task = bar.add_task("predicting deformations", total=n, info="")
        deltas = predict_deformations(net, ds, dev, batch_size, n, lambda k: bar.advance(task, k))
    mean = net.mean_shape().detach().double().cpu().numpy()
    space = shape_pca(deltas, mean, modes)
    faces = net.faces.cpu().numpy()
    A = net.vert2kp().detach().double().cpu().numpy()
    outdir.mkdir(parents=True, exist_ok=True)

    def mesh(verts, name):
        return TexturedMesh(verts, faces, keypoints=A @ verts, keypoint_names=names, name=name)

    kw = {"markers": markers} if ext == ".glb" else {}
    written: list[Path] = []
    listing = {"centre": f"centre{ext}", "modes": []}
    written += export_mesh(mesh(space.center, "centre"), outdir / f"centre{ext}", frame=frame, **kw)
    for m in range(modes):
        row = []
        for k in ks:
            if abs(k) < 1e-12:
                row.append(f"centre{ext}")
                continue
            name = _step_name(m, k, ext)
            written += export_mesh(mesh(space.shape(m, k), name[:-len(ext)]), outdir / name, frame=frame, **kw)
            row.append(name)
        listing["modes"].append(row)
    title = (f"shape space of {checkpoint.name}: {n} images of {files.annotations.name}, "
             f"{100 * float(space.explained.sum()):.1f}% of the variance in {modes} modes")
    img = render_shape_grid(space, faces, ks, size=grid_size, title=title, device=dev)
    png = outdir / "shape_space.png"
    with atomic_path(png) as tmp:
        img.save(tmp, format="PNG")
    npz = outdir / "shape_space.npz"
    with atomic_path(npz) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, center=space.center, mean_verts=space.mean_verts, mean_delta=space.mean_delta,
                     modes=space.modes, sigma=space.sigma, explained=space.explained, steps=ks, faces=faces)
    rms = lambda a: float(np.sqrt(np.mean(np.sum(np.asarray(a) ** 2, axis=-1))))  # noqa: E731
    summary = {
        "checkpoint": str(checkpoint), "annotations": str(files.annotations), "num_images": int(n),
        "category": ck.category.get("name"), "frame": frame, "steps_sd": [float(k) for k in ks],
        "sigma": [float(s) for s in space.sigma], "explained": [float(e) for e in space.explained],
        "mean_delta_rms": rms(space.mean_delta), "deformation_rms": rms(deltas),
        "files": listing, "png": png.name, "npz": npz.name,
    }
    js = outdir / "shape_space.json"
    atomic_write_text(js, json.dumps(summary, indent=2) + "\n")
    from rich.table import Table

    t = Table(title=f"shape space: {n} images, {len(space.mean_verts)} vertices", title_justify="left")
    t.add_column("mode", justify="right")
    t.add_column("sd (RMS per vertex)", justify="right")
    t.add_column("variance", justify="right")
    V = len(space.mean_verts)
    for m in range(modes):
        t.add_row(str(m + 1), f"{float(space.sigma[m]) / np.sqrt(V):.4f}", f"{100 * float(space.explained[m]):.1f}%")
    console.print(t)
    console.print(f"wrote {len(written)} mesh files, {png.name}, {js.name} and {npz.name} to {outdir}; "
                  f"look at {png}", highlight=False)


def _prediction_file(source: Path) -> Path:
    """The ``.npz`` behind ``source``: itself, or for a ``cmr predict --json`` file the
    prediction it names under ``files.mesh`` (as written, else beside the JSON)."""
    if source.suffix.lower() != ".json":
        return source
    try:
        doc = json.loads(source.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CmrError(f"cannot read the JSON file ({type(e).__name__}: {str(e)[:120]})", source) from e
    if not isinstance(doc, dict) or doc.get("format") != "cmr-prediction-json":
        raise CmrError("not a cmr prediction JSON (cmr predict --json writes one)", source)
    mesh = (doc.get("files") or {}).get("mesh") if isinstance(doc.get("files"), dict) else None
    if not isinstance(mesh, str) or not mesh.lower().endswith(".npz"):
        raise CmrError("the JSON holds the camera and keypoints, not the mesh"
                       + (f" (its mesh went to {mesh})" if isinstance(mesh, str) else "")
                       + ": save the prediction itself with `cmr predict IMAGE -o PRED.npz` and export that", source)
    for cand in (Path(mesh), source.parent / Path(mesh).name):
        if cand.is_file():
            return cand
    raise CmrError(f"the prediction it names ({mesh}) is not there", source)


def _export_prediction(source: Path, output: Path, atlas_size: int, texture: bool, markers: bool, frame: str) -> None:
    from ..export import export_mesh
    from ..predict.result import load_prediction, prediction_mesh
    from ..ui import console

    _check_outputs(output, source, textured=texture)
    source = _prediction_file(source)
    _check_outputs(output, source, textured=texture)
    if atlas_size < 16 or atlas_size > 8192:
        raise CmrError(f"--atlas-size must be between 16 and 8192, got {atlas_size}")
    pred = load_prediction(source)
    tm = prediction_mesh(pred, atlas_size, "predicted" if texture else "none")
    written = export_mesh(tm, output, frame=frame, **_mesh_kw(output, markers))
    console.print(f"{pred.source or source.name}: {pred.num_verts} vertices, {len(pred.faces)} faces"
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
    markers: bool = typer.Option(True, "--markers/--no-markers",
                                 help="GLB: small marker meshes at the keypoint nodes."),
    atlas_size: int = typer.Option(1024, "--atlas-size", help="Prediction export: texture atlas side in pixels."),
    texture: bool = typer.Option(True, "--texture/--no-texture", help="Prediction export: bake the texture."),
    frame: str = typer.Option("gltf", "--frame", help="gltf (+Y up, head towards +Z) or canonical (the model's "
                                                      "frame, untransformed)."),
    device: str = typer.Option("auto", "--device", help="auto | cpu | cuda."),
    batch_size: int = typer.Option(16, "--batch-size", help="Images per forward pass (--shape-space)."),
    max_images: Optional[int] = typer.Option(None, "--max-images", help="Use only the first N images (--shape-space)."),
    grid_size: int = typer.Option(160, "--grid-size", help="Pixels per render in shape_space.png."),
):
    """Meshes from a checkpoint (learned mean shape, learned shape space) or from a saved prediction.

    Examples: `cmr export run/latest.pt --mean-shape -o mean.glb`; `cmr export run/latest.pt --shape-space birds/ -o shapes/`; `cmr export bird.npz -o bird.obj`. GLB files are +Y up with the head towards +Z (--frame canonical keeps the model's frame).
    """
    if frame not in ("gltf", "canonical"):
        raise CmrError(f"unknown --frame {frame!r}: use gltf or canonical")
    if not source.exists():
        raise CmrError("no such file", source)
    if source.is_dir():
        raise CmrError("is a folder; give a checkpoint file or a prediction .npz", source)
    is_prediction = source.suffix.lower() in (".npz", ".json")
    if is_prediction:
        if mean_shape or shape_space is not None:
            raise CmrError("--mean-shape and --shape-space export from a checkpoint, not from a prediction file",
                           source)
        _export_prediction(source, output, atlas_size, texture, markers, frame)
        return 0
    if mean_shape and shape_space is not None:
        raise CmrError("give one of --mean-shape (one file) and --shape-space (a folder), not both")
    if mean_shape:
        _export_mean_shape(source, output, device, markers, frame)
    elif shape_space is not None:
        _export_shape_space(source, shape_space, output, split, images, modes, steps, extent, fmt, device, batch_size,
                            max_images, markers, frame, grid_size)
    else:
        raise CmrError("say what to export from the checkpoint: --mean-shape, or --shape-space DIR", source)
    return 0


def register(app: typer.Typer) -> None:
    app.command("export")(export)
