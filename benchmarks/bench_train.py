"""Training throughput of ``cmr train`` on this machine, and where a step's time goes.

For ``--preset cpu`` and ``--preset paper`` (or the ones named with ``--presets``) it times
full training steps on random-content crops of the preset's size with the preset's model
and renderer settings and prints images per second, then a breakdown of one step:

- data: building a batch from the crop cache (:class:`cmr_cli.data.dataset.CropDataset`
  on a small synthetic collection, or random tensors with ``--no-data``);
- encoder: the network forward (ResNet-18, heads, texture flow);
- renderer: the silhouette and textured renders of the objective (forward);
- losses: the rest of the objective;
- backward: autograd through all of it;
- optimiser: the Adam step;
- encoder-only: measured in the same run on the same batches, the forward and backward
  of the network's encoder alone (the ResNet-18 trunk and its fully connected layers),
  the bound a training step can approach, timed just before each step (so both medians
  see the same machine); ``ratio`` is the step's throughput over it.

``--processes N`` runs each step data-parallel in N local processes (gloo, ``threads``
split between them, batch norm over the whole batch, as ``cmr train`` under ``torchrun``);
the breakdown is rank 0's.

Usage::

    python benchmarks/bench_train.py                 # cpu and paper presets, 5 steps each
    python benchmarks/bench_train.py --presets cpu --steps 20 --device cuda
    python benchmarks/bench_train.py --presets cpu --steps 10 --processes 2
    python benchmarks/bench_train.py --presets cpu --steps 20 --sigma 1e-4,1e-5

The machine's other load is printed next to the figures (timings on a shared machine are
noisy; compare runs made at the same time).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.mesh import symmetric_icosphere  # noqa: E402
from cmr_cli.model import MeshTopology  # noqa: E402
from cmr_cli.train.step import build_model, make_optimizer, train_step  # noqa: E402
from cmr_cli.render import RasterRenderer  # noqa: E402
from cmr_cli.train.objective import Objective  # noqa: E402
from cmr_cli.train.options import preset_options  # noqa: E402


class TimedRenderer(RasterRenderer):
    """RasterRenderer that adds its forward time to ``self.seconds``."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.seconds = 0.0

    def _timed(self, fn, *a, **k):
        t = time.perf_counter()
        r = fn(*a, **k)
        first = r[0] if isinstance(r, tuple) else r
        if torch.is_tensor(first) and first.is_cuda:
            torch.cuda.synchronize()
        self.seconds += time.perf_counter() - t
        return r

    def silhouette(self, *a, **k):
        return self._timed(super().silhouette, *a, **k)

    def silhouette_front(self, *a, **k):
        return self._timed(super().silhouette_front, *a, **k)

    def textured(self, *a, **k):
        return self._timed(super().textured, *a, **k)


def make_batches(opts, n_batches: int, use_data: bool, device):
    """``(batches, seconds per batch to build)`` of CropBatch-like objects."""
    from cmr_cli.data.dataset import CropBatch

    S, B = opts.image_size, opts.batch_size
    if not use_data:
        g = torch.Generator().manual_seed(0)
        out = []
        for _ in range(n_batches):
            img = torch.rand(B, 3, S, S, generator=g)
            yy, xx = torch.meshgrid(torch.linspace(-1, 1, S), torch.linspace(-1, 1, S), indexing="ij")
            mask = ((xx / 0.6) ** 2 + (yy / 0.4) ** 2 < 1).float().expand(B, S, S).contiguous()
            kp = torch.cat([torch.rand(B, 15, 2, generator=g) - 0.5, torch.ones(B, 15, 1)], -1)
            cam = torch.tensor([0.7, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]).expand(B, 7).contiguous()
            out.append(CropBatch(img, mask, kp, cam, torch.ones(B, dtype=torch.bool), torch.ones(B, dtype=torch.bool),
                                 torch.arange(B), torch.zeros(B, dtype=torch.bool), torch.zeros(B, 3)).to(device))
        return out, 0.0
    from cmr_cli.data import read_annotations, read_sfm
    from cmr_cli.data.dataset import CropDataset, CropSettings, collate_crops
    from cmr_cli.synth import generate

    tmp = Path(tempfile.mkdtemp(prefix="bench_train_"))
    generate(tmp, 2 * B, 1, image_size=max(128, S), seed=0, workers=1, force=True)
    import numpy as np
    from cmr_cli.data import SfmAnnotations, write_sfm

    z = np.load(tmp / "gt" / "train.npz")
    write_sfm(tmp / "sfm_train.mat", SfmAnnotations(z["rot"], z["scale"], z["trans"]))
    recs = read_annotations(tmp / "train.mat")
    ds = CropDataset(recs, tmp / "images", "cub", sfm=read_sfm(tmp / "sfm_train.mat"),
                     crop=CropSettings(S, train=True, seed=0))
    ds.build_cache()
    out, times = [], []
    for k in range(n_batches):
        t = time.perf_counter()
        out.append(collate_crops([ds[(k * B + i) % len(ds)] for i in range(B)]).to(device))
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def encoder_pass(net, x, device) -> float:
    """Seconds of one forward + backward of the network's encoder alone on images ``x``."""
    enc = net.encoder
    enc.train()
    t = time.perf_counter()
    enc.zero_grad(set_to_none=True)
    enc(x).square().mean().backward()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t


def encoder_only(net, batches, steps: int, device) -> float:
    """Median seconds of the encoder's forward + backward on ``batches`` (whole batches;
    the first pass is a warm-up)."""
    times = [encoder_pass(net, batches[k % len(batches)].image, device) for k in range(steps + 1)]
    return statistics.median(times[1:])


def _network(preset: str, steps: int, device, use_data: bool, weights: dict | None = None, **over):
    """``(options, topology, network, batches, seconds per batch)`` of a preset (seeded);
    ``over``: other training options."""
    opts = preset_options(preset, weights=weights or None, **over)
    topo = MeshTopology.from_symmetric_mesh(symmetric_icosphere(3), 3)
    torch.manual_seed(0)
    net = build_model(opts, topo, 15).to(device)
    batches, data_s = make_batches(opts, min(steps, 4), use_data, device)
    return opts, topo, net, batches, data_s


def bench(preset: str, steps: int, device, use_data: bool, rank: int = 0, world: int = 1,
          weights: dict | None = None, **over) -> dict:
    """One preset's step breakdown; ``weights``: overrides of its loss weights; ``over``:
    of other options (``objective_threads``)."""
    opts, topo, net, batches, data_s = _network(preset, steps, device, use_data, weights, **over)
    forward = None
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        from cmr_cli.train import distributed as D

        D.sync_batchnorm(net)
        with warnings.catch_warnings():  # broadcast_buffers: deprecated in torch 2.13, still what is meant
            warnings.simplefilter("ignore", FutureWarning)
            forward = DistributedDataParallel(net, broadcast_buffers=False)
    rend = TimedRenderer(opts.faces_per_pixel, opts.sigma)
    # The renders go through the batch's camera whatever the preset's render_camera: an untrained
    # network's camera does not frame the mesh, and the renderer's cost follows what it covers.
    # The weights at the run's start: the cpu preset's outline chamfer ramps in only from
    # half-way (its cost then adds to the losses' column), so the rows stay comparable with
    # the earlier ones, which had no chamfer.
    obj = Objective(topo, opts.loss_weights_at(0.0), opts.texture_loss, "sfm", opts.mask_size,
                    opts.tex_render_size, rend).to(device)
    optim = make_optimizer(net, opts)
    # Single process: the encoder-only pass is timed just before each step, so that the two
    # see the same machine (whose speed can drift by 30% within a minute).
    enc_times = None if world > 1 else []
    if world > 1:  # this rank's contiguous part of each batch
        per = opts.batch_size // world
        batches = [b.__class__(*[f[rank * per:(rank + 1) * per] for f in b]) for b in batches]
    scaler = torch.amp.GradScaler("cuda") if (opts.amp and device.type == "cuda") else None
    train_step(net, obj, optim, batches[0], opts, scaler, forward=forward)  # warm-up
    if enc_times is not None:
        encoder_pass(net, batches[0].image, device)  # warm-up
    rows = []
    for k in range(steps):
        if enc_times is not None:
            enc_times.append(encoder_pass(net, batches[k % len(batches)].image, device))
        tm: dict = {}
        rend.seconds = 0.0
        t = time.perf_counter()
        train_step(net, obj, optim, batches[k % len(batches)], opts, scaler, timings=tm, forward=forward)
        if device.type == "cuda":
            torch.cuda.synchronize()
        total = time.perf_counter() - t
        tm["renderer"] = rend.seconds
        tm["losses"] = tm.get("losses", 0.0) - rend.seconds
        tm["total"] = total
        rows.append(tm)
    med = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in rows[0]}
    med["data"] = data_s
    B = opts.batch_size
    label = preset if not over else preset + "," + ",".join(f"{k[:3]}={v:g}" for k, v in over.items())
    r = {"preset": label, "size": opts.image_size, "batch": B, "images_per_s": B / (med["total"] + data_s), **med}
    if enc_times:
        r["encoder_only"] = statistics.median(enc_times)
    return r


def encoder_bound(preset: str, steps: int, device, use_data: bool) -> float:
    """:func:`encoder_only` of the preset's network in this process (all its threads)."""
    _, _, net, batches, _ = _network(preset, steps, device, use_data)
    return encoder_only(net, batches, steps, device)


def _rank_main(rank: int, world: int, store: str, threads: int, preset: str, steps: int, use_data: bool,
               weights: dict, q):
    import torch.distributed as dist

    torch.set_num_threads(threads)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        r = bench(preset, steps, torch.device("cpu"), use_data, rank, world, weights)
        if rank == 0:
            q.put(r)
    finally:
        dist.destroy_process_group()


def bench_processes(preset: str, steps: int, use_data: bool, world: int, weights: dict | None = None) -> dict:
    """:func:`bench` data-parallel in ``world`` CPU processes (rank 0's figures)."""
    import torch.multiprocessing as mp

    threads = max(torch.get_num_threads() // world, 1)
    store = Path(tempfile.mkdtemp(prefix="bench_train_")) / "store"  # the gloo rendezvous file
    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    mp.start_processes(_rank_main, args=(world, store, threads, preset, steps, use_data, dict(weights or {}), q), nprocs=world,
                       start_method="spawn")
    return q.get()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--no-data", action="store_true", help="random tensors instead of real crops")
    ap.add_argument("--processes", type=int, default=1, help="data-parallel CPU processes (gloo)")
    ap.add_argument("--weight", action="append", default=[], help="TERM=VALUE: a loss weight (0 drops the term)")
    ap.add_argument("--objective-threads", default="",
                    help="comma list of objective_threads values to compare, one row each (1: the objective "
                         "on one intra-op thread, its chunks split; 0: on all threads) (default: the preset's)")
    ap.add_argument("--sigma", default="",
                    help="comma list of soft-silhouette sigmas to compare, one row each (as `cmr train --sigma`; "
                         "a smaller sigma has a smaller blur radius, so fewer candidate faces per pixel) "
                         "(default: the preset's)")
    a = ap.parse_args()
    from cmr_cli.commands.train import _weights
    from cmr_cli.errors import CmrError

    try:
        weights = _weights(a.weight)  # as `cmr train --weight`
    except CmrError as e:
        sys.exit(f"bench_train.py: {e}")
    from cmr_cli.utils import resolve_device

    dev = resolve_device(a.device)
    try:
        from cmr_cli.render import render_silhouette, render_textured  # noqa: F401
    except ImportError:
        sys.exit("cmr_cli.render has no render_silhouette / render_textured yet: nothing to benchmark")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device {dev}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average {load:.2f} on {os.cpu_count()} cores")
    cols = ("data", "encoder", "renderer", "losses", "backward", "optimiser", "total")
    if a.processes > 1:
        print(f"{a.processes} processes, {max(torch.get_num_threads() // a.processes, 1)} thread(s) each")
    print(f"{'preset':16} {'px':>4} {'B':>3} {'img/s':>7} " + " ".join(f"{c:>9}" for c in cols)
          + f" {'enc-only':>9} {'enc img/s':>9} {'ratio':>6}   (seconds per step)")
    threads = [{}] if not a.objective_threads else [{"objective_threads": int(v)}
                                                     for v in a.objective_threads.split(",")]
    try:
        sigmas = [{}] if not a.sigma else [{"sigma": float(v)} for v in a.sigma.split(",")]
    except ValueError:
        sys.exit(f"bench_train.py: --sigma must be a comma list of numbers, got {a.sigma!r}")
    variants = [{**t, **s} for t in threads for s in sigmas]
    if a.processes > 1 and variants != [{}]:
        sys.exit("bench_train.py: --objective-threads and --sigma rows are single-process only")
    for p, over in ((p, o) for p in a.presets.split(",") for o in variants):
        if a.processes > 1:
            r = bench_processes(p.strip(), a.steps, not a.no_data, a.processes, weights)
            r["encoder_only"] = encoder_bound(p.strip(), a.steps, dev, not a.no_data)
        else:
            r = bench(p.strip(), a.steps, dev, not a.no_data, weights=weights, **over)
        enc = r.get("encoder_only")
        enc_ips = r["batch"] / enc if enc else None
        tail = (f" {enc:9.3f} {enc_ips:9.1f} {r['images_per_s'] / enc_ips:6.0%}" if enc
                else f" {'-':>9} {'-':>9} {'-':>6}")
        print(f"{r['preset']:16} {r['size']:4d} {r['batch']:3d} {r['images_per_s']:7.1f} "
              + " ".join(f"{r.get(c, 0.0):9.3f}" for c in cols) + tail)
    load2 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average at the end {load2:.2f}")


if __name__ == "__main__":
    main()
