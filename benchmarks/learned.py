"""How the learned coefficient estimator depends on its training signal, on ``ict_style_v1``.

    python benchmarks/learned.py [--seeds 0 1 2 3 4] [--steps 10]

For each seed of the held-out training tasks (``ctjax._research.learn.held_out_tasks``: random strengths,
mixes and local pieces of the four training pairs, never a test shape), the estimator is learned
with and without the hinge on doing worse than DT (``worse_weight`` 30 / 0), and scored on the 71
held-out tests (``single:jawOpen`` repeats a training pair and is left out:
``_heldout.held_out_mask``) beside the paper's least squares: mean RMSE over DT's, the worst test's
ratio, how many tests are more than 5 % worse than DT, and the learned confidence power. Then the character's amplitude
(``ctjax._stages.amplitude``): its shrink learned on three disjoint sets of 40 seeds, the amplitude alone
scored, and the estimator learned on top of it for each seed and on two pools of five seeds.
Writes ``learned.md`` to ``benchmarks/out/`` (``benchmarks/results/`` with ``--save``) and prints it.
About 12 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import add_save_option, output_dir  # noqa: E402
from _heldout import held_out_mask  # noqa: E402

SCENARIO = ROOT.parent / "shared" / "data" / "scenarios" / "ict_style_v1.npz"

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import ctjax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the estimator's pure calls in float64
from ctjax._research import learn as L  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--out", help="the file to write (default learned.md in benchmarks/out/, or benchmarks/results/ "
                                  "with --save)")
    add_save_option(ap)
    args = ap.parse_args()
    args.out = args.out or str(output_dir(args) / "learned.md")
    if not SCENARIO.exists():
        sys.exit(f"{SCENARIO} not present")
    d = np.load(SCENARIO)
    model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"], method="paper")
    keep = held_out_mask(d)
    x = jnp.asarray(d["rough_test"][keep], jnp.float64)
    y = jnp.asarray(d["fine_test"][keep], jnp.float64)
    run = eqx.filter_jit(lambda m, inputs, c: m.transfer_jax(inputs, c, solver="direct")[0])
    coefficients = eqx.filter_jit(L.Estimator.coefficients)
    e_dt = np.asarray(L.vertex_rmse(x, y))

    def score_out(out):
        """Mean RMSE over DT's, the worst test's ratio, how many tests are more than 5 % worse."""
        e = np.asarray(L.vertex_rmse(out, y))
        r = e / e_dt
        return e.mean() / e_dt.mean(), r.max(), int(np.sum(r > 1.05))

    def score(mdl, c):
        return score_out(run(mdl, x, c))

    def learned_row(mdl, label, tag, **fit_kw):
        """Learn an estimator on ``mdl``, score it on the tests, add its table row and print it."""
        t0 = time.perf_counter()
        est = L.fit_estimator(mdl, steps=args.steps, lr=0.3, **fit_kw)
        fit_s = time.perf_counter() - t0
        m, w, n = score(mdl, coefficients(est, mdl, x))
        lines.append(f"| {label} | {tag} | {m:.3f} | {w:.2f} | {n} | {float(est.confidence_power):.2f} | {fit_s:.0f} |")
        print(lines[-1], flush=True)

    lines = ["| estimator | seed | mean / DT | worst / DT | tests > 5 % worse | confidence power | fit (s) |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    m, w, n = score(model, L.least_squares_coefficients(model, x))
    lines.append(f"| paper's least squares | - | {m:.3f} | {w:.2f} | {n} | - | - |")
    for label, worse in (("learned, hinge 30", 30.0), ("learned, no hinge", 0.0)):
        for seed in args.seeds:
            learned_row(model, label, seed, worse_weight=worse, seed=seed)
    # the character's amplitude (ctjax._stages.amplitude): the shrink learned on three disjoint sets of 40 seeds of
    # held-out tasks, each scored alone; then the coefficient estimator on top of the first, per seed
    # and on two pools of five seeds (five times the cost each)
    from ctjax._research.shrink import learn_shrink
    from ctjax._stages import amplitude as G

    lines += ["", "| amplitude (learned gain) | seeds | shrink | mean / DT | worst / DT | tests > 5 % worse "
              "| fit (s) |",
              "|---|---:|---:|---:|---:|---:|---:|"]
    rest = jnp.asarray(d["rest"], jnp.float64)
    shrinks = []
    for start in (0, 40, 80):
        t0 = time.perf_counter()
        k = learn_shrink(d["rest"], d["rough_train"], d["fine_train"], seeds=tuple(range(start, start + 40)))
        fit_s = time.perf_counter() - t0
        shrinks.append(k)
        g = G.gain_field(rest, jnp.asarray(d["rough_train"], jnp.float64), jnp.asarray(d["fine_train"], jnp.float64), k)
        m, w, n = score_out(G.amplify(rest, x, g))
        lines.append(f"| amplitude alone | {start}-{start + 39} | {k:.3f} | {m:.3f} | {w:.2f} | {n} | {fit_s:.1f} |")
        print(lines[-1], flush=True)
    gained = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"],
                                         regions=np.asarray(model.regions), gain=shrinks[0], method="paper")
    lines += ["", f"| amplitude (shrink {gained.gain_shrink:.3f}) + learned estimator | seed | mean / DT "
              "| worst / DT | "
              "tests > 5 % worse | confidence power | fit (s) |", "|---|---:|---:|---:|---:|---:|---:|"]
    m, w, n = score(gained, L.least_squares_coefficients(gained, x))
    lines.append(f"| + paper's least squares | - | {m:.3f} | {w:.2f} | {n} | - | - |")
    for seed in args.seeds:
        learned_row(gained, "+ learned, hinge 30", seed, seed=seed)
    for pool in ((0, 1, 2, 3, 4), (5, 6, 7, 8, 9)):
        learned_row(gained, "+ learned, hinge 30, pooled", f"{pool[0]}-{pool[-1]}", seeds=pool)
    text = "\n".join(lines)
    print("\n" + text)
    Path(args.out).write_text(f"Learned estimators on ict_style_v1 ({int(keep.sum())} held-out tests of "
                              f"{len(keep)}), {args.steps} Adam steps, 6 local pieces "
                              f"per fold\n\n{text}\n")


if __name__ == "__main__":
    main()
