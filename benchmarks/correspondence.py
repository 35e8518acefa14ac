"""Deformation Transfer across topologies on the ICT character (``ict_style_v1.npz``), remeshed.

The character's rest is remeshed (``tests/test_correspond.py::remesh``: subdivision, quadric decimation
to ~10K triangles, tangential smoothing; no vertex or triangle shared), its 68 landmarks move to the
nearest new vertex (two lip landmarks that share one keep the first), and the 52 single ICT
expressions are transferred through the marker correspondence. The reference is the same-topology DT
on the original character, resampled onto the remeshed surface by barycentric projection.

    python benchmarks/correspondence.py [--radius 0.25] [--average mean|polar]

Prints per-expression RMSE (cm), the mean, the mean as % of the inner eye-corner distance, the triangles
turned over where no matched source triangle is (both transfers), the triangles facing away from the
reference (the resampled same-topology DT) and from the reference surface under their corners, and
timings, and writes the same to ``benchmarks/out/correspondence.md`` (``benchmarks/results/`` with
``--save``). Needs the scenario in
``../shared`` and ``fast-simplification``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import add_save_option, output_dir, tee_to  # noqa: E402
from conftest import SCENARIO  # noqa: E402
from test_correspond import (  # noqa: E402
    away_from_reference_surface,
    introduced_flips,
    remesh,
    reversed_against_reference,
)

import ctjax  # noqa: E402
from ctjax._pipelines.correspond import correspond, deformation_transfer_corresponded  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--radius", type=float, default=0.25)
    ap.add_argument("--average", choices=("mean", "polar"), default="mean")
    ap.add_argument("--png", help="also write the correspondence picture here (with --heads: the heads' picture)")
    ap.add_argument("--heads", action="store_true", help="whole heads across topologies instead of the face")
    add_save_option(ap)
    args = ap.parse_args()
    if args.heads:
        with tee_to(output_dir(args) / "correspondence_heads.md"):
            run_heads(args)
        return
    with tee_to(output_dir(args) / "correspondence.md"):
        run(args)


def run(args) -> None:
    d = np.load(SCENARIO)
    src, tris = d["source_rest"].astype(np.float64), d["triangles"].astype(np.int64)
    rest, lm = d["rest"].astype(np.float64), d["landmarks"]
    t0 = time.perf_counter()
    q, f, face, bary, dropped = remesh(rest, tris)
    t_remesh = time.perf_counter() - t0
    _, near = cKDTree(q).query(rest[lm])
    _, first = np.unique(near, return_index=True)
    first = np.sort(first)
    t0 = time.perf_counter()
    c = correspond(src, tris, q, f, np.stack([lm[first], near[first]], 1), radius=args.radius)
    t_corr = time.perf_counter() - t0
    names = [str(n) for n in d["test_names"]]
    single = [i for i, n in enumerate(names) if n.startswith("single:")]
    poses = d["source_test"][single].astype(np.float64)
    t0 = time.perf_counter()
    same = ctjax.deformation_transfer(src, poses, rest, tris)
    t_same = time.perf_counter() - t0
    truth = np.einsum("vk,nvkc->nvc", bary, same[:, tris[face]])
    t0 = time.perf_counter()
    out = deformation_transfer_corresponded(src, poses, q, f, c, average=args.average)
    t_dt = time.perf_counter() - t0
    t0 = time.perf_counter()
    fixed, _, rep = deformation_transfer_corresponded(src, poses, q, f, c, average=args.average, repair_flips=True,
                                                      return_info=True)
    t_fix = time.perf_counter() - t0
    t0 = time.perf_counter()
    same_fixed, _, rep_same = ctjax.deformation_transfer(src, poses, rest, tris, repair_flips=True, return_info=True)
    t_same_fix = time.perf_counter() - t0
    rmse_fixed = np.sqrt(np.mean(np.sum((fixed - truth) ** 2, -1), -1))
    flips_fixed = introduced_flips(fixed, q, f, poses, src, tris, c.pairs)
    flips_same_fixed = introduced_flips(same_fixed, rest, tris, poses, src, tris,
                                        np.stack([np.arange(len(tris))] * 2, 1))
    away_fixed = away_from_reference_surface(fixed, same, tris, face, f)
    rmse = np.sqrt(np.mean(np.sum((out - truth) ** 2, -1), -1))
    motion = np.sqrt(np.mean(np.sum((truth - q) ** 2, -1), -1))
    flips = introduced_flips(out, q, f, poses, src, tris, c.pairs)
    flips_same = introduced_flips(same, rest, tris, poses, src, tris, np.stack([np.arange(len(tris))] * 2, 1))
    flips_ref = reversed_against_reference(out, truth, f)
    away = away_from_reference_surface(out, same, tris, face, f)
    away_ref = away_from_reference_surface(truth, same, tris, face, f)
    eye = np.linalg.norm(rest[lm[39]] - rest[lm[42]])
    cov = c.coverage()
    print(f"target: {len(q)} vertices, {len(f)} triangles ({dropped} dropped); source {len(src)} / {len(tris)}; "
          f"{len(first)} markers; remesh {t_remesh:.1f} s")
    print(f"correspondence {t_corr:.2f} s (stage 1 {c.stats['stage1_s']:.2f}, stage 2 {c.stats['stage2_s']:.2f}, "
          f"pairs {c.stats['pairs_s']:.2f}); radius {args.radius}; coverage {100 * cov.fraction:.1f} % direct, "
          f"{len(c.pairs)} pairs, max {cov.counts.max()} per target; folded source triangles: stage 1 "
          f"{c.stats['flipped_stage1']}, final {c.stats['flipped_final']}; final mean distance "
          f"{c.stats['closest_steps'][-1]['mean_distance']:.2e} cm")
    print(f"DT through it {t_dt:.1f} s for 52 poses (same-topology DT {t_same:.1f} s), average={args.average}; "
          f"with the flip repair {t_fix:.1f} s ({int(np.sum(rep.rounds > 0))} poses re-solved, at most "
          f"{rep.rounds.max()} rounds, {rep.tilted.sum()} gradients tilted; same-topology {t_same_fix:.1f} s)\n")
    print("| expression | RMSE (cm) | motion RMS (cm) | flips vs rest | same-topology flips vs rest | "
          "reversed vs reference | away from reference surface | resampled reference away from it | "
          "repaired: RMSE (cm) | repaired: flips vs rest | repaired: away from reference surface | "
          "repaired same-topology: flips vs rest |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for i, k in enumerate(single):
        print(f"| {names[k][7:]} | {rmse[i]:.4f} | {motion[i]:.4f} | {flips[i]} | {flips_same[i]} | {flips_ref[i]} | "
              f"{away[i]} | {away_ref[i]} | {rmse_fixed[i]:.4f} | {flips_fixed[i]} | {away_fixed[i]} | "
              f"{flips_same_fixed[i]} |")
    print(f"| **mean** | **{rmse.mean():.4f}** | {motion.mean():.4f} | {flips.sum()} | {flips_same.sum()} | "
          f"{flips_ref.sum()} | {away.sum()} | {away_ref.sum()} | **{rmse_fixed.mean():.4f}** | {flips_fixed.sum()} | "
          f"{away_fixed.sum()} | {flips_same_fixed.sum()} |")
    print("\nflips vs rest: triangles turned > 90° from their rest normal where no matched source triangle is "
          "(sums over the poses); reversed vs reference: triangles facing > 90° away from the same triangle "
          "in the resampled same-topology DT; away from reference surface: facing > 90° away from the "
          "same-topology DT's surface under each of the triangle's three corners; repaired: "
          "`repair_flips=True` (ctjax._pipelines.flips), RMSE still against the plain same-topology DT")
    print(f"\nmean RMSE {rmse.mean():.4f} cm = {100 * rmse.mean() / eye:.2f} % of the inner eye-corner distance "
          f"({eye:.2f} cm); max {rmse.max():.4f} ({names[single[int(np.argmax(rmse))]]}); with the flip repair "
          f"{rmse_fixed.mean():.4f} cm = {100 * rmse_fixed.mean() / eye:.2f} %, max {rmse_fixed.max():.4f}")
    if args.png:
        c.render(args.png)



# ---------------------------------------------------------------- whole heads across topologies

HEAD_EXPRESSIONS = None  # all 53


def head_character():
    """The ICT head reshaped to another identity (``benchmarks/heads.py``'s character): source rest,
    triangles, character rest, expression deltas and names, per-vertex part names, landmarks."""
    from heads import DATA, load

    h = load()
    d = np.load(DATA)
    names = np.array(h["parts"])
    return dict(src=h["neutral"], tris=h["tris"].astype(np.int64), char=h["char"], deltas=h["deltas"],
                expressions=h["names"], labels=names[h["vertex_part"]], landmarks=d["landmarks"])


def _components(tris, n):
    from ctjax._geometry.closest import components

    return components(np.asarray(tris, np.int64), n)


def _compact(v, f, labels):
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    new = np.cumsum(used) - 1
    return v[used], new[f].astype(np.int64), labels[used]


def _labels_from(v, f, char, tris, labels):
    """Per-vertex part names of a remeshed head: each new component comes from the original component
    most of its vertices are nearest to, and each vertex takes the name of its nearest vertex there."""
    n0, comp0 = _components(tris, len(char))
    n, comp = _components(f, len(v))
    from_comp = comp0[cKDTree(char).query(v)[1]]
    lab = np.empty(len(v), dtype=labels.dtype)
    for k in range(n):
        mine = np.flatnonzero(comp == k)
        k0 = np.bincount(from_comp[mine]).argmax()
        orig = np.flatnonzero(comp0 == k0)
        lab[mine] = labels[orig[cKDTree(char[orig]).query(v[mine])[1]]]
    return lab


def decimated_head(char, tris, labels, reduction=0.5):
    """Quadric decimation of the whole head to ``1 - reduction`` of its triangles (fast-simplification),
    with per-vertex part names (:func:`_labels_from`)."""
    import fast_simplification

    v, f = fast_simplification.simplify(char, tris, reduction)
    v, f = np.asarray(v, np.float64), np.asarray(f, np.int64)
    lab = _labels_from(v, f, char, tris, labels)
    return _compact(v, f, lab)


def _ray_distances(origin, dirs, tri_pts):
    """Per ray from ``origin`` along ``dirs`` ``(R, 3)``: the farthest distance at which it meets a
    triangle of ``tri_pts`` ``(T, 3, 3)`` (Möller–Trumbore, every ray against every triangle; 0: none)."""
    e1, e2 = tri_pts[:, 1] - tri_pts[:, 0], tri_pts[:, 2] - tri_pts[:, 0]
    p = np.cross(dirs[:, None], e2[None])
    det = np.einsum("rtc,tc->rt", p, e1)
    ok = np.abs(det) > 1e-14
    inv = 1.0 / np.where(ok, det, 1.0)
    s = origin - tri_pts[:, 0]
    u = np.einsum("rtc,tc->rt", p, s) * inv
    q = np.cross(s, e1)
    v = np.einsum("rc,tc->rt", dirs, q) * inv
    t = np.einsum("tc,tc->t", e2, q)[None] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(hit, t, 0.0).max(1)


def _uv_sphere_on(points, tris, count=(16, 32)):
    """A UV sphere (trimesh) centred in the part's bounding box, each vertex moved along its ray from
    the centre onto the farthest point where the ray meets the part's surface (the sphere's
    triangles with a corner whose ray misses it are left out)."""
    import trimesh

    centre = 0.5 * (points.min(0) + points.max(0))
    s = trimesh.creation.uv_sphere(radius=1.0, count=list(count))
    dirs = np.asarray(s.vertices, np.float64)
    dist = _ray_distances(centre, dirs, points[tris])
    faces = np.asarray(s.faces, np.int64)
    faces = faces[(dist[faces] > 0).all(1)]  # an open shell: the sphere's triangles over it only
    v, f, _ = _compact(centre + dirs * dist[:, None], faces, np.zeros(len(dirs)))
    return v, f


def replaced_parts_head(char, tris, labels, teeth_keep=0.3):
    """The decimated head with another topology for two parts: every eyeball component replaced by a
    UV sphere on its surface, every tooth decimated on its own to ``teeth_keep`` of its triangles."""
    import fast_simplification

    v, f, lab = decimated_head(char, tris, labels)
    n, comp = _components(f, len(v))
    n0, comp0 = _components(tris, len(char))
    verts, faces, labs = [], [], []
    off = 0
    for k in range(n):
        keep = comp == k
        names, cnt = np.unique(lab[keep], return_counts=True)
        name = names[np.argmax(cnt)]
        fk = f[keep[f[:, 0]]]
        idx = np.full(len(v), -1)
        idx[np.flatnonzero(keep)] = np.arange(keep.sum())
        pv, pf = v[keep], idx[fk]
        if str(name).startswith("eyeball"):
            # the original shell this component came from, sampled as a UV sphere
            k0 = np.bincount(comp0[cKDTree(char).query(pv)[1]]).argmax()
            m0 = comp0 == k0
            i0 = np.full(len(char), -1)
            i0[np.flatnonzero(m0)] = np.arange(m0.sum())
            pv, pf = _uv_sphere_on(char[m0], i0[tris[m0[tris[:, 0]]]])
        elif name == "teeth":
            k0 = np.bincount(comp0[cKDTree(char).query(pv)[1]]).argmax()
            m0 = comp0 == k0
            i0 = np.full(len(char), -1)
            i0[np.flatnonzero(m0)] = np.arange(m0.sum())
            pv, pf = fast_simplification.simplify(char[m0], i0[tris[m0[tris[:, 0]]]], 1 - teeth_keep)
            pv, pf = np.asarray(pv, np.float64), np.asarray(pf, np.int64)
        verts.append(pv)
        faces.append(pf + off)
        labs.append(lab[keep] if pv is v or len(pv) == keep.sum() and np.array_equal(pv, v[keep])
                    else np.full(len(pv), name, dtype=lab.dtype))
        off += len(pv)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labs)


def missing_part_head(char, tris, labels, part="teeth"):
    """The decimated head without one part (by default the teeth)."""
    v, f, lab = decimated_head(char, tris, labels)
    keep = lab[f[:, 0]] != part
    return _compact(v, f[keep], lab)


def _surface_distance(points, verts, tris, k=16):
    """Distance of each point ``(N, 3)`` to the surface ``(verts, tris)``."""
    from ctjax._geometry.closest import closest_point_on_triangles

    tree = cKDTree(verts[tris].mean(1))
    kk = min(k, len(tris))
    _, cand = tree.query(points, k=kk)
    q, _ = closest_point_on_triangles(points[:, None], verts[tris[np.asarray(cand).reshape(len(points), kk)]])
    return np.sqrt(np.min(np.sum((q - points[:, None]) ** 2, -1), 1))


def head_metrics(out, v, lab, ref, char, tris, labels, eye):
    """Per part of the target: the rest floor, the RMS distance to the reference's deformed surface of
    that part and the RMS displacement difference at the nearest character vertex of that part, all
    in % of ``eye``; over all poses."""
    rows = {}
    for name in np.unique(lab):
        tv = np.flatnonzero(lab == name)
        rv = np.flatnonzero(labels == name)
        if not rv.size:
            continue
        rt = tris[np.isin(tris[:, 0], rv)]
        near = rv[cKDTree(char[rv]).query(v[tv])[1]]
        floor = np.sqrt(np.mean(_surface_distance(v[tv], char, rt) ** 2))
        dist = np.sqrt(np.mean([np.mean(_surface_distance(o[tv], r, rt) ** 2) for o, r in zip(out, ref)]))
        disp = np.sqrt(np.mean(np.sum(((out[:, tv] - v[tv]) - (ref[:, near] - char[near])) ** 2, -1)))
        motion = np.sqrt(np.mean(np.sum((ref[:, near] - char[near]) ** 2, -1)))
        rows[str(name)] = {"vertices": int(tv.size), "floor": 100 * floor / eye, "distance": 100 * dist / eye,
                           "displacement": 100 * disp / eye, "motion": 100 * motion / eye}
    return rows


def procrustes_residuals(rest, poses, tris, labels, part="teeth"):
    """Per component of ``part`` and pose: the Procrustes RMS residual over the component's size ``(K, n)``."""
    n, comp = _components(tris, len(rest))
    comps = [k for k in range(n) if (comp == k).any() and labels[comp == k][0] == part]

    def resid(a, b):
        ac, bc = a - a.mean(0), b - b.mean(0)
        u, _, vt = np.linalg.svd(ac.T @ bc)
        r = (u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt).T
        return np.sqrt(((ac @ r.T - bc) ** 2).sum(1).mean()) / np.linalg.norm(np.ptp(a, 0))

    return np.array([[resid(rest[comp == c], p[comp == c]) for c in comps] for p in poses]).reshape(len(poses), -1)


def run_heads(args) -> None:
    from ctjax._pipelines.correspond import parts_summary

    h = head_character()
    src, tris, char, labels = h["src"], h["tris"], h["char"], h["labels"]
    lm = h["landmarks"]
    eye = float(np.linalg.norm(char[lm[39]] - char[lm[42]]))
    poses = src[None] + h["deltas"]
    heads = [("decimated to half", decimated_head), ("eyeballs as UV spheres, teeth at 30 %", replaced_parts_head),
             ("decimated, without teeth", missing_part_head)]
    results, ref = [], None
    for title, make in heads:
        v, f, lab = make(char, tris, labels)
        skin = np.flatnonzero(lab == "face")
        near = skin[cKDTree(v[skin]).query(char[lm])[1]]
        _, first = np.unique(near, return_index=True)
        first = np.sort(first)
        markers = np.stack([lm[first], near[first]], 1)
        t0, c0 = time.perf_counter(), time.process_time()
        c = correspond(src, tris, v, f, markers, source_parts=labels, target_parts=lab)
        t_corr, c_corr = time.perf_counter() - t0, time.process_time() - c0
        t0, c0 = time.perf_counter(), time.process_time()
        out, _, rep = deformation_transfer_corresponded(src, poses, v, f, c, repair_flips=True, return_info=True)
        t_dt, c_dt = time.perf_counter() - t0, time.process_time() - c0
        if ref is None:
            t0 = time.perf_counter()
            ref = ctjax.deformation_transfer(src, poses, char, tris)
            t_ref = time.perf_counter() - t0
        flips = introduced_flips(out, v, f, poses, src, tris, c.pairs)
        eyes = np.isin(lab, ["eyeball_left", "eyeball_right"])
        still = float(np.abs(out[:, eyes] - v[eyes]).max()) if eyes.any() else float("nan")
        rig_src = procrustes_residuals(src, poses, tris, labels)
        rig_tgt = procrustes_residuals(v, out, f, lab)
        rows = head_metrics(out, v, lab, ref, char, tris, labels, eye)
        res = dict(title=title, v=len(v), f=len(f), markers=len(markers), t_corr=t_corr, t_dt=t_dt,
                   cpu=c_corr + c_dt, cold=not results,
                            stats=c.stats, lines=parts_summary(c), flips=int(flips.sum()),
                            flips_before=int(rep.before.sum()), still=still, rows=rows,
                   rig=(float(rig_src.max()), float(rig_tgt.max()) if rig_tgt.size else float("nan")))
        if not results:
            print(f"# Whole heads across topologies\n\nsource: the ICT head ({len(src)} vertices, {len(tris)} "
                  f"triangles, 56 components); character: the ICT head reshaped to another identity, then "
                  f"remeshed; markers: the 68 face landmarks at their nearest target face vertex; {len(poses)} "
                  f"expressions; reference: the same-topology DT onto the unremeshed character ({t_ref:.1f} s); "
                  f"lengths in % of the character's inner eye-corner distance ({eye:.2f} cm); machine shared "
                  f"(2 cores, load {os.getloadavg()[0]:.1f} at the start)\n")
        results.append(res)
        print_head(res, len(poses))
        if args.png and make is decimated_head:
            head_picture(src, tris, labels, poses[h["expressions"].index("jawOpen")], v, f, lab,
                         out[h["expressions"].index("jawOpen")], args.png)


def print_head(r, n_poses) -> None:
    s = r["stats"]
    cold = " (cold: the first in the process)" if r["cold"] else ""
    print(f"## {r['title']}: {r['v']} vertices, {r['f']} triangles, {s['target_components']} components\n")
    print(f"correspondence {r['t_corr']:.1f} s (skin stages {s['stage1_s'] + s['stage2_s']:.1f}, parts "
          f"{s['parts_s']:.1f}, pairs {s['pairs_s']:.1f}) + DT of {n_poses} expressions with the flip repair "
          f"{r['t_dt']:.1f} s = **{r['t_corr'] + r['t_dt']:.1f} s** wall{cold}, "
          f"{r['cpu']:.1f} s CPU; eyeballs move at most {r['still']:.1e} cm; "
          f"teeth Procrustes residual / size, worst: source {r['rig'][0]:.1e}, target {r['rig'][1]:.1e}; "
          f"triangles turned over where no source triangle is: {r['flips_before']} before the repair, "
          f"{r['flips']} after\n")
    print("parts: " + "; ".join(r["lines"]) + "\n")
    print("| part | vertices | rest floor % | distance to reference surface % | displacement difference % | "
          "reference motion RMS % |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, row in r["rows"].items():
        print(f"| {name} | {row['vertices']} | {row['floor']:.3f} | {row['distance']:.3f} | "
              f"{row['displacement']:.3f} | {row['motion']:.2f} |")
    print(flush=True)


def head_picture(src, tris, labels, src_pose, v, f, lab, out_pose, path):
    """The source head and the remeshed character head side by side in one pose, parts coloured; below,
    the same without the skin (face, head and neck, sockets), so that the inner parts show."""
    from matplotlib.figure import Figure

    from ctjax._base.render import _draw_mesh, _limits, _save

    palette = {"face": (0.85, 0.75, 0.68), "head_and_neck": (0.80, 0.70, 0.63), "mouth_socket": (0.75, 0.45, 0.45),
               "eye_socket_left": (0.7, 0.55, 0.5), "eye_socket_right": (0.7, 0.55, 0.5),
               "gums_and_tongue": (0.85, 0.35, 0.40), "teeth": (0.97, 0.95, 0.85), "eyeball_left": (0.35, 0.55, 0.9),
               "eyeball_right": (0.35, 0.75, 0.55), "eyelashes_left": (0.15, 0.15, 0.15),
               "eyelashes_right": (0.15, 0.15, 0.15)}
    skin = ("face", "head_and_neck", "eye_socket_left", "eye_socket_right")
    tilt = np.radians(10.0)
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    panels = [("source (ICT head)", src_pose, tris, labels), (f"character, {len(v)} vertices (DT)", out_pose, f, lab)]
    fig = Figure(figsize=(8, 8.4), dpi=110)
    fig.patch.set_facecolor("white")
    lim = _limits([p[1] @ rot.T for p in panels])
    inner = [p[1][~np.isin(p[3], skin)] @ rot.T for p in panels]
    lim_in = _limits(inner)
    for i, (title, x, t, lb) in enumerate(panels):
        xr = x @ rot.T
        tl = lb[t[:, 0]]
        rgb = np.array([palette.get(str(n), (0.6, 0.6, 0.75)) for n in tl])
        ax = fig.add_subplot(2, 2, 1 + i)
        _draw_mesh(ax, xr, t, rgb, lim)
        ax.set_title(f"{title}, jawOpen", fontsize=9)
        keep = ~np.isin(tl, skin + ("mouth_socket",))
        ax = fig.add_subplot(2, 2, 3 + i)
        _draw_mesh(ax, xr, t[keep], rgb[keep], lim_in)
        ax.set_title("without the skin", fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.95, bottom=0.01, wspace=0.02, hspace=0.08)
    return _save(fig, path)


if __name__ == "__main__":
    main()
