"""Procedural demo data: a human-like source face rig and a stylised character, made from nothing.

The ICT face data may not ship with ctjax, so ``ctjax demo`` builds its own. Everything here is
deterministic NumPy (float64) and takes well under a second.

The face is a front "mask" (an open surface) built from a parameter grid ``(u, v)`` in cm, ``u`` along
the face to the subject's left (+x), ``v`` up (+y). Three rows of the grid are *cut* over part of their
length: the lip line and the two eye lines. Each cut row holds two copies of its interior vertices, the
upper copy used by the quads above and the lower copy by the quads below, and an *opening field* (a
smooth, compactly supported displacement of the parameter plane) pulls them apart into a small gap at
the lips and an almond-shaped hole at each eye. The opened plane is mapped onto the skin by a smooth
injective surface map (a cylinder plus compact bumps: nose, brows, cheekbones, lips, chin, eye sockets).

Expressions are plausible mechanisms with smooth, compactly supported weights (so most of the face is
exactly still in each one, which gives Deformation Transfer its anchors):

- in the parameter plane, mapped back onto the skin (skin sliding over the skull): lids (the opening
  fields change: a blink slides the upper lid down to meet the lower one), brows, smile and frown (the
  mouth corner pulled along the cheek), nose sneer, the funnel's lip opening;
- in 3-D: the jaw (linear-blend rotation about a hinge axis behind the face), pucker and funnel (lips
  pushed forward and narrowed), cheek puff (pushed along the skin normal), cheek raise with the smile.

The *character* has the same topology. Its rest is the source rest under a smooth injective warp of
space (a snout pushed forward, big eyes, a wide mouth), and its *fine* (artist) shapes come from the
same mechanisms with its own parameters: its jaw hinges lower and further back and opens 1.4 times
as far, its smile pulls higher and wider, its lids close fully with the lower lid rising to meet the
upper one, its brows move further, and so on. Its expression ``k`` is therefore roughly "the source's
expression ``k`` transferred, then a consistent per-region change", which is what Character Transfer
learns from a few training pairs.

Conventions: +z forward (out of the face), +y up, +x the subject's left; positions in cm; triangles
counter-clockwise seen from the front (outside); inner eye corners about 3.6 cm apart on the source.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping

import numpy as np

from .._base.errors import InputError

__all__ = [
    "EXPRESSION_NAMES",
    "TRAIN_COMBINATIONS",
    "DemoScenario",
    "FaceRig",
    "make_character_rig",
    "make_demo_scenario",
    "make_source_rig",
]

#: The expressions every generated rig has, in this order (ARKit names; ``_L`` = subject's left, +x).
EXPRESSION_NAMES: tuple[str, ...] = (
    "browDown_L", "browDown_R", "browInnerUp", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff", "eyeBlink_L", "eyeBlink_R", "eyeWide_L", "eyeWide_R",
    "jawLeft", "jawOpen", "jawRight", "mouthFrown_L", "mouthFrown_R", "mouthFunnel",
    "mouthPucker", "mouthSmile_L", "mouthSmile_R", "noseSneer_L", "noseSneer_R",
)  # fmt: skip

#: The demo's four training examples, as the expressions (weight 1 each) that make them: jaw open,
#: smile (both sides), blink (both eyes), brows raised; the same four as the ICT benchmark scenario.
TRAIN_COMBINATIONS: tuple[tuple[str, ...], ...] = (
    ("jawOpen",),
    ("mouthSmile_L", "mouthSmile_R"),
    ("eyeBlink_L", "eyeBlink_R"),
    ("browInnerUp", "browOuterUp_L", "browOuterUp_R"),
)

_RESOLUTIONS = {"coarse": 0.5, "default": 0.25}


# ----------------------------------------------------------------------------------------------------
# Small smooth functions


def _bump(t):
    """C2 compact bump of a normalised distance ``t >= 0``: ``(1 - t²)³`` on [0, 1), 0 beyond."""
    t2 = np.minimum(t * t, 1.0)
    return (1.0 - t2) ** 3


def _smoothstep(t):
    """C2 step: 0 for ``t <= -1``, 1 for ``t >= 1``, smooth in between."""
    s = np.clip(0.5 * (t + 1.0), 0.0, 1.0)
    return s * s * s * (s * (6.0 * s - 15.0) + 10.0)


def _ebump(p, centre, radii):
    """Elliptic compact bump. p: (V,2); centre: (2,); radii: (2,) or (4,) = (u-, u+, v-, v+) radii."""
    d = p - np.asarray(centre, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    if r.shape == (2,):
        r = np.array([r[0], r[0], r[1], r[1]])
    du = d[:, 0] / np.where(d[:, 0] < 0.0, r[0], r[1])
    dv = d[:, 1] / np.where(d[:, 1] < 0.0, r[2], r[3])
    return _bump(np.sqrt(du * du + dv * dv))


def _pull(p, centre, direction_deg, amount, r_along, r_across):
    """Displacement (V,2) of the parameter plane: points near ``centre`` move by up to ``amount`` (cm)
    along ``direction_deg`` (from +u, counter-clockwise), with an elliptic compact falloff elongated
    along the pull (so the skin ahead of it bunches gently instead of folding)."""
    a = np.deg2rad(direction_deg)
    e = np.array([np.cos(a), np.sin(a)])
    n = np.array([-e[1], e[0]])
    d = p - np.asarray(centre, dtype=np.float64)
    t = np.hypot((d @ e) / r_along, (d @ n) / r_across)
    return amount * _bump(t)[:, None] * e


def _rotation(axis, angle):
    """3x3 rotation about a unit coordinate axis (0 = x, 1 = y, 2 = z) by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _readonly(a, dtype):
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------------------------
# Topology: the cut parameter grid


@dataclasses.dataclass(frozen=True)
class _Opening:
    """A cut row: ``row`` (grid row index), columns strictly between ``col0`` and ``col1`` are doubled."""

    name: str
    row: int
    col0: int
    col1: int


@dataclasses.dataclass(frozen=True)
class _Topology:
    """The cut grid. uv: (V,2) grid coordinates (cm); row, col: (V,) int; side: (V,) +1 for the upper
    copy of a cut vertex, -1 for the lower copy, 0 elsewhere; triangles: (T,3); seams: name -> (n,2)
    (upper id, lower id) per interior column, in increasing u."""

    uv: np.ndarray
    row: np.ndarray
    col: np.ndarray
    side: np.ndarray
    triangles: np.ndarray
    seams: Mapping[str, np.ndarray]
    openings: tuple[_Opening, ...]
    us: np.ndarray
    vs: np.ndarray


# Nominal layout (cm): face half-width in u, rows, the lip line and the eye line, corners.
_U_HALF = 9.0
_V_BOTTOM, _V_TOP = -10.0, 9.5
_V_MOUTH, _V_EYE = -3.3, 3.3
_U_MOUTH = 2.5  # mouth corners at u = ±_U_MOUTH
_U_EYE_IN, _U_EYE_OUT = 1.8, 4.5


def _nodes(keys, h):
    """1-D grid nodes through every key (sorted), spacing close to ``h``."""
    out = [np.array([keys[0]])]
    for a, b in zip(keys[:-1], keys[1:]):
        n = max(2, int(round((b - a) / h)))
        out.append(np.linspace(a, b, n + 1)[1:])
    return np.concatenate(out)


def _spacing(resolution) -> float:
    if isinstance(resolution, str):
        if resolution not in _RESOLUTIONS:
            raise InputError(f"resolution must be one of {sorted(_RESOLUTIONS)} or a spacing in cm, got {resolution!r}")
        return _RESOLUTIONS[resolution]
    h = float(resolution)
    if not 0.15 <= h <= 0.6:
        raise InputError(f"grid spacing must be in [0.15, 0.6] cm, got {h}")
    return h


def _build_topology(h: float) -> _Topology:
    ukeys = [-_U_HALF, -_U_EYE_OUT, -_U_MOUTH, -_U_EYE_IN, 0.0, _U_EYE_IN, _U_MOUTH, _U_EYE_OUT, _U_HALF]
    vkeys = [_V_BOTTOM, _V_MOUTH, 0.0, _V_EYE, _V_TOP]
    us, vs = _nodes(ukeys, h), _nodes(vkeys, h)
    nu, nv = len(us), len(vs)

    def col(x):
        return int(np.argmin(np.abs(us - x)))

    def row(y):
        return int(np.argmin(np.abs(vs - y)))

    openings = (
        _Opening("mouth", row(_V_MOUTH), col(-_U_MOUTH), col(_U_MOUTH)),
        _Opening("eye_R", row(_V_EYE), col(-_U_EYE_OUT), col(-_U_EYE_IN)),
        _Opening("eye_L", row(_V_EYE), col(_U_EYE_IN), col(_U_EYE_OUT)),
    )
    jj, ii = np.meshgrid(np.arange(nv), np.arange(nu), indexing="ij")
    rows, cols = [jj.ravel()], [ii.ravel()]
    ids = np.arange(nv * nu).reshape(nv, nu)  # ids[j, i]: vertex of node (i, j); upper copy on cuts
    lower = ids.copy()  # lower[j, i]: the vertex the quads *below* row j use at node (i, j)
    side = [np.zeros(nv * nu, dtype=np.int64)]
    seams = {}
    n = nv * nu
    for o in openings:
        inner = np.arange(o.col0 + 1, o.col1)
        new = n + np.arange(len(inner))
        lower[o.row, inner] = new
        side[0][ids[o.row, inner]] = 1
        rows.append(np.full(len(inner), o.row))
        cols.append(inner)
        side.append(-np.ones(len(inner), dtype=np.int64))
        seams[o.name] = np.stack([ids[o.row, inner], new], axis=1).astype(np.int32)
        n += len(inner)
    row_, col_ = np.concatenate(rows), np.concatenate(cols)
    uv = np.stack([us[col_], vs[row_]], axis=1)

    # Quads (a b c d) = (i,j) (i+1,j) (i+1,j+1) (i,j+1), counter-clockwise in (u, v); their top edge
    # uses the lower copies of a cut row.
    j0, i0 = np.meshgrid(np.arange(nv - 1), np.arange(nu - 1), indexing="ij")
    j0, i0 = j0.ravel(), i0.ravel()
    a, b = ids[j0, i0], ids[j0, i0 + 1]
    c, d = lower[j0 + 1, i0 + 1], lower[j0 + 1, i0]
    # Diagonals mirror about u = 0, so the mesh is left-right symmetric.
    left = (us[i0] + us[i0 + 1]) < 0.0
    t1 = np.where(left[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(left[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    tris = np.concatenate([t1, t2], axis=0).astype(np.int32)
    seams = types.MappingProxyType({k: _readonly(v, np.int32) for k, v in seams.items()})
    return _Topology(
        uv=_readonly(uv, np.float64), row=_readonly(row_, np.int64), col=_readonly(col_, np.int64),
        side=_readonly(np.concatenate(side), np.int64), triangles=_readonly(tris, np.int32), seams=seams,
        openings=openings, us=_readonly(us, np.float64), vs=_readonly(vs, np.float64),
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------------
# Parameters: the face's build (surface map, warp) and its way of moving


@dataclasses.dataclass(frozen=True)
class _Build:
    """Shape parameters. Lengths in cm."""

    radius: float = 8.0  # cylinder radius of the face front
    axis_z: float = 2.5  # cylinder axis (front of the face at z = axis_z + radius)
    width: float = 1.0  # x scale
    height: float = 1.0  # y scale
    nose: float = 1.0  # nose height factor
    lips: float = 1.0  # lip fullness factor
    cheeks: float = 1.0  # cheekbone factor
    brow: float = 1.0  # brow ridge factor
    # openings at rest: (upper gap, lower gap) at the middle of the cut, and falloff radii (up, down)
    eye_gap: tuple[float, float] = (0.55, 0.4)
    eye_falloff: tuple[float, float] = (1.9, 1.2)
    mouth_gap: tuple[float, float] = (0.04, 0.04)
    mouth_falloff: tuple[float, float] = (1.3, 1.3)
    # character warp of space (0 = none): snout push (cm), eye scale-up, mouth widening
    snout: float = 0.0
    eye_scale: float = 0.0
    mouth_widen: float = 0.0


@dataclasses.dataclass(frozen=True)
class _Motion:
    """Mechanism parameters (one face's way of moving). Angles in radians, lengths in cm."""

    jaw_hinge: tuple[float, float] = (0.5, 0.0)  # (y, z) of the hinge axis (parallel to x)
    jaw_angle: float = 0.18
    jaw_side_angle: float = 0.07  # jawLeft/Right: rotation about the vertical axis through the hinge
    jaw_rise: float = 0.35  # slope of the jaw region's upper border beyond the mouth corners
    smile: tuple[float, float, float, float] = (0.75, 55.0, 2.8, 1.7)  # amount, direction (deg), radii
    smile_cheek: float = 0.25  # cheek raise along the normal
    frown: tuple[float, float, float, float] = (0.45, -75.0, 2.2, 1.6)
    blink_rise: float = 0.1  # fraction of the eye opening the lower lid rises in a blink
    blink_gap: float = 0.03  # lid gap left at the middle of a closed eye
    wide: float = 0.25  # upper-lid lift of eyeWide
    brow_inner: float = 0.55
    brow_outer: float = 0.5
    brow_down: float = 0.45
    pucker: tuple[float, float] = (0.8, 0.25)  # forward push, narrowing fraction
    funnel: tuple[float, float, float] = (0.55, 0.12, 0.35)  # forward, narrowing, lip opening
    puff: float = 0.6
    sneer: float = 0.3


_SOURCE_BUILD = _Build()
_SOURCE_MOTION = _Motion()
_CHARACTER_BUILD = _Build(
    nose=0.7, lips=1.2, snout=2.6, eye_scale=0.5, mouth_widen=0.55, eye_gap=(0.6, 0.45)
)
_CHARACTER_MOTION = _Motion(
    jaw_hinge=(-0.8, -1.5), jaw_angle=0.25, jaw_side_angle=0.1, jaw_rise=0.5,
    smile=(1.1, 72.0, 3.3, 1.9), smile_cheek=0.5, frown=(0.6, -80.0, 2.4, 1.7),
    blink_rise=0.35, blink_gap=0.006, wide=0.33,
    brow_inner=0.8, brow_outer=0.7, brow_down=0.6,
    pucker=(1.15, 0.3), funnel=(0.8, 0.15, 0.42), puff=0.9, sneer=0.45,
)  # fmt: skip


def _jitter(params, rng, rel: float, skip=()):
    """Every float field (and float tuple entry) times (1 + rel * N(0,1)), fields in declaration order."""
    out = {}
    for f in dataclasses.fields(params):
        val = getattr(params, f.name)
        if f.name in skip:
            out[f.name] = val
        elif isinstance(val, tuple):
            out[f.name] = tuple(float(x) * (1.0 + rel * rng.standard_normal()) for x in val)
        elif val != 0.0:
            out[f.name] = float(val) * (1.0 + rel * rng.standard_normal())
    return dataclasses.replace(params, **out)


# ----------------------------------------------------------------------------------------------------
# Geometry: openings, surface map, warp


def _opening_shift(topo: _Topology, name: str, gaps, falloff):
    """Displacement along v (V,) that opens cut ``name``: the upper side moves up by ``gaps[0]`` times
    a parabolic profile along the cut (1 mid-cut, 0 at the corners) times a compact falloff away from
    the cut row; the lower side moves down by ``gaps[1]`` likewise. Negative gaps move the other way."""
    o = next(o for o in topo.openings if o.name == name)
    u0, u1 = topo.us[o.col0], topo.us[o.col1]
    r = (topo.uv[:, 0] - 0.5 * (u0 + u1)) / (0.5 * (u1 - u0))
    profile = np.clip(1.0 - r * r, 0.0, None)
    dv = topo.uv[:, 1] - topo.vs[o.row]
    s = np.where(topo.row == o.row, topo.side, np.sign(dv))
    up = gaps[0] * _bump(np.abs(dv) / falloff[0])
    down = -gaps[1] * _bump(np.abs(dv) / falloff[1])
    return profile * np.where(s > 0, up, np.where(s < 0, down, 0.0))


def _open(topo: _Topology, build: _Build, eye_L=None, eye_R=None, mouth=None):
    """Opened parameter positions (V,2). eye_L/eye_R/mouth: (upper, lower) gaps, default the rest ones."""
    p = np.array(topo.uv, dtype=np.float64)
    for name, gaps, falloff in (
        ("eye_L", eye_L or build.eye_gap, build.eye_falloff),
        ("eye_R", eye_R or build.eye_gap, build.eye_falloff),
        ("mouth", mouth or build.mouth_gap, build.mouth_falloff),
    ):
        p[:, 1] += _opening_shift(topo, name, gaps, falloff)
    return p


def _surface(p, b: _Build):
    """Skin positions (V,3) of parameter points p (V,2): a cylinder about a vertical axis plus bumps."""
    u, v = p[:, 0], p[:, 1]
    vo = 0.5 + (v - 0.5) * (1.0 - 0.3 * (u / _U_HALF) ** 4)  # round the top and bottom of the mask
    q = np.stack([u, vo], axis=1)
    z = np.zeros(len(u))
    z -= 0.012 * np.clip(vo - 4.0, 0.0, None) ** 3  # forehead slopes back
    z -= 0.08 * np.clip(-7.0 - vo, 0.0, None) ** 2.5  # under the chin
    for s in (-1.0, 1.0):
        e = (s * 3.15, _V_EYE)
        z += -0.9 * _ebump(q, e, (2.4, 2.0))  # eye socket
        z += 0.55 * _ebump(q, e, (1.7, 1.1))  # eyeball under the lids
        z += 0.45 * b.brow * _ebump(q, (s * 3.0, 5.4), (3.0, 1.5))  # brow ridge
        z += 0.6 * b.cheeks * _ebump(q, (s * 4.4, 1.0), (2.4, 2.1))  # cheekbone
        z += 0.5 * b.nose * _ebump(q, (s * 1.2, -0.3), (1.0, 0.85))  # nostril wing
    z += 0.3 * b.brow * _ebump(q, (0.0, 4.8), (1.6, 1.4))  # glabella
    z += b.nose * (
        1.4 * _ebump(q, (0.0, 0.9), (1.7, 2.9))  # nose body
        + 0.8 * _ebump(q, (0.0, 0.45), (1.25, 1.1))  # tip
        + 0.45 * _ebump(q, (0.0, 2.9), (1.1, 1.6))  # bridge
    )
    z += 1.0 * _ebump(q, (0.0, -3.0), (4.2, 3.6))  # the dental arch pushes the mouth forward
    z += 0.45 * b.lips * _ebump(q, (0.0, _V_MOUTH + 0.55), (2.7, 0.8))  # upper lip
    z += 0.4 * b.lips * _ebump(q, (0.0, _V_MOUTH - 0.6), (2.4, 0.8))  # lower lip
    z -= 0.25 * _ebump(q, (0.0, _V_MOUTH - 1.7), (2.0, 0.8))  # fold under the lower lip
    z += 0.55 * _ebump(q, (0.0, -6.9), (2.3, 1.9))  # chin
    r = b.radius + z
    a = u / b.radius
    # narrower towards the chin and a little towards the top of the forehead
    taper = 1.0 - 0.22 * _smoothstep((-vo - 5.0) / 4.0) - 0.06 * _smoothstep((vo - 7.0) / 3.0)
    return np.stack([b.width * taper * r * np.sin(a), b.height * vo, b.axis_z + r * np.cos(a)], axis=1)


def _warp(x, b: _Build):
    """The character's smooth injective warp of space (V,3) -> (V,3): big eyes, wide mouth, snout."""
    x = np.array(x, dtype=np.float64)
    if b.eye_scale:
        for s in (-1.0, 1.0):
            c = np.array([s * 3.15 * b.width, _V_EYE * b.height])
            d = x[:, :2] - c
            f = 1.0 + b.eye_scale * _bump(np.linalg.norm(d, axis=1) / 2.5)
            x[:, :2] = c + d * f[:, None]
            x[:, 2] += 0.4 * b.eye_scale * _bump(np.linalg.norm(d, axis=1) / 2.5)
    if b.mouth_widen:
        g = _bump(np.hypot(x[:, 0] / 4.5, (x[:, 1] - _V_MOUTH) / 2.6))
        x[:, 0] *= 1.0 + b.mouth_widen * g
    if b.snout:
        x[:, 2] += b.snout * _bump(np.hypot(x[:, 0] / 5.0, (x[:, 1] + 2.2) / np.where(x[:, 1] < -2.2, 5.5, 4.5)))
    return x


def _vertex_normals(x, tris):
    """Area-weighted unit vertex normals (V,3)."""
    fn = np.cross(x[tris[:, 1]] - x[tris[:, 0]], x[tris[:, 2]] - x[tris[:, 0]])
    n = np.zeros_like(x)
    for k in range(3):
        np.add.at(n, tris[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ----------------------------------------------------------------------------------------------------
# Expressions


def _jaw_weights(topo: _Topology, p_rest, motion: _Motion):
    """Jaw weights (V,) in [0, 1]: 1 on the lower lip and chin, 0 above the lip line.

    ``w = 1 - smoothstep((b ± T) / width)``: ``b`` is the height above the jaw's border (the lip line,
    rising beyond the mouth corners towards the ear), ``width`` the blend's half-width (about 1 cm at
    the corners, widening laterally), and ``T`` a shift that only the lips take, ``+`` above the cut
    and ``-`` below: 0 at a corner, growing to 1 over 1.6 cm along the cut. So the lips part fully in
    the middle and gradually towards the corners (a rounded opening), and the field is continuous
    everywhere but across the cut.
    """
    u, v = p_rest[:, 0], topo.uv[:, 1]
    beyond = np.clip(np.abs(u) - _U_MOUTH, 0.0, None)
    inside = np.clip(_U_MOUTH - np.abs(u), 0.0, None)
    b = v - (_V_MOUTH + motion.jaw_rise * beyond)
    width = 0.9 + 0.5 * beyond
    mouth_row = next(o.row for o in topo.openings if o.name == "mouth")
    upper = np.where(topo.row == mouth_row, topo.side > 0, b > 0.0)
    shift = _smoothstep(2.0 * inside / 1.6 - 1.0) * np.where(inside > 0.0, 1.0, 0.0)
    return 1.0 - _smoothstep(b / width + np.where(upper, shift, -shift))


def _expression(name, topo, build, motion, p_rest, x_rest, normals):
    """Absolute positions (V,3) of one expression."""
    surf = lambda p: _warp(_surface(p, build), build)  # noqa: E731
    side = 1.0 if name.endswith("_L") else -1.0 if name.endswith("_R") else 0.0
    corner = (side * _U_MOUTH, _V_MOUTH)
    eye = "eye_L" if side > 0 else "eye_R"
    if name.startswith("eyeBlink"):
        gu, gl = build.eye_gap
        meet = -gl + motion.blink_rise * (gu + gl)  # where the lids meet, relative to the cut row
        gaps = {eye: (meet + motion.blink_gap, -meet)}
        return surf(_open(topo, build, **gaps))
    if name.startswith("eyeWide"):
        gu, gl = build.eye_gap
        return surf(_open(topo, build, **{eye: (gu + motion.wide, gl + 0.2 * motion.wide)}))
    if name == "mouthFunnel":
        g = build.mouth_gap[0] + motion.funnel[2]
        p = _open(topo, build, mouth=(g, g))
        x = surf(p)
        w = _ebump(p_rest, (0.0, _V_MOUTH), (3.0, 1.6))
        x[:, 0] -= motion.funnel[1] * w * x[:, 0]
        x[:, 2] += motion.funnel[0] * w
        return x
    if name == "mouthPucker":
        x = np.array(x_rest)
        w = _ebump(p_rest, (0.0, _V_MOUTH), (3.0, 1.6))
        lips = _ebump(p_rest, (0.0, _V_MOUTH), (2.4, 0.9))
        x[:, 0] -= motion.pucker[1] * w * x[:, 0]
        x[:, 2] += motion.pucker[0] * (0.6 * w + 0.4 * lips)
        return x
    if name == "cheekPuff":
        w = sum(_ebump(p_rest, (s * 3.9, -2.3), (2.5, 2.5)) for s in (-1.0, 1.0))
        return x_rest + motion.puff * w[:, None] * normals
    if name.startswith("jaw"):
        w = _jaw_weights(topo, p_rest, motion)
        yh, zh = motion.jaw_hinge
        c = np.array([0.0, yh, zh])
        if name == "jawOpen":
            rot = _rotation(0, motion.jaw_angle)
        else:
            rot = _rotation(1, motion.jaw_side_angle * (1.0 if name == "jawLeft" else -1.0))
        moved = (x_rest - c) @ rot.T + c
        return x_rest + w[:, None] * (moved - x_rest)
    # The rest slide the skin in the parameter plane.
    if name.startswith("mouthSmile"):
        a, deg, r1, r2 = motion.smile
        dp = _pull(p_rest, corner, 90.0 - side * (90.0 - deg), a, r1, r2)
        x = surf(p_rest + dp)
        w = _ebump(p_rest, (side * 3.4, -1.4), (1.8, 1.6))
        return x + motion.smile_cheek * w[:, None] * normals
    if name.startswith("mouthFrown"):
        a, deg, r1, r2 = motion.frown
        dp = _pull(p_rest, corner, 90.0 - side * (90.0 - deg), a, r1, r2)
        return surf(p_rest + dp)
    if name == "browInnerUp":
        dp = np.zeros_like(p_rest)
        dp[:, 1] = motion.brow_inner * _ebump(p_rest, (0.0, 6.0), (2.6, 2.6, 2.0, 3.2))
        return surf(p_rest + dp)
    if name.startswith("browOuterUp"):
        dp = np.zeros_like(p_rest)
        dp[:, 1] = motion.brow_outer * _ebump(p_rest, (side * 3.9, 6.0), (2.4, 2.4, 2.0, 3.2))
        return surf(p_rest + dp)
    if name.startswith("browDown"):
        dp = _pull(p_rest, (side * 2.4, 6.0), 90.0 + side * 110.0, motion.brow_down, 2.6, 2.4)
        return surf(p_rest + dp)
    if name.startswith("noseSneer"):
        dp = _pull(p_rest, (side * 1.1, -0.1), 90.0 - side * 10.0, motion.sneer, 1.6, 1.1)
        return surf(p_rest + dp)
    raise InputError(f"unknown expression {name!r}")


# ----------------------------------------------------------------------------------------------------
# Public API


@dataclasses.dataclass(frozen=True)
class FaceRig:
    """A blendshape rig: a rest mesh and absolute expression shapes, all read-only float64 arrays.

    Attributes:
        rest: shape ``(V, 3)``, cm.
        triangles: shape ``(T, 3)`` int32, counter-clockwise seen from the front (outside).
        names: the ``N`` expression names (ARKit style), in the order of ``shapes``.
        shapes: shape ``(N, V, 3)``, absolute positions of each expression at full weight.
        seams: ``"mouth"``, ``"eye_L"``, ``"eye_R"`` -> ``(n, 2)`` int32: for each interior column of
            that opening, in increasing x at rest, the (upper lip/lid, lower lip/lid) vertex ids.
    """

    rest: np.ndarray
    triangles: np.ndarray
    names: tuple[str, ...]
    shapes: np.ndarray
    seams: Mapping[str, np.ndarray]

    def __post_init__(self):
        object.__setattr__(self, "rest", _readonly(self.rest, np.float64))
        object.__setattr__(self, "triangles", _readonly(self.triangles, np.int32))
        object.__setattr__(self, "shapes", _readonly(self.shapes, np.float64))
        object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        seams = {k: _readonly(v, np.int32) for k, v in self.seams.items()}
        object.__setattr__(self, "seams", types.MappingProxyType(seams))
        v = self.rest.shape[0]
        if self.rest.shape != (v, 3) or self.shapes.shape != (len(self.names), v, 3):
            raise InputError(f"rest {self.rest.shape} / shapes {self.shapes.shape} / {len(self.names)} names disagree")

    def mix(self, weights) -> np.ndarray:
        """Blend expressions linearly: ``rest + Σ_k w_k (shapes_k - rest)``.

        Args:
            weights: shape ``(N,)`` or ``(K, N)``, or a mapping name -> weight.
        Returns:
            shape ``(V, 3)`` or ``(K, V, 3)``.
        """
        w = self.weights(weights) if isinstance(weights, Mapping) else np.asarray(weights, dtype=np.float64)
        deltas = self.shapes - self.rest
        return self.rest + np.tensordot(w, deltas, axes=([-1], [0]))

    def weights(self, named: Mapping[str, float]) -> np.ndarray:
        """Weight vector ``(N,)`` from a mapping name -> weight (unnamed expressions get 0)."""
        unknown = set(named) - set(self.names)
        if unknown:
            raise KeyError(f"unknown expressions {sorted(unknown)}")
        return np.array([float(named.get(n, 0.0)) for n in self.names])


def _rig(topo, build, motion) -> FaceRig:
    p_rest = _open(topo, build)
    x_rest = _warp(_surface(p_rest, build), build)
    normals = _vertex_normals(x_rest, topo.triangles)
    shapes = np.stack([_expression(n, topo, build, motion, p_rest, x_rest, normals) for n in EXPRESSION_NAMES])
    return FaceRig(rest=x_rest, triangles=topo.triangles, names=EXPRESSION_NAMES, shapes=shapes, seams=topo.seams)


def make_source_rig(seed: int = 0, resolution: str | float = "default") -> FaceRig:
    """The human-like source rig: a front face mask with parted lips and open eyes, and its expressions.

    Args:
        seed: varies the face's proportions and way of moving a little (about ±3 %); same seed, same
            arrays.
        resolution: ``"default"`` (grid spacing 0.25 cm: 6,1xx vertices, about 12K triangles),
            ``"coarse"`` (0.5 cm, about 1.6K vertices), or a spacing in cm in [0.15, 0.6]. The topology
            depends on the resolution only, never on the seed.
    Returns:
        A :class:`FaceRig` with the expressions of :data:`EXPRESSION_NAMES`.
    """
    topo = _build_topology(_spacing(resolution))
    rng = np.random.default_rng([seed, 0])
    build = _jitter(_SOURCE_BUILD, rng, 0.03, skip=("mouth_gap", "eye_falloff", "mouth_falloff"))
    motion = _jitter(_SOURCE_MOTION, rng, 0.03)
    return _rig(topo, build, motion)


def make_character_rig(seed: int = 0, resolution: str | float = "default") -> FaceRig:
    """The stylised target character: its rest and its *fine* (artist) expressions.

    Same topology (vertex order, triangles) as :func:`make_source_rig` at the same resolution. Its rest
    is the source's (same seed) under a smooth warp: a snout, big eyes, a wide mouth. Its expressions
    come from its own mechanisms: a lower, further-back jaw hinge opening 1.4x as far, a higher and
    wider smile, lids that close fully (the lower one rising to meet the upper), brows that move more.

    Args:
        seed: as in :func:`make_source_rig` (the build follows the source's seed); the character's style
            is varied a little (about ±5 %) too.
        resolution: as in :func:`make_source_rig`.
    Returns:
        A :class:`FaceRig` with the same names as the source.
    """
    topo = _build_topology(_spacing(resolution))
    rng = np.random.default_rng([seed, 0])
    skip = ("mouth_gap", "eye_falloff", "mouth_falloff")
    src = _jitter(_SOURCE_BUILD, rng, 0.03, skip=skip)
    _jitter(_SOURCE_MOTION, rng, 0.03)  # keep the streams aligned with the source's
    rng_c = np.random.default_rng([seed, 1])
    overrides = {f.name: getattr(_CHARACTER_BUILD, f.name) for f in dataclasses.fields(_Build)
                 if getattr(_CHARACTER_BUILD, f.name) != getattr(_SOURCE_BUILD, f.name)}  # fmt: skip
    build = _jitter(dataclasses.replace(src, **overrides), rng_c, 0.05, skip=tuple(
        f.name for f in dataclasses.fields(_Build) if f.name not in overrides or f.name in skip))  # fmt: skip
    motion = _jitter(_CHARACTER_MOTION, rng_c, 0.05)
    return _rig(topo, build, motion)


@dataclasses.dataclass(frozen=True)
class DemoScenario:
    """The demo's data, mirroring the ICT benchmark scenario (``ict_style_v1.npz``) array for array.

    Attributes (V vertices, T triangles, N expressions, M = 4 training pairs, K tests):
        source: the source :class:`FaceRig` (human-like).
        character: the character :class:`FaceRig` (rest + fine shapes: the ground truth).
        rest: shape ``(V, 3)``, the character's rest.
        triangles: shape ``(T, 3)`` int32, shared by every mesh here.
        expression_names: the N names of the weight columns.
        train_weights, test_weights: shapes ``(M, N)``, ``(K, N)``: expression weights of each example.
        test_names: K names, ``single:<expression>`` or ``mix:<j>``.
        source_rest, source_train, source_test: ``(V,3)``, ``(M,V,3)``, ``(K,V,3)``: the source poses.
        rough_train, rough_test: ``(M,V,3)``, ``(K,V,3)``: Deformation Transfer of the source poses onto
            ``rest`` (the inputs Character Transfer sculpts).
        fine_train, fine_test: ``(M,V,3)``, ``(K,V,3)``: the character's own shapes (truth).
        subjective_regions: ``(T,)`` int32, 10 hand-made areas (forehead, brows L/R, eyes L/R, nose,
            cheeks L/R, mouth, chin): the paper's "regions defined subjectively" baseline.
    """

    source: FaceRig
    character: FaceRig
    rest: np.ndarray
    triangles: np.ndarray
    expression_names: tuple[str, ...]
    train_weights: np.ndarray
    test_weights: np.ndarray
    test_names: tuple[str, ...]
    source_rest: np.ndarray
    source_train: np.ndarray
    source_test: np.ndarray
    rough_train: np.ndarray
    rough_test: np.ndarray
    fine_train: np.ndarray
    fine_test: np.ndarray
    subjective_regions: np.ndarray

    def __post_init__(self):
        for f in dataclasses.fields(self):
            val = getattr(self, f.name)
            if isinstance(val, np.ndarray):
                dtype = np.int32 if f.name in ("triangles", "subjective_regions") else np.float64
                object.__setattr__(self, f.name, _readonly(val, dtype))

    def arrays(self) -> dict[str, np.ndarray]:
        """The scenario as a dict of NumPy arrays named as in ``ict_style_v1.npz`` (for ``np.savez``)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if isinstance(getattr(self, f.name), np.ndarray)}  # fmt: skip
        out["expression_names"] = np.array(self.expression_names)
        out["test_names"] = np.array(self.test_names)
        return out


def _subjective_regions(topo: _Topology, p_rest) -> np.ndarray:
    """(T,) int32: 10 hand-made areas from the triangles' rest parameter centroids."""
    c = p_rest[topo.triangles].mean(axis=1)
    u, v = c[:, 0], c[:, 1]
    left = u >= 0.0
    r = np.full(len(c), 7, dtype=np.int32)  # cheeks_R (7) / cheeks_L (8) by default
    r[left] = 8
    r[v >= 6.8] = 0  # forehead
    brows = (v >= 4.6) & (v < 6.8)
    r[brows & ~left] = 1
    r[brows & left] = 2
    eyes = (v >= 1.9) & (v < 4.6) & (np.abs(u) >= 1.3)
    r[eyes & ~left] = 3
    r[eyes & left] = 4
    r[(np.abs(u) < 1.6) & (v >= -2.0) & (v < 4.6) & ~eyes] = 5  # nose
    r[(np.abs(u) < _U_MOUTH + 1.0) & (v >= -4.7) & (v < -2.0)] = 6  # mouth
    r[(v < -4.7) & (np.abs(u) < 4.0)] = 9  # chin
    return r


def _demo_weights(names, seed: int, n_mixes: int):
    """Training weights (4,N), test weights (N + n_mixes, N) and test names of the demo (seeded mixes)."""
    n = len(names)
    index = {k: i for i, k in enumerate(names)}
    train_w = np.zeros((len(TRAIN_COMBINATIONS), n))
    for m, combo in enumerate(TRAIN_COMBINATIONS):
        train_w[m, [index[k] for k in combo]] = 1.0
    rng = np.random.default_rng([seed, 2])
    mixes = np.zeros((n_mixes, n))
    for j in range(n_mixes):
        pick = rng.choice(n, size=4, replace=False)
        mixes[j, pick] = rng.uniform(0.2, 1.0, size=4)
    test_names = tuple(f"single:{k}" for k in names) + tuple(f"mix:{j}" for j in range(n_mixes))
    return train_w, np.concatenate([np.eye(n), mixes], axis=0), test_names


def make_demo_scenario(seed: int = 0, n_mixes: int = 8, resolution: str | float = "default") -> DemoScenario:
    """The demo scenario: 4 training pairs, every single expression and ``n_mixes`` random mixes as tests.

    Like the ICT benchmark: training examples jaw open, smile (both sides), blink (both eyes), brows
    raised (:data:`TRAIN_COMBINATIONS`); tests ``single:<name>`` for every expression, then ``mix:<j>``:
    4 distinct random expressions each with a weight uniform in [0.2, 1] (seeded). The rough shapes are
    ``ctjax.deformation_transfer`` of the source poses onto the character's rest (default anchors).

    Args:
        seed: seeds the rigs (see :func:`make_source_rig`) and the mixes.
        n_mixes: number of random mixes among the tests.
        resolution: as in :func:`make_source_rig`.
    """
    from .._pipelines.dt import (
        deformation_transfer,  # the core; imported late so the rigs work without it
    )

    source = make_source_rig(seed, resolution)
    character = make_character_rig(seed, resolution)
    names = source.names
    train_w, test_w, test_names = _demo_weights(names, seed, n_mixes)
    source_train, source_test = source.mix(train_w), source.mix(test_w)
    tris = source.triangles

    rough = np.asarray(deformation_transfer(source.rest, np.concatenate([source_train, source_test]),
                                            character.rest, tris), dtype=np.float64)  # fmt: skip

    topo = _build_topology(_spacing(resolution))
    return DemoScenario(
        source=source, character=character, rest=character.rest, triangles=tris, expression_names=names,
        train_weights=train_w, test_weights=test_w, test_names=test_names, source_rest=source.rest,
        source_train=source_train, source_test=source_test, rough_train=rough[: len(train_w)],
        rough_test=rough[len(train_w) :], fine_train=character.mix(train_w), fine_test=character.mix(test_w),
        subjective_regions=_subjective_regions(topo, _open(topo, _SOURCE_BUILD)),
    )  # fmt: skip
