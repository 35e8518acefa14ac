"""``ctjax demo``: the whole method on procedural faces, with a table, pictures and OBJ files, in < 90 s.

:func:`run_demo` generates the demo scenario (:func:`ctjax.make_demo_scenario`: a human-like source
rig, a stylised character, 4 training pairs, every single expression and random mixes as tests; the
rough shapes are Deformation Transfer of the source poses), fits the default method
(``method="ctjax"``, :class:`ctjax.DisplacementMethod`) and, beside it, the paper's method three ways
(automatic regions, one region, the hand-made "subjective" regions) and with its learned amplitude,
sculpts every test shape with each, and writes to the output folder:

- ``report.md`` / ``report.json``: the paper's Table 1 (RMSE in cm against the character's own
  shapes, mean over singles, mixes, all), per-expression errors of every method, timings, versions;
- ``error_maps.png``: the paper's Figure 5 (DT, the default method, the paper's method with automatic
  regions and the truth for held-out test shapes);
- ``regions.png``: the paper's Figure 3 (the regions after each level of the segmentation tree);
- ``sculpted/`` and ``rough/``: OBJ rig folders (``neutral.obj`` + ``<expression>.obj``) of the
  default method's and the DT shapes.

The paper's three models share one compiled transfer: their region memberships are padded with empty
regions to the same count (an empty region gets coefficient 0 and no triangle uses it), so JAX
compiles once instead of three times.

Output safety: a non-empty existing folder is refused unless ``force``; with ``force`` only the
files above are replaced (an existing ``sculpted/`` or ``rough/`` only when it holds nothing but
files the demo writes). Every file is written atomically (a temporary sibling, then ``os.replace``).
"""

from __future__ import annotations

import datetime
import functools
import json
import os
import platform
import re
import sys
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from .._base.files import write_atomic
from .._base.precision import numpy_boundary
from .._base.version import __version__
from .._model.model import CharacterTransfer
from . import facegen

__all__ = ["run_demo"]

_REPORT_MD = "report.md"
_REPORT_JSON = "report.json"
_ERROR_PNG = "error_maps.png"
_REGIONS_PNG = "regions.png"
_SCULPTED = "sculpted"
_ROUGH = "rough"
_FILES = (_REPORT_MD, _REPORT_JSON, _ERROR_PNG, _REGIONS_PNG)
_FOLDERS = (_SCULPTED, _ROUGH)
_RIG_EXTRAS = ("neutral.obj", "shapes.txt")

#: method key -> label, in table order.
METHODS = {
    "dt": "DT (rough input)",
    "ct_one": "CT, one region",
    "ct_subjective": "CT, hand-made regions",
    "ct_auto": "CT, automatic regions",
    "ct_amplitude": "CT + learned amplitude",
    "default": "ctjax default method",
}
_STEPS = 10


def file_name(test_name: str) -> str:
    """A safe file stem for a test name: ``single:jawOpen`` -> ``jawOpen``, ``mix:0`` -> ``mix_0``."""
    kind, _, rest = test_name.partition(":")
    stem = rest if kind == "single" and rest else test_name.replace(":", "_")
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", stem).lstrip(".")
    return stem or "shape"


# ----------------------------------------------------------------------------------------------------
# The output folder


def _expected_stems(seed: int, n_mixes: int) -> set[str]:
    from .facegen import EXPRESSION_NAMES, _demo_weights

    return {file_name(n) for n in _demo_weights(EXPRESSION_NAMES, seed, n_mixes)[2]}


def _check_out(out: Path, force: bool, stems: set[str]) -> None:
    """Refuse an output we must not write into, before any work is done."""
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not force:
        raise FileExistsError(f"{out}: folder exists and is not empty; choose another folder, or use --force "
                              f"(force=True) to replace the demo's own files in it (other files are left alone)")
    for name in _FILES:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            raise IsADirectoryError(f"{p}: is a folder; the demo writes a file there and will not replace it")
    allowed = {f"{s}.obj" for s in stems} | set(_RIG_EXTRAS)
    for name in _FOLDERS:
        p = out / name
        if not (p.exists() or p.is_symlink()):
            continue
        if p.is_symlink() or not p.is_dir():
            raise FileExistsError(f"{p}: exists and is not a folder the demo wrote; not replacing it")
        foreign = sorted(c.name for c in p.iterdir() if c.name not in allowed or not c.is_file())
        if foreign:
            raise FileExistsError(f"{p}: holds files the demo does not write ({', '.join(foreign[:3])}"
                                  f"{', ...' if len(foreign) > 3 else ''}); not replacing it, even with force")


def _save_folder(rig, path: Path) -> None:
    from .._rigs.io import save_rig

    if path.is_dir() and not (path / "neutral.obj").is_file():
        # checked by _check_out: only files the demo writes (or nothing) are in it; save_rig replaces
        # only OBJ rig folders, so clear this one file by file (never the folder itself).
        for child in path.iterdir():
            child.unlink()
        path.rmdir()
    save_rig(rig, path, force=True)


# ----------------------------------------------------------------------------------------------------
# Metrics, report


def _rmse(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-shape RMSE (cm): ``sqrt(mean_v ‖pred_v − truth_v‖²)``, shape ``(K,)``."""
    return np.sqrt(np.mean(np.sum((pred - truth) ** 2, axis=-1), axis=-1))


def _versions() -> dict[str, Any]:
    import jax


    def ver(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count()
    return {
        "ctjax": __version__, "jax": jax.__version__, "jaxlib": ver("jaxlib"), "numpy": np.__version__,
        "scipy": ver("scipy"), "matplotlib": ver("matplotlib"), "python": platform.python_version(),
        "platform": platform.platform(), "machine": platform.machine(), "cpu_cores": cores,
        "jax_backend": jax.default_backend(), "jax_x64": bool(jax.config.jax_enable_x64),
    }  # fmt: skip


def _left_out(counts: dict[str, Any]) -> str:
    """The training examples left out of the means, in words."""
    names = counts["training_left_out"]
    return (", ".join(names) + " (a training pair, exact by construction)") if names else "none"


def _table_md(table: dict[str, dict[str, float]], counts: dict[str, int]) -> str:
    dt_all = table["dt"]["all"]
    lines = [f"| method | singles ({counts['singles']}) | mixes ({counts['mixes']}) | all ({counts['all']}) | vs DT |",
             "|---|---:|---:|---:|---:|"]
    for key, label in METHODS.items():
        if key not in table:
            continue
        row = table[key]
        rel = "—" if key == "dt" else f"{100.0 * (row['all'] / dt_all - 1.0):+.0f} %"
        lines.append(f"| {label} | {row['singles']:.4f} | {row['mixes']:.4f} | {row['all']:.4f} | {rel} |")
    return "\n".join(lines)


def _table_text(table: dict[str, dict[str, float]], counts: dict[str, int]) -> str:
    head = f"  {'RMSE (cm)':<24}{'singles':>9}{'mixes':>9}{'all':>9}   vs DT"
    lines = [head, "  " + "-" * (len(head) - 2)]
    dt_all = table["dt"]["all"]
    for key, label in METHODS.items():
        row = table[key]
        rel = "" if key == "dt" else f"{100.0 * (row['all'] / dt_all - 1.0):+.0f} %"
        lines.append(f"  {label:<24}{row['singles']:>9.4f}{row['mixes']:>9.4f}{row['all']:>9.4f}   {rel}")
    lines.append(f"  (mean per-shape RMSE over the held-out tests: {counts['singles']} single expressions, "
                 f"{counts['mixes']} mixes, all {counts['all']}; left out: {_left_out(counts)})")
    return "\n".join(lines)


def _report_md(rep: dict[str, Any]) -> str:
    sc = rep["scenario"]
    per = rep["per_expression"]
    keys = list(METHODS)
    lines = [
        "# ctjax demo report", "",
        f"Character Transfer on the procedural demo faces (seed {rep['seed']}, resolution {sc['resolution']!r}: "
        f"{sc['vertices']} vertices, {sc['triangles']} triangles). Trained on {len(sc['training'])} pairs "
        f"({', '.join(sc['training'])}); tested on {sc['tests']} shapes. Errors are per-shape RMSE in cm "
        "against the character's own (fine) shapes; DT is the rough input CT starts from.", "",
        "## Table 1: mean RMSE (cm) over the held-out tests", "", _table_md(rep["rmse_cm"], rep["counts"]), "",
        f"Held-out: the {rep['counts']['all']} of the {rep['counts']['tests_with_training']} tests whose input is not "
        f"a training pair. Left out: {_left_out(rep['counts'])}; `report.json` has the means with it too "
        "(`rmse_cm_with_training`).", "",
        f"Automatic regions: {rep['regions']['levels']} levels, {rep['regions']['automatic']} regions; hand-made: "
        f"{rep['regions']['subjective']} regions.", "",
        "ctjax default: the library's default method (`CharacterTransfer.fit(...)`, `method=\"ctjax\"`; "
        "`ctjax.DisplacementMethod`): a per-vertex displacement map of the rough motion learned from the training "
        "pairs, every setting chosen on held-out training pairs. The CT rows are the paper's method "
        "(`method=\"paper\"`; `ctjax.PaperMethod`).", "",
        "CT + learned amplitude (beyond the paper, `ctjax.gain_field`): every rough shape is first "
        "amplified by a "
        "per-vertex gain fitted to the training pairs (ridge toward 1 = DT, shrink "
        f"{rep['amplitude_shrink']:.3g} learned on held-out pairs), then sculpted by CT with the automatic regions "
        "(`CharacterTransfer.fit(..., method=\"paper\", gain=\"learned\")`).", "",
        "## Pictures", "",
        f"Error maps (Figure 5): `{_ERROR_PNG}`: DT, {METHODS[rep['error_maps']['method']]} and "
        f"{METHODS[_PAPER_MAP]} on held-out shapes "
        f"({', '.join(rep['error_maps']['titles'])}); one colour scale per row, clipped at the row's "
        f"{rep['error_maps']['percentile']:g}th percentile of vertex error.", "", f"![error maps]({_ERROR_PNG})", "",
        f"Regions at each level of the segmentation tree (Figure 3): `{_REGIONS_PNG}`", "",
        f"![regions]({_REGIONS_PNG})", "",
        "## Per-expression RMSE (cm)", "",
        "| test shape | " + " | ".join(METHODS[k] for k in keys) + " |",
        "|---|" + "---:|" * len(keys),
    ]  # fmt: skip
    for name, row in per.items():
        shown = [f"{row[k]['rmse_cm']:.4f}" for k in keys]
        best = min(shown, key=float)
        cells = [f"**{c}**" if c == best else c for c in shown]
        label = f"{name} (training example, not in the means)" if row["training_example"] else name
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "Bold: the smallest error of the row (at the precision shown). A training example is "
              "reproduced exactly by the paper's method (the CT rows, any regions), by construction; the "
              f"row of {METHODS['default']} shows its own error there."]
    lines += ["", "## Timings (s)", "", "| step | seconds |", "|---|---:|"]
    lines += [f"| {s['step']} | {s['seconds']:.2f} |" for s in rep["timings"]["steps"]]
    lines.append(f"| **total (run_demo)** | **{rep['timings']['total_s']:.2f}** |")
    lines += ["", "## Files", ""]
    lines += [f"- `{f}`: {what}" for f, what in rep["files"].items()]
    lines += ["", "## Versions", ""]
    lines += [f"- {k}: {v}" for k, v in rep["versions"].items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------
# The demo


class _Progress:
    def __init__(self, quiet: bool, total: int):
        self.quiet, self.total, self.steps, self.n = quiet, total, [], 0

    def say(self, text: str = "") -> None:
        if not self.quiet:
            print(text, flush=True)

    def run(self, label: str, fn: Callable[[], Any]) -> Any:
        self.n += 1
        if not self.quiet:
            print(f"[{self.n:2d}/{self.total}] {label} ...", end="", flush=True)
        t = time.perf_counter()
        result = fn()
        dt = time.perf_counter() - t
        self.steps.append({"step": label, "seconds": round(dt, 3)})
        if not self.quiet:
            print(f" {dt:.1f} s", flush=True)
        return result


def _pad_regions(model, n_regions: int):
    """The model with its membership padded by empty regions to ``n_regions`` rows (same results:
    an empty region gets coefficient 0 and no triangle uses it), so every model's transfer has the
    same shapes and reuses one compiled function."""
    import equinox as eqx
    import jax.numpy as jnp

    memb = model.membership
    extra = n_regions - memb.shape[0]
    if extra <= 0:
        return model
    padded = jnp.concatenate([memb, jnp.zeros((extra, memb.shape[1]), memb.dtype)])
    return eqx.tree_at(lambda m: m.membership, model, padded)


def _pick_rows(names: tuple[str, ...], dt_err: np.ndarray, ct_err: np.ndarray, trained: np.ndarray,
               n_singles: int = 2, n_mixes: int = 2) -> list[int]:
    """Rows for the error maps, all held out (no training example, where CT is exact by construction):
    the single expressions with the largest DT errors (one of each mirrored pair, ``_L``/``_R``,
    ``Left``/``Right``), the test where CT is most worse than DT if there is one, then the mixes
    with the largest DT errors."""
    held = ~trained
    singles = [i for i, n in enumerate(names) if n.startswith("single:") and held[i]]
    mixes = [i for i, n in enumerate(names) if not n.startswith("single:") and held[i]]
    rows, seen = [], set()
    for i in sorted(singles, key=lambda i: -dt_err[i]):
        family = re.sub(r"(_[LR]|Left|Right)$", "", names[i])
        if family not in seen and len(rows) < n_singles:
            rows.append(i)
            seen.add(family)
    worse = [i for i in np.flatnonzero(held & (ct_err > dt_err)) if i not in rows]
    if worse:
        rows.append(int(max(worse, key=lambda i: ct_err[i] / max(dt_err[i], 1e-12))))
    return rows + sorted(i for i in sorted(mixes, key=lambda i: -dt_err[i])[:n_mixes] if i not in rows)


def _held_out_table(errs: dict[str, np.ndarray], is_single: np.ndarray, keep: np.ndarray) -> dict:
    """Method -> mean RMSE over the tests ``keep`` marks: singles, mixes, all (NaN where none)."""
    def mean(e, m):
        return float(e[m].mean()) if m.any() else float("nan")

    return {k: {"singles": mean(e, keep & is_single), "mixes": mean(e, keep & ~is_single), "all": mean(e, keep)}
            for k, e in errs.items()}


def _scores(sc, preds: dict[str, Any]) -> dict[str, Any]:
    """Per-test errors of every method and their means over the held-out tests (a test whose weights
    equal a training pair's is a training example, left out) and, for reference, over all tests."""
    errs = {k: _rmse(np.asarray(v), sc.fine_test) for k, v in preds.items()}
    maxes = {k: np.linalg.norm(np.asarray(v) - sc.fine_test, axis=-1).max(axis=-1) for k, v in preds.items()}
    names = sc.test_names
    is_single = np.array([n.startswith("single:") for n in names])
    trained = np.array([any(np.array_equal(w, t) for t in sc.train_weights) for w in sc.test_weights])
    held = ~trained
    counts = {"singles": int((held & is_single).sum()), "mixes": int((held & ~is_single).sum()),
              "all": int(held.sum()), "training_left_out": [n for n, t in zip(names, trained) if t],
              "tests_with_training": len(names)}  # fmt: skip
    return {"errs": errs, "maxes": maxes, "trained": trained, "counts": counts,
            "table": _held_out_table(errs, is_single, held),
            "table_with_training": _held_out_table(errs, is_single, np.ones_like(held))}


def _fit_models(prog: _Progress, sc) -> tuple[dict[str, Any], int]:
    """The three CT models (automatic regions, one region, hand-made) and their common region count."""
    def fit_all():
        args = (sc.rest, sc.triangles, sc.rough_train, sc.fine_train)
        # the demo tables show the paper and its amplitude
        fit = functools.partial(CharacterTransfer.fit, method="paper")
        return {"ct_auto": fit(*args), "ct_one": fit(*args, regions="single"),
                "ct_subjective": fit(*args, regions=sc.subjective_regions)}

    models = prog.run("fitting CT: automatic regions (4-level tree), one region, hand-made", fit_all)
    n_reg = max(m.n_regions for m in models.values())
    models["default"] = prog.run(
        "fitting the default method (its displacement map, learned on held-out training pairs)",
        lambda: CharacterTransfer.fit(sc.rest, sc.triangles, sc.rough_train, sc.fine_train,
                                      regions=np.asarray(models["ct_auto"].regions), method="ctjax"))
    return models, n_reg


def _sculpt_all(prog: _Progress, sc, models: dict[str, Any], n_reg: int) -> tuple[dict[str, Any], float]:
    """Every test shape by every method (one compiled transfer: the models are padded to ``n_reg``
    regions), and the learned amplitude's shrink."""
    preds = {"dt": sc.rough_test}
    preds["ct_auto"] = prog.run(f"sculpting {len(sc.test_names)} shapes, CT automatic regions (JIT included)",
                                lambda: _pad_regions(models["ct_auto"], n_reg).transfer(sc.rough_test))
    preds.update(prog.run("sculpting them with CT one region and hand-made regions (compiled code reused)",
                          lambda: {k: _pad_regions(models[k], n_reg).transfer(sc.rough_test)
                                   for k in ("ct_one", "ct_subjective")}))

    def amplitude():  # ctjax._stages.amplitude: the gain's shrink learned on held-out training pairs, same regions
        m = CharacterTransfer.fit(sc.rest, sc.triangles, sc.rough_train, sc.fine_train,
                                  regions=np.asarray(models["ct_auto"].regions), gain="learned", method="paper")
        return m.gain_shrink, _pad_regions(m, n_reg).transfer(sc.rough_test)

    shrink, preds["ct_amplitude"] = prog.run(
        "learning the character's amplitude on held-out training pairs, and sculpting with it", amplitude)
    preds["default"] = prog.run(f"sculpting the {len(sc.test_names)} shapes with the default method",
                                lambda: models["default"].transfer(sc.rough_test))
    return {k: preds[k] for k in METHODS}, float(shrink)


_MAP_METHOD = "default"
_PAPER_MAP = "ct_auto"
_MAP_PERCENTILE = 99.0


def _draw_error_maps(path: Path, sc, preds: dict[str, Any], scores: dict[str, Any]) -> dict[str, Any]:
    """The error maps of DT, the default method and the paper's (automatic regions) on held-out tests,
    one colour scale per row
    (clipped at the row's 99th percentile of vertex error, so one shape cannot wash out another)."""
    from .._base.render import render_error_maps

    errs = scores["errs"]
    rows = _pick_rows(sc.test_names, errs["dt"], errs[_MAP_METHOD], scores["trained"])
    truth = sc.fine_test[rows]
    shown = {"DT": np.asarray(preds["dt"])[rows], "ctjax default": np.asarray(preds[_MAP_METHOD])[rows],
             "paper, auto regions": np.asarray(preds[_PAPER_MAP])[rows]}
    err = np.stack([np.linalg.norm(p - truth, axis=-1) for p in shown.values()], axis=1)  # (rows, 3, V)
    tops = [float(np.percentile(e, _MAP_PERCENTILE)) for e in err]
    titles = [file_name(sc.test_names[i]) + (" (worse than DT)" if errs[_MAP_METHOD][i] > errs["dt"][i] else "")
              for i in rows]
    render_error_maps(path, sc.triangles, truth, shown, row_titles=titles, vmax=tops,
                      title=f"held-out test shapes: DT, {METHODS[_MAP_METHOD]} and {METHODS[_PAPER_MAP]} (the "
                            "paper's method) against the truth; one colour scale per row",
                      bar_label=f"vertex error (cm), clipped at the row's {_MAP_PERCENTILE:g}th pct.")
    return {"shapes": [sc.test_names[i] for i in rows], "method": _MAP_METHOD, "paper": _PAPER_MAP, "titles": titles,
            "vmax_cm": tops, "percentile": _MAP_PERCENTILE}


def _draw_regions(path: Path, sc, model) -> int:
    from .._base.render import render_regions

    levels = np.asarray(model.region_levels)
    subj = np.asarray(sc.subjective_regions)
    titles = [f"level {i + 1}: {len(np.unique(r))} regions" for i, r in enumerate(levels)]
    titles.append(f"hand-made: {len(np.unique(subj))} regions")
    render_regions(path, sc.rest, sc.triangles, [*levels, subj], titles=titles)
    return int(levels.shape[0])


def _write_objs(out: Path, sc, sculpted) -> None:
    from .._rigs.rig import Rig

    stems = [file_name(n) for n in sc.test_names]
    for folder, shapes in ((_SCULPTED, sculpted), (_ROUGH, sc.rough_test)):
        _save_folder(Rig(sc.rest, sc.triangles, stems, np.asarray(shapes)), out / folder)


def _files(maps: dict[str, Any]) -> dict[str, str]:
    shapes = ", ".join(maps["titles"])
    return {
        _REPORT_MD: "this report, readable", _REPORT_JSON: "the same numbers, for machines",
        _ERROR_PNG: f"error maps (Figure 5) of held-out shapes: DT, {METHODS[maps['method']]}, "
                    f"{METHODS[maps['paper']]} and the truth for {shapes}",
        _REGIONS_PNG: "regions after each level of the segmentation tree (Figure 3), and the hand-made ones",
        f"{_SCULPTED}/": "OBJ rig folder: neutral.obj + one <expression>.obj per test shape, sculpted by the "
                         "default method",
        f"{_ROUGH}/": "OBJ rig folder: the same shapes as Deformation Transfer made them (CT's input)",
    }  # fmt: skip


def _report(out: Path, seed: int, resolution, n_mixes: int, sc, models, n_levels: int, shrink: float,
            scores: dict[str, Any], maps: dict[str, Any], prog: _Progress, total: float) -> dict[str, Any]:
    """The content of ``report.json`` (and the dict :func:`run_demo` returns)."""
    errs, maxes, trained, names = scores["errs"], scores["maxes"], scores["trained"], sc.test_names
    table = scores["table"]
    return {
        "ctjax_demo_report": 2,
        "out": str(out.resolve()),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "seed": seed,
        "scenario": {"resolution": resolution, "vertices": int(sc.rest.shape[0]), "triangles": len(sc.triangles),
                     "training": ["+".join(c) for c in facegen.TRAIN_COMBINATIONS], "tests": len(names),
                     "mixes": n_mixes},
        "methods": dict(METHODS),
        "rmse_cm": table,
        "counts": scores["counts"],
        "rmse_cm_with_training": scores["table_with_training"],
        "ct_better_than_dt": bool(table["ct_auto"]["all"] < table["dt"]["all"]),
        "default_better_than_dt": bool(table["default"]["all"] < table["dt"]["all"]),
        "regions": {"levels": n_levels, "automatic": models["ct_auto"].n_regions, "one": models["ct_one"].n_regions,
                    "subjective": models["ct_subjective"].n_regions},
        "amplitude_shrink": shrink,
        "per_expression": {n: {**{k: {"rmse_cm": float(errs[k][i]), "max_cm": float(maxes[k][i])} for k in METHODS},
                               "training_example": bool(trained[i])} for i, n in enumerate(names)},
        "error_maps": maps,
        "files": _files(maps),
        "timings": {"steps": prog.steps, "total_s": round(total, 3)},
        "versions": _versions(),
        "command": " ".join(sys.argv) if sys.argv and sys.argv[0] else None,
    }  # fmt: skip


@numpy_boundary
def run_demo(out: str | os.PathLike = "ctjax-demo", *, force: bool = False, quiet: bool = False, seed: int = 0,
             _resolution: str | float = "default", _n_mixes: int = 8) -> dict[str, Any]:
    """Run the whole method on the procedural demo faces and write a report, pictures and OBJ files.

    Every mean reported is over the held-out tests: a test whose expression weights equal a training
    pair's (``single:jawOpen`` here) is a training example (reproduced exactly by the paper's method,
    by construction) and left out of the means (``report.json`` also has the means with it, ``rmse_cm_with_training``).

    Args:
        out: the output folder (created if missing). A non-empty existing folder is refused unless
            ``force``.
        force: write into a non-empty folder, replacing only the demo's own files (``report.md``,
            ``report.json``, ``error_maps.png``, ``regions.png``, ``sculpted/``, ``rough/``); other
            files are left alone, and ``sculpted/`` / ``rough/`` are replaced only when they hold
            nothing but files the demo writes.
        quiet: print nothing (no progress, no table).
        seed: the demo scenario's seed.
        _resolution, _n_mixes: smaller scenarios for tests (private).

    Returns:
        The summary, the same dict as ``report.json``: ``rmse_cm`` (method -> singles/mixes/all, over
        the held-out tests), ``counts``, ``per_expression``, ``timings``, ``versions``, ``files``, ...

    Raises:
        FileExistsError: ``out`` is a non-empty folder and ``force`` is false, or (with ``force``)
            ``sculpted/`` / ``rough/`` hold files the demo does not write.
        NotADirectoryError, IsADirectoryError: ``out`` is a file, or a report/picture path is a folder.
    """
    t_start = time.perf_counter()
    out = Path(out)
    _check_out(out, force, _expected_stems(seed, _n_mixes))
    out.mkdir(parents=True, exist_ok=True)
    prog = _Progress(quiet, _STEPS)
    n_poses = len(facegen.TRAIN_COMBINATIONS) + len(facegen.EXPRESSION_NAMES) + _n_mixes
    prog.say(f"ctjax demo: Character Transfer on procedural faces -> {out}/")
    sc = prog.run(f"generating demo data (2 face rigs; DT of {n_poses} poses, JIT included)",
                  lambda: facegen.make_demo_scenario(seed, n_mixes=_n_mixes, resolution=_resolution))
    models, n_reg = _fit_models(prog, sc)
    preds, shrink = _sculpt_all(prog, sc, models, n_reg)
    scores = _scores(sc, preds)
    maps = prog.run("drawing error maps (DT, the default, the paper's and the truth for held-out shapes)",
                    lambda: _draw_error_maps(out / _ERROR_PNG, sc, preds, scores))
    n_levels = prog.run("drawing regions (the tree levels + hand-made)",
                        lambda: _draw_regions(out / _REGIONS_PNG, sc, models["ct_auto"]))
    prog.run(f"writing {2 * (len(sc.test_names) + 1)} OBJ files (sculpted/, rough/)",
             lambda: _write_objs(out, sc, preds["default"]))
    report = _report(out, seed, _resolution, _n_mixes, sc, models, n_levels, shrink, scores, maps, prog,
                     time.perf_counter() - t_start)
    write_atomic(out / _REPORT_JSON, (json.dumps(report, indent=1) + "\n").encode("utf-8"))
    write_atomic(out / _REPORT_MD, _report_md(report).encode("utf-8"))
    _print_summary(prog, report, out)
    return report


def _print_summary(prog: _Progress, report: dict[str, Any], out: Path) -> None:
    prog.say("")
    prog.say(_table_text(report["rmse_cm"], report["counts"]))
    prog.say("")
    prog.say(f"done in {report['timings']['total_s']:.1f} s (run_demo, imports not included); everything is in {out}/:")
    for f, what in report["files"].items():
        prog.say(f"  {f:<16}{what}")
