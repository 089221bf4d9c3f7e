"""``cmr sfm``: SfM cameras and a mean keypoint shape from a CUB-layout annotation file.

See :mod:`cmr_cli.sfm` for the method. Output: the release's SfM layout (``sfm_anno`` with
``rot``, ``scale``, ``trans`` per image in input order, ``S`` 3 x K, ``conv_tri``
1-indexed) plus ``error`` and ``valid`` per image.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from ..errors import CmrError


def default_output(annotations: Path) -> Path:
    """``sfm_<stem>.mat`` beside the annotation file."""
    return annotations.with_name(f"sfm_{annotations.stem}.mat")


def _load(annotations: Path, category: Optional[str], skip_bad: bool = False):
    """Read the annotations. Returns ``(anns, spec, kp (N,K,3) 0-indexed, bbox (N,4) 0-indexed,
    bad)`` where ``bad`` maps the index of each skipped image to its reason (only with
    ``skip_bad``: malformed elements and images with the wrong keypoint count are kept in
    order with no visible keypoints, so SfM gives them ``valid = 0``)."""
    from ..data.annotations import ImageAnnotation, parse_image, read_images_array
    from ..data.category import category_for_keypoints, load_category
    from ..errors import DataError

    els = read_images_array(annotations)
    parsed: list = []
    bad: dict[int, str] = {}
    for i, el in enumerate(els):
        try:
            parsed.append(parse_image(el, annotations, i, None, with_masks=False))
        except DataError:
            if not skip_bad:
                raise
            parsed.append(None)
            bad[i] = "malformed annotation"
    good = [a for a in parsed if a is not None]
    if not good:
        raise CmrError("no image in the file has a well-formed annotation", annotations)
    ks = Counter(a.num_keypoints for a in good)
    K = ks.most_common(1)[0][0] if skip_bad else good[0].num_keypoints
    spec = load_category(category) if category else category_for_keypoints(K, str(annotations))
    if skip_bad:
        K = spec.num_keypoints
    elif len(ks) > 1:
        i = next(i for i, a in enumerate(parsed) if a.num_keypoints != K)
        raise CmrError(f"image {i} has {parsed[i].num_keypoints} keypoints but image 0 has {K}: "
                       "every image must have the same keypoints (--skip-bad skips such images)", annotations)
    if spec.num_keypoints != K:
        raise CmrError(f"the category '{spec.name}' ({spec.source}) has {spec.num_keypoints} keypoints but "
                       f"the file has {K} per image: pick the matching --category", annotations)
    anns = []
    for i, a in enumerate(parsed):
        if a is not None and a.num_keypoints != K:
            bad[i] = "wrong number of keypoints"
            a = None
        if a is None:
            rel = getattr(els[i], "rel_path", "")
            a = ImageAnnotation(rel if isinstance(rel, str) else "", np.zeros(4), np.zeros((3, K)))
        anns.append(a)
    kp = np.stack([a.keypoints0() for a in anns])
    bbox = np.stack([a.bbox0() for a in anns])
    return anns, spec, kp, bbox, bad


def summary_dict(res, anns, spec, src: Path, out: Path, shape_from: Optional[Path], worst: int = 5) -> dict:
    """The figures that ``cmr sfm`` prints (and writes with ``--json``)."""
    err = res.error[res.valid]
    skipped = Counter(r for r in res.reason if r)
    order = np.argsort(-np.nan_to_num(res.error, nan=-1.0))[:worst]
    worst_rows = [{"index": int(i), "rel_path": anns[i].rel_path, "error": float(res.error[i]),
                   "visible": int(res.num_visible[i])} for i in order if res.valid[i]]
    d = {
        "annotations": str(src), "output": str(out), "category": spec.name,
        "category_source": spec.source, "shape_from": str(shape_from) if shape_from else None,
        "num_images": int(len(res)), "num_valid": int(res.valid.sum()),
        "num_skipped": int((~res.valid).sum()), "skipped": dict(skipped),
        "skipped_images": [int(i) for i in np.flatnonzero(~res.valid)[:50]],
        "error_median": float(np.median(err)) if err.size else None,
        "error_p90": float(np.percentile(err, 90)) if err.size else None,
        "error_unit": "fraction of max(bbox w, h)",
        "worst": worst_rows,
        "handedness_vote": None if not np.isfinite(res.handedness) else float(res.handedness),
        "mirrored": bool(res.mirrored),
        "num_keypoints": int(res.S.shape[0]),
        "seconds": float(res.stats.get("time_total", float("nan"))),
    }
    return d


def _print_summary(d: dict, keypoint_names) -> None:
    from rich.table import Table

    from ..ui import console

    t = Table(title=f"cmr sfm: {d['num_images']} images, category {d['category']}", show_header=False,
              title_justify="left")
    t.add_column("what", style="bold")
    t.add_column("value")
    t.add_row("images used", f"{d['num_valid']} of {d['num_images']}")
    if d["skipped"]:
        for why, n in sorted(d["skipped"].items(), key=lambda kv: -kv[1]):
            t.add_row("skipped", f"{n}: {why}")
        few = d["skipped_images"][:8]
        t.add_row("", "images " + ", ".join(f"#{i}" for i in few) + (", ..." if d["num_skipped"] > len(few) else "")
                  + " (kept in the file with valid = 0)")
    else:
        t.add_row("skipped", "none")
    if d["error_median"] is not None:
        t.add_row("reprojection error", f"median {100 * d['error_median']:.2f}%, 90th pct "
                  f"{100 * d['error_p90']:.2f}% of the bbox size")
    if d["shape_from"]:
        t.add_row("mean shape", f"given ({d['shape_from']})")
    else:
        vote = d["handedness_vote"]
        conf = "weak: little visibility information" if vote is not None and vote < 0.1 else "confident"
        t.add_row("mean shape", f"{d['num_keypoints']} keypoints, symmetric, diameter 2")
        t.add_row("handedness", f"settled by visibility: vote {vote:+.2f} ({conf})")
    t.add_row("time", f"{d['seconds']:.2f} s")
    console.print(t)
    if d["worst"]:
        w = Table(title="worst images", title_justify="left")
        w.add_column("#", justify="right")
        w.add_column("image")
        w.add_column("visible", justify="right")
        w.add_column("error", justify="right")
        for r in d["worst"]:
            w.add_row(str(r["index"]), r["rel_path"], str(r["visible"]), f"{100 * r['error']:.2f}%")
        console.print(w)


def sfm(
    annotations: Path = typer.Argument(..., help="CUB-layout annotation file (struct array 'images')."),
    output: Optional[Path] = typer.Option(None, "-o", "--output",
                                          help="SfM .mat file to write (default: sfm_<name>.mat beside the input)."),
    category: Optional[str] = typer.Option(None, "--category",
                                           help="cub | aeroplane | car | SPEC.json (default: the category.json beside the "
                                                "file, else cub when the file has 15 keypoints)."),
    shape: Optional[Path] = typer.Option(None, "--shape",
                                         help="Fit only the cameras, against the mean shape S of this SfM file "
                                              "(e.g. the train split's)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Also write the summary figures to this JSON file."),
    preview: Optional[Path] = typer.Option(None, "--preview",
                                           help="Draw the mean shape (three views, labelled keypoints, hull) to this "
                                                "picture (.png, .jpg, .webp)."),
    min_visible: int = typer.Option(3, "--min-visible",
                                    help="Images with fewer visible keypoints get valid = 0; at least 3, "
                                         "the least that fixes a camera. `cmr check` and `cmr train` want 4 "
                                         "(`cmr check --min-visible`), for redundancy: an image with 3 gets a "
                                         "camera but is not trained on."),
    skip_bad: bool = typer.Option(False, "--skip-bad",
                                  help="Keep going past malformed entries and images with the wrong keypoint "
                                       "count: they get valid = 0 and are reported."),
):
    """Cameras for every image and a symmetric mean keypoint shape, by structure from motion.

    Rigid factorisation with missing data over the images and their mirrored copies, a metric upgrade, and a robust joint refinement of the shape and every camera; the mirror ambiguity is settled from visibility (hidden keypoints lie behind visible ones). Writes the release's SfM layout (sfm_anno rot/scale/trans in pixels, S, conv_tri) plus a per-image error and valid flag.
    """
    from ..data.annotations import read_sfm, write_sfm
    from ..sfm import fit_cameras, run_sfm
    from ..ui import console
    from ..utils import atomic_write_text

    if annotations.is_dir():
        raise CmrError(f"is a folder, not an annotation file: give the file, e.g. {annotations / 'train.mat'}",
                       annotations)
    out = output or default_output(annotations)
    if out.suffix.lower() != ".mat":
        raise CmrError(f"-o: the SfM file is a MATLAB .mat file (the release's layout), not "
                       f"{out.suffix or 'a name without an extension'}: give -o NAME.mat", out)
    if out.is_dir():
        raise CmrError("-o names a folder; give a .mat file", out)
    if preview is not None:
        from ..export.images import check_image_path

        check_image_path(preview, "--preview")
    from ..data.category import beside_note, choose_category

    choice = choose_category(category, annotations)
    if beside_note(choice):
        console.print(beside_note(choice), highlight=False, soft_wrap=True)
    anns, spec, kp, bbox, bad = _load(annotations, choice.category, skip_bad)
    if shape is not None:
        known = read_sfm(shape)
        if known.S is None:
            raise CmrError("has no mean shape 'S' (use the train split's SfM file)", shape)
        if known.S.shape[1] != kp.shape[1]:
            raise CmrError(f"its mean shape has {known.S.shape[1]} keypoints but {annotations} has "
                           f"{kp.shape[1]} per image", shape)
        res = fit_cameras(kp, bbox, known.S.T, min_visible=min_visible, conv_tri=known.conv_tri)
    else:
        res = run_sfm(kp, bbox, spec, min_visible=min_visible)
    for i, why in bad.items():
        res.reason[i] = why
    write_sfm(out, res.to_annotations())
    d = summary_dict(res, anns, spec, annotations, out, shape)
    _print_summary(d, spec.keypoints)
    console.print(f"wrote {out}", highlight=False)
    if json_out is not None:
        atomic_write_text(json_out, json.dumps(d, indent=2) + "\n")
        console.print(f"wrote {json_out}", highlight=False)
    if preview is not None:
        from ..export.images import save_image
        from ..sfm.meanshape import convex_hull
        from ..sfm.preview import draw_keypoint_shape

        try:
            hull = convex_hull(res.S).simplices
        except CmrError:
            hull = None
        img = draw_keypoint_shape(res.S, spec.keypoints, hull,
                                  title=f"SfM mean shape: {spec.name}, {d['num_valid']} images ({annotations.name})")
        save_image(img, preview, "--preview", "SfM mean shape")
        console.print(f"wrote {preview}", highlight=False)
    return 0


def register(app: typer.Typer) -> None:
    app.command("sfm")(sfm)
