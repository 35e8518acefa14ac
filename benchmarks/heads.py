"""Whole heads: DT and CT of the 53 ICT expressions onto a character made from the ICT
identity model, with teeth, tongue, eyes and lashes; per-part errors, rigidity, speed and memory.

The character is ``neutral + Σ_k w_k identity_deltas[k]`` (modes 0-3, weights ``W_ID``); the
reference for expression ``j`` is ``character + expression_deltas[j]`` (ICT's own answer: its
expressions do not depend on identity). Per part and expression the RMSE against it is divided by
the part's RMS source motion; a part counts as moving in an expression when that motion is above
``MOVING`` cm.

Also per part: the same ratio with every floating part placed by the reference's motion of its
attachment vertices (an upper bound for the attachment rule), and the RMSE over all expressions /
the RMS motion over all expressions.

CT: a styled head made from the reference (each vertex's expression motion scaled by a gain that
grows towards the jaw; a component's gain is its centroid's, so parts stay nearly rigid), 5
training pairs, fitted on the DT outputs and transferring all 53, with ``method="paper"`` (and the
warm time of each of its stages) and with the default method.

Identities (``--identities``): the same DT onto several characters made from the ICT identity modes
(``IDENTITIES``: the benchmark's, the 8-mode mix scaled 1.08, ±2 σ on modes 0-5, and 2 × N(0, 1) on
20 modes, fixed before measuring), per part the ratio over all 53 expressions divided by the face's;
for the floating parts also with every floating part translated by its attachment alone (the
simpler rule: ``attachment(..., riding=False)``), beside the rule.

    python benchmarks/heads.py [--out DIR] [--save] [--picture] [--cg] [--no-ct] [--identities]

Writes ``heads.md`` and ``heads.json`` (``--identities``: ``heads_identities.md`` / ``.json``) to
``benchmarks/out/`` (``--save``: ``benchmarks/results/``).
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data" / "ict_facekit" / "ict_head.npz"
W_ID = {0: 1.5, 1: -1.0, 2: 0.8, 3: 0.5}
MOVING = 0.01  # cm of RMS source motion
TRAIN = ("jawOpen", "mouthSmile_L", "eyeBlink_R", "mouthFunnel", "browInnerUp_L")
PICTURE = ("jawOpen", "jawLeft", "mouthLowerDown_L")


def load():
    d = np.load(DATA)
    neutral = d["neutral"].astype(np.float64)
    char = neutral + sum(w * d["identity_deltas"][k].astype(np.float64) for k, w in W_ID.items())
    return dict(neutral=neutral, char=char, tris=d["triangles"], deltas=d["expression_deltas"].astype(np.float64),
                names=[str(n) for n in d["expression_names"]], parts=[str(n) for n in d["part_names"]],
                vertex_part=d["vertex_part"].astype(np.int64))


def timed(fn):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t, time.process_time() - c


def ratios(out, ref, deltas, vertex_part, n_parts):
    """``(K, P)`` RMSE / RMS source motion (NaN where the part does not move) and the motion."""
    from ctjax._base.metrics import part_rmse

    err = part_rmse(out, ref, vertex_part, n_parts)
    motion = part_rmse(deltas, np.zeros_like(deltas), vertex_part, n_parts)
    return np.where(motion > MOVING, err / np.where(motion > 0, motion, 1.0), np.nan), motion, err


def rigidity(src_rest, src_poses, tgt_rest, out, labels, teeth):
    """Per tooth component and pose: Procrustes RMS residual / tooth size, source and target ``(K, n)``."""
    def resid(a, b):
        ac, bc = a - a.mean(0), b - b.mean(0)
        u, _, vt = np.linalg.svd(ac.T @ bc)
        r = (u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt).T
        return np.sqrt(((ac @ r.T - bc) ** 2).sum(1).mean()) / np.linalg.norm(np.ptp(a, 0))

    src = np.array([[resid(src_rest[labels == c], p[labels == c]) for c in teeth] for p in src_poses])
    tgt = np.array([[resid(tgt_rest[labels == c], p[labels == c]) for c in teeth] for p in out])
    return src, tgt


def true_attachment(h, out, ref, labels):
    """DT's output with every floating component (no static vertex in the source's expression) moved
    by the mean error of its attachment vertices, per vertex weighted as the rule weights the
    attachment (its riding weight × closeness): the part as the rule would place it on a face without
    DT's error there (an upper bound for the rule)."""
    import jax.numpy as jnp

    from ctjax._pipelines.ct import cached_topology
    from ctjax._solve.parts import attachment, riding_weights

    att = attachment(h["char"], cached_topology(h["tris"], len(h["char"])))
    w = np.asarray(riding_weights(jnp.asarray(ref), att, int(labels.max()) + 1))[:, labels] * np.asarray(att.near)
    n = np.linalg.norm(h["deltas"], axis=-1)
    static = n < 1e-6 * n.max(1, keepdims=True)  # as ctjax._solve.system.static_anchors
    up = out.copy()
    for a, comp in zip(att.a, att.comp):
        a, comp = np.asarray(a), np.asarray(comp)
        for c in np.unique(comp):
            m = labels == c
            free = ~static[:, m].any(1)
            err = (ref[free][:, a[comp == c]] - out[free][:, a[comp == c]]).mean(1)
            up[np.ix_(free, m)] += w[np.ix_(free, m)][..., None] * err[:, None]
    return up


def aggregate(out, ref, deltas, vertex_part, n_parts):
    """``(P,)`` RMSE over all expressions / RMS source motion over all expressions, per part."""
    e2 = ((out - ref) ** 2).sum(-1).mean(0)
    m2 = (deltas**2).sum(-1).mean(0)
    count = np.maximum(np.bincount(vertex_part, minlength=n_parts), 1)
    err, mot = (np.sqrt(np.bincount(vertex_part, x, minlength=n_parts) / count) for x in (e2, m2))
    return np.where(mot > 0, err / np.where(mot > 0, mot, 1.0), np.nan)


def stages(model, inputs):
    """Warm wall and CPU seconds of the paper's CT stages on a batch: the coefficients (normal
    equations and box least squares), the blended right-hand side, the anchored vertex solve."""
    import jax

    from ctjax._pipelines.ct import blended_rhs
    from ctjax._solve.solve import anchor_weights, solve
    from ctjax._stages.coefficients import normal_equations, region_coefficients

    system, basis = model.system, model.basis
    x = jax.numpy.asarray(inputs)

    def coef(x, membership, rest, rough_train):  # the model's arrays as arguments: not folded as constants
        hh, g = normal_equations(membership, rest, rough_train, x)
        return region_coefficients(hh, g, model.bounds)

    def solved(rhs, x):
        a = anchor_weights(x - model.rest, None, system.topology.orphans, 1.0)
        return solve(system, a, rhs + a[..., None] * x, x, "direct")[0]

    fns = {"coefficients": jax.jit(coef), "blended rhs": jax.jit(lambda c, x: blended_rhs(
        system, basis, model.regions, c, x, model.blend)), "solve": jax.jit(solved)}
    src = (x, model.membership, model.rest, model.rough_train)
    c = jax.block_until_ready(fns["coefficients"](*src))
    r = jax.block_until_ready(fns["blended rhs"](c, x))
    args = {"coefficients": src, "blended rhs": (c, x), "solve": (r, x)}
    out = {}
    for name, fn in fns.items():
        jax.block_until_ready(fn(*args[name]))  # compiled
        _, wall, cpu = timed(lambda: jax.block_until_ready(fn(*args[name])))  # noqa: B023
        out[name] = {"warm_s": wall, "warm_cpu_s": cpu}
    from ctjax._solve.parts import add_gauges

    a = anchor_weights(x - model.rest, None, system.topology.orphans, 1.0)
    a, b, _ = add_gauges(a, r + a[..., None] * x, x, system.topology)  # a floating part: one gauge anchor, as ctjax
    a, b = np.asarray(a), np.asarray(b)
    _, wall, cpu = timed(lambda: scipy_solves(system, a, b))
    out["solve, SciPy splu (beside it)"] = {"warm_s": wall, "warm_cpu_s": cpu}
    return out


def scipy_solves(system, anchor_w, rhs):
    """The same anchored systems ``(L + diag(a_k)) x_k = rhs_k`` solved by plain SciPy: ``splu`` of each
    input's matrix (default options), three columns each: the baseline timed beside the solve."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    nbr, off = np.asarray(system.topology.neighbours), np.asarray(system.offdiag)
    n_v, d = off.shape
    rows = np.repeat(np.arange(n_v), d)
    keep = nbr.reshape(-1) != rows
    lap = sp.csc_matrix((off.reshape(-1)[keep], (rows[keep], nbr.reshape(-1)[keep])), shape=(n_v, n_v))
    diag = np.asarray(system.diag)
    return np.stack([spla.splu((lap + sp.diags(diag + a)).tocsc()).solve(b) for a, b in zip(anchor_w, rhs)])


def styled(h):
    """The styled head's 53 expressions: motion scaled by ``1 + 0.6 s(−y)`` (more towards the jaw),
    per component at its centroid for every component but the largest."""
    from ctjax._pipelines.ct import cached_topology

    labels = np.asarray(cached_topology(h["tris"], len(h["char"])).components)
    y = h["char"][:, 1].copy()
    big = np.argmax(np.bincount(labels))
    for c in np.unique(labels):
        if c != big:
            y[labels == c] = y[labels == c].mean()
    gain = 1.0 + 0.6 / (1.0 + np.exp((y + 4.0) / 1.5))
    return h["char"] + gain[None, :, None] * h["deltas"]


def run(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    import ctjax
    from ctjax._pipelines.ct import cached_topology

    h = load()
    src, tgt, tris, deltas = h["neutral"], h["char"], h["tris"], h["deltas"]
    poses, ref = src + deltas, tgt + deltas
    n_parts, vp = len(h["parts"]), h["vertex_part"]
    res = {"vertices": len(src), "triangles": len(tris), "parts": h["parts"], "expressions": h["names"]}
    dt_out, wall0, cpu0 = timed(lambda: ctjax.deformation_transfer(src, poses, tgt, tris, solver="direct"))
    _, wall, cpu = timed(lambda: ctjax.deformation_transfer(src, poses, tgt, tris, solver="direct"))
    res["direct"] = {"cold_s": wall0, "warm_s": wall, "warm_cpu_s": cpu, "cold_cpu_s": cpu0}
    if args.cg:  # the accelerator path, on a few poses (on a CPU it takes minutes for all 53)
        idx = [h["names"].index(n) for n in PICTURE]
        out, wall0, cpu0 = timed(lambda: ctjax.deformation_transfer(src, poses[idx], tgt, tris, solver="cg"))
        res["cg"] = {"poses": list(PICTURE), "cold_s": wall0, "cold_cpu_s": cpu0,
                     "max_diff_to_direct_cm": float(np.abs(out - dt_out[idx]).max())}
    ratio, motion, err = ratios(dt_out, ref, deltas, vp, n_parts)
    res["ratio"], res["motion"], res["rmse"] = ratio.tolist(), motion.tolist(), err.tolist()
    labels = np.asarray(cached_topology(tris, len(src)).components)
    res["ratio_true_attachment"] = ratios(true_attachment(h, dt_out, ref, labels), ref, deltas, vp, n_parts)[0].tolist()
    res["aggregate"] = aggregate(dt_out, ref, deltas, vp, n_parts).tolist()
    eyes = np.isin(vp, [h["parts"].index("eyeball_left"), h["parts"].index("eyeball_right")])
    res["eyeball_max_motion_cm"] = float(np.abs(dt_out[:, eyes] - tgt[eyes]).max())
    teeth = [c for c in np.unique(labels[vp == h["parts"].index("teeth")])]
    rs, rt = rigidity(src, poses, tgt, dt_out, labels, teeth)
    moving_tooth = np.array([[np.sqrt((deltas[k][labels == c] ** 2).sum(1).mean()) > MOVING for c in teeth]
                             for k in range(len(deltas))])
    res["teeth_rigidity"] = {"source_max": float(rs[moving_tooth].max()), "target_max": float(rt[moving_tooth].max()),
                             "worst_target_over_source": float(np.max(rt[moving_tooth] / np.maximum(rs[moving_tooth],
                                                                                                      1e-12)))}
    res["peak_rss_gb_after_dt"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    if not args.no_ct:
        fine_all = styled(h)
        idx = [h["names"].index(n) for n in TRAIN]
        model, wf, cf = timed(lambda: ctjax.CharacterTransfer.fit(tgt, tris, dt_out[idx], fine_all[idx],
                                                                  method="paper"))
        ct_out, wt0, ct0 = timed(lambda: np.asarray(model.transfer(dt_out)))
        ct_out, wt, ct = timed(lambda: np.asarray(model.transfer(dt_out)))
        from ctjax._base.metrics import part_rmse

        res["ct"] = {"method": "paper", "fit_s": wf, "transfer_cold_s": wt0, "transfer_warm_s": wt,
                     "transfer_warm_cpu_s": ct,
                     "ms_per_shape": 1000 * wt / len(dt_out), "regions": int(model.n_regions),
                     "rmse_ct": part_rmse(ct_out, fine_all, vp, n_parts).tolist(),
                     "rmse_dt": part_rmse(dt_out, fine_all, vp, n_parts).tolist(), "train": list(TRAIN)}
        res["ct"]["eyeball_max_motion_cm"] = float(np.abs(ct_out[:, eyes] - tgt[eyes]).max())
        res["ct"]["stages"] = stages(model, dt_out)
        model, wf, cf = timed(lambda: ctjax.CharacterTransfer.fit(tgt, tris, dt_out[idx], fine_all[idx]))
        ct_out, wt0, ct0 = timed(lambda: np.asarray(model.transfer(dt_out)))
        ct_out, wt, ct = timed(lambda: np.asarray(model.transfer(dt_out)))
        res["ct_default"] = {"method": model.method, "fit_s": wf, "transfer_cold_s": wt0, "transfer_warm_s": wt,
                             "transfer_warm_cpu_s": ct, "ms_per_shape": 1000 * wt / len(dt_out),
                             "rmse_ct": part_rmse(ct_out, fine_all, vp, n_parts).tolist()}
    res["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    if args.picture:
        picture(h, dt_out, ref, args.out)
    return res


def picture(h, out, ref, folder, tilt_deg=12.0):
    """The open mouth, cut away (``heads_mouth_open.png``): the mouth region (within 4 cm of the
    upper-lip centre, vertex 0, in the front view) without the head and neck, and with the face cut
    by a plane just in front of the front teeth (the lips, nose and chin in front of it left out, by
    their rest positions), seen from the front and a little from below (``tilt_deg``): teeth, gums,
    tongue and the mouth socket in place, DT coloured by its error beside ICT's own shape."""
    from ctjax._base.render import render_error_maps

    rest, vp, parts = h["char"], h["vertex_part"], h["parts"]
    near = np.linalg.norm(rest[:, :2] - rest[0, :2], axis=1) < 4.0
    front = rest[vp == parts.index("teeth"), 2].max() + 0.1  # the plane: 1 mm in front of the front teeth
    keep = near & (vp != parts.index("head_and_neck")) & ~((vp == parts.index("face")) & (rest[:, 2] > front))
    tris = h["tris"][keep[h["tris"]].all(1)]
    used = np.unique(tris)
    tris = np.searchsorted(used, tris)  # the kept vertices only, so that the panels frame the mouth
    idx = [h["names"].index(n) for n in PICTURE] if len(out) == len(h["names"]) else list(range(len(out)))
    a = np.deg2rad(tilt_deg)  # about x: the camera a little below the mouth, looking up into it
    rot = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    view = lambda x: x[:, used] @ rot.T  # noqa: E731  (a rotation: the errors are unchanged)
    return render_error_maps(Path(folder) / "heads_mouth_open.png", tris, view(ref[idx]), {"DT": view(out[idx])},
                             row_titles=list(PICTURE), title="the mouth cut away in front of the teeth, seen from "
                             "slightly below", bar_label="vertex error (cm)")


def table(res) -> str:
    parts, names = res["parts"], res["expressions"]
    ratio = np.array(res["ratio"], dtype=float)
    face = ratio[:, parts.index("face")]
    lines = [f"ICT head: {res['vertices']} vertices, {res['triangles']} triangles, {len(parts)} parts; DT of "
             f"{len(names)} expressions onto the character (identity modes {sorted(W_ID)}).", "",
             "| part | expressions moving | median ratio | max ratio | face's median (same) | median / face's "
             "| expressions > 2x face's | same, true attachment | all expressions: ratio | / face's |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    true_att, agg = np.array(res["ratio_true_attachment"], dtype=float), np.array(res["aggregate"], dtype=float)
    f_agg = agg[parts.index("face")]
    for p, name in enumerate(parts):
        m = np.isfinite(ratio[:, p])
        if not m.any():
            lines.append(f"| {name} | 0 | — | — | — | — | — | — | — | — |")
            continue
        med, fmed = np.median(ratio[m, p]), np.median(face[m])
        over = int(np.sum(ratio[m, p] > 2 * face[m]))
        over_t = int(np.sum(true_att[m, p] > 2 * face[m]))
        lines.append(f"| {name} | {m.sum()} | {med:.4f} | {ratio[m, p].max():.4f} | {fmed:.4f} | {med / fmed:.2f} "
                     f"| {over} | {over_t} | {agg[p]:.4f} | {agg[p] / f_agg:.2f} |")
    d, c = res["direct"], res.get("cg")
    r = res["teeth_rigidity"]
    lines += ["", f"Eyeballs: largest motion {res['eyeball_max_motion_cm']:.2e} cm. Teeth (Procrustes residual / tooth "
              f"size, moving teeth): source ≤ {r['source_max']:.2e}, target ≤ {r['target_max']:.2e}, worst tooth "
              f"target/source {r['worst_target_over_source']:.2f}.", "",
              "| run | cold (s) | warm (s) | warm CPU (s) |", "|---|---:|---:|---:|",
              f"| DT 53, direct | {d['cold_s']:.1f} | {d['warm_s']:.1f} | {d['warm_cpu_s']:.1f} |"]
    if c:
        lines.append(f"| DT {len(c['poses'])}, cg | {c['cold_s']:.1f} | — | — |")
    if "ct" in res:
        t = res["ct"]
        lines.append(f"| CT transfer 53, method='paper' ({t['regions']} regions) | {t['transfer_cold_s']:.1f} | "
                     f"{t['transfer_warm_s']:.1f} | {t['transfer_warm_cpu_s']:.1f} |")
        for stage, v in t["stages"].items():
            lines.append(f"| — its {stage} | — | {v['warm_s']:.2f} | {v['warm_cpu_s']:.2f} |")
        u = res["ct_default"]
        held = ~np.isin(np.asarray(res["expressions"]), t["train"])  # (53,) the expressions not used to fit
        lines.append(f"| CT transfer 53, method={u['method']!r} (the default) | {u['transfer_cold_s']:.1f} | "
                     f"{u['transfer_warm_s']:.2f} | {u['transfer_warm_cpu_s']:.2f} |")
        cg = f"CG − direct: {c['max_diff_to_direct_cm']:.1e} cm. " if c else ""
        lines += ["", f"CT fit {t['fit_s']:.1f} s ('paper'), {u['fit_s']:.1f} s ({u['method']!r}); transfer "
                  f"{t['ms_per_shape']:.0f} ms ('paper'), {u['ms_per_shape']:.1f} ms ({u['method']!r}) per blendshape "
                  "(warm, wall). "
                  f"{cg}Peak RSS {res['peak_rss_gb']:.2f} GB (after DT: {res['peak_rss_gb_after_dt']:.2f}).", "",
                  f"CT against the styled head (5 pairs: {', '.join(t['train'])}), RMSE (cm) per part, mean over the "
                  f"{int(held.sum())} held-out expressions (the training pairs left out):", "",
                  f"| part | DT | CT 'paper' | CT {u['method']!r} |", "|---|---:|---:|---:|"]
        for p, name in enumerate(parts):
            lines.append(f"| {name} | {np.mean(np.array(t['rmse_dt'])[held, p]):.4f} | "
                         f"{np.mean(np.array(t['rmse_ct'])[held, p]):.4f} | "
                         f"{np.mean(np.array(u['rmse_ct'])[held, p]):.4f} |")
    return "\n".join(lines) + "\n"


#: Characters for ``--identities``: name -> (identity mode weights, scale).
IDENTITIES = {
    "benchmark (4 modes)": ({0: 1.5, 1: -1.0, 2: 0.8, 3: 0.5}, 1.0),
    "8 modes, x1.08": ({0: 1.5, 1: -1.0, 2: 0.8, 3: 0.5, 4: 1.0, 5: -2.0, 6: 0.5, 7: 1.0}, 1.08),
    "+2 sigma, modes 0-5": ({k: 2.0 * (-1) ** k for k in range(6)}, 1.0),
    "-2 sigma, modes 0-5": ({k: -2.0 * (-1) ** k for k in range(6)}, 1.0),
    "2 N(0,1), 20 modes": (dict(enumerate(2.0 * np.random.default_rng(0).normal(size=20))), 1.0),
}


def identities(args):
    """Per identity and part: the ratio over all 53 expressions (:func:`aggregate`), with the rule and
    with the simpler rule (:func:`translated_by_attachment`)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import ctjax

    h = load()
    d = np.load(DATA)
    n_parts, vp = len(h["parts"]), h["vertex_part"]
    res = {"parts": h["parts"], "identities": {}}
    for name, (weights, scale) in IDENTITIES.items():
        char = (h["neutral"] + sum(w * d["identity_deltas"][k].astype(np.float64) for k, w in weights.items())) * scale
        poses, ref = h["neutral"] + h["deltas"], char + h["deltas"]
        out = ctjax.deformation_transfer(h["neutral"], poses, char, h["tris"], solver="direct")
        simple = translated_by_attachment(h["neutral"], poses, char, h["tris"])
        row = {"ratio": aggregate(out, ref, h["deltas"], vp, n_parts).tolist(),
               "ratio_translated": aggregate(simple, ref, h["deltas"], vp, n_parts).tolist(),
               "stitch_drift_cm": stitch_drift(h, char, out, ref).tolist(),
               "stitch_drift_translated_cm": stitch_drift(h, char, simple, ref).tolist()}
        res["identities"][name] = {"weights": {str(k): float(w) for k, w in weights.items()}, "scale": scale, **row}
        print(f"{name}: done", file=sys.stderr, flush=True)
    return res


def translated_by_attachment(source_rest, poses, target_rest, tris):
    """DT as :func:`ctjax.deformation_transfer` (direct solver, default anchors), every floating part
    translated by its attachment alone (``riding=False``: it moves away from the start as its
    attachment vertices do, whether or not the source moves it with them)."""
    import jax.numpy as jnp

    from ctjax._pipelines.ct import cached_topology
    from ctjax._pipelines.dt import dt_apply
    from ctjax._solve.parts import attachment
    from ctjax._solve.system import PoissonSystem

    topo = cached_topology(tris, len(target_rest))
    system = PoissonSystem.assemble(jnp.asarray(target_rest), topo,
                                    attachment=attachment(target_rest, topo, riding=False))
    x, _ = dt_apply(system, jnp.asarray(source_rest), jnp.asarray(poses), jnp.asarray(target_rest), None,
                    jnp.asarray(1.0, jnp.float64), "direct")
    return np.asarray(x)


def stitch_drift(h, char, out, start):
    """``(P,)`` per part: the largest distance, over the 53 expressions, between where a vertex that
    shares its rest position with the surface its part is attached to lies relative to that surface
    vertex and where the source puts it, ``|(x_a − x_p) − (x0_a − x0_p)|`` (cm; NaN for a part that
    shares no position)."""
    from ctjax._pipelines.ct import cached_topology
    from ctjax._solve.parts import attachment

    att = attachment(char, cached_topology(h["tris"], len(char)))
    got = np.full(len(h["parts"]), np.nan)
    for v, p, a in zip(att.stitch_v, att.stitch_p, att.stitch_a):
        v, p, a = np.asarray(v), np.asarray(p), np.asarray(a)
        p, a = p[v == p], a[v == p]  # the shared vertices themselves
        drift = np.linalg.norm((out[:, a] - out[:, p]) - (start[:, a] - start[:, p]), axis=-1).max(0)
        for k in np.unique(h["vertex_part"][p]):
            got[k] = np.fmax(got[k], drift[h["vertex_part"][p] == k].max())
    return got


#: The floating parts compared with the simpler rule in ``--identities``.
FLOATING = ("eye_blend_left", "eye_blend_right", "eye_occlusion_left", "eye_occlusion_right", "lacrimal_fluid_left",
            "lacrimal_fluid_right", "eyelashes_left", "eyelashes_right", "teeth")


def identities_table(res) -> str:
    parts, ids = res["parts"], res["identities"]
    face = parts.index("face")
    lines = ["DT of the 53 expressions onto characters of several ICT identities: per part, the RMSE over all "
             "53 / the RMS source motion over all 53, divided by the face's (2 or less: within 2x of the face).", "",
             "| part | " + " | ".join(ids) + " |", "|---|" + "---:|" * len(ids),
             "| face (the ratio itself) | " + " | ".join(f"{v['ratio'][face]:.4f}" for v in ids.values()) + " |"]
    for p, name in enumerate(parts):
        if p == face or not np.isfinite(ids[next(iter(ids))]["ratio"][p]):
            continue
        lines.append(f"| {name} | " + " | ".join(f"{v['ratio'][p] / v['ratio'][face]:.2f}" for v in ids.values())
                     + " |")
    lines += ["", "The floating parts with the rule (each rides the surface it is attached to as much as the source "
              "moves it with it) and translated by their attachment alone (the simpler rule), the same scale "
              "(/ the face's ratio, which the two share):", "", "| part | placed by | " + " | ".join(ids) + " |",
              "|---|---|" + "---:|" * len(ids)]
    for name in FLOATING:
        p = parts.index(name)
        for key, label in (("ratio", "the rule"), ("ratio_translated", "translated by attachment (the simpler rule)")):
            lines.append(f"| {name} | {label} | " + " | ".join(f"{v[key][p] / v['ratio'][face]:.2f}"
                                                              for v in ids.values()) + " |")
    lines += ["", "At the stitch: the largest distance (cm, over the 53 expressions) between where a vertex that "
              "shares its rest position with the lid lies relative to that lid vertex and where the source puts "
              "it, with the rule / translated by attachment (the rule's remainder is in expressions where the part is "
              "held by a vertex the source leaves still: a held part is not placed):", "",
              "| part | " + " | ".join(ids) + " |", "|---|" + "---:|" * len(ids)]
    for p, name in enumerate(parts):
        if np.isfinite(ids[next(iter(ids))]["stitch_drift_cm"][p]):
            lines.append(f"| {name} | " + " | ".join(f"{v['stitch_drift_cm'][p]:.1e} / "
                                                     f"{v['stitch_drift_translated_cm'][p]:.3f}" for v in ids.values())
                         + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="output folder (default benchmarks/out, --save: benchmarks/results)")
    ap.add_argument("--save", action="store_true", help="write to the tracked benchmarks/results/")
    ap.add_argument("--picture", action="store_true", help="also render heads_mouth_open.png")
    ap.add_argument("--no-ct", action="store_true", help="DT only")
    ap.add_argument("--cg", action="store_true", help="also DT with solver='cg' on the pictured poses")
    ap.add_argument("--identities", action="store_true", help="only the per-part table over several identities")
    args = ap.parse_args(argv)
    if not DATA.exists():
        sys.exit(f"{DATA} not found")
    args.out = Path(args.out or HERE / ("results" if args.save else "out"))
    args.out.mkdir(parents=True, exist_ok=True)
    if args.identities:
        res = identities(args)
        text = identities_table(res)
        print(text)
        (args.out / "heads_identities.md").write_text(text)
        (args.out / "heads_identities.json").write_text(json.dumps(res))
        return
    res = run(args)
    text = table(res)
    print(text)
    (args.out / "heads.md").write_text(text)
    (args.out / "heads.json").write_text(json.dumps(res))


if __name__ == "__main__":
    main()
