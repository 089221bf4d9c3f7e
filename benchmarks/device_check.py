"""One prepared device check: correctness and speed of cmr on a CUDA machine.

Over ~500 lines: it is one script by design (a GPU machine runs it once and reads one
table); each part is one function below, and the parts share only the helpers at the top.

    python benchmarks/device_check.py --out DIR                  # on a CUDA machine, < 8 min
    python benchmarks/device_check.py --device cpu --quick --out DIR   # the CI dry run, < 1 min

Parts (each one's figures go into ``DIR/results.json``, rewritten after every part, and
into the table printed at the end; a part that breaks is FAILED with its one-line reason
and the others still run; the exit status is 1 when any part FAILED):

1. ``cuda-tests``: ``pytest -m cuda tests`` (``tests/test_cuda.py``: renderer, losses,
   model, checkpoint, ``cmr evaluate`` and ``cmr predict`` against the CPU) with
   ``CMR_CUDA_TEST_DEVICE=<device>``, so the CPU dry run compares CPU with CPU.
2. ``collection``: ``cmr synth`` (1,000 + 100 images at 256 px), ``cmr sfm``,
   ``cmr init-meanshape``.
3. ``train-fp32``: ``cmr train --preset paper --val`` for 3 minutes; the loss must fall
   (mean of the last tenth of the logged steps at most 95% of the first tenth's).
   Throughput: images/s over whole epochs after the first (data loading included), and
   the step alone; the projected time of 500 epochs over 6,000 images adds the measured
   per-epoch cost of checkpoints, validation and pictures.
4. ``train-amp``: the same for 200 steps with ``--amp``; its loss curve must agree with
   the float32 run's first 200 steps (same seed, same batches) within ``AMP_BAND``
   (relative difference of the means over each 50 steps).
5. ``encoder``: the encoder-only ceiling, ResNet-18 trunk forward + backward at 256 px,
   batch 16, float32 and autocast float16; and the whole network (encoder and heads).
6. ``renderer``: ``benchmarks/bench_render.py``'s cases at 128 and 256 px on the device,
   next to its ResNet-18 at the same sizes.
7. ``predict``: ``cmr predict FOLDER -o OUT --format npz`` (no mesh export) images/s as
   the command reports it; in this process decode + crop and network rates per batch
   size, and the peak GPU memory (``torch.cuda.max_memory_allocated``).
8. ``breakdown``: ``benchmarks/bench_train.py --presets paper``: where a step's time goes.

``--quick`` shrinks every size (64 px crops, 20 steps, 32 images) and judges no target
nor criterion (the figures are still printed); ``cuda-tests`` then runs only
``tests/test_cuda.py``. A part starts only within ``--budget-minutes`` of the start.

Targets (one H100-class GPU; not judged with ``--quick``): training >= 60% of the
encoder-only ceiling; >= 105 images/s (500 epochs x 6,000 images in <= 8 hours);
``cmr predict`` of a folder >= 200 images/s without export. A missed target prints where
the time goes.

Internal APIs (which move between releases) are used in one place each: :func:`_predictor_api`,
and the ``bench_render`` / ``bench_train`` benchmarks, which are called, not copied.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(ROOT))

TARGET_RATIO = 0.60          # training images/s over the encoder-only ceiling's
TARGET_TRAIN_IPS = 105.0     # images/s: 500 epochs x 6,000 images in 8 hours
TARGET_PREDICT_IPS = 200.0   # cmr predict of a folder, no export
CUB_IMAGES, PAPER_EPOCHS = 6000, 500
AMP_BAND = 0.10              # --amp vs float32: relative difference of 50-step loss means
LOSS_FALL = 0.95             # last tenth's mean loss at most this times the first tenth's


class Failure(Exception):
    """A part's one-line reason for FAILED."""


@dataclass
class Plan:
    """Sizes of a run: the full check, or ``--quick`` (the CPU dry run)."""

    device: str
    quick: bool
    n_train: int = 1000
    n_test: int = 100
    synth_size: int = 256
    batch: int = 16
    train_args: tuple = ("--preset", "paper")
    model: dict = field(default_factory=dict)  # ModelConfig of train_args
    long_minutes: float = 3.0
    long_steps: int | None = None
    amp_steps: int = 200
    amp_minutes: float = 1.2
    window: int = 50
    val_every: int = 5
    image_size: int = 256
    encoder_runs: int = 10
    render_batch: int = 16
    render_sizes: tuple = (128, 256)
    render_levels: tuple = (3, 4)
    render_runs: int = 3
    warm: int = 2
    cuda_tests: str = "tests"
    predict_images: int = 512
    breakdown_args: tuple = ("--presets", "paper", "--steps", "5")
    predict_batches: tuple = (16, 64)

    @staticmethod
    def make(device: str, quick: bool) -> "Plan":
        if not quick:
            return Plan(device, quick)
        small = ("--image-size", "64", "--mask-size", "64", "--tex-render-size", "64", "--uv-size", "32x64",
                 "--tex-upconv", "4", "--batch-size", "4", "--lr", "1e-3")
        return Plan(device, quick, n_train=24, n_test=8, synth_size=64, batch=4,
                    train_args=("--preset", "paper") + small,
                    model=dict(image_size=64, uv_height=32, uv_width=64, tex_upconv=4),
                    long_minutes=3.0, long_steps=20, amp_steps=10, amp_minutes=3.0, window=10, val_every=2,
                    image_size=64, encoder_runs=1, render_batch=2, render_sizes=(32, 64), render_levels=(3,),
                    render_runs=1, warm=1, cuda_tests="tests/test_cuda.py", predict_images=24,
                    breakdown_args=("--presets", "cpu", "--steps", "1", "--no-data"), predict_batches=(4,))


@dataclass
class Part:
    """One part's outcome: ``rows`` are ``(figure, value, target, verdict)`` strings."""

    name: str
    title: str
    status: str = "not run"
    reason: str = ""
    seconds: float = 0.0
    cpu_s: float = 0.0
    figures: dict = field(default_factory=dict)
    rows: list = field(default_factory=list)

    def row(self, figure: str, value: str, target: str = "", verdict: str = "") -> None:
        self.rows.append((figure, value, target, verdict))


# --------------------------------------------------------------------------- helpers

def _env(**extra) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.update(COLUMNS="200", NO_COLOR="1", **extra)
    return env


def _last_line(text: str) -> str:
    lines = [ln.strip() for ln in (text or "").splitlines() if ln.strip()]
    return lines[-1][:300] if lines else "(no output)"


def run_cmd(args: list, log: Path, timeout: float, **env) -> str:
    """Run ``args`` (``python`` prepended) in the checkout; stdout + stderr go to ``log``
    and are returned. Raises :class:`Failure` on a non-zero exit or a timeout."""
    cmd = [sys.executable, *map(str, args)]
    name = " ".join(map(str, args[:3]))
    try:
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=_env(**env))
    except subprocess.TimeoutExpired as e:
        log.write_text(f"$ {' '.join(cmd)}\n(timed out)\n{e.stdout or ''}\n{e.stderr or ''}")
        raise Failure(f"{name} timed out after {timeout:.0f} s") from None
    log.write_text(f"$ {' '.join(cmd)}\n(exit {r.returncode})\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}")
    if r.returncode != 0:
        raise Failure(f"{name} exited {r.returncode}: {_last_line(r.stderr or r.stdout)}")
    return r.stdout + r.stderr


def sync(device) -> None:
    import torch

    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def median_time(fn, runs: int, device, warm: int = 1) -> float:
    """Median seconds of ``fn()`` over ``runs`` calls after ``warm`` untimed ones."""
    for _ in range(warm):
        fn()
    sync(device)
    times = []
    for _ in range(max(1, runs)):
        t = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def read_metrics(run_dir: Path) -> dict:
    """``metrics.jsonl`` of a ``cmr train`` run as ``{"step": [...], "epoch": [...], ...}``."""
    out: dict = {}
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        raise Failure(f"no metrics.jsonl in {run_dir}")
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            out.setdefault(rec.get("type", "?"), []).append(rec)
    return out


def throughput(m: dict, batch: int) -> dict:
    """Images/s of a run from its metrics: ``epoch`` over whole epochs after the first
    (data loading included; the first only when it is all there is), ``step`` the median
    of the logged steps' own rates (network, renderer, losses, backward, Adam), and
    ``overhead_s`` the mean time between epochs spent outside them (checkpoint,
    validation, pictures)."""
    ep = m.get("epoch", [])
    steady = ep[1:] or ep
    steps = m.get("step", [])
    late = [r["images_per_s"] for r in steps if r["step"] > 2 * 10] or [r["images_per_s"] for r in steps]
    gaps = [b["time"] - a["time"] - b["seconds"] for a, b in zip(ep, ep[1:])]
    if not steady and steps:  # no whole epoch: the logged steps' wall clock
        a, b = steps[0], steps[-1]
        wall = (b["step"] - a["step"]) * batch / max(b["time"] - a["time"], 1e-9) if b is not a else float("nan")
    else:
        wall = statistics.median(r["images_per_s"] for r in steady) if steady else float("nan")
    return {"epoch_ips": wall, "step_ips": statistics.median(late) if late else float("nan"),
            "overhead_s": statistics.mean(gaps) if gaps else 0.0, "epochs_used": len(steady)}


def projected_hours(ips: float, overhead_s: float) -> float:
    """Hours of the paper's 500 epochs over 6,000 images at ``ips`` plus per-epoch overhead."""
    return PAPER_EPOCHS * (CUB_IMAGES / ips + overhead_s) / 3600.0 if ips > 0 else float("inf")


def window_means(steps: list, window: int, upto: int) -> dict:
    """``{w: mean loss}`` of the logged steps in ``((w-1) * window, w * window]``, ``step <= upto``."""
    groups: dict = {}
    for r in steps:
        if r["step"] <= upto and math.isfinite(r["loss"]):
            groups.setdefault(math.ceil(r["step"] / window), []).append(r["loss"])
    return {w: statistics.mean(v) for w, v in sorted(groups.items())}


def compare_curves(ref_steps: list, amp_steps: list, window: int) -> dict:
    """Relative differences of the windowed mean losses of two runs over their common steps."""
    upto = min(max((r["step"] for r in ref_steps), default=0), max((r["step"] for r in amp_steps), default=0))
    a, b = window_means(ref_steps, window, upto), window_means(amp_steps, window, upto)
    common = sorted(set(a) & set(b))
    if not common:
        raise Failure("no common logged steps to compare")
    rel = {w: abs(b[w] - a[w]) / max(abs(a[w]), 1e-12) for w in common}
    return {"steps": upto, "windows": len(common), "max_rel": max(rel.values()), "final_rel": rel[common[-1]],
            "ref": [a[w] for w in common], "amp": [b[w] for w in common]}


def loss_falls(steps: list) -> dict:
    """Mean loss of the first and last tenth (at least one record each) of the logged steps."""
    losses = [r["loss"] for r in steps if math.isfinite(r["loss"])]
    if len(losses) < 2:
        raise Failure(f"only {len(losses)} finite logged step(s): cannot tell whether the loss falls")
    k = max(1, len(losses) // 10)
    first, last = statistics.mean(losses[:k]), statistics.mean(losses[-k:])
    return {"first": first, "last": last, "falls": last <= LOSS_FALL * first}


def _verdict(ok: bool, plan: Plan) -> str:
    """A criterion's verdict; ``--quick`` runs are too short to judge one (never FAILED)."""
    return "ok" if ok else ("not judged (--quick)" if plan.quick else "FAILED")


def f1(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.1f}"


# --------------------------------------------------------------------------- parts

def part_cuda_tests(p: Part, plan: Plan, ctx: dict) -> None:
    xml = ctx["out"] / "cuda_tests.xml"
    try:
        run_cmd(["-m", "pytest", "-m", "cuda", plan.cuda_tests, "-q", "-p", "no:cacheprovider", f"--junitxml={xml}"],
                ctx["logs"] / "cuda_tests.log", 420, CMR_CUDA_TEST_DEVICE=plan.device)
    except Failure:
        if not xml.is_file():
            raise
    root = ET.parse(xml).getroot()
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    n = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
    n["passed"] = n["tests"] - n["failures"] - n["errors"] - n["skipped"]
    p.figures.update(n)
    bad = []
    for case in root.iter("testcase"):
        for tag in ("failure", "error"):
            el = case.find(tag)
            if el is not None:
                bad.append(f"{case.get('name')}: {_last_line(el.get('message', ''))[:160]}")
    p.figures["failed_tests"] = bad
    p.row("passed / failed / skipped", f"{n['passed']} / {n['failures'] + n['errors']} / {n['skipped']}",
          "all pass", "ok" if not bad and n["passed"] else "FAILED")
    for b in bad:
        p.row("  failed", b)
    if bad:
        raise Failure(f"{len(bad)} CUDA test(s) failed, first: {bad[0]}")
    if not n["passed"]:
        raise Failure(f"no CUDA test ran ({n['skipped']} skipped)")


def part_collection(p: Part, plan: Plan, ctx: dict) -> None:
    col = ctx["work"] / "collection"
    script = ("import sys; from cmr_cli.cli import main\n"
              f"sys.exit(main(['synth', {str(col)!r}, '--n-train', '{plan.n_train}', '--n-test', '{plan.n_test}', "
              f"'--image-size', '{plan.synth_size}', '--seed', '0', '--workers', '{min(12, os.cpu_count() or 1)}'])"
              f" or main(['sfm', {str(col / 'train.mat')!r}]) or main(['sfm', {str(col / 'test.mat')!r}])"
              f" or main(['init-meanshape', {str(col / 'sfm_train.mat')!r}]))")
    t = time.perf_counter()
    run_cmd(["-c", script], ctx["logs"] / "collection.log", 600)
    ctx["collection"] = col
    p.figures.update(n_train=plan.n_train, n_test=plan.n_test, px=plan.synth_size, seconds=time.perf_counter() - t)
    p.row("cmr synth + sfm + init-meanshape", f"{plan.n_train} + {plan.n_test} images at {plan.synth_size} px, "
          f"{time.perf_counter() - t:.0f} s")


def _train(plan: Plan, ctx: dict, name: str, minutes: float, steps: int | None, amp: bool) -> dict:
    if "collection" not in ctx:
        raise Failure("needs the collection part")
    run = ctx["work"] / name
    args = ["-m", "cmr_cli", "train", ctx["collection"], "-o", run, *plan.train_args, "--device", plan.device,
            "--seed", "0", "--max-minutes", minutes, "--val", "--val-every", plan.val_every, "--overwrite"]
    args += ["--max-steps", steps] if steps else []
    args += ["--amp"] if amp else []
    t = time.perf_counter()
    out = run_cmd(args, ctx["logs"] / f"{name}.log", minutes * 60 + 300)
    m = read_metrics(run) if (run / "metrics.jsonl").is_file() else {}
    if not m.get("step"):
        raise Failure(f"{name}: no logged step (one every 10) in metrics.jsonl: {_last_line(out)}")
    return {"run": run, "metrics": m, "wall": time.perf_counter() - t, **throughput(m, plan.batch)}


def _train_rows(p: Part, r: dict) -> None:
    m = r["metrics"]
    last = m["step"][-1]
    p.figures.update(steps=last["step"], epochs=len(m.get("epoch", [])), wall_s=r["wall"],
                     epoch_ips=r["epoch_ips"], step_ips=r["step_ips"], overhead_s=r["overhead_s"],
                     skipped_steps=len(m.get("nan", [])))
    p.row("steps / epochs / process wall", f"{last['step']} / {len(m.get('epoch', []))} / {r['wall']:.0f} s")
    p.row("images/s, whole epochs (data included)", f1(r["epoch_ips"]), f">= {TARGET_TRAIN_IPS:g}")
    p.row("images/s, the step alone", f1(r["step_ips"]))
    p.row("per-epoch overhead (checkpoint, val, vis)", f"{r['overhead_s']:.2f} s")
    if m.get("nan"):
        p.row("steps not applied (non-finite)", str(len(m["nan"])))


def part_train_fp32(p: Part, plan: Plan, ctx: dict) -> None:
    r = _train(plan, ctx, "train_fp32", plan.long_minutes, plan.long_steps, amp=False)
    ctx["fp32"] = r
    _train_rows(p, r)
    lf = loss_falls(r["metrics"]["step"])
    hours = projected_hours(r["epoch_ips"], r["overhead_s"])
    val = r["metrics"].get("val", [])
    p.figures.update(loss_first=lf["first"], loss_last=lf["last"], projected_hours=hours)
    p.row("projected 500 epochs x 6,000 images", f"{hours:.1f} h", "<= 8 h")
    if val:
        iou = val[-1].get("full/pred/mean_iou", float("nan"))
        p.figures["val_mask_iou"] = iou
        p.row(f"validation mask IoU (epoch {val[-1]['epoch']}, on the device)", f"{iou:.3f}")
    p.row("loss, first tenth -> last tenth of the logged steps", f"{lf['first']:.3f} -> {lf['last']:.3f}",
          f"last <= {LOSS_FALL:g} x first", _verdict(lf["falls"], plan))
    if not lf["falls"] and not plan.quick:
        raise Failure(f"the loss did not fall: {lf['first']:.3f} -> {lf['last']:.3f}")


def part_train_amp(p: Part, plan: Plan, ctx: dict) -> None:
    r = _train(plan, ctx, "train_amp", plan.amp_minutes, plan.amp_steps, amp=True)
    ctx["amp"] = r
    _train_rows(p, r)
    if plan.device == "cpu":
        p.row("note", "--amp has no effect on the CPU (CUDA only)")
    if "fp32" not in ctx:
        raise Failure("no float32 run to compare the loss curve with")
    c = compare_curves(ctx["fp32"]["metrics"]["step"], r["metrics"]["step"], plan.window)
    p.figures.update(curve=c)
    ok = c["max_rel"] <= AMP_BAND
    p.row(f"loss vs float32, {plan.window}-step means over {c['steps']} steps",
          f"max {c['max_rel']:.1%}, last {c['final_rel']:.1%}", f"<= {AMP_BAND:.0%}", _verdict(ok, plan))
    if not ok and not plan.quick:
        raise Failure(f"--amp loss curve differs from float32 by {c['max_rel']:.1%} (band {AMP_BAND:.0%})")


def part_encoder(p: Part, plan: Plan, ctx: dict) -> None:
    import torch

    from cmr_cli.mesh import symmetric_icosphere
    from cmr_cli.model import CMRNet, MeshTopology, ModelConfig, ResNet18Trunk

    dev = torch.device(plan.device)
    B, S = plan.batch, plan.image_size
    x = torch.rand(B, 3, S, S, device=dev)
    torch.manual_seed(0)
    trunk = ResNet18Trunk().to(dev).train()
    net = CMRNet(ModelConfig(**plan.model), MeshTopology.from_symmetric_mesh(symmetric_icosphere(3), 3)).to(dev).train()

    def fwd_bwd(module, amp):
        def f():
            with torch.autocast(dev.type, torch.float16, enabled=amp):
                y = module(x)
            parts = (y.verts, y.cam, y.uv_image) if hasattr(y, "verts") else (y,)
            sum(t.float().sum() for t in parts).backward()  # float32 sums: no float16 overflow
        return f

    for amp in ((False, True) if dev.type == "cuda" else (False,)):
        tag = "amp" if amp else "fp32"
        for what, module in (("trunk", trunk), ("network", net)):
            t = median_time(fwd_bwd(module, amp), plan.encoder_runs, dev, warm=plan.warm)
            p.figures[f"{what}_{tag}_ips"] = B / t
            label = ("ResNet-18 trunk (the ceiling)" if what == "trunk" else "whole network (encoder + heads)")
            p.row(f"{label} fwd+bwd, {S} px, B {B}, {tag}", f"{B / t:.1f} img/s ({t * 1e3:.1f} ms)")
    ctx["encoder"] = p.figures


def part_breakdown(p: Part, plan: Plan, ctx: dict) -> None:
    out = run_cmd([BENCH / "bench_train.py", *plan.breakdown_args, "--device", plan.device],
                  ctx["logs"] / "breakdown.log", 600)
    lines = out.splitlines()
    head = next((ln for ln in lines if ln.startswith("preset")), None)
    if head is None:
        raise Failure("bench_train.py printed no table")
    # preset px B img/s <stages ... total> enc-only "enc img/s" ratio (seconds per step)
    cols = head.split()[4:]
    if "total" not in cols:
        raise Failure("bench_train.py's table has no total column")
    cols = cols[:cols.index("total") + 1]
    for ln in lines[lines.index(head) + 1:]:
        parts = ln.split()
        if len(parts) >= 4 + len(cols) and parts[1].isdigit():
            vals = dict(zip(cols, map(float, parts[4:4 + len(cols)])))
            p.figures[parts[0]] = {"px": int(parts[1]), "batch": int(parts[2]), "ips": float(parts[3]), **vals}
            p.row(f"{parts[0]} preset, {parts[1]} px: seconds per step",
                  ", ".join(f"{k} {v:.3f}" for k, v in vals.items()))
    if not p.figures:
        raise Failure("no rows parsed from bench_train.py's table")
    ctx["breakdown"] = p.figures


def part_renderer(p: Part, plan: Plan, ctx: dict) -> None:
    import torch

    sys.path.insert(0, str(BENCH))
    import bench_render  # noqa: E402  (its cases and inputs, run here on the device)

    dev = torch.device(plan.device)
    kinds = [k for k in bench_render.KINDS if not k.endswith("dense")]
    for level in plan.render_levels:
        inputs = tuple(t.to(dev) for t in bench_render._inputs(plan.render_batch, level))
        for size in plan.render_sizes:
            for kind in kinds:
                fwd = median_time(lambda: bench_render._step(kind, size, inputs, False), plan.render_runs, dev)
                if dev.type == "cuda":
                    torch.cuda.reset_peak_memory_stats(dev)
                both = median_time(lambda: bench_render._step(kind, size, inputs, True), plan.render_runs, dev)
                peak = torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else float("nan")
                key = f"{kind} {20 * 4 ** level} faces {size} px"
                p.figures[key] = {"fwd_ms": fwd * 1e3, "fwdbwd_ms": both * 1e3, "peak_mib": peak}
                p.row(key, f"fwd {fwd * 1e3:.1f} ms, fwd+bwd {both * 1e3:.1f} ms"
                      + (f", peak {peak:.0f} MiB" if math.isfinite(peak) else ""))
    net = bench_render.resnet18().to(dev)
    for size in plan.render_sizes:
        x = torch.randn(plan.render_batch, 3, size, size, device=dev)
        t = median_time(lambda: net(x).sum().backward(), plan.render_runs, dev)
        p.figures[f"resnet18 {size} px"] = {"fwdbwd_ms": t * 1e3}
        sil = p.figures.get(f"sil fused 1280 faces {size} px", {}).get("fwdbwd_ms", float("nan"))
        tex = p.figures.get(f"tex 1280 faces {size} px", {}).get("fwdbwd_ms", float("nan"))
        p.row(f"ResNet-18 fwd+bwd {size} px, B {plan.render_batch}",
              f"{t * 1e3:.1f} ms; sil fused + tex (1280 faces) = {(sil + tex) / (t * 1e3):.2f} of it")
    ctx["renderer"] = p.figures


def _predictor_api():
    """``(load(checkpoint, device), prepare(path, crop_size), predict(predictor, crops, names))``
    from cmr_cli.predict (internal names: the one place to change when they move)."""
    from cmr_cli.predict.predictor import Predictor
    from cmr_cli.predict.preprocess import prepare_image

    return Predictor.load, prepare_image, lambda pr, crops, names: pr.predict(crops, names)


def part_predict(p: Part, plan: Plan, ctx: dict) -> None:
    import torch

    if "collection" not in ctx:
        raise Failure("needs the collection part")
    folder = ctx["collection"] / "images" / "train"
    ckpt = ctx["fp32"]["run"] / "latest.pt" if "fp32" in ctx else ROOT / "models" / "synth-birds-cpu.pt"
    p.row("model", f"{ckpt.parent.name}/{ckpt.name}" + ("" if "fp32" in ctx else " (no float32 run: the shipped one)"))
    out = run_cmd(["-m", "cmr_cli", "predict", folder, "-o", ctx["work"] / "predict_out", "--format", "npz",
                   "--model", ckpt, "--device", plan.device, "--no-refine"], ctx["logs"] / "predict.log", 600)
    m = re.search(r"([\d.]+) s, ([\d.]+) images/s", " ".join(out.split()))
    if not m:
        raise Failure(f"cmr predict printed no images/s: {_last_line(out)}")
    ips = float(m.group(2))
    p.figures["cli_ips"] = ips
    p.row("cmr predict FOLDER --format npz (batch 16)", f"{ips:.1f} img/s ({m.group(1)} s)",
          f">= {TARGET_PREDICT_IPS:g}")
    load, prepare, predict = _predictor_api()
    dev = torch.device(plan.device)
    pr = load(ckpt, plan.device)
    paths = sorted(folder.iterdir())[:plan.predict_images]
    t = time.perf_counter()
    crops = [prepare(q, pr.crop_size) for q in paths]
    dec = len(crops) / (time.perf_counter() - t)
    p.figures["decode_ips"] = dec
    p.row("decode + crop, one thread", f"{dec:.1f} img/s")
    for bs in plan.predict_batches:
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)

        def everything(bs=bs):
            for i in range(0, len(crops), bs):
                predict(pr, crops[i:i + bs], [str(q) for q in paths[i:i + bs]])
        tn = median_time(everything, 1, dev)
        peak = torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else float("nan")
        p.figures[f"network_ips_b{bs}"] = len(crops) / tn
        p.figures[f"peak_mib_b{bs}"] = peak
        p.row(f"network + host copy, batch {bs}", f"{len(crops) / tn:.1f} img/s"
              + (f", peak GPU memory {peak:.0f} MiB" if math.isfinite(peak) else ""))
    ctx["predict"] = p.figures


PARTS = [("cuda-tests", "CUDA tests against the CPU (pytest -m cuda)", part_cuda_tests),
         ("collection", "synthetic collection", part_collection),
         ("train-fp32", "paper-preset training, float32, with validation", part_train_fp32),
         ("train-amp", "paper-preset training, --amp, against float32", part_train_amp),
         ("encoder", "encoder-only ceiling and the whole network", part_encoder),
         ("renderer", "renderer at 128 and 256 px (bench_render.py cases)", part_renderer),
         ("predict", "batch predict throughput and peak GPU memory", part_predict),
         ("breakdown", "where a training step's time goes (bench_train.py)", part_breakdown)]


# --------------------------------------------------------------------------- targets and the table

def targets(ctx: dict, quick: bool) -> list:
    """``(figure, value, target, verdict)`` of the device check's targets from the parts' figures."""
    rows = []

    def judge(ok):
        return "n/a" if ok is None else ("not judged (--quick)" if quick else ("met" if ok else "MISSED"))

    enc = ctx.get("encoder", {})
    for tag in ("fp32", "amp"):
        run = ctx.get(tag)
        ceiling = enc.get(f"trunk_{tag}_ips")
        if run is None:
            continue
        ips = run["epoch_ips"]
        ratio = ips / ceiling if ceiling else float("nan")
        rows.append((f"training {tag} / encoder ceiling {tag}", f"{f1(ips)} / {f1(ceiling)} = {ratio:.0%}"
                     if ceiling else f"{f1(ips)} / n/a", f">= {TARGET_RATIO:.0%}",
                     judge(ratio >= TARGET_RATIO if ceiling else None)))
        hours = projected_hours(ips, run["overhead_s"])
        rows.append((f"training {tag} images/s; 500 x 6,000 images", f"{f1(ips)}; {hours:.1f} h",
                     f">= {TARGET_TRAIN_IPS:g}; <= 8 h", judge(ips >= TARGET_TRAIN_IPS)))
    if "predict" in ctx:
        ips = ctx["predict"]["cli_ips"]
        rows.append(("cmr predict FOLDER, no export", f"{ips:.1f} img/s", f">= {TARGET_PREDICT_IPS:g}",
                     judge(ips >= TARGET_PREDICT_IPS)))
    return rows


def where_time_goes(ctx: dict) -> list:
    """Lines that say where training and predict time goes, from the parts that ran."""
    out = []
    for tag in ("fp32", "amp"):
        r = ctx.get(tag)
        if r and r["step_ips"] > 0:
            out.append(f"training {tag}: the step alone {f1(r['step_ips'])} img/s, whole epochs {f1(r['epoch_ips'])}: "
                       f"{1 - r['epoch_ips'] / r['step_ips']:.0%} of an epoch outside the step (data loading, "
                       f"logging); {r['overhead_s']:.1f} s between epochs")
    enc = ctx.get("encoder", {})
    if enc.get("trunk_fp32_ips") and enc.get("network_fp32_ips"):
        out.append(f"network fwd+bwd {f1(enc['network_fp32_ips'])} img/s vs trunk {f1(enc['trunk_fp32_ips'])}: the "
                   "heads (texture flow) cost the difference")
    for preset, b in ctx.get("breakdown", {}).items():
        total = b.get("total") or sum(v for k, v in b.items() if k not in ("px", "batch", "ips"))
        out.append(f"{preset} step {total:.3f} s: " + ", ".join(
            f"{k} {v / total:.0%}" for k, v in b.items() if k not in ("px", "batch", "ips", "total") and total))
    pr = ctx.get("predict")
    if pr:
        nets = [v for k, v in pr.items() if k.startswith("network_ips")]
        out.append(f"predict: decode + crop {f1(pr['decode_ips'])} img/s on one thread, network "
                   f"{' / '.join(f1(v) for v in nets)} img/s per batch size, the command {f1(pr['cli_ips'])}")
    return out


def table(parts: list, target_rows: list, notes: list) -> str:
    lines = []
    w = 52
    for p in parts:
        lines.append(f"== {p.name}: {p.title} [{p.status}{': ' + p.reason if p.reason else ''}] "
                     f"({p.seconds:.0f} s, {p.cpu_s:.0f} CPU s)")
        for fig, val, tgt, ver in p.rows:
            lines.append(f"  {fig:<{w}} {val}" + (f"   [target {tgt}]" if tgt else "") + (f" {ver}" if ver else ""))
    lines.append("== targets")
    for fig, val, tgt, ver in target_rows:
        lines.append(f"  {fig:<{w}} {val:<24} target {tgt:<18} {ver}")
    if notes:
        lines.append("== where the time goes")
        lines += [f"  {n}" for n in notes]
    return "\n".join(lines)


def _cpu_seconds() -> float:
    """CPU seconds (user + system) of this process and its finished children so far."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def _meta(plan: Plan) -> dict:
    import torch

    m = {"device": plan.device, "quick": plan.quick, "torch": torch.__version__, "python": platform.python_version(),
         "cpus": os.cpu_count(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    if plan.device.startswith("cuda"):
        prop = torch.cuda.get_device_properties(0)
        m.update(gpu=prop.name, gpu_memory_gib=round(prop.total_memory / 2**30, 1), cuda=torch.version.cuda)
    return m


def run_parts(plan: Plan, out: Path, work: Path, only: set | None = None, parts=None, budget_s: float = 1e9,
              echo=print) -> tuple[list, dict]:
    """Run the parts in order (``only``: those names), writing ``out/results.json`` after each."""
    ctx = {"out": out, "work": work, "logs": out / "logs"}
    ctx["logs"].mkdir(parents=True, exist_ok=True)
    meta = _meta(plan)
    done: list = []
    t0 = time.perf_counter()
    for name, title, fn in parts or PARTS:
        if only and name not in only:
            continue
        p = Part(name, title)
        t, c = time.perf_counter(), _cpu_seconds()
        if t - t0 > budget_s:
            p.status, p.reason = "FAILED", f"not run: past the {budget_s / 60:.0f}-minute budget"
        else:
            echo(f"[{time.perf_counter() - t0:6.0f} s] {name}: {title} ...", flush=True)
            try:
                fn(p, plan, ctx)
                p.status = "ok"
            except Failure as e:
                p.status, p.reason = "FAILED", str(e)
            except Exception as e:  # noqa: BLE001 - any break of a part is reported, the rest still run
                p.status, p.reason = "FAILED", f"{type(e).__name__}: {_last_line(str(e)) if str(e) else ''}"
                (ctx["logs"] / f"{name}.traceback.txt").write_text(traceback.format_exc())
        p.seconds, p.cpu_s = time.perf_counter() - t, _cpu_seconds() - c
        done.append(p)
        echo(f"         {name}: {p.status}{' - ' + p.reason if p.reason else ''} ({p.seconds:.0f} s)", flush=True)
        result = {"meta": meta, "parts": [asdict(q) for q in done], "targets": targets(ctx, plan.quick),
                  "where_time_goes": where_time_goes(ctx), "failed": [q.name for q in done if q.status != "ok"]}
        tmp = out / ".results.json.tmp"
        tmp.write_text(json.dumps(result, indent=1, default=str) + "\n")
        os.replace(tmp, out / "results.json")
    return done, ctx


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for results.json, table.txt and logs/")
    ap.add_argument("--device", default="cuda", help="cuda (default) or cpu (the dry run)")
    ap.add_argument("--quick", action="store_true", help="small sizes and few steps (the CPU dry run)")
    ap.add_argument("--only", default="", help="comma-separated part names: " + ", ".join(n for n, _, _ in PARTS))
    ap.add_argument("--work", type=Path, help="keep the work files (collection, runs) here (default: a temp folder)")
    ap.add_argument("--budget-minutes", type=float, default=7.5, help="start no part after this (default 7.5)")
    a = ap.parse_args(argv)
    import torch

    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print("device_check: --device cuda, but torch sees no CUDA device (use --device cpu --quick for the dry run)",
              file=sys.stderr)
        return 1
    only = {s.strip() for s in a.only.split(",") if s.strip()} or None
    unknown = (only or set()) - {n for n, _, _ in PARTS}
    if unknown:
        print(f"device_check: unknown part(s) {', '.join(sorted(unknown))}", file=sys.stderr)
        return 1
    plan = Plan.make(a.device, a.quick)
    a.out.mkdir(parents=True, exist_ok=True)
    work = a.work or Path(tempfile.mkdtemp(prefix="cmr_device_check_"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        parts, ctx = run_parts(plan, a.out, work, only, budget_s=a.budget_minutes * 60)
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    meta = _meta(plan)
    text = (f"cmr device check: {meta.get('gpu', 'CPU')} ({plan.device}), torch {meta['torch']}"
            f"{', CUDA ' + str(meta['cuda']) if meta.get('cuda') else ''}, {meta['cpus']} CPUs"
            f"{', --quick' if plan.quick else ''}\n" + table(parts, targets(ctx, plan.quick), where_time_goes(ctx)))
    print(text)
    (a.out / "table.txt").write_text(text + "\n")
    failed = [p.name for p in parts if p.status != "ok"]
    print(f"FAILED: {', '.join(failed)}" if failed else "every part ran")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
