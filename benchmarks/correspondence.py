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
    ap.add_argument("--png", help="also write the correspondence picture here")
    add_save_option(ap)
    args = ap.parse_args()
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


if __name__ == "__main__":
    main()
