"""A repeated identical ``CharacterTransfer.fit`` + ``transfer`` compiles nothing the second time, so
that a long-running process (a notebook re-running its cells) does not grow: every XLA compilation maps memory
for its code and JAX keeps it for the life of the process (see ``_release_compiled_code`` in conftest)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from conftest import Toy

import ctjax

_COMPILES: list[str] = []
_COUNTING = [False]


def _on_event(event: str, secs: float, **kwargs) -> None:
    if _COUNTING[0] and "backend_compile" in event:
        _COMPILES.append(event)


jax.monitoring.register_event_duration_secs_listener(_on_event)  # counts only inside `_compiles`


def _compiles(fn) -> int:
    """How many XLA compilations ``fn()`` ran."""
    _COMPILES.clear()
    _COUNTING[0] = True
    try:
        fn()
    finally:
        _COUNTING[0] = False
    return len(_COMPILES)


@pytest.mark.slow  # the first fit + transfer compiles (about 9 CPU s)
def test_repeated_fit_and_transfer_compile_nothing_new():
    t = Toy(n=6, m=2, k=2, seed=3)

    def session():  # fresh NumPy arrays of the same values each time, as a re-run notebook cell makes
        model = ctjax.CharacterTransfer.fit(t.rest.copy(), t.tris.copy(), t.rough_train.copy(), t.fine_train.copy(),
                                            levels=1, method="paper")
        return model.transfer(t.inputs.copy(), return_info=True)

    assert _compiles(lambda: jax.jit(lambda x: x + 1.0)(np.ones(3))) == 1  # the listener sees compilations
    _compiles(session)  # the first time compiles (unless an earlier test compiled these shapes)
    out, info = session()
    assert _compiles(session) == 0
    assert _compiles(session) == 0
    again, _ = session()
    np.testing.assert_array_equal(again, out)
    assert info.coefficients.shape == (2, 2, 2)
