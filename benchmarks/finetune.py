"""Exploration: a new run that starts from another run's weights, with changed options.

The loss weightings of docs/learning.md ("Comparing weightings from one checkpoint") were compared this way: every row
starts from the same trained checkpoint, with a fresh optimiser and the run's own
learning-rate schedule over ``--steps``, so many weightings can be compared in a few
minutes each. Not a way to train a model for use (``cmr train`` is)::

    OMP_NUM_THREADS=1 python benchmarks/finetune.py RUN/latest.pt COLLECTION OUT --steps 500 \\
        --weight deform=0.3 --weight smooth=3 --weight mask_chamfer=10
    cmr evaluate OUT/latest.pt COLLECTION

``--set KEY=JSON`` changes any other training option (``--set render_camera='"sfm"'``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.checkpoint import load_checkpoint  # noqa: E402
from cmr_cli.commands.train import _weights  # noqa: E402  (`cmr train --weight`'s parser)
from cmr_cli.train.files import resolve_files  # noqa: E402
from cmr_cli.train.loop import Trainer  # noqa: E402
from cmr_cli.train.options import TrainOptions  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("init", help="checkpoint whose weights the run starts from")
    ap.add_argument("collection", help="collection folder (train split)")
    ap.add_argument("out", help="run folder (replaced)")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--set", action="append", default=[], help="KEY=JSON, another training option")
    ap.add_argument("--weight", action="append", default=[], help="TERM=VALUE")
    a = ap.parse_args(argv)
    ck = load_checkpoint(a.init)
    d = dict(ck.options["train"])
    d["mask_chamfer_from"] = 0.0  # every weight from the first step (the source run's ramp is not copied)
    for kv in a.set:
        k, v = kv.split("=", 1)
        d[k] = json.loads(v)
    d.update(weights={**d["weights"], **_weights(a.weight)}, max_steps=a.steps, max_minutes=None, epochs=1000,
             save_every=0, vis_every=1000, val_every=1000)
    opts = TrainOptions.from_dict(d).validate()

    class FromWeights(Trainer):
        def resume(self):  # the weights only: a new run otherwise
            self.net.load_state_dict(ck.model)
            self.say(f"weights from {a.init}")

    files = resolve_files(Path(a.collection), "train", None, None, None, None, None, True, True)
    r = FromWeights(files, opts, a.out, overwrite=True, show_progress=False).run()
    print(f"done: {r.steps} steps in {r.seconds / 60:.1f} min ({r.images_per_s:.1f} images/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
