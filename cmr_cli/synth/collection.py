"""Write a whole synthetic collection: images, CUB-layout ``.mat`` files, ground truth.

See :mod:`cmr_cli.synth` for the layout of the output folder.
"""

from __future__ import annotations

import json
import os
import signal
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import CmrError
from ..utils import atomic_path, atomic_write_text, make_folder
from . import render as R
from .categories import SynthCategory, get

SPLITS = ("train", "test")
MAX_IMAGES = 50_000
MIN_SIZE, MAX_SIZE = 64, 2048
MAX_MASK_BYTES = 8 << 30     # the .mat masks are held in memory until written
MAX_WORKERS = 64
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
OUTPUTS = ("images", "gt", "train.mat", "test.mat", "category.json", "README.txt", "preview.png")


@dataclass
class Summary:
    out: Path
    counts: dict
    seconds: float
    image_size: int
    truncated: int
    mean_visible: float
    workers: int


def image_seed(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed of one image: independent of the number of images and of ``--workers``."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(SPLITS.index(split), int(index)))


def _render_one(job: tuple) -> dict:
    """Worker: render image ``index`` of ``split``, write its file, return its records."""
    out, split, index, seed, size, fmt, category = job
    cat = get(category)
    rng = np.random.default_rng(image_seed(seed, split, index))
    r = R.render(rng, size, cat)
    rel = f"{split}/{index:05d}.{fmt}"
    _write_image(Path(out) / "images" / rel, r.image, fmt)
    h, w = r.mask.shape
    return {
        "rel_path": rel, "bbox": r.bbox, "parts": r.parts, "mask_bits": np.packbits(r.mask.ravel()),
        "width": w, "height": h, "rot": r.rot, "scale": r.scale, "trans": r.trans,
        "keypoints3d": r.bird.keypoints, "keypoints2d": r.keypoints2d, "visible": r.visible,
        "verts": r.bird.verts.astype(np.float32), "view": (r.azimuth, r.elevation, r.roll),
        "truncated": r.truncated, "posture": r.bird.posture,
        "shape": np.array([getattr(r.bird.shape, k) for k in cat.shape.field_names()]),
    }


def _write_image(path: Path, rgb: np.ndarray, fmt: str) -> None:
    import cv2

    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if fmt == "jpg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise CmrError("cannot encode image", path)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


def check_args(out: Path, n_train: int, n_test: int, image_size: int, workers: int = 2, force: bool = False,
               fmt: str = "jpg", seed: int = 0, category: str = "bird") -> SynthCategory:
    """Raise :class:`CmrError` (one line) on an unknown category, out-of-range options or a
    non-empty ``out``; return the category."""
    cat = get(category)
    if not 0 <= seed < 2 ** 63:
        raise CmrError(f"--seed must be a whole number from 0 to 2^63 - 1, got {seed}")
    for name, n in (("--n-train", n_train), ("--n-test", n_test)):
        if not 1 <= n <= MAX_IMAGES:
            raise CmrError(f"{name} must be between 1 and {MAX_IMAGES}, got {n}")
    if n_train + n_test > MAX_IMAGES:
        raise CmrError(f"--n-train + --n-test must be at most {MAX_IMAGES}, got {n_train + n_test}")
    if not MIN_SIZE <= image_size <= MAX_SIZE:
        raise CmrError(f"--image-size must be between {MIN_SIZE} and {MAX_SIZE} pixels, got {image_size}")
    if (n_train + n_test) * image_size * image_size > MAX_MASK_BYTES:
        raise CmrError(f"{n_train + n_test} images of {image_size} px would need more than "
                       f"{MAX_MASK_BYTES >> 30} GiB of masks in memory; make fewer or smaller images")
    out = Path(out)
    if not 1 <= workers <= MAX_WORKERS:
        raise CmrError(f"--workers must be between 1 and {MAX_WORKERS}, got {workers}")
    if fmt not in ("jpg", "png"):
        raise CmrError(f"--format must be jpg or png, got {fmt!r}")
    if out.exists() and not out.is_dir():
        raise CmrError("output exists and is not a folder", out)
    if out.is_dir() and any(out.iterdir()) and not force:
        raise CmrError("output folder exists and is not empty (use --force to overwrite it)", out)
    base = out.absolute()
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise CmrError(f"cannot create the output folder: {base} is not a folder", out)
    if not os.access(base, os.W_OK | os.X_OK):
        raise CmrError(f"cannot create the output folder: {base} is not writable", out)
    return cat


def _clear_outputs(out: Path) -> None:
    """With ``--force``: remove what a previous run wrote (only our own paths)."""
    for name in OUTPUTS:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()


def _save_npz(path: Path, **arrays) -> None:
    """``np.savez_compressed`` with fixed zip timestamps, so equal data gives equal bytes."""
    import zipfile

    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for k, v in arrays.items():
                info = zipfile.ZipInfo(f"{k}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                with zf.open(info, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)


def generate(out: str | os.PathLike, n_train: int, n_test: int, image_size: int = 256, seed: int = 0,
             workers: int = 2, force: bool = False, fmt: str = "jpg",
             on_image: Callable[[str, int], None] | None = None, category: str = "bird") -> Summary:
    """Write a synthetic collection of ``category`` (``bird``, ``aeroplane`` or ``car``) to
    ``out`` (see :mod:`cmr_cli.synth`).

    Args:
        on_image: called as ``on_image(split, index)`` after each image (progress bars).
    """
    from ..data.annotations import ImageAnnotation, write_annotations
    from ..data.category import load_category

    out = Path(out)
    cat = check_args(out, n_train, n_test, image_size, workers, force, fmt, seed, category)
    t0 = time.perf_counter()
    make_folder(out)  # names a file in the way
    try:
        if force:
            _clear_outputs(out)
        for s in SPLITS:
            (out / "images" / s).mkdir(parents=True, exist_ok=True)
        (out / "gt").mkdir(exist_ok=True)
    except OSError as e:
        raise CmrError(f"cannot create the output folder: {e.strerror or e}", out) from e

    counts = {"train": n_train, "test": n_test}
    jobs = [(str(out), s, i, seed, image_size, fmt, cat.name) for s in SPLITS for i in range(counts[s])]
    results: dict[str, list[dict]] = {s: [] for s in SPLITS}
    cat.design_frame()   # warm the cache (a serial run uses it)
    if workers == 1:
        it = map(_render_one, jobs)
        pool = None
    else:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")   # safe whatever the parent imported (torch, threads)
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        os.environ.update({k: "1" for k in _THREAD_VARS})   # one thread per worker process
        # Workers start with Ctrl-C ignored (inherited), so one pressed while they are still
        # starting up prints no traceback; the parent stops them.
        old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            pool = ctx.Pool(workers, initializer=_worker_init)
        finally:
            signal.signal(signal.SIGINT, old_int)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        it = pool.imap(_render_one, jobs, chunksize=4)
    try:
        for job, res in zip(jobs, it):
            results[job[1]].append(res)
            if on_image is not None:
                on_image(job[1], job[2])
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()

    spec = load_category(cat.name)
    template = cat.template()
    next_id = 1
    for s in SPLITS:
        recs = []
        for r in results[s]:
            mask = np.unpackbits(r["mask_bits"], count=r["width"] * r["height"]).reshape(r["height"], r["width"])
            recs.append(ImageAnnotation(rel_path=r["rel_path"], bbox=r["bbox"], parts=r["parts"], mask=mask,
                                        width=r["width"], height=r["height"], id=next_id, class_id=1,
                                        train=int(s == "train"), test=int(s == "test")))
            next_id += 1
        rs = results[s]
        _save_npz(out / "gt" / f"{s}.npz",
                  rot=np.stack([r["rot"] for r in rs]), scale=np.array([r["scale"] for r in rs]),
                  trans=np.stack([r["trans"] for r in rs]),
                  keypoints3d=np.stack([r["keypoints3d"] for r in rs]),
                  mean_keypoints3d=template.keypoints,
                  visible=np.stack([r["visible"] for r in rs]),
                  keypoints2d=np.stack([r["keypoints2d"] for r in rs]),
                  rel_path=np.array([r["rel_path"] for r in rs]),
                  azimuth=np.array([r["view"][0] for r in rs]), elevation=np.array([r["view"][1] for r in rs]),
                  roll=np.array([r["view"][2] for r in rs]),
                  truncated=np.array([r["truncated"] for r in rs]),
                  posture=np.stack([r["posture"] for r in rs]),
                  shape_params=np.stack([r["shape"] for r in rs]),
                  shape_param_names=np.array(cat.shape.field_names()),
                  keypoint_names=np.array(spec.keypoints))
        _save_npz(out / "gt" / f"meshes_{s}.npz",
                  verts=np.stack([r["verts"] for r in rs]), faces=template.faces.astype(np.int32),
                  face_part=template.face_part.astype(np.uint8), part_names=np.array(cat.part_names),
                  mean_verts=template.verts.astype(np.float32))
        write_annotations(out / f"{s}.mat", recs)
        results[s] = [{k: r[k] for k in ("rel_path", "parts", "mask_bits", "width", "height", "visible",
                                         "truncated")} for r in rs]

    _write_template_ply(out / "gt" / "mean_mesh.ply", template)
    atomic_write_text(out / "category.json", json.dumps(spec.to_json(), indent=2) + "\n")
    n_all = n_train + n_test
    truncated = sum(int(r["truncated"]) for s in SPLITS for r in results[s])
    mean_vis = float(np.mean([r["visible"].sum() for s in SPLITS for r in results[s]]))
    from .preview import contact_sheet

    sheet = contact_sheet(out, [r for s in SPLITS for r in results[s]][:16], names=spec.keypoints)
    with atomic_path(out / "preview.png") as tmp:
        sheet.save(tmp, format="PNG")
    atomic_write_text(out / "README.txt", cat.readme(n_train, n_test, image_size, seed, fmt, truncated, mean_vis))
    atomic_write_text(out / "gt" / "README.txt", cat.gt_readme)
    return Summary(out, counts, time.perf_counter() - t0, image_size, truncated, mean_vis, workers)


def _worker_init() -> None:
    # Ctrl-C is handled by the parent (which terminates the pool); keep workers quiet
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _write_template_ply(path: Path, bird) -> None:
    import trimesh

    m = trimesh.Trimesh(bird.verts, bird.faces, process=False)
    with atomic_path(path) as tmp:
        tmp.write_bytes(m.export(file_type="ply"))


