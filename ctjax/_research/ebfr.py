"""Example-Based Facial Rigging (Li, Weise & Pauly, SIGGRAPH 2010): the method users compare against.

Given a generic template rig (neutral ``A0`` and shapes ``A0 + A_i``, i = 1..n), a target's neutral
``B0`` and m example poses ``S_j`` of the target (with initial weights ``α*_j``), find the target's
blendshapes ``B_i`` and the examples' weights ``α_ij``. All meshes share one triangle list.

Local frames (METHOD.md §1): ``M = [v2 − v1, v3 − v1, n / sqrt(|n|)]``, ``n = (v2 − v1) × (v3 − v1)``,
i.e. Sumner's fourth vertex, the same frames the core's vertex solve uses. Every column is a length
(the normal scaled by ``|n|^(-1/2)``), so all frames scale by λ when the mesh does. (The public port
uses the raw cross product, a length², which makes its result depend on the mesh's scale.) The frame
is not linear in the vertices (its third column); the edges are.

Alternation, annealing β down over the iterations:

1. **Blendshapes** (weights fixed), per triangle, in gradient space::

       Σ_j ‖ (M_Sj − M_B0) − Σ_i α_ij X_i ‖²  +  β Σ_i w_i ‖ X_i − (M*_Ai − M_B0) ‖²,   X_i = M_Bi − M_B0

   with the template's shapes transferred onto the target, ``M*_Ai = M_(A0+Ai) M_A0⁻¹ M_B0`` (the
   template's deformation gradient applied to the target's frame: Deformation Transfer in gradient
   space), and ``w_i = ((1 + ‖M_Ai‖) / (κ + ‖M_Ai‖))^θ``, κ = 0.1, θ = 2: triangles the template
   blendshape does not move are held to the prior (w = 100) and moving ones are free to fit the
   examples (w → 1). **‖M_Ai‖** here is ``‖M_(A0+Ai) M_A0⁻¹ − I‖_F``, the template blendshape's
   *deformation-gradient* deviation per triangle: dimensionless, so κ has the same meaning on every
   mesh, at every scale and resolution (the port uses the frame difference in the mesh's units).
   Per triangle the normal matrix is ``αᵀα + β diag(w_t)`` (n×n): a diagonal plus a rank-m term, so
   it is solved exactly by the Woodbury identity with one m×m system per triangle, all triangles at
   once (no loop, no n×n factorisation; m ≪ n).
2. **Weights** (blendshapes fixed), per example, the bounded least squares with the paper's γ term::

       ‖ S_j − B0 − Σ_i α_ij (B_i − B0) ‖² / ‖ S_j − B0 ‖²  +  γ ‖ α_j − α*_j ‖²,   0 ≤ α ≤ 1

   solved exactly (SciPy BVLS on the n×n Cholesky factor), on the host, in vertex space. The data
   term is divided by the example's own squared displacement, so γ is dimensionless (the paper's
   and the port's γ are in the mesh's squared units).
3. **Vertices** of each blendshape from its gradients ``T_i = (M_B0 + X_i) M_B0⁻¹``: the core's
   anchored Poisson solve (METHOD.md §6), anchors = the template blendshape's static vertices
   (``static_anchors`` of ``A_i``, held at ``B0``; orphan vertices too), like DT.

**Scale invariance.** Everything is computed on ``B0 / h`` (``h``: the RMS edge length of ``B0``;
the template is divided by its own RMS edge length), then multiplied back by ``h``. The blendshape
step is homogeneous anyway (frames and prior in the same units, ``w`` dimensionless), the weight
step is relative, and the vertex solve's anchor weight (default 1) is then relative to edge length
1: scaling every input by λ scales the output by λ and leaves the weights unchanged.

**Constants and schedule.** κ = 0.1 and θ = 2 are the paper's. The paper's text is not in this
project's library; from the paper as we recall it and the public port's notebook: β is annealed
down over a few iterations and γ with it. Here (both dimensionless in our normalisation, see above):
``iterations = 5``, β geometric from 0.5 to 0.1 (so a moving triangle's prior weighs 0.1-0.5 against
one example, a static one's 10-50), γ geometric from 1.0 to 0.1 (a 0.1 change of one weight costs as
much as 1 % to 0.1 % of the example's squared displacement). Iteration k runs step 1 and 3 with
β_k and then step 2 with γ_k, except the last, which ends on steps 1 and 3 with β_K and the final
weights, so that the returned blendshapes are exactly ``ebfr_blendshapes`` at the returned weights.
With ``known_weights`` the weights never change and step 1 does not depend on the previous
blendshapes, so only the final β matters: one step at β_K.

The final β matters most (less prior, closer to the examples); the default stays at the schedule
above, not tuned on the benchmark (accuracy and timings on ``ict_style_v1``: docs/notes.md).

**Differentiation.** :func:`ebfr_blendshapes` (pure JAX: jit, grad) is steps 1 and 3 for given
weights; it is differentiable in the template, the target's neutral, the examples and the weights
(the vertex solve by one more solve with the same operator; the anchor sets are discrete). The
fitted rig differentiated "w.r.t. the examples" is this function at the converged weights, *held
fixed* (the weights' own dependence on the examples, through step 2's active set, is not
differentiated).
"""

from __future__ import annotations

import functools
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
from jaxtyping import Array, Float, Int
from scipy.optimize import lsq_linear

from .._base import validate as check
from .._base.errors import InputError
from .._base.precision import default_dtype, numpy_boundary
from .._geometry.gradients import frames
from .._linalg.dense import lu_factor, lu_solve
from .._linalg.mat3 import inv3
from .._solve.direct import surfaces_host_errors
from .._solve.solve import check_solve, resolve_solver, solve
from .._solve.system import PoissonSystem, SolveInfo, static_anchors
from .._solve.topology import Topology

KAPPA = 0.1
THETA = 2.0
ITERATIONS = 5
BETA = (0.5, 0.1)
GAMMA = (1.0, 0.1)

# ---------------------------------------------------------------- gradient-space terms (JAX)


def rms_edge(verts: Float[Array, "V 3"], tris: Int[Array, "T 3"]) -> Float[Array, ""]:
    """Root-mean-square edge length (each triangle's three edges; shared edges count twice)."""
    v = verts[tris]
    e = v - jnp.roll(v, 1, axis=1)
    return jnp.sqrt(jnp.mean(jnp.sum(e * e, axis=-1)))


def _safe_norm(x: Float[Array, "*B 3 3"]) -> Float[Array, "*B"]:
    """Frobenius norm with a finite gradient at 0 (static triangles are exactly 0, the common case)."""
    ss = jnp.sum(x * x, axis=(-2, -1))
    ok = ss > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, ss, 1.0)), 0.0)


def prior_terms(template_rest: Float[Array, "V 3"], template_shapes: Float[Array, "n V 3"], m_b0: Float[Array, "T 3 3"],
                tris: Int[Array, "T 3"], kappa, theta) -> tuple[Float[Array, "n T 3 3"], Float[Array, "n T"]]:
    """The prior ``P_i = M*_Ai − M_B0 = (M_(A0+Ai) M_A0⁻¹ − I) M_B0`` and its weights ``w_i`` ``(n, T)``."""
    a0_inv = jax.vmap(inv3)(frames(template_rest, tris))
    dev = frames(template_shapes, tris) @ a0_inv - jnp.eye(3, dtype=m_b0.dtype)[None, None]  # (n, T, 3, 3)
    x = _safe_norm(dev)
    w = ((1.0 + x) / (kappa + x)) ** theta
    return dev @ m_b0, w


def blendshape_step(d: Float[Array, "m T 3 3"], p: Float[Array, "n T 3 3"], w: Float[Array, "n T"],
                    alpha: Float[Array, "m n"], beta) -> Float[Array, "n T 3 3"]:
    """Step 1 for every triangle at once: ``X_t = (αᵀα + β W_t)⁻¹ (αᵀ D_t + β W_t P_t)``.

    ``d``: the examples' frame offsets ``M_Sj − M_B0``; ``p``: the prior offsets; ``w``: prior
    weights (> 0); ``alpha``: ``(m, n)``. By Woodbury with ``Λ = β W_t`` (diagonal, positive)::

        (Λ + αᵀα)⁻¹ = Λ⁻¹ − Λ⁻¹ αᵀ (I_m + α Λ⁻¹ αᵀ)⁻¹ α Λ⁻¹

    so each triangle costs one m×m solve (``I_m + α Λ⁻¹ αᵀ`` is SPD with eigenvalues ≥ 1)."""
    m = alpha.shape[0]
    lam = beta * w  # (n, T)
    rhs = jnp.einsum("mn,mtij->ntij", alpha, d) + lam[..., None, None] * p
    y = rhs / lam[..., None, None]  # Λ⁻¹ r
    k = jnp.einsum("mn,nt,kn->tmk", alpha, 1.0 / lam, alpha) + jnp.eye(m, dtype=d.dtype)[None]  # (T, m, m)
    z = jnp.einsum("mn,ntij->tmij", alpha, y).reshape(k.shape[0], m, 9)
    s = jax.vmap(_solve_columns)(k, z)
    corr = jnp.einsum("mn,tmi->nti", alpha, s).reshape(y.shape) / lam[..., None, None]
    return y - corr


def _solve_columns(k: Float[Array, "m m"], z: Float[Array, "m C"]) -> Float[Array, "m C"]:
    """``k⁻¹ z`` for one small matrix, in XLA operations (``ctjax._linalg.dense``): a batched LAPACK
    call under ``vmap`` can deadlock XLA's CPU thread pool."""
    lu, perm = lu_factor(k)
    return jax.vmap(lambda col: lu_solve(lu, perm, col), in_axes=1, out_axes=1)(z)


class EBFRInfo(eqx.Module):
    """What :func:`ebfr_apply` reports: ``anchors`` ``(n, V)`` bool and the vertex solve's
    :class:`SolveInfo`."""

    anchors: Array
    solve: SolveInfo


@functools.partial(jax.jit, static_argnames=("solver",))
def ebfr_apply(topology: Topology, template_rest, template_shapes, target_rest, examples, weights, beta, kappa, theta,
               anchor_weight, *, solver: str):
    """Steps 1 and 3 for given weights (the jit/grad core: JAX arrays in, no checks).

    Returns ``(blendshapes (n, V, 3) absolute, EBFRInfo)``."""
    tris = topology.triangles
    h_b = rms_edge(target_rest, tris)
    h_a = rms_edge(template_rest, tris)
    a0, a = template_rest / h_a, template_shapes / h_a
    b0, s = target_rest / h_b, examples / h_b
    system = PoissonSystem.assemble(b0, topology)
    m_b0 = frames(b0, tris)
    p, w = prior_terms(a0, a, m_b0, tris, kappa, theta)
    d = frames(s, tris) - m_b0[None]
    x = blendshape_step(d, p, w, weights, beta)
    t_out = jnp.eye(3, dtype=x.dtype)[None, None] + x @ system.rest_inv  # (M_B0 + X) M_B0⁻¹
    mask = jax.vmap(static_anchors)(a - a0[None]) | topology.orphans[None]
    aw = anchor_weight * mask.astype(b0.dtype)
    rhs = system.rhs(t_out) + aw[..., None] * b0[None]
    x0 = b0[None] + (a - a0[None])
    out, sinfo = solve(system, aw, rhs, x0, solver)
    return out * h_b, EBFRInfo(anchors=mask, solve=sinfo)


def ebfr_blendshapes(template_rest, template_shapes, target_rest, triangles, examples, weights, *, beta=BETA[1],
                     kappa=KAPPA, theta=THETA, anchor_weight=1.0, solver="auto", return_info=False):
    """The target's blendshapes for given example weights, as one pure, differentiable JAX function.

    ``template_rest`` ``(V, 3)``; ``template_shapes`` ``(n, V, 3)`` absolute (``A0 + A_i``);
    ``target_rest`` ``(V, 3)``; ``triangles`` ``(T, 3)`` (structure: must be concrete);
    ``examples`` ``(m, V, 3)`` absolute; ``weights`` ``(m, n)``. Returns ``(n, V, 3)`` absolute
    target blendshapes (JAX), and with ``return_info`` an :class:`EBFRInfo`.

    ``jax.grad`` flows to every float argument (``beta``, ``kappa`` and ``theta`` too). The
    fitted rig of :meth:`ExampleBasedRigging.fit` is this function at its converged weights and
    final β: differentiate it with the weights held fixed. ``solver``: ``"auto"`` (direct on CPU, CG
    on accelerators), ``"direct"`` (qdldl LDLᵀ on the host) or ``"cg"`` (pure JAX). Computes in the
    widest float dtype given (float32 arrays: float32; see ``ctjax.precision``).
    """
    tris = np.asarray(triangles)
    n_v = int(np.shape(target_rest)[0])
    tris = check.triangles(tris, n_v)
    topo = Topology.build(tris, n_v)
    arrs = [jnp.asarray(v) for v in (template_rest, template_shapes, target_rest, examples, weights)]
    dtype = jnp.result_type(*arrs)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    arrs = [a.astype(dtype) for a in arrs]
    out, info = ebfr_apply(topo, *arrs, jnp.asarray(beta, dtype), jnp.asarray(kappa, dtype), jnp.asarray(theta, dtype),
                           jnp.asarray(anchor_weight, dtype), solver=resolve_solver(solver))
    return (out, info) if return_info else out


# ---------------------------------------------------------------- the weight step (host, exact)


def weight_step(displacements: np.ndarray, targets: np.ndarray, prior: np.ndarray, gamma: float,
                bounds=(0.0, 1.0)) -> np.ndarray:
    """Step 2 for every example: ``argmin_{lo ≤ α ≤ hi} ‖s_j − Bα‖² / ‖s_j‖² + γ ‖α − α*_j‖²``.

    ``displacements`` ``(n, V, 3)`` (``B_i − B0``), ``targets`` ``(m, V, 3)`` (``S_j − B0``),
    ``prior`` ``(m, n)``. Exact (bounded-variable least squares on the Cholesky factor of the n×n
    normal matrix). A zero example gets its prior, clipped. Returns ``(m, n)``."""
    n = displacements.shape[0]
    bmat = displacements.reshape(n, -1)
    gram = bmat @ bmat.T
    out = np.empty((targets.shape[0], n))
    for j, sj in enumerate(targets.reshape(targets.shape[0], -1)):
        e = float(sj @ sj)
        if not e > 0:
            out[j] = np.clip(prior[j], *bounds)
            continue
        hmat = gram / e + gamma * np.eye(n)
        hmat += 1e-12 * np.trace(hmat) / n * np.eye(n)
        g = bmat @ sj / e + gamma * prior[j]
        low = sla.cholesky(hmat, lower=True)  # H = L Lᵀ: ½αᵀHα − gᵀα = ½‖Lᵀα − L⁻¹g‖² + const
        res = lsq_linear(low.T, sla.solve_triangular(low, g, lower=True), bounds=bounds, method="bvls",
                         tol=1e-14, max_iter=10 * n)
        out[j] = np.clip(res.x, *bounds)
    return out


def relative_residuals(displacements: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``‖S_j − B0 − Σ α_ij (B_i − B0)‖ / ‖S_j − B0‖`` per example ``(m,)``."""
    r = targets - np.einsum("mn,nvc->mvc", weights, displacements)
    num = np.sqrt(np.sum(r * r, axis=(1, 2)))
    den = np.sqrt(np.sum(targets * targets, axis=(1, 2)))
    return num / np.where(den > 0, den, 1.0)


def _schedule(start: float, end: float, k: int) -> np.ndarray:
    return np.geomspace(start, end, k) if k > 1 else np.array([end], float)


# ---------------------------------------------------------------- the fitted rig


def _checked_fit_arrays(template_rest, template_shapes, target_rest, triangles, examples, example_weights,
                        known_weights: bool, dtype):
    """The fit's meshes and shapes checked (``A0, A, B0, S, triangles``), and α* ``(m, n)`` or ``None``."""
    a0 = check.vertices(template_rest, "template_rest", dtype=dtype)
    n_v = a0.shape[0]
    a = check.vertices(template_shapes, "template_shapes", n_vertices=n_v, batched=True, dtype=dtype)
    b0 = check.vertices(target_rest, "target_rest", n_vertices=n_v, dtype=dtype)
    s = check.vertices(examples, "examples", n_vertices=n_v, batched=True, dtype=dtype)
    tris = check.triangles(triangles, n_v)
    check.rest_mesh(a0, tris, "template_rest")
    check.rest_mesh(b0, tris, "target_rest")
    n, m = a.shape[0], s.shape[0]
    aw = None
    if example_weights is not None:
        aw = np.asarray(example_weights, dtype)
        if aw.shape != (m, n):
            raise InputError(f"example_weights: expected shape ({m}, {n}) (examples × template shapes), "
                             f"got {aw.shape}")
        if not np.all(np.isfinite(aw)):
            raise InputError("example_weights: non-finite value")
    elif known_weights:
        raise InputError("known_weights=True needs example_weights")
    return a0, a, b0, s, tris, aw


def _checked_schedules(iterations, beta, gamma) -> tuple[np.ndarray, np.ndarray]:
    """The β and γ schedules ``(iterations,)``: geometric from ``(start, end)``, or constant."""
    if int(iterations) != iterations or iterations < 1:
        raise InputError(f"iterations: expected a positive integer, got {iterations!r}")
    iterations = int(iterations)
    betas = _schedule(*((beta, beta) if np.ndim(beta) == 0 else beta), iterations)
    gammas = _schedule(*((gamma, gamma) if np.ndim(gamma) == 0 else gamma), iterations)
    if not (np.all(np.isfinite(betas)) and np.all(betas > 0)):
        raise InputError(f"beta: must be positive and finite, got {beta!r}")
    if not (np.all(np.isfinite(gammas)) and np.all(gammas >= 0)):
        raise InputError(f"gamma: must be non-negative and finite, got {gamma!r}")
    return betas, gammas


class ExampleBasedRigging(eqx.Module):
    """A target rig fitted by EBFR. Build with :meth:`fit`.

    - ``blendshapes`` ``(n, V, 3)``: the target's shapes, absolute (``B0 + B_i``);
    - ``weights`` ``(m, n)``: the examples' final weights; ``initial_weights`` ``(m, n)``: ``α*``;
    - ``neutral`` ``(V, 3)``: ``B0``; ``residuals`` ``(K, m)``: each iteration's relative example
      residual ``‖S_j − B0 − Σ α (B_i − B0)‖ / ‖S_j − B0‖`` (after its weight step, if any);
    - ``betas``, ``gammas``: the schedule used; ``anchors`` ``(n, V)`` the vertex solve's anchors.
    """

    blendshapes: np.ndarray
    weights: np.ndarray
    initial_weights: np.ndarray
    neutral: np.ndarray
    residuals: np.ndarray
    betas: np.ndarray
    gammas: np.ndarray
    anchors: np.ndarray

    def evaluate(self, weights) -> np.ndarray:
        """Rig poses ``B0 + Σ_i w_i (B_i − B0)`` for weights ``(K, n)`` (or ``(n,)``)."""
        w = np.asarray(weights, np.float64)
        return self.neutral + np.einsum("...n,nvc->...vc", w, self.blendshapes - self.neutral)

    @classmethod
    @numpy_boundary
    @surfaces_host_errors
    def fit(cls, template_rest, template_shapes, target_rest, triangles, examples, example_weights=None, *,
            known_weights=False, iterations=ITERATIONS, beta=BETA, gamma=GAMMA, kappa=KAPPA, theta=THETA,
            anchor_weight=1.0, bounds=(0.0, 1.0), solver="auto"):
        """Fit the target's blendshapes and the examples' weights (module docstring: the method).

        ``template_rest`` ``(V, 3)`` = A0; ``template_shapes`` ``(n, V, 3)`` absolute (``A0 + A_i``);
        ``target_rest`` ``(V, 3)`` = B0; ``triangles`` ``(T, 3)``; ``examples`` ``(m, V, 3)`` absolute;
        ``example_weights`` ``(m, n)`` α* or ``None`` (then α* = the bounded least-squares weights of
        the examples on the template transferred to the target, i.e. the β → ∞ blendshapes).
        ``known_weights``: keep the weights at α* (needs ``example_weights``). ``beta`` and ``gamma``:
        ``(start, end)`` of the geometric schedules over ``iterations``, or a single number for a
        constant. ``solver``: the vertex solve's, ``"auto"`` | ``"direct"`` | ``"cg"``.
        """
        dtype = default_dtype()
        a0, a, b0, s, tris, aw = _checked_fit_arrays(template_rest, template_shapes, target_rest, triangles,
                                                     examples, example_weights, known_weights, dtype)
        n_v, n, m = a0.shape[0], a.shape[0], s.shape[0]
        lo, hi = check.bounds(bounds)
        betas, gammas = _checked_schedules(iterations, beta, gamma)
        kappa, theta = check.positive(kappa, "kappa"), float(theta)
        anchor_weight = check.positive(anchor_weight, "anchor_weight")
        solver = resolve_solver(solver)

        topo = Topology.build(tris, n_v)
        args = [jnp.asarray(v) for v in (a0, a, b0, s)]
        consts = [jnp.asarray(v, dtype) for v in (kappa, theta, anchor_weight)]

        def step(alpha, beta_k):
            out, info = ebfr_apply(topo, *args, jnp.asarray(alpha, dtype), jnp.asarray(beta_k, dtype), *consts,
                                   solver=solver)
            check_solve(info.solve, "ExampleBasedRigging.fit")
            return np.asarray(out), info

        targets = s - b0
        if example_weights is None:  # α*: fit the examples with the transferred template (β → ∞)
            prior_shapes, _ = step(np.zeros((m, n)), 1e12)
            aw = weight_step(prior_shapes - b0, targets, np.zeros((m, n)), 0.0, (lo, hi))
        alpha = np.array(aw, dtype)
        residuals = []
        if known_weights:
            betas, gammas = betas[-1:], gammas[:0]
        for k, beta_k in enumerate(betas):
            shapes, info = step(alpha, beta_k)
            if k < len(betas) - 1:
                alpha = weight_step(shapes - b0, targets, np.asarray(aw), float(gammas[k]), (lo, hi))
            residuals.append(relative_residuals(shapes - b0, targets, alpha))
        return cls(blendshapes=shapes, weights=alpha, initial_weights=np.asarray(aw), neutral=b0,
                   residuals=np.stack(residuals), betas=np.asarray(betas), gammas=np.asarray(gammas),
                   anchors=np.asarray(info.anchors))


# ---------------------------------------------------------------- the benchmark scenario

ICT_NARROW = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ict_facekit" / "ict_narrow_face.npz"


def ebfr_method(scenario: dict, *, known_weights: bool = False, ict_path=None, return_model: bool = False, **fit_kw):
    """EBFR on a benchmark scenario (``ict_style_v1.npz`` format): predictions for its tests ``(K, V, 3)``.

    Template: ``source_rest`` (the ICT neutral; checked against the ICT file's ``neutral``) and the
    ICT ``expression_deltas`` (``ict_path``, default ``../shared/data/ict_facekit/ict_narrow_face.npz``)
    in ``expression_names`` order. Target: ``rest``; examples: ``fine_train`` with ``train_weights``
    as initial weights α* (``known_weights=False``, the paper's method) or as known, fixed weights.
    Each test is ``B0 + Σ_i w_i (B_i − B0)`` with its ``test_weights`` (a ``single:<name>`` test has
    a one-hot weight, so it is ``B_name``). Extra keyword arguments go to
    :meth:`ExampleBasedRigging.fit`."""
    path = Path(ict_path) if ict_path is not None else ICT_NARROW
    if not path.exists():
        raise InputError(f"ict_path: the ICT narrow-face file is not at {path}")
    ict = np.load(path)
    names = [str(x) for x in scenario["expression_names"]]
    ict_names = [str(x) for x in ict["expression_names"]]
    missing = [x for x in names if x not in ict_names]
    if missing:
        raise InputError(f"scenario expression_names: {missing[:3]} not in the ICT file's expressions")
    order = np.array([ict_names.index(x) for x in names])
    a0 = np.asarray(scenario["source_rest"], np.float64)
    neutral = np.asarray(ict["neutral"], np.float64)
    if a0.shape != neutral.shape or np.max(np.abs(a0 - neutral)) > 1e-5 * (1 + np.max(np.abs(neutral))):
        raise InputError("scenario source_rest: is not the ICT file's neutral (another face area or model?)")
    shapes = a0 + np.asarray(ict["expression_deltas"], np.float64)[order]
    model = ExampleBasedRigging.fit(a0, shapes, scenario["rest"], scenario["triangles"], scenario["fine_train"],
                                    scenario["train_weights"], known_weights=known_weights, **fit_kw)
    pred = model.evaluate(np.asarray(scenario["test_weights"], np.float64))
    return (pred, model) if return_model else pred
