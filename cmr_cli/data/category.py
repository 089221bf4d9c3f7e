"""Category specs: keypoint names, mirror pairs and the canonical axes, in JSON.

A spec looks like::

    {"name": "bird", "keypoints": [...K names in file order...],
     "flip_pairs": [["LEye", "REye"], ...],
     "x_axis": [["RLeg", "LLeg"], ["RWing", "LWing"]],
     "y_axis": [["Crown", "Tail"]]}

``x_axis`` / ``y_axis`` list keypoint pairs ``[a, b]`` whose direction ``a -> b`` points
along +X / +Y of the canonical frame. Built in: ``cub`` (the 15 CUB parts), ``aeroplane``
(8) and ``car`` (12, PASCAL3D+). Any other category is a JSON file. Nothing here assumes a
keypoint count.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import CmrError

BUILTIN = ("cub", "aeroplane", "car")
MAX_SPEC_BYTES = 1 << 20


@dataclass(frozen=True)
class CategorySpec:
    """One object category.

    Attributes:
        name: display name (``bird`` for ``cub``).
        keypoints: the K keypoint names in annotation-file order.
        flip_pairs: pairs of names that swap under a horizontal mirror.
        x_axis: pairs ``(a, b)`` with ``a -> b`` along +X (the object's right to left).
        y_axis: pairs ``(a, b)`` with ``a -> b`` along +Y.
        source: where the spec came from (a built-in name or a file path).
    """

    name: str
    keypoints: tuple[str, ...]
    flip_pairs: tuple[tuple[str, str], ...]
    x_axis: tuple[tuple[str, str], ...]
    y_axis: tuple[tuple[str, str], ...]
    source: str = ""

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoints)

    def index(self, name: str) -> int:
        """0-based index of keypoint ``name``."""
        return self.keypoints.index(name)

    def flip_permutation(self) -> np.ndarray:
        """``(K,)`` 0-based permutation ``p`` so that the mirrored image's keypoint ``i`` is
        the original keypoint ``p[i]`` (CUB: ``[1,2,3,4,5,6,11,12,13,10,7,8,9,14,15] - 1``)."""
        perm = np.arange(self.num_keypoints)
        for a, b in self.flip_pairs:
            ia, ib = self.index(a), self.index(b)
            perm[ia], perm[ib] = ib, ia
        return perm

    def axis_pairs(self, axis: str) -> np.ndarray:
        """``(P, 2)`` 0-based index pairs of ``x_axis`` or ``y_axis``."""
        pairs = self.x_axis if axis == "x" else self.y_axis
        return np.array([[self.index(a), self.index(b)] for a, b in pairs], dtype=np.int64).reshape(-1, 2)

    def to_json(self) -> dict:
        return {"name": self.name, "keypoints": list(self.keypoints),
                "flip_pairs": [list(p) for p in self.flip_pairs],
                "x_axis": [list(p) for p in self.x_axis], "y_axis": [list(p) for p in self.y_axis]}


def _pairs(obj, key: str, names: tuple[str, ...], where: str) -> tuple[tuple[str, str], ...]:
    raw = obj.get(key, [])
    if not isinstance(raw, list):
        raise CmrError(f"'{key}' must be a list of [a, b] name pairs", where)
    out = []
    for i, p in enumerate(raw):
        if not (isinstance(p, (list, tuple)) and len(p) == 2 and all(isinstance(s, str) for s in p)):
            raise CmrError(f"'{key}'[{i}] must be a pair of keypoint names, got {p!r}", where)
        for s in p:
            if s not in names:
                raise CmrError(f"'{key}'[{i}] names unknown keypoint {s!r}", where)
        if p[0] == p[1]:
            raise CmrError(f"'{key}'[{i}] pairs keypoint {p[0]!r} with itself", where)
        out.append((p[0], p[1]))
    return tuple(out)


def spec_from_dict(obj, source: str = "<dict>") -> CategorySpec:
    """Validate a parsed JSON spec; raises :class:`CmrError` naming ``source``."""
    if not isinstance(obj, dict):
        raise CmrError("a category spec must be a JSON object", source)
    kps = obj.get("keypoints")
    if not isinstance(kps, list) or not kps or not all(isinstance(k, str) and k for k in kps):
        raise CmrError("'keypoints' must be a non-empty list of names", source)
    if len(set(kps)) != len(kps):
        dup = next(k for k in kps if kps.count(k) > 1)
        raise CmrError(f"keypoint {dup!r} is listed twice", source)
    names = tuple(kps)
    name = obj.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise CmrError("'name' must be a string", source)
    flip = _pairs(obj, "flip_pairs", names, source)
    seen: set[str] = set()
    for a, b in flip:
        if a in seen or b in seen:
            raise CmrError(f"keypoint {a if a in seen else b!r} is in more than one flip pair", source)
        seen |= {a, b}
    x_axis = _pairs(obj, "x_axis", names, source)
    y_axis = _pairs(obj, "y_axis", names, source)
    if not x_axis and not flip:
        raise CmrError("need 'x_axis' (or 'flip_pairs') to fix the canonical X axis", source)
    if not y_axis:
        raise CmrError("need at least one 'y_axis' pair to fix the canonical Y axis", source)
    return CategorySpec(name, names, flip, x_axis, y_axis, source)


def load_category(spec: str | os.PathLike | CategorySpec) -> CategorySpec:
    """A built-in spec by name (``cub``, ``aeroplane``, ``car``) or a JSON file path."""
    if isinstance(spec, CategorySpec):
        return spec
    s = str(spec)
    if s.lower() in BUILTIN:
        text = resources.files(__package__).joinpath("categories", f"{s.lower()}.json").read_text()
        return spec_from_dict(json.loads(text), s.lower())
    p = Path(s)
    if not p.is_file():
        raise CmrError(f"no such category spec file (built in: {', '.join(BUILTIN)})", s)
    if p.stat().st_size > MAX_SPEC_BYTES:
        raise CmrError(f"category spec is larger than {MAX_SPEC_BYTES} bytes", s)
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CmrError(f"not valid JSON: {e}", s) from e
    except RecursionError as e:
        raise CmrError("not a category spec: JSON nested too deeply", s) from e
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise CmrError(f"not valid JSON: {str(e).splitlines()[0][:120]}", s) from e
    return spec_from_dict(obj, s)


def category_for_keypoints(k: int, path: str | None = None) -> CategorySpec:
    """The default spec for a file with ``k`` keypoints: ``cub`` when ``k == 15``,
    otherwise a clear error asking for ``--category``."""
    cub = load_category("cub")
    if k == cub.num_keypoints:
        return cub
    raise CmrError(f"the file has {k} keypoints per image, not CUB's 15; say which category it is "
                   f"with --category NAME|SPEC.json (built in: {', '.join(BUILTIN)})", path)


CATEGORY_FILE = "category.json"
"""The category spec's file name in a collection folder (``cmr synth`` writes it)."""


class CategoryChoice(NamedTuple):
    """What :func:`choose_category` picked.

    Attributes:
        category: a built-in name or a spec path, for :func:`load_category`; ``None`` when
            neither the option nor a file beside the input gives one (the caller's default
            applies: ``cub`` for 15 keypoints).
        beside: the ``category.json`` found beside the input when that is what was used,
            else ``None`` (say so in one line).
    """

    category: str | None
    beside: Path | None


def choose_category(option: str | None, near: str | os.PathLike) -> CategoryChoice:
    """The category for a command reading the file ``near``: ``option`` (``--category``)
    when given, else the ``category.json`` in the folder of ``near`` when there is one, as
    ``cmr synth`` writes it and ``cmr train`` reads it from a collection folder."""
    if option is not None:
        return CategoryChoice(option, None)
    cj = Path(near).parent / CATEGORY_FILE
    if cj.is_file():
        return CategoryChoice(str(cj), cj)
    return CategoryChoice(None, None)


def beside_note(choice: CategoryChoice) -> str | None:
    """The one line a command prints when it took the category from the file beside its
    input (``None`` otherwise)."""
    if choice.beside is None:
        return None
    return f"category: {choice.beside} (beside the input; --category overrides)"
