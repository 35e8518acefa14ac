"""How the learned coefficient estimator depends on its training signal, on ``ict_style_v1``.

    python benchmarks/learned.py [--seeds 0 1 2 3 4] [--steps 10]

For each seed of the held-out training tasks (``ctjax._learn.held_out_tasks``: random strengths,
mixes and local pieces of the four training pairs, never a test shape), the estimator is learned
with and without the hinge on doing worse than DT (``worse_weight`` 30 / 0), and scored on the 72
tests beside the paper's least squares: mean RMSE over DT's, the worst test's ratio, how many tests
are more than 5 % worse than DT, and the learned confidence power. Then the character's amplitude
(``ctjax._gain``): its shrink learned on three disjoint sets of 40 seeds, the amplitude alone
scored, and the estimator learned on top of it for each seed and on two pools of five seeds.
Writes ``learned.md`` to ``benchmarks/results`` and prints it. About 12 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT.parent / "shared" / "data" / "scenarios" / "ict_style_v1.npz"

import ctjax  # noqa: E402  (before JAX: float64 and XLA flags)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from ctjax import _learn as L  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "learned.md"))
    args = ap.parse_args()
    if not SCENARIO.exists():
        sys.exit(f"{SCENARIO} not present")
    d = np.load(SCENARIO)
    model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"])
    x = jnp.asarray(d["rough_test"], jnp.float64)
    y = jnp.asarray(d["fine_test"], jnp.float64)
    run = eqx.filter_jit(lambda m, inputs, c: m.transfer_jax(inputs, c, solver="direct")[0])
    coefficients = eqx.filter_jit(L.Estimator.coefficients)
    e_dt = np.asarray(L.vertex_rmse(x, y))

    def score_model(mdl, c):
        e = np.asarray(L.vertex_rmse(run(mdl, x, c), y))
        r = e / e_dt
        return e.mean() / e_dt.mean(), r.max(), int(np.sum(r > 1.05))

    def score(c):
        return score_model(model, c)

    lines = ["| estimator | seed | mean / DT | worst / DT | tests > 5 % worse | confidence power | fit (s) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    m, w, n = score(L.least_squares_coefficients(model, x))
    lines.append(f"| paper's least squares | - | {m:.3f} | {w:.2f} | {n} | - | - |")
    for label, worse in (("learned, hinge 30", 30.0), ("learned, no hinge", 0.0)):
        for seed in args.seeds:
            t0 = time.perf_counter()
            est = L.fit_estimator(model, steps=args.steps, lr=0.3, worse_weight=worse, seed=seed)
            fit_s = time.perf_counter() - t0
            m, w, n = score(coefficients(est, model, x))
            lines.append(f"| {label} | {seed} | {m:.3f} | {w:.2f} | {n} | {float(est.confidence_power):.2f} | "
                         f"{fit_s:.0f} |")
            print(lines[-1], flush=True)
    # the character's amplitude (ctjax._gain): the shrink learned on three disjoint sets of 40 seeds of
    # held-out tasks; then the coefficient estimator on top of the first, for each seed
    from ctjax import _gain as G

    lines += ["", "| amplitude (learned gain) | seeds | shrink | mean / DT | worst / DT | tests > 5 % worse | fit (s) |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    gained = None
    for start in (0, 40, 80):
        t0 = time.perf_counter()
        k = G.learn_shrink(d["rest"], d["rough_train"], d["fine_train"], seeds=tuple(range(start, start + 40)))
        fit_s = time.perf_counter() - t0
        gm = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"], gain=k)
        gained = gm if gained is None else gained
        e = np.asarray(L.vertex_rmse(gm.amplify(x), y))
        r = e / e_dt
        lines.append(f"| amplitude alone | {start}-{start + 39} | {k:.3f} | {e.mean() / e_dt.mean():.3f} | {r.max():.2f} | "
                     f"{int(np.sum(r > 1.05))} | {fit_s:.1f} |")
        print(lines[-1], flush=True)
    lines += ["", f"| amplitude (shrink {gained.gain_shrink:.3f}) + learned estimator | seed | mean / DT | worst / DT | "
              "tests > 5 % worse | confidence power | fit (s) |", "|---|---:|---:|---:|---:|---:|---:|"]
    m, w, n = score_model(gained, L.least_squares_coefficients(gained, x))
    lines.append(f"| + paper's least squares | - | {m:.3f} | {w:.2f} | {n} | - | - |")
    for seed in args.seeds:
        t0 = time.perf_counter()
        est = L.fit_estimator(gained, steps=args.steps, lr=0.3, seed=seed)
        fit_s = time.perf_counter() - t0
        m, w, n = score_model(gained, coefficients(est, gained, x))
        lines.append(f"| + learned, hinge 30 | {seed} | {m:.3f} | {w:.2f} | {n} | {float(est.confidence_power):.2f} | "
                     f"{fit_s:.0f} |")
        print(lines[-1], flush=True)
    for pool in ((0, 1, 2, 3, 4), (5, 6, 7, 8, 9)):  # the tasks of five seeds pooled (five times the cost)
        t0 = time.perf_counter()
        est = L.fit_estimator(gained, steps=args.steps, lr=0.3, seeds=pool)
        fit_s = time.perf_counter() - t0
        m, w, n = score_model(gained, coefficients(est, gained, x))
        lines.append(f"| + learned, hinge 30, pooled | {pool[0]}-{pool[-1]} | {m:.3f} | {w:.2f} | {n} | "
                     f"{float(est.confidence_power):.2f} | {fit_s:.0f} |")
        print(lines[-1], flush=True)
    text = "\n".join(lines)
    print("\n" + text)
    Path(args.out).write_text(f"Learned estimators on ict_style_v1 (72 tests), {args.steps} Adam steps, 6 local pieces "
                              f"per fold\n\n{text}\n")


if __name__ == "__main__":
    main()
