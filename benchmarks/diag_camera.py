"""Camera diagnosis: the predicted camera's rotation error against the SfM cameras, per
checkpoint of a run, on training and held-out images.

    python benchmarks/diag_camera.py RUN_DIR COLLECTION [--max-images 300] [--png curve.png]

For every ``epoch_NNNN.pt`` (and ``latest.pt``) in RUN_DIR it predicts the cameras of the
first ``--max-images`` training and test images of the collection folder (unflipped crops,
as ``cmr evaluate`` makes them) and prints, against the SfM camera of each image (the
supervision; ``sfm_train.mat`` / ``sfm_test.mat``): the median rotation error, the share
of images under 30 degrees, and the same for the best of the mirror pair (``D R D``),
which shows whether the errors are left/right confusions. No frame alignment is needed:
the model is taught in the SfM frame. ``--png`` draws median error against steps.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.camera import quat_flip, quat_to_rotmat, rotation_error_deg  # noqa: E402
from cmr_cli.data.dataset import CropDataset, collate_crops  # noqa: E402
from cmr_cli.model.load import load_model  # noqa: E402
from cmr_cli.train.files import resolve_files  # noqa: E402
from cmr_cli.train.data import load_training_data  # noqa: E402


def split_errors(net, files, max_images: int, batch: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Rotation errors (deg) against SfM, and against the better of SfM and its mirror."""
    data = load_training_data(files, need_sfm=True, with_masks=False)  # masks are not scored here
    S = net.cfg.image_size
    idx = data.indices[:max_images]
    ds = CropDataset(data.records, files.images, data.spec, indices=idx, sfm=data.sfm, crop_size=S, train=False,
                     require_masks=False)
    errs, errs_m = [], []
    with torch.no_grad():
        for b in range(0, len(ds), batch):
            cb = collate_crops([ds[j] for j in range(b, min(b + batch, len(ds)))])
            out = net(cb.image, texture=False)
            Rp = quat_to_rotmat(out.cam[:, 3:7].double())
            q = cb.camera[:, 3:7].double()
            e = rotation_error_deg(Rp, quat_to_rotmat(q))
            em = rotation_error_deg(Rp, quat_to_rotmat(quat_flip(q)))
            errs.append(e.numpy())
            errs_m.append(torch.minimum(e, em).numpy())
    return np.concatenate(errs), np.concatenate(errs_m)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("collection", type=Path)
    ap.add_argument("--max-images", type=int, default=300)
    ap.add_argument("--png", type=Path)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    cks = sorted(a.run.glob("epoch_*.pt"), key=lambda p: int(re.findall(r"\d+", p.stem)[0]))
    if (a.run / "latest.pt").exists():
        cks.append(a.run / "latest.pt")
    tr = resolve_files(a.collection, "train", None, None, None, None, None, True, False)
    te = resolve_files(a.collection, "test", None, None, None, None, None, True, False)
    rows = []
    print("| checkpoint | step | train median | train <30 | train median (mirror-free) | test median | test <30 "
          "| test median (mirror-free) |")
    print("|---|---|---|---|---|---|---|---|")
    for ck in cks:
        net, info = load_model(ck, torch.device("cpu"))
        step = int(info.train_state.get("step", 0))
        etr, etr_m = split_errors(net, tr, a.max_images)
        ete, ete_m = split_errors(net, te, a.max_images)
        rows.append((step, np.median(etr), np.median(ete)))
        print(f"| {ck.name} | {step} | {np.median(etr):.1f} | {np.mean(etr < 30):.0%} | {np.median(etr_m):.1f} "
              f"| {np.median(ete):.1f} | {np.mean(ete < 30):.0%} | {np.median(ete_m):.1f} |", flush=True)
    if a.png and rows:
        from cmr_cli.train.plot import plot_curves

        r = np.array(sorted(rows))
        top = max(float(r[:, 0].max()), 1.0)
        plot_curves(a.png, r[:, 0] / top, {"training images": r[:, 1] / 180.0, "held-out images": r[:, 2] / 180.0},
                    title=f"{a.run.name}: median rotation error vs SfM", xlabel=f"training step / {int(top)}",
                    ylabel="median error / 180 deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
