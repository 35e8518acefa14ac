"""The default method and the paper on a frozen set of generated characters (``population.py``).

    python benchmarks/population_eval.py --set design [--jobs 2] [--save]
    python benchmarks/population_eval.py --set validation --final [--jobs 2] [--save]
    python benchmarks/population_eval.py --set design --seeds 1000 1003      # some characters only
    python benchmarks/population_eval.py --set retired --seeds 5006          # a retired validation character
    python benchmarks/population_eval.py --set design --plot-only --save      # tables and plot from the cache

Per character: ``CharacterTransfer.fit(...)`` with ``method="ctjax"`` (the default) and ``method="paper"``,
then ``transfer`` of every held-out test (a test equal to a training pair is left out), against the
truth. Reported per character: its family mix, M, each method's mean RMSE over DT's mean RMSE, the
number of tests worse than DT (worse: more than 5 % **and** more than a floor above DT's RMSE; the
floor is 1e-3 cm on a face whose inner eye corners are 3.07 cm apart, scaled with the character's
own eye-corner distance), the count by the ratio alone (> 5 %), the worst ratio to DT (DT's RMSE
floored at the floor, so that a test DT gets exactly right counts by how many floors the method
moves away from it; the unfloored worst ratio is in the JSON) and the largest excess over DT (cm).
Per set: the median and the worst of each figure, the totals, and per style family.

Writes ``population_<set>.json``, ``population_<set>.md`` and ``population_<set>.png`` (every held-out
test: its ratio to DT against DT's own RMSE, both log, the boundary of "worse" drawn, one colour per
method) to ``benchmarks/out/`` (``benchmarks/results/`` with ``--save``).

The validation set is meant to be run once, when the method is final: ``--set validation`` needs
``--final``. Each character's result is kept in ``CTJAX_POPULATION_CACHE/eval/`` (default
``/work/cache/population/eval/``), keyed by the seed, the method and a hash of the ``ctjax`` package's
source, so that an interrupted run resumes where it stopped and a changed method is measured anew.
``--jobs N`` runs N characters at once in separate processes (each on one thread).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

METHODS = ("ctjax", "paper")
LABELS = {"ctjax": "default (method='ctjax')", "paper": "paper (method='paper')"}
#: "worse than DT": more than 5 % and more than FLOOR_CM (scaled by the eye distance / FLOOR_EYE_CM) above it
RATIO = 1.05
FLOOR_CM = 1e-3
FLOOR_EYE_CM = 3.07


def source_hash() -> str:
    """sha256 of the ``ctjax`` package's Python sources (the method measured), 16 hex digits."""
    h = hashlib.sha256()
    for p in sorted((ROOT / "ctjax").rglob("*.py")):
        h.update(str(p.relative_to(ROOT)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    import population

    return population.cache_dir() / "eval"


def rmse(a, b) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sqrt(((a - b) ** 2).sum(-1).mean(-1))


def _transfer(model, x) -> tuple[np.ndarray, str]:
    """``model.transfer(x)`` (the public call); where its coefficient check refuses an input, the same
    transfer without the check (``_heldout._transfer``), said so in the result."""
    try:
        return np.asarray(model.transfer(x), np.float64), "transfer"
    except Exception as e:  # noqa: BLE001 - reported in the result, not hidden
        import _heldout

        return _heldout._transfer(model, x), f"unchecked transfer ({type(e).__name__}: {str(e)[:200]})"


def evaluate_character(seed: int, method: str, frozen: dict | None = None) -> dict:
    """One character, one method: per held-out test RMSE of DT and of the method (cm), and timings."""
    import population
    from _heldout import held_out_mask

    import ctjax

    t0 = time.perf_counter()
    arrays = population.character(seed)
    t_gen = time.perf_counter() - t0
    keep = held_out_mask(arrays)
    x = np.asarray(arrays["rough_test"], np.float64)[keep]
    y = np.asarray(arrays["fine_test"], np.float64)[keep]
    t0 = time.perf_counter()
    model = ctjax.CharacterTransfer.fit(arrays["rest"], arrays["triangles"], arrays["rough_train"],
                                        arrays["fine_train"], method=method)
    t_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    out, how = _transfer(model, x)
    t_transfer = time.perf_counter() - t0
    fp = population.fingerprint(arrays)
    rest = np.asarray(arrays["rest"], np.float64)
    risk = None
    if getattr(model, "displacement", None) is not None:  # the default's per-shape risk (its transfer info)
        _, info = model.transfer(x, return_info=True)
        risk = np.asarray(getattr(info, "risk", np.full(len(x), np.nan)), np.float64).tolist()
    return {"seed": int(seed), "method": method, "families": arrays["spec"]["families"], "M": arrays["spec"]["M"],
            "train_poses": arrays["spec"]["train_poses"],
            "eye_distance_cm": population.eye_distance(rest, arrays["landmarks"]),
            "same_as_frozen": None if frozen is None else bool(population.same_character(fp, frozen["fingerprint"])),
            "names": [str(n) for n in np.asarray(arrays["test_names"])[keep]],
            "repeats_left_out": [str(n) for n in np.asarray(arrays["test_names"])[~keep]],
            "dt": rmse(x, y).tolist(), "rmse": rmse(out, y).tolist(), "finite": bool(np.all(np.isfinite(out))),
            "how": how, "seconds": {"generate": t_gen, "fit": t_fit, "transfer": t_transfer}, "risk": risk,
            "source": source_hash()}


def _worker(job) -> dict:
    seed, method, frozen, path = job
    res = evaluate_character(seed, method, frozen)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(res) + "\n")
    tmp.replace(path)
    return res


def _init_worker(threads: bool) -> None:
    if not threads:  # one thread per process: N processes share N cores without oversubscription
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()
        for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[k] = "1"


def character_figures(dt, err, eye_cm: float) -> dict:
    """Figures of one method on one character from per-test RMSE ``err`` and DT's ``dt`` (cm)."""
    dt, err = np.asarray(dt, np.float64), np.asarray(err, np.float64)
    floor = FLOOR_CM * eye_cm / FLOOR_EYE_CM
    ratio = err / np.maximum(dt, floor)  # DT's error floored at the floor: a test DT gets exactly right counts by
    worse = (err > RATIO * dt) & (err - dt > floor)  # how far the method moves away, in floors
    i = int(np.argmax(ratio))
    exact = dt > 0
    raw = float((err[exact] / dt[exact]).max()) if exact.any() else None
    return {"mean_over_dt": float(err.mean() / dt.mean()), "n_worse": int(worse.sum()),
            "n_worse_ratio_only": int((err > RATIO * dt).sum()), "worst_ratio": float(ratio[i]), "worst_index": i,
            "worst_ratio_raw": raw, "n_dt_exact": int((~exact).sum()),
            "max_excess_cm": float((err - dt).max()), "floor_cm": floor,
            "worse_indices": np.flatnonzero(worse).tolist()}


def table(results: dict[int, dict[str, dict]], set_name: str) -> dict:
    """Per character and per set figures from ``{seed: {method: evaluate_character(...)}}``."""
    rows = []
    for seed in sorted(results):
        r = results[seed]
        any_r = next(iter(r.values()))
        row = {"seed": seed, "families": any_r["families"], "M": any_r["M"], "train_poses": any_r["train_poses"],
               "n_held_out": len(any_r["names"]), "dt_mean_cm": float(np.mean(any_r["dt"])),
               "same_as_frozen": any_r["same_as_frozen"], "methods": {}}
        for method, res in r.items():
            f = character_figures(res["dt"], res["rmse"], res["eye_distance_cm"])
            f["worst_test"] = res["names"][f.pop("worst_index")]
            f["worse_tests"] = [res["names"][i] for i in f.pop("worse_indices")]
            f["seconds_fit"] = res["seconds"]["fit"]
            f["seconds_transfer"] = res["seconds"]["transfer"]
            f["how"] = res["how"]
            f["finite"] = res["finite"]
            row["methods"][method] = f
        rows.append(row)
    summary = {}
    for method in METHODS:
        fs = [row["methods"][method] for row in rows if method in row["methods"]]
        if not fs:
            continue
        n_tests = sum(row["n_held_out"] for row in rows if method in row["methods"])
        summary[method] = {
            "characters": len(fs),
            "median_mean_over_dt": statistics.median(f["mean_over_dt"] for f in fs),
            "worst_mean_over_dt": max(f["mean_over_dt"] for f in fs),
            "median_n_worse": statistics.median(f["n_worse"] for f in fs),
            "worst_n_worse": max(f["n_worse"] for f in fs),
            "total_n_worse": sum(f["n_worse"] for f in fs), "total_held_out": n_tests,
            "fraction_worse": sum(f["n_worse"] for f in fs) / n_tests,
            "characters_with_a_worse_test": sum(f["n_worse"] > 0 for f in fs),
            "total_n_worse_ratio_only": sum(f["n_worse_ratio_only"] for f in fs),
            "median_worst_ratio": statistics.median(f["worst_ratio"] for f in fs),
            "worst_ratio": max(f["worst_ratio"] for f in fs),
            "worst_ratio_raw": max((f["worst_ratio_raw"] for f in fs if f["worst_ratio_raw"] is not None),
                                   default=None),
            "worst_excess_cm": max(f["max_excess_cm"] for f in fs),
            "median_fit_seconds": statistics.median(f["seconds_fit"] for f in fs),
        }
    by_family = {}
    for fam in sorted({f for row in rows for f in row["families"]}):
        mine = [row for row in rows if fam in row["families"]]
        by_family[fam] = {"characters": len(mine)}
        for method in METHODS:
            fs = [row["methods"][method] for row in mine if method in row["methods"]]
            if fs:
                by_family[fam][method] = {"median_mean_over_dt": statistics.median(f["mean_over_dt"] for f in fs),
                                          "n_worse": sum(f["n_worse"] for f in fs),
                                          "worst_ratio": max(f["worst_ratio"] for f in fs)}
    return {"set": set_name, "rule": {"ratio": RATIO, "floor_cm": FLOOR_CM, "floor_eye_distance_cm": FLOOR_EYE_CM},
            "characters": rows, "summary": summary, "by_family": by_family}


def markdown(tab: dict) -> str:
    s = tab["summary"]
    n = len(tab["characters"])
    lines = [
        f"Population `{tab['set']}` set: {n} generated characters (`benchmarks/population.py`), held-out tests "
        "(a test equal to a training pair is left out). Mean / DT: mean RMSE over DT's mean RMSE. Worse: more "
        "than 5 % and more than 1e-3 cm (at a 3.07 cm inner-eye-corner distance, scaled with the character's) "
        "above DT; by ratio: more than 5 % above DT, however small. Worst ratio: the largest RMSE / DT's RMSE, DT's "
        "floored at that floor (a test DT gets exactly right counts by how far the method moves from it).", "",
        "| seed | families | M | DT (cm) | paper mean / DT | paper worse (by ratio) | paper worst ratio "
        "| default mean / DT | default worse (by ratio) | default worst ratio | default worst test |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for row in tab["characters"]:
        p, d = row["methods"].get("paper"), row["methods"].get("ctjax")

        def cells(f):
            if f is None:
                return ["—", "—", "—"]
            return [f"{f['mean_over_dt']:.3f}", f"{f['n_worse']} ({f['n_worse_ratio_only']})",
                    f"{f['worst_ratio']:.2f}"]

        worst = "—" if d is None else f"{d['worst_test']} (largest excess {d['max_excess_cm']:+.1e} cm)"
        lines.append(f"| {row['seed']} | {'+'.join(row['families'])} | {row['M']} | {row['dt_mean_cm']:.4f} | "
                     + " | ".join(cells(p)) + " | " + " | ".join(cells(d)) + f" | {worst} |")
    lines += ["", "| method | median mean / DT | worst mean / DT | tests worse (of held-out) | characters with a worse "
              "test | tests worse by ratio alone | median worst ratio | worst ratio | largest excess (cm) "
              "| median fit (s) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for method, f in s.items():
        lines.append(f"| {LABELS[method]} | {f['median_mean_over_dt']:.3f} | {f['worst_mean_over_dt']:.3f} | "
                     f"{f['total_n_worse']} of {f['total_held_out']} ({100 * f['fraction_worse']:.1f} %) | "
                     f"{f['characters_with_a_worse_test']} of {f['characters']} | {f['total_n_worse_ratio_only']} | "
                     f"{f['median_worst_ratio']:.2f} | {f['worst_ratio']:.2f} | {f['worst_excess_cm']:.1e} | "
                     f"{f['median_fit_seconds']:.0f} |")
    fams = tab.get("by_family", {})
    if fams:
        lines += ["", "By family (the characters whose mix has it):", "",
                  "| family | characters | paper median mean / DT | paper worse | paper worst ratio "
                  "| default median mean / DT | default worse | default worst ratio |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for fam, f in fams.items():
            cells = []
            for method in ("paper", "ctjax"):
                m = f.get(method)
                cells += (["—"] * 3 if m is None else
                          [f"{m['median_mean_over_dt']:.3f}", str(m["n_worse"]), f"{m['worst_ratio']:.2f}"])
            lines.append(f"| {fam} | {f['characters']} | " + " | ".join(cells) + " |")
    if tab.get("ctjax_source"):
        lines += ["", f"Measured on ctjax's source `{tab['ctjax_source']}` (sha256 of `ctjax/**/*.py`, 16 digits)"
                  + (f", commit `{tab['commit'][:12]}`." if tab.get("commit") else ".")]
    frozen = [row["same_as_frozen"] for row in tab["characters"]]
    if all(x is True for x in frozen):
        lines += ["", "Every character regenerated the same as in `population_sets.json` (fingerprints checked)."]
    elif any(x is False for x in frozen):
        bad = [row["seed"] for row in tab["characters"] if row["same_as_frozen"] is False]
        lines += ["", f"**Characters that differ from `population_sets.json`: {bad}.**"]
    return "\n".join(lines) + "\n"


def plot(results: dict[int, dict[str, dict]], path: Path, title: str) -> None:
    """Every held-out test: ratio to DT (log) against DT's RMSE (log, scaled to a 3.07 cm eye distance)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120)
    colours = {"paper": "tab:orange", "ctjax": "tab:blue"}
    lo = 1e-7  # tests where DT is exact (RMSE 0) are drawn at this DT error
    y_all = []
    for method in ("paper", "ctjax"):
        xs, ys, ws = [], [], []
        for r in results.values():
            if method not in r:
                continue
            res = r[method]
            scale = FLOOR_EYE_CM / res["eye_distance_cm"]
            dt, err = np.asarray(res["dt"]), np.asarray(res["rmse"])
            xs.append(np.maximum(dt * scale, lo))
            ys.append(np.maximum(err, 1e-300) / np.maximum(dt, 1e-300))
            ws.append((err > RATIO * dt) & ((err - dt) * scale > FLOOR_CM))
        if xs:
            x, y, worse = np.concatenate(xs), np.clip(np.concatenate(ys), 1e-3, 1e3), np.concatenate(ws)
            y_all.append(y)
            edge = x <= lo  # DT (nearly) exact: off the scale, drawn as triangles at the left edge
            ax.scatter(x[~edge], y[~edge], s=6, alpha=0.5, color=colours[method], edgecolors="none",
                       label=f"{LABELS[method]}: {len(x)} tests, {int(worse.sum())} worse")
            ax.scatter(x[edge], y[edge], s=18, marker="<", alpha=0.6, color=colours[method], edgecolors="none",
                       label=f"  of them DT exact (RMSE < 1e-7 cm): {int(edge.sum())}, {int((edge & worse).sum())} "
                       "worse (off the scale)")
            inside = worse & ~edge
            ax.scatter(x[inside], y[inside], s=22, facecolors="none", edgecolors=colours[method], linewidths=0.8)
    grid = np.logspace(-7, 1, 400)
    ax.plot(grid, np.maximum(RATIO, 1 + FLOOR_CM / grid), color="k", lw=1,
            label="worse than DT above this line (> 5 % and > 1e-3 cm)")
    ax.axhline(1.0, color="grey", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo * 0.8, 10)
    y = np.concatenate(y_all) if y_all else np.ones(1)
    ax.set_ylim(min(0.05, y.min()) * 0.8, max(20.0, y.max()) * 1.25)
    ax.set_xlabel("DT's RMSE against the truth (cm, at a 3.07 cm inner-eye-corner distance)", fontsize=9)
    ax.set_ylabel("method's RMSE / DT's RMSE (clipped to 1e-3..1e3; circled: worse)", fontsize=8)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def main(argv=None) -> int:
    import population
    from _common import add_save_option, output_dir

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", choices=("design", "validation", "retired"), required=True,
                   help="retired: the retired validation sets' characters, measured like design characters")
    p.add_argument("--final", action="store_true", help="required with --set validation: the method is final")
    p.add_argument("--seeds", type=int, nargs="+", help="only these characters of the set")
    p.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    p.add_argument("--jobs", type=int, default=1, help="characters evaluated at once, in separate processes")
    p.add_argument("--plot-only", action="store_true", help="tables and plot from the cached results only")
    p.add_argument("--source", help="with --plot-only: the cached results of this ctjax source hash (default: "
                   "the current sources')")
    add_save_option(p)
    a = p.parse_args(argv)
    if a.set == "validation" and not a.final:
        p.error("the validation set is run once, when the method is final: add --final")
    if not population.available():
        print(f"skipped: {population.ICT_NARROW} not found")
        return 0
    stored = json.loads(population.SETS_FILE.read_text())
    if a.set == "retired":
        frozen = {c["seed"]: c for name in population.RETIRED_SETS for c in stored[name]["characters"]}
        seeds = population.retired_seeds()
    else:
        frozen = {c["seed"]: c for c in stored[a.set]}
        seeds = population.design_seeds() if a.set == "design" else population.validation_seeds()
    if a.seeds:
        unknown = sorted(set(a.seeds) - set(seeds))
        if unknown:
            p.error(f"not in the {a.set} set: {unknown}")
        seeds = [s for s in seeds if s in a.seeds]
    if a.source and not a.plot_only:
        p.error("--source reads cached results: use it with --plot-only")
    src = a.source or source_hash()
    jobs, results = [], {}
    for seed in seeds:
        for method in a.methods:
            path = cache_dir() / a.set / f"{seed}_{method}_{src}.json"
            if path.exists():
                results.setdefault(seed, {})[method] = json.loads(path.read_text())
            elif not a.plot_only:
                jobs.append((seed, method, frozen.get(seed), path))
    print(f"{a.set} set: {len(seeds)} characters x {len(a.methods)} methods; {len(jobs)} to run, "
          f"{sum(len(r) for r in results.values())} cached (ctjax source {src})", flush=True)
    t0 = time.perf_counter()
    if jobs and a.jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(a.jobs, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                 initargs=(False,)) as ex:
            futures = {ex.submit(_worker, j): j for j in jobs}
            for fut in as_completed(futures):
                res = fut.result()
                results.setdefault(res["seed"], {})[res["method"]] = res
                _log(res, t0)
    else:
        for j in jobs:
            res = _worker(j)
            results.setdefault(res["seed"], {})[res["method"]] = res
            _log(res, t0)
    if not results:
        print("nothing measured yet")
        return 1
    tab = table(results, a.set)
    tab["ctjax_source"] = src
    tab["commit"] = _git_head() if src == source_hash() else None  # the checkout measured, when it is this one
    out = output_dir(a)
    _write(out / f"population_{a.set}.json", json.dumps(tab, indent=1) + "\n")
    md = markdown(tab)
    _write(out / f"population_{a.set}.md", md)
    plot(results, out / f"population_{a.set}.png",
         f"{a.set} set: every held-out test of {len(results)} generated characters")
    print(md)
    print(f"wrote {out / f'population_{a.set}'}.{{json,md,png}}")
    return 0


def _git_head() -> str | None:
    import subprocess

    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _log(res: dict, t0: float) -> None:
    f = character_figures(res["dt"], res["rmse"], res["eye_distance_cm"])
    s = res["seconds"]
    print(f"  {res['seed']} {res['method']}: mean/DT {f['mean_over_dt']:.3f}, worse {f['n_worse']} "
          f"({f['n_worse_ratio_only']} by ratio), worst ratio {f['worst_ratio']:.2f}; fit {s['fit']:.0f} s, "
          f"transfer {s['transfer']:.0f} s [{time.perf_counter() - t0:.0f} s]", flush=True)


if __name__ == "__main__":
    sys.exit(main())
