"""The methods as objects (``ctjax.PaperMethod``, ``ctjax.DisplacementMethod`` over
``ctjax.AbstractTransferMethod``): the interface, one pure form per method equal to the model's
transfer, the paper's invariant (a training input gives its fine shape), and JAX in, JAX out (also
with x64 off, in a fresh process)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field, turning_map

import ctjax
from ctjax._methods.base import coefficient_option

#: fixed map settings (a gain as the safe map, a smoothed 3×3 map as the accurate one), so that the
#: default method's object is built without learning
SETTINGS = ctjax.GatedSettings(ctjax.MapSettings(0, 1.0, None), ctjax.MapSettings(2, 1.0, 0.3), 0.2)


class Case:
    """A small patch with M = 3 training pairs whose fine shapes turn and scale the rough motion,
    and K = 2 new inputs."""

    def __init__(self, n=7, m=3, k=2, seed=3):
        rng = np.random.default_rng(seed)
        self.rest, self.tris = grid_mesh(n)
        a = turning_map(self.rest, 20.0)
        rough = np.stack([smooth_field(self.rest, rng, 0.1) for _ in range(m)])
        tests = np.stack([smooth_field(self.rest, rng, 0.1) for _ in range(k)])
        self.rough_train = self.rest + rough
        self.fine_train = self.rest + np.einsum("vij,kvj->kvi", a, rough)
        self.inputs = self.rest + tests


@pytest.fixture(scope="module")
def case():
    return Case()


@pytest.fixture(scope="module")
def paper(case):
    return ctjax.CharacterTransfer.fit(case.rest, case.tris, case.rough_train, case.fine_train, method="paper",
                                       levels=1)


@pytest.fixture(scope="module")
def default(case):
    """The default method, learned (``fit(method="ctjax")``: its settings chosen on held-out pairs)."""
    return ctjax.CharacterTransfer.fit(case.rest, case.tris, case.rough_train, case.fine_train, levels=1)


@pytest.fixture(scope="module")
def displacement(case):
    return ctjax.DisplacementMethod.from_settings(case.rest, case.tris, case.rough_train, case.fine_train, SETTINGS)


# ---------------------------------------------------------------- the interface


def test_methods_are_final_modules_over_the_abstract_interface(paper, displacement, case):
    """Both methods are ``AbstractTransferMethod``s (the interface cannot be built on its own); each
    transfer is pure (jit gives the same arrays), returns its own info (region coefficients only for
    the paper's), and ``restricted`` keeps the method's kind on fewer pairs."""
    with pytest.raises(TypeError):
        ctjax.AbstractTransferMethod()
    x = jnp.asarray(case.inputs)
    for method, info_type in ((paper.region_method, ctjax.CTInfo), (displacement, ctjax.DisplacementInfo)):
        assert isinstance(method, ctjax.AbstractTransferMethod) and isinstance(method, eqx.Module)
        out, info = method.transfer(x)
        assert isinstance(info, info_type) and out.shape == x.shape
        jitted, _ = jax.jit(lambda m, a: m.transfer(a))(method, x)
        np.testing.assert_allclose(np.asarray(jitted), np.asarray(out), rtol=0, atol=1e-12)
        sub = method.restricted([0, 2])
        assert type(sub) is type(method) and sub.n_examples == 2
    _, dinfo = displacement.transfer(x)
    assert not hasattr(dinfo, "coefficients")
    assert dinfo.gate.shape == x.shape[:2] and bool(jnp.all((dinfo.gate >= 0) & (dinfo.gate <= 1)))
    assert paper.transfer_method.n_regions == paper.n_regions


def test_coefficient_option_is_read_in_one_place():
    """Every ``coefficients=`` value reads into one ``CoefficientOption``; a bad string is a clear error
    (the same one from the model, its sharded path included)."""
    assert ctjax.CoefficientOption("lsq") == coefficient_option(None)
    assert coefficient_option(None, default="none").kind == "none"
    assert coefficient_option(np.zeros((2, 3))).kind == "array"
    assert coefficient_option(ctjax.Estimator.least_squares()).kind == "estimator"
    with pytest.raises(ctjax.InputError, match="coefficients: expected None, 'lsq'"):
        coefficient_option("lsqq")


def test_model_options_are_checked_with_clear_errors(paper, case):
    with pytest.raises(ctjax.InputError, match="coefficients: expected None, 'lsq'"):
        paper.transfer(case.inputs, coefficients="bogus")
    with pytest.raises(ctjax.InputError, match="coefficients: expected None, 'lsq'"):
        paper.transfer(case.inputs, coefficients="bogus", sharding="auto")
    with pytest.raises(ctjax.InputError, match="has no estimator"):
        paper.transfer(case.inputs, coefficients="learned")
    with pytest.raises(ctjax.InputError, match="method: expected 'ctjax' or 'paper'"):
        ctjax.CharacterTransfer.fit(case.rest, case.tris, case.rough_train, case.fine_train, method="papers")


# ---------------------------------------------------------------- one pure form per method


def test_paper_model_equals_its_pure_form(paper, case):
    """``model.transfer`` (NumPy and JAX), the method object's transfer and ``ctjax.character_transfer``
    of the same arrays agree to 1e-9."""
    ref, info = ctjax.character_transfer(case.rest, case.tris, case.rough_train, case.fine_train, case.inputs,
                                         np.asarray(paper.regions))
    for out in (paper.transfer(case.inputs), paper.transfer(jnp.asarray(case.inputs)),
                paper.transfer_method.transfer(jnp.asarray(case.inputs))[0]):
        assert float(np.max(np.abs(np.asarray(out) - np.asarray(ref)))) < 1e-9
    method_out, method_info = paper.transfer_method.transfer(jnp.asarray(case.inputs))
    np.testing.assert_allclose(np.asarray(method_info.coefficients), np.asarray(info.coefficients), atol=1e-9)


def test_displacement_method_equals_its_pure_form(displacement, case):
    """``DisplacementMethod.transfer`` and ``ctjax.displacement_transfer`` agree to 1e-9, and both are
    the map applied (``ctjax.apply_map`` of ``ctjax.displacement_map``)."""
    x = jnp.asarray(case.inputs)
    ref, ref_info = ctjax.displacement_transfer(case.rest, case.tris, case.rough_train, case.fine_train, case.inputs,
                                                SETTINGS)
    out, info = displacement.transfer(x)
    assert float(jnp.max(jnp.abs(out - ref))) < 1e-9
    np.testing.assert_allclose(np.asarray(info.gate), np.asarray(ref_info.gate), atol=1e-12)
    adj = ctjax.vertex_adjacency(case.tris, len(case.rest))
    dmap = ctjax.displacement_map(jnp.asarray(case.rest), jnp.asarray(case.rough_train), jnp.asarray(case.fine_train),
                                  adj, SETTINGS)
    by_hand = ctjax.apply_map(jnp.asarray(case.rest), x, dmap)
    assert float(jnp.max(jnp.abs(out - by_hand))) < 1e-12
    assert float(jnp.max(jnp.abs(out - x))) > 1e-3  # the map does change the input


@pytest.mark.slow  # the default's fit learns its settings on held-out pairs
def test_default_model_equals_its_pure_form(default, case):
    """``fit(method="ctjax")``'s ``model.transfer`` (NumPy and JAX), its method object and
    ``ctjax.displacement_transfer`` with the model's learned settings agree to 1e-9."""
    assert isinstance(default.transfer_method, ctjax.DisplacementMethod)
    ref, _ = ctjax.displacement_transfer(case.rest, case.tris, case.rough_train, case.fine_train, case.inputs,
                                         default.map_settings, default.map_confidence)
    for out in (default.transfer(case.inputs), default.transfer(jnp.asarray(case.inputs)),
                default.transfer_method.transfer(jnp.asarray(case.inputs))[0]):
        assert float(np.max(np.abs(np.asarray(out) - np.asarray(ref)))) < 1e-9
    fitted = ctjax.DisplacementMethod.fit(case.rest, case.tris, case.rough_train, case.fine_train)
    assert fitted.settings == default.map_settings
    np.testing.assert_allclose(np.asarray(fitted.confidence), np.asarray(default.map_confidence), atol=1e-12)
    # coefficients="lsq": the paper's mappings on top of the map, the region method's transfer
    lsq = default.transfer(case.inputs, coefficients="lsq")
    via, _ = default.region_method.transfer(jnp.asarray(case.inputs))
    assert float(np.max(np.abs(lsq - np.asarray(via)))) < 1e-9


def test_paper_method_fit_equals_the_model(paper, case):
    """``PaperMethod.fit`` builds the method a ``fit(method="paper")`` model transfers with."""
    method = ctjax.PaperMethod.fit(case.rest, case.tris, case.rough_train, case.fine_train, levels=1)
    np.testing.assert_array_equal(np.asarray(method.regions), np.asarray(paper.regions))
    out, _ = method.transfer(jnp.asarray(case.inputs))
    assert float(np.max(np.abs(np.asarray(out) - paper.transfer(case.inputs)))) < 1e-9


# ---------------------------------------------------------------- the paper's invariant, for every method

#: the methods whose training inputs give their fine shapes (docs/method.md's invariant); the default
#: method returns them too (its pairs' residuals added back where an input is their own motion)
INVARIANT_METHODS = ["paper", "ctjax"]


@pytest.mark.parametrize("method", INVARIANT_METHODS)
def test_a_training_input_gives_its_fine_shape(method, request, case):
    """An input equal to a training pair's rough shape gives that pair's fine shape, to 1e-6 (model
    and method object, alone and in a batch with a new input)."""
    model = request.getfixturevalue({"paper": "paper", "ctjax": "default"}[method])
    out = model.transfer(case.rough_train)
    assert float(np.max(np.abs(out - case.fine_train))) < 1e-6
    mixed = model.transfer(np.concatenate([case.inputs[:1], case.rough_train[1:2]]))
    assert float(np.max(np.abs(mixed[1] - case.fine_train[1]))) < 1e-6
    obj, _ = model.transfer_method.transfer(jnp.asarray(case.rough_train))
    assert float(jnp.max(jnp.abs(obj - case.fine_train))) < 1e-6


# ---------------------------------------------------------------- JAX in, JAX out


def test_numpy_inputs_with_traced_coefficients_take_the_jax_path(paper, case):
    """``jax.grad`` of a loss of ``model.transfer(x_numpy, coefficients=c)`` in ``c``: the JAX path,
    its gradient equal to central differences."""
    x = case.inputs
    target = jnp.asarray(case.inputs) + 0.01

    def loss(c):
        return jnp.sum((paper.transfer(x, coefficients=c) - target) ** 2)

    c0 = jnp.full((paper.n_regions, paper.n_examples), 0.3)
    g = jax.grad(loss)(c0)
    assert isinstance(paper.transfer(x, coefficients=c0), jax.Array)
    assert isinstance(paper.transfer(x, coefficients=np.asarray(c0)), np.ndarray)
    e = jnp.zeros_like(c0).at[0, 1].set(1e-6)
    fd = (loss(c0 + e) - loss(c0 - e)) / 2e-6
    np.testing.assert_allclose(float(g[0, 1]), float(fd), rtol=1e-5)


@pytest.mark.slow  # two gradients through the whole pipeline, each compiled
def test_traced_model_fields_take_the_jax_path(paper, displacement, case):
    """A gradient with respect to a model field (``fine_train``) with NumPy inputs, through the model
    and through the default method object, equals central differences."""
    x = case.inputs

    def loss_model(fine):
        m = eqx.tree_at(lambda m: m.fine_train, paper, fine)
        return jnp.sum(m.transfer(x) ** 2)

    def loss_default(fine):
        m = eqx.tree_at(lambda m: m.fine_train, displacement, fine)
        return jnp.sum(m.transfer(jnp.asarray(x))[0] ** 2)

    for loss, fine in ((loss_model, paper.fine_train), (loss_default, displacement.fine_train)):
        g = jax.grad(loss)(fine)
        e = jnp.zeros_like(fine).at[1, 30, 2].set(1e-6)
        fd = (loss(fine + e) - loss(fine - e)) / 2e-6
        np.testing.assert_allclose(float(g[1, 30, 2]), float(fd), rtol=1e-5, atol=1e-9)


FRESH = textwrap.dedent("""
    import dataclasses, warnings
    import numpy as np, jax, jax.numpy as jnp
    assert not jax.config.jax_enable_x64
    import ctjax
    u = np.linspace(-1.0, 1.0, 6)
    x, y = np.meshgrid(u, u, indexing="xy")
    rest = np.stack([x, y, 0.3 * np.exp(-(x**2 + y**2))], -1).reshape(-1, 3)
    idx = np.arange(36).reshape(6, 6)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    still = rest[:, 1:2] > -0.6
    def field(k):
        return 0.05 * np.sin((k + 2) * rest[:, :1] + k) * still * np.array([1.0, 0.5 * k, 0.3])
    rough = np.stack([rest + field(k) for k in range(3)])
    fine = rest + 1.2 * (rough - rest)
    xin = (rest + 0.7 * field(0) + 0.4 * field(2))[None]
    settings = ctjax.GatedSettings(ctjax.MapSettings(0, 1.0, None), ctjax.MapSettings(2, 1.0, 0.3), 0.2)
    # float64 models (fitted at the NumPy boundary), then called with float32 JAX arrays
    paper = ctjax.CharacterTransfer.fit(rest, tris, rough, fine, method="paper", regions="single")
    dm = ctjax.DisplacementMethod.from_settings(rest, tris, rough, fine, settings)
    # a default model of given settings (the model is a pytree of its sources; fit would learn them)
    default = dataclasses.replace(paper, method="ctjax", map_settings=settings, adjacency=dm.adjacency)
    models = {"paper": paper, "ctjax": default}
    methods = {"PaperMethod": ctjax.PaperMethod.fit(rest, tris, rough, fine, regions="single", blend="log"),
               "DisplacementMethod": ctjax.DisplacementMethod.from_settings(rest, tris, rough, fine, settings)}
    for name, obj in list(models.items()) + list(methods.items()):
        is_model = name in models
        with jax.enable_x64(True):
            ref = np.asarray(obj.transfer(xin) if is_model else obj.transfer(jnp.asarray(xin))[0])
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            x32 = jnp.asarray(xin, jnp.float32)
            out = obj.transfer(x32) if is_model else obj.transfer(x32)[0]
        kinds = [type(m.message).__name__ for m in w]
        assert isinstance(out, jax.Array) and out.dtype == jnp.float32, (name, type(out), out.dtype)
        assert kinds == ["Float32SolveWarning"], (name, [str(m.message)[:160] for m in w])
        err = float(np.max(np.abs(np.asarray(out) - ref)))
        assert err < 1e-5, (name, err)
    m = models["paper"]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        g = jax.grad(lambda c: jnp.sum(m.transfer(xin, coefficients=c) ** 2))(jnp.full((1, 3), 0.3, jnp.float32))
    assert g.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g))), g
    assert [type(x.message).__name__ for x in w] == ["Float32SolveWarning"], [str(x.message)[:160] for x in w]
    print("ok")
""")


@pytest.mark.slow  # a fresh process
def test_x64_off_float32_jax_inputs_compute_in_float32_with_one_warning():
    """With x64 off (JAX's default) in a fresh process: float64 models and method objects called with
    float32 JAX arrays compute in float32, return JAX float32 within 1e-5 of float64, and warn exactly
    once (``Float32SolveWarning``; no truncation warning, no internal dtype error); a NumPy input with
    traced float32 coefficients differentiates."""
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    env["PYTHONPATH"] = str(Path(ctjax.__file__).parents[1])
    proc = subprocess.run([sys.executable, "-c", FRESH], env=env, capture_output=True, text=True, timeout=900,
                          check=False)
    assert proc.returncode == 0 and proc.stdout.strip().endswith("ok"), proc.stderr[-3000:]


def test_floors_below_the_model_use_the_method_interface_only():
    """``_scale``, ``_research`` and ``_methods`` never reach into a model's or method's private
    attributes (``model._x``): they are written against the method objects' public interface."""
    import ast

    pkg = Path(ctjax.__file__).parent
    files = [*sorted((pkg / "_scale").glob("*.py")), *sorted((pkg / "_research").glob("*.py")),
             *sorted((pkg / "_methods").glob("*.py"))]
    holders = {"model", "method", "m", "sub", "sharded_model", "paper", "premap", "obj"}
    found = []
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and isinstance(node.value, ast.Name) and node.value.id in holders):
                found.append(f"{path.name}:{node.lineno} {node.value.id}.{node.attr}")
    assert not found, found
