"""``benchmarks/device_check.py``: its CPU dry run end to end, and the helpers
that turn ``cmr train``'s metrics into the table's figures, on known answers."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "device_check.py"


@pytest.fixture(scope="module")
def dc():
    spec = importlib.util.spec_from_file_location("device_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def _epochs(ips, seconds, gaps):
    """Epoch records with these images/s and seconds, ``gaps[i]`` spent before epoch i + 2."""
    out, t = [], 0.0
    for i, (r, s) in enumerate(zip(ips, seconds)):
        t += s + (gaps[i - 1] if i else 0.0)
        out.append({"type": "epoch", "epoch": i + 1, "images_per_s": r, "seconds": s, "time": t})
    return out


def test_throughput_skips_the_first_epoch_and_measures_the_gaps(dc):
    steps = [{"step": 10 * k, "images_per_s": v, "time": float(k), "loss": 1.0}
             for k, v in enumerate([5.0, 6.0, 200.0, 210.0, 220.0], start=1)]
    m = {"epoch": _epochs([50.0, 100.0, 110.0, 120.0], [4.0, 2.0, 2.0, 2.0], [0.5, 1.5, 1.0]), "step": steps}
    r = dc.throughput(m, batch=16)
    assert r["epoch_ips"] == 110.0 and r["epochs_used"] == 3  # median of epochs 2-4
    assert r["step_ips"] == 210.0  # steps after the first 20
    assert r["overhead_s"] == pytest.approx(1.0)
    # No whole epoch: the wall clock of the logged steps (40 steps of 16 in 4 s).
    r = dc.throughput({"step": steps}, batch=16)
    assert r["epoch_ips"] == pytest.approx(40 * 16 / 4.0)
    assert dc.projected_hours(100.0, 0.0) == pytest.approx(500 * 60 / 3600)
    assert dc.projected_hours(100.0, 36.0) == pytest.approx(500 * 96 / 3600)


def test_curves_and_loss_fall(dc):
    ref = [{"step": s, "loss": 10.0 - s / 100} for s in range(10, 310, 10)]  # 30 records, to step 300
    amp = [{"step": s, "loss": (10.0 - s / 100) * (1.2 if s > 150 else 1.0)} for s in range(10, 210, 10)]
    c = dc.compare_curves(ref, amp, window=50)
    assert c["steps"] == 200 and c["windows"] == 4
    assert c["max_rel"] == pytest.approx(0.2) and c["final_rel"] == pytest.approx(0.2)
    assert c["ref"][0] == pytest.approx(9.7)  # the mean of steps 10..50
    same = dc.compare_curves(ref, ref[:20], window=50)
    assert same["max_rel"] == 0.0
    with pytest.raises(dc.Failure, match="no common"):
        dc.compare_curves(ref, [], window=50)
    lf = dc.loss_falls(ref)
    assert lf["first"] == pytest.approx(9.8) and lf["last"] == pytest.approx(7.1) and lf["falls"]
    assert not dc.loss_falls(list(reversed(ref)))["falls"]
    with pytest.raises(dc.Failure, match="cannot tell"):
        dc.loss_falls(ref[:1])


def test_a_broken_part_is_failed_and_the_others_still_run(dc, tmp_path, monkeypatch, capsys):
    def ok(p, plan, ctx):
        p.row("figure", "1.0")

    def refuses(p, plan, ctx):
        raise dc.Failure("the reason, in one line")

    def crashes(p, plan, ctx):
        raise ValueError("bad value\nsecond line")

    monkeypatch.setattr(dc, "PARTS", [("a", "first", refuses), ("b", "second", crashes), ("c", "third", ok)])
    assert dc.main(["--device", "cpu", "--out", str(tmp_path)]) == 1
    res = json.loads((tmp_path / "results.json").read_text())
    status = {p["name"]: (p["status"], p["reason"]) for p in res["parts"]}
    assert status == {"a": ("FAILED", "the reason, in one line"), "b": ("FAILED", "ValueError: second line"),
                      "c": ("ok", "")}
    assert res["failed"] == ["a", "b"]
    assert "Traceback" in (tmp_path / "logs" / "b.traceback.txt").read_text()
    out = capsys.readouterr().out
    assert "[FAILED: the reason, in one line]" in out and "FAILED: a, b" in out
    assert dc.main(["--device", "cpu", "--out", str(tmp_path), "--only", "nope"]) == 1


def test_cpu_dry_run(tmp_path):
    """``--device cpu --quick``: every part runs and the table and JSON hold their figures
    (the CUDA tests compare the CPU with itself here)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--quick", "--out", str(tmp_path),
                        "--budget-minutes", "60"], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    res = json.loads((tmp_path / "results.json").read_text())
    parts = {p["name"]: p for p in res["parts"]}
    assert list(parts) == ["cuda-tests", "collection", "train-fp32", "train-amp", "encoder", "renderer", "predict",
                           "breakdown"]
    assert all(p["status"] == "ok" for p in parts.values()), {k: p["reason"] for k, p in parts.items()}
    ct = parts["cuda-tests"]["figures"]
    assert ct["passed"] >= 9 and ct["failures"] == ct["errors"] == ct["skipped"] == 0
    fp32, amp = parts["train-fp32"]["figures"], parts["train-amp"]["figures"]
    assert (fp32["steps"], amp["steps"]) == (20, 10) and fp32["epoch_ips"] > 0 and fp32["projected_hours"] > 0
    assert amp["curve"]["max_rel"] == 0.0  # --amp is a no-op on the CPU: the same run twice
    assert parts["encoder"]["figures"]["trunk_fp32_ips"] > 0
    assert parts["predict"]["figures"]["cli_ips"] > 0 and parts["predict"]["figures"]["decode_ips"] > 0
    assert parts["breakdown"]["figures"]["cpu"]["total"] > 0
    assert len(res["targets"]) == 5 and all("not judged" in t[3] or t[3] == "n/a" for t in res["targets"])
    table = (tmp_path / "table.txt").read_text()
    for name in parts:
        assert f"== {name}:" in table
    assert "== targets" in table and "== where the time goes" in table
