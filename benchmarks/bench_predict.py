"""``cmr predict`` speed: one image to a GLB (process start included) and batch throughput.

Targets, on 2 CPU cores: ``cmr predict x.jpg -o x.glb`` in at most 3 s wall,
process start included; batch prediction at least 20 images/s, export excluded.

Prints, as medians over ``--runs``:

1. end to end: the wall time of ``cmr predict IMAGE -o x.glb`` as a fresh process;
2. where one image's time goes, in a fresh process: ``python + imports`` (interpreter
   start, ``cmr_cli.cli``, torch and the predictor modules), ``model load`` (checkpoint
   read, digest check, widening, net build), ``decode + crop``, ``network``,
   ``atlas + bake`` (xatlas on the predicted mesh and the texture bake, at the CLI's
   default atlas size for the model), ``write`` (PNG
   encoding and the atomic GLB write);
3. batch: ``--batch`` images predicted in batches of ``--batch-size`` (decode + crop +
   network + host copy, no export), images per second; and the same with export to GLB
   through one shared atlas (what ``cmr predict FOLDER -o OUT`` does).

    python benchmarks/bench_predict.py [--model CKPT] [--images DIR] [--runs 5] [--batch 64]

Without ``--model`` the default model (``$CMR_MODEL`` or ``models/cub-photos-cpu.pt``) is
used; without ``--images`` the images under ``examples/`` (or a few ``cmr synth`` images
made in a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_STAGES = r"""
import json, sys, time
t0 = time.perf_counter()
import cmr_cli.cli
import torch
from cmr_cli.predict.predictor import Predictor
from cmr_cli.predict.preprocess import prepare_image
from cmr_cli.predict.result import prediction_mesh
from cmr_cli.export import compute_atlas, export_mesh
t1 = time.perf_counter()
pr = Predictor.load(sys.argv[1], "cpu"); t2 = time.perf_counter()
c = prepare_image(sys.argv[2], pr.crop_size); t3 = time.perf_counter()
[p] = pr.predict([c], [sys.argv[2]]); t4 = time.perf_counter()
m = prediction_mesh(p, pr.auto_atlas_size); t5 = time.perf_counter()
export_mesh(m, sys.argv[3]); t6 = time.perf_counter()
print(json.dumps({"imports": t1 - t0, "model load": t2 - t1, "decode + crop": t3 - t2, "network": t4 - t3,
                  "atlas + bake": t5 - t4, "write": t6 - t5}))
"""


def _images(arg: str | None, tmp: Path) -> list[Path]:
    from cmr_cli.predict.run import IMAGE_EXTENSIONS

    d = Path(arg) if arg else ROOT / "examples"
    found = sorted(p for p in d.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS) if d.is_dir() else []
    if found:
        return found
    out = tmp / "synth"
    subprocess.run([sys.executable, "-m", "cmr_cli", "synth", str(out), "--n-train", "16", "--n-test", "0",
                    "--seed", "12345", "--workers", "1"], check=True, capture_output=True)
    return sorted((out / "images").rglob("*.jpg"))


def _median(xs):
    return statistics.median(xs) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--images", default=None, help="folder of images (default: examples/)")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=64, help="images in the batch run")
    ap.add_argument("--batch-size", type=int, default=16)
    args = ap.parse_args()

    from cmr_cli.predict.predictor import resolve_model_path

    model = resolve_model_path(args.model)
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        imgs = _images(args.images, tmp)
        img = imgs[0]
        env = dict(os.environ)
        print(f"model {model} ({model.stat().st_size / 2**20:.1f} MiB); image {img.name}; "
              f"{len(imgs)} images; cores {os.cpu_count()}; torch threads env OMP_NUM_THREADS="
              f"{env.get('OMP_NUM_THREADS', '(unset)')}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")

        # 1. End to end.
        walls = []
        for _ in range(args.runs):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "cmr_cli", "predict", str(img), "-o", str(tmp / "x.glb"),
                            "--model", str(model), "--device", "cpu", "--no-refine"], check=True, capture_output=True, env=env)
            walls.append(time.perf_counter() - t)

        # 2. Stages, each in a fresh process (imports counted from the interpreter start).
        stages: dict[str, list[float]] = {}
        starts = []
        for _ in range(args.runs):
            t = time.perf_counter()
            r = subprocess.run([sys.executable, "-c", _STAGES, str(model), str(img), str(tmp / "y.glb")],
                               check=True, capture_output=True, text=True, env=env)
            total = time.perf_counter() - t
            d = json.loads(r.stdout.strip().splitlines()[-1])
            starts.append(total - sum(d.values()) + d["imports"])  # interpreter start + imports
            for k, v in d.items():
                stages.setdefault(k, []).append(v)
        stages["imports"] = starts

        # 3. Batch throughput (in this process, after a warm-up batch).
        from cmr_cli.predict.batch import run_predictions
        from cmr_cli.predict.predictor import Predictor
        from cmr_cli.predict.preprocess import prepare_image

        pr = Predictor.load(model, "cpu")
        names = [imgs[i % len(imgs)] for i in range(args.batch)]
        pr.predict([prepare_image(n, pr.crop_size) for n in names[: args.batch_size]], [str(n) for n in
                                                                                         names[: args.batch_size]])
        rates, net_rates = [], []
        for _ in range(args.runs):
            t = time.perf_counter()
            tn = 0.0
            for s in range(0, len(names), args.batch_size):
                part = names[s:s + args.batch_size]
                crops = [prepare_image(n, pr.crop_size) for n in part]
                t1 = time.perf_counter()
                pr.predict(crops, [str(n) for n in part])
                tn += time.perf_counter() - t1
            rates.append(len(names) / (time.perf_counter() - t))
            net_rates.append(len(names) / tn)
        jobs = [(n, tmp / "out" / f"{i:04d}.glb", None, None, None) for i, n in enumerate(names)]
        exp_rates = []
        for _ in range(max(1, args.runs // 2)):
            res = run_predictions(pr, jobs, batch_size=args.batch_size, atlas_size=pr.auto_atlas_size,
                                  stop_on_error=True)
            exp_rates.append(res.done / res.seconds)

    print()
    print(f"{'what':<44}{'median':>12}")
    print(f"{'cmr predict x.jpg -o x.glb (fresh process)':<44}{_median(walls):>10.2f} s   (target <= 3 s)")
    for k in ("imports", "model load", "decode + crop", "network", "atlas + bake", "write"):
        label = "  python + imports" if k == "imports" else f"  {k}"
        print(f"{label:<44}{_median(stages[k]) * 1000:>10.0f} ms")
    print(f"{f'batch of {args.batch}, batches of {args.batch_size}, no export':<44}{_median(rates):>10.1f} images/s"
          f"   (target >= 20)")
    print(f"{'  network alone':<44}{_median(net_rates):>10.1f} images/s")
    print(f"{f'  with GLB export (shared atlas, {pr.auto_atlas_size})':<44}{_median(exp_rates):>10.1f} images/s")
    print(f"load average at start {load[0]:.2f}; at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
