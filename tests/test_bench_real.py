"""``benchmarks/bench_real.py``: it skips cleanly without a photo sample, and, given the
CUB sample of the photo model's card (a folder in the release's layout, named by
``$CMR_CUB_SAMPLE``), the shipped photo model scores on its val photos what its card says."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_real  # noqa: E402

SAMPLE = Path(os.environ.get("CMR_CUB_SAMPLE", "/nonexistent"))


def test_skips_without_a_sample(tmp_path, capsys):
    assert bench_real.main([str(tmp_path / "nowhere"), "--model", str(ROOT / "models" / "cub-photos-cpu.pt")]) == 0
    assert "skipped" in capsys.readouterr().out


@pytest.mark.skipif(not (SAMPLE / "val_cub_cleaned.mat").is_file(), reason="no CUB sample: set CMR_CUB_SAMPLE to its folder")
def test_the_photo_model_scores_its_card_on_the_val_photos(tmp_path):
    js = tmp_path / "row.json"
    assert bench_real.main([str(SAMPLE), "--model", str(ROOT / "models" / "cub-photos-cpu.pt"),
                            "--work", str(tmp_path), "--json", str(js)]) == 0
    row = json.loads(js.read_text())
    assert row["images"] == 114
    assert row["pck@0.1"] == pytest.approx(0.562, abs=0.005)
    assert row["rot_median_deg"] == pytest.approx(42.2, abs=0.5)
