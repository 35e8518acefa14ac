"""Bad input gets a clear InputError naming the array, index or triangle at fault (one test per case)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import Toy

import ctjax
from ctjax import InputError


@pytest.fixture(scope="module")
def t():
    return Toy(n=8, m=2, k=2, seed=11)


def fit(t, **kw):
    args = dict(rest=t.rest, triangles=t.tris, rough_train=t.rough_train, fine_train=t.fine_train)
    extra = {k: v for k, v in kw.items() if k not in args}
    args.update({k: v for k, v in kw.items() if k in args})
    return ctjax.CharacterTransfer.fit(args["rest"], args["triangles"], args["rough_train"], args["fine_train"],
                                       **extra, method="paper")


def test_mismatched_vertex_count(t):
    with pytest.raises(InputError, match=r"rough_train: has 63 vertices, expected 64"):
        fit(t, rough_train=t.rough_train[:, :-1])
    with pytest.raises(InputError, match=r"target_rest: has 63 vertices"):
        ctjax.deformation_transfer(t.rest, t.rough_train, t.rest[:-1], t.tris)


def test_mismatched_pairs(t):
    with pytest.raises(InputError, match="fine_train has 1 shapes but rough_train has 2"):
        fit(t, fine_train=t.fine_train[:1])


def test_wrong_shape(t):
    with pytest.raises(InputError, match=r"rest: expected shape \(V, 3\), got \(64, 2\)"):
        fit(t, rest=t.rest[:, :2])


def test_triangle_index_out_of_range(t):
    bad = t.tris.copy()
    bad[5, 1] = 64
    with pytest.raises(InputError, match=r"triangles: triangle 5 has vertex index 64, outside \[0, 64\)"):
        fit(t, triangles=bad)
    bad[5, 1] = -1
    with pytest.raises(InputError, match="triangle 5 has vertex index -1"):
        ctjax.deformation_transfer(t.rest, t.rough_train, t.rest, bad)


def test_triangle_list_wrong_shape_or_repeated(t):
    with pytest.raises(InputError, match=r"triangles: expected a non-empty integer array of shape \(T, 3\)"):
        fit(t, triangles=t.tris[:, :2])
    bad = t.tris.copy()
    bad[3] = [1, 1, 2]
    with pytest.raises(InputError, match="triangle 3 repeats a vertex"):
        fit(t, triangles=bad)


def test_non_finite_values(t):
    rough = t.rough_train.copy()
    rough[1, 7, 2] = np.nan
    with pytest.raises(InputError, match="rough_train: non-finite value at shape 1, vertex 7"):
        fit(t, rough_train=rough)
    m = fit(t, regions="single")
    y = t.inputs.copy()
    y[0, 3, 0] = np.inf
    with pytest.raises(InputError, match="rough_inputs: non-finite value at shape 0, vertex 3"):
        m.transfer(y)


def test_zero_area_rest_triangle_named(t):
    rest = t.rest.copy()
    i = 10
    a, b, c = t.tris[i]
    rest[c] = 0.5 * (rest[a] + rest[b])  # collapse triangle 10 onto a segment
    with pytest.raises(InputError, match=r"zero-area triangle\(s\) in the rest mesh \(triangle .*10"):
        fit(t, rest=rest)
    with pytest.raises(InputError, match="target_rest: .*zero-area"):
        ctjax.deformation_transfer(t.rest, t.rough_train, rest, t.tris)


@pytest.mark.slow
def test_turned_over_training_triangle_is_a_rotation_not_an_error(t):
    """A triangle turned over between rough and fine (rotated by π about an edge) is not a reflection:
    with Sumner's frames det G > 0 still, the mapping is a half-turn, and everything stays finite."""
    fine = t.fine_train.copy()
    a, b, c = t.tris[20]
    p, q = fine[1, a], fine[1, b]
    d = (q - p) / np.linalg.norm(q - p)
    v = fine[1, c] - p
    fine[1, c] = p + 2 * (v @ d) * d - v  # rotate c by π about the edge ab
    m = fit(t, fine_train=fine, regions="single")
    g = np.asarray(m.basis.g)[1, 20]
    assert np.linalg.det(g) > 0
    half_angle = np.linalg.norm(np.asarray(m.basis.rot_log)[1, 20])
    assert half_angle > 1.2  # a rotation of more than ~140 degrees
    out = m.transfer(t.inputs)
    assert np.all(np.isfinite(out))


def test_collapsed_fine_triangle_gives_singular_mapping(t):
    """det G = 0 (a fine triangle collapsed to a segment) is refused, naming example and triangle."""
    fine = t.fine_train.copy()
    a, b, c = t.tris[33]
    fine[1, c] = 0.3 * fine[1, a] + 0.7 * fine[1, b]
    with pytest.raises(InputError, match=r"fine_train: training example 1, triangle 33 has zero area.*det G = 0"):
        fit(t, fine_train=fine)


def test_collapsed_rough_training_triangle(t):
    rough = t.rough_train.copy()
    a, b, c = t.tris[4]
    rough[0, c] = 0.5 * (rough[0, a] + rough[0, b])
    with pytest.raises(InputError, match=r"rough_train: training example 0, triangle 4 has zero area"):
        fit(t, rough_train=rough)


def test_no_training_pairs(t):
    empty = np.zeros((0,) + t.rest.shape)
    with pytest.raises(InputError, match=r"M = 0"):
        fit(t, rough_train=empty, fine_train=empty)


def test_regions_wrong_length(t):
    with pytest.raises(InputError, match=r"regions: expected one region id per triangle, shape \(98,\), got \(97,\)"):
        fit(t, regions=np.zeros(len(t.tris) - 1, int))


def test_region_with_no_vertices(t):
    reg = np.zeros(len(t.tris), int)
    reg[:10] = 2  # region 1 is empty
    with pytest.raises(InputError, match="regions: region 1 has no triangles"):
        fit(t, regions=reg)
    reg[:10] = -1
    with pytest.raises(InputError, match="negative region id"):
        fit(t, regions=reg)


def test_bounds_lo_greater_than_hi(t):
    with pytest.raises(InputError, match=r"bounds: lo = 1.0 is greater than hi = 0.0"):
        fit(t, bounds=(1.0, 0.0))


def test_bad_options(t):
    with pytest.raises(InputError, match="blend must be one of"):
        fit(t, blend="nearest")
    with pytest.raises(InputError, match="segment_on"):
        fit(t, segment_on="both")
    m = fit(t, regions="single")
    with pytest.raises(InputError, match="solver must be one of"):
        m.transfer(t.inputs, solver="magic")
    with pytest.raises(InputError, match=r"coefficients: expected shape \(1, 2\) or \(2, 1, 2\)"):
        m.transfer(t.inputs, coefficients=np.zeros((3, 3)))
    with pytest.raises(InputError, match="anchors: vertex index 99 is outside"):
        m.transfer(t.inputs, anchors=[99])
    with pytest.raises(InputError, match="anchor set is empty"):
        m.transfer(t.inputs, anchors=np.zeros(64, bool))
    with pytest.raises(InputError, match="anchor_weight: must be a positive"):
        m.transfer(t.inputs, anchor_weight=0.0)
    with pytest.raises(InputError, match="rough_inputs: the batch is empty"):
        m.transfer(np.zeros((0, 64, 3)))


def test_errors_are_value_errors(t):
    """InputError is a ValueError, so generic callers can catch it."""
    assert issubclass(InputError, ValueError)


def test_deformation_transfer_through_identity_correspondence(t):
    """The public ``deformation_transfer(..., correspondence=)`` path: identical meshes and markers
    give the same-topology result."""
    markers = np.stack([np.arange(0, 64, 9), np.arange(0, 64, 9)], 1)
    c = ctjax.correspond(t.rest, t.tris, t.rest, t.tris, markers)
    a = ctjax.deformation_transfer(t.rest, t.rough_train, t.rest, t.tris, correspondence=c)
    b = ctjax.deformation_transfer(t.rest, t.rough_train, t.rest, t.tris)
    np.testing.assert_allclose(a, b, atol=1e-6)


def _two_grids(n=4):
    """Two separate n×n grids (two connected components), and a pose bending both."""
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    grid = np.stack([xs.ravel(), ys.ravel(), 0.1 * np.sin(xs.ravel() + ys.ravel())], 1)
    tris = [[i * n + j, i * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)]
    tris += [[i * n + j + 1, (i + 1) * n + j + 1, (i + 1) * n + j] for i in range(n - 1) for j in range(n - 1)]
    tris = np.array(tris)
    rest = np.concatenate([grid, grid + [10.0, 0.0, 0.0]])
    tris = np.concatenate([tris, tris + n * n])
    pose = rest.copy()
    pose[:, 2] += 0.2 * rest[:, 0] ** 2 / 10
    return rest, tris, pose


@pytest.mark.parametrize("anchors, message", [
    ([0], "a single anchor cannot hold this mesh"),
    ([0, 1], "the anchored system is singular"),
])
def test_unanchored_component_is_placed_and_the_direct_guard_stays(anchors, message, capfd):
    """Anchors that leave a connected component free do not fail: the free grid is solved with a
    gauge and translated into place by its attachment, its shape the same as with an anchor of its
    own, and the anchored grid exactly as with the free grid anchored. The direct solve's own guard
    still turns a singular matrix (called without the gauges) into one SolverError, nothing logged."""
    from ctjax._pipelines.ct import cached_topology
    from ctjax._solve.direct import solve_direct, surfaces_host_errors
    from ctjax._solve.system import PoissonSystem

    rest, tris, pose = _two_grids()
    out = ctjax.deformation_transfer(rest, pose, rest, tris, anchors=anchors, solver="direct")
    ref = ctjax.deformation_transfer(rest, pose, rest, tris, anchors=anchors + [16], solver="direct")
    np.testing.assert_allclose(out[:16], ref[:16], atol=1e-10)            # the anchored grid: same block
    second, ref2 = out[16:] - out[16:].mean(0), ref[16:] - ref[16:].mean(0)
    np.testing.assert_allclose(second, ref2, atol=1e-10)                   # the free grid: same shape
    assert np.abs(out - rest).max() < 10
    system = PoissonSystem.assemble(jnp.asarray(rest), cached_topology(np.asarray(tris, np.int32), len(rest)))
    a = np.zeros((1, len(rest)))
    a[0, anchors] = 1.0
    with pytest.raises(ctjax.SolverError, match=message) as e:
        surfaces_host_errors(solve_direct)(system, jnp.asarray(a), jnp.asarray(pose[None]))
    assert e.value.__cause__ is None and "Traceback" not in capfd.readouterr().err


def test_rig_error_is_an_input_error():
    from ctjax._rigs.rig import RigError

    assert ctjax.RigError is RigError and issubclass(RigError, InputError)
    with pytest.raises(InputError, match="polygons must have shape"):
        ctjax.triangulate(np.zeros((3, 2), np.int64))


def test_stage_arguments_raise_input_errors(t):
    """``segment``, ``blend_one`` and the vertex solve name a bad option with an InputError."""
    from ctjax._solve.solve import solve

    disp = t.rough_train - t.rest
    with pytest.raises(InputError, match="levels must be >= 0"):
        ctjax.segment(t.rest, t.tris, disp, levels=-1)
    with pytest.raises(InputError, match="lambdas has 1 values"):
        ctjax.segment(t.rest, t.tris, disp, levels=2, lambdas=(1.0,))
    eye = np.broadcast_to(np.eye(3), (2, 3, 3))
    with pytest.raises(InputError, match="blend must be one of"):
        ctjax.blend_one(np.zeros((2, 3)), np.zeros((2, 3, 3)), eye, np.ones(2), blend="cubic")
    with pytest.raises(InputError, match="solver must be 'cg' or 'direct'"):
        solve(None, None, None, None, "lu")


@pytest.mark.slow
def test_coefficient_root_find_failure_is_reported():
    """The KKT root find's result code reaches the caller: 0 where it converged, non-zero where it
    could not (non-finite normal equations), and ``check_coefficients`` names the input and region."""
    from ctjax._stages.coefficients import check_coefficients, region_coefficients

    rng = np.random.default_rng(0)
    b = rng.normal(size=(2, 30, 3))                              # R = 2 regions, M = 3 examples
    h = np.einsum("rvm,rvn->rmn", b, b)
    g = np.einsum("rvm,kv->krm", b, rng.normal(size=(2, 30)))   # K = 2 inputs
    w, result = region_coefficients(h, g, (0.0, 1.0), return_result=True)
    assert w.shape == (2, 2, 3) and result.shape == (2, 2)
    np.testing.assert_array_equal(np.asarray(result), 0)
    check_coefficients(result, "test")  # converged: no error
    g_bad = g.copy()
    g_bad[1, 0, 2] = np.nan
    _, result = region_coefficients(h, g_bad, (0.0, 1.0), return_result=True)
    result = np.asarray(result)
    assert result[1, 0] != 0 and result[0].sum() == 0 and result[1, 1] == 0
    with pytest.raises(ctjax.SolverError, match="test: the blending coefficients of input 1, region 0"):
        check_coefficients(result, "test")


@pytest.mark.slow
def test_transfer_info_carries_coefficient_results(t):
    m = fit(t)
    _, info = m.transfer(t.inputs, return_info=True)
    assert info.coefficients_result.shape == info.coefficients.shape[:2]
    np.testing.assert_array_equal(np.asarray(info.coefficients_result), 0)


# ---------------------------------------------------------------- issue #20: the error paths nothing held


def test_non_finite_rest_fine_and_source_poses(t):
    for name, kw in (("rest", "rest"), ("fine_train", "fine_train")):
        bad = getattr(t, kw).copy()
        bad[(1, 5, 0) if bad.ndim == 3 else (5, 0)] = np.nan
        with pytest.raises(InputError, match=rf"^{name}: non-finite value"):
            fit(t, **{kw: bad})
    poses = t.rough_train.copy()
    poses[1, 9, 1] = np.inf
    with pytest.raises(InputError, match=r"source_poses: non-finite value at shape 1, vertex 9"):
        ctjax.deformation_transfer(t.rest, poses, t.rest, t.tris)
    with pytest.raises(InputError, match=r"source_rest: non-finite value"):
        ctjax.deformation_transfer(np.where(np.arange(len(t.rest))[:, None] == 4, np.nan, t.rest), t.rough_train,
                                   t.rest, t.tris)


def test_complex_or_text_positions_and_coefficients(t):
    """Found by test_boundary.py: complex positions lost their imaginary part (a ComplexWarning), and
    numeric strings were parsed as numbers."""
    with pytest.raises(InputError, match=r"rest: expected real numbers, got dtype complex128"):
        fit(t, rest=t.rest + 1j)
    with pytest.raises(InputError, match=r"fine_train: expected real numbers, got dtype <U"):
        fit(t, fine_train=t.fine_train.astype(str))
    m = fit(t, regions="single")
    with pytest.raises(InputError, match=r"coefficients: expected real numbers, got dtype complex128"):
        m.transfer(t.inputs, coefficients=np.full((1, 2), 0.5 + 0j))


def test_non_finite_hand_set_coefficients(t):
    m = fit(t, regions="single")
    c = np.full((m.n_regions, m.n_examples), 0.5)
    c[0, 1] = np.nan
    with pytest.raises(InputError, match=r"coefficients: non-finite"):
        m.transfer(t.inputs, coefficients=c)


def test_negative_anchor_index_and_wrong_length_mask(t):
    m = fit(t, regions="single")
    with pytest.raises(InputError, match=r"anchors: vertex index -1 is outside"):
        m.transfer(t.inputs, anchors=[0, -1])
    with pytest.raises(InputError, match=r"anchors: .*63"):
        m.transfer(t.inputs, anchors=np.ones(len(t.rest) - 1, bool))
    with pytest.raises(InputError, match=r"anchors: vertex index -1 is outside"):
        ctjax.deformation_transfer(t.rest, t.rough_train, t.rest, t.tris, anchors=[-1])


def test_a_huge_triangle_index_is_out_of_range_not_wrapped(t):
    """2**32 + 3 is not vertex 3 (found by test_boundary.py: the int32 cast wrapped it before the check)."""
    bad = t.tris.astype(np.int64)
    bad[5, 0] = 2**32 + 3
    with pytest.raises(InputError, match=r"triangles: triangle 5 has vertex index 4294967299, outside \[0, 64\)"):
        fit(t, triangles=bad)


def test_float_or_empty_triangle_arrays(t):
    """Whole-valued floats are indices (converted); fractional or non-finite ones and an empty list are refused."""
    with pytest.raises(InputError, match=r"triangles: expected integer vertex indices, got dtype float64"):
        fit(t, triangles=t.tris + 0.5)
    bad = t.tris.astype(np.float64)
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match=r"triangles: expected integer vertex indices, got dtype float64"):
        ctjax.deformation_transfer(t.rest, t.rough_train, t.rest, bad)
    with pytest.raises(InputError, match=r"triangles: expected a non-empty integer array of shape \(T, 3\), got "
                                         r"\(0, 3\)"):
        fit(t, triangles=np.zeros((0, 3), np.int32))
    whole = ctjax.deformation_transfer(t.rest, t.rough_train, 1.5 * t.rest, t.tris.astype(np.float64))
    np.testing.assert_array_equal(whole, ctjax.deformation_transfer(t.rest, t.rough_train, 1.5 * t.rest, t.tris))


def test_names_levels_lambdas_and_regions_errors(t):
    with pytest.raises(InputError, match=r"names: 3 names for 2 training pairs"):
        fit(t, names=("a", "b", "c"))
    for levels in (-1, 1.5):
        with pytest.raises(InputError, match=r"levels: expected a non-negative integer"):
            fit(t, levels=levels)
    with pytest.raises(InputError, match=r"lambdas: 2 values for 3 levels"):
        fit(t, levels=3, lambdas=(1, 2))
    with pytest.raises(InputError, match=r"regions"):
        fit(t, regions="x")


def test_names_name_the_training_pair_at_fault(t):
    fine = t.fine_train.copy()
    a, b, c = t.tris[10]
    fine[1, c] = fine[1, a] + 0.5 * (fine[1, b] - fine[1, a])  # collapsed onto its edge
    with pytest.raises(InputError, match=r"fine_train: training example 1 \(smile\), triangle 10 has zero area"):
        fit(t, fine_train=fine, names=("jaw", "smile"))
    assert fit(t, regions="single", names=("jaw", "smile")).names == ("jaw", "smile")


@pytest.mark.slow
def test_a_collapsed_input_through_the_api(t):
    """An input with a collapsed triangle is a valid shape (its gradient is singular, never inverted):
    DT and CT return finite outputs that hold the collapse where the input has it."""
    m = fit(t, regions="single")
    y = t.inputs.copy()
    a, b, c = t.tris[10]
    y[0, c] = y[0, a] + 0.5 * (y[0, b] - y[0, a])
    out = m.transfer(y)
    assert np.all(np.isfinite(out))
    out = ctjax.deformation_transfer(t.rest, y, t.rest, t.tris)
    np.testing.assert_allclose(out, y, rtol=0, atol=1e-7)  # DT onto the source itself: the input back


@pytest.mark.slow
def test_cg_not_converging_is_a_solver_error(monkeypatch, capsys, tmp_path):
    """CG held to one step cannot converge: ``check_solve`` turns that into a SolverError (the API) and
    exit code 1 with one line (the CLI). A mesh size of its own, so that nothing compiled is reused."""
    import functools

    from ctjax._cli.main import main as cli
    from ctjax._rigs.io import save_rig
    from ctjax._rigs.rig import Rig
    from ctjax._solve import cg, solve

    monkeypatch.setattr(solve, "solve_cg", functools.partial(cg.solve_cg, max_steps=1))
    u = Toy(n=7, m=2, k=1, seed=3)
    with pytest.raises(ctjax.SolverError, match=r"deformation_transfer: the vertex solve did not converge"):
        ctjax.deformation_transfer(u.rest, u.rough_train, 1.2 * u.rest, u.tris, solver="cg")
    tmp = tmp_path
    save_rig(Rig(u.rest, u.tris, ["a", "b"], u.rough_train), tmp / "src.npz")
    save_rig(Rig(1.2 * u.rest, u.tris), tmp / "tgt.npz")
    capsys.readouterr()
    argv = ["dt", str(tmp / "src.npz"), str(tmp / "tgt.npz"), "-o", str(tmp / "out.npz"), "--solver", "cg", "-q"]
    assert cli(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ctjax: error: deformation_transfer: the vertex solve did not converge")
    assert not (tmp / "out.npz").exists()


@pytest.mark.slow
def test_coefficients_of_a_nearly_singular_region_converge():
    """Two training pairs that move a region (almost) alike make ``H`` singular up to the 1e-15
    Tikhonov term; Newton's step test then stalls at rounding ("max steps", code 7, seen on the demo
    character), but the KKT residual is at rounding level: that is success, and the coefficients
    are the enumerated active set's minimiser (checked against SciPy's bounded least squares)."""
    from scipy.optimize import lsq_linear

    from ctjax._stages.coefficients import region_coefficients

    rng = np.random.default_rng(3)
    col = rng.normal(size=(60, 1))
    a = np.hstack([col, col * (1 + 1e-13), rng.normal(size=(60, 1))])    # M = 3, two nearly equal columns
    d = a @ np.array([0.3, 0.2, 0.7]) + 0.01 * rng.normal(size=60)
    h, g = (a.T @ a)[None], (a.T @ d)[None, None]
    w, result = region_coefficients(h, g, (0.0, 1.0), return_result=True)
    np.testing.assert_array_equal(np.asarray(result), 0)
    ref = lsq_linear(a, d, bounds=(0.0, 1.0), tol=1e-14, method="bvls")
    cost = lambda x: np.sum((a @ x - d) ** 2)  # noqa: E731  (the split between equal columns is not unique)
    assert cost(np.asarray(w)[0, 0]) <= cost(ref.x) * (1 + 1e-9)
