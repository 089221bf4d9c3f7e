"""``cmr predict`` on a large folder: flat memory, and unreadable images
skipped with a summary; and the start-up cost of one ``cmr predict`` (its 3 s target).

Part 1 -- load. Builds a folder of N readable images (re-encoded, re-cropped and resized
copies of ``examples/images`` or of a few ``cmr synth`` images: 64 to 1,600 px, JPEG, PNG,
WebP, grayscale, RGBA and palette) plus the unreadable ones of :data:`BAD_FILES` (zero
bytes, a truncated JPEG and PNG, a text file named ``.jpg``, a PNG header claiming
60,000 x 60,000 pixels), then runs ``cmr predict FOLDER -o OUT`` as a fresh process for
each N and mode (``glb``: the default, a GLB per image; ``npz``: ``--format npz``, the
predictions only, no atlas bake). Each run happens in a fresh helper process, which reads
the child's peak RSS from ``getrusage(RUSAGE_CHILDREN)`` and samples its ``VmRSS`` from
``/proc`` while it runs (the RSS when a quarter of the run, and all of it, had passed).
Prints, as medians over ``--runs``: wall time, images/s, peak RSS, and whether the run
did what ``cmr predict`` documents: exit status 1, every good image written, every bad
file named exactly once in the summary on stderr, no temporary file left.

Part 2 -- start-up (``--startup``): ``cmr --help`` and ``cmr predict IMAGE -o x.glb`` as
fresh processes: wall and CPU (user + sys) seconds, and which heavy modules the process
imported (from ``python -X importtime``, with their cumulative import time). CPU seconds
are the steadier figure on a shared machine; wall is what the 3 s target is about.

    python benchmarks/bench_predict_load.py [--model CKPT] [--n 100 1000] [--modes glb npz]
                                            [--runs 3] [--startup] [--keep DIR]

Without ``--model`` the default model (``$CMR_MODEL`` or ``models/cub-photos-cpu.pt``).
Compare two trees' start-up by running the script with ``PYTHONPATH=OTHER_TREE``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BAD_FILES = ("bad-empty.jpg", "bad-truncated.jpg", "bad-truncated.png", "bad-text.jpg", "bad-bomb.png")
"""The unreadable inputs added to every folder."""

HEAVY = ("torch", "scipy", "scipy.io", "scipy.sparse", "trimesh", "xatlas", "cv2", "pydantic", "PIL.Image",
         "numpy", "rich.table", "rich.progress", "cmr_cli.data.validate", "cmr_cli.data.annotations")
"""Modules whose presence (and cumulative import time) the start-up table reports."""

# Runs one command (argv[2:]) with stdout / stderr to files, samples its VmRSS, and prints
# its peak RSS (getrusage of the children: this helper has no other child) as JSON.
_HELPER = r"""
import json, resource, subprocess, sys, time
out, err = open(sys.argv[1] + ".out", "w"), open(sys.argv[1] + ".err", "w")
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[2:], stdout=out, stderr=err)
samples = []
while p.poll() is None:
    try:
        for line in open(f"/proc/{p.pid}/status"):
            if line.startswith("VmRSS:"):
                samples.append((time.perf_counter() - t0, int(line.split()[1])))
    except OSError:
        pass
    time.sleep(0.1)
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"rc": p.returncode, "wall": wall, "maxrss_kib": ru.ru_maxrss,
                  "cpu": ru.ru_utime + ru.ru_stime, "samples": samples}))
"""


def _png_bomb(path: Path, side: int = 60_000) -> None:
    """A valid PNG header (IHDR) claiming ``side x side`` RGB pixels, with one tiny IDAT."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


def write_bad_files(folder: Path, good_jpeg: Path, good_png: Path) -> list[Path]:
    """Write :data:`BAD_FILES` into ``folder`` (truncations cut from the given good files)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bad-empty.jpg").write_bytes(b"")
    jb = good_jpeg.read_bytes()
    (folder / "bad-truncated.jpg").write_bytes(jb[: max(200, len(jb) * 2 // 5)])
    pb = good_png.read_bytes()
    (folder / "bad-truncated.png").write_bytes(pb[: max(100, len(pb) // 3)])
    (folder / "bad-text.jpg").write_text("this is a text file, not a JPEG\n" * 20)
    _png_bomb(folder / "bad-bomb.png")
    return [folder / n for n in BAD_FILES]


def _bases(tmp: Path) -> list[Path]:
    """The images the folder's copies are made from: ``examples/images``, else a few
    ``cmr synth`` images (as :mod:`bench_predict` picks them)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_predict import _images

    return _images(None, tmp)


def build_folder(folder: Path, n: int, bases: list[Path], seed: int = 0) -> list[Path]:
    """``n`` readable images (varied sizes, formats and modes) plus :data:`BAD_FILES`;
    returns the readable ones."""
    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    srcs = [np.asarray(Image.open(b).convert("RGB")) for b in bases]
    good = []
    for i in range(n):
        a = srcs[i % len(srcs)]
        H, W = a.shape[:2]
        # A jittered crop (at least 60% of each side), mirrored now and then, resized.
        cw, ch = int(W * rng.uniform(0.6, 1.0)), int(H * rng.uniform(0.6, 1.0))
        x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
        im = Image.fromarray(np.ascontiguousarray(a[y0:y0 + ch, x0:x0 + cw]))
        if rng.random() < 0.5:
            im = im.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        side = int(rng.choice([64, 128, 200, 256, 400, 640, 1024, 1600], p=[.05, .15, .2, .2, .15, .12, .08, .05]))
        aspect = rng.uniform(0.6, 1.6)
        im = im.resize((max(16, int(side * aspect)), side), Image.Resampling.BILINEAR)
        kind = rng.choice(["jpg", "jpg", "jpg", "png", "webp", "gray", "rgba", "palette"])
        if kind == "jpg":
            p = folder / f"img{i:05d}.jpg"
            im.save(p, quality=int(rng.integers(60, 96)))
        elif kind == "png":
            p = folder / f"img{i:05d}.png"
            im.save(p, compress_level=1)
        elif kind == "webp":
            p = folder / f"img{i:05d}.webp"
            im.save(p, quality=80)
        elif kind == "gray":
            p = folder / f"img{i:05d}-gray.jpg"
            im.convert("L").save(p, quality=85)
        elif kind == "rgba":
            p = folder / f"img{i:05d}-rgba.png"
            rgba = im.convert("RGBA")
            rgba.putalpha(200)
            rgba.save(p, compress_level=1)
        else:
            p = folder / f"img{i:05d}-palette.png"
            im.convert("P", palette=Image.Palette.ADAPTIVE, colors=64).save(p)
        good.append(p)
    jpg = next(p for p in good if p.suffix == ".jpg")
    png = next((p for p in good if p.suffix == ".png"), None)
    if png is None:
        png = folder / "img-extra.png"
        Image.open(jpg).save(png)
        good.append(png)
    write_bad_files(folder, jpg, png)
    return good


def _measure(cmd: list[str], log: Path, env: dict) -> dict:
    # Run from the log's folder: ``python -m`` puts the current folder first on sys.path,
    # which would shadow a PYTHONPATH tree when run from the repository.
    r = subprocess.run([sys.executable, "-c", _HELPER, str(log), *cmd], capture_output=True, text=True, env=env,
                       check=True, cwd=log.parent)
    d = json.loads(r.stdout.strip().splitlines()[-1])
    d["stdout"] = Path(str(log) + ".out").read_text()
    d["stderr"] = Path(str(log) + ".err").read_text()
    return d


def check_run(d: dict, out: Path, good: list[Path], fmt: str) -> list[str]:
    """What went against ``cmr predict``'s documented behaviour (empty: nothing)."""
    from cmr_cli.predict.run import unique_stems

    problems = []
    if d["rc"] != 1:
        problems.append(f"exit status {d['rc']}, not 1")
    err = d["stderr"]
    if "Traceback" in err:
        problems.append("traceback on stderr")
    if f"{len(BAD_FILES)} image(s) failed" not in err:
        problems.append("no summary of the failed images")
    for name in BAD_FILES:
        k = sum(name in line for line in err.splitlines())
        if k != 1:
            problems.append(f"{name} named {k} times in the summary")
    want = {f"{s}.{fmt}" for s in unique_stems(good)}
    have = {p.name for p in out.iterdir()} if out.is_dir() else set()
    if want - have:
        problems.append(f"{len(want - have)} good images not written")
    stray = [n for n in have - want if n.startswith(".") or ".tmp" in n]
    if stray:
        problems.append(f"{len(stray)} temporary files left")
    return problems


def _rss_at(samples: list, frac: float, wall: float) -> float:
    """VmRSS (MiB) of the last sample taken before ``frac`` of the run."""
    vals = [kib for t, kib in samples if t <= frac * wall]
    return (vals[-1] if vals else (samples[0][1] if samples else 0)) / 1024


def load_table(args, model: Path, tmp: Path, env: dict) -> None:
    bases = _bases(tmp)
    rows = []
    for n in args.n:
        folder = (Path(args.keep) if args.keep else tmp) / f"folder-{n}"
        if folder.is_dir() and len(list(folder.iterdir())) == n + len(BAD_FILES):
            from cmr_cli.predict.run import image_files

            good = [p for p in image_files([folder]) if p.name not in BAD_FILES]
        else:
            shutil.rmtree(folder, ignore_errors=True)
            t = time.perf_counter()
            good = build_folder(folder, n, bases)
            print(f"built {folder}: {n} images + {len(BAD_FILES)} unreadable in {time.perf_counter() - t:.1f} s",
                  flush=True)
        for fmt in args.modes:
            runs = []
            for r in range(args.runs):
                out = tmp / f"out-{n}-{fmt}"
                shutil.rmtree(out, ignore_errors=True)
                cmd = [sys.executable, "-m", "cmr_cli", "predict", str(folder), "-o", str(out), "--model", str(model),
                       "--device", "cpu", "--format", fmt, "--no-refine"]
                d = _measure(cmd, tmp / f"log-{n}-{fmt}-{r}", env)
                d["problems"] = check_run(d, out, good, fmt)
                runs.append(d)
                print(f"  N={n} {fmt} run {r + 1}: {d['wall']:.1f} s, peak RSS {d['maxrss_kib'] / 1024:.0f} MiB, "
                      f"exit {d['rc']}{'; ' + '; '.join(d['problems']) if d['problems'] else ''}", flush=True)
            wall = statistics.median(d["wall"] for d in runs)
            rows.append((n, fmt, len(runs), wall, n / wall, statistics.median(d["cpu"] for d in runs),
                         statistics.median(_rss_at(d["samples"], 0.25, d["wall"]) for d in runs),
                         statistics.median(_rss_at(d["samples"], 1.0, d["wall"]) for d in runs),
                         statistics.median(d["maxrss_kib"] / 1024 for d in runs),
                         sorted({p for d in runs for p in d["problems"]}), runs[-1]["rc"]))
    print()
    print(f"{'images':>7} {'mode':<5} {'runs':>4} {'wall s':>8} {'img/s':>7} {'CPU s':>8} {'RSS@25% MiB':>12} "
          f"{'RSS@end MiB':>12} {'peak RSS MiB':>13} {'exit':>5}  behaviour")
    for n, fmt, k, wall, rate, cpu, r25, rend, peak, problems, rc in rows:
        ok = "as documented" if not problems else "; ".join(problems)
        print(f"{n:>7} {fmt:<5} {k:>4} {wall:>8.1f} {rate:>7.1f} {cpu:>8.1f} {r25:>12.0f} {rend:>12.0f} {peak:>13.0f} "
              f"{rc:>5}  {ok}")
    print(f"(+{len(BAD_FILES)} unreadable files per folder: {', '.join(BAD_FILES)}; medians over the runs; "
          "RSS@x: the child's VmRSS when x of its wall time had passed)")


def _importtimes(stderr: str) -> dict:
    """Cumulative import time (s) per module from ``-X importtime`` output."""
    out = {}
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            parts = line.split("|")
            try:
                out[parts[2].strip()] = int(parts[1]) / 1e6
            except ValueError:
                pass
    return out


def startup_table(args, model: Path, tmp: Path, env: dict) -> None:
    from cmr_cli.predict.run import IMAGE_EXTENSIONS

    img = sorted((p for p in (ROOT / "examples").rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS),
                 key=lambda p: (p.suffix.lower() != ".jpg", p.name))
    img = img[0] if img else _bases(tmp)[0]
    where = subprocess.run([sys.executable, "-c", "import cmr_cli; print(cmr_cli.__file__)"], capture_output=True,
                           text=True, env=env, cwd=tmp).stdout.strip()
    print(f"cmr_cli from {Path(where).parent}; image {img}")
    cases = {"cmr --help": ["--help"],
             "cmr predict x.jpg -o x.glb --no-refine": ["predict", str(img), "-o", str(tmp / "x.glb"), "--model",
                                                        str(model), "--device", "cpu", "--no-refine"],
             "cmr predict x.jpg -o x.glb (the fit)": ["predict", str(img), "-o", str(tmp / "x.glb"), "--model",
                                                     str(model), "--device", "cpu"]}
    print(f"\n{'command':<30} {'wall s':>8} {'CPU s':>7} {'peak RSS MiB':>13}  heavy modules imported (cumulative "
          "import s, -X importtime)")
    for label, a in cases.items():
        walls, cpus, rss = [], [], []
        for r in range(args.runs):
            d = _measure([sys.executable, "-m", "cmr_cli", *a], tmp / f"start-{r}", env)
            if d["rc"] != 0:
                raise SystemExit(f"{label} failed: {d['stderr'][-500:]}")
            walls.append(d["wall"])
            cpus.append(d["cpu"])
            rss.append(d["maxrss_kib"] / 1024)
        d = _measure([sys.executable, "-X", "importtime", "-m", "cmr_cli", *a], tmp / "start-it", env)
        it = _importtimes(d["stderr"])
        heavy = ", ".join(f"{m} {it[m]:.2f}" for m in HEAVY if m in it) or "none"
        print(f"{label:<30} {statistics.median(walls):>8.2f} {statistics.median(cpus):>7.2f} "
              f"{statistics.median(rss):>13.0f}  {heavy}")
    print("(medians over the runs; CPU = user + sys of the process; import times are wall, under the current load)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    ap.add_argument("--n", type=int, nargs="+", default=[100, 1000], help="folder sizes")
    ap.add_argument("--modes", nargs="+", default=["glb", "npz"], choices=["glb", "npz", "obj", "ply"])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--startup", action="store_true", help="the start-up table instead of the load table")
    ap.add_argument("--keep", default=None, help="build (and reuse) the image folders here")
    args = ap.parse_args()

    from cmr_cli.predict.predictor import resolve_model_path

    model = resolve_model_path(args.model).resolve()
    load = os.getloadavg()
    env = dict(os.environ)
    print(f"model {model} ({model.stat().st_size / 2**20:.1f} MiB); cores {os.cpu_count()}; OMP_NUM_THREADS="
          f"{env.get('OMP_NUM_THREADS', '(unset)')}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
          flush=True)
    with tempfile.TemporaryDirectory() as td:
        if args.startup:
            startup_table(args, model, Path(td), env)
        else:
            load_table(args, model, Path(td), env)
    print(f"load average at start {load[0]:.2f}; at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
