"""Whole heads (issue #17): DT and CT of the 53 ICT expressions onto a character made from the ICT
identity model, with teeth, tongue, eyes and lashes; per-part errors, rigidity, speed and memory.

The character is ``neutral + Σ_k w_k identity_deltas[k]`` (modes 0-3, weights ``W_ID``); the
reference for expression ``j`` is ``character + expression_deltas[j]`` (ICT's own answer: its
expressions do not depend on identity). Per part and expression the RMSE against it is divided by
the part's RMS source motion; a part counts as moving in an expression when that motion is above
``MOVING`` cm.

CT: a styled head made from the reference (each vertex's expression motion scaled by a gain that
grows towards the jaw; a component's gain is its centroid's, so parts stay nearly rigid), 5
training pairs, fitted on the DT outputs and transferring all 53.

    python benchmarks/heads.py [--out DIR] [--save] [--picture] [--cg] [--no-ct]

Writes ``heads.md`` and ``heads.json`` to ``benchmarks/out/`` (``--save``: ``benchmarks/results/``).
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
    eyes = np.isin(vp, [h["parts"].index("eyeball_left"), h["parts"].index("eyeball_right")])
    res["eyeball_max_motion_cm"] = float(np.abs(dt_out[:, eyes] - tgt[eyes]).max())
    labels = np.asarray(cached_topology(tris, len(src)).components)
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
        model, wf, cf = timed(lambda: ctjax.CharacterTransfer.fit(tgt, tris, dt_out[idx], fine_all[idx]))
        ct_out, wt0, ct0 = timed(lambda: np.asarray(model.transfer(dt_out)))
        ct_out, wt, ct = timed(lambda: np.asarray(model.transfer(dt_out)))
        from ctjax._base.metrics import part_rmse

        res["ct"] = {"fit_s": wf, "transfer_cold_s": wt0, "transfer_warm_s": wt, "transfer_warm_cpu_s": ct,
                     "ms_per_shape": 1000 * wt / len(dt_out), "regions": int(model.n_regions),
                     "rmse_ct": part_rmse(ct_out, fine_all, vp, n_parts).tolist(),
                     "rmse_dt": part_rmse(dt_out, fine_all, vp, n_parts).tolist(), "train": list(TRAIN)}
        res["ct"]["eyeball_max_motion_cm"] = float(np.abs(ct_out[:, eyes] - tgt[eyes]).max())
    res["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    if args.picture:
        picture(h, dt_out, ref, args.out)
    return res


def picture(h, out, ref, folder):
    from ctjax._base.render import render_error_maps

    """The mouth (within 4 cm of the upper-lip centre, vertex 0, in the front view), head and neck left
    out: lips, teeth, gums and tongue."""
    near = np.linalg.norm(h["char"][:, :2] - h["char"][0, :2], axis=1) < 4.0
    keep = near & (h["vertex_part"] != h["parts"].index("head_and_neck"))
    tris = h["tris"][keep[h["tris"]].all(1)]
    used = np.unique(tris)
    tris = np.searchsorted(used, tris)  # the kept vertices only, so that the panels frame the mouth
    idx = [h["names"].index(n) for n in PICTURE] if len(out) == len(h["names"]) else list(range(len(out)))
    render_error_maps(Path(folder) / "heads_mouth_open.png", tris, ref[idx][:, used], {"DT": out[idx][:, used]},
                      row_titles=list(PICTURE))


def table(res) -> str:
    parts, names = res["parts"], res["expressions"]
    ratio = np.array(res["ratio"], dtype=float)
    face = ratio[:, parts.index("face")]
    lines = [f"ICT head: {res['vertices']} vertices, {res['triangles']} triangles, {len(parts)} parts; DT of "
             f"{len(names)} expressions onto the character (identity modes {sorted(W_ID)}).", "",
             "| part | expressions moving | median ratio | max ratio | face's median (same) | median / face's "
             "| expressions > 2x face's |", "|---|---:|---:|---:|---:|---:|---:|"]
    for p, name in enumerate(parts):
        m = np.isfinite(ratio[:, p])
        if not m.any():
            lines.append(f"| {name} | 0 | — | — | — | — | — |")
            continue
        med, fmed = np.median(ratio[m, p]), np.median(face[m])
        over = int(np.sum(ratio[m, p] > 2 * face[m]))
        lines.append(f"| {name} | {m.sum()} | {med:.4f} | {ratio[m, p].max():.4f} | {fmed:.4f} | {med / fmed:.2f} "
                     f"| {over} |")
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
        lines.append(f"| CT transfer 53 ({t['regions']} regions) | {t['transfer_cold_s']:.1f} | "
                     f"{t['transfer_warm_s']:.1f} | {t['transfer_warm_cpu_s']:.1f} |")
        cg = f"CG − direct: {c['max_diff_to_direct_cm']:.1e} cm. " if c else ""
        lines += ["", f"CT fit {t['fit_s']:.1f} s; transfer {t['ms_per_shape']:.0f} ms per blendshape (warm). "
                  f"{cg}Peak RSS {res['peak_rss_gb']:.2f} GB (after DT: {res['peak_rss_gb_after_dt']:.2f}).", "",
                  f"CT against the styled head (5 pairs: {', '.join(t['train'])}), RMSE (cm) per part, mean over the "
                  "53 expressions:", "", "| part | DT | CT |", "|---|---:|---:|"]
        for p, name in enumerate(parts):
            lines.append(f"| {name} | {np.mean(np.array(t['rmse_dt'])[:, p]):.4f} | "
                         f"{np.mean(np.array(t['rmse_ct'])[:, p]):.4f} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=None, help="output folder (default benchmarks/out, --save: benchmarks/results)")
    ap.add_argument("--save", action="store_true", help="write to the tracked benchmarks/results/")
    ap.add_argument("--picture", action="store_true", help="also render heads_mouth_open.png")
    ap.add_argument("--no-ct", action="store_true", help="DT only")
    ap.add_argument("--cg", action="store_true", help="also DT with solver='cg' on the pictured poses")
    args = ap.parse_args(argv)
    if not DATA.exists():
        sys.exit(f"{DATA} not found")
    args.out = Path(args.out or HERE / ("results" if args.save else "out"))
    args.out.mkdir(parents=True, exist_ok=True)
    res = run(args)
    text = table(res)
    print(text)
    (args.out / "heads.md").write_text(text)
    (args.out / "heads.json").write_text(json.dumps(res))


if __name__ == "__main__":
    main()
