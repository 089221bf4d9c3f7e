"""``cmr init-meanshape``: the initial mean mesh from an SfM file's keypoint shape.

See :mod:`cmr_cli.sfm.meanshape` for the rule and the ``.npz`` layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..errors import CmrError


def default_output(sfm_path: Path) -> Path:
    """``meanshape_<x>.npz`` for ``sfm_<x>.mat``, else ``<stem>_meanshape.npz``, beside it."""
    stem = sfm_path.stem
    name = f"meanshape_{stem[4:]}.npz" if stem.startswith("sfm_") and len(stem) > 4 else f"{stem}_meanshape.npz"
    return sfm_path.with_name(name)


def _keypoint_names(category: Optional[str], sfm_file: Path, k: int) -> list[str]:
    """The preview's names for the ``k`` keypoints of S: ``--category``, else the
    ``category.json`` beside the SfM file (said in one line), else ``cub`` for 15, else
    numbers. A named category of another keypoint count is an error."""
    from ..data.category import beside_note, category_for_keypoints, choose_category, load_category
    from ..ui import console

    choice = choose_category(category, sfm_file)
    if choice.category is None:
        try:
            return list(category_for_keypoints(k).keypoints)
        except CmrError:
            return [str(i) for i in range(k)]
    if beside_note(choice):
        console.print(beside_note(choice), highlight=False, soft_wrap=True)
    spec = load_category(choice.category)
    if spec.num_keypoints != k:
        raise CmrError(f"the category '{spec.name}' ({spec.source}) has {spec.num_keypoints} keypoints but "
                       f"S has {k}: pick the matching --category", sfm_file)
    return list(spec.keypoints)


def init_meanshape_cmd(
    sfm_file: Path = typer.Argument(..., metavar="SFM.mat", help="SfM file holding the mean shape S (3 x K)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output",
                                          help="Mean-shape file to write (default: meanshape_<x>.npz for "
                                               "sfm_<x>.mat, else <name>_meanshape.npz, beside the SfM file)."),
    subdivisions: int = typer.Option(3, "--subdivisions", help="Icosphere level (3: 642 vertices, 1280 faces)."),
    obj: Optional[Path] = typer.Option(None, "--obj", help="Also write the mesh as an OBJ file."),
    preview: Optional[Path] = typer.Option(None, "--preview", help="Draw the mesh and keypoints to this picture "
                                                                    "(.png, .jpg, .webp)."),
    category: Optional[str] = typer.Option(None, "--category",
                                           help="cub | aeroplane | car | SPEC.json, for the preview's keypoint "
                                                "names (default: the category.json beside the SfM file, else cub "
                                                "when S has 15 keypoints, else numbers)."),
):
    """Initial mean mesh: the icosphere's vertices moved along their rays onto the convex hull of the SfM keypoint shape.

    The furthest intersection along each ray from the origin is taken (a vertex whose ray misses keeps its place), and the mesh stays exactly symmetric about x = 0. The .npz holds verts, faces, num_indep, num_sym, face_uvs, mirror, kp_shape, subdivisions and conv_tri (see cmr_cli.sfm.meanshape).
    """
    import time

    from ..data.annotations import read_sfm
    from ..sfm.meanshape import init_meanshape, save_meanshape
    from ..ui import console
    from ..utils import atomic_path

    if sfm_file.is_dir():
        raise CmrError(f"is a folder, not an SfM file: give the file `cmr sfm` wrote, e.g. "
                       f"{sfm_file / 'sfm_train.mat'}", sfm_file)
    out = output or default_output(sfm_file)
    for path, flag, ext in ((out, "-o", ".npz"), (obj, "--obj", ".obj")):
        if path is not None and (path.suffix.lower() != ext or path.is_dir()):
            raise CmrError(f"{flag} writes a {ext} file; give a name ending in {ext}", path)
    if preview is not None:
        from ..export.images import check_image_path

        check_image_path(preview, "--preview")
    t0 = time.perf_counter()
    sf = read_sfm(sfm_file)
    if sf.S is None:
        raise CmrError("has no mean shape 'S' (run `cmr sfm` on the training annotations first)", sfm_file)
    names = _keypoint_names(category, sfm_file, sf.S.shape[1]) if preview is not None else None
    ms = init_meanshape(sf.S.T, subdivisions, sf.conv_tri)
    save_meanshape(out, ms)
    dt = time.perf_counter() - t0
    m = ms.mesh
    missed = int((~ms.hit).sum())
    console.print(f"mean shape: {m.num_verts} vertices ({m.num_indep} on the symmetry plane + 2 x {m.num_sym}), "
                  f"{m.num_faces} faces, on the hull of {ms.kp_shape.shape[0]} keypoints"
                  + (f"; {missed} rays missed the hull (kept on the sphere)" if missed else "")
                  + f" ({dt:.2f} s)", highlight=False)
    console.print(f"wrote {out}", highlight=False)
    if obj is not None:
        data = m.to_trimesh().export(file_type="obj")
        with atomic_path(obj) as tmp:
            Path(tmp).write_text(data if isinstance(data, str) else data.decode())
        console.print(f"wrote {obj}", highlight=False)
    if preview is not None:
        from ..sfm.preview import draw_mesh, gap_note, hull_gaps

        gaps = hull_gaps(m.verts, ms.kp_shape, ms.hull_faces)
        img = draw_mesh(m.verts, m.faces, ms.kp_shape, names,
                        title=f"initial mean shape: icosphere level {subdivisions} on the keypoint hull "
                              f"({sfm_file.name})",
                        note=gap_note(gaps, names, m.num_verts), rings=tuple(g.k for g in gaps))
        from ..export.images import save_image

        save_image(img, preview, "--preview", "initial mean shape")
        console.print(f"wrote {preview}", highlight=False)
    return 0


def register(app: typer.Typer) -> None:
    app.command("init-meanshape")(init_meanshape_cmd)
