"""Held-out accuracy of ``fit(method="ctjax")``, its ablations and the paper on every scenario
(``python benchmarks/accuracy.py --held-out``).

Per scenario: mean RMSE over DT's mean over the held-out tests (a test whose ``test_weights`` row
equals a training pair's is left out, see the scenarios' README) and the number of held-out tests
more than 5 % worse than DT, for DT, the paper (``method="paper"``), the amplitude, the default
configuration (``method="ctjax"``: the gated displacement maps of ``ctjax._methods.displacement`` with their
per-vertex confidence), its
ablations, and with ``--bound`` the per-test upper bounds: the gate's threshold chosen against the
truth, and per-region blending (coefficients optimised against the truth) on the paper's model and
on the default's. Also the fit time with learning (``method="ctjax"``), a third character of a style
family of its own (:func:`soft_character`: spread-out motion with a saturating intensity response,
built on v1's rough shapes), and ctjax's procedural demo face (``make_demo_scenario``: changed
mechanisms, a jaw that hinges elsewhere, lids that close further). Neither was used to design the method.
"""

from __future__ import annotations

import time

import numpy as np


def soft_character(arrays) -> dict:
    """A third character of its own style family, built on ``ict_style_v1.npz``'s rough (DT) shapes:
    a *soft* character whose skin motion is the human's spread out (a spatial low-pass of the rough
    displacement field: 12 one-ring averages below the nose, 3 above, blended smoothly) with a
    *saturating* intensity response (each vertex's displacement length ``d`` becomes ``a tanh(d / a)``,
    ``a`` = 0.6 × the 99th percentile of the training displacement lengths): no gain, no turn, no
    bulge, no corrective. The fine shapes are that style of the rough ones; the rough shapes, test
    names and weights are v1's (so the same held-out tests)."""
    from scipy import sparse

    from ctjax._methods.displacement import vertex_adjacency

    rest = np.asarray(arrays["rest"], np.float64)
    send, recv, inv = vertex_adjacency(arrays["triangles"], len(rest))
    avg = sparse.csr_matrix((inv[recv], (recv, send)), shape=(len(rest), len(rest)))
    y = rest[:, 1]
    lower = 1.0 / (1.0 + np.exp((y - np.percentile(y, 40)) / (0.05 * np.ptp(y))))  # 1 below the nose
    disp_train = np.asarray(arrays["rough_train"], np.float64) - rest
    a = 0.6 * np.percentile(np.linalg.norm(disp_train, axis=-1), 99)

    def style(shapes):
        out = []
        for d in np.asarray(shapes, np.float64) - rest:
            smooth = [d]
            for _ in range(12):
                smooth.append(avg @ smooth[-1])
            d = lower[:, None] * smooth[12] + (1 - lower[:, None]) * smooth[3]
            n = np.linalg.norm(d, axis=-1, keepdims=True)
            out.append(rest + d * np.where(n > 0, a * np.tanh(n / a) / np.where(n > 0, n, 1.0), 1.0))
        return np.stack(out)

    keys = ("rest", "triangles", "rough_train", "rough_test", "test_names", "train_weights", "test_weights",
            "landmarks")
    third = {k: arrays[k] for k in keys if k in arrays}
    third["fine_train"], third["fine_test"] = style(arrays["rough_train"]), style(arrays["rough_test"])
    return third


def stretch_character(arrays) -> dict:
    """A fifth character, of a style family none of the others has, built on ``ict_style_v2.npz``'s
    rough (DT) shapes and fixed before it was ever measured (no setting of ``method="ctjax"`` was
    chosen with it in view): a *stretchy* character whose skin moves anisotropically, the lower face
    wider (sideways motion × 1.25, vertical × 0.85) and the upper face taller (vertical × 1.3,
    sideways × 0.9), blended smoothly across the nose; depth unchanged. A per-vertex linear map of
    the motion, but neither a gain (it is not isotropic), a turn nor a bulge. The fine shapes are that
    style of the rough ones; the rough shapes, test names and weights are v2's."""
    rest = np.asarray(arrays["rest"], np.float64)
    y = rest[:, 1]
    lower = 1.0 / (1.0 + np.exp((y - np.percentile(y, 40)) / (0.05 * np.ptp(y))))  # 1 below the nose
    scale = lower[:, None] * np.array([1.25, 0.85, 1.0]) + (1 - lower[:, None]) * np.array([0.9, 1.3, 1.0])

    def style(shapes):
        return rest + (np.asarray(shapes, np.float64) - rest) * scale

    keys = ("rest", "triangles", "rough_train", "rough_test", "test_names", "train_weights", "test_weights",
            "landmarks")
    fifth = {k: arrays[k] for k in keys if k in arrays}
    fifth["fine_train"], fifth["fine_test"] = style(arrays["rough_train"]), style(arrays["rough_test"])
    return fifth


def worse_floor_cm(arrays) -> float:
    """How far above DT's RMSE a test must be, besides 5 %, to count as worse: 1e-3 cm on a face whose
    inner eye corners (landmarks 39, 42) are 3.07 cm apart, scaled with the character's own distance
    (1e-3 cm without landmarks)."""
    lm = arrays["landmarks"] if "landmarks" in arrays else None
    if lm is None or len(lm) != 68:
        return 1e-3
    rest = np.asarray(arrays["rest"], np.float64)
    return 1e-3 * float(np.linalg.norm(rest[lm[39]] - rest[lm[42]])) / 3.07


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


def _mapped(arrays, settings, x, confidence=None):
    """``x`` under the displacement map of ``settings`` learned from the scenario's pairs (applied
    directly, no vertex solve; with a gated map's per-vertex ``confidence`` if given)."""
    import jax.numpy as jnp

    from ctjax._methods import displacement as S

    rest = jnp.asarray(arrays["rest"], jnp.float64)
    rough, fine = (jnp.asarray(arrays[k], jnp.float64) for k in ("rough_train", "fine_train"))
    a = S.displacement_map(rest, rough, fine, S.vertex_adjacency(arrays["triangles"], len(rest)), settings, confidence)
    return np.asarray(S.apply_map(rest, jnp.asarray(x, jnp.float64), a))


def configurations(bound: bool, estimators: bool = True, relearned: bool = True, quick: bool = False):
    """name -> callable(fit, arrays, x, y) -> (K, V, 3) outputs for the held-out rough inputs ``x``
    (the truth ``y`` is read by the upper bounds only)
    (``fit(**kw)``: a cached ``CharacterTransfer.fit`` of the scenario). ``relearned=False`` leaves out
    the ablations that learn their settings anew (one more learning each); ``quick``: DT, the default
    and the default's ablations on its own settings only (:data:`QUICK_KEPT` names the rows a quick run
    takes from a full one)."""
    from ctjax._methods import displacement as S

    def learned(**kw):
        def run(fit, arrays, x, y):
            rest, rough, fine = (np.asarray(arrays[k], np.float64) for k in ("rest", "rough_train", "fine_train"))
            settings = S.learn_map(rest, rough, fine, arrays["triangles"], **kw)
            return _mapped(arrays, settings, x)
        return run

    def default_variant(change, confidence=False):
        return lambda fit, arrays, x, y: _mapped(arrays, change(fit().map_settings), x,
                                                 fit().map_confidence if confidence else None)

    rows = {
        "DT": lambda fit, arrays, x, y: np.asarray(x, np.float64),
        "paper (method='paper')": lambda fit, arrays, x, y: _transfer(fit(method="paper"), x),
        "amplitude alone (paper + gain='learned', coefficients='none')":
            lambda fit, arrays, x, y: _transfer(fit(method="paper", gain="learned"), x, "none"),
        "**ctjax default** (method='ctjax': gated displacement maps, per-vertex confidence)":
            lambda fit, arrays, x, y: _transfer(fit(), x),
        "ablation: the default without the evidence rule (same settings, the maps change every motion)":
            default_variant(lambda s: s._replace(evidence=False), True),
        "ablation: the default without its own sculpts (same settings, no residuals added back)":
            default_variant(lambda s: s._replace(own_sculpts=False), True),
        "ablation: the default without its per-vertex confidence": default_variant(lambda s: s),
        "ablation: the safe map alone (no gate, no dead zone, no confidence)": default_variant(lambda s: s.low),
        "ablation: the accurate map alone (no gate, no dead zone, no confidence)": default_variant(lambda s: s.high),
        "ablation: the gate without smoothing the maps' fields": default_variant(lambda s: s._replace(field_passes=0),
                                                                                 True),
        "ablation: the other fallback where the gate is shut (low map <-> DT)":
            default_variant(lambda s: s._replace(fallback="dt" if s.fallback == "low" else "low"), True),
        "ablation: default + the paper's mappings on top (coefficients='lsq')":
            lambda fit, arrays, x, y: _transfer(fit(), x, "lsq"),
    }
    if quick:
        return {k: v for k, v in rows.items() if k not in QUICK_KEPT and "coefficients='lsq'" not in k}
    if relearned:
        rows.update({
            "ablation: the safe map may turn (3×3 safe map, learn_default_map(safe_map=True))":
                _relearned(safe_map=True),
            "ablation: no dead zone (learn_default_map(dead_zones=(0.0,)))": _relearned(dead_zones=(0.0,)),
            "ablation: the gate chosen by one hinge of 30 from DT on (learn_default_map(gate_loss='ratio'))":
                _relearned(gate_loss="ratio"),
            "ablation: safe map, no smoothing of its statistics": learned(grid=dict(smoothing=(0,))),
            "ablation: safe map, gain only (no 3x3 map)": learned(grid=dict(map_shrink=(None,))),
        })
    if estimators:  # minutes each on 2 cores
        rows["learned estimator (paper + learn_estimator(), coefficients='learned')"] = \
            lambda fit, arrays, x, y: _transfer(fit(method="paper").learn_estimator(), x, "learned")
        rows["amplitude + learned estimator (gain='learned', coefficients='learned')"] = \
            lambda fit, arrays, x, y: _transfer(fit(method="paper", gain="learned").learn_estimator(), x, "learned")
    if bound:
        rows["bound: the gate's threshold chosen per test against the truth"] = _gate_bound
        rows["bound: per-region blending on the paper's model (per-test optimum)"] = _bound("paper")
        rows["bound: per-region blending on the default model (per-test optimum)"] = _bound("ctjax")
    return rows


#: the rows of a full run that do not depend on the default method (``accuracy.py --held-out --quick`` keeps
#: them from the saved full table instead of rerunning them)
QUICK_KEPT = ("paper (method='paper')", "amplitude alone (paper + gain='learned', coefficients='none')",
              "ablation: safe map, no smoothing of its statistics", "ablation: safe map, gain only (no 3x3 map)",
              "learned estimator (paper + learn_estimator(), coefficients='learned')",
              "amplitude + learned estimator (gain='learned', coefficients='learned')",
              "bound: per-region blending on the paper's model (per-test optimum)")


def _relearned(**kw):
    """The default's learning with other choices (``learn_default_map(**kw)``), applied as the default's map."""
    def run(fit, arrays, x, y):
        from ctjax._methods import displacement as S

        rest, rough, fine = (np.asarray(arrays[k], np.float64) for k in ("rest", "rough_train", "fine_train"))
        settings, confidence = S.learn_default_map(rest, rough, fine, arrays["triangles"], **kw)
        return _mapped(arrays, settings, x, confidence)
    return run


def _gate_bound(fit, arrays, x, y):
    """Per test, the best of the default's gate thresholds (``THRESHOLDS``) against the truth."""
    from ctjax._methods import displacement as S

    outs = np.stack([_mapped(arrays, fit().map_settings._replace(threshold=t), x, fit().map_confidence)
                     for t in S.THRESHOLDS])
    best = np.argmin(np.stack([_rmse(o, y) for o in outs]), axis=0)
    return outs[best, np.arange(len(x))]


def _bound(method):
    def run(fit, arrays, x, y):
        import jax.numpy as jnp

        from ctjax._research.learn import optimise_coefficients

        model = fit(method=method)
        c = optimise_coefficients(model, jnp.asarray(x, jnp.float64), jnp.asarray(y, jnp.float64), steps=20)
        return _transfer(model, x, c)
    return run


def evaluate(arrays, name: str, bound: bool = False, estimators: bool = True, log=print,
             relearned: bool = True, quick: bool = False) -> dict:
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
    floor = worse_floor_cm(arrays)
    rows = {}
    for label, run in configurations(bound, estimators, relearned, quick).items():
        t0 = time.perf_counter()
        e = _rmse(run(fit, arrays, x, y), y)  # y: only the bounds read it
        r = e / dt
        worse = (r > 1.05) & (e - dt > floor)
        rows[label] = {"ratio": float(e.mean() / dt.mean()), "n_worse": int(np.sum(worse)),
                       "n_worse_ratio_alone": int(np.sum(r > 1.05)),
                       "worst": f"{names[int(np.argmax(r))]} ({float(r.max()):.2f})",
                       "seconds": time.perf_counter() - t0}
        log(f"  {label}: {rows[label]['ratio']:.3f} ({rows[label]['n_worse']}), {rows[label]['seconds']:.0f} s")
    settings = fit().map_settings
    return {"scenario": name, "n_held_out": int(keep.sum()), "n_tests": int(len(keep)), "dt_mean_cm": float(dt.mean()),
            "fit_seconds_ctjax": fit_seconds.get((), None),
            "map_settings": None if settings is None else repr(settings),
            "map_confidence_mean": None if fit().map_confidence is None else float(np.mean(fit().map_confidence)),
            "rows": rows}


def markdown(results: list[dict]) -> str:
    lines = ["Held-out tests (a test equal to a training pair is left out): mean RMSE / DT's mean RMSE, the "
             "number of tests worse than DT (more than 5 % and more than 1e-3 cm above DT's RMSE, the floor scaled "
             "with the character's inner eye-corner distance over 3.07 cm; in brackets by the ratio alone) and the "
             "worst test's ratio to DT.", ""]
    for res in results:
        lines += [f"### {res['scenario']}: {res['n_held_out']} held-out tests of {res['n_tests']}; "
                  f"DT {res['dt_mean_cm']:.4f} cm; "
                  f"fit with learning (`method='ctjax'`) {res['fit_seconds_ctjax']:.0f} s; learned map settings "
                  f"{res['map_settings']}, mean per-vertex confidence {res.get('map_confidence_mean') or 0:.2f}", "",
                  "| configuration | mean / DT | tests worse (> 5 % and > floor) | worst |",
                  "|---|---:|---:|---|"]
        for label, r in res["rows"].items():
            lines.append(f"| {label} | {r['ratio']:.3f} | {r['n_worse']} ({r.get('n_worse_ratio_alone', '-')}) | "
                         f"{r['worst']} |")
        lines.append("")
    return "\n".join(lines)
