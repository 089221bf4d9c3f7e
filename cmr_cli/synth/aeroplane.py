"""Procedural aeroplanes: shape, mesh (lofted parts), the 8 PASCAL3D+ keypoints, paint.

(About 550 lines: the seven kinds' parameter ranges and the part builders share the design
frame's conventions and are read together; the paint is the last section.)

Kinds (drawn with the weights of :data:`KINDS`): airliners (two or four engines under swept
wings, sometimes a T-tail), fighter jets (pointed nose, delta-ish wings, no visible
engines), business jets (engines on the rear fuselage, T-tail), light propeller planes
(nose propeller, straight high or low wings), twin turboprops (high wing, engines on the
wings), gliders (slim pod-and-boom fuselage, very long thin wings, T-tail) and biplanes
(two straight wings with struts, nose propeller). Within a kind the fuselage length and
radius, nose, tail cone, wing span, chord, taper, sweep, dihedral and height, tail sizes
and engines vary. About 60% have the landing gear down (on the ground or landing).

Design frame: X from the aeroplane's right to its left, Y from the nose towards the tail,
Z up; the fuselage runs from y = -L/2 to L/2 (L about 1). Every instance has the same parts
(the ones a kind lacks are hidden inside the fuselage, see :func:`cmr_cli.synth.loft.hide`)
and so the same topology. Each part is a closed lofted tube; the mesh is their union
(concatenated), exactly symmetric about x = 0.

Keypoints (the category spec's order): ``left_elevator`` / ``right_elevator`` the tips of
the horizontal stabiliser, ``left_wing`` / ``right_wing`` the wing tips, ``noselanding``
the underside of the nose where the nose gear sits, ``rudder_lower`` / ``rudder_upper``
the trailing edge of the fin just above the fuselage and at its top, ``tail`` the end of
the fuselage. All are mesh vertices.

Canonical frame (the spec's axes): +X right wing -> left wing, +Y noselanding -> tail
(exactly, for the template), +Z = X x Y up; the template's keypoints are centred with
largest pairwise distance 2. Each instance is turned about X to match the template's
keypoints best (its ``posture``), as birds are.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from . import loft as L

KEYPOINTS = ("left_elevator", "left_wing", "noselanding", "right_elevator", "right_wing", "rudder_lower",
             "rudder_upper", "tail")
PARTS = ("fuselage", "lwing", "rwing", "lstab", "rstab", "fin", "lengine", "rengine", "lwing2", "rwing2",
         "prop", "nosegear", "lgear", "rgear")
(FUSELAGE, LWING, RWING, LSTAB, RSTAB, FIN, LENGINE, RENGINE, LWING2, RWING2, PROP, NOSEGEAR, LGEAR,
 RGEAR) = range(len(PARTS))
MIRRORED = {LWING: RWING, LSTAB: RSTAB, LENGINE: RENGINE, LWING2: RWING2, LGEAR: RGEAR}

KINDS = ("airliner", "fighter", "bizjet", "light", "turboprop", "glider", "biplane")
KIND_P = (0.34, 0.13, 0.1, 0.15, 0.1, 0.08, 0.1)

X_, Y_, Z_ = np.eye(3)
# fuselage ring positions (fraction of the length from the nose); ring NOSE_RING carries noselanding
_FUS_T = np.array([0.004, 0.012, 0.025, 0.042, 0.062, 0.085, 0.11, 0.14, 0.18, 0.23, 0.29, 0.35, 0.41, 0.47,
                   0.53, 0.59, 0.645, 0.695, 0.74, 0.78, 0.82, 0.855, 0.885, 0.912, 0.936, 0.957, 0.975,
                   0.989, 0.997])
NOSE_RING = 6
_WING_S = np.linspace(0.0, 1.0, 10)
_FIN_H = np.array([0.0, 0.12, 0.3, 0.5, 0.7, 0.86, 1.0])   # after a ring at the fuselage centre
FIN_LOWER_RING, FIN_UPPER_RING = 2, 7
AROUND = 16


@dataclass(frozen=True)
class AeroShape(L.ShapeParams):
    """Shape parameters (design units, fuselage length about 1; angles in degrees)."""

    kind: float = 0.0            # index into KINDS
    length: float = 1.0
    radius: float = 0.058
    width: float = 1.0           # fuselage width / height
    nose_len: float = 0.1        # fraction of the length
    nose_point: float = 1.0      # 1 round .. 2 conical
    nose_drop: float = 0.3
    tail_len: float = 0.3
    tail_end: float = 0.22       # tail radius / fuselage radius
    tail_up: float = 0.85
    boom: float = 1.0            # radius behind the wing / fuselage radius (gliders < 1)
    span: float = 0.48           # semi-span
    chord: float = 0.22          # root chord
    taper: float = 0.3
    sweep: float = 30.0          # leading-edge sweep
    dihedral: float = 5.0
    wing_z: float = -0.6         # root height / radius
    wing_y: float = 0.41         # root leading edge, fraction of the length
    thick: float = 0.11          # thickness / chord
    stab_span: float = 0.18
    stab_chord: float = 0.1
    stab_sweep: float = 32.0
    t_tail: float = 0.0
    fin_h: float = 0.17
    fin_chord: float = 0.16
    fin_sweep: float = 38.0
    engines: float = 2.0         # 0, 2 or 4 (per aeroplane)
    engine_mount: float = 0.0    # 0 under the wing, 1 rear fuselage, 2 on the wing (turboprop)
    engine_r: float = 0.034
    engine_len: float = 0.14
    prop: float = 0.0
    biplane: float = 0.0
    gear: float = 0.0            # 1: landing gear down

    KIND_NAMES: ClassVar[tuple[str, ...]] = KINDS

    @staticmethod
    def sample(rng: np.random.Generator) -> "AeroShape":
        """A random aeroplane: a kind, then its proportions (see the module docstring)."""
        u = rng.uniform
        k = int(rng.choice(len(KINDS), p=np.array(KIND_P) / sum(KIND_P)))
        name = KINDS[k]
        gear = float(rng.random() < (0.35 if name == "glider" else 0.6))
        common = dict(kind=float(k), length=u(0.94, 1.06), gear=gear, nose_drop=u(0.0, 0.4))
        if name == "airliner":
            four = rng.random() < 0.25
            p = dict(radius=u(0.048, 0.066), width=u(0.95, 1.02), nose_len=u(0.07, 0.11), nose_point=u(0.95, 1.2),
                     tail_len=u(0.25, 0.34), tail_end=u(0.12, 0.25), tail_up=u(0.7, 1.0), span=u(0.40, 0.56),
                     chord=u(0.18, 0.26), taper=u(0.22, 0.36), sweep=u(24, 36), dihedral=u(3, 7), wing_z=u(-0.7, -0.45),
                     wing_y=u(0.36, 0.45), thick=u(0.09, 0.12), stab_span=u(0.14, 0.2), stab_chord=u(0.08, 0.11),
                     stab_sweep=u(26, 38), t_tail=float(rng.random() < 0.12), fin_h=u(0.14, 0.2),
                     fin_chord=u(0.13, 0.18), fin_sweep=u(32, 45), engines=4.0 if four else 2.0, engine_mount=0.0,
                     engine_r=u(0.026, 0.03) if four else u(0.03, 0.04), engine_len=u(0.11, 0.16))
        elif name == "fighter":
            p = dict(radius=u(0.042, 0.055), width=u(1.05, 1.3), nose_len=u(0.2, 0.3), nose_point=u(1.6, 2.0),
                     tail_len=u(0.15, 0.22), tail_end=u(0.45, 0.65), tail_up=u(0.0, 0.3), span=u(0.2, 0.3),
                     chord=u(0.32, 0.45), taper=u(0.08, 0.25), sweep=u(38, 58), dihedral=u(-4, 2), wing_z=u(-0.2, 0.2),
                     wing_y=u(0.42, 0.5), thick=u(0.04, 0.06), stab_span=u(0.11, 0.15), stab_chord=u(0.09, 0.12),
                     stab_sweep=u(35, 50), fin_h=u(0.11, 0.15), fin_chord=u(0.14, 0.2), fin_sweep=u(35, 50),
                     engines=0.0)
        elif name == "bizjet":
            p = dict(radius=u(0.045, 0.056), nose_len=u(0.12, 0.17), nose_point=u(1.2, 1.5), tail_len=u(0.3, 0.38),
                     tail_end=u(0.15, 0.25), tail_up=u(0.6, 0.9), span=u(0.36, 0.46), chord=u(0.15, 0.2),
                     taper=u(0.3, 0.45), sweep=u(18, 30), dihedral=u(2, 5), wing_z=u(-0.7, -0.5), wing_y=u(0.43, 0.5),
                     thick=u(0.09, 0.12), stab_span=u(0.12, 0.16), stab_chord=u(0.07, 0.09), stab_sweep=u(25, 35),
                     t_tail=1.0, fin_h=u(0.13, 0.17), fin_chord=u(0.12, 0.16), fin_sweep=u(35, 50), engines=2.0,
                     engine_mount=1.0, engine_r=u(0.024, 0.03), engine_len=u(0.11, 0.14))
        elif name == "light":
            p = dict(radius=u(0.058, 0.075), width=u(0.9, 1.0), nose_len=u(0.1, 0.14), nose_point=u(1.3, 1.7),
                     tail_len=u(0.38, 0.46), tail_end=u(0.12, 0.2), tail_up=u(0.7, 1.0), span=u(0.5, 0.66),
                     chord=u(0.13, 0.17), taper=u(0.6, 1.0), sweep=u(-2, 5), dihedral=u(2, 7),
                     wing_z=float(rng.choice([-0.75, 0.9])), wing_y=u(0.25, 0.32), thick=u(0.11, 0.14),
                     stab_span=u(0.15, 0.2), stab_chord=u(0.07, 0.1), stab_sweep=u(0, 12), fin_h=u(0.12, 0.17),
                     fin_chord=u(0.1, 0.15), fin_sweep=u(15, 40), engines=0.0, prop=1.0)
        elif name == "turboprop":
            p = dict(radius=u(0.052, 0.064), nose_len=u(0.08, 0.12), nose_point=u(1.0, 1.3), tail_len=u(0.3, 0.38),
                     tail_end=u(0.15, 0.25), tail_up=u(0.7, 1.0), span=u(0.5, 0.62), chord=u(0.13, 0.17),
                     taper=u(0.5, 0.7), sweep=u(0, 5), dihedral=u(0, 3), wing_z=u(0.85, 1.0), wing_y=u(0.34, 0.4),
                     thick=u(0.11, 0.14), stab_span=u(0.15, 0.2), stab_chord=u(0.08, 0.11), stab_sweep=u(5, 20),
                     t_tail=float(rng.random() < 0.35), fin_h=u(0.15, 0.2), fin_chord=u(0.14, 0.18),
                     fin_sweep=u(25, 40), engines=2.0, engine_mount=2.0, engine_r=u(0.026, 0.032),
                     engine_len=u(0.16, 0.2))
        elif name == "glider":
            p = dict(radius=u(0.04, 0.05), width=u(0.85, 0.95), nose_len=u(0.12, 0.16), nose_point=u(1.0, 1.3),
                     tail_len=u(0.2, 0.25), tail_end=u(0.3, 0.45), tail_up=u(0.5, 0.8), boom=u(0.35, 0.45),
                     span=u(0.8, 1.0), chord=u(0.08, 0.11), taper=u(0.35, 0.5), sweep=u(-1, 3), dihedral=u(2, 5),
                     wing_z=u(0.6, 0.85), wing_y=u(0.24, 0.3), thick=u(0.12, 0.15), stab_span=u(0.11, 0.14),
                     stab_chord=u(0.05, 0.07), stab_sweep=u(0, 10), t_tail=1.0, fin_h=u(0.12, 0.15),
                     fin_chord=u(0.09, 0.12), fin_sweep=u(15, 30), engines=0.0)
        else:   # biplane
            p = dict(radius=u(0.065, 0.08), width=u(0.9, 1.0), nose_len=u(0.08, 0.11), nose_point=u(1.0, 1.3),
                     tail_len=u(0.4, 0.48), tail_end=u(0.12, 0.2), tail_up=u(0.6, 0.9), span=u(0.36, 0.46),
                     chord=u(0.14, 0.17), taper=u(0.9, 1.0), sweep=u(0, 6), dihedral=u(0, 3), wing_z=u(-0.8, -0.6),
                     wing_y=u(0.2, 0.26), thick=u(0.09, 0.12), stab_span=u(0.13, 0.17), stab_chord=u(0.07, 0.1),
                     stab_sweep=u(0, 10), fin_h=u(0.11, 0.14), fin_chord=u(0.1, 0.13), fin_sweep=u(10, 30),
                     engines=0.0, prop=1.0, biplane=1.0, gear=1.0)
        return AeroShape(**{**common, **p})


def _fuselage_profile(sh: AeroShape, t: np.ndarray):
    """Radius, centre height and width factor along the fuselage at length fractions ``t``."""
    R = sh.radius
    r = np.full_like(t, R)
    u = np.clip(t / sh.nose_len, 0.0, 1.0)
    nose = t < sh.nose_len
    r[nose] = R * (1.0 - (1.0 - u[nose]) ** 2) ** (0.5 * sh.nose_point)
    if sh.boom < 1.0:   # glider: the pod narrows to a boom behind the wing
        b0 = sh.wing_y + sh.chord
        w = np.clip((t - b0) / 0.15, 0.0, 1.0)
        r = r * (1.0 - (1.0 - sh.boom) * (w * w * (3 - 2 * w)))
    t0 = 1.0 - sh.tail_len
    v = np.clip((t - t0) / sh.tail_len, 0.0, 1.0)
    rt = r * (1.0 - (1.0 - sh.tail_end) * v ** 1.3)
    cz = (r - rt) * sh.tail_up - (R - r) * sh.nose_drop * nose
    return rt, cz


def _wing(pid, sh: AeroShape, x_root, y_le, z_root, semi, chord, taper, sweep, dihedral, thick) -> L.Loft:
    """A left wing-like surface from ``x_root`` to the tip at ``semi`` (design frame)."""
    x = x_root + _WING_S * (semi - x_root)
    c = chord * (1.0 - (1.0 - taper) * _WING_S)
    le = y_le + (x - x_root) * np.tan(np.deg2rad(sweep))
    z = z_root + (x - x_root) * np.tan(np.deg2rad(dihedral))
    centres = np.stack([x, le + c / 2, z], 1)
    th = np.maximum(0.5 * thick * c, 0.005)     # at least 1% of the length thick: thin, but not lost in the mask
    e1 = Y_[None] * (c / 2)[:, None]
    e2 = Z_[None] * th[:, None]
    start = centres[0] - X_ * 0.01
    end = centres[-1] + X_ * 0.6 * th[-1]
    return L.Loft(pid, centres, e1, e2, start, end, power=0.9, tags=_WING_S, around=AROUND)


def _tube_y(pid, y0, y1, x, z, radii, tags=None) -> L.Loft:
    """A tube along +Y from ``y0`` to ``y1`` at ``(x, z)`` with ring radii ``radii``."""
    n = len(radii)
    y = np.linspace(y0, y1, n)
    centres = np.stack([np.full(n, x), y, np.full(n, z)], 1)
    r = np.asarray(radii, dtype=np.float64)[:, None]
    return L.Loft(pid, centres, Z_[None] * r, X_[None] * r, centres[0] - Y_ * 0.002, centres[-1] + Y_ * 0.002,
                  tags=np.linspace(0, 1, n) if tags is None else tags, around=AROUND)


def _strut(pid, p0, p1, w, tag=1.0) -> L.Loft:
    """A thin vertical-ish strut from ``p0`` up to ``p1`` (``p1`` higher; ``e2`` along X, so a
    strut on x = 0 is symmetric)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    s = np.linspace(0, 1, 3)[:, None]
    centres = p0 + s * (p1 - p0)
    return L.Loft(pid, centres, -Y_[None] * w, X_[None] * w, p0 - Z_ * 0.003, p1 + Z_ * 0.003, tags=np.full(3, tag),
                  start_tag=tag, end_tag=tag, around=8)


def _wheel(pid, centre, r, w, symmetric=False) -> L.Loft:
    """A wheel along +X around ``centre``; ``symmetric`` centres it on x = 0 exactly."""
    centre = np.asarray(centre, float)
    if symmetric:
        xs = np.array([-w, -0.6 * w, 0.6 * w, w])
    else:
        xs = centre[0] + np.array([-w, -0.6 * w, 0.6 * w, w])
    rr = np.array([0.7, 1.0, 1.0, 0.7]) * r
    centres = np.stack([xs, np.full(4, centre[1]), np.full(4, centre[2])], 1)
    return L.Loft(pid, centres, Y_[None] * rr[:, None], Z_[None] * rr[:, None],
                  np.array([xs[0], centre[1], centre[2]]), np.array([xs[-1], centre[1], centre[2]]),
                  tags=np.array([0.0, 0.0, 0.0, 0.0]), start_tag=1.0, end_tag=1.0, around=12)


def _design(sh: AeroShape):
    """Parts (left side and midline) and keypoints in the design frame."""
    Lf = sh.length
    R = sh.radius
    yn = -Lf / 2
    t = _FUS_T
    r, cz = _fuselage_profile(sh, t)
    y = yn + t * Lf
    fus = L.Loft(FUSELAGE, np.stack([np.zeros_like(t), y, cz], 1), Z_[None] * r[:, None],
                 X_[None] * (r * sh.width)[:, None], np.array([0.0, yn, cz[0]]), np.array([0.0, -yn, cz[-1]]),
                 power=1.0, tags=t, start_tag=0.0, end_tag=1.0, around=AROUND)

    def fus_at(tt):
        rr, cc = _fuselage_profile(sh, np.atleast_1d(float(tt)))
        return rr[0], cc[0]

    # wings
    tw = sh.wing_y + 0.5 * sh.chord / Lf
    rw, cw = fus_at(tw)
    wz = cw + sh.wing_z * rw
    wing_le = yn + sh.wing_y * Lf
    xr = 0.2 * rw * sh.width if abs(sh.wing_z) < 0.7 else 0.0   # a wing on top or below meets its mirror
    wing = _wing(LWING, sh, xr, wing_le, wz, sh.span, sh.chord, sh.taper, sh.sweep, sh.dihedral, sh.thick)

    # fin: a ring at the fuselage centre, then from the top of the fuselage to fin_h above it
    fin_le_root = -yn - sh.fin_chord * 1.08 * (1.0 if sh.tail_end < 0.4 else 0.9)
    tf = (fin_le_root - yn + sh.fin_chord) / Lf
    rf, cf = fus_at(min(tf, 0.995))
    ztop = cf + rf * 0.9
    h = np.concatenate([[-1.0], _FIN_H])
    zf = np.where(h < 0, cf, ztop + np.maximum(h, 0) * sh.fin_h)
    ftaper = 0.55 if sh.t_tail < 0.5 else 0.75
    fc = sh.fin_chord * (1.0 - (1.0 - ftaper) * np.maximum(h, 0))
    fle = fin_le_root + (zf - ztop) * np.tan(np.deg2rad(sh.fin_sweep))
    fcent = np.stack([np.zeros_like(zf), fle + fc / 2, zf], 1)
    fth = np.maximum(0.5 * 0.1 * fc, 0.003)
    fin = L.Loft(FIN, fcent, Y_[None] * (fc / 2)[:, None], -X_[None] * fth[:, None], fcent[0] - Z_ * 0.01,
                 fcent[-1] + Z_ * 0.6 * fth[-1], tags=np.concatenate([[0.0], _FIN_H]), around=AROUND)
    fin_top_le = fle[-1]

    # horizontal stabiliser
    if sh.t_tail > 0.5:
        sz = zf[-1] - 0.3 * fth[-1]
        s_le = fin_top_le + 0.1 * fc[-1]
        sxr = 0.0
    else:
        ts = 1.0 - (sh.stab_chord * 1.15) / Lf
        rs, cs = fus_at(ts)
        sz = cs + 0.15 * rs
        s_le = -yn - sh.stab_chord * 1.15
        sxr = 0.2 * rs
    stab = _wing(LSTAB, sh, sxr, s_le, sz, sh.stab_span, sh.stab_chord, 0.55, sh.stab_sweep, 3.0 * (sh.t_tail < 0.5),
                 0.1)

    centre = np.array([0.0, yn + 0.5 * Lf, 0.0])
    hidden = lambda p: L.hide(p, centre)  # noqa: E731

    # engines (two lofts of the left side: inner and outer)
    def wing_at(frac):
        x = xr + frac * (sh.span - xr)
        s = (x - xr) / (sh.span - xr)
        c = sh.chord * (1.0 - (1.0 - sh.taper) * s)
        le = wing_le + (x - xr) * np.tan(np.deg2rad(sh.sweep))
        z = wz + (x - xr) * np.tan(np.deg2rad(sh.dihedral))
        return x, le, c, z

    er, el = sh.engine_r, sh.engine_len
    nac = np.array([0.8, 1.0, 1.0, 0.97, 0.85, 0.55]) * er
    engines = []
    for j, frac in enumerate((0.34, 0.64)):
        show = sh.engines >= (2 if j == 0 else 4)
        if sh.engine_mount == 1.0:       # rear fuselage pods
            te = 1.0 - sh.tail_len * 0.75
            rr, cc = fus_at(te)
            ex, ey, ez = rr * sh.width + 0.85 * er, yn + te * Lf, cc + 0.35 * rr
            p = _tube_y(LENGINE, ey - el / 2, ey + el / 2, ex, ez, nac)
        elif sh.engine_mount == 2.0:     # turboprop nacelles on the wing
            x, le, c, z = wing_at(0.3)
            p = _tube_y(LENGINE, le - 0.45 * el, le - 0.45 * el + el, x, z - 0.2 * er,
                        np.array([0.45, 0.9, 1.0, 1.0, 0.8, 0.4]) * er)
        else:                            # under the wing
            x, le, c, z = wing_at(frac)
            ez = z - 0.5 * sh.thick * c - 0.85 * er
            p = _tube_y(LENGINE, le - 0.45 * el, le + 0.55 * el, x, ez, nac)
        engines.append(p if show else hidden(p))

    # biplane: upper wing with struts
    gap = 2.4 * R
    uz = cw + rw + gap * 0.55
    upper = _wing(LWING2, sh, 0.0, wing_le - 0.03, uz, sh.span * 1.04, sh.chord, 1.0, sh.sweep, 1.0, sh.thick)
    x, le, c, z = wing_at(0.62)
    strut = _strut(LWING2, [x, le + 0.45 * c, z], [x, le - 0.03 + 0.45 * c, uz], 0.006)
    cab = _strut(LWING2, [0.6 * rw, wing_le + 0.3 * sh.chord, cw + 0.8 * rw], [0.6 * rw, wing_le + 0.3 * sh.chord, uz],
                 0.005)
    bip = [upper, strut, cab] if sh.biplane > 0.5 else [hidden(upper), hidden(strut), hidden(cab)]

    # nose propeller: a vertical blade in front of the spinner
    P = 1.7 * R
    py = yn - 0.01
    zs = np.linspace(-P, P, 5) + cz[0]
    pc = np.stack([np.zeros(5), np.full(5, py), zs], 1)
    chord = np.array([0.5, 1.0, 0.8, 1.0, 0.5]) * 0.022
    prop = L.Loft(PROP, pc, Y_[None] * 0.004, -X_[None] * chord[:, None], pc[0] - Z_ * 0.004, pc[-1] + Z_ * 0.004,
                  tags=np.linspace(0, 1, 5), around=8)
    if sh.prop < 0.5:
        prop = hidden(prop)

    # landing gear: nose strut + wheel on the midline, a main strut + wheel per side
    gh = 1.3 * R
    tn = t[NOSE_RING]
    rn, cn = fus_at(tn)
    nose_bottom = np.array([0.0, yn + tn * Lf, cn - rn])
    zg = min(cn - rn, cw - rw) - gh            # ground
    wr = 0.35 * R
    nstrut = _strut(NOSEGEAR, [0.0, nose_bottom[1], zg + wr], nose_bottom + Z_ * 0.3 * rn, 0.005)
    nwheel = _wheel(NOSEGEAR, [0.0, nose_bottom[1], zg + wr], wr, 0.3 * wr, symmetric=True)
    gx = max(0.8 * rw * sh.width, 0.22 * sh.span) if sh.wing_z < 0 else 0.9 * rw * sh.width
    gy = wing_le + 0.6 * sh.chord
    top_z = wz + (gx - xr) * np.tan(np.deg2rad(sh.dihedral)) if sh.wing_z < 0 else cw - 0.3 * rw
    mstrut = _strut(LGEAR, [gx, gy, zg + 1.2 * wr], [gx, gy, top_z], 0.007)
    mwheel = _wheel(LGEAR, [gx, gy, zg + 1.2 * wr], 1.2 * wr, 0.35 * wr)
    gear = [nstrut, nwheel, mstrut, mwheel]
    if sh.gear < 0.5:
        gear = [hidden(p) for p in gear]

    parts = [fus, wing, stab, fin] + engines + bip + [prop] + gear
    asm = L.assemble(parts, MIRRORED)
    o = dict(zip(range(len(parts)), asm.offsets))
    nv = lambda i, p: asm.verts[o[i] + p]   # noqa: E731  (vertex p of part i, design frame)
    m = AROUND
    kp = {
        "left_wing": nv(1, len(wing.centres) * m + 1),
        "left_elevator": nv(2, len(stab.centres) * m + 1),
        "noselanding": nv(0, fus.ring_vertex(NOSE_RING, m // 2)),
        "tail": nv(0, len(fus.centres) * m + 1),
        "rudder_lower": nv(3, fin.ring_vertex(FIN_LOWER_RING, 0)),
        "rudder_upper": nv(3, fin.ring_vertex(FIN_UPPER_RING, 0)),
    }
    mir = np.array([-1.0, 1.0, 1.0])
    kp["right_wing"] = kp["left_wing"] * mir
    kp["right_elevator"] = kp["left_elevator"] * mir
    for k in ("noselanding", "tail", "rudder_lower", "rudder_upper"):
        kp[k] = kp[k] * np.array([0.0, 1.0, 1.0])
    info = {"ground": zg, "centre": centre}
    return asm, np.array([kp[k] for k in KEYPOINTS]), info


@lru_cache(maxsize=1)
def canonical_transform() -> tuple[np.ndarray, np.ndarray, float]:
    """``(A, c, k)``: ``X_canonical = k * (A @ X_design) - c`` (see :func:`cmr_cli.synth.loft.frame_from_template`)."""
    from ..data.category import load_category

    _, kp, _ = _design(AeroShape.template())
    return L.frame_from_template(kp, load_category("aeroplane").axis_pairs("y"))


@lru_cache(maxsize=1)
def template_keypoints() -> np.ndarray:
    kp = build(AeroShape.template(), align=False).keypoints
    kp.setflags(write=False)
    return kp


def build(sh: AeroShape, align: bool = True) -> L.Instance:
    """The canonical mesh and keypoints of ``sh`` (turned about X to match the template's
    keypoints best when ``align``)."""
    asm, kp, _ = _design(sh)
    return L.finish(asm, kp, sh, canonical_transform(), template_keypoints() if align else None)


@lru_cache(maxsize=1)
def template() -> L.Instance:
    return build(AeroShape.template())


# ------------------------------------------------------------------ paint

_PAINT = {"white": (0.93, 0.93, 0.92), "light_gray": (0.78, 0.79, 0.8), "gray": (0.55, 0.57, 0.6),
          "dark_gray": (0.32, 0.34, 0.37), "silver": (0.72, 0.74, 0.77), "navy": (0.12, 0.16, 0.36),
          "blue": (0.16, 0.34, 0.72), "sky": (0.45, 0.65, 0.88), "red": (0.75, 0.1, 0.1), "orange": (0.9, 0.45, 0.1),
          "yellow": (0.95, 0.78, 0.15), "green": (0.15, 0.42, 0.25), "olive": (0.38, 0.4, 0.24),
          "black": (0.08, 0.08, 0.09), "teal": (0.1, 0.5, 0.52), "purple": (0.4, 0.2, 0.55)}
_BODY = {"white": 8, "light_gray": 2, "silver": 1.5, "gray": 1, "blue": 0.8, "red": 0.6, "yellow": 0.4,
         "navy": 0.4, "green": 0.3, "orange": 0.3}
_ACCENT = {"blue": 3, "navy": 2, "red": 3, "orange": 1.2, "yellow": 1, "green": 1, "teal": 1, "purple": 0.8,
           "sky": 1, "black": 0.8, "gray": 0.6}
_MILITARY = {"gray": 3, "light_gray": 2, "dark_gray": 2, "olive": 1, "navy": 0.5}


@dataclass
class Livery:
    body: np.ndarray
    belly: np.ndarray
    stripe: np.ndarray
    tail: np.ndarray
    wing: np.ndarray
    engine: np.ndarray
    glass: np.ndarray
    camo: np.ndarray
    has_belly: bool
    has_stripe: bool
    has_windows: bool
    has_camo: bool
    tail_logo: bool
    stripe_z: float
    window_pitch: float
    noise_freq: np.ndarray
    noise_phase: np.ndarray

    @staticmethod
    def sample(rng: np.random.Generator, sh: AeroShape) -> "Livery":
        from .appearance import _jitter, _pick

        col = lambda table, **kw: _jitter(rng, _PAINT[_pick(rng, table)], **kw)  # noqa: E731
        kind = sh.kind_name
        military = kind == "fighter" or (kind in ("light", "turboprop") and rng.random() < 0.1)
        if military:
            body = col(_MILITARY, dv=0.08)
        elif kind == "glider":
            body = col({"white": 10, "light_gray": 1}, dv=0.03)
        elif kind == "biplane":
            body = col({"red": 2, "yellow": 2, "blue": 1, "white": 1, "silver": 1, "orange": 1, "green": 0.5})
        else:
            body = col(_BODY, dv=0.06)
        accent = col(_ACCENT)
        r = rng.random()
        tail = accent if r < 0.55 else body if r < 0.8 else col(_ACCENT)
        wing = (_jitter(rng, _PAINT["light_gray"], dv=0.08) if (kind == "airliner" and rng.random() < 0.6)
                else body * rng.uniform(0.92, 1.0))
        engine = body if rng.random() < 0.5 else (accent if rng.random() < 0.4 else _jitter(rng, _PAINT["silver"]))
        return Livery(
            body=body, belly=col({"light_gray": 2, "gray": 1, "white": 1, "navy": 0.5, "blue": 0.5}),
            stripe=accent, tail=tail, wing=wing, engine=engine,
            glass=_jitter(rng, (0.1, 0.13, 0.18), dv=0.2), camo=body * rng.uniform(0.7, 0.85),
            has_belly=(not military) and rng.random() < 0.35, has_stripe=(not military) and rng.random() < 0.55,
            has_windows=kind in ("airliner", "bizjet", "turboprop"), has_camo=military and rng.random() < 0.5,
            tail_logo=(not military) and rng.random() < 0.4, stripe_z=float(rng.uniform(-0.25, 0.1)),
            window_pitch=float(rng.uniform(0.018, 0.026)), noise_freq=rng.normal(0, 5.0, (3, 3)),
            noise_phase=rng.uniform(0, 2 * np.pi, 3))


def albedo(pal: Livery, inst: L.Instance, part: np.ndarray, local: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """RGB albedo ``(N, 3)`` of surface points (``local``: interpolated paint coordinates
    ``(tag, f(cos), f(sin))`` of :class:`~cmr_cli.synth.loft.Loft`; ``pts`` canonical)."""
    n = len(part)
    out = np.zeros((n, 3))
    tag, fc, fs = local[:, 0], local[:, 1], local[:, 2]
    sym = np.stack([np.abs(pts[:, 0]), pts[:, 1], pts[:, 2]], 1)
    noise = np.sin(sym @ pal.noise_freq.T + pal.noise_phase).sum(1) / 3.0

    m = part == FUSELAGE
    if m.any():
        c = np.broadcast_to(pal.body, (m.sum(), 3)).copy()
        t, v, s = tag[m], fc[m], fs[m]
        if pal.has_camo:
            c = np.where((noise[m] > 0.15)[:, None], pal.camo, c)
        if pal.has_belly:
            c = np.where((v < -0.3)[:, None], pal.belly, c)
        if pal.has_stripe:
            band = (np.abs(v - pal.stripe_z) < 0.07) & (t > 0.06) & (t < 0.97)
            c = np.where(band[:, None], pal.stripe, c)
        if inst.shape.kind_name == "fighter":
            canopy = (t > 0.16) & (t < 0.34) & (v > 0.45)
        else:
            canopy = (t > 0.03) & (t < 0.075) & (v > 0.1) & (v < 0.62) & (np.abs(s) < 0.85)
        c = np.where(canopy[:, None], pal.glass, c)
        if pal.has_windows:
            win = (np.abs(v - 0.28) < 0.07) & (t > 0.12) & (t < 0.78) & \
                  (np.sin(2 * np.pi * pts[m, 1] / (pal.window_pitch * inst.design_scale)) > 0.1)
            c = np.where(win[:, None], pal.glass * 1.3, c)
        if inst.shape.prop > 0.5:   # spinner
            c = np.where((t < 0.02)[:, None], pal.stripe, c)
        out[m] = c
    m = np.isin(part, (LWING, RWING, LSTAB, RSTAB))
    if m.any():
        c = np.broadcast_to(pal.wing, (m.sum(), 3)).copy()
        if pal.has_camo:
            c = np.where((noise[m] > 0.15)[:, None], pal.camo, c)
        tip = (tag[m] > 0.93) & np.isin(part[m], (LWING, RWING))
        out[m] = np.where(tip[:, None], pal.tail, c)
    m = np.isin(part, (LWING2, RWING2))
    if m.any():
        out[m] = pal.body * 0.95
    m = part == FIN
    if m.any():
        c = np.broadcast_to(pal.tail, (m.sum(), 3)).copy()
        if pal.tail_logo:
            logo = (np.abs(tag[m] - 0.5) < 0.18) & (np.abs(fc[m] - 0.1) < 0.3)
            c = np.where(logo[:, None], pal.body, c)
        if pal.has_camo:
            c = np.where((noise[m] > 0.15)[:, None], pal.camo, c)
        out[m] = c
    m = np.isin(part, (LENGINE, RENGINE))
    if m.any():
        out[m] = np.where((tag[m] < 0.08)[:, None], np.array([0.12, 0.12, 0.13]), pal.engine)
    m = part == PROP
    if m.any():
        tipc = (tag[m] < 0.12) | (tag[m] > 0.88)
        out[m] = np.where(tipc[:, None], np.array([0.9, 0.75, 0.1]), np.array([0.1, 0.1, 0.1]))
    m = np.isin(part, (NOSEGEAR, LGEAR, RGEAR))
    if m.any():
        out[m] = np.where((tag[m] > 0.5)[:, None], np.array([0.6, 0.6, 0.62]), np.array([0.07, 0.07, 0.07]))
    out *= (1.0 + 0.05 * noise)[:, None]
    return np.clip(out, 0, 1)
