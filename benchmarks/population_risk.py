"""How well the default's per-shape risk (``transfer(..., return_info=True).risk``) points an artist at
the shapes that come out worst against DT, on a population set already evaluated by
``population_eval.py`` (its cached per-character results hold each held-out test's risk).

    python benchmarks/population_risk.py --set design [--save]
    python benchmarks/population_risk.py --set validation [--save]

Per character, the flagged shapes are the riskiest tenth of its held-out tests (rounded up), as
``ctjax transfer`` lists them. Recall: of the tenth of its tests with the highest ratio to DT (its
worst against DT), the share flagged (a random flag gets 10 %). Precision: of the flagged, the share
worse than DT (more than 5 % and more than the floor, as in ``population_eval.py``), and the share
not better than DT (ratio ≥ 1). Both pooled over the set's characters.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def figures(results: list[dict]) -> dict:
    """Recall and precision of the riskiest tenth per character, pooled over ``results`` (one
    ``population_eval`` result of ``method='ctjax'`` per character, each with its ``risk``)."""
    from population_eval import FLOOR_CM, FLOOR_EYE_CM, RATIO

    hit = worst_n = flag_n = flag_worse = flag_not_better = worse_n = worse_flagged = 0
    for res in results:
        risk = np.asarray(res["risk"], np.float64)
        dt, err = np.asarray(res["dt"], np.float64), np.asarray(res["rmse"], np.float64)
        ratio = err / np.maximum(dt, 1e-300)
        worse = (err > RATIO * dt) & (err - dt > FLOOR_CM * res["eye_distance_cm"] / FLOOR_EYE_CM)
        k = max(1, math.ceil(0.1 * len(risk)))
        flagged = set(np.argsort(-risk, kind="stable")[:k].tolist())
        worst = set(np.argsort(-ratio, kind="stable")[:k].tolist())
        hit += len(flagged & worst)
        worst_n += len(worst)
        flag_n += len(flagged)
        flag_worse += int(sum(worse[i] for i in flagged))
        flag_not_better += int(sum(ratio[i] >= 1.0 for i in flagged))
        worse_n += int(worse.sum())
        worse_flagged += int(sum(worse[i] for i in flagged))
    return {"characters": len(results), "flagged": flag_n,
            "recall_of_worst_tenth": hit / max(worst_n, 1),
            "precision_worse": flag_worse / max(flag_n, 1), "precision_not_better": flag_not_better / max(flag_n, 1),
            "tests_worse": worse_n, "tests_worse_flagged": worse_flagged}


def main(argv=None) -> int:
    import population_eval

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--set", choices=("design", "validation"), required=True)
    p.add_argument("--save", action="store_true", help="write benchmarks/results/population_<set>_risk.json")
    a = p.parse_args(argv)
    src = population_eval.source_hash()
    paths = sorted((population_eval.cache_dir() / a.set).glob(f"*_ctjax_{src}.json"))
    results = [r for r in (json.loads(q.read_text()) for q in paths) if r.get("risk") is not None]
    fig = dict(figures(results), set=a.set, source=src)
    print(json.dumps(fig, indent=1))
    if a.save:
        (HERE / "results" / f"population_{a.set}_risk.json").write_text(json.dumps(fig, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
