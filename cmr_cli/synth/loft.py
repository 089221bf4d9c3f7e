"""Closed lofted parts and rigid instances: the geometry shared by the aeroplane and car generators.

A :class:`Loft` is a closed tube: ``n`` rings of ``M`` vertices each, ring ``i`` being the
superellipse ``c_i + e1_i * f(cos t_j) + e2_i * f(sin t_j)`` (``f(u) = sign(u) |u|**p_i``,
``p < 1`` boxier), capped by one pole vertex at each end. Its faces depend only on ``(n,
M)``, so every instance of a category shares one topology, and each part is watertight
(a closed 2-manifold). Faces wind outwards when ``e1 x e2`` points from the start pole
towards the end pole (the builders keep to that).

The angles ``t_j = 2 pi j / M`` are symmetrised so that ``cos`` is exactly even and ``sin``
exactly odd under ``j -> M - j``: a loft whose ``e2`` is along X (and whose centres and
``e1`` have x = 0) is exactly symmetric about x = 0; left-side parts are mirrored
(``x -> -x``, winding reversed) to give the right ones, as :mod:`cmr_cli.synth.bird` does.

Per-vertex *local* coordinates ``(tag, f(cos t), f(sin t))`` (poles: ``(tag, 0, 0)``)
parameterise the paint: ``tag`` is a per-ring number chosen by the builder (e.g. the
position along a fuselage).

Quads are split into triangles mirror-symmetrically too, so a point on the surface mirrored
is on the surface.

A part that an instance does not have (the engines of a glider) keeps its vertices but is
shrunk by :func:`hide` to a speck inside another part, so the topology stays shared and the
speck is never seen.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from functools import lru_cache
from typing import ClassVar

import numpy as np

from .raycast import RayCaster

HIDE_SCALE = 1e-3


@lru_cache(maxsize=None)
def _angles(m: int) -> tuple[np.ndarray, np.ndarray]:
    t = 2.0 * np.pi * np.arange(m) / m
    c, s = np.cos(t), np.sin(t)
    mir = (m - np.arange(m)) % m
    c, s = (c + c[mir]) / 2.0, (s - s[mir]) / 2.0
    c.setflags(write=False)
    s.setflags(write=False)
    return c, s


@lru_cache(maxsize=None)
def loft_faces(n: int, m: int) -> np.ndarray:
    """``(2 n M, 3)`` faces of ``n`` rings of ``m`` vertices plus the two poles (vertex
    ``n m`` is the start pole, ``n m + 1`` the end pole)."""
    f = []
    j = np.arange(m)
    jn = (j + 1) % m
    half = j < m // 2
    for i in range(n - 1):
        a, b = i * m + j, i * m + jn
        c, d = (i + 1) * m + j, (i + 1) * m + jn
        # quads split along b-c on one side of the mirror plane and along a-d on the other,
        # so that the triangulation (not only the vertices) is symmetric under j -> M - j
        f.append(np.where(half[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1)))
        f.append(np.where(half[:, None], np.stack([b, d, c], 1), np.stack([a, d, c], 1)))
    s, e = n * m, n * m + 1
    f.append(np.stack([np.full(m, s), jn, j], 1))
    last = (n - 1) * m
    f.append(np.stack([np.full(m, e), last + j, last + jn], 1))
    out = np.concatenate(f).astype(np.int64)
    out.setflags(write=False)
    return out


def _f(u, p):
    return np.sign(u) * np.abs(u) ** p


@dataclass
class Loft:
    """One closed lofted part (see the module docstring); arrays are per ring ``(n, ...)``."""

    pid: int
    centres: np.ndarray          # (n, 3)
    e1: np.ndarray               # (n, 3) half-axis along cos
    e2: np.ndarray               # (n, 3) half-axis along sin
    start: np.ndarray            # (3,) start pole
    end: np.ndarray              # (3,) end pole
    power: np.ndarray | float = 1.0
    tags: np.ndarray | None = None
    start_tag: float = 0.0
    end_tag: float = 1.0
    around: int = 16
    taper: np.ndarray | float = 0.0   # e2 scaled by 1 - taper * (f(cos) + 1) / 2 (narrower towards +e1)

    def vertices(self) -> np.ndarray:
        n = len(self.centres)
        c, s = _angles(self.around)
        p = np.broadcast_to(np.asarray(self.power, dtype=np.float64), (n,))[:, None]
        fc, fs = _f(c[None, :], p), _f(s[None, :], p)
        tp = np.broadcast_to(np.asarray(self.taper, dtype=np.float64), (n,))[:, None]
        fs = fs * (1.0 - tp * (fc + 1.0) / 2.0)
        v = self.centres[:, None, :] + self.e1[:, None, :] * fc[..., None] + self.e2[:, None, :] * fs[..., None]
        return np.concatenate([v.reshape(-1, 3), self.start[None], self.end[None]])

    def local(self) -> np.ndarray:
        n = len(self.centres)
        c, s = _angles(self.around)
        p = np.broadcast_to(np.asarray(self.power, dtype=np.float64), (n,))[:, None]
        tags = np.linspace(0.0, 1.0, n) if self.tags is None else np.asarray(self.tags, dtype=np.float64)
        loc = np.stack([np.broadcast_to(tags[:, None], (n, self.around)), _f(c[None, :], p) + 0 * tags[:, None],
                        _f(s[None, :], p) + 0 * tags[:, None]], -1).reshape(-1, 3)
        return np.concatenate([loc, [[self.start_tag, 0, 0], [self.end_tag, 0, 0]]])

    def faces(self) -> np.ndarray:
        return loft_faces(len(self.centres), self.around)

    def ring_vertex(self, i: int, j: int) -> int:
        """Index (within this part) of vertex ``j`` of ring ``i``; ``j = 0`` is at ``+e1``,
        ``j = M/4`` at ``+e2``, ``j = M/2`` at ``-e1``."""
        return i * self.around + j


def hide(part: Loft, at) -> Loft:
    """``part`` shrunk by :data:`HIDE_SCALE` about ``at`` (a point inside another part)."""
    at = np.asarray(at, dtype=np.float64)
    k = HIDE_SCALE
    return Loft(part.pid, at + (part.centres - at) * k, part.e1 * k, part.e2 * k, at + (part.start - at) * k,
                at + (part.end - at) * k, part.power, part.tags, part.start_tag, part.end_tag, part.around,
                part.taper)


def tube(pid: int, path: np.ndarray, e1: np.ndarray, e2: np.ndarray, start: np.ndarray, end: np.ndarray,
         **kw) -> Loft:
    """A :class:`Loft` with arrays converted to float64 ``(n, 3)``."""
    path = np.asarray(path, dtype=np.float64).reshape(-1, 3)
    n = len(path)
    e1 = np.broadcast_to(np.asarray(e1, dtype=np.float64), (n, 3)).copy()
    e2 = np.broadcast_to(np.asarray(e2, dtype=np.float64), (n, 3)).copy()
    return Loft(pid, path, e1, e2, np.asarray(start, np.float64), np.asarray(end, np.float64), **kw)


@dataclass
class Assembly:
    """Parts concatenated into one mesh (design frame), with where each part's vertices start."""

    verts: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    local: np.ndarray
    offsets: list[int]
    parts: list[Loft]


def assemble(parts: list[Loft], mirrored: dict[int, int]) -> Assembly:
    """Concatenate ``parts`` (in order), then the mirror images of those whose part id is a
    key of ``mirrored`` (``x -> -x``, winding reversed, part id ``mirrored[pid]``)."""
    vs, fs, fp, ls, offs = [], [], [], [], []
    n = 0
    for mirror in (False, True):
        for p in parts:
            if mirror and p.pid not in mirrored:
                continue
            v = p.vertices()
            f = p.faces()
            if mirror:
                v = v * np.array([-1.0, 1.0, 1.0])
                f = f[:, ::-1]
            offs.append(n)
            vs.append(v)
            fs.append(f + n)
            fp.append(np.full(len(f), mirrored[p.pid] if mirror else p.pid, dtype=np.int64))
            ls.append(p.local())
            n += len(v)
    return Assembly(np.concatenate(vs), np.concatenate(fs), np.concatenate(fp), np.concatenate(ls), offs, parts)


@dataclass
class Instance:
    """One rigid object's mesh in its canonical frame (the counterpart of
    :class:`cmr_cli.synth.bird.Bird`).

    Attributes:
        verts: ``(V, 3)`` float64 canonical vertices (float32-representable, exactly
            symmetric about x = 0).
        faces: ``(F, 3)`` int64, outward winding, shared by every instance of the category.
        face_part: ``(F,)`` part id of each face.
        local: ``(V, 3)`` paint coordinates (see :class:`Loft`).
        keypoints: ``(K, 3)`` canonical keypoints in the category spec's order, on the surface.
        shape: the shape parameters.
        caster: ray caster of ``verts`` / ``faces``.
        posture: ``(3, 3)`` rotation about X from the category's fixed frame to this
            instance's canonical frame (as for birds).
        design_scale: canonical units per design unit.
    """

    verts: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    local: np.ndarray
    keypoints: np.ndarray
    shape: object
    caster: RayCaster | None = None
    posture: np.ndarray = field(default_factory=lambda: np.eye(3))
    design_scale: float = 1.0


def snap(verts: np.ndarray, faces: np.ndarray, anchors: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Points on the surface: for each anchor, the first hit of the ray from ``anchor + 3 dir``
    towards ``-dir`` (the anchor itself where the ray misses). ``(K, 3)``."""
    anchors = np.asarray(anchors, dtype=np.float64)
    dirs = np.asarray(dirs, dtype=np.float64)
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    ray, _, loc = RayCaster(verts, faces).first_hits(anchors + 3.0 * dirs, -dirs)
    out = anchors.copy()
    out[ray] = loc
    return out


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def frame_from_template(kp: np.ndarray, y_pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(A, c, k)`` with ``X_canonical = k * (A @ X_design) - c``: ``A`` a rotation about X that
    puts the mean direction of the spec's ``y_axis`` pairs ``(P, 2)`` of the template's
    keypoints ``kp (K, 3)`` (design frame) along +Y, ``c`` centres them (x = 0), ``k`` makes
    their largest pairwise distance 2 (the SfM normalisation)."""
    d = (kp[y_pairs[:, 1]] - kp[y_pairs[:, 0]]).sum(0)
    A = rot_x(-np.arctan2(d[2], d[1]))
    kr = kp @ A.T
    k = 2.0 / np.sqrt(((kr[:, None] - kr[None]) ** 2).sum(-1)).max()
    c = k * kr.mean(0)
    c[0] = 0.0
    return A, c, float(k)


def finish(asm: Assembly, kp_design: np.ndarray, shape, frame: tuple[np.ndarray, np.ndarray, float],
           reference: np.ndarray | None) -> Instance:
    """Map an assembly and its design-frame keypoints to the canonical frame ``frame`` and,
    with a ``reference`` (the template's canonical keypoints), turn it about X to match
    them best (:func:`cmr_cli.synth.bird.posture_rotation`)."""
    from .bird import posture_rotation

    A, c, k = frame
    exact = k * (asm.verts @ A.T) - c
    kc = k * (kp_design @ A.T) - c
    posture = np.eye(3)
    if reference is not None:
        posture = posture_rotation(kc, reference)
        if not np.array_equal(posture, np.eye(3)):
            exact = exact @ posture.T
            kc = kc @ posture.T
    vc = exact.astype(np.float32).astype(np.float64)
    return Instance(vc, asm.faces, asm.face_part, asm.local, kc, shape, RayCaster(vc, asm.faces), posture, k)


class ShapeParams:
    """The methods a category's frozen shape-parameter dataclass shares: the template
    (all defaults), the field names, the parameters as a dict, and the kind's name from the
    subclass's ``KIND_NAMES`` (a class attribute, not a field) and its ``kind`` field."""

    KIND_NAMES: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def template(cls):
        return cls()

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def kind_name(self) -> str:
        return self.KIND_NAMES[int(self.kind)]
