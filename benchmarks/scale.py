"""Throughput of the sharded transfer (``model.transfer(..., sharding="auto")``) against device count.

    python benchmarks/scale.py                              # 1, 2, 4 simulated CPU devices, CG, 32 shapes
    python benchmarks/scale.py --devices 1 2 4 8 --shapes 64 --solvers cg direct --repeats 5

Each device count runs in its own subprocess with ``XLA_FLAGS=--xla_force_host_platform_device_count=N``
(the flag must be set before JAX starts), all in one run of this script, on the coarse generated demo
face (``ctjax.make_demo_scenario(resolution="coarse")``, 1,581 vertices, 16 automatic regions, 4
training pairs); the inputs are its rough test shapes repeated to ``--shapes``. Per device count and
solver: compile (first call − median), the median time of one batch over ``--repeats`` calls after
the warm-up, blendshapes per second and the ratio to one device; a row "1 (unsharded)" is
``model.transfer`` without ``sharding`` (one device, the plain path) as the overhead reference.

Simulated CPU devices share the machine's cores (2 here), so no speed-up is expected: on CPU this is
a correctness and overhead check (the result of every device count is compared with the unsharded
one, ``max |Δ|``). On a machine with N accelerators the same script measures the real scaling
(drop the ``XLA_FLAGS`` device count: ``--real``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_save_option, output_dir  # noqa: E402

WORKER_TIMEOUT_S = 300  # a worker seen hung (jaxlib 0.10.2, simulated devices) is killed and reported


def _timed(fn, repeats: int):
    """``(result, first call (s), median of the next ``repeats`` calls (s))``."""
    import jax
    import numpy as np

    t0 = time.perf_counter()
    res = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return res, first, float(np.median(times))


def worker(n_devices: int, n_shapes: int, solvers: list[str], repeats: int, resolution: str, unsharded: bool) -> dict:
    import jax
    import numpy as np

    import ctjax

    assert jax.device_count() == n_devices, (jax.device_count(), n_devices)
    scen = ctjax.make_demo_scenario(resolution=resolution, n_mixes=2)
    model = ctjax.CharacterTransfer.fit(scen.rest, scen.triangles, scen.rough_train, scen.fine_train)
    x = np.concatenate([scen.rough_test] * (-(-n_shapes // len(scen.rough_test))))[:n_shapes]
    out = {"devices": n_devices, "vertices": int(scen.rest.shape[0]), "regions": model.n_regions, "shapes": n_shapes,
           "rows": []}

    def timed(fn):
        res, first, med = _timed(fn, repeats)
        return np.asarray(res), dict(compile_s=max(first - med, 0.0), batch_s=med, shapes_per_s=n_shapes / med)

    for solver in solvers:
        ref, row = timed(lambda: model.transfer(x, solver=solver))  # the plain path: one device, NumPy out
        if unsharded:
            out["rows"].append(dict(row, solver=solver, mode="unsharded", max_diff=0.0))
        res, row = timed(lambda: model.transfer(x, solver=solver, sharding="auto"))
        out["rows"].append(dict(row, solver=solver, mode="sharded", max_diff=float(np.max(np.abs(res - ref)))))
    return out


def vertex_worker(n_devices: int, mesh_name: str, n_shapes: int, repeats: int) -> dict:
    """One mesh's vertices split over the devices (``ctjax._scale.shard.transfer_vertex_sharded``, CG) against
    the plain one-device ``transfer_jax`` on the same coefficients: time per batch, per-device memory
    of the compiled program (XLA's ``memory_analysis``), max |Δ|."""
    import jax
    import numpy as np

    import ctjax
    from ctjax._scale import shard as _shard

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _speeddata import make_data

    d = make_data(mesh_name, n_inputs=n_shapes)
    model = ctjax.CharacterTransfer.fit(d["rest"], d["triangles"], d["rough_train"], d["fine_train"])
    x = d["rough_test"][:n_shapes]
    c = np.asarray(model.transfer(x, solver="cg", return_info=True)[1].coefficients)

    plain = jax.jit(lambda m, a, cc: m.transfer_jax(a, cc, solver="cg")[0])
    ref, _, t_plain = _timed(lambda: plain(model, jax.numpy.asarray(x), jax.numpy.asarray(c)), repeats)
    sm = _shard.vertex_sharded(model)
    out, _, t_sh = _timed(lambda: _shard.transfer_vertex_sharded(sm, x, c), repeats)
    mem = _shard._vertex_program(out.sharding.mesh, "vertex", sm.rest.shape[0], sm.system.topology.triangles.shape[0],
                                 None).lower(sm, jax.device_put(x, out.sharding),
                                                   jax.device_put(c, _shard._replicated(out.sharding.mesh)))
    mem = mem.compile().memory_analysis()
    mem_plain = plain.lower(model, x, c).compile().memory_analysis()
    mb = lambda m: (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 1e6  # noqa: E731
    return {"devices": n_devices, "vertices": int(d["rest"].shape[0]), "shapes": n_shapes, "plain_s": t_plain,
            "sharded_s": t_sh, "plain_mb": mb(mem_plain), "sharded_mb": mb(mem),
            "max_diff": float(np.max(np.abs(np.asarray(out) - np.asarray(ref)))),
            "span": len(out.sharding.device_set)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--shapes", type=int, default=32, help="blendshapes per batch (default 32)")
    ap.add_argument("--solvers", nargs="+", default=["cg"], choices=["cg", "direct"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolution", default="coarse", help="demo face resolution (default coarse: 1,581 vertices)")
    ap.add_argument("--real", action="store_true", help="real devices: do not simulate CPU devices")
    ap.add_argument("--json", metavar="FILE",
                    help="the JSON file to write (default scale.json, or scale_vertex.json with --vertex, in "
                         "benchmarks/out/; benchmarks/results/ with --save)")
    add_save_option(ap)
    ap.add_argument("--vertex", metavar="MESH", help="instead: split one mesh's vertices over the devices "
                    "(CG), e.g. full_sub2 (148,402 vertices) or narrow; --shapes inputs (4 used in docs/scale.md)")
    ap.add_argument("--timeout", type=float, default=WORKER_TIMEOUT_S, help="seconds per device count before "
                    f"its worker is killed and reported hung (default {WORKER_TIMEOUT_S})")
    ap.add_argument("--worker", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is None and args.json is None:
        args.json = str(output_dir(args) / ("scale_vertex.json" if args.vertex else "scale.json"))

    if args.worker is not None and args.vertex:
        res = vertex_worker(args.worker, args.vertex, args.shapes, args.repeats)
        print("RESULT " + json.dumps(res), flush=True)
        return 0
    if args.worker is not None:
        res = worker(args.worker, args.shapes, args.solvers, args.repeats, args.resolution,
                     unsharded=args.worker == min(args.devices))
        print("RESULT " + json.dumps(res), flush=True)
        return 0

    results, hung = [], []
    for n in args.devices:
        env = dict(os.environ)
        if not args.real:
            env["JAX_PLATFORMS"] = "cpu"
            flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
            env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])
        cmd = [sys.executable, __file__, "--worker", str(n), "--shapes", str(args.shapes), "--repeats",
               str(args.repeats), "--resolution", args.resolution, "--devices", *map(str, args.devices),
               "--solvers", *args.solvers] + (["--vertex", args.vertex] if args.vertex else [])
        print(f"# {n} device(s) ...", file=sys.stderr, flush=True)
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        try:
            stdout, stderr = proc.communicate(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            print(f"{n} device(s): no result within {args.timeout:.0f} s (killed)", file=sys.stderr)
            hung.append(n)
            continue
        lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            print(stdout[-3000:], stderr[-3000:], file=sys.stderr)
            return 1
        results.append(json.loads(lines[-1][len("RESULT "):]))
    if not results:
        return 1

    if args.vertex:
        return _vertex_table(results, hung, args)
    first = results[0]
    print(f"\nSharded transfer, demo face ({first['vertices']} vertices, {first['regions']} regions), "
          f"{first['shapes']} blendshapes per batch, median of {args.repeats}; "
          f"{'real' if args.real else 'simulated CPU'} devices on {os.cpu_count()} cores\n")
    print("| solver | devices | compile (s) | batch (s) | blendshapes/s | vs 1 device | max abs diff vs unsharded |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for solver in args.solvers:
        base = next(r for r in first["rows"] if r["solver"] == solver and r["mode"] == "sharded")["shapes_per_s"]
        for res in results:
            for r in res["rows"]:
                if r["solver"] != solver:
                    continue
                label = f"{res['devices']}" + (" (unsharded)" if r["mode"] == "unsharded" else "")
                print(f"| {solver} | {label} | {r['compile_s']:.1f} | {r['batch_s']:.3f} | {r['shapes_per_s']:.1f} | "
                      f"{r['shapes_per_s'] / base:.2f} | {r['max_diff']:.1e} |")
    for n in hung:
        print(f"| all | {n} | hung: killed after {args.timeout:.0f} s | | | | |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


def _vertex_table(results, hung, args) -> int:
    first = results[0]
    print(f"\nOne mesh's vertices over devices (CG), {args.vertex}: {first['vertices']} vertices, "
          f"{first['shapes']} blendshapes per batch, median of {args.repeats}; "
          f"{'real' if args.real else 'simulated CPU'} devices on {os.cpu_count()} cores\n")
    print("| devices | one device, unsplit (s) | vertex-split (s) | split vs unsplit | memory per device (MB) | "
          "unsplit memory (MB) | max abs diff |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['devices']} | {r['plain_s']:.2f} | {r['sharded_s']:.2f} | {r['plain_s'] / r['sharded_s']:.2f} | "
              f"{r['sharded_mb']:.0f} | {r['plain_mb']:.0f} | {r['max_diff']:.1e} |")
    for n in hung:
        print(f"| {n} | hung: killed after {args.timeout:.0f} s | | | | | |")
    print("\nmemory: XLA's memory_analysis of the compiled program (arguments + outputs + temporaries) per device")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
