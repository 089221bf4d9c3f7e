"""Time per stage of exporting a predicted mesh: xatlas, bake, PNG encoding, writing.

Uses the 642-vertex icosphere (deformed) and a synthetic 128 x 256 spherical UV image,
the sizes ``cmr predict`` exports. Prints the median over ``--runs`` of each stage:

- ``xatlas``: :func:`compute_atlas` (charting and packing);
- ``raster``: :func:`rasterize_atlas` (texel -> triangle + barycentrics), timed alone;
- ``bake``: :func:`bake_texture` (raster + sphere lookup + nearest fill);
- ``png``: encoding the atlas PNG;
- ``glb``: building and atomically writing the ``.glb`` given the PNG;
- ``obj`` / ``ply``: writing those formats (the OBJ with its PNG);

and the total of xatlas + bake + png + glb (what ``predict -o x.glb`` spends on export).
Target: well under 1 s at a 1024 atlas on 2 CPU cores.

    python benchmarks/bench_export.py [--size 1024] [--runs 5] [--level 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs="+", default=[1024, 512], help="atlas sizes")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--level", type=int, default=3, help="icosphere subdivision (3: 642 vertices)")
    args = ap.parse_args()

    t0 = time.perf_counter()
    import numpy as np

    from cmr_cli.export import (bake_texture, compute_atlas, encode_png, export_mesh, rasterize_atlas,
                                TexturedMesh)
    from cmr_cli.export.gltf import write_glb
    t_import = time.perf_counter() - t0
    from cmr_cli.mesh import symmetric_icosphere  # imports torch (the CLI has it loaded anyway)

    sm = symmetric_icosphere(args.level)
    v = sm.verts.copy()
    v[:, 1] *= 1.5
    v[:, 2] *= 0.8
    v[:, 1] -= 0.25 * v[:, 2] ** 2
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:128, :256]
    img = np.stack([0.5 + 0.4 * np.sin(x / 9.0), 0.5 + 0.4 * np.cos(y / 7.0),
                    ((x // 16 + y // 16) % 2) * 0.6 + 0.2]).astype(np.float32)
    img += rng.normal(0, 0.02, img.shape).astype(np.float32)
    print(f"mesh: {sm.num_verts} vertices, {sm.num_faces} faces; UV image {img.shape}; "
          f"import cmr_cli.export {t_import * 1000:.0f} ms (without torch)")

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for size in args.size:
            times: dict[str, list[float]] = {k: [] for k in ("xatlas", "raster", "bake", "png", "glb", "obj", "ply")}
            cpu = []
            for _ in range(args.runs):
                c = time.process_time()
                t = time.perf_counter()
                atlas = compute_atlas(v, sm.faces, size)
                times["xatlas"].append(time.perf_counter() - t)
                t = time.perf_counter()
                rasterize_atlas(atlas.uv, atlas.faces, size)
                times["raster"].append(time.perf_counter() - t)
                t = time.perf_counter()
                tex = bake_texture(atlas.uv, atlas.faces, sm.face_uvs, img, size)
                times["bake"].append(time.perf_counter() - t)
                t = time.perf_counter()
                png = encode_png(tex)
                times["png"].append(time.perf_counter() - t)
                tm = TexturedMesh(v[atlas.vmapping], atlas.faces, uv=np.stack([atlas.uv[:, 0], 1 - atlas.uv[:, 1]], 1),
                                  texture=tex, source_index=atlas.vmapping)
                t = time.perf_counter()
                write_glb(tm, d / "bird.glb", png=png)
                times["glb"].append(time.perf_counter() - t)
                cpu.append(time.process_time() - c - times["raster"][-1])  # raster is timed twice
                t = time.perf_counter()
                export_mesh(tm, d / "bird.obj", png=png)
                times["obj"].append(time.perf_counter() - t)
                t = time.perf_counter()
                export_mesh(tm, d / "bird.ply")
                times["ply"].append(time.perf_counter() - t)
            med = {k: statistics.median(x) * 1000 for k, x in times.items()}
            total = med["xatlas"] + med["bake"] + med["png"] + med["glb"]
            glb_kb = (d / "bird.glb").stat().st_size / 1024
            print(f"atlas {size}: {atlas.chart_count} charts, {len(atlas.vmapping)} atlas vertices, GLB {glb_kb:.0f} KiB")
            print("  " + "  ".join(f"{k} {m:6.1f} ms" for k, m in med.items()))
            print(f"  export to GLB (xatlas + bake + png + glb): {total:.0f} ms wall, "
                  f"~{statistics.median(cpu) * 1000:.0f} ms CPU (median of {args.runs}; "
                  f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")


if __name__ == "__main__":
    main()
