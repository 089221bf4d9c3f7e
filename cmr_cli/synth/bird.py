"""Procedural birds: a parametric shape built from parts, its mesh and its 15 CUB keypoints.

(Over 500 lines: the bird's parts, their parameter ranges and the 15 keypoints placed on
them are one design, read together when a part changes; the mesh and appearance code that
does not depend on it lives in the other synth modules.)

A bird is the union (by concatenation, no boolean operations) of deformed icospheres:
body, neck, head, beak, tail, two wings, two legs (tarsus) and eight toes. Each part is
a unit icosphere ``v`` mapped by ``p = centre + frame @ (radii * taper(v))``; the left
wing, leg and toes are mirrored (``x -> -x``, winding reversed) to give the right ones, and
the midline parts have frames that keep the x axis, so every mesh is exactly symmetric
about ``x = 0``. All birds share one topology (same vertex and face count and order); only
the vertex positions differ, which is what lets :mod:`cmr_cli.synth.collection` pack the
per-instance meshes in one array.

Frames. Shapes are designed in a *design frame* (X from the bird's right to its left, Y
from the head towards the tail, Z up, body centre at the origin). A fixed similarity
:func:`canonical_transform` (a rotation about X, a shift and a scale, computed once from
the template bird) maps it to the *canonical frame* of the release: +X right -> left,
+Y along Crown -> Tail, +Z = X x Y dorsal, keypoint centroid of the template at the origin
and its largest pairwise keypoint distance 2 (the SfM normalisation). In that frame the
template's Crown and Tail have the same y-z height, so Crown -> Tail is exactly +Y.

Each bird's canonical frame is then turned about X by :func:`posture_rotation` (kept in
``Bird.posture``) so that its keypoints line up with the template's as well as a rotation
can: a bird whose body is tilted up more than the template's is, in its canonical frame,
the same bird seen from a camera tilted the other way, not a shape rotated away from the
mean. The renderer composes its view with ``posture``, so images are unchanged by it; only
the ground truth's frame (meshes, keypoints, ``rot``) follows it.

The template ("mean") bird is :meth:`BirdShape.template`: every shape parameter at the
centre of its range, wings folded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from functools import lru_cache

import numpy as np

from .raycast import RayCaster

KEYPOINTS = ("Back", "Beak", "Belly", "Breast", "Crown", "FHead", "LEye", "LLeg", "LWing",
             "Nape", "REye", "RLeg", "RWing", "Tail", "Throat")

# Part ids (per face) and their names.
PARTS = ("body", "neck", "head", "beak", "tail", "lwing", "rwing", "lleg", "rleg", "ltoes", "rtoes")
BODY, NECK, HEAD, BEAK, TAIL, LWING, RWING, LLEG, RLEG, LTOES, RTOES = range(len(PARTS))

# ``fat`` scales the body's width by ``fat`` and its depth by ``1 + FAT_DEPTH * (fat - 1)``.
FAT_DEPTH = 0.4
# Where the wing keypoint lies along the wing, as a fraction of its length from the shoulder.
WING_KP_FOLDED, WING_KP_SPREAD = 0.28, 0.16

_LEVELS = {"body": 3, "neck": 2, "head": 2, "beak": 2, "tail": 2, "wing": 2, "leg": 1, "toe": 1}


def icosphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere (own subdivision, no trimesh import in the workers): ``10 * 4**level
    + 2`` vertices, outward-wound faces. Exactly symmetric under ``x -> -x``."""
    p = (1.0 + 5 ** 0.5) / 2.0
    v = [[-1, p, 0], [1, p, 0], [-1, -p, 0], [1, -p, 0], [0, -1, p], [0, 1, p], [0, -1, -p], [0, 1, -p],
         [p, 0, -1], [p, 0, 1], [-p, 0, -1], [-p, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.array(x, dtype=np.float64) / np.linalg.norm(x) for x in v]
    faces = f
    for _ in range(level):
        cache: dict[tuple[int, int], int] = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new
    return np.array(verts), np.array(faces, dtype=np.int64)


@lru_cache(maxsize=None)
def _unit_sphere(level: int) -> tuple[np.ndarray, np.ndarray]:
    v, f = icosphere(level)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _frame(axis_y, hint_z) -> np.ndarray:
    """Orthonormal right-handed frame (columns x, y, z) with y along ``axis_y`` and z
    as close as possible to ``hint_z``."""
    y = _unit(axis_y)
    z = np.asarray(hint_z, dtype=np.float64)
    z = _unit(z - y * (z @ y))
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


@dataclass(frozen=True)
class Part:
    """One deformed icosphere: ``p = centre + frame @ (radii * shape(v))``."""

    name: str
    pid: int
    centre: np.ndarray
    frame: np.ndarray          # 3 x 3, columns are the local x, y, z axes
    radii: np.ndarray          # (3,)
    level: int
    taper: str = "none"        # none | cone | fan | wing
    taper_k: float = 0.0
    square: float = 1.0        # superellipsoid exponent (<1: boxier)

    def local(self) -> np.ndarray:
        """Local coordinates (on the deformed unit shape) of the vertices, (V, 3)."""
        v = _unit_sphere(self.level)[0].copy()
        if self.square != 1.0:
            v = np.sign(v) * np.abs(v) ** self.square
        a = v[:, 1]
        if self.taper == "cone":          # pointed tip at local +y
            k = ((1.0 - a) / 2.0) ** 0.5 * 1.6
            v[:, 0] *= k
            v[:, 2] *= k
        elif self.taper == "fan":         # wider towards local +y (a tail)
            v[:, 0] *= 0.55 + 0.45 * (a + 1.0) / 2.0 * (1.0 + self.taper_k)
        elif self.taper == "wing":        # broad at the shoulder (-y), pointed tip (+y)
            k = np.clip(1.15 - (0.55 - 0.25 * self.taper_k) * (a + 1.0) / 2.0
                        - 0.35 * np.clip(a, 0, 1) ** 2, 0.05, None)
            v[:, 0] *= k
        elif self.taper == "egg":         # thicker at local -y (the breast)
            k = 1.0 - self.taper_k * a
            v[:, 0] *= k
            v[:, 2] *= k
        return v

    def vertices(self) -> np.ndarray:
        return self.centre + (self.local() * self.radii) @ self.frame.T

    def point(self, local_dir) -> np.ndarray:
        """A point on the *undeformed* ellipsoid in direction ``local_dir`` (local frame)."""
        d = _unit(local_dir)
        return self.centre + self.frame @ (d * self.radii)


@dataclass(frozen=True)
class BirdShape:
    """Shape parameters of one bird (design frame units: body half-length ~0.42)."""

    body_len: float = 0.42     # body half-length
    fat: float = 1.0           # body width multiplier (the depth changes by FAT_DEPTH of it)
    tilt: float = 24.0         # body axis above horizontal (degrees), the posture
    head_size: float = 1.0
    neck: float = 0.5          # 0 short neck .. 1 long neck
    beak_len: float = 0.17
    beak_thick: float = 1.0
    beak_droop: float = 8.0    # degrees below the head axis
    tail_len: float = 0.42
    tail_width: float = 1.0
    tail_fan: float = 0.5      # 0 narrow .. 1 fanned tip
    tail_droop: float = 8.0    # degrees below the body axis
    wing_spread: float = 0.0   # 0 folded .. 1 spread
    wing_len: float = 1.0
    leg_len: float = 1.0
    leg_x: float = 0.075       # half the distance between the legs

    @staticmethod
    def template() -> "BirdShape":
        return BirdShape()

    @staticmethod
    def sample(rng: np.random.Generator) -> "BirdShape":
        """A random bird; the ranges are centred on :meth:`template`.

        Every kind of variation is there (fat and thin, big and small heads, short and
        long beaks and tails, fanned and narrow tails, wings folded to spread, posture),
        but the parameters that change the *proportions* of a bird seen from the side
        (body length and depth, tilt, neck, tail droop) vary less than the rest: a bird
        that is a few percent deeper than the mean looks, in one image, like the mean bird
        turned by tens of degrees (foreshortening), so wider ranges would make the true
        camera of a category-level mean shape ill-defined. Width (``fat``), the beak, the
        tail's length, width and fan, head size, legs and the wings' length vary widely.
        About one bird in eight has its wings open, as in a collection of bird photographs.
        """
        u = rng.uniform
        r = rng.random()
        if r < 0.88:
            spread = u(0.0, 0.12)
        elif r < 0.93:
            spread = u(0.2, 0.6)
        else:
            spread = u(0.7, 1.0)
        return BirdShape(
            body_len=0.42 * u(0.94, 1.06), fat=u(0.8, 1.2), tilt=u(19.0, 29.0),
            head_size=u(0.88, 1.12), neck=u(0.25, 0.75), beak_len=u(0.08, 0.26),
            beak_thick=u(0.7, 1.3), beak_droop=u(-4.0, 20.0), tail_len=u(0.30, 0.54),
            tail_width=u(0.8, 1.2), tail_fan=u(0.0, 1.0), tail_droop=u(0.0, 16.0),
            wing_spread=spread, wing_len=u(0.88, 1.12), leg_len=u(0.7, 1.3), leg_x=u(0.06, 0.09))

    def as_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def field_names() -> tuple[str, ...]:
        return tuple(f.name for f in fields(BirdShape))


@dataclass
class Bird:
    """A bird mesh in the canonical frame with per-vertex attributes.

    Attributes:
        verts: ``(V, 3)`` float64 canonical vertices (exactly symmetric about x = 0; the
            values are rounded to float32 so the stored meshes are the rendered ones).
        faces: ``(F, 3)`` int64, outward winding (shared by every bird).
        face_part: ``(F,)`` part id of each face (see :data:`PARTS`).
        local: ``(V, 3)`` local coordinates of each vertex on its part's unit shape (the
            texture parameterisation: local y runs along the part's axis).
        keypoints: ``(15, 3)`` canonical keypoints in CUB order, on the surface.
        shape: the parameters.
        eye_radius: radius of the painted eye (canonical units).
        caster: a :class:`~cmr_cli.synth.raycast.RayCaster` for ``verts`` / ``faces``.
        posture: ``(3, 3)`` rotation about X from the fixed frame of
            :func:`design_to_canonical` to this bird's canonical frame (see
            :func:`build_bird`); a camera ``R`` of the fixed frame is ``R @ posture.T`` here.
    """

    verts: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray
    local: np.ndarray
    keypoints: np.ndarray
    shape: BirdShape
    eye_radius: float
    caster: RayCaster | None = None
    posture: np.ndarray = field(default_factory=lambda: np.eye(3))


def _design_parts(sh: BirdShape) -> tuple[list[Part], dict]:
    """The parts of a bird in the design frame and the keypoint anchors."""
    X = np.array([1.0, 0, 0])
    t = np.deg2rad(sh.tilt)
    fwd = np.array([0.0, -np.cos(t), np.sin(t)])      # body axis towards the head
    back = -fwd
    up = np.array([0.0, np.sin(t), np.cos(t)])
    ay = sh.body_len
    ax = 0.19 * sh.fat
    az = 0.21 * (1.0 + FAT_DEPTH * (sh.fat - 1.0))
    body_frame = np.stack([X, back, up], axis=1)
    body = Part("body", BODY, np.zeros(3), body_frame, np.array([ax, ay, az]), _LEVELS["body"],
                taper="egg", taper_k=0.13)

    rh = 0.135 * sh.head_size
    neck_len = 0.04 + 0.10 * sh.neck
    neck_base = fwd * (ay * 0.70) + up * (az * 0.35)
    head_c = neck_base + _unit(fwd * 0.35 + np.array([0, 0, 1.0])) * (neck_len + rh * 0.6)
    head_c = head_c + np.array([0.0, -0.02, 0.0])
    neck_axis = head_c - neck_base
    neck_c = neck_base + neck_axis * 0.5
    neck_r = 0.8 * rh * (0.9 + 0.2 * sh.fat)
    neck = Part("neck", NECK, neck_c, _frame(neck_axis, fwd), np.array(
        [neck_r, np.linalg.norm(neck_axis) * 0.5 + rh * 0.35, neck_r * 1.05]), _LEVELS["neck"])
    head_fwd = _unit(np.array([0.0, -1.0, 0.12]))
    head_frame = np.stack([X, -head_fwd, _unit(np.cross(X, -head_fwd))], axis=1)
    head = Part("head", HEAD, head_c, head_frame, np.array([rh * 0.92, rh * 1.1, rh]), _LEVELS["head"])

    d = np.deg2rad(sh.beak_droop)
    beak_dir = _unit(np.array([0.0, -np.cos(d), 0.12 - np.sin(d)]))
    beak_base = head_c + head_fwd * rh * 0.75 + np.array([0.0, 0.0, -0.15 * rh])
    rb = 0.036 * sh.beak_thick * (0.85 + 0.3 * sh.head_size)
    beak_half = 0.5 * sh.beak_len + 0.25 * rh
    beak_c = beak_base + beak_dir * (beak_half - 0.25 * rh)
    beak = Part("beak", BEAK, beak_c, _frame(beak_dir, [0, 0, 1.0]), np.array([rb, beak_half, rb * 1.1]),
                _LEVELS["beak"], taper="cone")

    td = t + np.deg2rad(sh.tail_droop)
    tail_dir = np.array([0.0, np.cos(td), -np.sin(td)])
    tail_base = back * (ay * 0.72) + up * (az * 0.25)
    tail_c = tail_base + tail_dir * (sh.tail_len * 0.5)
    tail_w = (0.06 + 0.12 * sh.tail_len) * sh.tail_width
    tail = Part("tail", TAIL, tail_c, _frame(tail_dir, up), np.array([tail_w, sh.tail_len * 0.5 + 0.05, 0.022]),
                _LEVELS["tail"], taper="fan", taper_k=0.6 * sh.tail_fan, square=0.8)

    s = float(np.clip(sh.wing_spread, 0.0, 1.0))
    shoulder = fwd * (ay * 0.42) + up * (az * 0.42) + X * (ax * 0.72)
    wt = t + np.deg2rad(6.0)
    u_fold = _unit(np.array([-0.14, np.cos(wt), -np.sin(wt)]))
    n_fold = _unit(np.array([1.0, 0.0, 0.28]))
    u_spread = _unit(np.array([1.0, 0.22, 0.30]))
    n_spread = _unit(np.array([-0.25, 0.0, 1.0]))
    u_w = _unit((1 - s) * u_fold + s * u_spread)
    n_w = (1 - s) * n_fold + s * n_spread
    wing_frame = _frame(u_w, n_w)           # local y along the wing, z its normal
    wing_L = (ay * 1.55 * (1 - s) + 0.85 * s) * sh.wing_len
    chord = 0.16 * (1 - s) + 0.38 * s
    wing_c = shoulder + u_w * (wing_L * 0.5)
    lwing = Part("lwing", LWING, wing_c, wing_frame, np.array([chord * 0.5, wing_L * 0.5, 0.028]),
                 _LEVELS["wing"], taper="wing", taper_k=s, square=0.85)

    # legs: straight down, also with the wings open (a bird taking off or landing; legs
    # tucked back under the tail would move the leg keypoints far from where every other
    # bird has them, and CUB does not annotate legs hidden in the plumage); the toes
    # dangle when the wings are open
    leg_dir = _unit(np.array([0.0, 0.05, -1.0]))
    leg_len = 0.11 + 0.07 * sh.leg_len
    hip = back * (ay * 0.08) - up * (az * 0.55) + X * sh.leg_x
    bottom_depth = az * 0.45             # how far the tarsus starts inside the body
    foot = hip + leg_dir * (bottom_depth + leg_len)
    leg_c = (hip + foot) / 2
    leg_half = np.linalg.norm(foot - hip) / 2
    lleg = Part("lleg", LLEG, leg_c, _frame(leg_dir, [0, -1.0, 0]), np.array([0.016, leg_half, 0.016]),
                _LEVELS["leg"])
    toes = []
    toe_len = 0.055 * (0.9 + 0.2 * sh.leg_len)
    flat = np.array([0.0, 0.0, 1.0]) if s < 0.5 else _unit(np.cross(leg_dir, X))
    for ang, length in ((-28.0, 1.0), (0.0, 1.15), (28.0, 1.0), (180.0, 0.8)):
        a = np.deg2rad(ang)
        dirn = np.array([np.sin(a), -np.cos(a), 0.0])
        if s >= 0.5:   # in the air: toes hang down along the leg
            dirn = _unit(0.3 * dirn + leg_dir)
        L = toe_len * length
        toes.append(Part("ltoes", LTOES, foot + dirn * L * 0.5, _frame(dirn, flat),
                         np.array([0.011, L * 0.5 + 0.008, 0.009]), _LEVELS["toe"]))

    anchors = {
        "head": head_c, "rh": rh, "body_c": np.zeros(3), "up": up, "fwd": fwd, "back": back,
        "beak_tip": beak_base + beak_dir * sh.beak_len, "beak_dir": beak_dir,
        "tail_tip": tail_c + tail_dir * (sh.tail_len * 0.5 + 0.05), "tail_dir": tail_dir,
        "wing_c": wing_c, "wing_u": u_w, "wing_n": wing_frame[:, 2], "wing_L": wing_L, "wing_s": s,
        "hip": hip, "foot": foot, "leg_dir": leg_dir, "head_fwd": head_fwd,
    }
    parts = [body, neck, head, beak, tail, lwing, lleg] + toes
    return parts, anchors


def _mirror_part_verts(v: np.ndarray) -> np.ndarray:
    return v * np.array([-1.0, 1.0, 1.0])


def _assemble(parts: list[Part]):
    """Concatenate parts (mirroring the left-only ones) -> verts, faces, face_part, local."""
    mirrored = {LWING: RWING, LLEG: RLEG, LTOES: RTOES}
    left, right = [], []
    for p in parts:
        (right if p.pid in mirrored else left).append(p)
    vs, fs, fp, ls = [], [], [], []
    n = 0

    def add(v, f, pid, loc):
        nonlocal n
        vs.append(v)
        fs.append(f + n)
        fp.append(np.full(len(f), pid, dtype=np.int64))
        ls.append(loc)
        n += len(v)

    for p in left:
        add(p.vertices(), _unit_sphere(p.level)[1], p.pid, p.local())
    for p in right:
        add(p.vertices(), _unit_sphere(p.level)[1], p.pid, p.local())
    for p in right:
        add(_mirror_part_verts(p.vertices()), _unit_sphere(p.level)[1][:, ::-1], mirrored[p.pid], p.local())
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(fp), np.concatenate(ls)


def _keypoint_rays(anchors: dict) -> tuple[np.ndarray, np.ndarray]:
    """(origin, direction) of the ray that snaps each keypoint onto the surface (design
    frame). Right-side keypoints are mirrored from the left ones afterwards."""
    a = anchors
    h, rh, up = a["head"], a["rh"], a["up"]
    hf = a["head_fwd"]
    zed = np.array([0.0, 0.0, 1.0])
    targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}   # name -> (point on/in part, outward dir)
    targets["Crown"] = (h, _unit(zed * 1.0 - hf * 0.15))
    targets["FHead"] = (h, _unit(zed * 0.62 + hf * 0.78))
    targets["Nape"] = (h, _unit(zed * 0.35 - hf * 0.95))
    targets["Throat"] = (h, _unit(-zed * 0.9 + hf * 0.45))
    targets["LEye"] = (h, _unit(np.array([0.78, 0.0, 0.0]) + hf * 0.5 + zed * 0.3))
    targets["Beak"] = (a["beak_tip"] - a["beak_dir"] * 0.05, a["beak_dir"])
    targets["Tail"] = (a["tail_tip"] - a["tail_dir"] * 0.08, a["tail_dir"])
    targets["Back"] = (a["back"] * 0.12, _unit(up * 1.0 + a["back"] * 0.25))
    targets["Breast"] = (a["fwd"] * 0.15, _unit(a["fwd"] * 0.9 - zed * 0.35))
    targets["Belly"] = (a["back"] * 0.05, _unit(-up * 1.0 + a["fwd"] * 0.45))
    # CUB's wing keypoint is on the wing's inner part (the coverts): on a folded wing a
    # little behind the shoulder, on a spread wing close to the body, not out at the tip
    along = WING_KP_FOLDED + (WING_KP_SPREAD - WING_KP_FOLDED) * a["wing_s"]
    wing_pt = a["wing_c"] + a["wing_u"] * (a["wing_L"] * (along - 0.5))
    wn = a["wing_n"]
    if wn[0] < 0 and abs(wn[2]) < 0.5:
        wn = -wn
    if wn[2] < -0.5:
        wn = -wn
    targets["LWing"] = (wing_pt, _unit(wn))
    leg_pt = a["hip"] + (a["foot"] - a["hip"]) * 0.72
    targets["LLeg"] = (leg_pt, _unit(np.array([0.5, -1.0, 0.0])))
    names = ["Back", "Beak", "Belly", "Breast", "Crown", "FHead", "LEye", "LLeg", "LWing", "Nape",
             "Tail", "Throat"]
    origins = np.array([targets[k][0] + 3.0 * targets[k][1] for k in names])
    dirs = np.array([-targets[k][1] for k in names])
    return names, origins, dirs, np.array([targets[k][0] for k in names])


_MIDLINE = ("Back", "Beak", "Belly", "Breast", "Crown", "FHead", "Nape", "Tail", "Throat")


def _snap(caster, names, origins, dirs, fallback) -> dict[str, np.ndarray]:
    ray_idx, _, loc = caster.first_hits(origins, dirs)
    out = {n: fallback[i].copy() for i, n in enumerate(names)}
    for p, r in zip(loc, ray_idx):
        out[names[r]] = np.asarray(p, dtype=np.float64)
    return out


def _keypoints(caster, anchors, to_frame=None) -> np.ndarray:
    """Snap the keypoints onto the mesh of ``caster``; ``to_frame`` maps design-frame points (and,
    with ``direction=True``, directions) to the mesh's frame."""
    names, origins, dirs, fallback = _keypoint_rays(anchors)
    for i, n in enumerate(names):
        if n in _MIDLINE:
            origins[i, 0] = 0.0
            dirs[i, 0] = 0.0
    if to_frame is not None:
        origins, fallback = to_frame(origins), to_frame(fallback)
        dirs = to_frame(dirs, direction=True)
    hits = _snap(caster, names, origins, dirs, fallback)
    for n in _MIDLINE:
        hits[n][0] = 0.0
    mir = np.array([-1.0, 1.0, 1.0])
    hits["REye"] = hits["LEye"] * mir
    hits["RLeg"] = hits["LLeg"] * mir
    hits["RWing"] = hits["LWing"] * mir
    return np.array([hits[k] for k in KEYPOINTS])


def _build_design(sh: BirdShape):
    parts, anchors = _design_parts(sh)
    verts, faces, face_part, local = _assemble(parts)
    return verts, faces, face_part, local, anchors


@lru_cache(maxsize=1)
def canonical_transform() -> tuple[np.ndarray, np.ndarray, float]:
    """``(A, c, k)`` with ``X_canonical = k * (A @ X_design) - c``.

    ``A`` is a rotation about X that puts the template's Crown -> Tail along +Y; ``c``
    centres the template keypoints; ``k`` makes their largest pairwise distance 2.
    """
    v, f, _, _, anchors = _build_design(BirdShape.template())
    kp = _keypoints(RayCaster(v, f), anchors)
    d = kp[KEYPOINTS.index("Tail")] - kp[KEYPOINTS.index("Crown")]
    ang = np.arctan2(d[2], d[1])          # angle of Crown->Tail above +Y in the y-z plane
    A = _rot_x(-ang)
    kp_r = kp @ A.T
    diff = kp_r[:, None, :] - kp_r[None, :, :]
    k = 2.0 / np.sqrt((diff ** 2).sum(-1)).max()
    c = k * kp_r.mean(axis=0)
    c[0] = 0.0
    return A, c, float(k)


def design_to_canonical(p: np.ndarray, direction: bool = False) -> np.ndarray:
    """Map design-frame points (or unit directions, ``direction=True``) to canonical."""
    A, c, k = canonical_transform()
    if direction:
        return np.asarray(p) @ A.T
    return k * (np.asarray(p) @ A.T) - c


def posture_rotation(kp: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The rotation about X (through the origin) that best aligns the keypoints ``kp``
    with ``ref`` (least squares after centring both; both ``(K, 3)``, symmetric about
    x = 0, so the best proper rotation between them is one about X). Exactly the identity
    when the best angle is below 1e-9 degrees."""
    a = kp[:, 1:] - kp[:, 1:].mean(axis=0)
    b = ref[:, 1:] - ref[:, 1:].mean(axis=0)
    ang = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())
    if abs(ang) < np.deg2rad(1e-9):
        return np.eye(3)
    return _rot_x(ang)


@lru_cache(maxsize=1)
def template_keypoints() -> np.ndarray:
    """The template's canonical keypoints (read-only), the reference of :func:`posture_rotation`."""
    kp = build_bird(BirdShape.template(), align=False).keypoints
    kp.setflags(write=False)
    return kp


def build_bird(sh: BirdShape, align: bool = True) -> Bird:
    """The mesh, attributes and keypoints of ``sh`` in the canonical frame.

    The canonical frame is *per instance*: with ``align`` (the default) the bird is turned
    about X by :func:`posture_rotation` so that its keypoints line up with the template's
    as well as a rotation can (``Bird.posture``). A rigid change of posture (the body
    tilted up or down) is then a change of the camera, not of the shape, as it is for a
    category-level canonical frame fitted to real birds: the true camera of an image is the
    one that best maps the category's mean shape onto that bird.
    """
    v, f, fp, local, anchors = _build_design(sh)
    _, _, k = canonical_transform()
    # float32-representable, so the stored meshes are exactly the rendered ones; x -> -x
    # stays exact, so the symmetry survives the rounding
    exact = design_to_canonical(v)
    vc = exact.astype(np.float32).astype(np.float64)
    caster = RayCaster(vc, f)
    # keypoints are snapped onto the unrounded surface, so the template's Crown -> Tail is
    # +Y to machine precision; they lie within float32 rounding (~1e-7) of the stored mesh
    kc = _keypoints(caster.with_verts(exact), anchors, design_to_canonical)
    posture = np.eye(3)
    if align:
        posture = posture_rotation(kc, template_keypoints())
        if not np.array_equal(posture, np.eye(3)):
            exact = exact @ posture.T          # x is untouched, so the symmetry stays exact
            kc = kc @ posture.T
            vc = exact.astype(np.float32).astype(np.float64)
            caster = RayCaster(vc, f)
    eye_r = 0.2 * anchors["rh"] * k
    return Bird(vc, f, fp, local, kc, sh, eye_r, caster, posture)


def template_bird() -> Bird:
    return build_bird(BirdShape.template())
