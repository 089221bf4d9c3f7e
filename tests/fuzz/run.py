"""Fuzz one of the toolkit's file readers for a bounded time.

    python tests/fuzz/run.py --reader mat --seconds 60
    python tests/fuzz/run.py --reader all --seconds 120 --engine random --seed 3

Readers (see ``harnesses.py``): ``mat`` (CUB-layout annotations), ``sfm`` (SfM cameras),
``category`` (category JSON), ``image`` (image decoder), ``mask`` (masks as ``cmr predict
--mask`` reads them); ``all`` runs each in turn for ``--seconds``.

Engines: ``atheris`` (coverage-guided libFuzzer, ``pip install atheris`` or ``pip install
-e .[fuzz]``) or ``random`` (a seeded random-mutation fuzzer with the same harness and no
dependency); ``auto`` (default) uses atheris when it is installed. The seed corpus is made
by the harness (tiny valid files).

Anything a reader raises other than the toolkit's ``CmrError`` is a crash: the first input
of each distinct crash (exception type + the innermost toolkit frame) is written to
``--crashes DIR/<reader>/`` (default ``out/fuzz``) with its traceback beside it. At the end
the script prints the inputs tried and the crashes found, and exits 1 if there were any.
Keep a fixed crash under ``tests/data/fuzz/<reader>/`` for the regression test.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
READER_NAMES = ("mat", "sfm", "category", "image", "mask")


class SlowInput(Exception):
    """An input that took longer than ``--input-timeout`` seconds."""


def _alarm(signum, frame):
    raise SlowInput("input took too long")


class Session:
    """Counts inputs, runs them with a per-input time limit and records distinct crashes."""

    def __init__(self, reader: str, crash_dir: Path, seconds: float, input_timeout: float):
        sys.path.insert(0, str(HERE))
        import harnesses  # noqa: E402  (imported here so atheris can instrument it)

        self.h = harnesses
        self.reader = reader
        self.crash_dir = crash_dir / reader
        self.deadline = time.monotonic() + seconds
        self.t0 = time.monotonic()
        self.input_timeout = input_timeout
        self.tried = 0
        self.crashes: dict[str, int] = {}
        self.outcomes: set[str] = set()
        signal.signal(signal.SIGALRM, _alarm)

    def run(self, data: bytes) -> bool:
        """Run one input; True when it showed a new outcome (for the random engine)."""
        from cmr_cli.errors import CmrError

        self.tried += 1
        signal.setitimer(signal.ITIMER_REAL, self.input_timeout)
        try:
            self.h.one_input(self.reader, data)
            outcome = "ok"
        except CmrError as e:  # pragma: no cover - one_input swallows these
            outcome = type(e).__name__
        except KeyboardInterrupt:
            raise
        except BaseException as e:  # noqa: BLE001 - every other exception is a finding
            signal.setitimer(signal.ITIMER_REAL, 0)
            self._record(data, e)
            return True
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        new = outcome not in self.outcomes
        self.outcomes.add(outcome)
        return new

    def _record(self, data: bytes, e: BaseException) -> None:
        tb = traceback.extract_tb(e.__traceback__)
        ours = [f for f in tb if "cmr_cli" in f.filename] or list(tb)
        where = f"{Path(ours[-1].filename).name}:{ours[-1].lineno}" if ours else "?"
        sig = f"{type(e).__name__} at {where}"
        self.crashes[sig] = self.crashes.get(sig, 0) + 1
        if self.crashes[sig] == 1:
            self.crash_dir.mkdir(parents=True, exist_ok=True)
            name = "crash-" + hashlib.sha1(sig.encode()).hexdigest()[:10]
            suffix = self.h.READERS[self.reader].suffix
            (self.crash_dir / f"{name}{suffix}").write_bytes(data)
            (self.crash_dir / f"{name}.txt").write_text(
                sig + "\n\n" + "".join(traceback.format_exception(type(e), e, e.__traceback__)))
            print(f"[{self.reader}] new crash: {sig} ({len(data)} bytes) -> {self.crash_dir / name}{suffix}",
                  flush=True)

    def expired(self) -> bool:
        return time.monotonic() >= self.deadline

    def report(self, engine: str) -> int:
        secs = time.monotonic() - self.t0
        print(f"[{self.reader}] engine {engine}: {self.tried} inputs in {secs:.0f} s "
              f"({self.tried / max(secs, 1e-9):.0f}/s); {len(self.crashes)} distinct crashes"
              + "".join(f"\n  {n} x {s}" for s, n in sorted(self.crashes.items())), flush=True)
        return 1 if self.crashes else 0


# --------------------------------------------------------------------------- random engine

def _mutate(rng: random.Random, data: bytes, corpus: list[bytes], max_len: int) -> bytes:
    b = bytearray(data)
    for _ in range(rng.choice((1, 1, 2, 3, 5, 8))):
        op = rng.randrange(9)
        n = len(b)
        if op == 0 and n:  # flip a bit
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # random byte
            b[rng.randrange(n)] = rng.randrange(256)
        elif op == 2 and n:  # interesting value (little or big endian)
            v = rng.choice((0, 1, 0x7F, 0x80, 0xFF, 0x7FFF, 0xFFFF, 0x7FFFFFFF, 0xFFFFFFFF, 2**31, 15, 14, 5, 6))
            w = rng.choice((1, 2, 4))
            i = rng.randrange(n)
            b[i:i + w] = (v & ((1 << (8 * w)) - 1)).to_bytes(w, rng.choice(("little", "big")))
        elif op == 3 and n:  # delete a run
            i = rng.randrange(n)
            del b[i:i + rng.randint(1, 16)]
        elif op == 4:  # insert random bytes
            i = rng.randrange(n + 1)
            b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
        elif op == 5 and n:  # duplicate a run
            i = rng.randrange(n)
            j = rng.randint(1, 64)
            b[i:i] = b[i:i + j]
        elif op == 6 and n:  # truncate
            del b[rng.randrange(n):]
        elif op == 7 and corpus:  # splice with another input
            o = rng.choice(corpus)
            i, j = rng.randrange(len(b) + 1), rng.randrange(len(o) + 1)
            b = b[:i] + o[j:]
        elif op == 8 and n:  # arithmetic on a byte
            i = rng.randrange(n)
            b[i] = (b[i] + rng.randint(-16, 16)) % 256
    return bytes(b[:max_len])


def run_random(s: Session, seed: int, max_len: int) -> None:
    rng = random.Random(seed)
    corpus = list(s.h.READERS[s.reader].seeds())
    for x in corpus:
        s.run(x)
    while not s.expired():
        child = _mutate(rng, rng.choice(corpus), corpus, max_len)
        if s.run(child) and len(corpus) < 500:
            corpus.append(child)


# --------------------------------------------------------------------------- atheris engine

def run_atheris(s: Session, reader: str, max_len: int, seconds: float, seed: int) -> None:
    import atheris

    corpus = Path(tempfile.mkdtemp(prefix=f"cmr-fuzz-corpus-{reader}-"))
    for i, x in enumerate(s.h.READERS[reader].seeds()):
        (corpus / f"seed{i}").write_bytes(x)

    def one(data: bytes) -> None:
        if s.expired():
            s.report("atheris")
            sys.stdout.flush()
            os._exit(1 if s.crashes else 0)
        s.run(data)

    s.crash_dir.mkdir(parents=True, exist_ok=True)  # libFuzzer writes native crashes (signals) there
    atheris.Setup([sys.argv[0], f"-artifact_prefix={s.crash_dir}/native-", f"-max_total_time={int(seconds) + 5}", f"-max_len={max_len}", "-timeout=60",
                   "-rss_limit_mb=4096", f"-seed={seed + 1}", "-print_final_stats=1", str(corpus)], one)
    atheris.Fuzz()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reader", required=True, choices=READER_NAMES + ("all",))
    ap.add_argument("--seconds", type=float, default=60.0, help="Time to fuzz (each reader, with all).")
    ap.add_argument("--engine", choices=("auto", "atheris", "random"), default="auto")
    ap.add_argument("--seed", type=int, default=0, help="Seed of the mutations.")
    ap.add_argument("--max-len", type=int, default=8192, help="Largest input in bytes.")
    ap.add_argument("--input-timeout", type=float, default=20.0, help="Seconds one input may take.")
    ap.add_argument("--crashes", type=Path, default=Path("out/fuzz"), help="Where crashing inputs go.")
    a = ap.parse_args(argv)
    if a.reader == "all":
        rc = 0
        for r in READER_NAMES:
            cmd = [sys.executable, __file__, "--reader", r, "--seconds", str(a.seconds), "--engine", a.engine,
                   "--seed", str(a.seed), "--max-len", str(a.max_len), "--input-timeout", str(a.input_timeout),
                   "--crashes", str(a.crashes)]
            rc |= subprocess.call(cmd)
        return rc
    engine = a.engine
    if engine == "auto":
        try:
            import atheris  # noqa: F401
            engine = "atheris"
        except ImportError:
            engine = "random"
            print("atheris is not installed: using the seeded random-mutation fuzzer", flush=True)
    if engine == "atheris":
        import atheris

        with atheris.instrument_imports(include=["cmr_cli", "harnesses"]):
            s = Session(a.reader, a.crashes, a.seconds, a.input_timeout)
            import cmr_cli.data.annotations, cmr_cli.data.category, cmr_cli.data.images  # noqa: E401,F401
        run_atheris(s, a.reader, a.max_len, a.seconds, a.seed)
        return s.report("atheris")  # not reached: libFuzzer exits
    s = Session(a.reader, a.crashes, a.seconds, a.input_timeout)
    run_random(s, a.seed, a.max_len)
    return s.report("random")


if __name__ == "__main__":
    sys.exit(main())
