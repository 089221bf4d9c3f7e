"""The categories ``cmr synth`` can make, and what differs between them.

A :class:`SynthCategory` bundles a category's shape model (``shape`` with ``sample(rng)``,
``template()`` and ``field_names()``; ``build(shape)`` -> an instance with ``verts``,
``faces``, ``face_part``, ``local``, ``keypoints``, ``caster``, ``posture``), its paint
(``palette(rng, shape)``, ``albedo(palette, instance, part, local, points)``), its views
(``sample_view(rng)`` -> azimuth, elevation, roll in degrees in the upright design frame)
and scenes (``background(rng, h, w)``, ``decorate(...)`` for a perch or a shadow), and the
texts of the collection's README files. :func:`get` looks one up by the name of its
built-in category spec (``cub``, ``aeroplane``, ``car``; ``bird`` is an alias of ``cub``).

The registry sits above what it registers: it imports the shape, paint, view and scene
modules (lazily, so that naming a category loads only its own), and none of them imports
it back; :mod:`.collection`, which writes a collection of a named category, is above it
(``pyproject.toml``'s import contract checks the order).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from ..errors import CmrError

CHOICES = ("bird", "aeroplane", "car")


@dataclass(frozen=True)
class SynthCategory:
    name: str                    # the built-in category spec (cub, aeroplane, car)
    noun: str                    # "bird", "aeroplane", "car"
    keypoints: tuple[str, ...]
    part_names: tuple[str, ...]
    shape: type
    build: Callable
    template: Callable           # () -> the template instance (cached)
    design_frame: Callable       # () -> (A, c, k): X_canonical = k * (A @ X_design) - c
    palette: Callable            # (rng, shape) -> palette
    albedo: Callable
    sample_view: Callable
    background: Callable
    decorate: Callable | None    # (rng, bg, inst, rot, scale, trans, bw, bh) -> None, in place
    fill: tuple[float, float]    # the object's extent / the image's, drawn uniformly
    trunc_p: float               # fraction of images cut by the border
    trunc_q: tuple[float, float]   # how much of the object is outside when cut
    min_visible: int
    elevation_range: tuple[float, float]
    roll_max: float
    readme: Callable             # (n_train, n_test, size, seed, fmt, truncated, mean_vis) -> str
    gt_readme: str


def _bird() -> SynthCategory:
    from . import appearance as A
    from . import bird as B
    from . import render as R
    from . import scenes as S

    return SynthCategory(
        "cub", "bird", B.KEYPOINTS, B.PARTS, B.BirdShape, B.build_bird, B.template_bird,
        B.canonical_transform, lambda rng, shape: A.Palette.sample(rng), A.albedo, R.sample_view, A.background,
        R.draw_bird_perch, (0.3, 0.9), R.TRUNC_P, (0.08, 0.3), R.MIN_VISIBLE, (-20.0, 45.0), 10.0,
        S.bird_readme, S.BIRD_GT_README)


def _rigid(name: str) -> SynthCategory:
    from . import aeroplane as AE
    from . import car as CA
    from . import scenes as S

    if name == "aeroplane":
        return SynthCategory(
            "aeroplane", "aeroplane", AE.KEYPOINTS, AE.PARTS, AE.AeroShape, AE.build, AE.template,
            AE.canonical_transform, AE.Livery.sample, AE.albedo, S.aeroplane_view, S.aeroplane_background,
            None, (0.35, 0.95), S.TRUNC_P, (0.08, 0.35), S.AERO_MIN_VISIBLE, S.AERO_ELEVATION, S.AERO_ROLL,
            S.aeroplane_readme, S.gt_readme("aeroplane", S.AERO_MIN_VISIBLE))
    return SynthCategory(
        "car", "car", CA.KEYPOINTS, CA.PARTS, CA.CarShape, CA.build, CA.template, CA.canonical_transform,
        CA.CarPaint.sample, CA.albedo, S.car_view, S.car_background, S.car_shadow, (0.35, 0.95), S.TRUNC_P,
        (0.08, 0.35), S.CAR_MIN_VISIBLE, S.CAR_ELEVATION, S.CAR_ROLL, S.car_readme,
        S.gt_readme("car", S.CAR_MIN_VISIBLE))


@lru_cache(maxsize=None)
def get(name: str = "bird") -> SynthCategory:
    """The category ``name`` (``bird``/``cub``, ``aeroplane``, ``car``; any case).

    Raises:
        CmrError: an unknown name, naming the choices.
    """
    key = str(name).lower()
    if key in ("bird", "cub", "birds"):
        return _bird()
    if key in ("aeroplane", "car"):
        return _rigid(key)
    raise CmrError(f"unknown category {name!r}: choose one of {', '.join(CHOICES)}")


def view_rotation(cat: SynthCategory, azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """Canonical -> camera rotation of a view in ``cat``'s upright design frame (see
    :func:`cmr_cli.synth.render.view_rotation`); compose with ``instance.posture.T``."""
    from .render import view_rotation as vr

    return vr(azimuth, elevation, roll, frame=cat.design_frame()[0])
