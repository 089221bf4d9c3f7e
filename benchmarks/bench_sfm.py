"""Benchmark `cmr sfm` and `cmr init-meanshape`: speed and accuracy against ground truth.

Usage::

    python benchmarks/bench_sfm.py                      # toy keypoints: 500 / 1500 / 6000 images
    python benchmarks/bench_sfm.py --synth DIR [DIR..]  # also score `cmr synth` folders
    python benchmarks/bench_sfm.py --make-synth 1500 --synth-seeds 1 2 3   # generate them first
    python benchmarks/bench_sfm.py --quick              # smaller, for a smoke run

Tables:

1. *toy*: the keypoint-only bird collection of :mod:`cmr_cli.sfm.toy` (no images, so any
   size is cheap), clean and with 20% of the visible keypoints dropped and 5% of the images
   given one grossly wrong keypoint. Wall and CPU seconds of :func:`run_sfm` (the CPU is
   shared on a busy machine: CPU seconds are the steadier figure), reprojection error (% of
   the bbox size, median / 90th percentile), rotation error against the true cameras
   (degrees, after the frame alignment, median / 90th pct), the frame-alignment angle, the
   mean-shape error (% of the shape's diameter) and the handedness.
2. *handedness*: right or wrong on each of several toy seeds.
3. *synth*: the same on `cmr synth` folders, train split by :func:`run_sfm`, test split by
   :func:`fit_cameras` against the train shape (`--shape`), each beside the *oracle*: the
   cameras fitted to the true template shape, the best any rigid-mean-shape method can do
   (the birds' shapes vary; a bird's posture is part of its true camera, see
   :mod:`cmr_cli.synth.bird`), and a verdict on the SfM targets: median rotation error at
   most 5 degrees clean and under 8 with the corruption, mean shape within 3%, the right
   handedness.
4. *init-meanshape*: seconds for the icosphere build (cold), the hull projection and the
   save.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from cmr_cli.data.category import load_category  # noqa: E402
from cmr_cli.sfm import fit_cameras, run_sfm, score_sfm  # noqa: E402
from cmr_cli.sfm.toy import make_toy_collection  # noqa: E402

console = Console(width=150)
CUB = load_category("cub")


def _timed(fn, *a, **k):
    t, c = time.perf_counter(), time.process_time()
    out = fn(*a, **k)
    return out, time.perf_counter() - t, time.process_time() - c


def _row(name, n, res, wall, cpu, sc):
    err = res.error[res.valid]
    return [name, str(n), f"{wall:.2f}", f"{cpu:.2f}", f"{100 * np.median(err):.2f} / {100 * np.percentile(err, 90):.2f}",
            f"{sc.rot_median:.2f} / {sc.rot_p90:.2f}", f"{sc.align_angle:.2f}", f"{100 * sc.shape_error:.2f}",
            "right" if sc.handedness_ok else "[red]WRONG[/]"]


def _table(title, first="collection"):
    t = Table(title=title, title_justify="left")
    for c in (first, "images", "wall s", "cpu s", "reproj % med / p90", "rot err deg med / p90",
              "frame deg", "shape err %", "handedness"):
        t.add_column(c, justify="right" if c not in (first, "handedness") else "left")
    return t


def bench_toy(sizes):
    t = _table("toy keypoint collections (run_sfm)")
    for n in sizes:
        for label, kw in (("clean", {}), ("drop 20% + outliers 5%", dict(drop=0.2, outlier_frac=0.05))):
            col = make_toy_collection(n, seed=100 + n, **kw)
            res, wall, cpu = _timed(run_sfm, col.keypoints, col.bbox, CUB)
            sc = score_sfm(res.rot, res.S, col.rot, col.mean_keypoints3d, res.valid)
            t.add_row(*_row(label, n, res, wall, cpu, sc))
    console.print(t)


def bench_handedness(seeds, n):
    t = Table(title=f"handedness on toy seeds ({n} images, 10% dropped, 3% outliers)", title_justify="left")
    for c in ("seed", "vote", "mirrored by the vote", "handedness", "shape err %", "rot err med"):
        t.add_column(c)
    wrong = 0
    for s in seeds:
        col = make_toy_collection(n, seed=s, drop=0.1, outlier_frac=0.03)
        res = run_sfm(col.keypoints, col.bbox, CUB)
        sc = score_sfm(res.rot, res.S, col.rot, col.mean_keypoints3d, res.valid)
        wrong += not sc.handedness_ok
        t.add_row(str(s), f"{res.handedness:+.2f}", str(res.mirrored), "right" if sc.handedness_ok else "[red]WRONG[/]",
                  f"{100 * sc.shape_error:.2f}", f"{sc.rot_median:.2f}")
    console.print(t)
    console.print(f"handedness wrong on {wrong} of {len(seeds)} seeds")


def _load_split(folder: Path, split: str):
    from cmr_cli.data.annotations import read_annotations

    anns = read_annotations(folder / f"{split}.mat", 15, with_masks=False)
    kp = np.stack([a.keypoints0() for a in anns])
    bb = np.stack([a.bbox0() for a in anns])
    return kp, bb, dict(np.load(folder / "gt" / f"{split}.npz"))


def corrupt(kp, bb, rng, drop=0.2, outliers=0.05):
    """Drop ``drop`` of the visible keypoints; move one keypoint of ``outliers`` of the
    images by 0.4 bbox sizes (a grossly wrong annotation)."""
    bad = kp.copy()
    vis = bad[..., 2] > 0
    bad[vis & (rng.random(vis.shape) < drop)] = 0.0
    size = np.maximum(bb[:, 2] - bb[:, 0] + 1, bb[:, 3] - bb[:, 1] + 1)
    for i in rng.choice(len(bad), size=max(1, int(round(outliers * len(bad)))), replace=False):
        ks = np.flatnonzero(bad[i, :, 2] > 0)
        if len(ks):
            k = rng.choice(ks)
            bad[i, k, :2] += rng.choice([-1, 1], 2) * 0.4 * size[i]
    return bad


def _verdict(name, clean, corrupt):
    ok = (clean.rot_median <= 5.0 and corrupt.rot_median < 8.0 and clean.shape_error <= 0.03
          and clean.handedness_ok and corrupt.handedness_ok)
    word = "meets" if ok else "[red]MISSES[/]"
    return (f"{name}: {word} the SfM targets (median rotation {clean.rot_median:.2f} <= 5 deg clean, "
            f"{corrupt.rot_median:.2f} < 8 deg corrupted; shape {100 * clean.shape_error:.2f}% <= 3%; "
            f"handedness {'right' if clean.handedness_ok and corrupt.handedness_ok else 'WRONG'})")


def bench_synth(folders):
    t = _table("cmr synth collections (train: run_sfm; test: fit_cameras on the train shape)", "split")
    verdicts = []
    o = Table(title="oracle: cameras fitted to the TRUE template shape (the floor for a rigid mean shape)",
              title_justify="left")
    for c in ("split", "rot err deg med / p90", "sfm minus oracle (median)"):
        o.add_column(c)
    for f in folders:
        f = Path(f)
        kp, bb, gt = _load_split(f, "train")
        res, wall, cpu = _timed(run_sfm, kp, bb, CUB)
        sc = score_sfm(res.rot, res.S, gt["rot"], gt["mean_keypoints3d"], res.valid)
        t.add_row(*_row(f"{f.name}/train", len(kp), res, wall, cpu, sc))
        orc = fit_cameras(kp, bb, gt["mean_keypoints3d"])
        so = score_sfm(orc.rot, orc.S, gt["rot"], gt["mean_keypoints3d"], orc.valid)
        o.add_row(f"{f.name}/train", f"{so.rot_median:.2f} / {so.rot_p90:.2f}", f"{sc.rot_median - so.rot_median:+.2f}")
        bad = corrupt(kp, bb, np.random.default_rng(0))
        rb, wall, cpu = _timed(run_sfm, bad, bb, CUB)
        sb = score_sfm(rb.rot, rb.S, gt["rot"], gt["mean_keypoints3d"], rb.valid)
        t.add_row(*_row(f"{f.name}/train drop 20% + outliers 5%", len(kp), rb, wall, cpu, sb))
        o.add_row(f"{f.name}/train drop 20% + outliers 5%", "(clean oracle above)",
                  f"{sb.rot_median - so.rot_median:+.2f}")
        verdicts.append(_verdict(f"{f.name}/train", sc, sb))
        if (f / "test.mat").is_file():
            kpt, bbt, gtt = _load_split(f, "test")
            rt, wall, cpu = _timed(fit_cameras, kpt, bbt, res.S)
            st = score_sfm(rt.rot, rt.S, gtt["rot"], gtt["mean_keypoints3d"], rt.valid)
            t.add_row(*_row(f"{f.name}/test --shape", len(kpt), rt, wall, cpu, st))
            orc = fit_cameras(kpt, bbt, gtt["mean_keypoints3d"])
            so = score_sfm(orc.rot, orc.S, gtt["rot"], gtt["mean_keypoints3d"], orc.valid)
            o.add_row(f"{f.name}/test", f"{so.rot_median:.2f} / {so.rot_p90:.2f}",
                      f"{st.rot_median - so.rot_median:+.2f}")
    console.print(t)
    console.print(o)
    for v in verdicts:
        console.print(v)


def bench_meanshape():
    from cmr_cli.mesh import _symmetric_icosphere_cached
    from cmr_cli.sfm.meanshape import init_meanshape, save_meanshape
    from cmr_cli.sfm.toy import bird_mean_shape

    _symmetric_icosphere_cached.cache_clear()
    S = bird_mean_shape()
    ms, cold, _ = _timed(init_meanshape, S, 3)
    _, warm, _ = _timed(init_meanshape, S, 3)
    with tempfile.TemporaryDirectory() as d:
        _, save, _ = _timed(save_meanshape, Path(d) / "m.npz", ms)
    t = Table(title="init-meanshape (subdivision 3: 642 vertices)", title_justify="left")
    for c in ("cold (icosphere build + hull)", "warm (hull only)", "save .npz", "total cold"):
        t.add_column(c)
    t.add_row(f"{cold:.3f} s", f"{warm:.3f} s", f"{save:.3f} s", f"{cold + save:.3f} s")
    console.print(t)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=[500, 1500, 6000])
    ap.add_argument("--seeds", type=int, nargs="*", default=list(range(10)))
    ap.add_argument("--synth", nargs="*", default=[], help="cmr synth folders to score")
    ap.add_argument("--make-synth", type=int, default=0, metavar="N",
                    help="generate synth folders with N train (N/5 test) images at 64 px first")
    ap.add_argument("--synth-seeds", type=int, nargs="*", default=[1])
    ap.add_argument("--synth-dir", default=None, help="where --make-synth writes (default: a temp dir)")
    ap.add_argument("--quick", action="store_true", help="500 and 1500 images, 4 seeds")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.seeds = [500, 1500], args.seeds[:4]
    import scipy.spatial  # noqa: F401  (imports out of the timings)

    run_sfm(*[make_toy_collection(30, seed=0).__dict__[k] for k in ("keypoints", "bbox")], CUB)  # warm up
    bench_toy(args.sizes)
    bench_handedness(args.seeds, 300)
    folders = list(args.synth)
    if args.make_synth:
        from cmr_cli.synth import generate

        root = Path(args.synth_dir or tempfile.mkdtemp(prefix="bench_sfm_"))
        for s in args.synth_seeds:
            out = root / f"synth_seed{s}"
            if not (out / "train.mat").is_file():
                console.print(f"generating {out} ({args.make_synth} train images) ...")
                generate(out, args.make_synth, max(1, args.make_synth // 5), image_size=64, seed=s, force=True)
            folders.append(out)
    if folders:
        bench_synth(folders)
    bench_meanshape()


if __name__ == "__main__":
    main()
