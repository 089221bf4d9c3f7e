"""Procedural cars: shape, mesh (lofted parts), the 12 PASCAL3D+ keypoints, paint.

Kinds (weights :data:`KIND_P`): sedans (three boxes: bonnet, cabin, boot), hatchbacks
(the cabin runs to a sloped tail), SUVs (tall, boxy, big wheels, high off the ground),
vans (tall, short bonnet, the cabin over the whole length), pickups (a short cab and an
open bed) and sports cars (low and wide, long bonnet, small cabin). Within a kind the
length, width, heights, bonnet and boot lengths, windscreen and rear-window slopes, roof
taper, wheel base, wheel size and width and ground clearance vary; paint, glass, rims,
lights and trim are drawn per car.

Parts: a lower body (a boxy lofted tube from the front bumper to the rear), a cabin (a
second tube on it, from the windscreen base to the rear-window base, narrower at the roof)
and four wheels (tubes along X, a little proud of the body sides), all closed and
concatenated; every car has the same topology and is exactly symmetric about x = 0.

Design frame: X from the car's right to its left, Y from the front towards the back, Z up,
the ground at z = 0, the car from y = -L/2 to L/2 (L about 1).

Keypoints (the spec's order): ``*_back_trunk`` the rear corners at the top of the boot lid
(for cars without a boot: at the top of the tailgate's lower body), ``*_back_wheel`` and
``*_front_wheel`` the centres of the wheels' outer faces, ``*_front_light`` the headlamps'
outer corners, ``upper_*_rearwindow`` and ``upper_*_windshield`` the roof's rear and front
corners. Canonical frame (the spec's axes): +X right -> left wheels, +Y front -> back
wheels (exactly, for the template), +Z up; the template's keypoints are centred with
largest pairwise distance 2, and each car is turned about X to fit them best (``posture``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import ClassVar

import numpy as np

from . import loft as L

KEYPOINTS = ("left_back_trunk", "left_back_wheel", "left_front_light", "left_front_wheel", "right_back_trunk",
             "right_back_wheel", "right_front_light", "right_front_wheel", "upper_left_rearwindow",
             "upper_left_windshield", "upper_right_rearwindow", "upper_right_windshield")
PARTS = ("body", "cabin", "lwheel", "rwheel")
BODY, CABIN, LWHEEL, RWHEEL = range(len(PARTS))
MIRRORED = {LWHEEL: RWHEEL}
KINDS = ("sedan", "hatchback", "suv", "van", "pickup", "sports")
KIND_P = (0.3, 0.22, 0.18, 0.1, 0.08, 0.12)
X_, Y_, Z_ = np.eye(3)
AROUND = 20
_BODY_T = np.concatenate([[0.0, 0.006, 0.018, 0.035, 0.06], np.linspace(0.09, 0.91, 19), [0.94, 0.965, 0.982, 0.994, 1.0]])
_CAB_N = 16


@dataclass(frozen=True)
class CarShape(L.ShapeParams):
    """Shape parameters (design units: length about 1, heights above the ground)."""

    kind: float = 0.0
    length: float = 1.0
    half_width: float = 0.205
    clearance: float = 0.045
    nose_z: float = 0.17          # bonnet height at the front
    belt_z: float = 0.235         # waist (bottom of the side windows)
    deck_z: float = 0.24          # top of the boot / tailgate's lower body at the rear
    roof_z: float = 0.37
    ws: float = 0.36              # windscreen base, fraction of the length from the front
    ws_run: float = 0.14          # windscreen's length along the car (fraction)
    rw_run: float = 0.12          # rear window's length (fraction)
    rw_base: float = 0.82         # rear-window base (fraction)
    roof_taper: float = 0.18      # how much narrower the roof is than the waist
    box: float = 0.35             # cross-section exponent (small: boxy)
    front_axle: float = 0.18      # fractions of the length
    rear_axle: float = 0.8
    wheel_r: float = 0.085
    wheel_w: float = 0.055
    bed: float = 0.0              # pickup's open bed

    KIND_NAMES: ClassVar[tuple[str, ...]] = KINDS

    @staticmethod
    def sample(rng: np.random.Generator) -> "CarShape":
        u = rng.uniform
        k = int(rng.choice(len(KINDS), p=np.array(KIND_P) / sum(KIND_P)))
        name = KINDS[k]
        c = dict(kind=float(k), length=u(0.94, 1.06), roof_taper=u(0.1, 0.25), box=u(0.28, 0.45))
        if name == "sedan":
            p = dict(half_width=u(0.19, 0.215), clearance=u(0.035, 0.05), nose_z=u(0.15, 0.18), belt_z=u(0.22, 0.25),
                     deck_z=u(0.22, 0.26), roof_z=u(0.35, 0.39), ws=u(0.32, 0.38), ws_run=u(0.12, 0.16),
                     rw_run=u(0.1, 0.15), rw_base=u(0.78, 0.84), front_axle=u(0.16, 0.2), rear_axle=u(0.78, 0.82),
                     wheel_r=u(0.075, 0.09), wheel_w=u(0.05, 0.06))
        elif name == "hatchback":
            p = dict(half_width=u(0.2, 0.225), clearance=u(0.04, 0.055), nose_z=u(0.17, 0.2), belt_z=u(0.25, 0.28),
                     deck_z=u(0.25, 0.28), roof_z=u(0.39, 0.43), ws=u(0.27, 0.32), ws_run=u(0.13, 0.17),
                     rw_run=u(0.06, 0.12), rw_base=u(0.965, 0.985), front_axle=u(0.15, 0.18),
                     rear_axle=u(0.81, 0.85), wheel_r=u(0.08, 0.095), wheel_w=u(0.055, 0.065))
        elif name == "suv":
            p = dict(half_width=u(0.2, 0.225), clearance=u(0.07, 0.095), nose_z=u(0.23, 0.27), belt_z=u(0.3, 0.34),
                     deck_z=u(0.3, 0.34), roof_z=u(0.46, 0.51), ws=u(0.28, 0.32), ws_run=u(0.1, 0.13),
                     rw_run=u(0.02, 0.05), rw_base=u(0.975, 0.99), front_axle=u(0.16, 0.19),
                     rear_axle=u(0.8, 0.84), wheel_r=u(0.1, 0.12), wheel_w=u(0.065, 0.075), box=u(0.25, 0.33))
        elif name == "van":
            p = dict(half_width=u(0.2, 0.22), clearance=u(0.05, 0.07), nose_z=u(0.22, 0.26), belt_z=u(0.28, 0.32),
                     deck_z=u(0.3, 0.34), roof_z=u(0.5, 0.56), ws=u(0.1, 0.15), ws_run=u(0.08, 0.12),
                     rw_run=u(0.01, 0.03), rw_base=u(0.985, 0.995), front_axle=u(0.14, 0.17),
                     rear_axle=u(0.8, 0.84), wheel_r=u(0.075, 0.09), wheel_w=u(0.055, 0.065), box=u(0.22, 0.3))
        elif name == "pickup":
            p = dict(half_width=u(0.205, 0.225), clearance=u(0.07, 0.09), nose_z=u(0.24, 0.27), belt_z=u(0.29, 0.32),
                     deck_z=u(0.29, 0.32), roof_z=u(0.44, 0.48), ws=u(0.28, 0.32), ws_run=u(0.09, 0.12),
                     rw_run=u(0.015, 0.03), rw_base=u(0.56, 0.62), front_axle=u(0.15, 0.18),
                     rear_axle=u(0.78, 0.82), wheel_r=u(0.095, 0.11), wheel_w=u(0.06, 0.07), bed=1.0,
                     box=u(0.25, 0.33))
        else:   # sports
            p = dict(half_width=u(0.215, 0.235), clearance=u(0.025, 0.035), nose_z=u(0.11, 0.14),
                     belt_z=u(0.18, 0.21), deck_z=u(0.19, 0.22), roof_z=u(0.28, 0.32), ws=u(0.38, 0.45),
                     ws_run=u(0.15, 0.2), rw_run=u(0.15, 0.22), rw_base=u(0.82, 0.9), front_axle=u(0.17, 0.2),
                     rear_axle=u(0.8, 0.84), wheel_r=u(0.08, 0.095), wheel_w=u(0.06, 0.07), roof_taper=u(0.2, 0.3))
        return CarShape(**{**c, **p})


def _smooth(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _body_profile(sh: CarShape, t: np.ndarray):
    """Top height, bottom height and half-width of the lower body along ``t`` (0 front .. 1 rear)."""
    hood_end = sh.ws
    top = np.where(t < hood_end, sh.nose_z + (sh.belt_z - sh.nose_z) * _smooth(t / hood_end) ** 0.7, sh.belt_z)
    rear = t > sh.rw_base
    top = np.where(rear, sh.belt_z + (sh.deck_z - sh.belt_z) * _smooth((t - sh.rw_base) / max(1 - sh.rw_base, 1e-3)),
                   top)
    # rounded bumpers: lower and narrower at the very ends
    end = np.minimum(t, 1 - t)
    k = _smooth(end / 0.06)
    top = top - (1 - k) * 0.03
    bot = sh.clearance + (1 - k) * 0.02
    hw = sh.half_width * (0.86 + 0.14 * k ** 0.5)
    return top, bot, hw


def _cabin_profile(sh: CarShape, s: np.ndarray):
    """Roof height along the cabin at fractions ``s`` of the car length (windscreen base .. rear-window base)."""
    a, b = sh.ws, sh.ws + sh.ws_run
    c, d = sh.rw_base - sh.rw_run, sh.rw_base
    up = _smooth((s - a) / (b - a)) ** 0.6
    down = 1 - _smooth((s - c) / (d - c)) ** 1.4
    crown = 0.012 * np.sin(np.pi * np.clip((s - b) / max(c - b, 1e-3), 0, 1))
    base = sh.belt_z - 0.015
    return base + (sh.roof_z + crown - base) * np.minimum(up, down)


def _wheel(sh: CarShape, y: float, hw: float) -> L.Loft:
    r, w = sh.wheel_r, sh.wheel_w
    xo = hw + 0.006
    xs = xo + np.array([-w, -w + 0.012, -0.012, 0.0, 0.0, -0.006])
    rr = r * np.array([0.9, 1.0, 1.0, 0.88, 0.62, 0.55])
    tags = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
    cz = r
    centres = np.stack([xs, np.full(6, y), np.full(6, cz)], 1)
    return L.Loft(LWHEEL, centres, Y_[None] * rr[:, None], Z_[None] * rr[:, None], np.array([xs[0], y, cz]),
                  np.array([xo - 0.004, y, cz]), tags=tags, start_tag=0.0, end_tag=1.0, around=AROUND)


def _design(sh: CarShape):
    Lc = sh.length
    y0 = -Lc / 2
    t = _BODY_T
    top, bot, hw = _body_profile(sh, t)
    cz, b = (top + bot) / 2, (top - bot) / 2
    yb = y0 + t * Lc
    centres = np.stack([np.zeros_like(t), yb, cz], 1)
    body = L.Loft(BODY, centres, Z_[None] * b[:, None], X_[None] * hw[:, None],
                  np.array([0.0, y0 - 0.004, cz[0]]), np.array([0.0, -y0 + 0.004, cz[-1]]), power=sh.box, tags=t,
                  start_tag=0.0, end_tag=1.0, around=AROUND)
    s = np.linspace(sh.ws, sh.rw_base, _CAB_N)
    ztop = _cabin_profile(sh, s)
    base = sh.belt_z - 0.03
    ztop = np.maximum(ztop, base + 0.006)
    ccz, cb = (ztop + base) / 2, (ztop - base) / 2
    _, _, chw = _body_profile(sh, s)
    chw = chw * 0.97
    cc = np.stack([np.zeros_like(s), y0 + s * Lc, ccz], 1)
    cabin = L.Loft(CABIN, cc, Z_[None] * cb[:, None], X_[None] * chw[:, None], cc[0] - Y_ * 0.003,
                   cc[-1] + Y_ * 0.003, power=0.45, tags=s, start_tag=s[0], end_tag=s[-1], around=AROUND,
                   taper=sh.roof_taper)
    _, _, hwf = _body_profile(sh, np.array([sh.front_axle]))
    _, _, hwr = _body_profile(sh, np.array([sh.rear_axle]))
    wf = _wheel(sh, y0 + sh.front_axle * Lc, hwf[0])
    wr = _wheel(sh, y0 + sh.rear_axle * Lc, hwr[0])
    parts = [body, cabin, wf, wr]
    asm = L.assemble(parts, MIRRORED)
    o = asm.offsets
    m = AROUND
    kp = {"left_front_wheel": asm.verts[o[2] + len(wf.centres) * m + 1],
          "left_back_wheel": asm.verts[o[3] + len(wr.centres) * m + 1]}
    # the others are snapped onto the surface by rays
    hw0 = sh.half_width
    light_z = sh.nose_z - 0.035
    roof_hw = lambda tt: (np.interp(tt, s, chw) * (1 - sh.roof_taper) * 0.8)  # noqa: E731
    rf = sh.ws + sh.ws_run + 0.012
    rb = sh.rw_base - sh.rw_run - 0.012
    anchors = np.array([
        [0.72 * hw0, y0 + Lc, sh.deck_z - 0.02],                    # back trunk: from behind
        [0.72 * hw0, y0, light_z],                                  # front light: from the front
        [roof_hw(rf), y0 + rf * Lc, sh.roof_z],                      # windscreen top: from above
        [roof_hw(rb), y0 + rb * Lc, sh.roof_z],                      # rear window top: from above
    ])
    dirs = np.array([[0.0, 1.0, 0.2], [0.0, -1.0, 0.0], [0.0, -0.25, 1.0], [0.0, 0.25, 1.0]])
    hit = L.snap(asm.verts, asm.faces, anchors, dirs)
    kp["left_back_trunk"], kp["left_front_light"], kp["upper_left_windshield"], kp["upper_left_rearwindow"] = hit
    mir = np.array([-1.0, 1.0, 1.0])
    for k in list(kp):
        kp[k.replace("left", "right")] = kp[k] * mir
    info = {"footprint": np.array([[hw0 + 0.01, y0 + 0.02, 0.0], [-hw0 - 0.01, y0 + 0.02, 0.0],
                                   [-hw0 - 0.01, -y0 - 0.02, 0.0], [hw0 + 0.01, -y0 - 0.02, 0.0]])}
    return asm, np.array([kp[k] for k in KEYPOINTS]), info


@lru_cache(maxsize=1)
def canonical_transform() -> tuple[np.ndarray, np.ndarray, float]:
    """``(A, c, k)``: ``X_canonical = k * (A @ X_design) - c`` (see :func:`cmr_cli.synth.loft.frame_from_template`)."""
    from ..data.category import load_category

    _, kp, _ = _design(CarShape.template())
    return L.frame_from_template(kp, load_category("car").axis_pairs("y"))


@lru_cache(maxsize=1)
def template_keypoints() -> np.ndarray:
    kp = build(CarShape.template(), align=False).keypoints
    kp.setflags(write=False)
    return kp


def build(sh: CarShape, align: bool = True) -> L.Instance:
    asm, kp, _ = _design(sh)
    return L.finish(asm, kp, sh, canonical_transform(), template_keypoints() if align else None)


@lru_cache(maxsize=1)
def template() -> L.Instance:
    return build(CarShape.template())


def footprint(sh: CarShape) -> np.ndarray:
    """``(4, 3)`` corners of the car's footprint on the ground, design frame."""
    return _design(sh)[2]["footprint"]


# ------------------------------------------------------------------ paint

_PAINT = {"white": (0.92, 0.92, 0.9), "black": (0.06, 0.06, 0.07), "silver": (0.7, 0.71, 0.73),
          "gray": (0.45, 0.46, 0.48), "red": (0.72, 0.08, 0.08), "blue": (0.12, 0.28, 0.65),
          "navy": (0.08, 0.12, 0.3), "green": (0.12, 0.38, 0.2), "yellow": (0.95, 0.78, 0.12),
          "orange": (0.92, 0.42, 0.08), "beige": (0.78, 0.7, 0.55), "brown": (0.4, 0.25, 0.15),
          "sky": (0.45, 0.65, 0.85), "maroon": (0.42, 0.06, 0.1)}
_PAINT_P = {"white": 4, "black": 3, "silver": 3, "gray": 2.5, "red": 2, "blue": 1.5, "navy": 1, "green": 0.7,
            "yellow": 0.5, "orange": 0.4, "beige": 0.6, "brown": 0.4, "sky": 0.5, "maroon": 0.6}


@dataclass
class CarPaint:
    paint: np.ndarray
    glass: np.ndarray
    trim: np.ndarray
    rim: np.ndarray
    tire: np.ndarray
    light: np.ndarray
    tail_light: np.ndarray
    spokes: int
    dark_bumpers: bool
    b_pillar: float
    noise_freq: np.ndarray
    noise_phase: np.ndarray

    @staticmethod
    def sample(rng: np.random.Generator, sh: CarShape) -> "CarPaint":
        from .appearance import _jitter, _pick

        paint = _jitter(rng, _PAINT[_pick(rng, _PAINT_P)], dh=0.02, ds=0.1, dv=0.1)
        return CarPaint(
            paint=paint, glass=_jitter(rng, (0.1, 0.13, 0.17), dv=0.3), trim=_jitter(rng, (0.1, 0.1, 0.11), dv=0.3),
            rim=_jitter(rng, _PAINT[_pick(rng, {"silver": 4, "gray": 2, "black": 1, "white": 0.5})], dv=0.1),
            tire=np.array([0.05, 0.05, 0.055]), light=_jitter(rng, (0.9, 0.9, 0.85), dv=0.05),
            tail_light=_jitter(rng, (0.7, 0.08, 0.06), dv=0.15), spokes=int(rng.integers(4, 9)),
            dark_bumpers=bool(rng.random() < (0.7 if sh.kind_name in ("suv", "pickup", "van") else 0.3)),
            b_pillar=float(rng.uniform(0.45, 0.6)), noise_freq=rng.normal(0, 3.0, (3, 3)),
            noise_phase=rng.uniform(0, 2 * np.pi, 3))


def albedo(pal: CarPaint, inst: L.Instance, part: np.ndarray, local: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """RGB albedo ``(N, 3)`` of surface points (``local``: interpolated ``(tag, f(cos), f(sin))``;
    for the body and cabin ``tag`` is the position along the car, 0 front .. 1 rear)."""
    sh: CarShape = inst.shape
    n = len(part)
    out = np.zeros((n, 3))
    tag, fc, fs = local[:, 0], local[:, 1], local[:, 2]
    sym = np.stack([np.abs(pts[:, 0]), pts[:, 1], pts[:, 2]], 1)
    noise = np.sin(sym @ pal.noise_freq.T + pal.noise_phase).sum(1) / 3.0
    # design-frame heights and positions (the canonical frame is a similarity of it)
    A, c, k = canonical_transform()
    dz = (((pts @ inst.posture) + c) / k) @ A        # back to the design frame
    m = part == BODY
    if m.any():
        t, v, s = tag[m], fc[m], fs[m]
        p = dz[m]
        col = np.broadcast_to(pal.paint, (m.sum(), 3)).copy()
        lower = p[:, 2] < sh.clearance + 0.035
        ends = (t < 0.05) | (t > 0.95)
        if pal.dark_bumpers:
            col = np.where((lower | (ends & (v < 0.1)))[:, None], pal.trim, col)
        else:
            col = np.where(lower[:, None] & (np.abs(s) > 0.5)[:, None], col * 0.8, col)
        # wheel arches
        for ax in (sh.front_axle, sh.rear_axle):
            ya = -sh.length / 2 + ax * sh.length
            d = np.hypot(p[:, 1] - ya, p[:, 2] - sh.wheel_r)
            col = np.where(((d < 1.12 * sh.wheel_r) & (np.abs(s) > 0.8))[:, None], pal.trim * 0.5, col)
        front, rear = t < 0.012, t > 0.988
        lz = np.abs(p[:, 2] - (sh.nose_z - 0.035)) < 0.022
        ax_ = np.abs(p[:, 0]) / sh.half_width
        col = np.where((front & lz & (ax_ > 0.5) & (ax_ < 0.95))[:, None], pal.light, col)
        col = np.where((front & (ax_ < 0.42) & (p[:, 2] < sh.nose_z - 0.03) & (p[:, 2] > sh.clearance + 0.04))[:, None],
                       pal.trim, col)
        tz = np.abs(p[:, 2] - (sh.deck_z - 0.04)) < 0.02
        col = np.where((rear & tz & (ax_ > 0.55))[:, None], pal.tail_light, col)
        if sh.bed > 0.5:
            bed = (t > sh.rw_base + 0.01) & (t < 0.985) & (v > 0.8) & (np.abs(s) < 0.85)
            col = np.where(bed[:, None], pal.trim * 1.5, col)
        out[m] = col
    m = part == CABIN
    if m.any():
        t, v, s = tag[m], fc[m], fs[m]
        p = dz[m]
        col = np.broadcast_to(pal.paint, (m.sum(), 3)).copy()
        z_lo = sh.belt_z + 0.008
        z_hi = sh.roof_z - 0.022
        ws_end, rw_start = sh.ws + sh.ws_run, sh.rw_base - sh.rw_run
        side = (np.abs(s) > 0.55) & (p[:, 2] > z_lo) & (p[:, 2] < z_hi) & (t > ws_end + 0.012) & (t < rw_start - 0.012)
        bp = sh.ws + sh.ws_run + pal.b_pillar * (rw_start - ws_end)
        side &= np.abs(t - bp) > 0.012
        screen = (t < ws_end) & (p[:, 2] > z_lo) & (np.abs(s) < 0.8)
        rearw = (t > rw_start) & (p[:, 2] > z_lo) & (np.abs(s) < 0.8)
        glass = side | screen | rearw
        sky = np.clip((v + 1) / 2, 0, 1)[:, None]
        g = pal.glass * (0.8 + 0.6 * sky) + 0.05 * sky
        out[m] = np.where(glass[:, None], g, col)
    m = np.isin(part, (LWHEEL, RWHEEL))
    if m.any():
        ang = np.arctan2(fc[m], fs[m])
        spoke = np.cos(pal.spokes * ang) > -0.2
        rim = np.where(spoke[:, None], pal.rim, pal.rim * 0.35)
        out[m] = np.where((tag[m] > 0.6)[:, None], rim, pal.tire)
    out *= (1.0 + 0.04 * noise)[:, None]
    return np.clip(out, 0, 1)
