"""The factorised direct solve: a sparse LDLᵀ (qdldl) on the host, called back from JAX inside
``lax.custom_linear_solve``; one symbolic analysis per mesh, one numeric factorisation per anchor pattern,
kept for the next solve with that pattern (the adjoint solve of a gradient, the next step of a loop)."""

from __future__ import annotations

import contextlib
import functools
import hashlib
import logging
import threading
from collections import OrderedDict

import jax
import jax.numpy as jnp
import numpy as np
import qdldl
import scipy.sparse as sp
from jaxtyping import Array, Float

from .._base.errors import SolverError
from .system import PoissonSystem, SolveInfo, _relative_residual

try:  # jax >= 0.7 (experimental); without it the CPU path uses pure_callback like the others
    from jax.experimental.buffer_callback import buffer_callback as _buffer_callback
except ImportError:  # pragma: no cover
    _buffer_callback = None


class _LDL:
    """A sparse ``LDLᵀ`` factorisation of a symmetric positive definite matrix given by its upper
    triangle (qdldl: AMD ordering once, then a numeric factorisation that :meth:`refactor` redoes in
    place for new values on the same structure). No pivoting is needed; a pivot below ``1000 ε`` of
    the largest marks the matrix singular (a connected component without an anchor), which would
    otherwise come back as a solution of size 1e16 and no error. Faster than SuperLU's ``splu`` with
    the same residuals (docs/notes.md).
    """

    def __init__(self, u: sp.csc_matrix):
        try:
            self.solver = qdldl.Solver(u, upper=True)
        except RuntimeError as e:  # an exactly zero pivot
            raise _Singular() from e
        self._check()

    def refactor(self, u: sp.csc_matrix) -> "_LDL":
        try:
            self.solver.update(u, upper=True)
        except RuntimeError as e:
            raise _Singular() from e
        self._check()
        return self

    def _check(self):
        lower, d, _ = self.solver.factors()
        self.nbytes = 12 * lower.nnz + 64 * len(d)  # the factor's values and indices, and its work arrays
        d = np.abs(d)
        if not np.all(np.isfinite(d)) or d.min() <= 1000 * np.finfo(np.float64).eps * d.max():
            raise _Singular()

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``b`` ``(V, C)``: qdldl solves one column at a time."""
        return np.stack([self.solver.solve(np.ascontiguousarray(b[:, j])) for j in range(b.shape[1])], axis=1)


class _Singular(Exception):
    pass


def _factorise(u: sp.csc_matrix, reuse: _LDL | None = None) -> _LDL:
    """Factorise ``u`` (the upper triangle), in place in ``reuse`` when given (same structure)."""
    return _LDL(u) if reuse is None else reuse.refactor(u)


#: Memory for the per-pattern factorisations kept per matrix (bytes; estimated from each factor's
#: non-zeros). The ICT head's factors take ~11 MB each (26,719 vertices), a 6.7K-vertex face's ~3 MB.
POOL_BYTES = 768 * 2**20
_SEEN_SIZE = 4096  # anchor patterns remembered per matrix (as 16-byte digests)


class _HostFactors:
    """The factorisations one matrix ``L`` needs: a gauge-fixed ``L + e_0 e_0ᵀ`` for single-anchor
    inputs, and one ``L + diag(a)`` per multi-anchor pattern ``a``, all on one structure (only the
    diagonal differs).

    A pattern seen for the first time is factorised in a workspace, refactorised in place for the next
    new pattern (one numeric refactorisation; nothing kept). A pattern that a forward solve meets again
    in a later call (the next step of a loop over the same inputs, the same batch again) gets a factor
    of its own, kept (up to :data:`POOL_BYTES`): from then on its solves, forward and adjoint, cost no
    factorisation. A new factor costs ~2.5 refactorisations (qdldl orders and analyses anew), so it is
    made only for a pattern that recurs: a batch solved once, and a single gradient (its forward and
    its adjoint solve), use the workspace alone. When the pool is full a kept pattern takes the slot of the least
    recently used one, unless the current call used that one too (then the most recent one's): a
    batch with more patterns than fit keeps all but one for the next call instead of thrashing.
    Access is serialised by a lock (``shard_map`` may call back from several device threads at once)."""

    def __init__(self, upper: sp.csc_matrix):
        self.upper = upper  # upper triangle of L, every diagonal entry stored (explicit zeros kept)
        self.diag_pos = upper.indptr[1:] - 1  # sorted columns: the diagonal is each column's last entry
        self._gauge = None
        self._work = None  # the workspace of patterns not kept
        self._pool: OrderedDict[bytes, list] = OrderedDict()  # digest -> [factor, call id], least recent first
        self._seen: OrderedDict[bytes, int] = OrderedDict()  # digest -> the last forward call that met it
        self._call = 0
        self.lock = threading.Lock()

    def with_diagonal(self, a: np.ndarray) -> sp.csc_matrix:
        data = self.upper.data.copy()
        data[self.diag_pos] += a
        return sp.csc_matrix((data, self.upper.indices, self.upper.indptr), shape=self.upper.shape)

    def new_call(self) -> None:
        """Mark the start of one host solve (the pool's rules tell calls apart)."""
        self._call += 1

    @property
    def gauge(self) -> _LDL:
        """``L + e_0 e_0ᵀ`` factorised on first use (only single-anchor inputs need it). Singular when
        the mesh has several connected components: one anchor cannot hold them all."""
        if self._gauge is None:
            e0 = np.zeros(self.upper.shape[0])
            e0[0] = 1.0
            try:
                self._gauge = _factorise(self.with_diagonal(e0))
            except _Singular as e:
                raise SolverError("direct solve: a single anchor cannot hold this mesh (is it made of several "
                                  "connected components? anchor a vertex in each)") from e
        return self._gauge

    def _capacity(self, nbytes: int) -> int:
        return max(1, POOL_BYTES // max(nbytes, 1))

    def for_pattern(self, a: np.ndarray, adjoint: bool = False) -> _LDL:
        """``L + diag(a)`` factorised (valid until the next call): the kept factor of this pattern, a
        new kept one when a forward solve meets it again, else the workspace refactorised in place.
        ``adjoint``: the call is a gradient's adjoint solve (it never makes a factor to keep)."""
        key = hashlib.blake2b(a.tobytes(), digest_size=16).digest()
        hit = self._pool.get(key)
        if hit is not None:
            self._pool.move_to_end(key)
            hit[1] = self._call
            return hit[0]
        seen = self._seen.get(key)
        if not adjoint:
            self._seen[key] = self._call
            self._seen.move_to_end(key)
            if len(self._seen) > _SEEN_SIZE:
                self._seen.popitem(last=False)
        keep = not adjoint and seen is not None and seen != self._call
        if keep:
            reuse = None
            if self._pool:
                first = next(iter(self._pool.values()))[0]
                if len(self._pool) >= self._capacity(first.nbytes):
                    lru_key = next(iter(self._pool))
                    victim = lru_key if self._pool[lru_key][1] != self._call else next(reversed(self._pool))
                    reuse = self._pool.pop(victim)[0]
        else:
            reuse, self._work = self._work, None
        try:
            ldl = _factorise(self.with_diagonal(a), reuse)
        except _Singular as e:
            raise SolverError("direct solve: the anchored system is singular (a connected component of the "
                              "mesh without an anchor?)") from e
        if keep:
            self._pool[key] = [ldl, self._call]
        else:
            self._work = ldl
        return ldl


_FACTOR_CACHE: OrderedDict[bytes, _HostFactors] = OrderedDict()
_FACTOR_CACHE_SIZE = 8
_CACHE_LOCK = threading.Lock()


def _host_factors(diag: np.ndarray, offdiag: np.ndarray, nbr: np.ndarray) -> _HostFactors:
    h = hashlib.blake2b(digest_size=16)
    for arr in (diag, offdiag, nbr):
        h.update(np.ascontiguousarray(arr).tobytes())
    key = h.digest()
    with _CACHE_LOCK:
        f = _FACTOR_CACHE.get(key)
        if f is None:
            n_v, d = offdiag.shape
            rows = np.repeat(np.arange(n_v), d)
            cols = nbr.reshape(-1)
            keep = cols > rows  # the upper triangle (padding slots point at the vertex itself: dropped)
            off = sp.coo_matrix((offdiag.reshape(-1)[keep], (rows[keep], cols[keep])), shape=(n_v, n_v))
            # the diagonal through a sparse sum with ones, minus one: every diagonal entry stays stored,
            # so that every anchor pattern gives the same structure
            upper = (off.tocsc() + sp.diags(diag + 1.0)).tocsc()
            upper.sort_indices()
            pos = upper.indptr[1:] - 1
            assert np.array_equal(upper.indices[pos], np.arange(n_v))
            upper.data[pos] -= 1.0
            f = _HostFactors(upper)
            _FACTOR_CACHE[key] = f
            if len(_FACTOR_CACHE) > _FACTOR_CACHE_SIZE:
                _FACTOR_CACHE.popitem(last=False)
        else:
            _FACTOR_CACHE.move_to_end(key)
    return f


_HOST_ERROR: list[SolverError] = []  # the last error raised inside the callback (any thread)


class _DropSolverErrorLogs(logging.Filter):
    """JAX logs every exception raised in a ``pure_callback`` with its traceback before re-raising it;
    a :class:`SolverError` is re-raised cleanly by :func:`surfaces_host_errors`, so drop that log."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.exc_info and isinstance(record.exc_info[1], SolverError))


_LOG_FILTER = _DropSolverErrorLogs()
_LOG_USERS = [0]  # calls of surfaces_host_errors in progress (any thread): the filter is on while > 0
_LOG_LOCK = threading.Lock()


@contextlib.contextmanager
def _quiet_solver_error_logs():
    """The log filter on the ``jax._src.callback`` logger for the duration of the block only."""
    logger = logging.getLogger("jax._src.callback")
    with _LOG_LOCK:
        _LOG_USERS[0] += 1
        logger.addFilter(_LOG_FILTER)
    try:
        yield
    finally:
        with _LOG_LOCK:
            _LOG_USERS[0] -= 1
            if _LOG_USERS[0] == 0:
                logger.removeFilter(_LOG_FILTER)


def surfaces_host_errors(fn):
    """Decorator for public functions that may run the direct solve: JAX wraps an exception raised
    inside a host callback in a ``JaxRuntimeError`` carrying the whole callback traceback; re-raise
    the :class:`SolverError` itself instead (one line naming the problem), and keep JAX from logging
    its traceback during the call."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        _HOST_ERROR.clear()
        try:
            with _quiet_solver_error_logs():
                return fn(*args, **kwargs)
        except jax.errors.JaxRuntimeError:
            if not _HOST_ERROR:
                raise
            err = _HOST_ERROR.pop()
            _HOST_ERROR.clear()
            raise err from None

    return wrapper


def _host_solve(diag, offdiag, nbr, anchor_w, rhs, adjoint=False):
    """``rhs``: (K, V, 3), ``anchor_w``: (K, V). NumPy in, NumPy out (float64 inside). ``adjoint``: a
    gradient's adjoint solve (see :class:`_HostFactors`)."""
    try:
        return _host_solve_np(diag, offdiag, nbr, anchor_w, rhs, adjoint)
    except SolverError as e:
        _HOST_ERROR.append(e)
        raise


def _host_solve_into(ctx, out, diag, offdiag, nbr, anchor_w, rhs, adjoint=False):
    """:func:`_host_solve` as a ``buffer_callback`` on CPU: XLA's buffers are read and written in place.

    Why not ``pure_callback`` there: it first ``device_put``s its arguments onto CPU device 0 and
    waits for that copy from inside the callback, which runs on an XLA intra-op pool thread; with
    several CPU devices solving at once (``shard_map``) every pool thread can sit in such a wait for
    a copy that needs a pool thread, and the program hangs (the trace: docs/notes.md)."""
    del ctx
    d, o, n, a, b = (np.asarray(x) for x in (diag, offdiag, nbr, anchor_w, rhs))
    np.asarray(out)[...] = _host_solve(d, o, n, a, b, adjoint=adjoint)


def _host_solve_np(diag, offdiag, nbr, anchor_w, rhs, adjoint=False):
    diag, offdiag, anchor_w = (np.asarray(a, np.float64) for a in (diag, offdiag, anchor_w))
    dtype = rhs.dtype
    rhs = np.asarray(rhs, np.float64)
    f = _host_factors(diag, offdiag, np.asarray(nbr))
    with f.lock:
        f.new_call()
    out = np.empty_like(rhs)
    n_anchor = (anchor_w != 0).sum(1)
    single = np.flatnonzero(n_anchor == 1)
    if single.size:
        # Single anchor a with weight w: x = x_free + c, L x_free = b - s e_a with s = 1ᵀb, c = s/w - x_free[a].
        b = rhs[single]
        s = b.sum(1)  # (k, 3)
        a_idx = np.argmax(anchor_w[single] != 0, axis=1)
        w = anchor_w[single, a_idx]
        b_free = b.copy()
        b_free[np.arange(len(single)), a_idx] -= s
        with f.lock:  # a qdldl Solver is not documented as thread-safe: one caller at a time
            y = f.gauge.solve(b_free.transpose(1, 0, 2).reshape(b.shape[1], -1))
        y = y.reshape(b.shape[1], len(single), 3)
        y = y.transpose(1, 0, 2)
        c = s / w[:, None] - y[np.arange(len(single)), a_idx]
        out[single] = y + c[:, None, :]
    multi = np.flatnonzero(n_anchor != 1)
    if multi.size:
        groups: dict[bytes, list[int]] = {}
        for k in multi:
            groups.setdefault(anchor_w[k].tobytes(), []).append(int(k))
        for ks in groups.values():
            b = rhs[ks].transpose(1, 0, 2).reshape(rhs.shape[1], -1)
            with f.lock:
                x = f.for_pattern(anchor_w[ks[0]], adjoint).solve(b)
            out[ks] = x.reshape(rhs.shape[1], len(ks), 3).transpose(1, 0, 2)
    return out.astype(dtype)


def solve_direct(system: PoissonSystem, anchor_w: Float[Array, "K V"],
                 rhs: Float[Array, "K V 3"]) -> tuple[Float[Array, "K V 3"], SolveInfo]:
    """Factorised sparse solve on the host; gradients by ``lax.custom_linear_solve`` (one more solve)."""
    nbr = system.topology.neighbours

    def matvec(x):
        return jax.vmap(system.matvec)(anchor_w, x)

    def solver(adjoint):
        def solve(_, b):
            shape = jax.ShapeDtypeStruct(b.shape, b.dtype)
            args = (system.diag, system.offdiag, nbr, anchor_w, b)

            def on_accelerator(*a):  # the arguments come to the host through pure_callback's device_put
                return jax.pure_callback(functools.partial(_host_solve, adjoint=adjoint), shape, *a,
                                         vmap_method="sequential")

            if _buffer_callback is None:
                return on_accelerator(*args)

            def on_cpu(*a):  # the buffers are host memory already: read and written in place
                return _buffer_callback(functools.partial(_host_solve_into, adjoint=adjoint), shape,
                                        vmap_method="sequential")(*a)

            return jax.lax.platform_dependent(*args, cpu=on_cpu, default=on_accelerator)

        return solve

    # the matrix is symmetric: the adjoint solve is the same solve, flagged so that it keeps no factor
    x = jax.lax.custom_linear_solve(matvec, rhs, solver(False), transpose_solve=solver(True), symmetric=True)
    k = rhs.shape[0]
    info = SolveInfo(result=jnp.zeros((k, 3), jnp.int32), steps=jnp.zeros((k, 3), jnp.int32),
                     residual=_relative_residual(system, anchor_w, rhs, x))
    return x, info
