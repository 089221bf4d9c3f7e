"""Time ``cmr synth``: by default 1,000 bird images (800 train + 200 test) at 256 px.

Runs the real command (``python -m cmr_cli synth``) in a subprocess into a temporary
folder and prints the wall time, images per second and whether it met the target
(1,000 images at 256 px in under 2 minutes on 2 CPU cores, for birds, aeroplanes and
cars alike). Timings are noisy when other work shares the CPU; run it on an idle
machine for a figure to quote.

    python benchmarks/bench_synth.py [--category bird|aeroplane|car|all] [--n 1000] [--image-size 256]
                                     [--workers 2] [--keep DIR]

With ``--category all`` each category is timed in turn and a table (one row per category)
is printed at the end.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 120.0


def run_one(category: str, n_train: int, n_test: int, args, out: Path) -> tuple[int, float]:
    """Run ``cmr synth`` once; ``(status, wall seconds)``."""
    cmd = [sys.executable, "-m", "cmr_cli", "synth", str(out), "--n-train", str(n_train), "--n-test", str(n_test),
           "--image-size", str(args.image_size), "--seed", str(args.seed), "--workers", str(args.workers), "--force",
           "--category", category]
    env = dict(os.environ)
    env.setdefault("PYTHONPATH", str(Path(__file__).resolve().parents[1]))
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-2000:])
        print(f"cmr synth --category {category} failed with status {proc.returncode}")
    return proc.returncode, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--category", default="bird", choices=("bird", "aeroplane", "car", "all"))
    ap.add_argument("--n", type=int, default=1000, help="total images (1/5 of them test)")
    ap.add_argument("--image-size", type=int, default=256)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="write here and keep the output (one category)")
    args = ap.parse_args(argv)
    n_test = max(1, args.n // 5)
    n_train = max(1, args.n - n_test)
    cats = ("bird", "aeroplane", "car") if args.category == "all" else (args.category,)
    if args.keep is not None and len(cats) > 1:
        ap.error("--keep needs a single --category")
    rows = []
    for cat in cats:
        tmp = None
        if args.keep is None:
            tmp = tempfile.mkdtemp(prefix="bench_synth_")
            out = Path(tmp) / "synth"
        else:
            out = args.keep
        try:
            code, wall = run_one(cat, n_train, n_test, args, out)
            if code != 0:
                return code
            total = n_train + n_test
            size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
            print(f"cmr synth --category {cat}: {total} images ({n_train} train + {n_test} test) at "
                  f"{args.image_size} px, {args.workers} workers, {os.cpu_count()} CPUs")
            print(f"  wall {wall:.1f} s (including start-up), {total / wall:.1f} images/s, "
                  f"output {size / 2**20:.1f} MiB")
            if total == 1000 and args.image_size == 256:
                verdict = "meets" if wall < TARGET_S else "misses"
                print(f"  {verdict} the target of {TARGET_S:.0f} s for 1,000 images at 256 px")
            else:
                est = wall / total * 1000
                print(f"  extrapolated to 1,000 images: ~{est:.0f} s (target {TARGET_S:.0f} s at 256 px)")
            rows.append((cat, total, wall))
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
    if len(rows) > 1:
        print(f"\n{'category':<10} {'images':>6} {'wall s':>7} {'images/s':>8} {'s per 1,000':>11}")
        for cat, total, wall in rows:
            print(f"{cat:<10} {total:>6} {wall:>7.1f} {total / wall:>8.1f} {wall / total * 1000:>11.0f}")
    print("  note: timings are noisy when other processes share the CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
