"""Speed and memory of the renderer, next to the dense reference and ResNet-18.

For B meshes (default 16) of the icosphere at 1280 and 5120 faces, seen by random
weak-perspective cameras, at 64, 128 and 256 px, it times the forward pass and the
forward + backward pass (gradients to the vertices, and to the texture for the textured
image) of:

- ``sil fused``: :func:`render_silhouette`, the soft silhouette over every face within
  the blur radius (the mask-loss path);
- ``sil frags``: ``soft_silhouette(rasterize(...))``, the soft silhouette of the K
  fragments;
- ``sil dense``: the same from :func:`rasterize_dense` (every face for every pixel);
- ``tex``: :func:`render_textured` (128 x 256 UV image) as recommended: one fragment
  per pixel for the colour, the fused soft silhouette as alpha;
- ``tex frags`` / ``tex dense``: the same with K fragments and their soft silhouette as
  alpha, from the fast and from the dense rasteriser;

and ResNet-18 forward + backward on B x 3 x 128 x 128 in the same run (a plain-torch
definition below, torchvision not needed). Times are medians over ``--runs`` runs after
one warm-up (dense cases: ``--dense-runs``). Dense cases are skipped where the dense
reference would need more than ``--dense-max`` pixel-face pairs.

Peak memory: each case runs in a fresh subprocess, and the figure is the growth of the
process's peak resident set (``ru_maxrss``) over one forward + backward pass, measured
from the state just before it (inputs built, torch loaded); it covers everything torch
allocates on the CPU.

Targets on 2 CPU cores: ``sil`` >= 10x faster than dense at 128 px; ``sil fused`` forward
+ backward at B = 16, 128 px, 1280 faces <= 1/5 of ResNet-18's forward + backward;
memory well under 1 GB at 256 px.

    python benchmarks/bench_render.py [--batch 16] [--runs 5] [--threads N] [--no-dense]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KINDS = ("sil fused", "sil frags", "sil dense", "tex", "tex frags", "tex dense")


def resnet18(num_classes: int = 1000):
    """ResNet-18 (He et al. 2016) as in torchvision: 7x7 stem, four stages of two basic
    blocks (64, 128, 256, 512 channels), global pooling, one linear layer."""
    import torch.nn as nn

    class Basic(nn.Module):
        def __init__(self, cin, cout, stride):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.down = None
            if stride != 1 or cin != cout:
                self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                          nn.BatchNorm2d(cout))

        def forward(self, x):
            out = self.bn2(self.conv2(self.bn1(self.conv1(x)).relu()))
            return (out + (x if self.down is None else self.down(x))).relu()

    layers = [nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(),
              nn.MaxPool2d(3, 2, 1)]
    cin = 64
    for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
        layers += [Basic(cin, cout, stride), Basic(cout, cout, 1)]
        cin = cout
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(512, num_classes)]
    return nn.Sequential(*layers)


def _inputs(batch: int, level: int, seed: int = 0):
    import torch

    from cmr_cli.camera import project_with_depth, quat_normalize
    from cmr_cli.mesh import symmetric_icosphere

    g = torch.Generator().manual_seed(seed)
    mesh = symmetric_icosphere(level)
    cams = torch.cat([torch.full((batch, 1), 0.8), torch.randn(batch, 2, generator=g) * 0.05,
                      quat_normalize(torch.randn(batch, 4, generator=g))], dim=1)
    verts = torch.as_tensor(mesh.verts, dtype=torch.float32)[None].expand(batch, -1, -1)
    verts = project_with_depth(verts, cams).contiguous()
    texture = torch.rand(batch, 3, 128, 256, generator=g)
    return (verts, torch.as_tensor(mesh.faces), torch.as_tensor(mesh.face_uvs, dtype=torch.float32),
            texture)


def _step(kind: str, size: int, inputs, backward: bool):
    """One forward (and backward) pass of a case."""
    from cmr_cli.render import (RasterSettings, rasterize, rasterize_dense, render_silhouette,
                                render_textured, soft_silhouette)

    verts, faces, uvs, texture = inputs
    s = RasterSettings(size)
    verts = verts.detach().requires_grad_(backward)
    texture = texture.detach().requires_grad_(backward)
    if kind == "sil fused":
        out = render_silhouette(verts, faces, s)
    elif kind in ("sil frags", "sil dense"):
        raster = rasterize if kind == "sil frags" else rasterize_dense
        out = soft_silhouette(raster(verts, faces, s), s.sigma)
    elif kind == "tex":
        s = RasterSettings(size, faces_per_pixel=1)
        out = render_textured(verts, faces, uvs, texture, s).image
    else:
        frags = rasterize_dense(verts, faces, s) if kind == "tex dense" else None
        out = render_textured(verts, faces, uvs, texture, s, alpha="fragments",
                              fragments=frags).image
    if backward:
        out.sum().backward()


def run_case(kind: str, batch: int, level: int, size: int, runs: int, threads: int) -> dict:
    """Time one case here (called in a subprocess): peak memory first, then timings."""
    import torch

    torch.set_num_threads(threads)
    inputs = _inputs(batch, level)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    _step(kind, size, inputs, backward=True)
    peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    out = {"peak_mb": peak_mb}
    for backward, name in ((False, "fwd"), (True, "fwdbwd")):
        times = []
        for _ in range(runs):
            t = time.perf_counter()
            _step(kind, size, inputs, backward)
            times.append(time.perf_counter() - t)
        out[name] = statistics.median(times)
    return out


def run_resnet(batch: int, runs: int, threads: int) -> float:
    import torch

    torch.set_num_threads(threads)
    net = resnet18()
    x = torch.randn(batch, 3, 128, 128)
    net(x).sum().backward()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        net(x).sum().backward()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _subprocess(args: list[str]) -> dict:
    res = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                         cwd=ROOT)
    if res.returncode != 0:
        raise RuntimeError(f"case {args} failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--dense-runs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 4], help="icosphere levels")
    ap.add_argument("--dense-max", type=float, default=4e8,
                    help="largest B * H * W * F the dense reference is run at")
    ap.add_argument("--no-dense", action="store_true")
    ap.add_argument("--case", nargs=4, metavar=("KIND", "LEVEL", "SIZE", "RUNS"),
                    help=argparse.SUPPRESS)
    ap.add_argument("--resnet", type=int, metavar="RUNS", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.case:
        kind, level, size, runs = a.case
        print(json.dumps(run_case(kind, a.batch, int(level), int(size), int(runs), a.threads)))
        return
    if a.resnet:
        print(json.dumps({"fwdbwd": run_resnet(a.batch, a.resnet, a.threads)}))
        return

    common = ["--batch", str(a.batch), "--threads", str(a.threads)]
    print(f"B = {a.batch}, {a.threads} thread(s), torch {torch.__version__}; "
          f"medians of {a.runs} runs ({a.dense_runs} for dense); times in ms")
    resnet = _subprocess(common + ["--resnet", str(a.runs)])["fwdbwd"]
    rows = []
    head = (f"{'case':10s} {'faces':>6s} {'px':>4s} {'fwd':>9s} {'fwd+bwd':>9s} "
            f"{'peak MB':>8s} {'vs dense':>9s}")
    print(head)
    print("-" * len(head))
    for level in a.levels:
        faces = 20 * 4 ** level
        for size in a.sizes:
            dense_ok = not a.no_dense and a.batch * size * size * faces <= a.dense_max
            base = {}
            for kind in KINDS:
                if kind.endswith("dense") and not dense_ok:
                    continue
                runs = a.dense_runs if kind.endswith("dense") else a.runs
                r = _subprocess(common + ["--case", kind, str(level), str(size), str(runs)])
                rows.append((kind, faces, size, r))
                base[kind] = r
                vs = ""
                if kind.endswith("dense"):
                    mine = base["sil frags" if kind == "sil dense" else "tex frags"]
                    vs = f"{r['fwdbwd'] / mine['fwdbwd']:8.1f}x"
                print(f"{kind:10s} {faces:6d} {size:4d} {r['fwd'] * 1e3:9.1f} "
                      f"{r['fwdbwd'] * 1e3:9.1f} {r['peak_mb']:8.0f} {vs:>9s}", flush=True)
    print("-" * len(head))
    print(f"ResNet-18 fwd+bwd, B = {a.batch}, 128 px: {resnet * 1e3:.1f} ms")
    at = {(kind, faces, size): r for kind, faces, size, r in rows}
    for faces in (20 * 4 ** level for level in a.levels):
        fused = at.get(("sil fused", faces, 128))
        if fused and faces == 1280:
            print(f"sil fused fwd+bwd, 128 px, 1280 faces: {fused['fwdbwd'] * 1e3:.1f} ms = "
                  f"1/{resnet / fused['fwdbwd']:.1f} of ResNet-18 (target: 1/5 or less)")
        dense = at.get(("sil dense", faces, 128))
        if fused and dense:
            print(f"sil dense / sil fused fwd+bwd, 128 px, {faces} faces: "
                  f"{dense['fwdbwd'] / fused['fwdbwd']:.1f}x (target: 10x or more)")
    print("vs dense: the dense reference's fwd+bwd time over the fast one's (sil frags, "
          "tex frags)")


if __name__ == "__main__":
    main()
