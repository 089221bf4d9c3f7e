"""Regression inputs found by fuzzing (``tests/fuzz/run.py``): every file under
``tests/data/fuzz/<reader>/`` must make that reader raise the toolkit's ``CmrError``,
nothing else, and never crash the process (some of them crashed scipy's compiled .mat
reader with a segmentation fault). Needs no fuzzer installed.

The files are read in a child process so that a native crash fails this test instead of
killing pytest; the child prints one line per file.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
DATA = HERE / "data" / "fuzz"
READERS = ("mat", "sfm", "category", "image", "mask")

_CHILD = r"""
import json, sys, traceback
sys.path.insert(0, sys.argv[1])
import harnesses
from cmr_cli.errors import CmrError
for reader, path in json.loads(sys.argv[2]):
    try:
        harnesses.READERS[reader].target(__import__("pathlib").Path(path))
        print("NOERROR", reader, path, flush=True)
    except CmrError as e:
        msg = str(e)
        print("OK" if msg and "\n" not in msg else "MULTILINE", reader, path, flush=True)
    except BaseException as e:
        print("BUG", reader, path, type(e).__name__, str(e).splitlines()[0][:200] if str(e) else "", flush=True)
"""


def _files():
    return [(r, str(p)) for r in READERS for p in sorted((DATA / r).glob("*")) if p.is_file()]


def test_every_reader_has_regression_inputs():
    have = {r for r, _ in _files()}
    assert {"mat", "sfm"} <= have, have


def test_fuzz_regression_inputs_give_cmr_errors():
    files = _files()
    r = subprocess.run([sys.executable, "-c", _CHILD, str(HERE / "fuzz"), json.dumps(files)],
                       capture_output=True, text=True, timeout=300)
    lines = r.stdout.splitlines()
    done = {(ln.split(" ", 3)[1], ln.split(" ", 3)[2]) for ln in lines}
    missing = [f for f in files if tuple(f) not in done]
    assert r.returncode == 0, f"child died (status {r.returncode}) on {missing[:1]}: {r.stderr[-2000:]}"
    bad = [ln for ln in lines if not ln.startswith("OK ")]
    assert not bad, "\n".join(bad)
    assert len(lines) == len(files)


@pytest.mark.parametrize("reader", READERS)
def test_harness_seeds_are_valid_inputs(reader, tmp_path):
    """The seed corpus really is valid (so fuzzing starts from files the readers accept)."""
    sys.path.insert(0, str(HERE / "fuzz"))
    try:
        import harnesses
    finally:
        sys.path.remove(str(HERE / "fuzz"))
    R = harnesses.READERS[reader]
    for i, data in enumerate(R.seeds()):
        p = tmp_path / f"seed{i}{R.suffix}"
        p.write_bytes(data)
        R.target(p)  # raises on a bad seed
