"""Fit time of the default method (``CharacterTransfer.fit(...)``, ``method="ctjax"``, learning included)
on the ICT face and on the ICT head.

    python benchmarks/default_fit_time.py [--save]

- **face**: ``../shared/data/scenarios/ict_style_v1.npz`` (the ICT narrow face area, 6,706 vertices,
  4 training pairs);
- **head**: the ICT head of ``heads.py`` (26,719 vertices, 56 components), its five training poses
  transferred by DT and styled as there (``heads.styled``).

Each fit is timed cold (a fresh process's first fit: compilation included, what a user waits for) and
warm (the same fit again), wall clock and CPU time of the process, with the 1-minute load average
before and after: the machine may be shared, and a load above the core count stretches the wall
clock. Writes ``default_fit_time.json`` / ``.md`` to ``benchmarks/out/`` (``benchmarks/results/``
with ``--save``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
FACE = HERE.parent.parent / "shared" / "data" / "scenarios" / "ict_style_v1.npz"


def _timed(fn):
    load0 = os.getloadavg()[0]
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c, "load_before": load0,
                 "load_after": os.getloadavg()[0]}


def _fit_twice(rest, tris, rough, fine) -> dict:
    import ctjax

    def fit():
        return ctjax.CharacterTransfer.fit(rest, tris, rough, fine)

    model, cold = _timed(fit)
    _, warm = _timed(fit)
    return {"vertices": int(len(rest)), "pairs": int(len(rough)), "method": model.method, "cold": cold, "warm": warm}


def face() -> dict | None:
    if not FACE.exists():
        return None
    with np.load(FACE) as z:
        return dict(_fit_twice(z["rest"], z["triangles"], z["rough_train"], z["fine_train"]), character=FACE.name)


def head() -> dict | None:
    import heads

    if not heads.DATA.exists():
        return None
    import ctjax

    h = heads.load()
    idx = [h["names"].index(n) for n in heads.TRAIN]
    rough = ctjax.deformation_transfer(h["neutral"], h["neutral"] + h["deltas"][idx], h["char"], h["tris"],
                                       solver="direct")
    fine = heads.styled(h)[idx]
    return dict(_fit_twice(h["char"], h["tris"], np.asarray(rough), fine), character="ICT head (heads.py)")


def markdown(res: dict) -> str:
    lines = ["Fit time of the default method (`CharacterTransfer.fit`, learning included), "
             f"{os.cpu_count()} cores; load: the 1-minute load average before / after each fit.", "",
             "| character | vertices | pairs | cold wall (s) | cold CPU (s) | warm wall (s) | load |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for key in ("face", "head"):
        r = res.get(key)
        if r is None:
            continue
        c, w = r["cold"], r["warm"]
        lines.append(f"| {r['character']} | {r['vertices']:,} | {r['pairs']} | {c['wall_s']:.1f} | {c['cpu_s']:.1f} | "
                     f"{w['wall_s']:.1f} | {c['load_before']:.1f} / {w['load_after']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from _common import add_save_option, output_dir

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", choices=("face", "head"), help="time one character only")
    add_save_option(p)
    a = p.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    res = {}
    for key, fn in (("face", face), ("head", head)):
        if a.only in (None, key):
            res[key] = fn()
            print(key, json.dumps(res[key]), flush=True)
    out = output_dir(a)
    (out / "default_fit_time.json").write_text(json.dumps(res, indent=1) + "\n")
    md = markdown(res)
    (out / "default_fit_time.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
