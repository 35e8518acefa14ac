"""Time the procedural demo faces and the full-size error-map picture (the wall-clock checks that used
to be asserts in ``tests/test_facegen.py`` and ``tests/test_render.py``): prints a table.

    python benchmarks/generation.py [--repeats N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main(argv=None) -> dict[str, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="runs per row; the best is reported")
    args = p.parse_args(argv)

    from ctjax._base.render import render_error_maps
    from ctjax._demo import facegen as fg

    big = fg.make_character_rig(0)
    idx = [big.names.index("jawOpen"), big.names.index("mouthFunnel")]
    with tempfile.TemporaryDirectory() as d:
        rows = {
            "make_source_rig(3) + make_character_rig(3)": _best(
                lambda: (fg.make_source_rig(3), fg.make_character_rig(3)), args.repeats),
            f"render_error_maps, 2 shapes x 2 panels, {len(big.rest)} vertices": _best(
                lambda: render_error_maps(Path(d) / "big.png", big.triangles, big.shapes[idx],
                                          {"DT": big.shapes[idx] * 1.01}), args.repeats),
        }
    print("| step | best of %d (s) |\n|---|---:|" % args.repeats)
    for name, s in rows.items():
        print(f"| {name} | {s:.3f} |")
    return rows


if __name__ == "__main__":
    main()
