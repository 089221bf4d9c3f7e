"""What a new user trips on at the command line's edges: exit codes, badly framed inputs,
outputs cmr wrote, output formats by extension, folder inputs, checkpoint errors (help and
messages are in test_cli_messages.py, a short run's outputs in test_train_run_outputs.py).

Each test runs the command line (``cmr_cli.cli.main``) on the tiny model of test_predict.py
and asserts the exit status, the one line said (naming the file or flag), and the files
written (their format by magic bytes).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cmr_cli.cli import main
from cmr_cli.export.images import save_image, written_by_cmr

from conftest import build_collection

sys.path.insert(0, str(Path(__file__).parent))
from test_predict import _save, _tiny_net  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return _save(_tiny_net(), tmp_path_factory.mktemp("ux") / "tiny.pt")


@pytest.fixture
def photo(tmp_path):
    rng = np.random.default_rng(3)
    p = tmp_path / "photo.jpg"
    Image.fromarray(rng.integers(0, 256, (60, 64, 3), dtype=np.uint8)).save(p, quality=90)
    return p


def _lines(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if ln.strip()]


def _one_error(capsys, *words) -> str:
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith("error:"), err
    for w in words:
        assert w in err[0], (w, err[0])
    return err[0]


# --------------------------------------------------------------------------- check --skip-bad

def test_check_skip_bad_reports_every_bad_image_and_exits_1(tmp_path, capsys):
    c = build_collection(tmp_path, n=5)
    assert main(["check", str(c.ann_path), "--images", str(c.images_dir), "--skip-bad"]) == 0  # all good
    capsys.readouterr()
    for i in (1, 3):
        (c.images_dir / c.records[i].rel_path).unlink()
    code = main(["check", str(c.ann_path), "--images", str(c.images_dir), "--skip-bad"])
    cap = capsys.readouterr()
    assert code == 1
    assert "3 of 5 images good; 2 bad" in cap.out
    for i in (1, 3):  # each bad image is listed by index and name
        assert f"image {i} ({c.records[i].rel_path})" in cap.out
    assert _lines(cap.err) == [f"error: {c.ann_path}: 2 of 5 images are bad (listed above)"]
    assert main(["check", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "report all the bad ones" in out and "exit status is still 1" in out


# --------------------------------------------------------------------------- framing

def test_a_wide_image_warns_once_and_still_predicts(tmp_path, model, capsys):
    wide = tmp_path / "wide.png"
    Image.new("RGB", (1600, 256), (90, 120, 200)).save(wide)
    out = tmp_path / "w.glb"
    assert main(["predict", str(wide), "-o", str(out), "--model", str(model), "--no-refine"]) == 0
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith(f"warning: {wide}:"), err
    assert "6.2:1" in err[0] and "fills 16% of the square crop" in err[0] and "--bbox" in err[0]
    assert out.read_bytes()[:4] == b"glTF"
    # A well framed image says nothing.
    sq = tmp_path / "sq.png"
    Image.new("RGB", (64, 60), (90, 120, 200)).save(sq)
    assert main(["predict", str(sq), "-o", str(tmp_path / "s.glb"), "--model", str(model), "--no-refine"]) == 0
    assert capsys.readouterr().err.strip() == ""


def test_tiny_images_and_boxes_are_refused(tmp_path, model, photo, capsys):
    tiny = tmp_path / "tiny.png"
    Image.new("RGB", (1, 1)).save(tiny)
    assert main(["predict", str(tiny), "-o", str(tmp_path / "t.glb"), "--model", str(model)]) == 1
    _one_error(capsys, str(tiny), "1 x 1", "at least 16 x 16")
    assert main(["predict", str(photo), "--bbox", "5,5,6,6", "-o", str(tmp_path / "b.glb"), "--model",
                 str(model)]) == 1
    _one_error(capsys, "--bbox 5,5,6,6", "2 x 2", "at least 16 x 16")
    assert not (tmp_path / "t.glb").exists() and not (tmp_path / "b.glb").exists()
    # A mask whose box is too small: named.
    m = np.zeros((60, 64), np.uint8)
    m[10:14, 10:30] = 255
    Image.fromarray(m).save(tmp_path / "m.png")
    assert main(["predict", str(photo), "--mask", str(tmp_path / "m.png"), "-o", str(tmp_path / "m.glb"),
                 "--model", str(model)]) == 1
    _one_error(capsys, "m.png", "20 x 4")


def test_a_partly_outside_box_is_clipped_and_said_once(tmp_path, model, photo, capsys):
    assert main(["predict", str(photo), "--bbox", "10,10,200,50", "-o", str(tmp_path / "c.glb"), "--model",
                 str(model), "--no-refine"]) == 0
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and "clipped to 10,10,63,50" in err[0], err


def test_small_box_warns_that_it_is_enlarged():
    from cmr_cli.predict.preprocess import choose_box, framing_warning

    b = np.array([10.0, 10.0, 29.0, 29.0])  # 20 x 20 pixels for a 64-pixel network input
    w = framing_warning(20, 20, choose_box(200, 200, b), 64)
    assert w is not None and "20 pixels across" in w and "3.2x" in w and "fills" not in w
    assert framing_warning(40, 36, choose_box(200, 200, np.array([0.0, 0.0, 39.0, 35.0])), 64) is None


def test_an_rgba_inputs_alpha_is_its_mask(tmp_path, model, capsys):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (80, 120, 3), dtype=np.uint8)
    alpha = np.zeros((80, 120), np.uint8)
    alpha[20:60, 70:110] = 255
    Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(tmp_path / "cut.png")
    Image.fromarray(alpha).save(tmp_path / "mask.png")
    Image.fromarray(rgb).save(tmp_path / "plain.png")
    base = ["--model", str(model)]
    assert main(["predict", str(tmp_path / "cut.png"), "-o", str(tmp_path / "a.glb"), "--json",
                 str(tmp_path / "a.json")] + base) == 0
    err = _lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith(f"note: {tmp_path / 'cut.png'}:") and "alpha" in err[0], err
    assert main(["predict", str(tmp_path / "plain.png"), "--mask", str(tmp_path / "mask.png"), "-o",
                 str(tmp_path / "b.glb"), "--json", str(tmp_path / "b.json")] + base) == 0
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    assert a["crop"] == b["crop"]  # the same box as --mask with that alpha


# --------------------------------------------------------------------------- outputs cmr wrote

def test_readme_order_in_one_folder_and_force(tmp_path, model, photo, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = ["--model", str(model)]
    assert main(["predict", str(photo), "-o", "bird.glb", "--preview", "bird.png"] + m) == 0
    assert written_by_cmr("bird.png")
    assert main(["predict", str(photo), "-o", "bird.obj"] + m) == 0  # replaces cmr's own preview
    assert Path("bird.obj").is_file() and written_by_cmr("bird.png")  # now the OBJ's (marked) texture
    capsys.readouterr()
    # A picture of the user's: refused without --force, replaced with it.
    Image.new("RGB", (20, 20), (1, 2, 3)).save("mine.png")
    theirs = Path("mine.png").read_bytes()
    assert main(["predict", str(photo), "-o", "mine.obj"] + m) == 1
    _one_error(capsys, "mine.png", "cmr did not write", "--force")
    assert Path("mine.png").read_bytes() == theirs and not Path("mine.obj").exists()
    assert main(["predict", str(photo), "-o", "mine.obj", "--force"] + m) == 0
    assert Path("mine.png").read_bytes() != theirs
    capsys.readouterr()
    # The input photo is never replaced, --force or not.
    Image.new("RGB", (40, 40), (9, 9, 9)).save("snap.png")
    snap = Path("snap.png").read_bytes()
    assert main(["predict", "snap.png", "-o", "snap.obj", "--force"] + m) == 1
    _one_error(capsys, "snap.png", "overwrite an input")
    assert Path("snap.png").read_bytes() == snap


def test_texture_transfer_force(tmp_path, model, photo, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Image.new("RGB", (64, 60), (200, 100, 50)).save("b.jpg")
    Path("photo_on_b.png").write_bytes(b"the user's own file")
    m = ["--model", str(model)]
    assert main(["texture-transfer", str(photo), "b.jpg"] + m) == 1
    _one_error(capsys, "photo_on_b.png", "--force")
    assert Path("photo_on_b.png").read_bytes() == b"the user's own file"
    assert main(["texture-transfer", str(photo), "b.jpg", "--force"] + m) == 0
    assert written_by_cmr("photo_on_b.png")
    assert main(["texture-transfer", str(photo), "b.jpg"] + m) == 0  # its own preview now: replaced


# --------------------------------------------------------------------------- formats by extension

def test_previews_and_turntables_honour_their_extension(tmp_path, model, photo, capsys):
    m = ["--model", str(model), "--preview-size", "32"]
    o = ["-o", str(tmp_path / "p.glb")]
    assert main(["predict", str(photo)] + o + ["--preview", str(tmp_path / "p.jpg"), "--turntable",
                                               str(tmp_path / "t.webp")] + m) == 0
    assert (tmp_path / "p.jpg").read_bytes()[:3] == b"\xff\xd8\xff"
    t = (tmp_path / "t.webp").read_bytes()
    assert t[:4] == b"RIFF" and t[8:12] == b"WEBP" and b"ANIM" in t[:200]
    assert main(["predict", str(photo)] + o + ["--preview", str(tmp_path / "p.webp"), "--turntable",
                                               str(tmp_path / "t.gif")] + m) == 0
    assert (tmp_path / "p.webp").read_bytes()[8:12] == b"WEBP"
    assert (tmp_path / "t.gif").read_bytes()[:6] == b"GIF89a"
    with Image.open(tmp_path / "t.gif") as g:
        assert g.n_frames == 36
    capsys.readouterr()
    assert main(["predict", str(photo)] + o + ["--preview", str(tmp_path / "p.bmp")] + m) == 1
    _one_error(capsys, "p.bmp", "--preview", ".png", ".jpg", ".webp")
    from cmr_cli.export.images import _h264_available

    code = main(["predict", str(photo)] + o + ["--turntable", str(tmp_path / "t.mp4")] + m)
    if _h264_available():
        assert code == 0 and (tmp_path / "t.mp4").read_bytes()[4:8] == b"ftyp"
    else:
        assert code == 1 and not (tmp_path / "t.mp4").exists()
        _one_error(capsys, "t.mp4", "--turntable", ".gif", ".webp")
    assert not (tmp_path / "p.bmp").exists()


def test_no_extension_is_not_a_folder(tmp_path, model, photo, capsys):
    assert main(["predict", str(photo), "-o", str(tmp_path / "out"), "--model", str(model)]) == 1
    _one_error(capsys, "out", "-o has no extension", ".glb", "/")
    assert not (tmp_path / "out").exists()
    assert main(["predict", str(photo), "-o", str(tmp_path / "out") + "/", "--model", str(model)]) == 0
    assert (tmp_path / "out" / "photo.glb").read_bytes()[:4] == b"glTF"
    capsys.readouterr()
    # Several images: --preview with a picture extension is not silently a folder.
    assert main(["predict", str(photo), str(photo), "-o", str(tmp_path / "many"), "--preview",
                 str(tmp_path / "pv.png"), "--model", str(model)]) == 1
    _one_error(capsys, "pv.png", "--preview names a folder")


def test_sfm_and_init_meanshape_refuse_other_extensions(tmp_path, capsys):
    c = build_collection(tmp_path, n=4)
    assert main(["sfm", str(c.ann_path), "-o", str(tmp_path / "x.txt")]) == 1
    _one_error(capsys, "x.txt", ".mat")
    assert not (tmp_path / "x.txt").exists()
    assert main(["sfm", str(c.ann_path), "--preview", str(tmp_path / "s.tga")]) == 1
    _one_error(capsys, "s.tga", "--preview", ".png")
    assert main(["init-meanshape", str(tmp_path / "sfm.mat"), "-o", str(tmp_path / "ms.mat")]) == 1
    _one_error(capsys, "ms.mat", ".npz")


def test_shape_space_does_not_make_a_folder_named_like_a_file(tmp_path, model, capsys):
    c = build_collection(tmp_path, n=4)
    assert main(["export", str(model), "--shape-space", str(tmp_path), "-o", str(tmp_path / "e.glb")]) == 1
    _one_error(capsys, "e.glb", "folder", "--format")
    assert not (tmp_path / "e.glb").exists()
    del c


def test_save_image_writes_the_format_with_the_marker(tmp_path):
    from cmr_cli.errors import CmrError

    a = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    magic = {"png": b"\x89PNG", "jpg": b"\xff\xd8\xff", "jpeg": b"\xff\xd8\xff", "webp": b"RIFF"}
    for ext, head in magic.items():
        p = save_image(a, tmp_path / f"x.{ext}")
        assert p.read_bytes()[:len(head)] == head and written_by_cmr(p)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "x.png")), a)  # lossless
    with pytest.raises(CmrError, match=r"\.png, \.jpg, \.jpeg or \.webp"):
        save_image(a, tmp_path / "x.tif")
    Image.fromarray(a).save(tmp_path / "plain.png")
    assert not written_by_cmr(tmp_path / "plain.png")
    (tmp_path / "junk.png").write_bytes(b"\x89PNG not really")
    assert not written_by_cmr(tmp_path / "junk.png")


# --------------------------------------------------------------------------- folder inputs

def test_folder_input_leaves_out_pictures_cmr_wrote(tmp_path, model, photo, capsys):
    assert main(["predict", str(photo), "-o", str(tmp_path / "x.glb"), "--preview",
                 str(tmp_path / "photo-preview.png"), "--model", str(model)]) == 0
    capsys.readouterr()
    assert main(["predict", str(tmp_path), "-o", str(tmp_path / "out") + "/", "--model", str(model),
                 "--no-refine"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["photo.glb"]
    err = [ln for ln in _lines(capsys.readouterr().err) if not ln.startswith("predict ")]  # less the bar
    assert len(err) == 1 and err[0].startswith("note:") and "photo-preview.png" in err[0], err


def test_examples_images_holds_only_photos():
    imgs = sorted((REPO / "examples" / "images").iterdir())
    assert imgs and not [p.name for p in imgs if written_by_cmr(p) or "preview" in p.name]
    readme = (REPO / "README.md").read_text()
    assert "](examples/figures/bird-1-preview.png)" in readme
    assert written_by_cmr(REPO / "examples" / "figures" / "bird-1-preview.png")


# --------------------------------------------------------------------------- checkpoint errors

def test_checkpoint_errors_say_what_the_file_is(tmp_path, model, photo, capsys, monkeypatch):
    torch.save(torch.nn.Linear(2, 2), tmp_path / "random.pt")
    torch.save({"w": torch.zeros(3)}, tmp_path / "dict.pt")
    (tmp_path / "notes.txt").write_text("hello\n")
    o = ["-o", str(tmp_path / "a.glb")]
    for name, what in (("random.pt", "a torch file of something else"), ("dict.pt", "a torch file of something"),
                       ("notes.txt", "a text file")):
        assert main(["predict", str(photo)] + o + ["--model", str(tmp_path / name)]) == 1
        line = _one_error(capsys, name, what, "--model", "cmr train")
        assert "KeyError" not in line
    assert main(["predict", str(photo)] + o + ["--model", str(photo)]) == 1
    _one_error(capsys, "is an image (JPEG)", "cmr train")
    # A run folder: its latest.pt.
    run = tmp_path / "runs" / "birds"
    run.mkdir(parents=True)
    (run / "latest.pt").write_bytes(Path(model).read_bytes())
    assert main(["predict", str(photo)] + o + ["--model", str(run)]) == 0
    capsys.readouterr()
    assert main(["predict", str(photo)] + o + ["--model", str(run.parent)]) == 1
    _one_error(capsys, "runs", "folder without latest.pt")
    # cmr export of a photo: an image, and what to run instead.
    assert main(["export", str(photo), "-o", str(tmp_path / "e.glb")]) == 1
    _one_error(capsys, "is an image (JPEG)", "cmr predict")
    assert main(["export", str(run), "--mean-shape", "-o", str(tmp_path / "m.glb")]) == 0
    capsys.readouterr()
    # $CMR_MODEL naming a missing file: the variable is named.
    monkeypatch.setenv("CMR_MODEL", str(tmp_path / "gone.pt"))
    assert main(["predict", str(photo)] + o) == 1
    _one_error(capsys, "gone.pt", "$CMR_MODEL")
    monkeypatch.setenv("CMR_MODEL", str(tmp_path / "notes.txt"))
    assert main(["predict", str(photo)] + o) == 1
    _one_error(capsys, "notes.txt", "$CMR_MODEL", "a text file")


def test_evaluate_takes_a_run_folders_latest(tmp_path, model, capsys):
    from cmr_cli.model.load import checkpoint_file

    run = tmp_path / "run"
    run.mkdir()
    (run / "latest.pt").write_bytes(Path(model).read_bytes())
    assert checkpoint_file(run) == run / "latest.pt"
    c = build_collection(tmp_path / "col", n=4)
    code = main(["evaluate", str(run), "--annotations", str(c.ann_path), "--images", str(c.images_dir),
                 "--max-3d", "0"])
    cap = capsys.readouterr()
    assert "no such checkpoint" not in cap.err and "folder" not in cap.err, cap.err
    assert code == 0, cap.err
