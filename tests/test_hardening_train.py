"""Killed runs: ``cmr train`` stopped by ``--max-minutes`` and SIGKILLed at seeded
random moments, resumed with ``--resume`` each time, ends with exactly the weights, the
optimiser state and the per-step losses of an uninterrupted run with the same seed.

Tolerance: none. Every process runs with one thread (``OMP_NUM_THREADS=1``) and the
comparison is bit for bit (``torch.equal``), with every loss term on. (Until the
texture-flow barrier moved from OpenCV's distance transform, which depends on
uninitialised memory, to scipy's, a resumed run drifted from an uninterrupted one; the
runs here then had to turn that term off.)
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cmr_cli.checkpoint import load_checkpoint
from cmr_cli.cli import main
from conftest import synth_training_folder

TINY = ["--image-size", "48", "--mask-size", "48", "--tex-render-size", "48", "--uv-size", "8x16",
        "--tex-upconv", "1", "--batch-size", "4", "--epochs", "2", "--device", "cpu", "--vis-every", "100",
        "--save-every", "100", "--checkpoint-every-steps", "1", "--seed", "4"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def birds(tmp_path_factory):
    return synth_training_folder(tmp_path_factory.mktemp("killed") / "birds", n_train=8, n_test=2, image_size=64,
                                 seed=2, subdivisions=1)


def _cmd(birds, out, *extra):
    return [sys.executable, "-m", "cmr_cli", "train", str(birds), "--out", str(out), *extra]


def _run(args, timeout=300):
    return subprocess.run(args, capture_output=True, text=True, env=ENV, timeout=timeout)


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def _temp_files(run: Path) -> list[Path]:
    return [p for d in (run, run / "vis") if d.is_dir() for p in d.glob(".*tmp*")]


def _same_state(a, b) -> None:
    assert a.model.keys() == b.model.keys()
    for k in a.model:
        assert torch.equal(a.model[k], b.model[k]), k
    sa, sb = a.optimizer["state"], b.optimizer["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in sa[i]:
            assert torch.equal(torch.as_tensor(sa[i][k]), torch.as_tensor(sb[i][k])), (i, k)
    for k in ("epoch", "batch", "step"):
        assert a.train_state[k] == b.train_state[k], k


def test_max_minutes_and_sigkill_resume_to_the_uninterrupted_result(birds, tmp_path):
    ref = tmp_path / "ref"
    r = _run(_cmd(birds, ref, *TINY))
    assert r.returncode == 0, r.stderr
    want = load_checkpoint(ref / "latest.pt")
    assert want.train_state["step"] == 4

    run = tmp_path / "run"
    # A tiny --max-minutes budget: stops after the first step, at a batch boundary, with latest.pt.
    r = _run(_cmd(birds, run, *TINY, "--max-minutes", "0.0001"))
    assert r.returncode == 0, r.stderr
    assert "--max-minutes 0.0001 reached at step 1" in r.stdout + r.stderr
    ck = load_checkpoint(run / "latest.pt")
    assert (ck.train_state["epoch"], ck.train_state["batch"], ck.train_state["step"]) == (0, 1, 1)

    # SIGKILL at seeded random moments: during start-up, or just after a checkpoint was written.
    rng = random.Random(11)
    kills = 0
    for _ in range(3):
        if load_checkpoint(run / "latest.pt").train_state["step"] >= 4:
            break  # a fast machine finished in between
        before = (run / "latest.pt").stat().st_mtime_ns
        p = subprocess.Popen(_cmd(birds, run, "--resume", "--max-minutes", "60"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env=ENV)
        if rng.random() < 0.3:
            time.sleep(rng.uniform(0.1, 2.0))
        else:  # wait for progress (a new checkpoint), then kill somewhere in what follows
            t0 = time.monotonic()
            while p.poll() is None and (run / "latest.pt").stat().st_mtime_ns == before \
                    and time.monotonic() - t0 < 240:
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.3))
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
            kills += 1
        p.wait()
        # What a kill leaves always loads: latest.pt is the old or the new checkpoint, whole.
        ck = load_checkpoint(run / "latest.pt")
        assert 1 <= ck.train_state["step"] <= 4
    assert kills >= 1

    r = _run(_cmd(birds, run, "--resume", "--max-minutes", "60"))
    assert r.returncode == 0, r.stderr
    assert not _temp_files(run), _temp_files(run)
    got = load_checkpoint(run / "latest.pt")
    _same_state(got, want)
    assert [m["epoch"] for m in _metrics(run) if m["type"] == "epoch"] == [1, 2]  # whole lines only
    assert (run / "epoch_0002.pt").is_file()
    _same_state(load_checkpoint(run / "epoch_0002.pt"), want)


def test_run_killed_before_its_first_checkpoint_starts_again(birds, tmp_path, capsys):
    """A folder with options.json but no checkpoint (killed during start-up) is not a run to
    protect: --resume says what to do, and a plain ``cmr train`` starts it afresh."""
    run = tmp_path / "early"
    run.mkdir()
    (run / "options.json").write_text("{}\n")
    (run / "metrics.jsonl").write_text('{"type": "step", "st')  # a line cut by the kill
    (run / ".latest.pt.abc123.tmp.pt").write_bytes(b"PK\x03\x04 half a checkpoint")
    assert main(["train", str(birds), "--out", str(run), "--resume"]) == 1
    assert "stopped before its first checkpoint" in capsys.readouterr().err
    assert main(["train", str(birds), "--out", str(run), *TINY, "--max-steps", "1"]) == 0
    assert load_checkpoint(run / "latest.pt").train_state["step"] == 1
    assert not _temp_files(run)
    assert not (run / "metrics.jsonl").exists() or all(m["step"] <= 1 for m in _metrics(run))  # cut line gone
    assert json.loads((run / "options.json").read_text())["train"]["max_steps"] == 1
