"""Ctrl-C: SIGINT to a running ``cmr synth``, ``cmr sfm`` or ``cmr train`` (sent
to the whole process group, as a terminal does) ends it with the one line "interrupted",
exit status 130, no traceback (not even from ``cmr synth``'s worker processes), no
temporary file, and the outputs that existed before byte-identical.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cmr_cli.checkpoint import load_checkpoint
from cmr_cli.cli import main
from cmr_cli.data.annotations import write_annotations

from conftest import make_record

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _start(args):
    # A new session (so the test can signal the whole group) with SIGINT at its default,
    # whatever the test runner's disposition.
    return subprocess.Popen([sys.executable, "-m", "cmr_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _cpu_seconds(pid: int) -> float:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _interrupt(p, ready, timeout=120.0):
    """Wait until ``ready()`` (or the process ends), then Ctrl-C the process group."""
    t0 = time.monotonic()
    while p.poll() is None and not ready() and time.monotonic() - t0 < timeout:
        time.sleep(0.02)
    assert p.poll() is None, f"ended before it could be interrupted: {p.communicate()}"
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=120)
    return p.returncode, out, err


def _check_interrupted(code, err):
    assert code == 130, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1] == "interrupted", err
    assert sum("interrupted" in ln for ln in lines) == 1, err


def _temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name]


def test_ctrl_c_during_synth(tmp_path):
    out = tmp_path / "birds"
    p = _start(["synth", out, "--n-train", "400", "--n-test", "1", "--image-size", "64", "--workers", "2"])
    train = out / "images" / "train"
    code, _, err = _interrupt(p, lambda: train.is_dir() and len(list(train.iterdir())) >= 3)
    _check_interrupted(code, err)
    assert not _temp_files(out)
    # No annotation file: the half-written collection cannot be mistaken for a whole one.
    assert not (out / "train.mat").exists() and not (out / "test.mat").exists()


def test_ctrl_c_during_sfm_keeps_the_previous_output(tmp_path):
    rng = np.random.default_rng(0)
    recs = [make_record(f"a/{i}.jpg", 60, 40, rng, mask=False) for i in range(2000)]
    ann = tmp_path / "train.mat"
    write_annotations(ann, recs)
    out = tmp_path / "sfm_train.mat"
    out.write_bytes(b"the previous SfM file")
    p = _start(["sfm", ann, "-o", out])
    # Past start-up (imports take about 1.5 s of CPU): the SfM itself is running.
    code, _, err = _interrupt(p, lambda: _cpu_seconds(p.pid) > 3.5)
    _check_interrupted(code, err)
    assert out.read_bytes() == b"the previous SfM file"
    assert not _temp_files(tmp_path)


def test_ctrl_c_during_train(tmp_path):
    d = tmp_path / "birds"
    assert main(["synth", str(d), "--n-train", "8", "--n-test", "1", "--image-size", "64", "--seed", "1",
                 "--workers", "1"]) == 0
    assert main(["sfm", str(d / "train.mat")]) == 0
    assert main(["init-meanshape", str(d / "sfm_train.mat"), "--subdivisions", "1"]) == 0
    run = tmp_path / "run"
    p = _start(["train", d, "--out", run, "--image-size", "48", "--mask-size", "48", "--tex-render-size", "48",
                "--uv-size", "8x16", "--tex-upconv", "1", "--batch-size", "4", "--device", "cpu", "--epochs", "50",
                "--checkpoint-every-steps", "1"])
    code, _, err = _interrupt(p, lambda: (run / "latest.pt").exists())
    _check_interrupted(code, err)
    assert not _temp_files(run)
    ck = load_checkpoint(run / "latest.pt")  # the newest whole checkpoint
    assert ck.train_state["step"] >= 1
    assert (run / "options.json").is_file()
