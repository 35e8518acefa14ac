"""A population of generated characters on the ICT face, for validating a method on characters it was
not designed on.

    python benchmarks/population.py --show 101         # one character's draw (families, pairs, identity)
    python benchmarks/population.py --verify           # regenerate the frozen sets and check their hashes
    python benchmarks/population.py --freeze           # write benchmarks/results/population_sets.json

API (what a benchmark or a test imports; ``sys.path`` must hold ``benchmarks/``)::

    import population
    arrays = population.character(101)   # dict, the keys of the scenarios (see ../shared/data/scenarios)
    population.design_seeds()            # the design set: tune a method on these only
    population.validation_seeds()        # the validation set: run once, when the method is final
    population.retired_seeds()           # a retired validation set: design material, not validation
    population.spec(101)                 # the character's draw alone (JSON-able), no arrays computed
    population.available()               # False when ../shared/data/ict_facekit/ict_narrow_face.npz is absent

``character(seed)`` returns ``rest`` (V,3), ``triangles`` (T,3) int32, ``rough_train``/``fine_train``
(M,V,3), ``rough_test``/``fine_test`` (72,V,3), ``test_names`` (72,) (``single:<name>`` for the 52
single expressions, ``mix:<j>`` for 20 mixes of 3-4 expressions), ``train_weights``/``test_weights``
(M|72, 53), ``train_names`` (M,), ``expression_names`` (53,), ``landmarks`` (68,) and ``spec`` (the
draw, a dict). Positions in cm, float32, as in the scenario files. V = 6,706 (the ICT narrow face area).
Tests whose weights equal a training pair's are repeats: leave them out of every figure
(``_heldout.held_out_mask``).

How a character is made, all drawn from ``numpy.random.default_rng(seed)``:

- **identity**: the ICT generic neutral plus its identity modes: every mode at ``N(0, 0.6²)``, and 2-4
  of the first 20 modes strong (1.4-2.0 σ, either sign); all clipped to ±2 σ.
- **rough rig**: Deformation Transfer (:func:`ctjax.deformation_transfer`) of the generic neutral plus
  each ICT expression onto the character's rest, one transfer per expression (anchors: the source
  pose's static vertices held at rest, the library's and the scenarios' convention). A rough pose of
  weights ``w`` is the rig evaluated like any blendshape rig: ``rest + Σ_j w_j R_j``.
- **style**: 1-3 families (below): ``FAMILIES[seed % 8]`` and 0-2 others at random. Each expression's
  fine delta ``F_j`` is made from the rough deltas by the families' transforms, the same for every
  expression, so that the fine rig is a blendshape rig too:
  ``fine(w) = rest + Σ_j w_j F_j + Σ_(j,k) w_j w_k C_jk`` (``C_jk``: the corrective family's
  combination correctives, the only term that is not linear in the weights).
- **training pairs**: M = 3-6 (3 with the sparse family) poses at full weight, drawn with variety
  (at least one of jaw/mouth and one of eyes/brows, no two from the same group unless M needs it); a
  pose is one expression or a set (both sides of a smile, the four brow raisers).
- **tests**: the 52 single expressions (``mouthClose`` alone is left out, it is only meaningful with
  ``jawOpen``) at weight 1, and 20 mixes of 3-4 expressions at weights in [0.2, 1] (``mouthClose``
  never in a mix); each corrective's pair of expressions is in at least two mixes.

Style families (regions are smooth Gaussian masks, radius 0.35-0.8 inner-eye-corner distances,
around the surface point nearest to face landmarks' means: brows, forehead, glabella, eyes, eye
corners, cheeks, nose, nasolabial folds, mouth corners, lips, chin, jaw; a side area is mirrored to
both sides half of the time):

- ``gain``: 1-3 areas move 1.25-1.8x as far.
- ``direction``: in 1-2 areas the motion turns by 15-30 degrees about the rest normal.
- ``bulge``: 1-3 bumps along the rest normal (0.02-0.06 eye distances, outward 70 % of the time)
  driven by one expression each (half of the time one of the training poses'), plus 1-2 combination
  correctives (bumps driven by the product of two expressions' weights).
- ``wrinkle``: fine high-frequency detail: in 1-2 areas a sinusoidal ripple along the normal
  (wavelength 0.6-1.2 cm, 2-5 median edge lengths), its amplitude 15-35 % of the local motion.
- ``suppress``: 1-2 areas move only 0.35-0.8x as far (gains below 1).
- ``stretch``: in 1-2 areas the motion is scaled per axis (0.7-1.4, in a frame turned in the face
  plane), anisotropic by at least 0.25 between two axes.
- ``coupling``: up to 3 cross-coupled expressions: expression A's fine shape carries 25-60 % of
  expression B's rough motion (a smile that also squints), mirrored to the other side half of the time;
  half of the couplings start from a trained expression where the list has one.
- ``sparse``: M = 3 training pairs (never alone: a character of this family has another one too).

The regional transforms (gain, direction, suppress, stretch) compose into one 3x3 map per vertex
applied to ``R_j + Σ_B c R_B`` (the coupled motion); the wrinkles ride on that, the bumps are added.

The DT results are cached in ``/work/cache/population/`` (``CTJAX_POPULATION_CACHE`` overrides it),
keyed by seed and the generator's version; without the cache the script regenerates them (a few
seconds per character).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ICT_NARROW = ROOT.parent / "shared" / "data" / "ict_facekit" / "ict_narrow_face.npz"
SETS_FILE = ROOT / "benchmarks" / "results" / "population_sets.json"
VERSION = 1  # bump when a draw or a transform changes: the cache key and the frozen sets' hashes follow it

FAMILIES = ("gain", "direction", "bulge", "wrinkle", "suppress", "stretch", "coupling", "sparse")

#: the design set (tune on these only) and the validation set (run once, when the method is final)
DESIGN_SEEDS = tuple(range(1000, 1012))
VALIDATION_SEEDS = tuple(range(6000, 6024))
#: a validation set no longer used for validation (recorded in the frozen file, with the reason); a method
#: may be designed on these like on the design set
RETIRED_SETS = {"retired_validation_5000": (tuple(range(5000, 5024)),
                                            "retired: the method changed after part of it was run")}

N_MIXES = 20

# ------------------------------------------------------------------ face areas (Multi-PIE 68 landmarks)
# ICT axes: +x is the subject's left. Landmarks 17-21, 36-41, 48 lie at x < 0: the subject's right (_R).
#: area -> (landmark ids averaged, offset in inner-eye-corner distances, side or None)
AREAS = {
    "brow_R": ((19,), (0, 0, 0), "R"), "brow_L": ((24,), (0, 0, 0), "L"),
    "forehead": ((19, 24), (0, 0.55, 0), None),
    "glabella": ((21, 22), (0, 0, 0), None),
    "eye_R": ((36, 37, 38, 39, 40, 41), (0, 0, 0), "R"), "eye_L": ((42, 43, 44, 45, 46, 47), (0, 0, 0), "L"),
    "eyecorner_R": ((36,), (-0.25, 0, 0), "R"), "eyecorner_L": ((45,), (0.25, 0, 0), "L"),
    "cheek_R": ((3, 31, 36), (0, 0, 0), "R"), "cheek_L": ((13, 35, 45), (0, 0, 0), "L"),
    "nose": ((30,), (0, 0, 0), None),
    "nasolabial_R": ((31, 48), (0, 0, 0), "R"), "nasolabial_L": ((35, 54), (0, 0, 0), "L"),
    "mouthcorner_R": ((48,), (0, 0, 0), "R"), "mouthcorner_L": ((54,), (0, 0, 0), "L"),
    "upperlip": ((51,), (0, 0, 0), None), "lowerlip": ((57,), (0, 0, 0), None),
    "chin": ((8, 57), (0, 0, 0), None),
    "jaw_R": ((4,), (0, 0, 0), "R"), "jaw_L": ((12,), (0, 0, 0), "L"),
}
AREA_NAMES = tuple(AREAS)

#: training poses by group: name -> expressions at weight 1
POSES = {
    "jaw": {"jawOpen": ("jawOpen",), "jawLeft": ("jawLeft",), "jawRight": ("jawRight",),
            "jawForward": ("jawForward",)},
    "mouth": {"smile": ("mouthSmile_L", "mouthSmile_R"), "mouthSmile_L": ("mouthSmile_L",),
              "mouthSmile_R": ("mouthSmile_R",), "mouthPucker": ("mouthPucker",), "mouthFunnel": ("mouthFunnel",),
              "frown": ("mouthFrown_L", "mouthFrown_R"), "stretch": ("mouthStretch_L", "mouthStretch_R"),
              "press": ("mouthPress_L", "mouthPress_R"), "mouthRollLower": ("mouthRollLower",),
              "mouthShrugLower": ("mouthShrugLower",), "upperUp": ("mouthUpperUp_L", "mouthUpperUp_R"),
              "lowerDown": ("mouthLowerDown_L", "mouthLowerDown_R"), "mouthLeft": ("mouthLeft",),
              "dimple": ("mouthDimple_L", "mouthDimple_R")},
    "eyes": {"blink": ("eyeBlink_L", "eyeBlink_R"), "eyeBlink_L": ("eyeBlink_L",), "eyeBlink_R": ("eyeBlink_R",),
             "squint": ("eyeSquint_L", "eyeSquint_R"), "wide": ("eyeWide_L", "eyeWide_R")},
    "brows": {"browsRaised": ("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),
              "browInnerUp": ("browInnerUp_L", "browInnerUp_R"), "browDown": ("browDown_L", "browDown_R"),
              "browDown_L": ("browDown_L",), "browOuterUp": ("browOuterUp_L", "browOuterUp_R")},
    "cheeks": {"cheekPuff": ("cheekPuff_L", "cheekPuff_R"), "cheekSquint": ("cheekSquint_L", "cheekSquint_R"),
               "noseSneer": ("noseSneer_L", "noseSneer_R"), "noseSneer_R": ("noseSneer_R",)},
}

#: plausible cross-couplings A -> B (A's fine shape carries part of B's motion), written for one side
COUPLINGS = (("mouthSmile_L", "eyeSquint_L"), ("mouthSmile_L", "cheekSquint_L"), ("jawOpen", "browInnerUp_L"),
             ("browDown_L", "noseSneer_L"), ("mouthPucker", "mouthFunnel"), ("eyeBlink_L", "cheekSquint_L"),
             ("mouthFrown_L", "mouthStretch_L"), ("jawOpen", "mouthStretch_L"), ("noseSneer_L", "mouthUpperUp_L"),
             ("eyeWide_L", "browOuterUp_L"), ("mouthPress_L", "mouthDimple_L"), ("browInnerUp_L", "eyeWide_L"),
             ("mouthSmile_L", "mouthDimple_L"), ("eyeSquint_L", "browDown_L"), ("mouthShrugLower", "mouthPucker"))

#: combination correctives (j, k): pairs an animator would use together
CORRECTIVES = (("jawOpen", "mouthSmile_L"), ("jawOpen", "mouthPucker"), ("mouthSmile_L", "eyeSquint_L"),
               ("jawOpen", "mouthFunnel"), ("browInnerUp_L", "browDown_L"), ("mouthSmile_L", "mouthPucker"),
               ("eyeBlink_L", "mouthSmile_L"), ("jawOpen", "mouthStretch_L"))

#: where a corrective's or a bulge's bump sits, by the expression that drives it (its own side)
BUMP_AREAS = {"jaw": ("chin", "lowerlip", "jaw_L"), "mouth": ("mouthcorner_L", "cheek_L", "nasolabial_L", "chin",
                                                              "upperlip"),
              "eye": ("eyecorner_L", "cheek_L", "eye_L"), "brow": ("glabella", "brow_L", "forehead"),
              "cheek": ("cheek_L", "nasolabial_L"), "nose": ("nose", "nasolabial_L")}


def _mirror_name(name: str) -> str:
    if name.endswith("_L"):
        return name[:-2] + "_R"
    if name.endswith("_R"):
        return name[:-2] + "_L"
    return {"mouthLeft": "mouthRight", "mouthRight": "mouthLeft", "jawLeft": "jawRight",
            "jawRight": "jawLeft"}.get(name, name)


def _group_of(expr: str) -> str:
    for prefix, group in (("jaw", "jaw"), ("mouth", "mouth"), ("eye", "eye"), ("brow", "brow"), ("cheek", "cheek"),
                          ("nose", "nose")):
        if expr.startswith(prefix):
            return group
    raise KeyError(expr)


def available() -> bool:
    """True when the ICT face arrays the generator reads are present."""
    return ICT_NARROW.exists()


def design_seeds() -> list[int]:
    """The design set's seeds (12 characters): a method may be tuned on these."""
    return list(DESIGN_SEEDS)


def validation_seeds() -> list[int]:
    """The validation set's seeds (24 characters): run once, when the method is final."""
    return list(VALIDATION_SEEDS)


def retired_seeds() -> list[int]:
    """Seeds of retired validation sets (kept in the frozen file with their reason): design material."""
    return [seed for seeds, _ in RETIRED_SETS.values() for seed in seeds]


_ICT: dict = {}


def _ict() -> dict:
    if not _ICT:
        if not available():
            raise FileNotFoundError(f"the ICT face arrays are not at {ICT_NARROW}")
        with np.load(ICT_NARROW) as z:
            _ICT.update({k: z[k] for k in ("neutral", "triangles", "expression_names", "expression_deltas",
                                           "identity_deltas", "landmarks")})
        _ICT["names"] = [str(x) for x in _ICT["expression_names"]]
    return _ICT


# ------------------------------------------------------------------ the draw (a JSON-able spec)


def _area(rng, sides: bool = True) -> list[str]:
    """One area, or a side area and its mirror (half of the time)."""
    name = AREA_NAMES[int(rng.integers(len(AREA_NAMES)))]
    both = bool(rng.random() < 0.5)
    if sides and AREAS[name][2] is not None and both:
        return [name, _mirror_name(name)]
    return [name]


def _radius(rng) -> float:
    return float(rng.uniform(0.35, 0.8))


def _draw_families(rng, seed: int) -> list[str]:
    """1-3 families: ``FAMILIES[seed % 8]`` (so that consecutive seeds cover every family) and 0-2
    others drawn at random; the sparse family always with another."""
    lead = FAMILIES[int(seed) % len(FAMILIES)]
    others = [f for f in FAMILIES if f != lead]
    n_more = int(rng.integers(0, 3))
    if lead == "sparse":
        n_more = max(n_more, 1)
    more = [others[i] for i in rng.choice(len(others), size=n_more, replace=False)]
    return sorted([lead, *more], key=FAMILIES.index)


def _draw_pairs(rng, m: int) -> list[str]:
    """M training poses with variety: one of jaw/mouth, one of eyes/brows, then other groups."""
    groups = list(POSES)
    first = [("jaw", "mouth")[int(rng.integers(2))], ("eyes", "brows")[int(rng.integers(2))]]
    rest = [g for g in groups if g not in first]
    rng.shuffle(rest)
    order = first + rest
    while len(order) < m:  # M = 6 with five groups: a second pose from a random group
        order.append(groups[int(rng.integers(len(groups)))])
    chosen: list[str] = []
    for g in order[:m]:
        options = [p for p in POSES[g] if p not in chosen]
        chosen.append(options[int(rng.integers(len(options)))])
    return chosen


def spec(seed: int) -> dict:
    """The character's draw (families, their parameters, identity, training poses, mixes): JSON-able,
    cheap (no mesh computed)."""
    rng = np.random.default_rng([VERSION, int(seed)])
    families = _draw_families(rng, seed)
    m = 3 if "sparse" in families else int(rng.integers(3, 7))
    pairs = _draw_pairs(rng, m)

    id_w = np.clip(rng.normal(0.0, 0.6, 100), -2.0, 2.0)
    strong = sorted(int(i) for i in rng.choice(20, size=int(rng.integers(2, 5)), replace=False))
    id_w[strong] = rng.uniform(1.4, 2.0, len(strong)) * rng.choice([-1.0, 1.0], len(strong))

    trained = sorted({x for pose in pairs for x in POSES[_pose_group(pose)][pose]})
    params: dict = {}
    for fam in families:
        p: dict = {}
        if fam == "gain":
            p["areas"] = [{"area": _area(rng), "radius": _radius(rng), "gain": float(rng.uniform(1.25, 1.8))}
                          for _ in range(int(rng.integers(1, 4)))]
        elif fam == "direction":
            p["areas"] = [{"area": _area(rng), "radius": _radius(rng),
                           "degrees": float(rng.uniform(15, 30) * rng.choice([-1.0, 1.0]))}
                          for _ in range(int(rng.integers(1, 3)))]
        elif fam == "bulge":
            names = [n for n in _ict_names_static() if n != "mouthClose"]
            p["bumps"] = []
            for _ in range(int(rng.integers(1, 4))):  # half of the bumps on a trained expression
                pool = trained if rng.random() < 0.5 else names
                driver = pool[int(rng.integers(len(pool)))]
                p["bumps"].append(_bump(rng, driver))
            p["correctives"] = []
            for i in rng.choice(len(CORRECTIVES), size=int(rng.integers(1, 3)), replace=False):
                j, k = CORRECTIVES[int(i)]
                if rng.random() < 0.5:
                    j, k = _mirror_name(j), _mirror_name(k)
                p["correctives"].append({"pair": [j, k], **_bump(rng, k)})
        elif fam == "wrinkle":
            p["areas"] = []
            for _ in range(int(rng.integers(1, 3))):
                angle = float(rng.uniform(0, np.pi))
                p["areas"].append({"area": _area(rng), "radius": _radius(rng),
                                   "wavelength_cm": float(rng.uniform(0.6, 1.2)),
                                   "direction": [float(np.cos(angle)), float(np.sin(angle)), 0.0],
                                   "phase": float(rng.uniform(0, 2 * np.pi)),
                                   "amplitude": float(rng.uniform(0.15, 0.35))})
        elif fam == "suppress":
            p["areas"] = [{"area": _area(rng), "radius": _radius(rng), "gain": float(rng.uniform(0.35, 0.8))}
                          for _ in range(int(rng.integers(1, 3)))]
        elif fam == "stretch":
            p["areas"] = []
            for _ in range(int(rng.integers(1, 3))):
                while True:
                    s = rng.uniform(0.7, 1.4, 3)
                    if np.ptp(s) >= 0.25:
                        break
                p["areas"].append({"area": _area(rng), "radius": _radius(rng), "scales": [float(x) for x in s],
                                   "frame_degrees": float(rng.uniform(0, 180))})
        elif fam == "coupling":
            p["couplings"] = []
            seen = [c for c in COUPLINGS if c[0] in trained or _mirror_name(c[0]) in trained]
            for _ in range(int(rng.integers(1, 4))):  # half of them from a trained expression, where one can
                pool = seen if seen and rng.random() < 0.5 else COUPLINGS
                a, b = pool[int(rng.integers(len(pool)))]
                if any(c["from"] in (a, _mirror_name(a)) and c["carries"] in (b, _mirror_name(b))
                       for c in p["couplings"]):
                    continue
                mirror = bool(rng.random() < 0.5)
                flip = bool(rng.random() < 0.5)
                if flip:
                    a, b = _mirror_name(a), _mirror_name(b)
                share = float(rng.uniform(0.25, 0.6))
                p["couplings"].append({"from": a, "carries": b, "share": share})
                if mirror and (_mirror_name(a), _mirror_name(b)) != (a, b):
                    p["couplings"].append({"from": _mirror_name(a), "carries": _mirror_name(b), "share": share})
        elif fam == "sparse":
            p["M"] = 3
        params[fam] = p

    # mixes: 3-4 expressions at weights in [0.2, 1]; each corrective's pair in at least two of them
    names = [n for n in _ict_names_static() if n != "mouthClose"]
    forced = [c["pair"] for c in params.get("bulge", {}).get("correctives", []) for _ in range(2)]
    mixes = []
    for j in range(N_MIXES):
        size = int(rng.integers(3, 5))
        members = list(forced[j]) if j < len(forced) else []
        while len(members) < size:
            e = names[int(rng.integers(len(names)))]
            if e not in members:
                members.append(e)
        mixes.append({e: float(rng.uniform(0.2, 1.0)) for e in members})
    return {"seed": int(seed), "version": VERSION, "families": families, "M": m, "train_poses": pairs,
            "train_expressions": [list(POSES[_pose_group(p)][p]) for p in pairs],
            "identity": {"weights": [round(float(x), 6) for x in id_w], "strong_modes": strong,
                         "strong_weights": [round(float(id_w[i]), 4) for i in strong]},
            "params": params, "mixes": mixes}


def _pose_group(pose: str) -> str:
    return next(g for g in POSES if pose in POSES[g])


def _bump(rng, driver: str) -> dict:
    g = _group_of(driver)
    area = BUMP_AREAS[g][int(rng.integers(len(BUMP_AREAS[g])))]
    if driver.endswith("_R") and AREAS[area][2] is not None:
        area = _mirror_name(area)
    return {"driver": driver, "area": [area], "radius": float(rng.uniform(0.3, 0.6)),
            "amplitude": float(rng.uniform(0.02, 0.06) * rng.choice([-1.0, 1.0], p=[0.3, 0.7]))}


def _ict_names_static() -> list[str]:
    """The 53 ICT expression names, in the file's order (without reading the file: the draw is cheap)."""
    return ["browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
            "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
            "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
            "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward",
            "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L",
            "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L",
            "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
            "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R",
            "mouthUpperUp_L", "mouthUpperUp_R", "noseSneer_L", "noseSneer_R"]


# ------------------------------------------------------------------ geometry


def vertex_normals(rest: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``(V, 3)`` unit area-weighted vertex normals (outward: the ICT winding is counter-clockwise)."""
    p = rest[triangles]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n = np.zeros_like(rest)
    for c in range(3):
        np.add.at(n, triangles[:, c], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def eye_distance(rest: np.ndarray, landmarks: np.ndarray) -> float:
    """Inner eye corners' distance (landmarks 39 and 42)."""
    return float(np.linalg.norm(rest[landmarks[39]] - rest[landmarks[42]]))


def area_center(rest: np.ndarray, landmarks: np.ndarray, area: str) -> np.ndarray:
    """The rest vertex nearest to the area's landmarks' mean plus its offset (on the surface, so that
    the area's mask reaches 1)."""
    ids, offset, side = AREAS[area]
    c = rest[landmarks[list(ids)]].mean(0) + np.asarray(offset, np.float64) * eye_distance(rest, landmarks)
    return rest[int(np.argmin(((rest - c) ** 2).sum(1)))]


def mask(rest: np.ndarray, landmarks: np.ndarray, areas, radius: float) -> np.ndarray:
    """``(V,)`` in [0, 1]: a Gaussian of ``radius`` eye distances around each area's centre, united
    (``1 - Π(1 - m)``)."""
    e = eye_distance(rest, landmarks)
    out = np.zeros(len(rest))
    for a in areas:
        d2 = ((rest - area_center(rest, landmarks, a)) ** 2).sum(1)
        m = np.exp(-d2 / (2 * (radius * e) ** 2))
        out = 1 - (1 - out) * (1 - m)
    return out


def _rotation_about(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """``(V, 3, 3)`` Rodrigues rotations about unit ``axes`` (V, 3) by ``angles`` (V,) radians."""
    k = axes
    kx = np.zeros((len(k), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3)[None] + s * kx + (1 - c) * (kx @ kx)


# ------------------------------------------------------------------ the rigs


def cache_dir() -> Path:
    return Path(os.environ.get("CTJAX_POPULATION_CACHE", "/work/cache/population"))


def identity_rest(s: dict) -> np.ndarray:
    ict = _ict()
    w = np.asarray(s["identity"]["weights"], np.float64)
    return ict["neutral"].astype(np.float64) + np.tensordot(w, ict["identity_deltas"].astype(np.float64), 1)


def rough_deltas(s: dict, use_cache: bool = True) -> np.ndarray:
    """``(53, V, 3)`` float64: DT of the generic neutral + each ICT expression onto the character's
    rest, minus the rest (cached by seed and version)."""
    path = cache_dir() / f"v{VERSION}_seed{s['seed']}.npz"
    rest = identity_rest(s)
    if use_cache and path.exists():
        with np.load(path) as z:
            if np.array_equal(z["rest"], rest):
                return z["deltas"]
    import ctjax

    ict = _ict()
    neutral = ict["neutral"].astype(np.float64)
    poses = neutral[None] + ict["expression_deltas"].astype(np.float64)
    deltas = np.asarray(ctjax.deformation_transfer(neutral, poses, rest, ict["triangles"]), np.float64) - rest[None]
    if use_cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(path.stem + f".{os.getpid()}.tmp.npz")
            np.savez(tmp, rest=rest, deltas=deltas)
            tmp.replace(path)
        except OSError:
            pass
    return deltas


def style_rig(s: dict, rest: np.ndarray, rough: np.ndarray) -> tuple[np.ndarray, list]:
    """The character's fine rig from its rough rig ``(53, V, 3)``: ``(F (53, V, 3), correctives)``,
    correctives a list of ``(j, k, C (V, 3))``."""
    ict = _ict()
    names, tris, lm = ict["names"], ict["triangles"], ict["landmarks"]
    idx = {n: i for i, n in enumerate(names)}
    e = eye_distance(rest, lm)
    normals = vertex_normals(rest, tris)
    n_v = len(rest)
    p = s["params"]

    # expression A carries part of B's motion (before the regional maps: the coupled motion is styled too)
    motion = rough.copy()
    for c in p.get("coupling", {}).get("couplings", []):
        motion[idx[c["from"]]] += c["share"] * rough[idx[c["carries"]]]

    # regional 3x3 maps, composed per vertex
    amap = np.broadcast_to(np.eye(3), (n_v, 3, 3)).copy()
    for a in p.get("gain", {}).get("areas", []):
        amap *= (1 + (a["gain"] - 1) * mask(rest, lm, a["area"], a["radius"]))[:, None, None]
    for a in p.get("suppress", {}).get("areas", []):
        amap *= (1 - (1 - a["gain"]) * mask(rest, lm, a["area"], a["radius"]))[:, None, None]
    for a in p.get("stretch", {}).get("areas", []):
        t = np.radians(a["frame_degrees"])
        frame = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
        s_mat = frame @ np.diag(a["scales"]) @ frame.T
        m = mask(rest, lm, a["area"], a["radius"])[:, None, None]
        amap = ((1 - m) * np.eye(3)[None] + m * s_mat[None]) @ amap
    for a in p.get("direction", {}).get("areas", []):
        m = mask(rest, lm, a["area"], a["radius"])
        amap = _rotation_about(normals, np.radians(a["degrees"]) * m) @ amap
    fine = np.einsum("vab,kvb->kva", amap, motion)

    for a in p.get("wrinkle", {}).get("areas", []):
        m = mask(rest, lm, a["area"], a["radius"])
        ripple = np.sin(2 * np.pi * (rest @ np.asarray(a["direction"])) / a["wavelength_cm"] + a["phase"])
        size = np.linalg.norm(fine, axis=-1)  # (53, V)
        fine = fine + (a["amplitude"] * m * ripple)[None, :, None] * size[..., None] * normals[None]

    for b in p.get("bulge", {}).get("bumps", []):
        fine[idx[b["driver"]]] += (b["amplitude"] * e * mask(rest, lm, b["area"], b["radius"]))[:, None] * normals
    correctives = []
    for c in p.get("bulge", {}).get("correctives", []):
        j, k = (idx[x] for x in c["pair"])
        correctives.append((j, k, (c["amplitude"] * e * mask(rest, lm, c["area"], c["radius"]))[:, None] * normals))
    return fine, correctives


def _weights(s: dict) -> tuple[np.ndarray, np.ndarray, list[str]]:
    names = _ict_names_static()
    idx = {n: i for i, n in enumerate(names)}
    train = np.zeros((len(s["train_expressions"]), len(names)))
    for i, exprs in enumerate(s["train_expressions"]):
        train[i, [idx[x] for x in exprs]] = 1.0
    singles = [n for n in names if n != "mouthClose"]
    test = np.zeros((len(singles) + len(s["mixes"]), len(names)))
    for i, n in enumerate(singles):
        test[i, idx[n]] = 1.0
    for j, mix in enumerate(s["mixes"]):
        for n, w in mix.items():
            test[len(singles) + j, idx[n]] = w
    test_names = [f"single:{n}" for n in singles] + [f"mix:{j}" for j in range(len(s["mixes"]))]
    return train, test, test_names


def evaluate_rig(rest: np.ndarray, deltas: np.ndarray, weights: np.ndarray, correctives=()) -> np.ndarray:
    """``(K, V, 3)``: ``rest + Σ_j w_j D_j + Σ_(j,k) w_j w_k C_jk`` for ``weights`` ``(K, 53)``."""
    out = rest[None] + np.tensordot(weights, deltas, 1)
    for j, k, c in correctives:
        out = out + (weights[:, j] * weights[:, k])[:, None, None] * c[None]
    return out


def character(seed: int, use_cache: bool = True) -> dict:
    """The generated character of ``seed``: the scenarios' arrays plus ``train_names``, ``spec`` (module
    docstring). Deterministic by seed."""
    s = spec(seed)
    ict = _ict()
    rest = identity_rest(s)
    rough = rough_deltas(s, use_cache)
    fine, correctives = style_rig(s, rest, rough)
    train_w, test_w, test_names = _weights(s)
    f32 = np.float32
    return {
        "rest": rest.astype(f32), "triangles": ict["triangles"].astype(np.int32),
        "rough_train": evaluate_rig(rest, rough, train_w).astype(f32),
        "fine_train": evaluate_rig(rest, fine, train_w, correctives).astype(f32),
        "rough_test": evaluate_rig(rest, rough, test_w).astype(f32),
        "fine_test": evaluate_rig(rest, fine, test_w, correctives).astype(f32),
        "test_names": np.array(test_names), "train_names": np.array(s["train_poses"]),
        "train_weights": train_w.astype(f32), "test_weights": test_w.astype(f32),
        "expression_names": np.array(_ict_names_static()), "landmarks": ict["landmarks"].astype(np.int32),
        "spec": s,
    }


# ------------------------------------------------------------------ proof of the same characters

HASHED = ("rest", "rough_train", "fine_train", "rough_test", "fine_test", "train_weights", "test_weights")


def fingerprint(arrays: dict) -> dict:
    """``sha256`` of the float32 arrays (exact, same machine and libraries) and per-array moments
    (sum, sum of squares, a fixed random projection: equal to ~1e-6 relative on any machine, where a
    solve's last bits may differ)."""
    h = hashlib.sha256()
    moments = {}
    for k in HASHED:
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(a.tobytes())
        x = a.astype(np.float64).ravel()
        proj = np.random.default_rng(12345).standard_normal(x.size)
        moments[k] = [float(x.sum()), float((x * x).sum()), float(proj @ x), int(x.size)]
    h.update("\n".join(map(str, arrays["test_names"])).encode())
    return {"sha256": h.hexdigest(), "moments": moments}


def same_character(fp: dict, stored: dict, rtol: float = 1e-6) -> bool:
    """True when ``fp`` (of a regenerated character) proves the stored one: equal hash, or every moment
    within ``rtol`` of the array's scale (``sqrt(n · Σx²)`` for the sums, ``Σx²`` for the squares)."""
    if fp["sha256"] == stored["sha256"]:
        return True
    for k, (s1, s2, sp, n) in stored["moments"].items():
        t1, t2, tp, tn = fp["moments"][k]
        scale = np.sqrt(n * s2)
        if tn != n or abs(t2 - s2) > rtol * s2 or max(abs(t1 - s1), abs(tp - sp)) > rtol * scale:
            return False
    return True


def summary(arrays: dict) -> dict:
    """One character's entry in the frozen sets' file."""
    s = arrays["spec"]
    return {"seed": s["seed"], "families": s["families"], "M": s["M"], "train_poses": s["train_poses"],
            "identity": {"strong_modes": s["identity"]["strong_modes"],
                         "strong_weights": s["identity"]["strong_weights"],
                         "norm": round(float(np.linalg.norm(s["identity"]["weights"])), 4)},
            "eye_distance_cm": round(eye_distance(np.asarray(arrays["rest"], np.float64), arrays["landmarks"]), 5),
            "params": s["params"], "fingerprint": fingerprint(arrays)}


def freeze(path: Path = SETS_FILE) -> dict:
    sets = {"version": VERSION, "generator": "benchmarks/population.py",
            "design": [summary(character(s)) for s in design_seeds()],
            "validation": [summary(character(s)) for s in validation_seeds()]}
    for name, (seeds, reason) in RETIRED_SETS.items():
        sets[name] = {"status": reason, "characters": [summary(character(s)) for s in seeds]}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(sets, indent=1) + "\n")
    tmp.replace(path)
    return sets


def verify(path: Path = SETS_FILE, sets=("design", "validation", *RETIRED_SETS)) -> list[int]:
    """Regenerate the frozen characters; returns the seeds that do not match (empty: all the same)."""
    stored = json.loads(path.read_text())
    bad = []
    for name in sets:
        entries = stored[name]["characters"] if name in RETIRED_SETS else stored[name]
        for entry in entries:
            if not same_character(fingerprint(character(entry["seed"])), entry["fingerprint"]):
                bad.append(entry["seed"])
    return bad


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--show", type=int, metavar="SEED", help="print one character's draw")
    p.add_argument("--freeze", action="store_true", help=f"write {SETS_FILE.relative_to(ROOT)}")
    p.add_argument("--verify", action="store_true", help="regenerate the frozen sets and check their fingerprints")
    a = p.parse_args(argv)
    if not available():
        print(f"skipped: {ICT_NARROW} not found")
        return 0
    if a.show is not None:
        arrays = character(a.show)
        info = summary(arrays)
        print(json.dumps({k: v for k, v in info.items() if k != "fingerprint"}, indent=1))
    if a.freeze:
        sets = freeze()
        for name in ("design", "validation"):
            for c in sets[name]:
                print(f"{name} {c['seed']}: {'+'.join(c['families'])}, M={c['M']}, {', '.join(c['train_poses'])}")
        print(f"wrote {SETS_FILE}")
    if a.verify:
        bad = verify()
        print("all frozen characters regenerate the same" if not bad else f"differ: {bad}")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
