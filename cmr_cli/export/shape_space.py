"""``cmr export CKPT --shape-space``: the paper's Fig. 6 written as files.

The steps, each a function the command calls in turn:

1. :meth:`ShapeSpaceSettings.check` and :func:`plan_shape_space` -- the numbers and every
   output file are checked before any work (no file may be an input; an OBJ's implied
   ``.mtl`` must be an earlier export's unless ``force``);
2. :meth:`ShapeSpaceSettings.num_images` -- how many images the PCA sees;
3. :func:`~cmr_cli.export.shapes.predict_deformations` -- the model's deformations of
   those images (the caller shows the progress);
4. :func:`export_shape_space` -- their PCA (:func:`~cmr_cli.export.shapes.shape_pca`) and
   the files, all written atomically: ``centre<ext>``, ``mode<m>_<k>sd<ext>`` along the
   first ``modes`` modes at ``steps`` multiples of the standard deviation from ``-extent``
   to ``+extent``, ``shape_space.png`` (a grid of renders), ``shape_space.npz`` (centre,
   modes, sigma, ...) and ``shape_space.json`` (the figures and the files); it returns a
   :class:`ShapeSpaceExport`.

Loading the model and the collection is the caller's (the command's) part.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import CmrError
from .images import IMAGE_FORMATS, save_image
from .shapes import ShapeSpace, mode_steps, render_shape_grid, shape_pca
from .textured import TexturedMesh
from .writers import EXPORT_FORMATS, check_outputs, export_mesh

__all__ = ["MAX_MODES", "MAX_STEPS", "MAX_RANGE", "MAX_GRID_SIZE", "MAX_FIGURE_PIXELS", "ShapeSpaceSettings",
           "ShapeSpaceSource", "ShapeSpaceExport", "check_shape_space_options", "step_name", "plan_shape_space",
           "export_shape_space"]

#: Limits of ``--shape-space``'s numbers (checked before any work).
MAX_MODES = 20
MAX_STEPS = 50
MAX_RANGE = 10.0
MAX_GRID_SIZE = 2048
MAX_FIGURE_PIXELS = 64_000_000

#: Extensions that name a file, not the output folder (``-o e.glb`` is refused).
FILE_EXTENSIONS = (*EXPORT_FORMATS, *IMAGE_FORMATS, ".npz", ".json", ".gif", ".mat", ".pt")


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


def step_name(mode: int, k: float, ext: str) -> str:
    """``mode1_-2.0sd.glb``: mode ``mode + 1`` (1-based) at ``k`` standard deviations."""
    return f"mode{mode + 1}_{k:+.1f}sd{ext}"


def _is_centre(k: float) -> bool:
    return abs(k) < 1e-12


@dataclass(frozen=True)
class ShapeSpaceSettings:
    """What ``cmr export --shape-space`` writes.

    Attributes:
        modes: principal modes exported (rows of the figure).
        steps: meshes per mode, from ``-extent`` to ``+extent`` standard deviations.
        extent: the largest multiple of the standard deviation along a mode (``--range``).
        fmt: mesh format, ``glb``, ``obj`` or ``ply``.
        batch_size: images per forward pass.
        max_images: use only the first N images (None: all).
        markers: GLB: small marker meshes at the keypoint nodes.
        frame: ``gltf`` or ``canonical`` (:func:`~cmr_cli.export.export_mesh`).
        grid_size: pixels per render in ``shape_space.png``.
    """

    modes: int = 3
    steps: int = 5
    extent: float = 2.0
    fmt: str = "glb"
    batch_size: int = 16
    max_images: Optional[int] = None
    markers: bool = True
    frame: str = "gltf"
    grid_size: int = 160

    @property
    def ext(self) -> str:
        """The mesh files' extension, e.g. ``.glb``."""
        return "." + self.fmt.lower().lstrip(".")

    def check(self) -> None:
        """Refuse (one-line CmrError) an unknown format or numbers out of range
        (:func:`check_shape_space_options`)."""
        if self.ext not in EXPORT_FORMATS:
            raise CmrError(f"unknown mesh format {self.fmt!r}: use " + ", ".join(e[1:] for e in EXPORT_FORMATS))
        check_shape_space_options(self.modes, self.steps, self.extent, self.grid_size, self.batch_size,
                                  self.max_images)

    def steps_sd(self) -> np.ndarray:
        """``(steps,)`` the multiples of the standard deviation (:func:`mode_steps`)."""
        return mode_steps(self.steps, self.extent)

    def mesh_names(self) -> list[str]:
        """Every mesh file's name: ``centre<ext>``, then each mode's off-centre steps."""
        ext = self.ext
        return [f"centre{ext}"] + [step_name(m, k, ext) for m in range(self.modes) for k in self.steps_sd()
                                   if not _is_centre(k)]

    def num_images(self, available: int, annotations: Path | None = None) -> int:
        """How many of ``available`` images the PCA sees (``max_images`` at most); a
        CmrError naming ``annotations`` when they are too few for ``modes``."""
        n = available if self.max_images is None else min(available, int(self.max_images))
        if n < self.modes + 1:
            raise CmrError(f"{self.modes} modes need the deformations of at least {self.modes + 1} images; "
                           f"the collection gives {n}", annotations)
        return n


def plan_shape_space(outdir: Path, settings: ShapeSpaceSettings, inputs: Sequence[tuple], force: bool = False
                     ) -> list[Path]:
    """Check everything about the outputs before any work: the settings, that ``outdir``
    is (or can be) a folder, and that no mesh file is one of ``inputs`` (``(path, what)``
    pairs) or replaces a file no earlier export wrote (:func:`check_outputs`). Returns the
    mesh files' paths."""
    settings.check()
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise CmrError("is a file; the shape space needs an output folder", outdir)
    if not outdir.exists() and outdir.suffix.lower() in FILE_EXTENSIONS:
        raise CmrError(f"--shape-space writes a folder (meshes, shape_space.png, .json, .npz), and -o names a "
                       f"{outdir.suffix} file: give a folder, e.g. -o {outdir.with_suffix('')}/ (--format picks the "
                       "meshes' format)", outdir)
    paths = [outdir / name for name in settings.mesh_names()]
    for p in paths:
        check_outputs(p, inputs, textured=False, force=force)
    return paths


@dataclass(frozen=True)
class ShapeSpaceSource:
    """Where a shape space comes from (written into its JSON and figure title).

    Attributes:
        checkpoint: the model's checkpoint file.
        annotations: the collection's annotation file.
        category: the category's name (None when the checkpoint has none).
        keypoint_names: the K keypoint names (the GLB's nodes), or None.
    """

    checkpoint: Path
    annotations: Path
    category: Optional[str] = None
    keypoint_names: Optional[Sequence[str]] = None


@dataclass
class ShapeSpaceExport:
    """What :func:`export_shape_space` computed and wrote.

    Attributes:
        space: the PCA (:class:`~cmr_cli.export.shapes.ShapeSpace`).
        num_images: N, the deformations it saw.
        meshes: every mesh file written, in order (an OBJ's ``.mtl`` included).
        png, npz, json: the figure, the arrays and the summary.
        summary: the JSON's contents.
    """

    space: ShapeSpace
    num_images: int
    meshes: list
    png: Path
    npz: Path
    json: Path
    summary: dict


def _rms(a) -> float:
    """RMS over points of the vector norms of ``a (..., 3)``."""
    return float(np.sqrt(np.mean(np.sum(np.asarray(a) ** 2, axis=-1))))


def export_shape_space(net, deltas: np.ndarray, outdir: Path, settings: ShapeSpaceSettings,
                       source: ShapeSpaceSource, device="cpu") -> ShapeSpaceExport:
    """PCA of ``deltas (N, V, 3)``, the deformations ``net`` (a
    :class:`~cmr_cli.model.CMRNet`) predicted for N images, and every file of the shape
    space in ``outdir`` (created), atomically; ``device`` renders the figure. Call
    :func:`plan_shape_space` first."""
    from ..utils import atomic_path, atomic_write_text

    outdir = Path(outdir)
    ext, ks, modes = settings.ext, settings.steps_sd(), settings.modes
    n = int(len(deltas))
    mean = net.mean_shape().detach().double().cpu().numpy()
    space = shape_pca(deltas, mean, modes)
    faces = net.faces.cpu().numpy()
    A = net.vert2kp().detach().double().cpu().numpy()
    outdir.mkdir(parents=True, exist_ok=True)

    def mesh(verts, name):
        return TexturedMesh(verts, faces, keypoints=A @ verts, keypoint_names=source.keypoint_names, name=name)

    kw = {"markers": settings.markers} if ext == ".glb" else {}
    written: list[Path] = []
    listing = {"centre": f"centre{ext}", "modes": []}
    written += export_mesh(mesh(space.center, "centre"), outdir / f"centre{ext}", frame=settings.frame, **kw)
    for m in range(modes):
        row = []
        for k in ks:
            if _is_centre(k):
                row.append(f"centre{ext}")
                continue
            name = step_name(m, k, ext)
            written += export_mesh(mesh(space.shape(m, k), name[:-len(ext)]), outdir / name, frame=settings.frame,
                                   **kw)
            row.append(name)
        listing["modes"].append(row)
    title = (f"shape space of {source.checkpoint.name}: {n} images of {source.annotations.name}, "
             f"{100 * float(space.explained.sum()):.1f}% of the variance in {modes} modes")
    img = render_shape_grid(space, faces, ks, size=settings.grid_size, title=title, device=device)
    png = save_image(img, outdir / "shape_space.png", what="shape space")
    npz = outdir / "shape_space.npz"
    with atomic_path(npz) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, center=space.center, mean_verts=space.mean_verts, mean_delta=space.mean_delta,
                     modes=space.modes, sigma=space.sigma, explained=space.explained, steps=ks, faces=faces)
    summary = {
        "checkpoint": str(source.checkpoint), "annotations": str(source.annotations), "num_images": n,
        "category": source.category, "frame": settings.frame, "steps_sd": [float(k) for k in ks],
        "sigma": [float(s) for s in space.sigma], "explained": [float(e) for e in space.explained],
        "mean_delta_rms": _rms(space.mean_delta), "deformation_rms": _rms(deltas),
        "files": listing, "png": png.name, "npz": npz.name,
    }
    js = outdir / "shape_space.json"
    atomic_write_text(js, json.dumps(summary, indent=2) + "\n")
    return ShapeSpaceExport(space, n, written, png, npz, js, summary)
