"""Agreement with the reference implementation on ../shared/data/scenarios/ict_style_v1.npz and
ict_style_v2.npz (skipped when absent), and the whole pipeline at full ICT size, in a subprocess with
a timeout and no XLA flags (a deadlock of batched LAPACK kernels on XLA's CPU pool was once seen on
2-core machines)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import ICT_NARROW, SCENARIO

import ctjax


def rmse(a, b):
    return np.sqrt(((a - b) ** 2).sum(-1).mean(-1))


@pytest.fixture(scope="module")
def full(scenario, tmp_path_factory):
    """The fresh full-size process (``FULL_SIZE``), run once: its model's regions, coefficients and
    outputs on the 72 tests, for the comparisons below."""
    path = tmp_path_factory.mktemp("reference") / "auto.npz"
    _run_fresh(FULL_SIZE, timeout=600, out=path)
    return dict(np.load(path))


@pytest.mark.slow
def test_regions_equal_reference(scenario, full):
    np.testing.assert_array_equal(full["regions"], scenario["reference_regions"])


@pytest.mark.slow
def test_coefficients_match_reference(scenario, full):
    # measured 3.5e-8 (max abs, ict_style_v1, this machine's LAPACK)
    np.testing.assert_allclose(full["coefficients"], scenario["reference_coefficients"], atol=4e-7)


@pytest.mark.slow
def test_outputs_and_rmse_match_reference(scenario, full):
    out = full["outputs"]
    # measured: outputs 4.8e-7 (max abs), per-test RMSE 2.6e-10
    np.testing.assert_allclose(out, scenario["reference_auto_test"], rtol=0, atol=5e-6)
    np.testing.assert_allclose(rmse(out, scenario["fine_test"]), scenario["reference_rmse_auto"], rtol=0, atol=3e-9)


@pytest.mark.slow
def test_rmse_single_subjective_match_reference(scenario):
    d = scenario
    for regions, key in (("single", "reference_rmse_single"), (d["subjective_regions"], "reference_rmse_subjective")):
        model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"],
                                            regions=regions, method="paper")
        out = model.transfer(d["rough_test"])
        np.testing.assert_allclose(rmse(out, d["fine_test"]), d[key], rtol=0, atol=3e-9)  # measured 2.9e-10, 2.0e-10


@pytest.mark.slow
def test_dt_reproduces_rough(scenario):
    d = scenario
    # measured 4.8e-7 (max abs) for both: the scenario's rough shapes are stored in float32
    out = ctjax.deformation_transfer(d["source_rest"], d["source_test"], d["rest"], d["triangles"])
    np.testing.assert_allclose(out, d["rough_test"], rtol=0, atol=5e-6)
    out_train = ctjax.deformation_transfer(d["source_rest"], d["source_train"], d["rest"], d["triangles"])
    np.testing.assert_allclose(out_train, d["rough_train"], rtol=0, atol=5e-6)


@pytest.mark.slow
def test_invariants_on_ict_face():
    """The first four invariants of docs/method.md on the real ICT face (narrow area), with ICT expressions."""
    if not ICT_NARROW.exists():
        pytest.skip(f"ICT data not found at {ICT_NARROW}")
    d = np.load(ICT_NARROW)
    rest = d["neutral"].astype(np.float64)
    tris = d["triangles"]
    names = list(d["expression_names"])
    pick = [names.index(n) for n in ("jawOpen", "mouthSmile_L", "eyeBlink_R", "browInnerUp_L")]
    poses = rest + d["expression_deltas"][pick].astype(np.float64)
    # 1. DT onto the source itself reproduces the poses
    np.testing.assert_allclose(ctjax.deformation_transfer(rest, poses, rest, tris), poses, atol=1e-6)
    # 2. F = R: identity mappings, output = input
    m = ctjax.CharacterTransfer.fit(rest, tris, poses, poses, levels=2, method="paper")
    others = rest + d["expression_deltas"][[names.index("mouthPucker"), names.index("cheekPuff_L")]].astype(np.float64)
    np.testing.assert_allclose(m.transfer(others), others, atol=1e-6)
    # 3. Y = R_m with a style: output F_m
    fine = poses.copy()
    fine[0] = rest + 1.3 * (poses[0] - rest)  # this character opens its jaw more
    m = ctjax.CharacterTransfer.fit(rest, tris, poses, fine, levels=2, method="paper")
    np.testing.assert_allclose(m.transfer(poses), fine, atol=1e-5)
    # 4. zero weights → output = input
    zero = np.zeros((m.n_regions, m.n_examples))
    np.testing.assert_allclose(m.transfer(others, coefficients=zero), others, atol=1e-6)


FULL_SIZE = textwrap.dedent("""
    import jax
    jax.config.update("jax_enable_x64", True)  # the pure function follows the dtype given: float64 here
    import numpy as np, jax.numpy as jnp, ctjax
    d = np.load({path!r})
    m = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"], method="paper")
    # the direct solve on every test (what solver="auto" runs on a CPU), compared in pytest
    out, info = m.transfer(d["rough_test"], solver="direct", return_info=True)
    np.savez({out!r}, regions=np.asarray(m.regions), coefficients=np.asarray(info.coefficients), outputs=out)
    # CG against the reference outputs (measured 4.8e-7 max abs, as the direct solve: the reference is
    # stored in float32)
    out = m.transfer(d["rough_test"][:6], solver="cg")
    err = float(np.abs(out - d["reference_auto_test"][:6]).max())
    assert err < 5e-6, ("cg", err)

    sel = np.arange(0, 72, 9)
    args = tuple(jnp.asarray(a, jnp.float64) for a in (d["rest"], d["rough_train"], d["rough_test"][sel],
                                                       d["fine_test"][sel]))
    regions, tris = np.asarray(m.regions), d["triangles"]
    c0 = jnp.full((len(sel), m.n_regions, m.n_examples), 0.5)

    grads = dict()
    for solver in ("cg", "direct"):
        def loss(c, fine, rest, rough_train, x, target):
            out, _ = ctjax.character_transfer(rest, tris, rough_train, fine, x, regions, coefficients=c, solver=solver)
            return jnp.sum((out - target) ** 2)

        grads[solver] = jax.jit(jax.grad(loss, argnums=(0, 1)))(c0, jnp.asarray(d["fine_train"], jnp.float64), *args)
    # the cotangent solve of the 85-anchor input stagnates above CG's tolerance: the best iterate must
    # be returned (the last one drifted to gradients of 1e40)
    for g_cg, g_direct in zip(grads["cg"], grads["direct"]):
        assert bool(jnp.all(jnp.isfinite(g_cg)))
        err = float(jnp.max(jnp.abs(g_cg - g_direct)) / jnp.max(jnp.abs(g_direct)))
        assert err < 1e-6, err
    print("ok")
""")


@pytest.mark.slow
def test_full_size_fresh_process(full):
    """At full ICT size, in one fresh process without XLA flags (ctjax sets none), bounded in time: fit,
    transfer with both solvers (the direct one's results checked above, CG's against the reference in
    the process), and jax.grad of the pure pipeline with CG and direct. The CG gradient once deadlocked
    a 2-core CPU (two batched LAPACK kernels blocking both intra-op pool threads); the pipeline now calls
    no batched LAPACK kernel (``ctjax/_linalg/dense.py``). The fixture ran it: it exited 0, printed "ok"."""
    assert set(full) == {"regions", "coefficients", "outputs"}


def _run_fresh(template: str, timeout: float, out) -> None:
    """Run a script template (``{path}`` = the scenario, ``{out}`` = the file it writes) in a fresh
    process without XLA_FLAGS; it must exit 0 and print "ok" last."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", template.format(path=str(SCENARIO), out=str(out))], env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip().endswith("ok")


SCENARIO_V2 = SCENARIO.with_name("ict_style_v2.npz")


@pytest.mark.slow
def test_v2_paper_method_matches_its_reference_arrays():
    """``method="paper"`` on the second scenario (M = 5, 74 tests): the reference's 16 automatic
    regions, its coefficients, outputs and per-test RMSE."""
    if not SCENARIO_V2.exists():
        pytest.skip(f"scenario data not found at {SCENARIO_V2}")
    d = dict(np.load(SCENARIO_V2))
    model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"], method="paper")
    np.testing.assert_array_equal(np.asarray(model.regions), d["reference_regions"])
    out, info = model.transfer(d["rough_test"], solver="direct", return_info=True)
    # measured on v2: coefficients 3.0e-7, outputs 4.8e-7 (max abs), per-test RMSE 8.7e-10
    np.testing.assert_allclose(np.asarray(info.coefficients), d["reference_coefficients"], rtol=0, atol=3e-6)
    np.testing.assert_allclose(out, d["reference_auto_test"], rtol=0, atol=5e-6)
    np.testing.assert_allclose(rmse(out, d["fine_test"]), d["reference_rmse_auto"], rtol=0, atol=9e-9)
