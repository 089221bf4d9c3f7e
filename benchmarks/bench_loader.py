"""Crops per second of the training loader (``CropDataset``) from its cache.

Generates its own collection (JPEGs of varied sizes with masks, keypoints and SfM cameras)
in a temporary folder, builds the cache once (timed), then times full passes over the
data in training mode (jitter + random mirror) and prints the median crops/s over the
runs, for bare ``dataset[i]`` and through a ``DataLoader`` with ``collate_crops``.
Target: >= 500 crops/s at 128 px on 2 CPU cores.

    python benchmarks/bench_loader.py [--n 300] [--crop 128] [--runs 5] [--no-cache-check]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def make_collection(root: Path, n: int, seed: int = 0):
    from PIL import Image

    from cmr_cli.camera import quat_to_rotmat
    from cmr_cli.data.annotations import ImageAnnotation, SfmAnnotations
    import torch

    rng = np.random.default_rng(seed)
    images = root / "images"
    images.mkdir(parents=True)
    recs = []
    for i in range(n):
        W, H = int(rng.integers(300, 520)), int(rng.integers(240, 420))
        ys, xs = np.mgrid[:H, :W].astype(np.float32)
        f = rng.uniform(5, 30, 3)
        img = np.stack([128 + 90 * np.sin(xs / f[0] + c) * np.cos(ys / f[1] - c) for c in range(3)], -1)
        img += rng.normal(0, 12, img.shape).astype(np.float32)
        img = np.clip(img, 0, 255).astype(np.uint8)
        rel = f"{i // 50:03d}/img_{i:05d}.jpg"
        (images / rel).parent.mkdir(exist_ok=True)
        Image.fromarray(img).save(images / rel, quality=90)
        bw, bh = W * rng.uniform(0.3, 0.8), H * rng.uniform(0.3, 0.8)
        x1, y1 = rng.uniform(0, W - bw), rng.uniform(0, H - bh)
        mask = np.zeros((H, W), np.uint8)
        mask[int(y1):int(y1 + bh), int(x1):int(x1 + bw)] = 1
        parts = np.vstack([rng.uniform(x1, x1 + bw, 15) + 1, rng.uniform(y1, y1 + bh, 15) + 1, np.ones(15)])
        recs.append(ImageAnnotation(rel, np.array([x1, y1, x1 + bw, y1 + bh]) + 1, parts, mask, width=W, height=H))
    q = rng.normal(size=(n, 4))
    rot = quat_to_rotmat(torch.from_numpy(q)).numpy()
    sfm = SfmAnnotations(rot, rng.uniform(50, 150, n), rng.uniform(100, 300, (n, 2)))
    return images, recs, sfm


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=300, help="images in the generated collection")
    ap.add_argument("--crop", type=int, default=128, help="crop size S")
    ap.add_argument("--runs", type=int, default=5, help="timed passes (the median is reported)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--no-cache-check", action="store_true", help="skip timing the uncached path")
    args = ap.parse_args(argv)

    import torch

    from cmr_cli.data.dataset import CropDataset, CropSettings, collate_crops

    torch.set_num_threads(min(2, os.cpu_count() or 1))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        images, recs, sfm = make_collection(Path(tmp), args.n)
        print(f"generated {args.n} JPEGs in {time.perf_counter() - t:.1f} s")
        crop = CropSettings(args.crop, train=True, seed=0)
        ds = CropDataset(recs, images, "cub", sfm=sfm, crop=crop)
        t = time.perf_counter()
        ds.build_cache()
        dt = time.perf_counter() - t
        n, nbytes = ds.cache_info()
        print(f"cache: {n} images, {nbytes / 2**20:.1f} MiB ({nbytes / max(n, 1) / 1024:.0f} KiB/image), "
              f"built in {dt:.2f} s ({n / dt:.0f} images/s)")

        rates = []
        for r in range(args.runs):
            ds.set_epoch(r)
            t = time.perf_counter()
            for i in range(len(ds)):
                ds[i]
            rates.append(len(ds) / (time.perf_counter() - t))
        med = statistics.median(rates)
        print(f"dataset[i] at {args.crop} px: median {med:.0f} crops/s over {args.runs} runs "
              f"(min {min(rates):.0f}, max {max(rates):.0f})")

        dl = torch.utils.data.DataLoader(ds, batch_size=args.batch, shuffle=True, collate_fn=collate_crops,
                                         num_workers=0)
        rates_dl = []
        for r in range(args.runs):
            ds.set_epoch(100 + r)
            t = time.perf_counter()
            k = 0
            for b in dl:
                k += b.image.shape[0]
            rates_dl.append(k / (time.perf_counter() - t))
        med_dl = statistics.median(rates_dl)
        print(f"DataLoader(batch {args.batch}, collate_crops, 0 workers): median {med_dl:.0f} crops/s")

        if not args.no_cache_check:
            nc = CropDataset(recs, images, "cub", sfm=sfm, crop=crop, cache=False)
            m = min(len(nc), 100)
            t = time.perf_counter()
            for i in range(m):
                nc[i]
            print(f"without the cache (decoding each JPEG): {m / (time.perf_counter() - t):.0f} crops/s")

        ok = med >= 500 and med_dl >= 500
        print(f"target >= 500 crops/s at 128 px: {'met' if ok else 'NOT met'} "
              f"({min(med, med_dl):.0f} crops/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
