"""Accuracy of Character Transfer and its baselines on a benchmark scenario (RMSE in cm, Table 1 style).

    python benchmarks/accuracy.py                       # ../shared/data/scenarios/ict_style_v1.npz
    python benchmarks/accuracy.py SCENARIO.npz --out DIR
    python benchmarks/accuracy.py --demo [--resolution coarse] [--mixes 8]   # ctjax's procedural faces
    python benchmarks/accuracy.py --held-out [--bound] [--quick] [--save]   # every scenario, held-out tests

A scenario is an ``.npz`` with the arrays of ``ict_style_v1.npz`` (see its README): ``rest``,
``triangles``, ``rough_train``/``fine_train`` (M, V, 3), ``rough_test``/``fine_test`` (K, V, 3),
``test_names`` (``single:<name>`` / ``mix:<j>``), ``subjective_regions`` (T,) and ``landmarks`` (68,)
(only 39 and 42, the inner eye corners, are used). ``reference_rmse_{dt,single,subjective,auto}``
(K,) are compared with when present.

Methods are pluggable: :data:`METHODS` maps a name to ``callable(scenario) -> (K, V, 3)`` outputs
(``scenario`` is a :class:`Scenario`: ``scenario["rough_test"]`` etc., and ``scenario.model(...)``
for a cached fitted model). Add one with ``METHODS["EBFR"] = my_function``.

Writes ``accuracy.md``, ``accuracy.json`` and ``accuracy.csv`` (per-test RMSE) to ``--out``
(default ``benchmarks/out/``, git-ignored; ``benchmarks/results/`` with ``--save``) and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = ROOT.parent / "shared" / "data" / "scenarios" / "ict_style_v1.npz"
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import add_save_option, output_dir  # noqa: E402
from _heldout import held_out_mask  # noqa: E402

#: The paper's monkey (Kato et al., section 4): RMSE in cm, inner eye corners 50 cm apart.
PAPER_EYE_DISTANCE = 50.0
PAPER_RMSE = {"DT": 3.629, "hand-made regions": 0.764, "Character Transfer": 0.611}

#: our method name -> the scenario's reference RMSE array
REFERENCE_KEYS = {
    "DT": "reference_rmse_dt",
    "CT one region": "reference_rmse_single",
    "CT subjective regions": "reference_rmse_subjective",
    "CT auto 16 regions": "reference_rmse_auto",
}


class Scenario(Mapping):
    """The scenario's arrays (read-only mapping) plus a cache of fitted models, so several methods
    can share one fit (``model(regions="auto", blend="slerp")``)."""

    def __init__(self, arrays: Mapping[str, np.ndarray], name: str):
        self.arrays = dict(arrays)
        self.name = name
        self._models: dict = {}

    def __getitem__(self, key):
        return self.arrays[key]

    def __iter__(self):
        return iter(self.arrays)

    def __len__(self):
        return len(self.arrays)

    def model(self, regions: str = "auto", **fit_kw):
        """A fitted :class:`ctjax.CharacterTransfer`: ``regions`` = ``"auto"`` (16 automatic),
        ``"single"`` or ``"subjective"`` (the scenario's hand-made regions)."""
        import ctjax

        key = (regions, tuple(sorted(fit_kw.items())))
        if key not in self._models:
            reg = {"auto": None, "single": "single", "subjective": self["subjective_regions"]}[regions]
            self._models[key] = ctjax.CharacterTransfer.fit(self["rest"], self["triangles"], self["rough_train"],
                                                            self["fine_train"], regions=reg, **fit_kw, method="paper")
        return self._models[key]


def _ct(regions: str, blend: str | None = None) -> Callable[[Scenario], np.ndarray]:
    def run(s: Scenario) -> np.ndarray:
        return s.model(regions).transfer(s["rough_test"], blend=blend)

    return run


#: name -> callable(scenario) -> (K, V, 3). Order = table order; "DT" is the comparison row.
METHODS: dict[str, Callable[[Scenario], np.ndarray]] = {
    "DT": lambda s: np.asarray(s["rough_test"], np.float64),
    "CT one region": _ct("single"),
    "CT subjective regions": _ct("subjective"),
    "CT auto 16 regions": _ct("auto"),
    "CT auto, linear blend": _ct("auto", "linear"),
    "CT auto, log blend": _ct("auto", "log"),
}


def _ebfr(known_weights: bool) -> Callable[[Scenario], np.ndarray]:
    def run(s: Scenario) -> np.ndarray:
        from ctjax._research.ebfr import ebfr_method

        return ebfr_method(s.arrays, known_weights=known_weights)

    return run


def _add_ebfr(methods: dict, arrays) -> dict:
    """EBFR needs the ICT template rig (``source_rest`` + the ICT expressions, from
    ``../shared/data/ict_facekit``) and the scenario's ``train_weights``/``test_weights``: added when
    the scenario has them (ict_style_v1 does; the demo scenario does not)."""
    from ctjax._research.ebfr import ICT_NARROW

    if not (all(k in arrays for k in ("source_rest", "expression_names", "train_weights", "test_weights"))
            and ICT_NARROW.exists()):
        return methods
    with np.load(ICT_NARROW) as ict:
        ict_names = {str(x) for x in ict["expression_names"]}
        same_face = np.shape(arrays["source_rest"]) == ict["neutral"].shape
    if same_face and {str(x) for x in arrays["expression_names"]} <= ict_names:  # an ICT-based scenario
        methods = dict(methods)
        methods["EBFR, own weights"] = _ebfr(False)
        methods["EBFR, known weights"] = _ebfr(True)
    return methods


def rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-test RMSE: sqrt(mean over vertices of the squared vertex distance). ``(K, V, 3)`` -> ``(K,)``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sqrt(((a - b) ** 2).sum(-1).mean(-1))


# ---------------------------------------------------------------- the demo scenario


def demo_landmarks(scn) -> np.ndarray:
    """(68,) landmark ids for a :class:`ctjax.DemoScenario`: only 39 and 42, the inner eye corners, are
    real (the vertex where each eye's lids meet on the nose side); the others repeat landmark 39."""
    rig = scn.character
    tris = np.asarray(rig.triangles)
    nbrs: dict[int, set] = {}
    for a, b, c in tris:
        for p, q in ((a, b), (b, c), (c, a)):
            nbrs.setdefault(int(p), set()).add(int(q))
            nbrs.setdefault(int(q), set()).add(int(p))

    def corner(seam: np.ndarray, end: int, pick) -> int:
        up, lo = (int(v) for v in seam[end])
        common = (nbrs[up] & nbrs[lo]) - {up, lo}
        return pick(common, key=lambda v: rig.rest[v, 0])

    right = corner(np.asarray(rig.seams["eye_R"]), -1, max)  # subject's right eye: -x, inner corner at its +x end
    left = corner(np.asarray(rig.seams["eye_L"]), 0, min)
    lm = np.full(68, right, np.int32)
    lm[42] = left
    return lm


def demo_arrays(resolution: str = "coarse", n_mixes: int = 8, seed: int = 0) -> dict[str, np.ndarray]:
    """``ctjax.make_demo_scenario(...).arrays()`` plus ``landmarks`` (see :func:`demo_landmarks`)."""
    import ctjax

    scn = ctjax.make_demo_scenario(seed=seed, n_mixes=n_mixes, resolution=resolution)
    arrays = dict(scn.arrays())
    arrays["landmarks"] = demo_landmarks(scn)
    return arrays


# ---------------------------------------------------------------- evaluation


def evaluate(scn: Scenario, methods: Mapping[str, Callable] | None = None, log=print) -> dict:
    methods = METHODS if methods is None else methods
    names = [str(n) for n in scn["test_names"]]
    held = held_out_mask(scn)  # every mean is over the held-out tests (repeats of a training pair left out)
    is_single = np.array([n.startswith("single:") for n in names]) & held
    is_mix = np.array([n.startswith("mix:") for n in names]) & held
    fine = np.asarray(scn["fine_test"], np.float64)
    rest = np.asarray(scn["rest"], np.float64)
    lm = np.asarray(scn["landmarks"])
    eye = float(np.linalg.norm(rest[lm[39]] - rest[lm[42]]))

    per_test: dict[str, np.ndarray] = {}
    results: dict[str, dict] = {}
    for name, fn in methods.items():
        t0 = time.perf_counter()
        try:
            out = np.asarray(fn(scn), np.float64)
        except Exception as e:  # a method that fails is reported, not fatal
            log(f"  {name}: FAILED ({type(e).__name__}: {e})")
            results[name] = {"error": f"{type(e).__name__}: {e}"}
            continue
        seconds = time.perf_counter() - t0
        if out.shape != fine.shape:
            raise ValueError(f"method {name!r} returned {out.shape}, expected {fine.shape}")
        e = rmse(out, fine)
        per_test[name] = e
        results[name] = {"seconds": seconds, "finite": bool(np.all(np.isfinite(e)))}
        log(f"  {name}: {seconds:.1f} s (fit, compile and run)")

    dt = per_test.get("DT")
    for name, e_all in per_test.items():
        e = e_all[held]
        worst = int(np.nanargmax(e))
        r = results[name]
        r.update(
            mean_single=float(e_all[is_single].mean()) if is_single.any() else None,
            mean_mix=float(e_all[is_mix].mean()) if is_mix.any() else None,
            mean_all=float(e.mean()),
            worst_test=list(np.asarray(names)[held])[worst],
            worst_rmse=float(e[worst]),
            n_worse_than_dt=None if dt is None else int(np.sum(e > dt[held])),
            vs_dt=None if dt is None else float(e.mean() / dt[held].mean() - 1.0),
            ratio_to_eye=float(e.mean() / eye),
        )
        key = REFERENCE_KEYS.get(name)
        if key is not None and key in scn:
            ref = np.asarray(scn[key], np.float64)
            r.update(reference_mean_all=float(ref[held].mean()),
                     reference_max_abs_diff=float(np.max(np.abs(e_all - ref))))
    return {
        "scenario": scn.name,
        "n_vertices": int(rest.shape[0]),
        "n_triangles": int(np.asarray(scn["triangles"]).shape[0]),
        "n_train": int(np.asarray(scn["rough_train"]).shape[0]),
        "n_tests": len(names),
        "n_held_out": int(held.sum()),
        "repeats_left_out": [n for n, h in zip(names, held) if not h],
        "n_single": int(is_single.sum()),
        "n_mix": int(is_mix.sum()),
        "inner_eye_distance_cm": eye,
        "paper": {"inner_eye_distance_cm": PAPER_EYE_DISTANCE, "rmse_cm": PAPER_RMSE,
                  "ratio_to_eye": {k: v / PAPER_EYE_DISTANCE for k, v in PAPER_RMSE.items()}},
        "methods": results,
        "per_test": {"names": names, **{k: v.tolist() for k, v in per_test.items()}},
    }


def _f(x, fmt="{:.4f}"):
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else fmt.format(x)


def _others(res: dict) -> str:
    n = res["n_held_out"] - res["n_single"] - res["n_mix"]
    return f", {n} other" if n else ""


def markdown(res: dict) -> str:
    eye = res["inner_eye_distance_cm"]
    lines = [
        f"Scenario `{res['scenario']}`: {res['n_vertices']} vertices, {res['n_train']} training pairs, "
        f"{res['n_tests']} tests; inner eye corners {eye:.3f} cm apart. RMSE in cm (mean over tests of the "
        f"per-test RMSE) over the {res['n_held_out']} held-out tests ({res['n_single']} single expressions, "
        f"{res['n_mix']} mixes{_others(res)}): the tests that repeat a training pair are left out "
        f"({', '.join(res['repeats_left_out']) or 'none'}).",
        "",
        f"| method | singles ({res['n_single']}) | mixes ({res['n_mix']}) | held-out ({res['n_held_out']}) | vs DT | "
        "worst test (cm) | tests worse than DT | all / eye distance |",
        "|---|---:|---:|---:|---:|---|---:|---:|",
    ]
    for name, r in res["methods"].items():
        if "error" in r:
            lines.append(f"| {name} | failed: {r['error']} |||||||")
            continue
        vs = "—" if name == "DT" or r["vs_dt"] is None else f"{100 * r['vs_dt']:+.0f} %"
        lines.append(f"| {name} | {_f(r['mean_single'])} | {_f(r['mean_mix'])} | {_f(r['mean_all'])} | {vs} | "
                     f"{r['worst_test']} ({r['worst_rmse']:.4f}) | {r['n_worse_than_dt']} | {r['ratio_to_eye']:.5f} |")
    lines += ["", f"The paper's monkey (inner eye corners {PAPER_EYE_DISTANCE:.0f} cm apart), RMSE / eye distance:", "",
              "| paper | RMSE (cm) | / eye distance |", "|---|---:|---:|"]
    for k, v in PAPER_RMSE.items():
        lines.append(f"| {k} | {v:.3f} | {v / PAPER_EYE_DISTANCE:.5f} |")
    refs = [(n, r) for n, r in res["methods"].items() if "reference_mean_all" in r]
    if refs:
        lines += ["", "Against the scenario's reference implementation (mean over the held-out tests, cm; "
                  "max |difference| over every test's RMSE, the repeats included):", "",
                  "| method | ours | reference | max abs diff per test |", "|---|---:|---:|---:|"]
        for n, r in refs:
            ok = "" if r["reference_max_abs_diff"] < 1e-4 else " **(> 1e-4)**"
            lines.append(f"| {n} | {r['mean_all']:.6f} | {r['reference_mean_all']:.6f} | "
                         f"{r['reference_max_abs_diff']:.2e}{ok} |")
    return "\n".join(lines) + "\n"


def write_csv(res: dict, path: Path, scn: Scenario) -> None:
    pt = res["per_test"]
    methods = [k for k in pt if k != "names"]
    refs = [k for k in REFERENCE_KEYS.values() if k in scn]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["test"] + methods + refs)
        for i, n in enumerate(pt["names"]):
            w.writerow([n] + [f"{pt[m][i]:.7f}" for m in methods] + [f"{float(scn[k][i]):.7f}" for k in refs])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", type=Path, help=f"scenario .npz (default {DEFAULT_SCENARIO})")
    p.add_argument("--demo", action="store_true", help="run on ctjax.make_demo_scenario() instead")
    p.add_argument("--resolution", default="default", help="demo resolution: coarse | default (with --demo)")
    p.add_argument("--mixes", type=int, default=8, help="demo mixes (with --demo)")
    p.add_argument("--out", type=Path, help="output folder (default benchmarks/out/, benchmarks/results/ with --save)")
    add_save_option(p)
    p.add_argument("--methods", nargs="+", help="run only these methods (names of METHODS)")
    p.add_argument("--held-out", action="store_true", help="every scenario in ../shared/data/scenarios and the demo "
                   "face: method='ctjax', its ablations and the paper on the held-out tests (benchmarks/_heldout.py)")
    p.add_argument("--bound", action="store_true", help="with --held-out: also the per-test upper bounds (slow)")
    p.add_argument("--quick", action="store_true", help="with --held-out: DT, the default and its ablations on its own "
                   "settings; the rows that do not depend on the default are kept from the saved full table")
    a = p.parse_args(argv)
    if a.held_out:
        return held_out_main(a)

    import jax

    import ctjax  # noqa: F401

    jax.config.update("jax_enable_x64", True)  # pure calls in float64 too

    if a.demo:
        if a.scenario is not None:
            p.error("give a scenario file or --demo, not both")
        arrays, name = demo_arrays(a.resolution, a.mixes), f"ctjax demo ({a.resolution}, {a.mixes} mixes)"
    else:
        path = a.scenario or DEFAULT_SCENARIO
        if not path.exists():
            p.error(f"scenario not found: {path}")
        with np.load(path) as z:
            arrays, name = {k: z[k] for k in z.files}, path.name
    missing = [k for k in ("rest", "triangles", "rough_train", "fine_train", "rough_test", "fine_test", "test_names",
                           "subjective_regions", "landmarks") if k not in arrays]
    if missing:
        p.error(f"scenario lacks {missing}")
    all_methods = _add_ebfr(METHODS, arrays)
    methods = all_methods if not a.methods else {k: all_methods[k] for k in a.methods}
    scn = Scenario(arrays, name)
    print(f"{name}: {np.asarray(arrays['rest']).shape[0]} vertices, {len(arrays['test_names'])} tests")
    res = evaluate(scn, methods)
    md = markdown(res)
    a.out = output_dir(a) if a.out is None else a.out
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "accuracy.md").write_text(md)
    (a.out / "accuracy.json").write_text(json.dumps(res, indent=1) + "\n")
    write_csv(res, a.out / "accuracy.csv", scn)
    print()
    print(md)
    print(f"wrote {a.out / 'accuracy.md'}, .json, .csv")
    return res


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (never half-written)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def held_out_main(a) -> dict:
    """``--held-out``: every scenario found by glob, then the demo face; ``held_out.md`` / ``.json``."""
    import jax

    import ctjax  # noqa: F401

    jax.config.update("jax_enable_x64", True)  # the held-out figures in float64, as the classic table's

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import _heldout

    out = ROOT / "benchmarks" / ("results" if a.save else "out")
    out.mkdir(parents=True, exist_ok=True)
    results = []
    saved_path = ROOT / "benchmarks" / "results" / "held_out.json"
    saved = json.loads(saved_path.read_text()) if a.quick and saved_path.exists() else []

    def run(arrays, name, **kw):
        if a.quick:
            kw.update(estimators=False, relearned=False, quick=True)
        res = _heldout.evaluate(arrays, name, bound=a.bound, **kw)
        if a.quick:  # the rows that do not depend on the default, from the saved full run
            full = next((r for r in saved if r["scenario"] == name), {"rows": {}})
            res["rows"].update({f"{k} (kept from the full run)": v for k, v in full["rows"].items()
                                if k in _heldout.QUICK_KEPT})
        results.append(res)
        md = _heldout.markdown(results)  # written after each character (a long run keeps what it measured)
        write_atomic(out / "held_out.md", md)
        write_atomic(out / "held_out.json", json.dumps(results, indent=1) + "\n")
        return md

    for path in sorted(DEFAULT_SCENARIO.parent.glob("*.npz")):
        print(path.name, flush=True)
        with np.load(path) as z:
            md = run({k: z[k] for k in z.files}, path.name, estimators=path.name == "ict_style_v1.npz")
    v1 = DEFAULT_SCENARIO.parent / "ict_style_v1.npz"
    if v1.exists():
        print("third character: soft (benchmarks/_heldout.py soft_character, on v1's rough shapes)", flush=True)
        with np.load(v1) as z:
            third = _heldout.soft_character({k: z[k] for k in z.files})
        md = run(third, "soft character (spread-out, saturating motion; on v1's rough shapes)", estimators=False)
    v2 = DEFAULT_SCENARIO.parent / "ict_style_v2.npz"
    if v2.exists():
        print("fifth character: stretch (benchmarks/_heldout.py stretch_character, on v2's rough shapes)", flush=True)
        with np.load(v2) as z:
            fifth = _heldout.stretch_character({k: z[k] for k in z.files})
        md = run(fifth, "stretch character (anisotropic motion, never seen in design; on v2's rough shapes)",
                 estimators=False)
    print("fourth character: ctjax demo face", flush=True)
    md = run(demo_arrays("default", 8), "ctjax demo face (make_demo_scenario, 8 mixes)", estimators=False)
    print(md)
    print(f"wrote {out / 'held_out.md'}, .json")
    return {"results": results}


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
