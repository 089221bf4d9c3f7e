"""Quality benchmark: synth -> sfm -> init-meanshape -> train -> evaluate, over seeds.

For one category it makes (or reuses) a synthetic collection, runs structure from motion
and the initial mean shape, trains one model per seed with ``--preset cpu`` (plus any
extra ``cmr train`` options), two 1-thread trainings side by side (the efficient way on a
2-core machine), scores each on the held-out split with ``cmr evaluate``, and prints one
row per seed and the median over seeds:

    python benchmarks/bench_quality.py --category cub --n-train 2000 --n-test 300 \\
        --data-seed 7 --seeds 0 1 2 --minutes 60 --work /tmp/q_birds

Columns: training steps and minutes; the predicted camera's median rotation error (after
the frame alignment ``cmr evaluate`` fits) and the share of images under 30 degrees; mask
IoU and PCK@0.1 through the predicted camera for the full model and the mean shape;
Chamfer distance of the full model and the mean shape; the SfM camera's median rotation
error; then the 3D scores of docs/learning.md, "The 3D scores": voxel IoU and F-score at 2%
of the full model and the mean shape, the spike share of the full model, the mean shape
and the true meshes (resampled to the model's vertex count where evaluate gives that),
the median extent ratios along x / y / z and along the true camera's depth. ``--json`` writes every row. Everything runs through the ``cmr`` command line in
subprocesses, so a row is exactly what a user gets from the same commands. A seed whose
run has an ``eval.json`` is not trained again; ``--rescore`` scores finished runs again
with today's ``cmr evaluate`` (since commit 4e1c3a4, 2026-12-17, it scores the mesh's hard silhouette, where
it scored the soft one before; docs/learning.md, "What mask IoU can reach").
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

CATEGORY_SYNTH = {"cub": "bird", "bird": "bird", "aeroplane": "aeroplane", "car": "car"}


def cmr(*args: str, log: Path | None = None, threads: int | None = None) -> subprocess.Popen:
    """Start ``python -m cmr_cli ARGS`` (stdout/stderr to ``log``)."""
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(threads)
    out = open(log, "w") if log is not None else subprocess.DEVNULL
    return subprocess.Popen([sys.executable, "-m", "cmr_cli", *args], stdout=out, stderr=subprocess.STDOUT,
                            env=env)


def run(*args: str, log: Path | None = None, threads: int | None = None) -> None:
    p = cmr(*args, log=log, threads=threads)
    if p.wait() != 0:
        raise SystemExit(f"failed: cmr {' '.join(args)} (see {log})")


def prepare(work: Path, category: str, n_train: int, n_test: int, data_seed: int) -> Path:
    """The collection folder with sfm_train/sfm_test/meanshape_train (made once)."""
    data = work / f"data_{category}_{n_train}_{n_test}_s{data_seed}"
    if not (data / "meanshape_train.npz").exists():
        work.mkdir(parents=True, exist_ok=True)
        synth = ["synth", str(data), "--n-train", str(n_train), "--n-test", str(n_test), "--seed", str(data_seed),
                 "--force"]
        cat = CATEGORY_SYNTH.get(category, category)
        if cat != "bird":
            synth += ["--category", cat]
        run(*synth, log=work / f"{data.name}_synth.log")
        run("sfm", str(data / "train.mat"), log=work / f"{data.name}_sfm_train.log")
        run("sfm", str(data / "test.mat"), "--shape", str(data / "sfm_train.mat"), log=work / f"{data.name}_sfm_test.log")
        run("init-meanshape", str(data / "sfm_train.mat"), log=work / f"{data.name}_meanshape.log")
    return data


def last_step(run_dir: Path) -> tuple[int, float]:
    """(last logged step, training minutes at it) from the run's metrics.jsonl."""
    steps, secs = 0, 0.0
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            r = json.loads(line)
            if r.get("type") == "step":
                steps, secs = int(r["step"]), float(r["time"])
    return steps, secs / 60.0


def row_of(res: dict, steps: int, minutes: float, seed: int) -> dict:
    g, rot, s3 = res["grid"], res.get("rotation", {}), res.get("shape3d", {})
    return {
        "seed": seed, "steps": steps, "minutes": round(minutes, 1),
        "rot_median": rot.get("median_deg"), "under30": rot.get("share_under_30deg"),
        "iou_full": g["full/pred"]["mean_iou"], "iou_mean": g["mean/pred"]["mean_iou"],
        "pck_full": g["full/pred"]["pck@0.1"], "pck_mean": g["mean/pred"]["pck@0.1"],
        "chamfer_full": s3.get("full", {}).get("chamfer"), "chamfer_mean": s3.get("mean", {}).get("chamfer"),
        "rot_sfm": rot.get("median_deg_sfm"),
        "vox_full": _get(s3, "full", "voxel_iou"), "vox_mean": _get(s3, "mean", "voxel_iou"),
        "f2_full": _get(s3, "full", "fscore@0.02"), "f2_mean": _get(s3, "mean", "fscore@0.02"),
        "spike_full": _get(s3, "full", "spike"), "spike_mean": _get(s3, "mean", "spike"),
        "spike_gt": _get(s3, "gt", "spike_resampled") or _get(s3, "gt", "spike"),
        "ext_xyz": _get(s3, "full", "extent_ratio"), "ext_depth": (_get(s3, "full", "extent_ratio_view") or [None] * 3)[2],
    }


def _get(d: dict, *keys):
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


COLS = [("seed", "{}"), ("steps", "{}"), ("minutes", "{:.1f}"), ("rot_median", "{:.1f}"), ("under30", "{:.0%}"),
        ("iou_full", "{:.3f}"), ("iou_mean", "{:.3f}"), ("pck_full", "{:.3f}"), ("pck_mean", "{:.3f}"),
        ("chamfer_full", "{:.4f}"), ("chamfer_mean", "{:.4f}"), ("rot_sfm", "{:.1f}"),
        ("vox_full", "{:.3f}"), ("vox_mean", "{:.3f}"), ("f2_full", "{:.3f}"), ("f2_mean", "{:.3f}"),
        ("spike_full", "{:.3f}"), ("spike_mean", "{:.3f}"), ("spike_gt", "{:.3f}"), ("ext_xyz", "{:.2f}"),
        ("ext_depth", "{:.2f}")]


def fmt(v, f):
    if isinstance(v, (list, tuple)):
        return "/".join(fmt(x, f) for x in v)
    return "-" if v is None else f.format(v)


def _median(values: list):
    """The median of numbers, or per position of equal-length lists."""
    if isinstance(values[0], (list, tuple)):
        return [statistics.median(col) for col in zip(*values)]
    return statistics.median(values)


def print_table(category: str, rows: list[dict], train_args: list[str]) -> None:
    print(f"\ncategory {category}; cmr train DIR --preset cpu {' '.join(train_args)}")
    print("| " + " | ".join(c for c, _ in COLS) + " |")
    print("|" + "---|" * len(COLS))
    for r in rows:
        print("| " + " | ".join(fmt(r[c], f) for c, f in COLS) + " |")
    if len(rows) > 1:
        med = {c: (_median([r[c] for r in rows if r[c] is not None])
                   if any(r[c] is not None for r in rows) else None) for c, _ in COLS[1:]}
        print("| median | " + " | ".join(fmt(med[c], f) for c, f in COLS[1:]) + " |")
        rots = [r["rot_median"] for r in rows if r["rot_median"] is not None]
        if rots:
            print(f"seed spread of the rotation median: {max(rots) - min(rots):.1f} deg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--category", default="cub", help="cub (birds) | aeroplane | car")
    ap.add_argument("--n-train", type=int, default=2000)
    ap.add_argument("--n-test", type=int, default=300)
    ap.add_argument("--data-seed", type=int, default=7, help="seed of `cmr synth`")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    ap.add_argument("--minutes", type=float, default=60.0, help="--max-minutes of each training")
    ap.add_argument("--parallel", type=int, default=2, help="trainings side by side (1 thread each)")
    ap.add_argument("--work", type=Path, required=True, help="folder for the data and runs")
    ap.add_argument("--tag", default="default", help="name of this configuration's runs")
    ap.add_argument("--json", type=Path, help="also write the rows here")
    ap.add_argument("--rescore", action="store_true",
                    help="evaluate every seed's finished run again (after a change to `cmr evaluate`); "
                         "the old scores are kept as eval.previous.json")
    ap.add_argument("train_args", nargs=argparse.REMAINDER, help="after --: extra `cmr train` options")
    a = ap.parse_args(argv)
    extra = [x for x in a.train_args if x != "--"]
    data = prepare(a.work, a.category, a.n_train, a.n_test, a.data_seed)
    name = f"{a.category}_{a.tag}"  # one work folder can hold several categories' runs
    runs = {s: a.work / f"run_{name}_seed{s}" for s in a.seeds}
    pending = list(a.seeds)
    active: dict[int, subprocess.Popen] = {}
    t0 = time.time()
    if a.rescore:
        for s in a.seeds:
            ev, new, old = (runs[s] / n for n in ("eval.json", "eval.new.json", "eval.previous.json"))
            if ev.exists() and (runs[s] / "latest.pt").exists():
                # Scored to a new file first: a failed evaluation leaves the run and its scores
                # as they were (a seed without eval.json would be trained again).
                run("evaluate", str(runs[s] / "latest.pt"), str(data), "--json", str(new),
                    log=a.work / f"eval_{name}_seed{s}.log", threads=1)
                if not old.exists():  # keep the first scores, however often it is rescored
                    ev.replace(old)
                new.replace(ev)
    while pending or active:
        while pending and len(active) < a.parallel:
            s = pending.pop(0)
            if (runs[s] / "eval.json").exists():
                continue
            args = ["train", str(data), "--out", str(runs[s]), "--preset", "cpu", "--seed", str(s),
                    "--max-minutes", str(a.minutes), "--overwrite", *extra]
            active[s] = cmr(*args, log=a.work / f"train_{name}_seed{s}.log", threads=1)
        for s, p in list(active.items()):
            if p.poll() is not None:
                del active[s]
                if p.returncode != 0:
                    print(f"seed {s}: training failed (see {a.work}/train_{name}_seed{s}.log)", file=sys.stderr)
                    continue
                run("evaluate", str(runs[s] / "latest.pt"), str(data), "--json", str(runs[s] / "eval.json"),
                    log=a.work / f"eval_{name}_seed{s}.log", threads=1)
        time.sleep(5)
    rows = []
    for s in a.seeds:
        if (runs[s] / "eval.json").exists():
            steps, minutes = last_step(runs[s])
            res = json.loads((runs[s] / "eval.json").read_text())
            # the checkpoint's own step count (the log is written every 10 steps)
            rows.append(row_of(res, int(res.get("train_steps") or steps), minutes, s))
    print_table(a.category, rows, extra)
    print(f"(wall {(time.time() - t0) / 60:.1f} min)")
    if a.json:
        a.json.write_text(json.dumps({"category": a.category, "train_args": extra, "rows": rows}, indent=2) + "\n")
    return 0 if len(rows) == len(a.seeds) else 1


if __name__ == "__main__":
    raise SystemExit(main())
