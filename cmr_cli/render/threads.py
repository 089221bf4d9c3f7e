"""The CPU thread helpers of the rasterisers: a call's chunks shared between Python threads
that each run one-threaded torch ops (:func:`_map_chunks`), and the pool they run on.

The rasterisers call ``threads._map_chunks`` through this module, so that a test can wrap it.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager

import torch


_POOL: dict = {}  # {"pid", "size", "pool"}: single-threaded helper threads, made on first use
MAX_SPLIT = 8
"""Most threads one call shares its chunks between (see :func:`_map_chunks`)."""


_POOL_LOCK = threading.Lock()
_SPLIT_THREADS: int | None = None  # set by one_thread_ops: the split when ops run on one thread


@contextmanager
def one_thread_ops(split: int | None = None):
    """Run torch's ops on one intra-op thread inside the block, while the rasterisers
    still share their chunks between ``split`` Python threads (default: the thread count
    outside the block). Small elementwise ops gain nothing from a second OpenMP thread and
    lose its wake-ups; whole chunks per thread use both cores (``cmr train`` runs its
    objective this way with ``objective_threads=1``, :func:`cmr_cli.train.step.train_step`)."""
    global _SPLIT_THREADS
    before, saved = torch.get_num_threads(), _SPLIT_THREADS
    _SPLIT_THREADS = int(split or before)
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
        _SPLIT_THREADS = saved


def _helpers(n: int):
    """A pool of at least ``n`` helper threads that run one-threaded torch ops (made
    again in a forked child, where the parent's threads do not exist). A smaller pool is
    replaced, not shut down: another thread may still be submitting to it."""
    import os

    with _POOL_LOCK:
        if _POOL.get("pid") != os.getpid() or _POOL["size"] < n:
            from concurrent.futures import ThreadPoolExecutor

            _POOL.update(pid=os.getpid(), size=n, pool=ThreadPoolExecutor(
                n, thread_name_prefix="cmr-raster", initializer=torch.set_num_threads, initargs=(1,)))
        return _POOL["pool"]


def _split(n_items: int, device: torch.device) -> int:
    """How many threads :func:`_map_chunks` shares ``n_items`` items between (1: a plain
    loop)."""
    if device.type != "cpu" or torch.is_inference_mode_enabled():
        return 1
    return max(1, min(_SPLIT_THREADS or torch.get_num_threads(), MAX_SPLIT, n_items))


def _map_chunks(fn, items: list, device: torch.device) -> list:
    """``[fn(item) for item in items]``, on the CPU shared between ``n`` threads that run
    one-threaded ops, ``n`` = torch's intra-op threads (at most :data:`MAX_SPLIT`).

    A chunk's work is dozens of small ops that OpenMP barely spreads over two cores; whole
    chunks per thread use them fully (benchmarks/README.md has the gain). Item ``i`` goes to thread ``i % n`` (the chunks come longest lists first and
    hold similar amounts of work), every op of a chunk runs on one thread, so results do
    not depend on timing, and not on ``n`` where sums over items are made afterwards in
    item order (the fused silhouette's pair lists) rather than per thread (its dense
    chunks' backward pass: a bit-exact rerun needs the same thread count). ``fn`` must
    write only to its own items' outputs. One thread, CUDA, a single item, or inference mode: a plain
    loop.
    """
    n = _split(len(items), device)
    if n < 2:
        return [fn(it) for it in items]
    pool = _helpers(n - 1)
    grad = torch.is_grad_enabled()  # thread-local: carry the caller's mode to the helpers

    def run(k):
        with torch.set_grad_enabled(grad):
            return [fn(it) for it in items[k::n]]

    futures = [pool.submit(run, k) for k in range(1, n)]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        parts = [[fn(it) for it in items[0::n]]]
    finally:
        # Wait for every helper before restoring the thread count: a helper thread's
        # start-up set_num_threads(1) also sets the default that new threads start from.
        done = [f.exception() is None for f in futures]
        torch.set_num_threads(threads)
    if not all(done):
        raise next(f.exception() for f in futures if f.exception() is not None)
    parts += [f.result() for f in futures]
    out = [None] * len(items)
    for k, part in enumerate(parts):
        out[k::n] = part
    return out
