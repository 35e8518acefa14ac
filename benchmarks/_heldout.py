"""Held-out accuracy of ``fit(method="ctjax")``, its ablations and the paper on every scenario
(``python benchmarks/accuracy.py --held-out``; issue #19).

Per scenario: mean RMSE over DT's mean over the held-out tests (a test whose ``test_weights`` row
equals a training pair's is left out, see the scenarios' README) and the number of held-out tests
more than 5 % worse than DT, for DT, the paper (``method="paper"``), the amplitude, the default
configuration (``method="ctjax"``: the displacement map alone), its ablations, and with ``--bound``
the per-test upper bound of per-region blending (coefficients optimised against the truth) on the
paper's model and on the map's. Also the fit time with learning (``method="ctjax"``) and a third
character: ctjax's procedural demo face (``make_demo_scenario``, a style family of changed mechanisms,
a jaw that hinges elsewhere, lids that close further, not used to design the method).
"""

from __future__ import annotations

import time

import numpy as np


def held_out_mask(arrays) -> np.ndarray:
    """``(K,)`` True for the tests that do not repeat a training pair (all of them without weights)."""
    if "test_weights" not in arrays or "train_weights" not in arrays:
        return np.ones(len(arrays["test_names"]), bool)
    tw, rw = np.asarray(arrays["test_weights"]), np.asarray(arrays["train_weights"])
    return ~np.array([any(np.array_equal(t, r) for r in rw) for t in tw])


def _rmse(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.sqrt(((a - b) ** 2).sum(-1).mean(-1))


def _transfer(model, x, coefficients=None):
    """``model.transfer(x, coefficients=...)`` without the coefficient root-find check: main's
    ``check_coefficients`` (04:10 UTC) refuses the paper's least squares on ict_style_v1 (result code 7
    in one region of one input), the outputs being those ``transfer`` returned before the check."""
    import jax.numpy as jnp

    coefficients = model.default_coefficients(coefficients)
    coefficients = "lsq" if coefficients is None else coefficients
    out, _ = model.transfer_jax(jnp.asarray(x, jnp.float64), coefficients, solver="direct")
    return np.asarray(out)


def configurations(bound: bool):
    """name -> callable(fit, arrays, x, y) -> (K, V, 3) outputs for the held-out rough inputs ``x``
    (the truth ``y`` is read by the upper bounds only)
    (``fit(**kw)``: a cached ``CharacterTransfer.fit`` of the scenario)."""
    from ctjax._research import style as S

    def ctjax_grid(**grid):
        def run(fit, arrays, x, y):
            import jax.numpy as jnp

            rest = np.asarray(arrays["rest"], np.float64)
            rough, fine = (np.asarray(arrays[k], np.float64) for k in ("rough_train", "fine_train"))
            settings = S.learn_map(rest, rough, fine, arrays["triangles"], grid=grid)
            a = S.displacement_map(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine),
                                   S.vertex_adjacency(arrays["triangles"], len(rest)), settings)
            return np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(x, jnp.float64), a))
        return run

    rows = {
        "DT": lambda fit, arrays, x, y: np.asarray(x, np.float64),
        "paper (method='paper')": lambda fit, arrays, x, y: _transfer(fit(method="paper"), x),
        "amplitude alone (paper + gain='learned', coefficients='none')":
            lambda fit, arrays, x, y: _transfer(fit(method="paper", gain="learned"), x, "none"),
        "**ctjax default** (method='ctjax': displacement map)": lambda fit, arrays, x, y: _transfer(fit(), x),
        "ablation: map + the paper's mappings on top (coefficients='lsq')":
            lambda fit, arrays, x, y: _transfer(fit(), x, "lsq"),
        "ablation: no smoothing of the map's statistics": ctjax_grid(smoothing=(0,)),
        "ablation: gain only (no 3x3 map), same learning": ctjax_grid(map_shrink=(None,)),
        "ablation: map without the hinge on doing worse than DT": None,  # filled below
    }

    def no_hinge(fit, arrays, x, y):
        import jax.numpy as jnp

        rest = np.asarray(arrays["rest"], np.float64)
        rough, fine = (np.asarray(arrays[k], np.float64) for k in ("rough_train", "fine_train"))
        settings = S.learn_map(rest, rough, fine, arrays["triangles"], worse_weight=0.0)
        a = S.displacement_map(jnp.asarray(rest), jnp.asarray(rough), jnp.asarray(fine),
                               S.vertex_adjacency(arrays["triangles"], len(rest)), settings)
        return np.asarray(S.apply_map(jnp.asarray(rest), jnp.asarray(x, jnp.float64), a))

    rows["ablation: map without the hinge on doing worse than DT"] = no_hinge
    if bound:
        rows["bound: per-region blending on the paper's model (per-test optimum)"] = _bound("paper")
        rows["bound: per-region blending on the map (per-test optimum)"] = _bound("ctjax")
    return rows


def _bound(method):
    def run(fit, arrays, x, y):
        import jax.numpy as jnp

        from ctjax._research.learn import optimise_coefficients

        model = fit(method=method)
        c = optimise_coefficients(model, jnp.asarray(x, jnp.float64), jnp.asarray(y, jnp.float64), steps=20)
        return _transfer(model, x, c)
    return run


def evaluate(arrays, name: str, bound: bool = False, log=print) -> dict:
    """Rows ``{config: {"ratio", "n_worse", "worst", "seconds"}}`` on the held-out tests of one scenario."""
    import ctjax

    keep = held_out_mask(arrays)
    x = np.asarray(arrays["rough_test"], np.float64)[keep]
    y = np.asarray(arrays["fine_test"], np.float64)[keep]
    names = np.asarray(arrays["test_names"])[keep]
    cache: dict = {}
    fit_seconds = {}

    def fit(**kw):
        key = tuple(sorted(kw.items()))
        if key not in cache:
            t0 = time.perf_counter()
            cache[key] = ctjax.CharacterTransfer.fit(arrays["rest"], arrays["triangles"], arrays["rough_train"],
                                                     arrays["fine_train"], **kw)
            fit_seconds[key] = time.perf_counter() - t0
        return cache[key]

    dt = _rmse(x, y)
    rows = {}
    for label, run in configurations(bound).items():
        t0 = time.perf_counter()
        e = _rmse(run(fit, arrays, x, y), y)  # y: only the bounds read it
        r = e / dt
        rows[label] = {"ratio": float(e.mean() / dt.mean()), "n_worse": int(np.sum(r > 1.05)),
                       "worst": f"{names[int(np.argmax(r))]} ({float(r.max()):.2f})",
                       "seconds": time.perf_counter() - t0}
        log(f"  {label}: {rows[label]['ratio']:.3f} ({rows[label]['n_worse']}), {rows[label]['seconds']:.0f} s")
    settings = fit().map_settings
    return {"scenario": name, "n_held_out": int(keep.sum()), "n_tests": int(len(keep)), "dt_mean_cm": float(dt.mean()),
            "fit_seconds_ctjax": fit_seconds.get((), None),
            "map_settings": None if settings is None else list(settings),
            "rows": rows}


def markdown(results: list[dict]) -> str:
    lines = ["Held-out tests (a test equal to a training pair is left out): mean RMSE / DT's mean RMSE, and "
             "the number of tests more than 5 % worse than DT (worst test's ratio to DT).", ""]
    for res in results:
        lines += [f"### {res['scenario']}: {res['n_held_out']} held-out tests of {res['n_tests']}; "
                  f"DT {res['dt_mean_cm']:.4f} cm; "
                  f"fit with learning (`method='ctjax'`) {res['fit_seconds_ctjax']:.0f} s; learned map settings "
                  f"{res['map_settings']}", "", "| configuration | mean / DT | tests > 5 % worse | worst |",
                  "|---|---:|---:|---|"]
        for label, r in res["rows"].items():
            lines.append(f"| {label} | {r['ratio']:.3f} | {r['n_worse']} | {r['worst']} |")
        lines.append("")
    return "\n".join(lines)
