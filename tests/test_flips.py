"""Turned-over triangles: detection, the tilt of a folding gradient, and the reweighted repair."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid_mesh, smooth_field

import ctjax
from ctjax._pipelines.flips import _cofactor, _tilt_back, repair_flips, turned_over
from ctjax._solve.solve import solve
from ctjax._solve.system import PoissonSystem
from ctjax._solve.topology import Topology


def fan(n=6):
    """A flat fan of ``n`` triangles around vertex 0, counter-clockwise (normals +z)."""
    ang = np.arange(n) * 2 * np.pi / n
    rest = np.r_[[[0.0, 0.0, 0.0]], np.c_[np.cos(ang), np.sin(ang), np.zeros(n)]]
    tris = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
    return rest, tris


def plain_solve(rest, tris, g, anchor_w):
    topo = Topology.build(tris, len(rest))
    system = PoissonSystem.assemble(jnp.asarray(rest), topo)
    rhs = system.rhs(jnp.asarray(g)[None]) + jnp.asarray(anchor_w)[None, :, None] * jnp.asarray(rest)[None]
    x, _ = solve(system, jnp.asarray(anchor_w)[None], rhs, jnp.asarray(rest)[None], "direct")
    return topo, np.asarray(x)


def energy(rest, tris, g, anchor_w, x):
    """The plain DT energy Σ‖T_t(x) − G_t‖² + Σ a_v ‖x_v − rest_v‖² (fourth vertex eliminated)."""
    topo = Topology.build(tris, len(rest))
    system = PoissonSystem.assemble(jnp.asarray(rest), topo)
    xj = jnp.asarray(x)
    lx = system.matvec(jnp.asarray(anchor_w), xj)
    b = system.rhs(jnp.asarray(g)[None])[0] + jnp.asarray(anchor_w)[:, None] * jnp.asarray(rest)
    return float(jnp.sum(xj * lx) - 2 * jnp.sum(xj * b))


def stretched_fan():
    """One triangle of the fan stretched 21× along its centroid direction: the plain solve turns the
    opposite triangle over, though every target gradient keeps its triangle's side."""
    rest, tris = fan()
    g = np.tile(np.eye(3), (len(tris), 1, 1))
    d = rest[tris[0]].mean(0)
    d /= np.linalg.norm(d)
    g[0] = np.eye(3) + 20.0 * np.outer(d, d)
    anchor_w = np.r_[0.0, np.ones(len(rest) - 1)]
    return rest, tris, g, anchor_w


def test_turned_over_counts_reversed_and_collapsed_triangles():
    rest, tris = fan()
    assert not turned_over(rest, rest, tris).any()
    mirrored = rest * [1, 1, -1] + [0, 0, 0]
    assert not turned_over(mirrored, rest, tris).any()  # flat in z: mirroring z keeps the normals
    swapped = rest * [-1, 1, 1]  # mirror in x: every triangle reverses
    assert turned_over(swapped, rest, tris).all()
    collapsed = rest.copy()
    collapsed[0] = rest[1]  # triangles 0 and 5 lose their area
    assert np.array_equal(np.flatnonzero(turned_over(collapsed, rest, tris)), [0, 5])
    batch = np.stack([rest, swapped])
    assert turned_over(batch, rest, tris).shape == (2, len(tris))


@pytest.mark.parametrize("angle_deg", [95.0, 120.0, 179.0, 180.0])
def test_tilt_back_is_the_smallest_rotation_to_the_allowed_angle(angle_deg):
    rng = np.random.default_rng(int(angle_deg))
    n = rng.normal(size=(8, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # gradients whose transported normal sits angle_deg from n: a rotation about an axis ⟂ n, times a stretch
    g = np.empty((8, 3, 3))
    for i in range(8):
        a = np.cross(n[i], rng.normal(size=3))
        a /= np.linalg.norm(a)
        k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        t = np.deg2rad(angle_deg)
        r = np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * k @ k
        s = np.eye(3) + 0.3 * np.outer(n[i], n[i])  # a stretch along n keeps cof(S) n ∥ n
        g[i] = r @ s
    out, moved = _tilt_back(g, n, np.deg2rad(80.0))
    assert moved.all()
    m = np.einsum("tij,tj->ti", _cofactor(out), n)
    cos = np.sum(m * n, 1) / np.linalg.norm(m, axis=1)
    assert np.allclose(cos, np.cos(np.deg2rad(80.0)), atol=1e-10)
    rot = out @ np.linalg.inv(g)  # R itself: a rotation by angle_deg − 80°
    assert np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=1e-10)
    assert np.allclose(np.linalg.det(rot), 1.0)
    turned = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.allclose(turned, angle_deg - 80.0, atol=1e-6)
    # a gradient already within the angle is left as it is
    same, moved = _tilt_back(np.tile(np.eye(3), (8, 1, 1)), n, np.deg2rad(80.0))
    assert np.allclose(same, np.eye(3)) and not moved.any()


def test_repair_unfolds_the_triangle_the_solve_turned_over():
    rest, tris, g, anchor_w = stretched_fan()
    topo, x = plain_solve(rest, tris, g, anchor_w)
    flipped = turned_over(x[0], rest, tris)
    assert np.array_equal(np.flatnonzero(flipped), [3])  # the one opposite the stretched triangle
    m = np.einsum("tij,tj->ti", _cofactor(g), np.tile([0, 0, 1.0], (len(tris), 1)))
    assert np.all(m[:, 2] > 0)  # no target gradient turns its own triangle over
    y, rep = repair_flips(rest, topo, g[None], anchor_w[None], rest[None], x, np.zeros((1, len(tris)), bool))
    assert not turned_over(y[0], rest, tris).any()
    assert rep.before.tolist() == [1] and rep.after.tolist() == [0] and rep.tilted.tolist() == [0]
    assert rep.rounds[0] >= 1
    # it costs some of the plain energy, which the plain solve minimises
    e_plain, e_rep = energy(rest, tris, g, anchor_w, x[0]), energy(rest, tris, g, anchor_w, y[0])
    assert e_rep > e_plain


def test_flips_left_after_the_rounds_are_reported_and_warned(monkeypatch):
    import functools

    import ctjax._pipelines.flips as flips
    from ctjax._pipelines.flips import finish_repair

    rest, tris, g, anchor_w = stretched_fan()
    topo, x = plain_solve(rest, tris, g, anchor_w)
    none = np.zeros((1, len(tris)), bool)
    y, rep = repair_flips(rest, topo, g[None], anchor_w[None], rest[None], x, none, rounds=0)
    assert np.array_equal(y, x) and rep.after.tolist() == [1] == rep.before.tolist()
    monkeypatch.setattr(flips, "repair_flips", functools.partial(repair_flips, rounds=0))
    system = PoissonSystem.assemble(jnp.asarray(rest), topo)
    with pytest.warns(RuntimeWarning, match=r"still turned over .* pose\(s\) \[0\]"):
        finish_repair(rest, system, g[None], anchor_w[None], rest[None], x, none, "deformation_transfer")


def test_repair_tilts_a_gradient_that_folds_its_own_triangle_and_leaves_source_flips_alone():
    rest, tris = fan()
    t = np.deg2rad(130.0)  # every target gradient turns its triangle 130° about the x axis
    g = np.tile([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]], (len(tris), 1, 1))
    anchor_w = np.zeros(len(rest))
    anchor_w[0] = 1.0  # one anchor: the fan follows its gradients and turns over whole
    topo, x = plain_solve(rest, tris, g, anchor_w)
    assert turned_over(x[0], rest, tris).all()
    y, rep = repair_flips(rest, topo, g[None], anchor_w[None], rest[None], x, np.zeros((1, len(tris)), bool))
    assert not turned_over(y[0], rest, tris).any()
    assert rep.tilted.tolist() == [len(tris)] and rep.after.tolist() == [0]
    n = np.cross(y[0, tris[:, 1]] - y[0, tris[:, 0]], y[0, tris[:, 2]] - y[0, tris[:, 0]])
    angle = np.degrees(np.arccos(n[:, 2] / np.linalg.norm(n, axis=1)))
    assert np.allclose(angle, 80.0, atol=1e-6)  # tilted back exactly to the allowed angle
    # when the source turns those triangles over itself, it is the expression's: nothing to repair
    by_source = np.ones((1, len(tris)), bool)
    z, rep2 = repair_flips(rest, topo, g[None], anchor_w[None], rest[None], x, by_source)
    assert np.array_equal(z, x) and rep2.before.tolist() == [0] and rep2.by_source.tolist() == [len(tris)]


@pytest.mark.slow
def test_repair_leaves_poses_without_flips_unchanged_and_the_default_is_sumners():
    rest, tris = grid_mesh(10)
    rng = np.random.default_rng(3)
    poses = np.stack([rest + smooth_field(rest, rng) for _ in range(2)])
    target = rest * [1.2, 0.9, 1.5] + [0.1, 0, 0]
    plain = ctjax.deformation_transfer(rest, poses, target, tris)
    out, info, rep = ctjax.deformation_transfer(rest, poses, target, tris, repair_flips=True, return_info=True)
    assert not turned_over(plain, target, tris).any()
    assert isinstance(rep, ctjax.FlipReport) and ctjax.turned_over is turned_over
    assert np.array_equal(out, plain) and rep.before.tolist() == [0, 0] and rep.rounds.tolist() == [0, 0]
    # the same through an identity correspondence
    idx = np.arange(100).reshape(10, 10)
    m = [idx[1, 1], idx[1, -2], idx[-2, 1], idx[-2, -2], idx[5, 5]]
    c = ctjax.correspond(rest, tris, target, tris, np.stack([m, m], 1))
    assert np.array_equal(c.pairs, np.stack([np.arange(len(tris))] * 2, 1))
    via = ctjax.deformation_transfer(rest, poses, target, tris, correspondence=c, repair_flips=True)
    assert np.abs(via - plain).max() < 1e-6
