"""Mutation check of the test suite (a script: not collected by pytest, not run by CI).

Each mutant is one deliberate bug in the core, applied to a temporary copy of the repository (the
working tree is never touched). The quick tests that guard that code run against the mutant; the
mutant is *caught* when they fail. Every mutant must be caught: one that survives is a hole in the
suite (add a test). The text replaced must occur exactly once, so a refactoring that moves the code
makes the script say so instead of silently testing nothing.

    python tests/mutation.py              # every mutant, its tests only
    python tests/mutation.py --list       # the mutants and the tests each runs
    python tests/mutation.py slerp_order  # some of them

Prints a Markdown table (the one in tests/README.md) and exits 1 when a mutant survives.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# name: (file, original text, mutated text, what the bug is, pytest arguments)
MUTANTS = {
    "slerp_order": (
        "ctjax/_stages/blend.py", "            q = quat_mul(q, qs[m])", "            q = quat_mul(qs[m], q)",
        "slerp product order reversed (per-triangle kernel)",
        ["tests/test_blend.py", "-k", "scipy_reference or depends_on_the_order"]),
    "slerp_order_batched": (
        "ctjax/_stages/blend.py",
        "                    q = jax.lax.optimization_barrier("
        "_quat_mul_soa(q, _quat_pow_soa(wm[m], rot_c[m], r2[m], terms)))",
        "                    q = jax.lax.optimization_barrier("
        "_quat_mul_soa(_quat_pow_soa(wm[m], rot_c[m], r2[m], terms), q))",
        "slerp product order reversed (batched path)",
        ["tests/test_blend_batch.py", "-k", "equals_per_triangle_kernel and slerp"]),
    "anchor_threshold_x10": (
        "ctjax/_solve/system.py", "    mask = n < rel_tol * jnp.max(n)", "    mask = n < 10 * rel_tol * jnp.max(n)",
        "default anchor threshold 1e-6 -> 1e-5 of the largest displacement",
        ["tests/test_rules.py", "-k", "static_anchors"]),
    "anchor_fallback": (
        "ctjax/_solve/system.py", "    fallback = jnp.arange(n.shape[0]) == jnp.argmin(n)",
        "    fallback = jnp.arange(n.shape[0]) == jnp.argmax(n)",
        "anchor fallback: the most-moving vertex instead of the least",
        ["tests/test_rules.py", "-k", "static_anchors"]),
    "fourth_vertex_sign": (
        "ctjax/_geometry/gradients.py", "    frame = tuple((e1[c], e2[c], n[c] * scale) for c in range(3))",
        "    frame = tuple((e1[c], e2[c], (-1.0 if c == 2 else 1.0) * n[c] * scale) for c in range(3))",
        "one fourth-vertex coordinate's sign flipped (batched deformation gradients)",
        ["tests/test_rules.py", "-k", "batched_deformation_gradients"]),
    "fourth_vertex_sign_kernel": (
        "ctjax/_geometry/gradients.py", "    return jnp.stack([e1, e2, n * _normal_scale(n @ n)], axis=1)",
        "    return jnp.stack([e1, e2, n * _normal_scale(n @ n) * jnp.array([1.0, 1.0, -1.0])], axis=1)",
        "one fourth-vertex coordinate's sign flipped (per-triangle kernel)",
        ["tests/test_frames.py", "-k", "matches_method"]),
    "box_ignored": (
        "ctjax/_stages/coefficients.py",
        "    f = jax.vmap(jax.vmap(lambda hh, gg, pp: box_lsq_one(hh, gg, lo, hi, pp)), in_axes=(None, 0, None))",
        "    f = jax.vmap(jax.vmap(lambda hh, gg, pp: box_lsq_one(hh, gg, -9e9, 9e9, pp)), in_axes=(None, 0, None))",
        "coefficient box ignored (unbounded least squares)",
        ["tests/test_rules.py", "-k", "region_coefficients_are_the_box"]),
    "two_means_tie": (
        "ctjax/_stages/segment.py", "        new = (((p - c1) ** 2).sum(1) < ((p - c0) ** 2).sum(1)).astype(np.int64)",
        "        new = (((p - c1) ** 2).sum(1) <= ((p - c0) ** 2).sum(1)).astype(np.int64)",
        "2-means tie rule inverted (a point equally far joins cluster 1)",
        ["tests/test_rules.py", "-k", "two_means"]),
    "two_means_seed_tie": (
        "ctjax/_stages/segment.py", "    c0 = p[np.argmax(((p - p.mean(0)) ** 2).sum(1))]",
        "    c0 = p[len(p) - 1 - np.argmax((((p - p.mean(0)) ** 2).sum(1))[::-1])]",
        "2-means seed tie: the highest index instead of the lowest",
        ["tests/test_rules.py", "-k", "two_means"]),
    "no_relabel": (
        "ctjax/_stages/segment.py",
        "        per_level.append(np.unique(code, return_inverse=True)[1].astype(np.int32))",
        "        per_level.append(code.astype(np.int32))",
        "a level's region ids not relabelled 0..R-1 after a split that did not happen",
        ["tests/test_rules.py", "-k", "segment"]),
    "tikhonov_large": (
        "ctjax/_stages/coefficients.py", "_REL_TIKHONOV = 1e-15", "_REL_TIKHONOV = 1e-3",
        "the coefficients' relative regularisation 1e-15 -> 1e-3 (weights biased toward 0)",
        ["tests/test_rules.py", "-k", "region_coefficients_are_the_box"]),
    "triangle_index_wrap": (
        "ctjax/_base/validate.py", "    t = _integers(t, name, \"vertex indices\")\n",
        "    t = _integers(t, name, \"vertex indices\").astype(np.int32)\n",
        "triangle indices cast to int32 before the range check (2**32 + i wraps to i)",
        ["tests/test_errors.py", "-k", "huge_triangle_index"]),
    "save_overwrites": (
        "ctjax/_pipelines/correspond.py", "        if not force and (path.exists() or path.is_symlink()):",
        "        if False:",
        "Correspondence.save overwrites an existing file without force",
        ["tests/test_correspond.py", "-k", "save_load"]),
}


def _copy(dst: Path) -> Path:
    repo = dst / "repo"
    for name in ("ctjax", "tests", "benchmarks", "pyproject.toml"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, repo / name, ignore=shutil.ignore_patterns("__pycache__", "out", ".hypothesis"))
        elif src.exists():
            shutil.copy2(src, repo / name)
    shared = ROOT.parent / "shared"
    if shared.exists():
        (dst / "shared").symlink_to(shared)  # the tests find the data as ../shared (never copied)
    return repo


def run_one(name: str, timeout: float) -> tuple[str, float]:
    path, old, new, _, args = MUTANTS[name]
    with tempfile.TemporaryDirectory(prefix=f"ctjax-mutant-{name}-") as tmp:
        repo = _copy(Path(tmp))
        f = repo / path
        text = f.read_text()
        if text.count(old) != 1:
            return f"NOT APPLIED ({path}: the original text occurs {text.count(old)} times)", 0.0
        f.write_text(text.replace(old, new))
        env = dict(os.environ, PYTHONPATH=str(repo), PYTHONDONTWRITEBYTECODE="1")
        t0 = time.perf_counter()
        try:
            cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:xdist", "-p", "no:cacheprovider", *args]
            proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "caught (timeout)", time.perf_counter() - t0
        seconds = time.perf_counter() - t0
        if proc.returncode == 1:
            return "caught", seconds
        if proc.returncode == 0:
            return "SURVIVED", seconds
        return f"ERROR (pytest exit {proc.returncode}: {proc.stdout.strip().splitlines()[-1:]})", seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="mutants to run (default: all)")
    p.add_argument("--list", action="store_true", help="list the mutants and their tests")
    p.add_argument("--timeout", type=float, default=900, help="seconds per mutant")
    args = p.parse_args(argv)
    names = args.names or list(MUTANTS)
    unknown = [n for n in names if n not in MUTANTS]
    if unknown:
        p.error(f"unknown mutant(s) {unknown}; --list shows them")
    print("| mutant | bug | tests run | result | seconds |\n|---|---|---|---|---:|")
    survived = 0
    for n in names:
        path, _, _, what, tests = MUTANTS[n]
        result, seconds = ("-", 0.0) if args.list else run_one(n, args.timeout)
        survived += result != "caught" and not result.startswith("caught")
        print(f"| `{n}` | {what} (`{path}`) | `{' '.join(tests)}` | {result} | {seconds:.0f} |", flush=True)
    return 1 if survived and not args.list else 0


if __name__ == "__main__":
    sys.exit(main())
