"""Turntable sheet: held-out predictions of a model turned about the vertical axis, one PNG.

For ``n`` images spread evenly over a collection's test split it predicts shape and
camera (cropped by the annotation's box, as ``cmr evaluate`` does) and draws one row per
image: the input crop, then the predicted shape in grey, lightly shaded, from the
predicted camera and turned by 45, 90, 135, 180 and 270 degrees about the vertical axis
(the views of ``cmr predict --turntable``, as stills). A shape that only fills its silhouette shows up as a sheet at 90 degrees; spikes show in
every view:

    python benchmarks/turntable_sheet.py RUN/latest.pt COLLECTION -o sheet.png [--n 8]

    # on photos: an annotation file of the release's layout and its images folder, and
    # the predictions fitted to the photos as cmr predict makes them (--refine)
    python benchmarks/turntable_sheet.py models/cub-photos-cpu.pt --annotations SAMPLE/val_cub_cleaned.mat \
        --images SAMPLE/images -o sheet.png --n 16 --refine
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ANGLES = (None, 45.0, 90.0, 135.0, 180.0, 270.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="checkpoint (.pt)")
    ap.add_argument("collection", type=Path, nargs="?", help="collection folder with test.mat and images/ (gt/ "
                                                            "optional); or give --annotations")
    ap.add_argument("--annotations", type=Path, help="an annotation file instead of the collection's test.mat")
    ap.add_argument("--images", type=Path, help="its images folder (default: images/ beside the file)")
    ap.add_argument("--refine", action="store_true", help="fit each prediction to its photo first (cmr predict's "
                                                          "default) and show the target's outline on the input")
    ap.add_argument("-o", "--out", type=Path, required=True, help="the sheet (.png)")
    ap.add_argument("--n", type=int, default=8, help="images (default: 8)")
    ap.add_argument("--size", type=int, default=160, help="panel side in pixels (default: 160)")
    ap.add_argument("--title", default=None, help="a line over the sheet (default: the model's path)")
    a = ap.parse_args(argv)

    from PIL import Image, ImageDraw

    from cmr_cli.data.annotations import read_annotations
    from cmr_cli.predict.predictor import Predictor
    from cmr_cli.predict.preprocess import prepare_image
    from cmr_cli.evaluate import spike_share
    from cmr_cli.predict.views import render_views

    if a.annotations is None and a.collection is None:
        ap.error("give a collection folder or --annotations")
    ann = a.annotations or a.collection / "test.mat"
    images = a.images or (ann.parent / "images")
    if not ann.exists():
        print(f"error: {ann}: no test split here" if a.annotations is None else f"error: {ann}: no such file",
              file=sys.stderr)
        return 1
    recs = read_annotations(ann)
    picks = sorted({round(i * (len(recs) - 1) / max(a.n - 1, 1)) for i in range(a.n)})
    pr = Predictor.load(a.model, device="cpu")
    settings = None
    if a.refine:
        from cmr_cli.predict.refine import RefineSettings

        settings = RefineSettings()
        pr.mirror_scores = True  # as cmr predict does when it fits
    rows, spikes = [], []
    for i in picks:
        r = recs[i]
        x1, y1, x2, y2 = (float(v) - 1 for v in r.bbox)  # the files' boxes are 1-indexed
        path = images / r.rel_path
        crop = prepare_image(path, pr.crop_size, bbox=np.array([x1, y1, x2, y2]), view_size=a.size,
                             detail_size=256 if a.refine else None)
        view = crop.view
        if settings is not None:
            from cmr_cli.predict.refine import predict_fitted, prepare_fits
            from cmr_cli.predict.views import draw_outline

            [fit] = prepare_fits(pr, [crop], [path], size=settings.iou_size, view_sizes=[a.size])
            [pred] = predict_fitted(pr, [crop], [r.rel_path], [fit], settings)
            if fit.view_mask is not None:
                view = draw_outline(view, fit.view_mask)
        else:
            pred = pr.predict([crop], [r.rel_path])[0]
        spikes.append(spike_share(pred.verts, pred.faces))
        panels = [view] + render_views(pred, [(ang, "lambert", False) for ang in ANGLES], a.size)
        rows.append((i, panels))
    labels = ["input"] + ["predicted camera" if ang is None else f"{ang:+.0f} deg" for ang in ANGLES]
    P, gap, bar = a.size, 4, 16
    W = len(labels) * (P + gap) - gap
    top = 20
    sheet = Image.new("RGB", (W, top + bar + len(rows) * (P + gap)), "white")
    d = ImageDraw.Draw(sheet)
    d.text((4, 4), a.title or str(a.model), fill=(0, 0, 0))
    for k, lab in enumerate(labels):
        d.text((k * (P + gap) + 4, top + 2), lab, fill=(40, 40, 40))
    for j, (i, panels) in enumerate(rows):
        y = top + bar + j * (P + gap)
        for k, p in enumerate(panels):
            sheet.paste(Image.fromarray(np.asarray(p)).resize((P, P)), (k * (P + gap), y))
        d.text((4, y + 2), f"{'record' if a.annotations else 'test'} {i}", fill=(200, 0, 0))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(a.out)
    print(f"wrote {a.out} ({len(rows)} held-out images, views {', '.join(labels[1:])}; spike share median "
          f"{float(np.median(spikes)):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
