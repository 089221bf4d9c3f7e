"""``cmr train`` and ``cmr evaluate`` end to end on a tiny collection (real `cmr sfm` and
`cmr init-meanshape` outputs, found in the folder by their default names)."""

import json

import pytest

from cmr_cli.cli import main
from conftest import synth_training_folder

SMALL = ["--image-size", "48", "--mask-size", "48", "--tex-render-size", "48", "--uv-size", "16x32",
         "--tex-upconv", "2", "--batch-size", "8", "--device", "cpu"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return synth_training_folder(tmp_path_factory.mktemp("coll") / "birds", n_train=16, n_test=4, image_size=80,
                                 seed=5, subdivisions=2)


def test_train_then_evaluate(folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", str(folder), "--out", str(run), "--epochs", "1", "--weight", "vert2kp=0.5"] + SMALL) == 0
    out = capsys.readouterr()
    assert "random weights" in out.out + out.err and "texture loss: l1-ssim" in out.out + out.err
    opts = json.loads((run / "options.json").read_text())
    assert opts["train"]["weights"]["vert2kp"] == 0.5 and opts["train"]["image_size"] == 48
    assert opts["files"]["meanshape"].endswith("meanshape_train.npz")
    # Another run in the folder is refused; --resume extends it.
    assert main(["train", str(folder), "--out", str(run), "--epochs", "1"] + SMALL) == 1
    assert "another run" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(run), "--resume", "--epochs", "2", "--device", "cpu"]) == 0
    assert main(["train", str(folder), "--out", str(run), "--resume", "--lr", "1"]) == 1
    assert "its own options" in capsys.readouterr().err
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines if x["type"] == "epoch"] == [1, 2]

    js, png = tmp_path / "e.json", tmp_path / "e.png"
    assert main(["evaluate", str(run / "latest.pt"), str(folder), "--json", str(js), "--plot", str(png),
                 "--max-3d", "2", "--device", "cpu"]) == 0
    res = json.loads(js.read_text())
    assert res["num_images"] == 4 and "full/pred" in res["grid"] and "shape3d" in res and "rotation" in res
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "mask IoU" in out and "voxel IoU" in out
    # --plot writes the format its extension names, and refuses others before any work
    jpg = tmp_path / "e.jpg"
    assert main(["evaluate", str(run / "latest.pt"), str(folder), "--plot", str(jpg), "--max-3d", "0",
                 "--device", "cpu"]) == 0
    assert jpg.read_bytes()[:3] == b"\xff\xd8\xff"
    capsys.readouterr()
    assert main(["evaluate", str(run / "latest.pt"), str(folder), "--plot", str(tmp_path / "e.bmp"),
                 "--device", "cpu"]) == 1
    err = capsys.readouterr().err
    assert "--plot" in err and ".png" in err and not (tmp_path / "e.bmp").exists()


def test_bad_input(folder, tmp_path, capsys):
    assert main(["train", str(tmp_path / "nope"), "--out", str(tmp_path / "r")]) == 1
    assert "no such collection folder" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(tmp_path / "r"), "--subdivisions", "3"] + SMALL) == 1
    assert "subdivision 2, not 3" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(tmp_path / "r"), "--weight", "beak=1"] + SMALL) == 1
    assert "unknown term" in capsys.readouterr().err
    assert main(["train", str(folder), "--out", str(tmp_path / "r"), "--texture-loss", "perceptual"] + SMALL) == 1
    assert "l1-ssim" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 truncated")
    assert main(["evaluate", str(bad), str(folder)]) == 1
    assert "checkpoint" in capsys.readouterr().err
