"""Speed of ctjax on the ICT face at four sizes, against a plain SciPy baseline measured in the same run.

    python benchmarks/speed.py                 # narrow, full, full_sub1, full_sub2 (~15-20 min on 2 cores)
    python benchmarks/speed.py --quick         # the targets' configuration only (scenario), 2 repeats
    python benchmarks/speed.py --sizes narrow full --repeats 5 --out DIR
    python benchmarks/speed.py --save          # all sizes, written to benchmarks/results/ (the committed table)
    python benchmarks/speed.py --scaling --save  # the four ICT meshes: baseline, fit, direct transfer only
                                               # (speed_scaling.md, .json and scaling.png)

Each mesh runs in its own subprocess (so peak RSS, ``ru_maxrss``, is per mesh). Data: see
``benchmarks/_speeddata.py`` (rest = ICT neutral, 4 training pairs, 72 inputs from ICT expressions,
a deterministic "style" for the fine shapes). Per mesh:

- **baseline**: Sumner & Popović's vertex solve in plain SciPy: ``A`` with V + T unknowns (one free
  fourth vertex per triangle) assembled vectorised from index arrays, ``AᵀA + diag(anchors)``,
  ``scipy.sparse.linalg.splu`` (default options) factorised once, then solved per shape (the 72
  inputs' own gradients as targets, one fixed anchor set: the first input's default anchors; the
  solution is checked to reproduce the input). Baseline per blendshape = (factorisation + 72
  solves) / 72; assembly is reported apart.
- **fit**: ``CharacterTransfer.fit`` (mappings + 16-region segmentation + system assembly).
- **transfer**: ``model.transfer`` of the 72 inputs, ``solver="direct"`` and ``"cg"``. For the direct
  solve "cold" clears ctjax's factorisation cache before each run (what a new batch costs), "warm"
  keeps it (the same inputs again, after one call that keeps every anchor pattern's factor). Compile time
  = first call − the cold (resp. CG) median.
- **gradient**: ``jax.grad`` of ``Σ (out − target)²`` w.r.t. the coefficients ``(K, R, M)`` and the
  fine training shapes, through ``ctjax.character_transfer`` (jitted, mappings recomputed from the
  fine shapes inside), as a ratio to the same function's forward time.
- **stages** (outside the pipeline, each stage jitted alone): anchors, coefficients, blend,
  right-hand side, solve (direct cold/warm, CG), and the host solve split into factorisation and
  triangular solves.

Times are medians of ``--repeats`` runs after one warm-up (the first call, which is the compile).
Results: ``speed.md``, ``speed.json`` and ``scaling.png`` in ``--out`` (default ``benchmarks/out/``,
git-ignored; ``benchmarks/results/``, the committed table, with ``--save``). ``--quick`` runs a subset
of the committed table's configurations (the ``scenario`` mesh, with the same batches; fewer repeats)
and prints its numbers beside the committed ones for the same rows.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import RESULTS, add_save_option, output_dir  # noqa: E402

QUICK_SIZES = ("scenario",)  # the committed table's target rows
PAPER_SECONDS_PER_SHAPE = 13.0  # Kato et al.: ~13 s per blendshape, one core of an i7-2600, ~5K vertices
TARGETS = {  # 2-core CPU, float64, ICT narrow face, 4 training pairs, batch of 72
    "transfer_ms_per_shape": 5.0,
    "compile_s": 20.0,
    "grad_over_forward": 2.5,
    "cg_over_direct": 5.0,
}


def rss_mb() -> float:
    """Current resident set size (MB)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KB


def timed(fn, repeats: int, setup=None):
    """``(first, median of repeats, all)`` wall seconds; ``setup()`` runs untimed before each call."""
    ts = []
    for _ in range(repeats + 1):
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return ts[0], float(np.median(ts[1:])), ts


# ---------------------------------------------------------------- the SciPy baseline


def sumner_matrix(rest: np.ndarray, tris: np.ndarray):
    """Sumner's ``A`` (3T × (V+T)): row ``(i, k)`` gives ``T_i(x)[c, k]`` for every coordinate ``c``,
    unknowns = V vertices then one fourth vertex per triangle. Also ``Q = E_rest⁻¹`` (T, 3, 3)."""
    import scipy.sparse as sp

    n_v, n_t = len(rest), len(tris)
    v1, v2, v3 = (rest[tris[:, j]] for j in range(3))
    n = np.cross(v2 - v1, v3 - v1)
    v4 = v1 + n / np.sqrt(np.linalg.norm(n, axis=1))[:, None]
    e = np.stack([v2 - v1, v3 - v1, v4 - v1], axis=2)  # edges as columns
    q = np.linalg.inv(e)  # (T, 3, 3)
    # T[c, k] = Σ_j (x_{j+1} − x_1)_c Q[j, k]  -> coefficients on (v1, v2, v3, v4) for row (i, k)
    coef = np.concatenate([-q.sum(axis=1)[:, None, :], q], axis=1)  # (T, 4, 3): [corner, k]
    cols = np.concatenate([tris, (n_v + np.arange(n_t))[:, None]], axis=1)  # (T, 4)
    rows = 3 * np.arange(n_t)[:, None, None] + np.arange(3)[None, None, :]  # (T, 1, 3)
    rows = np.broadcast_to(rows, (n_t, 4, 3))
    cols = np.broadcast_to(cols[:, :, None], (n_t, 4, 3))
    a = sp.csr_matrix((coef.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(3 * n_t, n_v + n_t))
    return a, q, v4


def frames_np(x: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """``E`` (K, T, 3, 3) of shapes ``x`` (K, V, 3), fourth vertex as in METHOD §1."""
    v1, v2, v3 = (x[:, tris[:, j]] for j in range(3))
    n = np.cross(v2 - v1, v3 - v1)
    v4 = v1 + n / np.sqrt(np.linalg.norm(n, axis=-1))[..., None]
    return np.stack([v2 - v1, v3 - v1, v4 - v1], axis=-1)


def run_baseline(rest, tris, inputs, anchors, repeats):
    """Plain SciPy: assemble, factorise once (splu, default options), solve per shape."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    n_v, n_t = len(rest), len(tris)
    targets = frames_np(inputs, tris) @ sumner_matrix(rest, tris)[1]  # T_Y = E_Y E_rest⁻¹ (K, T, 3, 3)
    w = np.zeros(n_v + n_t)
    w[:n_v][anchors] = 1.0
    state = {}

    def assemble():
        a, _, _ = sumner_matrix(rest, tris)
        state["a"], state["at"] = a, a.T.tocsr()
        state["n"] = (state["at"] @ a + sp.diags(w)).tocsc()

    def factor():
        state["lu"] = spla.splu(state["n"])

    def solve_all():
        out = np.empty((len(inputs), n_v, 3))
        for k in range(len(inputs)):
            b = targets[k].transpose(0, 2, 1).reshape(3 * n_t, 3)  # rows (i, k'), column c: T[i, c, k']
            rhs = state["at"] @ b
            rhs[:n_v] += w[:n_v, None] * inputs[k]
            out[k] = state["lu"].solve(rhs)[:n_v]
        state["out"] = out

    def med(fn):  # plain SciPy compiles nothing: `repeats` runs, no warm-up
        ts = []
        for _ in range(max(1, repeats)):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    t_asm, t_fac, t_sol = med(assemble), med(factor), med(solve_all)
    err = float(np.max(np.abs(state["out"] - inputs)))
    return {"assembly_s": t_asm, "factor_s": t_fac, "solve72_s": t_sol,
            "per_shape_s": (t_fac + t_sol) / len(inputs), "repeats": max(1, repeats), "unknowns": n_v + n_t,
            "nnz_factor": int(state["lu"].L.nnz + state["lu"].U.nnz),
            "max_abs_error_vs_input": err}


# ---------------------------------------------------------------- the worker (one mesh)


class HostTimer:
    """Wraps ``ctjax._solve.direct._host_solve`` and ``_factorise`` (instrumentation only, nothing else changes) to
    split a pipeline call into host solve (factorisations, the rest) and everything JAX does."""

    def __init__(self, poisson):
        self.p = poisson
        self.solve_s = self.splu_s = 0.0
        self.splu_calls = 0
        host, factorise = poisson._host_solve, poisson._factorise

        def host_solve(*a, **kw):
            t0 = time.perf_counter()
            try:
                return host(*a, **kw)
            finally:
                self.solve_s += time.perf_counter() - t0

        def timed_factorise(*a):
            t0 = time.perf_counter()
            try:
                return factorise(*a)
            finally:
                self.splu_s += time.perf_counter() - t0
                self.splu_calls += 1

        poisson._host_solve, poisson._factorise = host_solve, timed_factorise

    def reset(self):
        self.solve_s = self.splu_s = 0.0
        self.splu_calls = 0

    def split(self, total):
        return {"total_s": total, "host_solve_s": self.solve_s, "factorisations_s": self.splu_s,
                "factorisations": self.splu_calls, "jax_and_rest_s": total - self.solve_s}


def pick(n_total: int, n: int) -> np.ndarray:
    """``n`` evenly spaced input indices out of ``n_total`` (singles and mixes both), all when ``n ≥ n_total``."""
    if n >= n_total:
        return np.arange(n_total)
    return np.unique(np.round(np.linspace(0, n_total - 1, n)).astype(int))


def worker(mesh: str, st: dict, save=None) -> dict:
    """Every measurement on one mesh. ``st``: the settings of :func:`plan`."""
    import jax
    import jax.numpy as jnp
    from _speeddata import make_data

    import ctjax  # noqa: F401

    jax.config.update("jax_enable_x64", True)  # the pure calls timed here in float64
    from ctjax._solve import direct as _direct

    repeats = st["repeats"]
    res: dict = {"mesh": mesh, "settings": st, "repeats": repeats, "jax": jax.__version__,
                 "backend": jax.default_backend(),
                 "cpu_count": os.cpu_count(), "loadavg_start": os.getloadavg(), "rss_mb": {}}

    def mark(phase):
        print(f"[{mesh}] {phase}: rss {rss_mb():.0f} MB, peak {maxrss_mb():.0f} MB, "
              f"{time.perf_counter() - t_start:.0f} s", flush=True)
        res["rss_mb"][phase] = {"current": round(rss_mb(), 1), "peak_so_far": round(maxrss_mb(), 1)}
        res["peak_rss_mb"] = maxrss_mb()
        if save is not None:  # partial results survive a timeout
            save(res)

    t_start = t0 = time.perf_counter()
    d = make_data(mesh)
    res["data_s"] = time.perf_counter() - t0
    rest, tris = d["rest"], d["triangles"]
    sel = pick(len(d["rough_test"]), st["inputs"])
    inputs = d["rough_test"][sel]
    n_k = len(inputs)
    res.update(n_vertices=int(len(rest)), n_triangles=int(len(tris)), n_inputs=int(n_k), inputs=sel.tolist(),
               n_train=int(len(d["rough_train"])))
    mark("data")

    # anchors of the inputs (the default rule), and what the direct solve makes of them
    disp = np.linalg.norm(inputs - rest, axis=-1)
    mask = disp < 1e-6 * disp.max(axis=1, keepdims=True)
    none = ~mask.any(axis=1)
    mask[none, np.argmin(disp[none], axis=1)] = True
    n_anchor = mask.sum(1)
    patterns = {mask[k].tobytes() for k in range(n_k) if n_anchor[k] != 1}
    res["anchors"] = {"single_anchor_inputs": int((n_anchor == 1).sum()), "distinct_multi_patterns": len(patterns),
                      "median_anchor_count": float(np.median(n_anchor))}

    # ---- baseline (no compile: `repeats` runs, no warm-up)
    res["baseline"] = run_baseline(rest, tris, inputs, mask[0], st["baseline_repeats"])
    mark("baseline")

    timer = HostTimer(_direct)  # before the first trace: pure_callback captures the function then

    # ---- fit
    fit = lambda: ctjax.CharacterTransfer.fit(rest, tris, d["rough_train"], d["fine_train"], method="paper")  # noqa: E731
    holder = {}
    first, med, _ = timed(lambda: holder.__setitem__("m", fit()), repeats)
    model = holder["m"]
    res["fit"] = {"first_s": first, "median_s": med, "compile_s": max(first - med, 0.0), "n_regions": model.n_regions}
    mark("fit")

    # ---- transfer, direct: cold (factorisation cache cleared: a new batch) and warm (cache kept)
    clear = _direct._FACTOR_CACHE.clear
    run_d = lambda: holder.__setitem__("d", model.transfer(inputs, solver="direct", return_info=True))  # noqa: E731
    first, cold, _ = timed(run_d, repeats, setup=clear)
    _, warm, _ = timed(run_d, st["warm_repeats"])
    out_d, info_d = holder["d"]
    # one more cold call, split into host solve / factorisations / the JAX part
    clear()
    timer.reset()
    t0 = time.perf_counter()
    run_d()
    split_cold = timer.split(time.perf_counter() - t0)
    timer.reset()
    t0 = time.perf_counter()
    run_d()
    split_warm = timer.split(time.perf_counter() - t0)
    res["direct"] = {"first_s": first, "cold_s": cold, "warm_s": warm, "compile_s": max(first - cold, 0.0),
                     "cold_ms_per_shape": 1e3 * cold / n_k, "warm_ms_per_shape": 1e3 * warm / n_k,
                     "split_cold": split_cold, "split_warm": split_warm}
    mark("transfer_direct")

    # ---- transfer, CG (on cg_inputs of the inputs), and the direct solve on the same ones
    if st["cg_inputs"]:
        sub = pick(n_k, st["cg_inputs"])
        x_cg = inputs[sub]
        run_c = lambda: holder.__setitem__("c", model.transfer(x_cg, solver="cg", return_info=True))  # noqa: E731
        first, med, _ = timed(run_c, st["cg_repeats"])
        out_c, info_c = holder["c"]
        steps = np.asarray(info_c.solve.steps)
        d_same = cold if len(sub) == n_k else timed(lambda: model.transfer(x_cg, solver="direct"), repeats,
                                                    setup=clear)[1]
        res["cg"] = {"inputs": int(len(sub)), "repeats": st["cg_repeats"], "first_s": first, "median_s": med,
                     "compile_s": max(first - med, 0.0), "ms_per_shape": 1e3 * med / len(sub),
                     "direct_cold_same_inputs_s": d_same, "over_direct": med / d_same,
                     "steps_max": int(steps.max()), "steps_median": float(np.median(steps)),
                     "steps_mean": float(steps.mean()),
                     "max_abs_diff_vs_direct_cm": float(np.max(np.abs(out_c - out_d[sub])))}
        mark("transfer_cg")

    # ---- stages (each jitted alone; outside the pipeline)
    if st.get("scaling_only"):
        res["loadavg_end"] = os.getloadavg()
        return res
    res["stages"] = stages(model, jnp.asarray(inputs), repeats, clear, st["stage_cg_inputs"])
    mark("stages")

    # ---- gradient w.r.t. coefficients and fine training shapes
    coef = np.asarray(info_d.coefficients)
    res["grad"] = {}
    for solver, n_in in st["grad"].items():
        gsel = sel[pick(n_k, n_in)]
        res["grad"][solver] = gradient(d, np.asarray(model.regions), coef[pick(n_k, n_in)], gsel, solver,
                                       st["grad_repeats"], clear)
        mark(f"grad_{solver}")

    res["loadavg_end"] = os.getloadavg()
    return res


def stages(model, inputs, repeats, clear, n_cg):
    import jax
    import jax.numpy as jnp

    from ctjax._pipelines.ct import blended_rhs
    from ctjax._solve import direct as _direct
    from ctjax._solve.solve import anchor_weights, solve
    from ctjax._stages.coefficients import normal_equations, region_coefficients

    sys_, basis, rest = model.system, model.basis, model.rest
    out = {}

    def bench(name, fn, *args, setup=None):
        f = jax.jit(fn)
        holder = {}

        def call():
            holder["v"] = jax.block_until_ready(f(*args))

        first, med, _ = timed(call, repeats, setup=setup)
        out[name] = {"first_s": first, "median_s": med}
        return holder["v"]

    a = bench("anchors", lambda x: anchor_weights(x - rest, None, sys_.topology.orphans, 1.0), inputs)
    coef = bench("coefficients", lambda x: region_coefficients(*normal_equations(model.membership, rest,
                                                                                 model.rough_train, x),
                                                              model.bounds), inputs)
    # blend -> input gradients -> product -> right-hand side, as the pipeline runs it (ctjax._pipelines.ct.blended_rhs)
    rhs = bench("blended_rhs", lambda c, x: blended_rhs(sys_, basis, model.regions, c, x,
                                                        model.blend) + a[..., None] * x,
                coef, inputs)
    bench("solve_direct_cold", lambda aa, b, x0: solve(sys_, aa, b, x0, "direct")[0], a, rhs, inputs, setup=clear)
    bench("solve_direct_warm", lambda aa, b, x0: solve(sys_, aa, b, x0, "direct")[0], a, rhs, inputs)
    if n_cg:
        k = jnp.asarray(pick(inputs.shape[0], n_cg))
        bench("solve_cg", lambda aa, b, x0: solve(sys_, aa, b, x0, "cg")[0], a[k], rhs[k], inputs[k])
        out["solve_cg"]["inputs"] = int(len(k))
    # one factorisation alone (the gauge-fixed one)
    f = list(_direct._FACTOR_CACHE.values())[-1]
    e0 = np.zeros(f.upper.shape[0])
    e0[0] = 1.0
    out["one_factorisation_s"] = timed(lambda: _direct._factorise(f.with_diagonal(e0)), repeats)[1]
    return out


def gradient(d, regions, coef, sel, solver, repeats, clear):
    import jax
    import jax.numpy as jnp

    import ctjax

    tris = d["triangles"]
    # Arrays are arguments, not closed-over constants: XLA would constant-fold the anchor rule and the
    # coefficient set-up over them at compile time (seen: seconds per reduction on the 72 inputs).
    args = tuple(jnp.asarray(a) for a in (d["rest"], d["rough_train"], d["rough_test"][sel], d["fine_test"][sel]))
    c0 = jnp.asarray(coef)
    f0 = jnp.asarray(d["fine_train"])

    def loss(c, fine, rest, rough_train, x, target):
        out, _ = ctjax.character_transfer(rest, tris, rough_train, fine, x, regions, coefficients=c, solver=solver)
        return jnp.sum((out - target) ** 2)

    fwd = jax.jit(loss)
    grads = {"coef": jax.jit(jax.value_and_grad(loss, argnums=0)), "fine": jax.jit(jax.value_and_grad(loss, argnums=1))}
    holder = {}
    setup = clear if solver == "direct" else None
    f_first, f_med, _ = timed(lambda: holder.__setitem__("f", jax.block_until_ready(fwd(c0, f0, *args))), repeats,
                              setup=setup)
    out = {"inputs": int(len(sel)), "repeats": repeats, "forward_first_s": f_first, "forward_s": f_med,
           "forward_compile_s": max(f_first - f_med, 0.0), "loss": float(holder["f"])}
    finite = True
    for name, grd in grads.items():
        g_first, g_med, _ = timed(lambda: holder.__setitem__("g", jax.block_until_ready(grd(c0, f0, *args))),  # noqa: B023
                                  repeats, setup=setup)
        finite = finite and bool(np.all(np.isfinite(holder["g"][1])))
        out.update({f"grad_{name}_s": g_med, f"grad_{name}_compile_s": max(g_first - g_med, 0.0),
                    f"{name}_over_forward": g_med / f_med})
    # the larger of the two: what the targets and the scaling fit use
    out.update(grad_s=max(out["grad_coef_s"], out["grad_fine_s"]),
               grad_over_forward=max(out["coef_over_forward"], out["fine_over_forward"]), finite=finite)
    return out


# ---------------------------------------------------------------- driver: subprocesses, tables, plot

SIZES = ("scenario", "narrow", "full", "full_sub1", "full_sub2")


def plan(mesh: str, repeats: int, quick: bool) -> dict:
    """Per-mesh settings, sized so that the whole run stays under ~20 minutes on a shared 2-core box.

    ``inputs``: the batch for the direct transfer and the baseline (evenly spaced among the 72);
    ``cg_inputs``/``grad``: smaller batches for CG (hundreds to thousands of steps) and the gradients;
    ``*_repeats``: timed runs after the warm-up."""
    st = {"repeats": repeats, "warm_repeats": 1, "baseline_repeats": repeats, "inputs": 72,
          "cg_inputs": 8, "cg_repeats": 1, "stage_cg_inputs": 8, "grad": {"direct": 24, "cg": 8}, "grad_repeats": 2}
    if quick:
        st.update(grad_repeats=1)
    elif mesh == "full":
        st.update(inputs=24, stage_cg_inputs=0, grad={"direct": 8, "cg": 4}, grad_repeats=1)
    elif mesh == "full_sub1":
        st.update(inputs=8, cg_inputs=4, stage_cg_inputs=0, grad={"direct": 4}, grad_repeats=1)
    elif mesh == "full_sub2":
        st.update(repeats=min(repeats, 3), baseline_repeats=min(repeats, 2), inputs=4, cg_inputs=2, stage_cg_inputs=0,
                  grad={"direct": 2}, grad_repeats=1)
    return st


def run_mesh(mesh: str, settings: dict, timeout: float) -> dict:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", mesh, "--json", str(out),
               "--settings", json.dumps(settings)]
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, timeout=timeout, cwd=HERE)
            err = None if p.returncode == 0 else f"worker exit code {p.returncode}"
        except subprocess.TimeoutExpired:
            err = f"timed out after {timeout:.0f} s"
        if not out.exists():
            return {"mesh": mesh, "error": err or "no result"}
        r = json.loads(out.read_text())
        if err is not None:
            r["partial"] = err
        r["wall_s"] = time.perf_counter() - t0
        return r


def fit_exponent(v, t):
    v, t = np.asarray(v, float), np.asarray(t, float)
    ok = np.isfinite(t) & (t > 0)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(v[ok]), np.log(t[ok]), 1)[0])


def scaling_series(results):
    ok = [r for r in results if "n_vertices" in r and r.get("mesh") != "scenario"]  # one series: the ICT data
    v = [r["n_vertices"] for r in ok]

    def col(f):
        vals = []
        for r in ok:
            try:
                vals.append(float(f(r)))
            except (KeyError, TypeError, ZeroDivisionError):
                vals.append(float("nan"))
        return vals

    series = {
        "fit (s)": col(lambda r: r["fit"]["median_s"]),
        "transfer direct, cold (s / shape)": col(lambda r: r["direct"]["cold_s"] / r["n_inputs"]),
        "transfer CG (s / shape)": col(lambda r: r["cg"]["median_s"] / r["cg"]["inputs"]),
        "baseline SciPy (s / shape)": col(lambda r: r["baseline"]["per_shape_s"]),
        "gradient, direct (s / shape)": col(lambda r: r["grad"]["direct"]["grad_s"] / r["grad"]["direct"]["inputs"]),
        "peak RSS (GB; batch differs per mesh)": col(lambda r: r["peak_rss_mb"] / 1024),
    }
    return v, series


def plot(results, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v, series = scaling_series(results)
    if len(v) < 2:
        return
    fig, ax = plt.subplots(figsize=(7.5, 5))
    vv = np.array([min(v), max(v)], float)
    for name, t in series.items():
        k = fit_exponent(v, t)
        ax.loglog(v, t, "o-", label=f"{name}: exponent {k:.2f}" if k is not None else name)
    ax.loglog(vv, series["transfer direct, cold (s / shape)"][0] * vv / vv[0], "k:", lw=1, label="linear (slope 1)")
    ax.set_xlabel("vertices")
    ax.set_ylabel("seconds (or GB)")
    ax.set_title("ctjax scaling on the ICT face (2-core CPU, float64)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7.5)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _x(a, b):
    return f"{a / b:.2f}×" if b else "—"


def _rows(results, make):
    """One table row per result; a partial result (timed out) gets what it has, the rest as "—"."""
    out = []
    for r in results:
        if "n_vertices" not in r:
            out.append(f"| {r['mesh']} | failed: {r.get('error')} |")
            continue
        try:
            out.extend(make(r))
        except (KeyError, TypeError, ZeroDivisionError):
            out.append(f"| {r['mesh']} | (incomplete: {r.get('partial', 'missing data')}) |")
    return out


def markdown(results, meta) -> str:
    L = [f"Machine: {meta['machine']}; jax {meta.get('jax')} ({meta.get('backend')}), float64. "
         f"Times are medians of the runs after one warm-up (the first call); ratios are to the SciPy baseline "
         f"measured in the same process. Command: `{meta['command']}`.", ""]

    L += ["| mesh | V | T | inputs K | baseline: assemble / factor / K solves (s) | baseline per shape (ms) "
          "| fit (s) | "
          "fit compile (s) | direct, cold: K inputs (s) | per shape (ms) | × baseline | vs paper's 13 s | "
          "direct, warm per shape (ms) | transfer compile (s) | peak RSS (GB) | repeats |",
          "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def main_row(r):
        b, f, dd = r["baseline"], r["fit"], r["direct"]
        per = dd["cold_s"] / r["n_inputs"]
        return [f"| {r['mesh']} | {r['n_vertices']:,} | {r['n_triangles']:,} | {r['n_inputs']} | "
                f"{b['assembly_s']:.2f} / {b['factor_s']:.2f} / "
                f"{b['solve72_s']:.2f} | {1e3 * b['per_shape_s']:.1f} | {f['median_s']:.2f} | {f['compile_s']:.1f} | "
                f"{dd['cold_s']:.2f} | {1e3 * per:.1f} | {_x(per, b['per_shape_s'])} | "
                f"{PAPER_SECONDS_PER_SHAPE / per:,.0f}× faster | {dd['warm_ms_per_shape']:.1f} | "
                f"{dd['compile_s']:.1f} | "
                f"{r['peak_rss_mb'] / 1024:.2f} | {r['repeats']} |"]

    L += _rows(results, main_row)
    L += ["", "Conjugate gradients (`solver=\"cg\"`) against the direct solve on the same inputs:", "",
          "| mesh | inputs | CG (s) | per shape (ms) | × baseline | direct, cold (s) | CG / direct | CG compile (s) | "
          "CG steps (median / max) | max abs diff vs direct (cm) |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|"]

    def cg_row(r):
        if "cg" not in r:
            return [f"| {r['mesh']} | not run (too slow for the time budget at this size, or `--scaling`) |"]
        c = r["cg"]
        return [f"| {r['mesh']} | {c['inputs']} | {c['median_s']:.2f} | {c['ms_per_shape']:.1f} | "
                f"{_x(c['ms_per_shape'] / 1e3, r['baseline']['per_shape_s'])} | {c['direct_cold_same_inputs_s']:.2f} | "
                f"{c['over_direct']:.1f}× | {c['compile_s']:.1f} | {c['steps_median']:.0f} / {c['steps_max']} | "
                f"{c['max_abs_diff_vs_direct_cm']:.1e} |"]

    L += _rows(results, cg_row)
    if meta.get("backend") == "cpu":
        L += ["", "CG ran on this machine's CPU, like everything here: no accelerator was in this run, so there is "
                  "no GPU figure (`solver=\"auto\"` picks CG on a GPU)."]
    L += ["", "Gradient of `Σ (out − target)²` w.r.t. the coefficients, and apart w.r.t. the fine training shapes "
          "(`jax.value_and_grad` of `ctjax.character_transfer`, jitted; mappings recomputed from the fine shapes; "
          "for the direct solve every timed call starts with the factorisation cache cleared):",
          "",
          "| mesh | solver | inputs | forward (s) | value and gradient w.r.t. coefficients (s) | / forward "
          "| w.r.t. fine shapes (s) | / forward | gradient compiles (s) | forward compile (s) | finite |",
          "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---|"]

    def grad_rows(r):
        rows = []
        for s, g in r["grad"].items():
            if "grad_coef_s" not in g:  # a table saved before the two were timed apart
                rows.append(f"| {r['mesh']} | {s} | {g['inputs']} | {g['forward_s']:.2f} | both: {g['grad_s']:.2f} | "
                            f"{g['grad_over_forward']:.2f} | | | {g['grad_compile_s']:.1f} | "
                            f"{g['forward_compile_s']:.1f} | {g['finite']} |")
                continue
            rows.append(f"| {r['mesh']} | {s} | {g['inputs']} | {g['forward_s']:.2f} | {g['grad_coef_s']:.2f} | "
                        f"{g['coef_over_forward']:.2f} | {g['grad_fine_s']:.2f} | {g['fine_over_forward']:.2f} | "
                        f"{g['grad_coef_compile_s']:.1f} / {g['grad_fine_compile_s']:.1f} | "
                        f"{g['forward_compile_s']:.1f} | {g['finite']} |")
        return rows

    L += _rows(results, grad_rows)
    L += ["", "Stages (each jitted alone; medians in seconds; the direct batch, CG on a few inputs):", "",
          "| mesh | anchors | coefficients | blend + right-hand side | solve direct cold | solve direct warm | "
          "one factorisation | solve CG | single-anchor inputs | distinct multi-anchor patterns |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def stage_row(r):
        s, a = r["stages"], r["anchors"]
        return [f"| {r['mesh']} | {s['anchors']['median_s']:.3f} | {s['coefficients']['median_s']:.3f} | "
                f"{s['blended_rhs']['median_s']:.3f} | {s['solve_direct_cold']['median_s']:.3f} | "
                f"{s['solve_direct_warm']['median_s']:.3f} | {s['one_factorisation_s']:.3f} | "
                + (f"{s['solve_cg']['median_s']:.3f} ({s['solve_cg']['inputs']} inputs)" if "solve_cg" in s else "—")
                + f" | {a['single_anchor_inputs']} | "
                f"{a['distinct_multi_patterns']} |"]

    L += _rows(results, stage_row)
    L += ["", "Inside one `model.transfer(solver=\"direct\")` call (instrumented `_host_solve`/`_factorise`): cold = "
          "factorisation cache cleared first, warm = the same call again, the call that meets each multi-anchor "
          "pattern a second time and so makes the factor kept for it (the calls after it factorise nothing: "
          "the main table's warm column):", "",
          "| mesh | inputs | cold total (s) | host solve (s) | of which factorisations (s, count) "
          "| JAX and the rest (s) | warm total (s) | warm host solve (s) | warm factorisations (s, count) |",
          "|---|---:|---:|---:|---|---:|---:|---:|---|"]

    def split_row(r):
        c, w = r["direct"]["split_cold"], r["direct"]["split_warm"]
        return [f"| {r['mesh']} | {r['n_inputs']} | {c['total_s']:.2f} | {c['host_solve_s']:.2f} | "
                f"{c['factorisations_s']:.2f} ({c['factorisations']}) | {c['jax_and_rest_s']:.2f} | "
                f"{w['total_s']:.2f} | "
                f"{w['host_solve_s']:.2f} | {w['factorisations_s']:.2f} ({w['factorisations']}) |"]

    L += _rows(results, split_row)
    v, series = scaling_series(results)
    if len(v) >= 2:
        L += ["", f"Scaling exponents (log–log fit over {len(v)} meshes, {min(v):,}–{max(v):,} vertices; "
                  "1 = linear):",
              "",
              "| quantity | exponent |", "|---|---:|"]
        for name, t in series.items():
            k = fit_exponent(v, t)
            L.append(f"| {name} | {'—' if k is None else f'{k:.2f}'} |")
    for nar in (r for r in results if r.get("mesh") in ("scenario", "narrow") and "n_vertices" in r):
        what = ("ict_style_v1 itself: narrow face, 4 training pairs, 72 DT inputs" if nar["mesh"] == "scenario"
                else "ICT narrow face, 72 inputs = neutral + ICT deltas")
        L += ["", f"Targets ({what}):", "", "| target | measured | met |", "|---|---:|---|"]

        def target(text, value, limit, unit):
            if value is None:
                L.append(f"| {text} | — | not measured |")
            else:
                L.append(f"| {text} | {value:.2f}{unit} | {'yes' if value <= limit else '**no**'} |")

        def get(*keys):
            x = nar
            for k in keys:
                if not isinstance(x, dict) or k not in x:
                    return None
                x = x[k]
            return x

        cold = get("direct", "cold_s")
        target(f"transfer ≤ {TARGETS['transfer_ms_per_shape']:.0f} ms per blendshape (direct, cold)",
               None if cold is None else 1e3 * cold / nar["n_inputs"], TARGETS["transfer_ms_per_shape"], " ms")
        warm = get("direct", "warm_ms_per_shape")
        target("the same, factorisations kept (direct, warm)", warm, TARGETS["transfer_ms_per_shape"], " ms")
        fc, dc = get("fit", "compile_s"), get("direct", "compile_s")
        target(f"compile ≤ {TARGETS['compile_s']:.0f} s (fit + transfer)",
               None if fc is None or dc is None else fc + dc,
               TARGETS["compile_s"], " s")
        for s in ("direct", "cg"):
            for what, key in (("coefficients", "coef_over_forward"), ("fine shapes", "fine_over_forward")):
                target(f"gradient w.r.t. the {what} ≤ {TARGETS['grad_over_forward']:g}× forward ({s})",
                       get("grad", s, key), TARGETS["grad_over_forward"], "×")
        target(f"CG ≤ {TARGETS['cg_over_direct']:.0f}× direct", get("cg", "over_direct"), TARGETS["cg_over_direct"],
               "×")
    return "\n".join(L) + "\n"


_COMPARED = (("direct, cold per shape (ms)", ("direct", "cold_ms_per_shape")),
             ("direct, warm per shape (ms)", ("direct", "warm_ms_per_shape")),
             ("fit (s)", ("fit", "median_s")), ("fit compile (s)", ("fit", "compile_s")),
             ("transfer compile (s)", ("direct", "compile_s")))


def _value(r: dict, keys: tuple):
    x = r
    for k in keys:
        if not isinstance(x, dict) or k not in x:
            return None
        x = x[k]
    return x


def compare(results: list, committed: list) -> str:
    """This run beside the committed table, row by row, for the meshes both measured with the same
    batch (like with like); a mesh measured with other settings is said so, not compared."""
    by_mesh = {r["mesh"]: r for r in committed if "n_vertices" in r}
    L = ["Compared with the committed benchmarks/results/speed.json (same mesh, same batch):", "",
         "| mesh | quantity | committed | this run | ratio |", "|---|---|---:|---:|---:|"]
    for r in (r for r in results if "n_vertices" in r):
        old = by_mesh.get(r["mesh"])
        if old is None or old.get("n_inputs") != r.get("n_inputs") or old.get("n_vertices") != r.get("n_vertices"):
            L.append(f"| {r['mesh']} | not in the committed table with these settings | | | |")
            continue
        for label, keys in _COMPARED:
            a, b = _value(old, keys), _value(r, keys)
            if a is None or b is None:
                continue
            L.append(f"| {r['mesh']} | {label} | {a:.2f} | {b:.2f} | {b / a:.2f}× |" if a else
                     f"| {r['mesh']} | {label} | {a:.2f} | {b:.2f} | — |")
    return "\n".join(L) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scaling", action="store_true",
                   help="the scaling rows only: the four ICT meshes, baseline, fit and the direct transfer (no CG, "
                        "stages or gradients; ~1/4 of the full run's time)")
    p.add_argument("--quick", action="store_true",
                   help=f"only {', '.join(QUICK_SIZES)} (the targets' configuration), 2 repeats, compared with the "
                        "committed table")
    p.add_argument("--sizes", nargs="+", choices=SIZES, help=f"meshes (default all: {' '.join(SIZES)})")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed runs after the warm-up (default 5; fewer on the big meshes)")
    p.add_argument("--out", type=Path,
                   help="output folder (default benchmarks/out/, or benchmarks/results/ with --save)")
    add_save_option(p)
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per mesh")
    # worker mode (internal)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--json", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--settings", help=argparse.SUPPRESS)
    p.add_argument("--render", type=Path, help="re-make speed.md and scaling.png from a speed.json (no runs)")
    a = p.parse_args(argv)

    if a.worker:
        sys.path.insert(0, str(HERE))
        save = lambda r: a.json.write_text(json.dumps(r, indent=1))  # noqa: E731
        save(worker(a.worker, json.loads(a.settings), save))
        return 0

    a.out = output_dir(a) if a.out is None else a.out
    # the scaling rows are their own table (speed_scaling.*), beside the whole one (speed.*)
    stem = "speed_scaling" if a.scaling or (a.render is not None and a.render.stem == "speed_scaling") else "speed"
    a.out.mkdir(parents=True, exist_ok=True)
    if a.render:
        saved = json.loads(a.render.read_text())
        results, meta = saved["results"], saved["meta"]
    else:
        sizes = list(QUICK_SIZES) if a.quick else (a.sizes or list(SIZES[1:] if a.scaling else SIZES))
        repeats = 2 if a.quick else a.repeats
        command = "python benchmarks/speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
        results = []
        for mesh in sizes:
            settings = plan(mesh, repeats, a.quick)
            if a.scaling:
                settings.update(cg_inputs=0, scaling_only=True)
            print(f"== {mesh}: {settings}", flush=True)
            results.append(run_mesh(mesh, settings, a.timeout))
            ok = [r for r in results if "n_vertices" in r]
            meta = {"command": command.strip(),
                    "machine": f"{os.cpu_count()} CPU cores (shared), load average at the end "
                    f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}",
                    "jax": ok[0]["jax"] if ok else None, "backend": ok[0]["backend"] if ok else None}
            (a.out / f"{stem}.json").write_text(json.dumps({"meta": meta, "targets": TARGETS, "results": results},
                                                         indent=1) + "\n")
    ok = [r for r in results if "n_vertices" in r]
    md = markdown(results, meta)
    (a.out / f"{stem}.md").write_text(md)
    plot(results, a.out / "scaling.png")
    print()
    print(md)
    print(f"wrote {a.out / stem}.md, {stem}.json, scaling.png")
    committed = RESULTS / "speed.json"
    if committed.is_file() and a.out.resolve() != RESULTS.resolve():
        print()
        print(compare(results, json.loads(committed.read_text())["results"]))
    return 0 if len(ok) == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
