"""What a short ``cmr train`` run shows and leaves: the progress line at 80 columns, the
validation line, epoch files and links, the labelled vis grids, the IoU plot, and
``cmr evaluate`` on an early checkpoint."""

from __future__ import annotations

import io
import json
import os
import re

import numpy as np
import pytest
import torch

from cmr_cli.cli import main
from test_cli_messages import _flat, _help  # noqa: E402
from conftest import SMALL



# --------------------------------------------------------------------------- a trained run

@pytest.fixture(scope="module")
def run(folder, tmp_path_factory):
    """Two epochs, an epoch file after each, validation and vis after each; the output of
    the call as the bar and the lines print it at 80 columns."""
    from cmr_cli import ui

    d = tmp_path_factory.mktemp("run") / "run"
    consoles = (ui.err_console, ui.console)
    saved = [(c._file, c._width) for c in consoles]  # None, None: follow sys.stdout/err and the terminal
    buf_err, buf_out = io.StringIO(), io.StringIO()
    ui.err_console.file, ui.console.file = buf_err, buf_out
    ui.err_console.width = ui.console.width = 80
    try:
        code = main(["train", str(folder), "--out", str(d), "--epochs", "2", "--save-every", "1", "--val",
                     "--val-every", "1", "--vis-every", "1"] + SMALL)
    finally:
        for c, (f, w) in zip(consoles, saved):
            c._file, c._width = f, w
    assert code == 0, buf_err.getvalue()[-500:]
    return d, buf_out.getvalue(), buf_err.getvalue()


def test_progress_line_fits_80_columns(run):
    _, out, err = run
    bar = [ln for ln in err.splitlines() if "step" in ln and "eta" in ln]
    assert bar, err[-400:]
    for ln in bar:
        assert len(ln) <= 80 and "…" not in ln, ln
        assert re.search(r"epoch 2/2 step 2/2", ln) and "img/s" in ln and re.search(r"eta \d+:\d\d:\d\d", ln)
    # loss terms are in the per-epoch summary, which is not cut (it may wrap)
    text = " ".join((out + err).split())  # lines printed under the bar go where the bar goes
    assert "epoch 1/2: loss" in text and "vert2kp" in text and "tex_dt" in text


def test_train_progress_keeps_rate_and_eta_with_large_counts():
    from rich.console import Console

    from cmr_cli.ui import train_progress

    f = io.StringIO()
    c = Console(file=f, width=80, force_terminal=False)
    p = train_progress(console=c)
    p.add_task("epoch 500/500 step 1234/1234", total=617000, completed=300000, info=" 123.4 img/s loss 12.3")
    c.print(p.get_renderable())
    line = f.getvalue().rstrip("\n")
    assert len(line) <= 80 and "epoch 500/500 step 1234/1234" in line and "123.4 img/s" in line and "eta" in line


def test_train_progress_eta_is_bounded_by_a_time_budget():
    """A time-budgeted run (the cpu preset's 55 minutes, 1,000 epochs at most) shows the
    time to the budget's end, not to the epoch cap, even before rich has a rate."""
    import time

    from rich.console import Console

    from cmr_cli.ui import train_progress

    def eta(**task):
        f = io.StringIO()
        c = Console(file=f, width=80, force_terminal=False)
        p = train_progress(console=c)
        p.add_task("epoch 3/1000 step 10/37", info=" 20.0 img/s loss 1.2", **task)
        c.print(p.get_renderable())
        m = re.search(r"eta (\d+):(\d\d):(\d\d)", f.getvalue())
        assert m, f.getvalue()
        return int(m[1]) * 3600 + int(m[2]) * 60 + int(m[3])

    left = eta(total=37000, completed=100, deadline=time.monotonic() + 50 * 60)
    assert 50 * 60 - 5 <= left <= 50 * 60
    # a finished budget reads 0, never a negative time
    assert eta(total=37000, completed=100, deadline=time.monotonic() - 10) == 0


def test_validation_line_follows_its_epoch_line(run):
    _, out, err = run
    lines = [ln for ln in (out + err).splitlines() if re.match(r"epoch \d+/\d+:", ln) or "validation:" in ln]
    kinds = ["epoch" if ln.startswith("epoch") else "val" for ln in lines]
    assert kinds == ["epoch", "val", "epoch", "val"], lines


def test_epoch_file_is_a_link_to_latest_and_survives_the_next_save(run, folder, tmp_path):
    import shutil

    from cmr_cli.checkpoint import load_checkpoint

    d0, _, _ = run
    d = tmp_path / "run"
    shutil.copytree(d0, d, copy_function=os.link)  # keep the links, cost nothing
    latest, e1, e2 = d / "latest.pt", d / "epoch_0001.pt", d / "epoch_0002.pt"
    assert os.stat(latest).st_ino == os.stat(e2).st_ino and os.stat(e1).st_ino != os.stat(e2).st_ino
    steps = load_checkpoint(e2).train_state["step"]
    assert main(["train", str(folder), "--out", str(d), "--resume", "--epochs", "3", "--device", "cpu"]) == 0
    assert os.stat(latest).st_ino != os.stat(e2).st_ino  # latest.pt moved on: a new file
    assert load_checkpoint(e2).train_state["step"] == steps  # the epoch file kept its content
    assert load_checkpoint(latest).train_state["step"] > steps
    assert os.stat(d / "epoch_0003.pt").st_ino == os.stat(latest).st_ino


def test_keep_copy_falls_back_to_a_copy(tmp_path, monkeypatch):
    from cmr_cli.checkpoint import keep_copy

    src = tmp_path / "a.pt"
    src.write_bytes(b"x" * 1000)
    assert keep_copy(src, tmp_path / "b.pt") is True
    assert os.stat(tmp_path / "b.pt").st_ino == os.stat(src).st_ino

    def no_link(*a, **k):
        raise OSError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    assert keep_copy(src, tmp_path / "c.pt") is False
    assert (tmp_path / "c.pt").read_bytes() == src.read_bytes()
    assert not list(tmp_path.glob(".*.tmp"))


def test_save_every_zero_keeps_no_epoch_files_and_help_says_the_size(folder, tmp_path, capsys):
    d = tmp_path / "r0"
    assert main(["train", str(folder), "--out", str(d), "--epochs", "1", "--save-every", "0"] + SMALL) == 0
    assert (d / "latest.pt").is_file() and not list(d.glob("epoch_*.pt"))
    capsys.readouterr()
    # resuming the finished run: nothing to do, no 0.0 images/s
    assert main(["train", str(folder), "--out", str(d), "--resume", "--device", "cpu"]) == 0
    cap = capsys.readouterr()
    assert "0.0 images/s" not in cap.out + cap.err and "nothing to do" in cap.out
    text = _flat(_help(capsys, "train"))
    assert "170 MB" in text and "0: keep none, only latest.pt" in text


# --------------------------------------------------------------------------- vis grid and plot

def test_vis_grid_is_labelled_and_large(run):
    from PIL import Image

    from cmr_cli.train.vis import MIN_CELL, OVERLAY_KEY

    d, _, _ = run
    img = np.asarray(Image.open(d / "vis" / "epoch_0001.png").convert("RGB"))
    H, W, _ = img.shape
    assert W >= 5 * MIN_CELL and (H - 48) % MIN_CELL == 0  # rows of MIN_CELL cells, a header and a footer
    head = img[:24]
    for j in range(5):  # every column has a title (dark text in its header cell)
        assert (head[:, j * W // 5:(j + 1) * W // 5].min(axis=2) < 100).sum() > 20
    foot = img[-24:].reshape(-1, 3)
    for colour, _ in OVERLAY_KEY:  # a swatch of each overlay colour
        assert (np.abs(foot.astype(int) - colour).sum(1) < 10).sum() >= 50


def test_iou_plot_legend_is_below_the_axes_and_equal_curves_both_show(tmp_path):
    from PIL import Image

    from cmr_cli.train.plot import _COLOURS, plot_curves

    x = np.linspace(0, 1, 50)
    y = (x < 0.6).astype(float)
    plot_curves(tmp_path / "p.png", x, {"a": y, "b": y, "c": y, "d": 1 - x}, size=(640, 480))
    img = np.asarray(Image.open(tmp_path / "p.png").convert("RGB")).astype(int)
    axes = img[40:480 - 50, 60:640 - 20]
    legend = img[480:]
    for k in range(3):  # three identical curves: each still visible in the axes, and keyed below them
        near = (np.abs(axes - _COLOURS[k]).sum(2) < 30).sum()
        assert near > 100, (k, near)
        assert (np.abs(legend - _COLOURS[k]).sum(2) < 30).sum() > 20
    # no legend text (black) in the axes' top-right corner, where it used to cover the curves
    corner = axes[8:80, -180:-4]
    assert (corner.max(axis=2) < 60).sum() == 0
    assert (legend.max(axis=2) < 100).sum() > 10  # the labels are below


# --------------------------------------------------------------------------- evaluate

def _random_rotations(n, rng):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=rng.integers(1 << 30)).as_matrix()


def _predictions(R_pred, R_sfm, mean_kp3d):
    from cmr_cli.camera import rotmat_to_quat
    from cmr_cli.train.evaluation import Predictions

    n = len(R_pred)
    cam = np.zeros((n, 7))
    cam[:, 0] = 1
    cam[:, 3:] = rotmat_to_quat(torch.from_numpy(R_pred)).numpy()
    sfm = np.zeros((n, 7))
    sfm[:, 0] = 1
    sfm[:, 3:] = rotmat_to_quat(torch.from_numpy(R_sfm)).numpy()
    nan = {(s, c): np.full(n, np.nan) for s in ("full", "mean") for c in ("pred", "sfm")}
    K = len(mean_kp3d)
    return Predictions(np.arange(n), nan, {k: np.zeros((n, K, 2)) for k in nan}, np.zeros((n, K, 3)), cam, sfm,
                       np.ones(n, bool), np.zeros((n, 3, 3)), np.zeros((3, 3)), np.zeros((n, K, 3)), mean_kp3d,
                       np.zeros((1, 3), int))


def test_rotation_scores_use_the_sfm_shape_not_the_checkpoint_keypoints():
    from cmr_cli.camera import axis_rotation_np
    from cmr_cli.train.evaluation import GroundTruth, score

    rng = np.random.default_rng(0)
    n, K = 12, 15
    gt_mean = rng.normal(size=(K, 3))
    R_gt = _random_rotations(n, rng)
    # The model's frame: the true frame turned by A (x_true = 1.7 A x_model + t).
    A = axis_rotation_np("z", 0.7) @ axis_rotation_np("x", -0.4)
    S_model = (gt_mean - 0.3) @ A / 1.7
    B = axis_rotation_np("y", 1.1)  # the test SfM file's own frame
    S_sfm = gt_mean @ B
    R_pred = R_gt @ A  # a perfect camera head
    R_sfm = R_gt @ B
    gt = GroundTruth(R_gt, np.zeros((n, K, 3)), gt_mean)
    untrained = np.full((K, 3), 0.01) + rng.normal(scale=1e-3, size=(K, 3))  # near-uniform keypoints
    res = score(_predictions(R_pred, R_sfm, untrained), gt, model_shape=S_model, sfm_shape=S_sfm)
    r = res["rotation"]
    assert r["median_deg"] < 1e-3 and r["share_under_30deg"] == 1.0
    assert r["median_deg_sfm"] < 1e-3 and r["share_under_30deg_sfm"] == 1.0
    assert res["frame_alignment"]["reliable"] and res["frame_alignment"]["residual"] < 1e-6
    assert abs(res["frame_alignment"]["scale"] - 1.7) < 1e-6
    # The SfM row does not change with the checkpoint's keypoints, nor without any SfM shape.
    other = score(_predictions(R_pred, R_sfm, rng.normal(size=(K, 3))), gt, model_shape=S_model, sfm_shape=S_sfm)
    assert other["rotation"]["median_deg_sfm"] == r["median_deg_sfm"]
    no_s = score(_predictions(R_pred, R_sfm, untrained), gt, model_shape=S_model)
    assert no_s["rotation"]["median_deg_sfm"] < 1e-3
    # Without the SfM shape the old fit on the model's keypoints is used, and flagged.
    fallback = score(_predictions(R_pred, R_sfm, untrained), gt)
    assert fallback["frame_alignment"]["reliable"] is False
    assert "learned mean keypoints" in fallback["frame_alignment"]["source"]
    # A share under 30 degrees that can be below 1: half the cameras 90 degrees off.
    R_half = R_pred.copy()
    R_half[::2] = R_half[::2] @ axis_rotation_np("x", np.pi / 2)
    assert score(_predictions(R_half, R_sfm, untrained), gt, model_shape=S_model)["rotation"][
        "share_under_30deg"] == 0.5


def test_evaluate_early_checkpoint_3d_is_sane_and_sfm_row_is_checkpoint_free(run, folder, tmp_path, capsys):
    d, _, _ = run
    scores = []
    for ck in ("epoch_0001.pt", "latest.pt"):
        js = tmp_path / f"{ck}.json"
        assert main(["evaluate", str(d / ck), str(folder), "--sfm", str(folder / "sfm_train.mat"), "--split", "train",
                     "--json", str(js), "--max-3d", "3", "--device", "cpu"]) == 0
        scores.append(json.loads(js.read_text()))
    out = capsys.readouterr().out
    assert "under 30 deg" in out and "frames aligned on the training SfM mean shape" in out
    a, b = scores
    assert a["frame_alignment"]["reliable"] and "stored in the checkpoint" in a["frame_alignment"]["source"]
    assert a["rotation"]["median_deg_sfm"] == b["rotation"]["median_deg_sfm"]
    assert a["rotation"]["median_deg_sfm"] < 20 and a["rotation"]["share_under_30deg_sfm"] > 0.8
    for s in (a, b):  # two epochs of training: the mean shape is still the hull, in the right frame
        assert s["shape3d"]["mean"]["chamfer"] < 0.5 and s["shape3d"]["mean"]["voxel_iou"] > 0.2, s["shape3d"]


def test_evaluate_error_has_no_empty_line_before_it(tmp_path, folder, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"PK\x03\x04 not really")
    assert main(["evaluate", str(bad), str(folder), "--device", "cpu"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, repr(err)


