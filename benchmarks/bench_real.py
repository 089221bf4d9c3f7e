"""Real-photo benchmark: a checkpoint on real CUB photos with boxes and keypoints, and the
recipe that trains the photo model.

The photos are not part of the project (CUB-200-2011 is for non-commercial research): the
script takes a folder in the CMR release's layout (``train_cub_cleaned.mat``,
``val_cub_cleaned.mat``, ``images/``, and the release's own SfM cameras
``release_sfm_{train,val}.mat``) and does nothing when it is missing. Without masks, as
such a sample comes, the scores are the ones that need none:

- PCK@0.1 and PCK@0.15 of the predicted keypoints through the predicted camera (the
  release's definition: the error over the box's larger side, per keypoint over the images
  where it is visible, then over the keypoints);
- the predicted camera's rotation against the release's SfM cameras of the same photos
  after one global rotation between the two frames: the median and the share under 30
  degrees;
- the spike share of the predicted meshes (``cmr_cli.evaluate.spike_share``, a mean over
  the photos), the one 3D score that needs no ground truth.

Everything runs through the ``cmr`` command line in subprocesses, so a row is what a user
gets from the same commands::

    # score a checkpoint on the val split and write a contact sheet of 16 previews
    python benchmarks/bench_real.py SAMPLE --model models/synth-birds-cpu.pt --sheet sheet.png

    # the recipe of the photo model: masks from the boxes and keypoints (cmr masks), the
    # topology's mean shape, then cmr train --init from the synthetic model, then the score
    python benchmarks/bench_real.py SAMPLE --train --init models/synth-birds-cpu.pt \\
        --minutes 30 --seed 0 --work /tmp/real --sheet sheet.png

    # the shipped photo model's recipe exactly: the shape settings of its day
    python benchmarks/bench_real.py SAMPLE --train --minutes 40 --threads 1 --seed 0 \\
        -- --shape-smoothing 0 --weight normal=0

``--split val`` (default) or ``train`` picks the annotation file scored; ``--json`` writes
the row.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def cmr(*args: str, threads: int | None = None, log: Path | None = None) -> None:
    """Run ``python -m cmr_cli ARGS``; stop with its output on failure."""
    env = dict(os.environ)
    if threads:
        env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out = open(log, "w") if log else subprocess.PIPE
    r = subprocess.run([sys.executable, "-m", "cmr_cli", *args], stdout=out, stderr=subprocess.STDOUT, env=env,
                       text=True)
    if r.returncode != 0:
        tail = Path(log).read_text()[-2000:] if log else r.stdout[-2000:]
        sys.exit(f"cmr {' '.join(args[:2])} failed:\n{tail}")


def sample_files(sample: Path, split: str) -> tuple[Path, Path, Path]:
    ann, sfm = sample / f"{split}_cub_cleaned.mat", sample / f"release_sfm_{split}.mat"
    return ann, sfm, sample / "images"


def score(model: Path, sample: Path, split: str, work: Path) -> dict:
    """``cmr evaluate`` on the split with the release's SfM cameras: the row's figures."""
    ann, sfm, images = sample_files(sample, split)
    js = work / f"eval_{split}_{os.getpid()}.json"  # two runs may share a --work folder
    cmr("evaluate", str(model), "--annotations", str(ann), "--images", str(images), "--sfm", str(sfm),
        "--json", str(js), "--max-3d", "0")
    res = json.loads(js.read_text())
    row = res["grid"]["full/pred"]
    rot = res.get("rotation_vs_sfm", {})
    return {"images": row["num_images"], "pck@0.1": row["pck@0.1"], "pck@0.15": row["pck@0.15"],
            "rot_median_deg": rot.get("median_deg"), "rot_under_30": rot.get("share_under_30deg"),
            "rot_over_90": rot.get("share_over_90deg"),
            "train_steps": res.get("train_steps")}


def predicted_spike(model: Path, sample: Path, split: str) -> float:
    """The mean spike share (``cmr_cli.evaluate.spike_share``) of the meshes the model
    predicts for the split's photos, cropped by their boxes: the one 3D score that needs no
    ground truth."""
    import numpy as np

    from cmr_cli.data.annotations import read_annotations
    from cmr_cli.evaluate import spike_share
    from cmr_cli.predict.predictor import Predictor
    from cmr_cli.predict.preprocess import prepare_image

    ann, _, images = sample_files(sample, split)
    recs = read_annotations(ann)
    pr = Predictor.load(model, device="cpu")
    shares = []
    for start in range(0, len(recs), 16):
        part = recs[start:start + 16]
        crops = [prepare_image(images / r.rel_path, pr.crop_size,
                               bbox=np.array([float(v) - 1 for v in r.bbox]))  # the files' boxes are 1-indexed
                 for r in part]
        for p in pr.predict(crops, [r.rel_path for r in part]):
            shares.append(spike_share(p.verts, p.faces))
    return float(np.mean(shares))


def contact_sheet(model: Path, sample: Path, split: str, out: Path, n: int = 16) -> None:
    """``cmr predict --bbox --preview`` of ``n`` images spread evenly over the split, one row
    each, stacked into one PNG for a person to look at."""
    from PIL import Image

    from cmr_cli.data.annotations import read_annotations

    ann, _, images = sample_files(sample, split)
    recs = read_annotations(ann)
    picks = sorted({round(i * (len(recs) - 1) / max(n - 1, 1)) for i in range(n)})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, i in enumerate(picks):
            r = recs[i]
            x1, y1, x2, y2 = (float(v) - 1 for v in r.bbox)  # the files' boxes are 1-indexed
            p = Path(tmp) / f"{k:02d}.png"
            cmr("predict", str(images / r.rel_path), "--model", str(model), "--bbox", f"{x1:g},{y1:g},{x2:g},{y2:g}",
                "--preview", str(p), "-o", str(Path(tmp) / f"{k:02d}.npz"), "--no-refine")
            rows.append(Image.open(p).convert("RGB"))
    w = max(im.width for im in rows)
    sheet = Image.new("RGB", (w, sum(im.height for im in rows)), "white")
    y = 0
    for im in rows:
        sheet.paste(im, (0, y))
        y += im.height
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    print(f"wrote {out} ({len(rows)} previews of the {split} split)")


def merged_split(sample: Path, work: Path) -> tuple[Path, Path]:
    """``work/trainval_cub.mat`` and ``work/release_sfm_trainval.mat``: the train records
    and then the val records, with their SfM cameras in the same order (the release's two
    SfM files share one mean shape ``S``, so one frame), for a model trained on both."""
    import numpy as np

    from cmr_cli.data.annotations import SfmAnnotations, read_annotations, read_sfm, write_annotations, write_sfm

    ann, sfm = work / "trainval_cub.mat", work / "release_sfm_trainval.mat"
    if not (ann.is_file() and sfm.is_file()):
        (a_t, s_t, _), (a_v, s_v, _) = sample_files(sample, "train"), sample_files(sample, "val")
        st, sv = read_sfm(s_t), read_sfm(s_v)
        if st.S is not None and sv.S is not None and not np.allclose(st.S, sv.S):
            sys.exit(f"{s_t} and {s_v} have different mean shapes S: their cameras are in other frames")

        def cat(name):
            a, b = getattr(st, name), getattr(sv, name)
            return None if a is None or b is None else np.concatenate([a, b])

        write_annotations(ann, read_annotations(a_t) + read_annotations(a_v))
        write_sfm(sfm, SfmAnnotations(rot=cat("rot"), scale=cat("scale"), trans=cat("trans"), S=st.S,
                                      conv_tri=st.conv_tri, error=cat("error"), valid=cat("valid")))
    return ann, sfm


def train(sample: Path, init: Path, work: Path, minutes: float, seed: int, threads: int | None,
          extra: list[str], train_on: str = "train") -> tuple[Path, float]:
    """The photo model's recipe: masks, the topology's mean shape, ``cmr train --init``;
    ``train_on`` ``train+val`` trains on both splits (:func:`merged_split`)."""
    ann, sfm, images = sample_files(sample, "train")
    work.mkdir(parents=True, exist_ok=True)
    ms = work / "meanshape.npz"
    if not ms.is_file():  # the train split's SfM mean shape, for either choice
        cmr("init-meanshape", str(sfm), "-o", str(ms))
    tag = "train"
    if train_on == "train+val":
        ann, sfm = merged_split(sample, work)
        tag = "trainval"
    masks = work / f"{tag}_masks.mat"
    if not masks.is_file():
        cmr("masks", str(ann), "--images", str(images), "-o", str(masks), "--preview", str(work / f"{tag}_masks.png"))
    run = work / f"run_s{seed}" if tag == "train" else work / f"run_{tag}_s{seed}"
    t0 = time.time()
    if not (run / "latest.pt").is_file():
        cmr("train", "--out", str(run), "--annotations", str(masks), "--images", str(images), "--sfm", str(sfm),
            "--meanshape", str(ms), "--category", "cub", "--init", str(init), "--max-minutes", f"{minutes:g}",
            "--seed", str(seed), *extra, threads=threads, log=work / f"{run.name}.log")
    return run / "latest.pt", (time.time() - t0) / 60


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sample", type=Path, help="folder in the release's CUB layout (see the module doc)")
    ap.add_argument("--model", type=Path, help="checkpoint to score (without --train)")
    ap.add_argument("--split", default="val", choices=("val", "train"))
    ap.add_argument("--sheet", type=Path, help="write a contact sheet of 16 previews here (.png)")
    ap.add_argument("--train", action="store_true", help="train the photo model first (the recipe)")
    ap.add_argument("--init", type=Path, default=ROOT / "models" / "synth-birds-cpu.pt")
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, help="OMP threads of the training (default: all)")
    ap.add_argument("--work", type=Path, help="folder for the recipe's files (default: a temporary one)")
    ap.add_argument("--train-on", choices=("train", "train+val"), default="train",
                    help="the splits --train trains on (train+val: a final model; its val scores are then "
                         "scores on its own training photos)")
    ap.add_argument("--json", type=Path)
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []  # more `cmr train` options, after --
    a = ap.parse_args(argv[:argv.index("--")] if "--" in argv else argv)
    a.extra = extra
    ann, sfm, images = sample_files(a.sample, a.split)
    if not (ann.is_file() and sfm.is_file() and images.is_dir()):
        print(f"skipped: {a.sample} is not a sample in the release's CUB layout (no {ann.name}, {sfm.name} "
              "or images/)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        work = a.work or Path(tmp)
        minutes = None
        if a.train:
            model, minutes = train(a.sample, a.init, work, a.minutes, a.seed, a.threads, a.extra, a.train_on)
            if a.train_on != "train" and a.split == "val":
                print("note: the model was trained on the val photos too: its val scores are training scores")
        elif a.model is None:
            ap.error("give --model CKPT, or --train")
        else:
            model = a.model
        work.mkdir(parents=True, exist_ok=True)
        row = {"model": str(model), "split": a.split, **score(model, a.sample, a.split, work),
               "spike": predicted_spike(model, a.sample, a.split)}
        if minutes is not None:
            row.update(seed=a.seed, minutes=round(minutes, 1), init=str(a.init), train_on=a.train_on)
        print("| model | split | images | PCK@0.1 | PCK@0.15 | rotation median | under 30 deg | over 90 deg | spike "
              "| steps | minutes | seed |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        rot = row["rot_median_deg"]
        rot_s = "-" if rot is None else f"{rot:.1f}"
        under_s, over_s = ("-" if v is None else f"{100 * v:.0f}%" for v in (row["rot_under_30"], row["rot_over_90"]))
        print(f"| {model} | {a.split} | {row['images']} | {row['pck@0.1']:.3f} | {row['pck@0.15']:.3f} | "
              f"{rot_s} | {under_s} | {over_s} | {row['spike']:.3f} | {row['train_steps']} | "
              f"{row.get('minutes', '-')} | {row.get('seed', '-')} |")
        if a.json:
            a.json.write_text(json.dumps(row, indent=2) + "\n")
        if a.sheet:
            contact_sheet(model, a.sample, a.split, a.sheet)
    return 0


if __name__ == "__main__":
    sys.exit(main())
