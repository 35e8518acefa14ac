"""Precision is scoped: ``import ctjax`` and its calls leave the process as they found it; the NumPy
functions compute in float64 (float32 inside ``ctjax.precision("float32")``); a pure function traced
in float32 says so."""

from __future__ import annotations

import logging
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import FAST_COMPILE, Toy

import ctjax

FRESH = textwrap.dedent("""
    import os, sys, logging
    import jax
    before = (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"))
    import ctjax
    assert (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS")) == before, "import changed the process"
    assert "matplotlib" not in sys.modules, "import ctjax imported matplotlib"
    import numpy as np
    u = np.linspace(-1.0, 1.0, 5)  # conftest.grid_mesh(5) (conftest itself turns x64 on)
    x, y = np.meshgrid(u, u, indexing="xy")
    rest = np.stack([x, y, 0.3 * np.exp(-(x**2 + y**2))], -1).reshape(-1, 3)
    idx = np.arange(25).reshape(5, 5)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    poses = rest + 0.05 * np.sin(3 * rest[:, :1]) * (rest[:, 1:2] > -0.6)
    out = ctjax.deformation_transfer(rest, poses[None], rest * 1.1, tris)
    assert (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS")) == before, "a call changed the process"
    assert out.dtype == np.float64, out.dtype
    assert not logging.getLogger("jax._src.callback").filters
    with ctjax.precision("float32"):
        assert ctjax.default_dtype() == np.float32
        out32 = ctjax.deformation_transfer(rest, poses[None], rest * 1.1, tris)
    assert out32.dtype == np.float32, out32.dtype
    assert ctjax.default_dtype() == np.float64
    assert (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS")) == before
    print("ok", float(np.max(np.abs(out32 - out))))
""")


@pytest.mark.slow  # a fresh process each
@pytest.mark.parametrize("xla_flags", [None, " ".join(("--xla_cpu_multi_thread_eigen=true", *FAST_COMPILE))])
def test_import_and_calls_leave_the_process_alone(xla_flags):
    """In a fresh process with x64 off (JAX's default): config and XLA_FLAGS unchanged by ``import
    ctjax`` and by a call; results float64, float32 inside ``ctjax.precision("float32")``."""
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("XLA_FLAGS", "JAX_ENABLE_X64")}
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    proc = subprocess.run([sys.executable, "-c", FRESH], env=env, capture_output=True,
                          text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    words = proc.stdout.split()
    assert words[0] == "ok"
    assert 0 < float(words[1]) < 1e-4  # float32 really ran (measured 1e-7..1e-6 off float64 on this patch)


def test_precision_context_is_scoped_and_checked():
    assert ctjax.default_dtype() == np.float64
    with ctjax.precision(np.float32):
        assert ctjax.default_dtype() == np.float32
        with ctjax.precision("float64"):
            assert ctjax.default_dtype() == np.float64
        assert ctjax.default_dtype() == np.float32
    assert ctjax.default_dtype() == np.float64
    with pytest.raises(ctjax.InputError, match="float32"), ctjax.precision("float16"):
        pass


def _pure_call(t: Toy, dtype):
    args = [jnp.asarray(a, dtype) for a in (t.rest, t.rough_train, t.fine_train, t.inputs)]
    out, _ = ctjax.character_transfer(args[0], t.tris, args[1], args[2], args[3], np.zeros(len(t.tris), int))
    return out


@pytest.mark.slow
def test_pure_function_follows_the_dtype_and_warns_in_float32():  # three traces (a warning is a trace's)
    t = Toy(n=6, m=2, k=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out64 = _pure_call(t, jnp.float64)
    assert out64.dtype == jnp.float64
    with jax.enable_x64(False):
        with pytest.warns(ctjax.Float32SolveWarning, match="float32.*ctjax.precision"):
            out32 = _pure_call(Toy(n=7, m=2, k=2), jnp.float32)  # another shape: traced afresh
        assert out32.dtype == jnp.float32
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with ctjax.precision("float32"):  # asked for: no warning
                _pure_call(Toy(n=8, m=2, k=2), jnp.float32)


@pytest.mark.slow
def test_numpy_call_is_float64_even_with_x64_off():
    t = Toy(n=6, m=2, k=2)
    with jax.enable_x64(False):
        m = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions="single", method="paper")
        out = m.transfer(t.inputs)
        assert not jax.config.jax_enable_x64
    assert out.dtype == np.float64 and m.rest.dtype == jnp.float64


def test_log_filter_only_during_a_call(toy):
    logger = logging.getLogger("jax._src.callback")
    assert not logger.filters
    ctjax.deformation_transfer(toy.rest, toy.inputs[:1], toy.rest, toy.tris, solver="direct")
    assert not logger.filters
