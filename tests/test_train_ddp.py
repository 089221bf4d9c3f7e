"""Data-parallel training: 2 gloo processes on CPU against one process on the same total
batch. Several seconds of process start-up, so it runs only with ``CMR_TEST_DDP=1``."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

needs_ddp = pytest.mark.skipif(os.environ.get("CMR_TEST_DDP") != "1",
                               reason="set CMR_TEST_DDP=1 to run the 2-process DDP test")


def test_dist_batchnorm_is_batchnorm_in_one_process():
    import torch

    from cmr_cli.train.distributed import DistBatchNorm, sync_batchnorm

    torch.manual_seed(0)
    ref = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.Flatten(),
                              torch.nn.Linear(4 * 36, 5, bias=False), torch.nn.BatchNorm1d(5))
    import copy

    m = sync_batchnorm(copy.deepcopy(ref))
    assert isinstance(m[1], DistBatchNorm) and isinstance(m[4], DistBatchNorm)
    assert m.state_dict().keys() == ref.state_dict().keys()
    x = torch.randn(6, 3, 8, 8)
    for mode in ("train", "eval"):
        getattr(ref, mode)()
        getattr(m, mode)()
        assert torch.allclose(ref(x), m(x), atol=1e-6)
    assert torch.allclose(ref[1].running_var, m[1].running_var)

SCRIPT = r'''
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from test_train_loop import SoftRaster, _opts
from cmr_cli.train.files import resolve_files
from cmr_cli.train.loop import run_training
f = resolve_files(Path({coll!r}), "train", None, None, None, None, None, True, True)
run_training(f, _opts(epochs=1, max_steps=1, vis_every=100, save_every=100), {out!r}, renderer=SoftRaster(),
             show_progress=False, log=lambda s: None, device="cpu")
'''


@needs_ddp
def test_two_gloo_processes_match_one(tmp_path):
    here = Path(__file__).resolve().parent
    sys.path.insert(0, str(here))
    from test_train_loop import _meanshape, _sfm_from_gt

    coll = tmp_path / "birds"
    r = subprocess.run([sys.executable, "-m", "cmr_cli", "synth", str(coll), "--n-train", "16", "--n-test", "2",
                        "--image-size", "80", "--seed", "3", "--workers", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _sfm_from_gt(coll, "train")
    _meanshape(coll)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    runs = {}
    for name, launcher in (("one", [sys.executable]),
                           ("two", [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                                    "--master_port", "29517"])):
        script = tmp_path / f"{name}.py"
        script.write_text(SCRIPT.format(tests=str(here), coll=str(coll), out=str(tmp_path / name)))
        r = subprocess.run(launcher + [str(script)], capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        runs[name] = tmp_path / name
    steps = {}
    for name, run in runs.items():
        lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        steps[name] = {x["step"]: x for x in lines if x["type"] == "step"}
    # Step 1 starts from the same weights on the same 8 images: the same loss (the
    # two-process figure is the mean of the ranks' halves, with batch norm synchronised).
    assert steps["two"][1]["loss"] == pytest.approx(steps["one"][1]["loss"], rel=1e-4)
    import torch

    from cmr_cli.checkpoint import load_checkpoint

    a = load_checkpoint(runs["one"] / "latest.pt").model
    b = load_checkpoint(runs["two"] / "latest.pt").model
    keys = [k for k in a if a[k].is_floating_point()]
    n = sum(a[k].numel() for k in keys)
    off = sum(int(((a[k] - b[k]).abs() > 1e-5).sum()) for k in keys)
    print("fraction of weights differing after one step:", off / n)
    assert off / n < 0.05, off / n   # a different batch or unsynchronised BN moves nearly all weights
    assert torch.allclose(a["mean_free"], b["mean_free"], atol=1e-5)


def test_dist_batchnorm_statistics_match_batchnorm(monkeypatch):
    """The all-reduced path itself, in a one-process gloo group (all-reduce = identity)."""
    import socket

    import torch
    import torch.distributed as dist

    import cmr_cli.train.distributed as D

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=0, world_size=1)
    try:
        monkeypatch.setattr(D, "_on", lambda: True)
        torch.manual_seed(1)
        ref = torch.nn.BatchNorm2d(3)
        with torch.no_grad():
            ref.weight.uniform_(0.5, 1.5)
            ref.bias.uniform_(-1, 1)
        m = D.sync_batchnorm(torch.nn.Sequential(torch.nn.BatchNorm2d(3)))[0]
        m.load_state_dict(ref.state_dict())
        x = torch.randn(5, 3, 4, 4, requires_grad=True)
        x2 = x.detach().clone().requires_grad_(True)
        y_ref, y = ref.train()(x), m.train()(x2)
        assert torch.allclose(y_ref, y, atol=1e-5)
        (y_ref ** 2).sum().backward()
        (y ** 2).sum().backward()
        assert torch.allclose(x.grad, x2.grad, atol=1e-4)
        assert torch.allclose(ref.running_mean, m.running_mean, atol=1e-6)
        assert torch.allclose(ref.running_var, m.running_var, atol=1e-5)
        assert int(m.num_batches_tracked) == 1
    finally:
        dist.destroy_process_group()
