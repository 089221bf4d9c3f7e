"""Shrink a `cmr train` checkpoint into a shippable model file.

The demo model in this folder was made with it (see ``models/README.md`` for the whole
recipe)::

    python models/make_demo_model.py RUN_DIR/latest.pt models/synth-birds-cpu.pt

It keeps everything ``cmr predict`` / ``cmr evaluate`` need (model tensors, model config,
mesh topology, category spec, the run's options and its epoch / step / time) and drops
the optimiser state and RNG states, which only ``cmr train --resume`` needs. Floating-point
tensors are stored in half precision, and the big weights (ResNet layers 3 and 4, the
encoder conv) in 8 bits with a scale per output channel, unless ``--float32``
(:mod:`cmr_cli.compact`); the loader widens them back to float32. The file is an ordinary cmr checkpoint (``weights_only``
loadable, with its digest).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmr_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint  # noqa: E402
from cmr_cli.compact import compact_state_dict  # noqa: E402

KEEP_TRAIN_STATE = ("epoch", "batch", "step", "seconds", "nan_skipped")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--float32", action="store_true", help="keep float32 tensors")
    ap.add_argument("--int8-min-numel", type=int, default=1_000_000,
                    help="store weights with at least this many elements in 8 bits (0: none)")
    a = ap.parse_args(argv)
    ck = load_checkpoint(a.checkpoint)
    model = dict(ck.model) if a.float32 else compact_state_dict(ck.model, a.int8_min_numel or None)
    ts = {k: ck.train_state[k] for k in KEEP_TRAIN_STATE if k in ck.train_state}
    save_checkpoint(a.out, Checkpoint(model_config=ck.model_config, mesh=ck.mesh, category=ck.category,
                                      options=ck.options, model=model, optimizer=None, train_state=ts,
                                      versions=ck.versions))
    size = a.out.stat().st_size / 2**20
    print(f"wrote {a.out} ({size:.1f} MiB, {'float32' if a.float32 else 'float16 + int8'} tensors, no optimiser state)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
