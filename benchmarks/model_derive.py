"""What recomputing a model's derived arrays (vertex system, mappings) inside a traced call costs.

    python benchmarks/model_derive.py [--k 8] [--repeats 3]

On ``ict_style_v1`` (or the demo scenario when ../shared is absent): the derivation alone, a
transfer of K inputs with the model's cached derived arrays (NumPy in, and JAX in eagerly), and the
same transfer with the model itself traced (``eqx.filter_jit``: derived arrays recomputed in the
program, as under ``eqx.filter_grad`` of the model). Best of ``--repeats`` after one warm-up call.
Prints a table and writes ``model_derive.md`` to ``benchmarks/out`` (``--save``: ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import ctjax

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT.parent / "shared" / "data" / "scenarios" / "ict_style_v1.npz"


def best(fn, repeats):
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--k", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--save", action="store_true")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    if SCENARIO.exists():
        d, name = dict(np.load(SCENARIO)), "ict_style_v1"
    else:
        d, name = ctjax.make_demo_scenario().arrays(), "demo scenario"
    model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"], method="paper")
    x_np = np.asarray(d["rough_test"][: args.k], np.float64)
    x = jnp.asarray(x_np)
    # the method object of the traced model recomputes what derives from its sources
    derive = jax.jit(lambda m: (m.transfer_method.system, m.transfer_method.basis))
    traced = eqx.filter_jit(lambda m, a: m.transfer(a))
    cached = jax.jit(lambda a: model.transfer(a))
    rows = [
        ("derive (system + mappings) alone", best(lambda: derive(model), args.repeats)),
        (f"transfer, NumPy in, cached ({args.k} inputs)", best(lambda: model.transfer(x_np), args.repeats)),
        (f"transfer, JAX in, jit, model closed over (cached) ({args.k})", best(lambda: cached(x), args.repeats)),
        (f"transfer, JAX in, model traced: recomputed ({args.k})", best(lambda: traced(model, x), args.repeats)),
    ]
    v, t = model.rest.shape[0], model.topology.triangles.shape[0]
    lines = [f"# Derived arrays: recomputed vs cached ({name}: V = {v}, T = {t}, M = {model.n_examples}, "
             f"R = {model.n_regions}; {jax.default_backend()}, best of {args.repeats})", "",
             "| call | seconds |", "|---|---|"] + [f"| {what} | {sec:.3f} |" for what, sec in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    out = ROOT / "benchmarks" / ("results" if args.save else "out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "model_derive.md").write_text(text)


if __name__ == "__main__":
    main()
