"""``benchmarks/bench_refine.py``: it skips cleanly without a photo sample, and, given the
CUB sample in the release's layout (``$CMR_CUB_SAMPLE``; ``.ci/run`` sets it where the
sample is beside the checkout), the fit to the photo outlines the birds far better than the
one pass on a few val photos, with fewer spikes, and the annotated keypoints bring the
keypoints home."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_refine  # noqa: E402

SAMPLE = Path(os.environ.get("CMR_CUB_SAMPLE", "/nonexistent"))


def test_skips_without_a_sample(tmp_path, capsys):
    assert bench_refine.main([str(tmp_path / "nowhere")]) == 0
    assert "skipped" in capsys.readouterr().out


@pytest.mark.skipif(not (SAMPLE / "val_cub_cleaned.mat").is_file(), reason="no CUB sample: set CMR_CUB_SAMPLE to its folder")
def test_the_fit_outlines_the_val_photos_better_than_the_one_pass(tmp_path):
    js = tmp_path / "rows.json"
    assert bench_refine.main([str(SAMPLE), "--limit", "6", "--rows", "1,4,5", "--json", str(js),
                              "--work", str(tmp_path)]) == 0
    one, fit, kp = json.loads(js.read_text())
    assert one["row"] == "one pass" and fit["row"] == "refined, mirrored scores" and kp["row"] == "refined, keypoints"
    assert one["images"] == fit["images"] == 6
    assert fit["iou"] > one["iou"] + 0.1 and fit["iou"] > 0.7
    assert fit["spike"] < one["spike"]
    assert kp["pck@0.1"] > 0.9 and kp["pck@0.1"] >= one["pck@0.1"]
