"""``cmr train`` and ``cmr evaluate`` end to end on a tiny collection (real `cmr sfm` and
`cmr init-meanshape` outputs, found in the folder by their default names)."""

import json


from cmr_cli.cli import main
from conftest import SMALL



def test_train_then_evaluate(folder, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", str(folder), "--out", str(run), "--epochs", "1", "--weight", "vert2kp=0.5",
                 "--occlude", "0.5"] + SMALL) == 0
    out = capsys.readouterr()
    assert "random weights" in out.out + out.err and "texture loss: l1-ssim" in out.out + out.err
    opts = json.loads((run / "options.json").read_text())
    assert opts["train"]["weights"]["vert2kp"] == 0.5 and opts["train"]["image_size"] == 48
    assert opts["train"]["occlude"] == 0.5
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


def test_init_starts_from_a_checkpoint_and_refuses_a_mismatched_one(folder, tmp_path, capsys):
    """``--init CKPT``: a new run with the checkpoint's weights (its parameters unchanged but
    for one step at a vanishing learning rate), a fresh optimiser (one Adam step) and its own
    schedule; a checkpoint of another category, mesh or network size is one line, exit 1,
    and no run folder."""
    import torch

    from cmr_cli.checkpoint import load_checkpoint, save_checkpoint

    a = tmp_path / "a"
    assert main(["train", str(folder), "--out", str(a), "--epochs", "1"] + SMALL) == 0
    b = tmp_path / "b"
    assert main(["train", str(folder), "--out", str(b), "--init", str(a), "--max-steps", "1", "--lr", "1e-12",
                 "--seed", "3"] + SMALL) == 0
    out = capsys.readouterr().out
    assert "weights: from" in out and "fresh optimiser" in out
    ca, cb = load_checkpoint(a / "latest.pt"), load_checkpoint(b / "latest.pt")
    assert cb.train_state["step"] == 1 and ca.train_state["step"] >= 2
    # With the smooth shape basis (the default), the run stores its operators for the loader.
    lam = ca.model_config["shape_smoothing"]
    assert lam > 0 and ca.mesh["smoothing_lam"] == lam and ca.mesh["smoothing_operators"].shape[0] == 2
    assert json.loads((b / "options.json").read_text())["train"]["init"] == str(a)
    opt_steps = {int(s["step"]) for s in cb.optimizer["state"].values()}
    assert opt_steps == {1}  # fresh: one step, not the first run's count plus one
    moved = [k for k in ca.model if ca.model[k].is_floating_point() and "running" not in k
             and not torch.allclose(ca.model[k], cb.model[k], atol=1e-8, rtol=0)]
    assert moved == [], moved[:3]
    # A 2D keypoint head the checkpoint lacks starts fresh; every other weight is the checkpoint's.
    assert main(["train", str(folder), "--out", str(tmp_path / "k"), "--init", str(a), "--max-steps", "1",
                 "--lr", "1e-12", "--kp2d-head"] + SMALL) == 0
    ck = load_checkpoint(tmp_path / "k" / "latest.pt")
    assert ck.model_config["kp2d_head"] and tuple(ck.model["kp2d_predictor.weight"].shape)[0] == 2 * 15
    moved = [k for k in ca.model if ca.model[k].is_floating_point() and "running" not in k
             and not torch.allclose(ca.model[k], ck.model[k], atol=1e-8, rtol=0)]
    assert moved == [], moved[:3]
    # The smooth shape basis has no weights: a run without it may start from one with it.
    assert main(["train", str(folder), "--out", str(tmp_path / "c"), "--init", str(a), "--max-steps", "1",
                 "--shape-smoothing", "0"] + SMALL) == 0
    capsys.readouterr()

    def refused(args, *needles):
        r = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        assert main(["train", str(folder), "--out", str(r), "--max-steps", "1"] + SMALL + args) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error:") and "Traceback" not in err, err
        for n in needles:
            assert n in err, err
        assert not r.exists() or not any(r.iterdir())

    other = load_checkpoint(a / "latest.pt")
    other.category = {**other.category, "name": "fish", "keypoints": [f"k{i}" for i in range(15)]}
    save_checkpoint(tmp_path / "fish.pt", other)
    refused(["--init", str(tmp_path / "fish.pt")], "--init", "another category", "fish")
    assert main(["init-meanshape", str(folder / "sfm_train.mat"), "--subdivisions", "1",
                 "-o", str(tmp_path / "ms1.npz")]) == 0
    capsys.readouterr()
    refused(["--init", str(a), "--meanshape", str(tmp_path / "ms1.npz")], "--init", "mesh", "subdivision")
    refused(["--init", str(a), "--image-size", "64"], "--init", "image_size")
    refused(["--init", str(tmp_path / "missing.pt")], "missing.pt")


def test_evaluate_without_masks_gives_pck_and_the_camera_and_no_iou(folder, tmp_path, capsys):
    """A collection without masks (photos with boxes and keypoints only): ``cmr evaluate``
    scores PCK and the rotation against the SfM cameras, says in one line that IoU needs
    masks, and reports no IoU; with the masks back, the same PCK and an IoU."""
    import math

    from cmr_cli.data.annotations import read_annotations, write_annotations

    run = tmp_path / "run"
    assert main(["train", str(folder), "--out", str(run), "--max-steps", "2"] + SMALL) == 0
    recs = read_annotations(folder / "train.mat")
    for r in recs:
        r.mask = None
    write_annotations(tmp_path / "nomask.mat", recs)
    capsys.readouterr()
    common = ["--images", str(folder / "images"), "--sfm", str(folder / "sfm_train.mat"), "--device", "cpu",
              "--max-3d", "0"]
    js = tmp_path / "nomask.json"
    assert main(["evaluate", str(run), "--annotations", str(tmp_path / "nomask.mat"), "--json", str(js)]
                + common) == 0
    out = capsys.readouterr().out
    assert "mask IoU needs true masks, and none of the 16 images has one" in " ".join(out.split())
    res = json.loads(js.read_text())
    row = res["grid"]["full/pred"]
    assert res["num_with_mask"] == 0 and row["num_iou"] == 0 and math.isnan(row["mean_iou"])
    assert 0 <= row["pck@0.1"] <= 1 and row["num_images"] == 16
    r = res["rotation_vs_sfm"]
    assert r["num_images"] == 16 and 0 <= r["median_deg"] <= 180 and 0 <= r["share_under_30deg"] <= 1
    assert r["share_under_30deg"] + r["share_over_90deg"] <= 1 and (16 * r["share_over_90deg"]).is_integer()
    js2 = tmp_path / "mask.json"
    assert main(["evaluate", str(run), "--annotations", str(folder / "train.mat"), "--json", str(js2)]
                + common) == 0
    res2 = json.loads(js2.read_text())
    assert res2["grid"]["full/pred"]["pck@0.1"] == row["pck@0.1"]
    assert res2["num_with_mask"] == 16 and 0 < res2["grid"]["full/pred"]["mean_iou"] <= 1
    assert "needs true masks" not in capsys.readouterr().out


def test_training_without_masks(folder, tmp_path, capsys):
    """A collection without masks: ``cmr train`` stops with one line that names
    ``cmr masks`` and ``--allow-missing-masks`` (no Python parameter); with the flag a short
    run trains on keypoints, camera and priors, and its mask terms are 0."""
    from cmr_cli.data.annotations import read_annotations, write_annotations

    recs = read_annotations(folder / "train.mat")
    for r in recs:
        r.mask = None
    write_annotations(tmp_path / "nomask.mat", recs)
    args = ["train", "--annotations", str(tmp_path / "nomask.mat"), "--images", str(folder / "images"),
            "--sfm", str(folder / "sfm_train.mat"), "--meanshape", str(folder / "meanshape_train.npz"),
            "--max-steps", "2"] + SMALL
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "r1")]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cmr masks" in err and "--allow-missing-masks" in err, err
    assert "require_masks" not in err and "has_mask" not in err
    assert main(args + ["--out", str(tmp_path / "r2"), "--allow-missing-masks"]) == 0
    steps = [json.loads(x) for x in (tmp_path / "r2" / "metrics.jsonl").read_text().splitlines()]
    epochs = [x for x in steps if x["type"] == "epoch"]
    assert epochs and all(x["mask"] == 0 and x["tex"] == 0 and x["kp"] > 0 for x in epochs), epochs
