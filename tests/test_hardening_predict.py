"""``cmr predict`` on messy folders: unreadable images are skipped and named once
in the summary (exit status 1), Ctrl-C ends a folder run with one "interrupted" line,
exit 130 and no partial file, and the batch runner keeps nothing of a finished batch (so
memory does not grow with the number of images) -- on the tiny model of test_predict.py.
The memory figures at 100 and 1,000 images come from ``benchmarks/bench_predict_load.py``.
"""

from __future__ import annotations

import gc
import json
import os
import signal
import struct
import subprocess
import sys
import time
import weakref
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cmr_cli.cli import main
from cmr_cli.predict import load_prediction

sys.path.insert(0, str(Path(__file__).parent))
from test_predict import _huge_png, _save, _tiny_net  # noqa: E402

BAD = ("empty.jpg", "truncated.jpg", "truncated.png", "text.jpg", "bomb.png")


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return _save(_tiny_net(), tmp_path_factory.mktemp("hp") / "tiny.pt")


def _good_images(folder: Path, seed: int = 0) -> list[Path]:
    """Readable images of every kind a folder may hold: RGB JPEG, RGBA PNG, WebP,
    grayscale, palette, and a JPEG large enough to be decoded reduced."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    a = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    out = []
    im = Image.fromarray(a)
    for name, img, kw in (("rgb.jpg", im, {"quality": 90}), ("rgba.png", im.convert("RGBA"), {}),
                          ("pic.webp", im, {"quality": 80}), ("gray.jpg", im.convert("L"), {}),
                          ("palette.png", im.convert("P", palette=Image.Palette.ADAPTIVE, colors=16), {}),
                          ("big.jpg", im.resize((900, 700)), {"quality": 85})):
        img.save(folder / name, **kw)
        out.append(folder / name)
    return out


def _bad_images(folder: Path, jpg: Path, png: Path) -> list[Path]:
    """One unreadable file of each kind."""
    (folder / "empty.jpg").write_bytes(b"")
    (folder / "truncated.jpg").write_bytes(jpg.read_bytes()[:300])
    (folder / "truncated.png").write_bytes(png.read_bytes()[: len(png.read_bytes()) // 3])
    (folder / "text.jpg").write_text("not a JPEG at all\n" * 10)
    _huge_png(folder / "bomb.png", 60000, 60000)
    return [folder / n for n in BAD]


def _complete_glb(path: Path) -> bool:
    """A whole GLB: the header's length is the file's, and its JSON chunk parses."""
    b = path.read_bytes()
    if len(b) < 20 or b[:4] != b"glTF":
        return False
    version, length = struct.unpack("<II", b[4:12])
    jlen, jtype = struct.unpack("<II", b[12:20])
    if version != 2 or length != len(b) or jtype != 0x4E4F534A:
        return False
    return "meshes" in json.loads(b[20:20 + jlen])


def test_unreadable_images_are_skipped_and_each_named_once(tmp_path, model, capsys):
    src = tmp_path / "in"
    good = _good_images(src)
    bad = _bad_images(src, src / "rgb.jpg", src / "rgba.png")
    out = tmp_path / "out"
    # Batches of 4 mix good and bad images.
    rc = main(["predict", str(src), "-o", str(out), "--model", str(model), "--batch-size", "4"])
    cap = capsys.readouterr()
    assert rc == 1, cap.err
    assert "Traceback" not in cap.err and "internal error" not in cap.err
    assert f"{len(good)} of {len(good) + len(bad)} images" in cap.out
    lines = cap.err.splitlines()
    assert sum(f"{len(bad)} image(s) failed" in ln for ln in lines) == 1, cap.err
    for b in bad:
        named = [ln for ln in lines if b.name in ln]
        assert len(named) == 1, (b.name, cap.err)
        assert str(b) in named[0]
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{g.stem}.glb" for g in good)  # no temporary file
    assert all(_complete_glb(p) for p in out.iterdir())
    # The bomb is refused from its header, before any pixel is decoded.
    assert "too large" in next(ln for ln in lines if "bomb.png" in ln)


def test_every_image_good_exits_0_and_each_prediction_is_its_own(tmp_path, model, capsys):
    src = tmp_path / "in"
    good = _good_images(src, seed=1)
    out = tmp_path / "out"
    assert main(["predict", str(src), "-o", str(out), "--model", str(model), "--format", "npz",
                 "--batch-size", "4"]) == 0
    assert "failed" not in capsys.readouterr().err
    for g in good:
        p = load_prediction(out / f"{g.stem}.npz")
        with Image.open(g) as im:
            assert p.source == str(g) and tuple(p.image_size) == im.size


def test_batch_runner_keeps_nothing_of_a_finished_batch(tmp_path, model):
    """When a batch is predicted, every prediction and crop of the earlier batches is
    gone (garbage-collected), and after the run nothing of any batch is left: memory
    does not grow with the number of images."""
    from cmr_cli.predict.batch import run_predictions
    from cmr_cli.predict.predictor import Predictor

    pr = Predictor.load(model, "cpu")
    imgs = _good_images(tmp_path / "in")
    jobs = [(imgs[i % len(imgs)], tmp_path / "out" / f"{i}.npz", None, None, tmp_path / "js" / f"{i}.json")
            for i in range(10)]
    real = pr.predict
    refs: list[list] = []
    alive_at_call: list[int] = []

    def spy(crops, sources, texture_mode="predicted", **kw):
        gc.collect()
        alive_at_call.append(sum(r() is not None for batch in refs for r in batch))
        preds = real(crops, sources, texture_mode, **kw)
        refs.append([weakref.ref(p) for p in preds] + [weakref.ref(c.image) for c in crops])
        return preds

    pr.predict = spy
    res = run_predictions(pr, jobs, batch_size=3, atlas_size=64, stop_on_error=True)
    assert res.done == 10 and len(refs) == 4 and not res.failed
    assert alive_at_call == [0, 0, 0, 0]
    gc.collect()
    assert all(r() is None for batch in refs for r in batch)
    assert len(list((tmp_path / "out").iterdir())) == 10


def _start(args):
    # A new session (the test signals the whole group, as a terminal does) with SIGINT at
    # its default, whatever the test runner's disposition.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "cmr_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_ctrl_c_mid_folder_leaves_only_complete_files(tmp_path, model):
    src = tmp_path / "in"
    src.mkdir()
    rng = np.random.default_rng(2)
    n = 400
    for i in range(n):  # many small images: the run is far from done when it is interrupted
        Image.fromarray(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)).save(src / f"im{i:03d}.jpg")
    out = tmp_path / "out"
    p = _start(["predict", src, "-o", out, "--model", model, "--batch-size", "2"])
    t0 = time.monotonic()
    while p.poll() is None and time.monotonic() - t0 < 240:
        # finished outputs only: a temporary .NAME.*.tmp.glb ends in .glb too
        if out.is_dir() and len([q for q in out.iterdir() if q.name.endswith(".glb")
                                 and not q.name.startswith(".")]) >= 3:
            break
        time.sleep(0.01)
    assert p.poll() is None, f"ended before it could be interrupted: {p.communicate()}"
    os.killpg(p.pid, signal.SIGINT)
    stdout, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and lines[-1] == "interrupted", err
    assert sum("interrupted" in ln for ln in lines) == 1, err
    files = sorted(out.iterdir())
    assert 3 <= len(files) < n
    assert [f.name for f in files if not f.name.endswith(".glb")] == []  # no temporary file
    assert all(_complete_glb(f) for f in files), [f.name for f in files if not _complete_glb(f)]


def test_output_onto_an_input_is_refused_in_linear_time(tmp_path, monkeypatch):
    """The refusal to overwrite an input (same path, a symbolic or a hard link) looks each
    file up a bounded number of times: a folder of N images costs O(N), not O(N^2)."""
    from cmr_cli.errors import CmrError
    from cmr_cli.predict import run

    ins = []
    for i in range(300):
        (tmp_path / f"i{i}.jpg").write_bytes(b"x")
        ins.append(tmp_path / f"i{i}.jpg")
    (tmp_path / "sym.glb").symlink_to(ins[7])
    os.link(ins[9], tmp_path / "hard.glb")
    for bad in (ins[5], tmp_path / "sub" / ".." / "i3.jpg", tmp_path / "sym.glb", tmp_path / "hard.glb"):
        with pytest.raises(CmrError, match="overwrite an input"):
            run.check_not_inputs([tmp_path / "ok.glb", bad], ins)
    from cmr_cli.export import writers  # where the check's file lookups live

    lookups = []
    for name in ("_file_id", "_resolved"):
        real = getattr(writers, name)
        monkeypatch.setattr(writers, name, lambda p, real=real: lookups.append(p) or real(p))
    run.check_not_inputs([tmp_path / "out" / f"i{i}.glb" for i in range(300)], ins)  # none is an input
    assert len(lookups) <= 4 * 300


def test_obj_output_never_replaces_a_users_png_or_mtl(tmp_path, model, capsys):
    """`cmr predict photo.jpg -o bird.obj` writes bird.mtl and bird.png beside the OBJ; an
    unrelated bird.png or bird.mtl already there is refused and left byte-identical, while a
    previous cmr export of the same name is replaced."""
    img = tmp_path / "photo.jpg"
    Image.new("RGB", (64, 64), (200, 50, 50)).save(img)
    argv = ["predict", str(img), "-o", str(tmp_path / "bird.obj"), "--model", str(model)]
    for name in ("bird.png", "bird.mtl"):
        theirs = tmp_path / name
        theirs.write_bytes(b"the user's own file")
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert name in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert theirs.read_bytes() == b"the user's own file" and not (tmp_path / "bird.obj").exists()
        theirs.unlink()
    assert main(argv) == 0
    first = (tmp_path / "bird.png").read_bytes()
    assert main(argv) == 0 and (tmp_path / "bird.png").read_bytes() == first  # its own export: replaced
