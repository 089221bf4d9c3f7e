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
  (:func:`cmr_cli.predict.result.prediction_mesh`: xatlas atlas, baked texture), by
  default the mesh ``cmr predict -o OUT`` writes (no keypoint markers; the atlas side
  :attr:`~cmr_cli.predict.predictor.Predictor.auto_atlas_size` picks); a ``cmr predict
  --json`` file works too when the mesh it names is such an ``.npz`` (the JSON alone holds
  no mesh): a relative name is looked up from the JSON's folder first, and the ``.npz``
  must be the prediction the JSON describes (same source and camera).

Every file is written atomically; the output extension, the checkpoint, the collection's
category and the ``--shape-space`` numbers are checked before any work is done. An OBJ's
implied ``.mtl`` / ``.png`` never replace the input or the prediction's source image, nor
(without ``--force``) any existing file that no earlier export of the same name wrote.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..errors import CmrError


def _mesh_kw(path: Path, markers: bool) -> dict:
    return {"markers": markers} if path.suffix.lower() == ".glb" else {}


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` are one file (the same path, or linked); False if either is missing."""
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except (OSError, RuntimeError, ValueError):
        return False


def _check_outputs(output: Path, inputs, textured: bool, force: bool = False) -> list[Path]:
    """The files writing ``output`` creates (:func:`cmr_cli.export.output_files`), after
    refusing (CmrError) any that is one of ``inputs`` (``(path, what)`` pairs: the input
    file, a prediction's source image), even with ``force``; and, unless ``force``, any
    file besides ``output`` (an OBJ's ``.mtl`` / ``.png``) that exists and is not from an
    earlier export of the same name (:func:`cmr_cli.export.writers.foreign_companions`):
    the user named only ``output``."""
    from ..export import output_files
    from ..export.writers import foreign_companions

    files = output_files(output, textured)  # raises on an unknown extension
    for p in files:
        for path, what in inputs:
            if path is not None and _same_file(p, Path(path)):
                extra = "" if p == files[0] else f" (writing {output.name} also writes {p.name})"
                raise CmrError(f"the output would overwrite {what}{extra}; choose another -o name", p)
    if not force:
        for p in foreign_companions(output, textured):
            raise CmrError(f"writing {output.name} would also replace this existing file, which no earlier export of "
                           f"{output.name} wrote: choose another -o name (or --force to replace it)", p)
    return files


def _load_net(checkpoint: Path, device: str):
    from ..train.evaluation import load_model
    from ..utils import resolve_device

    dev = resolve_device(device)
    net, ck = load_model(checkpoint, dev)
    names = ck.category.get("keypoints") if isinstance(ck.category, dict) else None
    return net, ck, dev, names


def _export_mean_shape(checkpoint: Path, output: Path, device: str, markers: bool, frame: str,
                       force: bool = False) -> None:
    from ..export import export_mesh
    from ..export.shapes import mean_shape_mesh, model_mean_shape
    from ..ui import console

    _check_outputs(output, [(checkpoint, "the checkpoint")], textured=False, force=force)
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


#: Limits of ``--shape-space``'s numbers (checked before any work).
MAX_MODES = 20
MAX_STEPS = 50
MAX_RANGE = 10.0
MAX_GRID_SIZE = 2048
MAX_FIGURE_PIXELS = 64_000_000


def check_shape_space_options(modes: int, steps: int, extent: float, grid_size: int, batch_size: int = 1,
                              max_images: Optional[int] = None) -> None:
    """Refuse (one-line CmrError) ``--shape-space`` numbers out of range: ``1 <= modes <=
    MAX_MODES``, ``2 <= steps <= MAX_STEPS``, a finite ``0 < range <= MAX_RANGE``,
    ``1 <= grid_size <= MAX_GRID_SIZE``, a figure of at most ``MAX_FIGURE_PIXELS``,
    ``batch_size >= 1`` and ``max_images >= 1`` when given."""
    if not 1 <= modes <= MAX_MODES:
        raise CmrError(f"--modes must be between 1 and {MAX_MODES}, got {modes}")
    if not 2 <= steps <= MAX_STEPS:
        raise CmrError(f"--steps must be between 2 and {MAX_STEPS}, got {steps}")
    if not (np.isfinite(extent) and 0 < extent <= MAX_RANGE):
        raise CmrError(f"--range must be a number of standard deviations above 0 and at most {MAX_RANGE:g}, "
                       f"got {extent}")
    if not 1 <= grid_size <= MAX_GRID_SIZE:
        raise CmrError(f"--grid-size must be between 1 and {MAX_GRID_SIZE} pixels, got {grid_size}")
    w, h = 120 + steps * grid_size, 54 + modes * grid_size
    if w * h > MAX_FIGURE_PIXELS:
        raise CmrError(f"shape_space.png would be {w} x {h} pixels (at most {MAX_FIGURE_PIXELS // 1_000_000} "
                       "million): lower --grid-size, --steps or --modes")
    if batch_size < 1:
        raise CmrError(f"--batch-size must be at least 1, got {batch_size}")
    if max_images is not None and max_images < 1:
        raise CmrError(f"--max-images must be at least 1, got {max_images}")


def _export_shape_space(checkpoint: Path, collection: Path, outdir: Path, split: str, images: Optional[Path],
                        modes: int, steps: int, extent: float, fmt: str, device: str, batch_size: int,
                        max_images: Optional[int], markers: bool, frame: str, grid_size: int,
                        force: bool = False) -> None:
    from ..export import EXPORT_FORMATS, TexturedMesh, export_mesh
    from ..export.shapes import mode_steps, predict_deformations, render_shape_grid, shape_pca
    from ..ui import console, progress
    from ..utils import atomic_path, atomic_write_text

    ext = "." + fmt.lower().lstrip(".")
    if ext not in EXPORT_FORMATS:
        raise CmrError(f"unknown mesh format {fmt!r}: use " + ", ".join(e[1:] for e in EXPORT_FORMATS))
    check_shape_space_options(modes, steps, extent, grid_size, batch_size, max_images)
    ks = mode_steps(steps, extent)
    if outdir.exists() and not outdir.is_dir():
        raise CmrError("is a file; the shape space needs an output folder", outdir)
    planned = [f"centre{ext}"] + [_step_name(m, k, ext) for m in range(modes) for k in ks if abs(k) >= 1e-12]
    for name in planned:
        _check_outputs(outdir / name, [(checkpoint, "the checkpoint"), (collection, "the collection")],
                       textured=False, force=force)
    net, ck, dev, names = _load_net(checkpoint, device)
    ds, files = _collection_dataset(collection, split, images, ck, checkpoint)
    n = len(ds) if max_images is None else min(len(ds), int(max_images))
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


def _prediction_json(source: Path) -> tuple[dict, list[Path]]:
    """A ``cmr predict --json`` file's contents and where the prediction ``.npz`` it
    names under ``files.mesh`` may be, in order: relative to the JSON's folder, then the
    name alone beside the JSON, then (``cmr predict`` writes the path as it was given)
    relative to the current folder; an absolute path as it is, then its name beside the
    JSON. Only existing files are listed."""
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
    m = Path(mesh)
    cands = [m, source.parent / m.name] if m.is_absolute() else [source.parent / m, source.parent / m.name, m]
    out, seen = [], set()
    for c in cands:
        key = os.path.abspath(c)
        if key not in seen and c.is_file():
            seen.add(key)
            out.append(c)
    if not out:
        raise CmrError(f"the prediction it names ({mesh}) is not there (looked in the JSON's folder"
                       + ("" if m.is_absolute() else " and the current folder") + ")", source)
    return doc, out


def _json_mismatch(doc: dict, pred) -> Optional[str]:
    """Why ``pred`` is not the prediction the JSON ``doc`` describes (its source, its
    camera within 1e-6, its vertex count), or None when it is."""
    if doc.get("source") != pred.source:
        return f"its source is {pred.source!r}, the JSON's {doc.get('source')!r}"
    try:
        cam = doc["camera"]
        want = np.array([cam["scale"], *cam["translation"], *cam["quaternion_wxyz"]], np.float64)
    except (KeyError, TypeError, ValueError):
        return "the JSON has no camera to check it against"
    if want.shape != (7,) or not np.all(np.abs(want - np.asarray(pred.cam, np.float64)) <= 1e-6):
        return "its camera differs from the JSON's"
    if "num_verts" in doc and doc["num_verts"] != pred.num_verts:
        return f"it has {pred.num_verts} vertices, the JSON {doc['num_verts']}"
    return None


def _load_source(source: Path):
    """``(npz, prediction, json doc | None)`` for a prediction ``.npz`` or the ``cmr predict
    --json`` file naming one (checked to be the prediction that JSON describes)."""
    from ..predict.result import load_prediction

    if source.suffix.lower() != ".json":
        return source, load_prediction(source), None
    doc, cands = _prediction_json(source)
    first = None
    for c in cands:
        try:
            pred = load_prediction(c)
        except CmrError as e:
            first = first or str(e)
            continue
        why = _json_mismatch(doc, pred)
        if why is None:
            return c, pred, doc
        first = first or f"{c} is not the prediction this JSON describes ({why})"
    raise CmrError(first + (f" (nor is any other of {', '.join(map(str, cands[1:]))})" if len(cands) > 1 else ""),
                   source)


def _source_images(npz: Path, pred, doc: Optional[dict]) -> list[Path]:
    """Where the image a prediction came from may be: its ``source`` as written, beside
    the prediction file, and the JSON's ``files.image``."""
    names = [pred.source] if pred.source else []
    files = doc.get("files") if isinstance(doc, dict) else None
    if isinstance(files, dict) and isinstance(files.get("image"), str):
        names.append(files["image"])
    out = []
    for n in names:
        p = Path(n)
        out += [p] if p.is_absolute() else [p, npz.parent / p, npz.parent / p.name]
    return out


def _auto_atlas_size(pred) -> int:
    """The atlas side ``cmr predict`` picks for the model that made ``pred`` (its UV
    image's width is the model's): :attr:`cmr_cli.predict.predictor.Predictor.auto_atlas_size`."""
    from types import SimpleNamespace

    from ..predict.predictor import Predictor

    H, W = (int(v) for v in np.shape(pred.uv_image)[1:3])
    model = SimpleNamespace(net=SimpleNamespace(cfg=SimpleNamespace(uv_height=H, uv_width=W)))
    return int(Predictor.auto_atlas_size.fget(model))


def _export_prediction(source: Path, output: Path, atlas_size: int, texture: bool, markers: bool, frame: str,
                       force: bool = False) -> None:
    from ..export import export_mesh
    from ..predict.result import prediction_mesh
    from ..ui import console

    _check_outputs(output, [(source, "the input")], textured=texture, force=True)  # the rest once it is loaded
    if atlas_size != 0 and not 16 <= atlas_size <= 8192:
        raise CmrError(f"--atlas-size must be between 16 and 8192 (0: as cmr predict picks it), got {atlas_size}")
    npz, pred, doc = _load_source(source)
    _check_outputs(output, [(source, "the input"), (npz, "the prediction file")]
                   + [(p, "the image the prediction came from") for p in _source_images(npz, pred, doc)],
                   textured=texture, force=force)
    if texture and atlas_size == 0:
        atlas_size = _auto_atlas_size(pred)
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
        raise CmrError("no such file", source)
    if source.is_dir():
        raise CmrError("is a folder; give a checkpoint file or a prediction .npz", source)
    is_prediction = source.suffix.lower() in (".npz", ".json")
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
        _export_shape_space(source, shape_space, output, split, images, modes, steps, extent, fmt, device, batch_size,
                            max_images, markers, frame, grid_size, force)
    else:
        raise CmrError("say what to export from the checkpoint: --mean-shape, or --shape-space DIR", source)
    return 0


def register(app: typer.Typer) -> None:
    app.command("export")(export)
