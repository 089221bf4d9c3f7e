"""``cmr predict --refine`` against the one pass, on real photos with boxes and keypoints.

The photos are not part of the project: the script takes a folder in the CMR release's
CUB layout (``val_cub_cleaned.mat``, ``release_sfm_val.mat``, ``images/``; see
``bench_real.py``) and does nothing when it is missing. Every photo is cropped at its box
(``--bbox``, as the release crops), then predicted by each row's method through the same
library code as ``cmr predict``:

- ``one pass``: the network;
- ``one pass, mirrored scores``: the anchor chosen by the scores of the photo and its
  mirror averaged (``--mirror-scores``);
- ``refined``: ``--refine`` with its defaults (the target is GrabCut's mask from the box);
- ``refined, keypoints``: ``--refine --keypoints`` with the annotated keypoints (a check of
  the fit, not of generalisation: the scored keypoints are given).

Scores per row: PCK@0.1 / 0.15 through the predicted camera (the release's definition);
the rotation against the release's SfM cameras after one global rotation between the
frames (median, share under 30 and over 90 degrees); the mask IoU of the mesh's hard
silhouette (256 px crop) with the ``cmr masks`` mask of the photo (GrabCut seeded by the
box *and the annotated keypoints*: a better mask than the fit's own target, which has only
the box); the spike share of the meshes (``cmr_cli.evaluate.spike_share``); seconds per
photo (the fit, its GrabCut and the network; one image at a time).

    python benchmarks/bench_refine.py SAMPLE [--split val] [--model CKPT] [--limit N]
        [--steps 40] [--sheet SHEET.png] [--json ROWS.json] [--threads 1] [--rows 1,3]
        [--set NAME=VALUE ...]

``--rows`` picks rows by number; ``--set`` changes a field of
``cmr_cli.predict.refine.RefineSettings`` for the refined rows (how the defaults were chosen).

``--sheet`` writes one-pass and refined previews of 8 photos spread over the split, side
by side, the refined one with the target's outline.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROWS = ("one pass", "one pass, mirrored scores", "refined", "refined, mirrored scores", "refined, keypoints")


def judge_masks(recs, images: Path, cache: Path | None) -> list[np.ndarray]:
    """The ``cmr masks`` mask of each record (box and annotated keypoints), cached in ``cache``."""
    from cmr_cli.data.images import load_image
    from cmr_cli.data.masks import make_mask

    if cache is not None and cache.is_file():
        with np.load(cache) as z:
            return [z[f"m{i}"] for i in range(len(recs))]
    out = []
    for r in recs:
        kp = np.asarray(r.parts, np.float64).T.copy()
        kp[:, :2] -= 1.0
        out.append(make_mask(load_image(images / r.rel_path), np.array([float(v) - 1 for v in r.bbox]), kp).mask)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cache, **{f"m{i}": m for i, m in enumerate(out)})
    return out


def keypoints_json(r, names: list[str], path: Path) -> Path:
    """The record's visible keypoints as a ``--keypoints`` file (0-indexed pixels)."""
    kp = np.asarray(r.parts, np.float64).T
    doc = {n: [float(x) - 1.0, float(y) - 1.0] for n, (x, y, v) in zip(names, kp) if v > 0}
    path.write_text(json.dumps(doc))
    return path


def run(sample: Path, split: str, model: Path | None, limit: int | None, steps: int, work: Path,
        sheet: Path | None, rows: tuple[str, ...] = ROWS, overrides: dict | None = None) -> list[dict]:
    import torch

    from cmr_cli.camera import quat_to_rotmat
    from cmr_cli.data.annotations import read_annotations, read_sfm
    from cmr_cli.evaluate import align_rotations, pck, rotation_errors, share_under, spike_share
    from cmr_cli.predict.predictor import Predictor
    from cmr_cli.predict.preprocess import prepare_image
    from cmr_cli.predict.refine import RefineSettings, crop_mask, fit_target, predict_fitted
    from cmr_cli.predict.result import image_to_crop
    from cmr_cli.render.renderer import RasterRenderer, to_render_ndc

    ann, sfm_file, images = sample / f"{split}_cub_cleaned.mat", sample / f"release_sfm_{split}.mat", sample / "images"
    recs = read_annotations(ann)
    sfm = read_sfm(sfm_file, len(recs))
    idx = list(range(len(recs)))
    if limit:
        idx = sorted({round(i * (len(recs) - 1) / max(limit - 1, 1)) for i in range(limit)})
    pr = Predictor.load(model, device="cpu")
    judges = judge_masks(recs, images, work / f"judge_{split}.npz")
    settings = RefineSettings(steps=steps, **(overrides or {}))
    rend = RasterRenderer()
    acc = {k: {"kp": [], "gt": [], "R": [], "Rs": [], "iou": [], "spike": [], "sec": []} for k in rows}
    sheet_rows = []
    sheet_pick = set(np.linspace(0, len(idx) - 1, 8).round().astype(int).tolist()) if sheet else set()
    for n, i in enumerate(idx):
        r = recs[i]
        box = np.array([float(v) - 1 for v in r.bbox])
        path = images / r.rel_path
        kp = np.asarray(r.parts, np.float64).T.copy()
        kp[:, :2] -= 1.0
        for row in rows:
            t0 = time.perf_counter()
            crop = prepare_image(path, pr.crop_size, bbox=box, detail_size=256,
                                 view_size=256 if n in sheet_pick else None)
            pr.mirror_scores = "mirrored" in row
            if row.startswith("refined"):
                kf = keypoints_json(r, pr.keypoint_names, work / "kp.json") if "keypoints" in row else None
                fit = fit_target(path, crop, None, kf, pr.keypoint_names, settings.iou_size,
                                 256 if n in sheet_pick else None)
                [pred] = predict_fitted(pr, [crop], [str(path)], [fit], settings)
            else:
                fit = None
                [pred] = pr.predict([crop], [str(path)])
            sec = time.perf_counter() - t0
            a = acc[row]
            a["kp"].append(image_to_crop(pred.kp2d, pred.crop))
            a["gt"].append(np.concatenate([image_to_crop(kp[:, :2], pred.crop), (kp[:, 2:] > 0)], 1))
            a["R"].append(quat_to_rotmat(torch.from_numpy(pred.cam[3:7]).double()).numpy())
            a["Rs"].append(sfm.rot[i])
            judge = crop_mask(judges[i], crop.box, 256) > 0.5
            with torch.no_grad():
                cov = rend.coverage(to_render_ndc(torch.from_numpy(pred.verts)[None], torch.from_numpy(pred.cam)[None],
                                                  256), torch.from_numpy(pred.faces), 256)[0].numpy() > 0.5
            union = (cov | judge).sum()
            a["iou"].append(float((cov & judge).sum() / union) if union else 1.0)
            a["spike"].append(spike_share(pred.verts, pred.faces))
            a["sec"].append(sec)
            if n in sheet_pick and row in ("one pass", "refined"):
                from cmr_cli.predict.views import preview_image

                im = preview_image(pred, crop.view, outline=None if fit is None else fit.view_mask)
                sheet_rows.append(np.asarray(im.convert("RGB")))
        print(f"\r{n + 1}/{len(idx)}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    out = []
    for row in rows:
        a = acc[row]
        p = pck(np.stack(a["kp"]), np.stack(a["gt"]))
        Rp, Rs = np.stack(a["R"]), np.stack(a["Rs"])
        e = rotation_errors(Rp, Rs @ align_rotations(Rp, Rs, "the SfM cameras").sim.R)
        out.append({"row": row, "images": len(idx), "pck@0.1": float(p.mean[0]), "pck@0.15": float(p.mean[1]),
                    "rot_median_deg": float(np.median(e)), "under_30": share_under(e, 30.0),
                    "over_90": float(np.mean(e > 90.0)), "iou": float(np.mean(a["iou"])),
                    "spike": float(np.median(a["spike"])), "seconds": float(np.median(a["sec"])),
                    "steps": steps if row.startswith("refined") else 0})
    if sheet and sheet_rows:
        from PIL import Image

        w = max(x.shape[1] for x in sheet_rows)
        h = sum(x.shape[0] for x in sheet_rows)
        canvas = Image.new("RGB", (w, h), "white")
        y = 0
        for x in sheet_rows:
            canvas.paste(Image.fromarray(x), (0, y))
            y += x.shape[0]
        sheet.parent.mkdir(parents=True, exist_ok=True)
        canvas.save(sheet)
        print(f"wrote {sheet}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sample", type=Path, help="folder in the release's CUB layout (see the module doc)")
    ap.add_argument("--split", default="val", choices=("val", "train"))
    ap.add_argument("--model", type=Path, help="checkpoint (default: cmr predict's)")
    ap.add_argument("--limit", type=int, help="score this many photos spread over the split (default: all)")
    ap.add_argument("--steps", type=int, default=40, help="--refine-steps")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--work", type=Path, help="folder for the cached cmr masks masks (default: a temporary one)")
    ap.add_argument("--rows", help="comma-separated row numbers to run (1-5, the order of the table; default all)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a RefineSettings field for the refined rows (repeatable), e.g. --set lr=0.01")
    ap.add_argument("--sheet", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if not ((a.sample / f"{a.split}_cub_cleaned.mat").is_file() and (a.sample / "images").is_dir()):
        print(f"skipped: {a.sample} is not a sample in the release's CUB layout")
        return 0
    import tempfile

    import torch

    torch.set_num_threads(a.threads)
    with tempfile.TemporaryDirectory() as tmp:
        work = a.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        pick = ROWS if not a.rows else tuple(ROWS[int(k) - 1] for k in a.rows.split(","))
        over = {}
        for item in a.set:
            k, _, v = item.partition("=")
            over[k] = int(v) if v.lstrip("-").isdigit() else float(v)
        rows = run(a.sample, a.split, a.model, a.limit, a.steps, work, a.sheet, pick, over)
    print("| method | photos | PCK@0.1 | PCK@0.15 | rotation median | under 30 | over 90 | IoU (cmr masks) | spike "
          "| steps | s / photo |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['row']} | {r['images']} | {r['pck@0.1']:.3f} | {r['pck@0.15']:.3f} | {r['rot_median_deg']:.1f} | "
              f"{100 * r['under_30']:.0f}% | {100 * r['over_90']:.0f}% | {r['iou']:.3f} | {r['spike']:.3f} | "
              f"{r['steps']} | {r['seconds']:.2f} |")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
