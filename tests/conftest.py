"""Shared fixtures: small meshes the tests generate, and the ICT data in ../shared when present."""

from __future__ import annotations

import gc
import os
import resource
import time
from datetime import timedelta
from pathlib import Path

# Compiling dominates the suite's time (hundreds of small programs, each run once or twice on small
# meshes). XLA's cheapest CPU optimisation level compiles them about 30 % faster (measured: the
# gradient tests, 21 vs 31 CPU s for a fixture and its first test), and XLA's classic CPU kernel
# emitters instead of its MLIR fusion emitters halve what is left (measured: test_model_transforms,
# test_pipeline and test_grad, 472 -> 247 CPU s; one Character Transfer program 10.0 -> 4.7 CPU s).
# Neither is for users: at the ICT head's size the classic emitters' code ran a warm DT of 53 about
# 25 % slower (3.4-3.7 vs 2.6-3.0 CPU s) and saved nothing cold. Set before JAX starts, for this
# process and the subprocesses it starts; each comparison is made under one setting. The full-size
# fresh process of test_reference.py and the fresh processes of test_precision.py run with no XLA
# flags: what a user gets.
FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true",
                 "--xla_cpu_use_fusion_emitters=false")
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *FAST_COMPILE]).strip()

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# The suite tests in float64 throughout, pure JAX functions included (as optimistix's suite does);
# ctjax itself changes nothing at import (tests/test_precision.py checks that in a fresh process).
jax.config.update("jax_enable_x64", True)
# Strict rank and dtype promotion, as optimistix's suite has: an implicit broadcast of a (V, 3) array
# against a (K, V, 3) one, or an int array meeting a float one, is an error in the suite, so that the
# library states every broadcast and every cast it relies on.
jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_numpy_dtype_promotion", "strict")

# CI must give the same verdict on the same commit: property tests draw a fixed sequence of examples by
# default. `HYPOTHESIS_PROFILE=explore pytest ...` searches fresh random examples (and more of them).
# Bounded: at most 60 examples per test unless a test asks for its own number, and 10 s per example (a
# hang fails; the boundary tests in test_boundary.py reuse compiled code, so an example takes well under that).
settings.register_profile("ci", derandomize=True, database=None, max_examples=60, deadline=timedelta(seconds=10))
settings.register_profile("explore", max_examples=500, deadline=timedelta(seconds=10))
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# Every jit compilation maps memory for its code, and JAX keeps the executables in its caches for the
# life of the process. A worker that runs a few hundred tests of many shapes reaches Linux's
# vm.max_map_count (65,530): the next compilation's mmap fails and XLA segfaults inside
# backend_compile (seen in CI and here: a worker at 38,700 maps and 5.5 GB after 15 min). So a worker
# drops JAX's caches after a test module once it holds many maps; a repeated identical ctjax call
# maps nothing new (checked: 2,185 maps after each of 4 fit+transfer of the demo).
_MAPS_LIMIT = 20_000


def _mapped_regions() -> int:
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:  # not Linux: always release
        return _MAPS_LIMIT + 1


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    yield
    if _mapped_regions() > _MAPS_LIMIT:
        jax.clear_caches()
        gc.collect()


def _cpu_seconds() -> float:
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With ``CTJAX_TEST_TIMES=file``, append each test's wall and CPU seconds (this process and the
    subprocesses it waited for, setup and teardown included) as ``nodeid<TAB>wall<TAB>cpu``. CPU
    seconds measure a test's cost on a shared machine, where wall times measure the other jobs too."""
    path = os.environ.get("CTJAX_TEST_TIMES")
    wall, cpu = time.perf_counter(), _cpu_seconds()
    yield
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(f"{item.nodeid}\t{time.perf_counter() - wall:.2f}\t{_cpu_seconds() - cpu:.2f}\n")


SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SCENARIO = SHARED / "data" / "scenarios" / "ict_style_v1.npz"
ICT_NARROW = SHARED / "data" / "ict_facekit" / "ict_narrow_face.npz"


def grid_mesh(n: int = 12, bump: float = 0.3):
    """A bumpy open square patch: ``n*n`` vertices, ``2 (n-1)²`` counter-clockwise triangles (+z out)."""
    u = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(u, u, indexing="xy")
    z = bump * np.exp(-(x**2 + y**2))
    rest = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return rest, tris.astype(np.int32)


def smooth_field(rest: np.ndarray, rng: np.random.Generator, amp: float = 0.1) -> np.ndarray:
    """A random smooth displacement field, ``(V, 3)``: quadratic polynomials of (x, y) per coordinate,
    faded to exactly zero on the bottom strip ``y < -0.8`` (like a blendshape, part of the face stays
    still, so default anchors exist and hold)."""
    x, y = rest[:, 0], rest[:, 1]
    basis = np.stack([np.ones_like(x), x, y, x * y, x**2, y**2], -1)
    window = np.clip((y + 0.8) / 0.6, 0.0, 1.0) ** 2
    return amp * window[:, None] * (basis @ rng.normal(size=(6, 3)))


def turning_map(rest: np.ndarray, degrees: float, scale: float = 1.2) -> np.ndarray:
    """``(V, 3, 3)``: per vertex a turn about z by ``degrees · tanh(2x)`` times ``scale`` (a character
    whose motion turns more the further it is from the middle, the default method's test style)."""
    ang = np.deg2rad(degrees) * np.tanh(2 * rest[:, 0])
    c, s = np.cos(ang), np.sin(ang)
    z, o = np.zeros_like(c), np.ones_like(c)
    return scale * np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def mutated_lines(data, lines: list[str], max_edits: int) -> list[str]:
    """A fuzzed copy of a text file's ``lines`` for the readers' fuzz tests: 1 to ``max_edits`` lines
    dropped, repeated, cut short or swapped, drawn from hypothesis' ``st.data()`` object ``data``."""
    lines = list(lines)
    for _ in range(data.draw(st.integers(1, max_edits))):
        at = data.draw(st.integers(0, len(lines) - 1))
        kind = data.draw(st.sampled_from(["drop", "repeat", "cut", "swap"]))
        if kind == "drop":
            del lines[at]
        elif kind == "repeat":
            lines.insert(at, lines[at])
        elif kind == "cut":
            lines[at] = lines[at][: data.draw(st.integers(0, len(lines[at])))]
        else:
            other = data.draw(st.integers(0, len(lines) - 1))
            lines[at], lines[other] = lines[other], lines[at]
        if not lines:
            break
    return lines


def rig_or_one_line_error(path: Path, lines: list[str]):
    """Write ``lines`` to ``path`` and read it as a rig: the rig, or ``None`` after checking that the
    reader's ``RigError`` is one line that starts with the file's name (the fuzz tests' contract)."""
    from ctjax._rigs.io import load_rig
    from ctjax._rigs.rig import RigError

    path.write_text("\n".join(lines))
    try:
        return load_rig(path)
    except RigError as e:
        assert str(e).startswith(f"{path}: ") and "\n" not in str(e), str(e)
        return None


class Toy:
    """A small synthetic character: rest, triangles, M training pairs, K inputs (rough) and their
    'truth' (the same style applied), all float64."""

    def __init__(self, n=12, m=3, k=4, seed=0):
        rng = np.random.default_rng(seed)
        self.rest, self.tris = grid_mesh(n)
        v = len(self.rest)
        self.rough_disp = np.stack([smooth_field(self.rest, rng) for _ in range(m)])
        # the character's style: each example's fine shape exaggerates z and twists a little
        self.style = np.stack([smooth_field(self.rest, rng, 0.03) for _ in range(m)])
        self.rough_train = self.rest + self.rough_disp
        self.fine_train = self.rough_train + self.style
        w = rng.uniform(0.1, 0.9, size=(k, m))
        self.inputs = self.rest + np.einsum("km,mvc->kvc", w, self.rough_disp)
        assert self.inputs.shape == (k, v, 3)


@pytest.fixture(scope="session")
def toy():
    return Toy()


@pytest.fixture(scope="session")
def scenario():
    if not SCENARIO.exists():
        pytest.skip(f"scenario data not found at {SCENARIO}")
    return dict(np.load(SCENARIO))
