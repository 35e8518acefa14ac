"""Scale-out (``ctjax._scale.shard``, ``model.transfer(..., sharding=...)``): sharded results equal the
single-device ones, on 4 simulated CPU devices and on 2 processes joined by ``jax.distributed``.

Each scenario runs in fresh subprocesses (``XLA_FLAGS=--xla_force_host_platform_device_count=N``
must be set before JAX starts, and the rest of the suite must keep its single device), bounded by a
timeout after which the whole process group is killed.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

TESTS = Path(__file__).resolve().parent
TOL = 1e-6

_PRELUDE = """
import json, sys, time
sys.path.insert(0, {tests!r})
import numpy as np
import jax
jax.config.update("jax_enable_x64", True)  # these scripts compare pure-JAX calls in float64
import ctjax
_T0 = time.perf_counter()
lap = lambda what: print(f"LAP {{what}} {{time.perf_counter() - _T0:.1f}} s", flush=True)
"""

_FOUR_DEVICES = """
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from conftest import Toy
from ctjax._scale import shard as _shard

res = {{"n_devices": jax.device_count()}}
t = Toy(k=8)
model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions="single", method="paper")
lap("fit")
x = t.inputs                                                         # (8, V, 3)
err = lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
ndev = lambda a: len(a.sharding.device_set)

ref, rinfo = model.transfer(x, solver="cg", return_info=True)        # one device
np.save(sys.argv[1], ref)                                            # also the two-process test's reference
lap("ref")

# even, uneven, one input and the caller's sharding below: one compiled program (4 rows over 4 devices)
out, info = model.transfer(x[:4], sharding="auto", return_info=True)  # even: 4 over 4, solver auto
res["even"] = dict(err=err(out, ref[:4]), coef=err(info.coefficients, rinfo.coefficients[:4]), devices=ndev(out),
                   sharded=out.sharding.is_equivalent_to(NamedSharding(out.sharding.mesh, P("batch")), 3),
                   numpy=isinstance(out, np.ndarray), cg_steps=int(np.asarray(info.solve.steps).min()),
                   auto=_shard.resolve_shard_solver("auto", out.sharding.mesh))
lap("even")

out = model.transfer(x[:3], sharding="auto")                         # uneven: 3 over 4 (padded to 4)
res["uneven"] = dict(err=err(out, ref[:3]), shape=list(out.shape), devices=ndev(out))
lap("uneven")

out = model.transfer(x[3], sharding="auto")                          # one input (V, 3), padded to 4
res["single"] = dict(err=err(out, ref[3]), shape=list(out.shape), devices=ndev(out))
lap("single")

mesh = Mesh(np.array(jax.devices()), ("batch",))                     # the caller's sharding; a jax.Array in
shd = NamedSharding(mesh, P("batch"))                                # (the axis name of "auto": compiled once)
xs = jax.device_put(x[:4], shd)
out = model.transfer(xs, sharding=shd)
res["given"] = dict(err=err(out, ref[:4]), devices=ndev(out), same=out.sharding.is_equivalent_to(shd, 3))
lap("given")

from ctjax._research.learn import Estimator                                   # an estimator (this one ~ the LSQ)
out = model.transfer(xs, sharding=shd, coefficients=Estimator.least_squares())
res["estimator"] = dict(err=err(out, ref[:4]), devices=ndev(out))
lap("estimator")

# the pure form: jit on sharded inputs (XLA's SPMD partitioner; CG's any(active) is an all-reduce)
out, _ = jax.jit(lambda a: model.transfer_jax(a, solver="cg"))(xs)
res["jit"] = dict(err=err(out, ref[:4]), devices=ndev(out))
lap("jit")

# many rigs: ctjax transfer --manifest (one device; the first rig is exactly `ref`'s computation)
import os
from ctjax._cli import main as _cli
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.rig import Rig
mdir = os.path.dirname(sys.argv[1])
train, sculpt = ["a", "b", "c"], [f"x{{i}}" for i in range(8)]
toys = [t, Toy(k=8, seed=1)]                                         # two characters of one topology
for i, tt in enumerate(toys):
    save_rig(Rig(tt.rest, tt.tris, train + sculpt, list(tt.rough_train) + list(tt.inputs)), f"{{mdir}}/rough{{i}}.npz")
    save_rig(Rig(tt.rest, tt.tris, train, tt.fine_train), f"{{mdir}}/fine{{i}}.npz")
entries = [dict(rough=f"rough{{i}}.npz", fine=f"fine{{i}}.npz", out=f"out{{j}}.npz")
           for j, i in enumerate([0, 1, 1, 0])]
with open(f"{{mdir}}/m.json", "w") as f:
    json.dump(entries, f)
compiled = []
jax.monitoring.register_event_duration_secs_listener(
    lambda event, secs, **kw: compiled.append(event) if "backend_compile" in event else None)
rc = _cli.main(["-q", "transfer", "--manifest", f"{{mdir}}/m.json", "--regions", "single", "--solver", "cg",
                "--method", "paper",
                "--process-index", "0", "--process-count", "2"])
n_compiles = len(compiled)
outs = [load_rig(f"{{mdir}}/out{{j}}.npz") for j in (0, 2)]
model1 = ctjax.CharacterTransfer.fit(toys[1].rest, toys[1].tris, toys[1].rough_train, toys[1].fine_train,
                                     regions="single", method="paper")
res["manifest"] = dict(rc=rc, compiles=n_compiles, compiled=compiled[:5],
                       written=sorted(p for p in os.listdir(mdir) if p.startswith("out") and p.endswith(".npz")),
                       err0=err(np.stack([outs[0][n] for n in sculpt]), ref),
                       err1=err(np.stack([outs[1][n] for n in sculpt]), model1.transfer(toys[1].inputs, solver="cg")))
lap("manifest")

# solver="direct" on 4 devices: SuperLU per shard
ref_d = model.transfer(x, coefficients=rinfo.coefficients, solver="direct")
lap("ref_direct")
out, info = model.transfer(x, coefficients=rinfo.coefficients, solver="direct", sharding="auto", return_info=True)
res["direct"] = dict(err=err(out, ref_d), devices=ndev(out), steps=int(np.asarray(info.solve.steps).max()),
                     vs_cg=err(out, ref))
lap("direct")
res["manifest"]["compiles_since"] = len(compiled)                    # the listener does count compiles

# a coefficient sweep: S = 4 sets x K = 2 inputs, the sweep axis sharded (reference: one device, direct)
rng = np.random.default_rng(1)
sets = rng.uniform(0.0, 1.0, (4, 2, model.n_regions, model.n_examples))
ref_s = model.transfer(np.concatenate([x[:2]] * 4), coefficients=sets.reshape(8, *sets.shape[2:]), solver="direct")
ref_s = ref_s.reshape(4, 2, *ref_s.shape[1:])
lap("ref_sweep")
sets_sh = jax.device_put(sets, NamedSharding(mesh, P("batch")))
fn = jax.jit(jax.vmap(lambda c: model.transfer_jax(jax.numpy.asarray(x[:2]), c, solver="cg")[0]))
out = fn(sets_sh)
res["sweep_vmap"] = dict(err=err(out, ref_s), devices=ndev(out), shape=list(out.shape))
lap("sweep_vmap")
out = _shard.sweep(model, x[:2], sets, sharding="auto")
res["sweep"] = dict(err=err(out, ref_s), devices=ndev(out),
                    sharded=out.sharding.is_equivalent_to(NamedSharding(out.sharding.mesh, P("batch")), 4))
lap("sweep")

# one mesh's vertices over the 4 devices (the Toy's V and T: split in the arguments or, where 4 does
# not divide them, inside the program), against the one-device CG on the same coefficients
sm = ctjax.vertex_sharded(model)
out = ctjax.transfer_vertex_sharded(sm, x, rinfo.coefficients)
n_v, n_t = t.rest.shape[0], t.tris.shape[0]
res["vertex"] = dict(err=err(out, ref), v=n_v, t=n_t, rest_devices=ndev(sm.rest),
                     rest_split=not sm.rest.sharding.is_fully_replicated,
                     offdiag_split=not sm.topology.neighbours.sharding.is_fully_replicated)  # (V, D)
lap("vertex")
try:
    ctjax.transfer_vertex_sharded(model, x)
except ctjax.InputError as e:
    res["vertex_unsharded_model"] = str(e)

try:
    model.transfer(x, sharding="everywhere")
except ctjax.InputError as e:
    res["bad_sharding"] = str(e)
print("RESULT " + json.dumps(res), flush=True)
"""

# The configuration that hung every time before session 4 (the coarse demo face, 16 regions, 32 inputs,
# 2 devices on the 2 cores CI has): each device's program ran a batched LAPACK kernel (the CG coarse
# inverse, the least squares' LU) that blocks an XLA pool thread while it waits for chunks scheduled on
# the same pool, and the direct solve's pure_callback waited inside a pool thread for a copy that needed
# one. See ctjax/_linalg/dense.py. The hang did not depend on the mesh's size: the same programs (16
# automatic regions, 32 inputs, both solvers) on a small generated grid, so that compiling them is cheap.
_TWO_DEVICES = """
from conftest import Toy
t = Toy(n=12, m=3, k=32, seed=5)
model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, method="paper")
x = t.inputs
res = {{"n_devices": jax.device_count(), "n_regions": model.n_regions}}
for solver in ("cg", "direct"):
    ref = model.transfer(x, solver=solver)
    out = model.transfer(x, solver=solver, sharding="auto")
    res[solver] = dict(err=float(np.max(np.abs(np.asarray(out) - ref))), devices=len(out.sharding.device_set))
    lap(solver)
print("RESULT " + json.dumps(res), flush=True)
"""

_TWO_PROCESSES = """
pid, port, out_dir = int(sys.argv[1]), sys.argv[2], sys.argv[3]
jax.distributed.initialize(coordinator_address=f"127.0.0.1:{{port}}", num_processes=2, process_id=pid,
                           initialization_timeout=60)
from conftest import Toy
from ctjax._scale import shard as _shard

t = Toy(k=8)
model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions="single", method="paper")
n_local = len(t.inputs) // jax.process_count()
mine = t.inputs[pid * n_local:(pid + 1) * n_local]                   # this process's share
garr = _shard.global_batch(mine)                                     # (8, V, 3) over 4 devices, 2 processes
out = model.transfer(garr, sharding="auto")
whole = _shard.gather(out)                                           # a collective: both processes call it
out_np = _shard.gather(model.transfer(t.inputs, sharding="auto"))    # NumPy in: every process has it all
res = dict(process=jax.process_index(), processes=jax.process_count(), devices=jax.device_count(),
           local=jax.local_device_count(), span=len(out.sharding.device_set),
           addressable=out.is_fully_addressable, shape=list(whole.shape))
if pid == 0:  # compared (in pytest) with the single-process, single-device result of the same Toy
    np.save(f"{{out_dir}}/whole.npy", whole)
    np.save(f"{{out_dir}}/numpy_in.npy", out_np)
with open(f"{{out_dir}}/p{{pid}}.json", "w") as f:
    json.dump(res, f)
jax.distributed.shutdown()
"""


def _env(n_devices: int) -> dict:
    env = dict(os.environ)
    env["JAX_PLATFORMS"] = "cpu"
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    # The backend's cheapest optimisation level halves the compile time that dominates these runs;
    # every comparison is made inside one process (same flags on both sides).
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n_devices}",
                                         "--xla_backend_optimization_level=0",
                                         "--xla_llvm_disable_expensive_passes=true"])
    return env


def _script(body: str) -> str:
    return textwrap.dedent(_PRELUDE).format(tests=str(TESTS)) + textwrap.dedent(body).format()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(code: str, env: dict, log: Path, *args: str) -> subprocess.Popen:
    with open(log, "w") as f:  # a file, not a pipe: no process can block on a full pipe
        return subprocess.Popen([sys.executable, "-c", code, *args], env=env, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _wait_all(procs: list[subprocess.Popen], timeout: float) -> bool:
    """Wait for every process, all within ``timeout`` seconds; on timeout kill every process group
    (SIGKILL) and return False."""
    deadline = time.monotonic() + timeout
    try:
        for p in procs:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        return True
    except subprocess.TimeoutExpired:
        for p in procs:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
        return False


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The 4-device worker, then the two processes, each bounded (killed on timeout); each test
    below reads what it needs."""
    d = tmp_path_factory.mktemp("scale")
    start = time.monotonic()
    four = _spawn(_script(_FOUR_DEVICES), _env(4), d / "four.log", str(d / "ref.npy"))
    finished = _wait_all([four], timeout=420)  # one after the other: the cores are shared
    two_dev = _spawn(_script(_TWO_DEVICES), _env(2), d / "two_devices.log")
    finished_two = _wait_all([two_dev], timeout=300)
    port = str(_free_port())  # free now; the coordinator (process 0) binds it within seconds
    two = [_spawn(_script(_TWO_PROCESSES), _env(2), d / f"p{pid}.log", str(pid), port, str(d)) for pid in (0, 1)]
    finished = _wait_all(two, timeout=max(60.0, 900 - (time.monotonic() - start))) and finished
    logs = {name: (d / f"{name}.log").read_text() for name in ("four", "p0", "p1", "two_devices")}
    return dict(dir=d, finished=finished, finished_two=finished_two, logs=logs,
                rc={"four": four.returncode, "p0": two[0].returncode, "p1": two[1].returncode,
                    "two_devices": two_dev.returncode})


def _result(runs, name: str, finished_key: str, timeout_message: str) -> dict:
    """The ``RESULT {json}`` line a worker printed, after checking it finished and exited 0."""
    out = runs["logs"][name]
    assert runs[finished_key], timeout_message + "\n" + out[-4000:]
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    assert runs["rc"][name] == 0 and lines, out[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


@pytest.fixture(scope="module")
def four(runs):
    res = _result(runs, "four", "finished", "killed on its timeout:")
    assert res["n_devices"] == 4
    res["ref"] = np.load(runs["dir"] / "ref.npy")
    return res


@pytest.mark.slow
def test_two_devices_finish_and_equal_one_device(runs):
    """2 simulated devices, 16 automatic regions, 32 inputs, both solvers: it finishes (the
    configuration in which batched LAPACK kernels or a copying callback deadlock: see
    ``_TWO_DEVICES``) and equals one device's result."""
    res = _result(runs, "two_devices", "finished_two", "2 devices: no result within 150 s (hung?):")
    assert res["n_devices"] == 2 and res["n_regions"] == 16
    for solver in ("cg", "direct"):
        assert res[solver]["devices"] == 2, res
        assert res[solver]["err"] < TOL, res


@pytest.mark.slow
def test_even_batch_sharded_like_input(four):
    r = four["even"]
    assert r["err"] < TOL and r["coef"] < TOL
    assert r["devices"] == 4 and r["sharded"] and not r["numpy"]
    assert r["auto"] == "cg" and r["cg_steps"] > 0  # solver="auto" on 4 CPU devices: CG, not the host solve


@pytest.mark.slow
def test_uneven_batch_padded_and_trimmed(four):
    assert four["uneven"]["err"] < TOL and four["uneven"]["shape"][0] == 3 and four["uneven"]["devices"] == 4


@pytest.mark.slow
def test_single_input(four):
    r = four["single"]
    assert r["err"] < TOL and len(r["shape"]) == 2 and r["devices"] == 4


@pytest.mark.slow
def test_given_sharding_and_global_array(four):
    r = four["given"]
    assert r["err"] < TOL and r["devices"] == 4 and r["same"]


@pytest.mark.slow
def test_estimator_coefficients(four):
    assert four["estimator"]["err"] < TOL and four["estimator"]["devices"] == 4


@pytest.mark.slow
def test_pure_form_under_jit_with_sharded_inputs(four):
    assert four["jit"]["err"] < TOL and four["jit"]["devices"] == 4


@pytest.mark.slow
def test_coefficient_sweep_sharded(four):
    for key in ("sweep_vmap", "sweep"):
        assert four[key]["err"] < TOL and four[key]["devices"] == 4, key
    assert four["sweep"]["sharded"]


@pytest.mark.slow
def test_direct_solver_per_shard(four):
    r = four["direct"]
    assert r["err"] < TOL and r["devices"] == 4 and r["steps"] == 0  # steps = 0: it was the direct solve
    assert r["vs_cg"] < TOL


@pytest.mark.slow
def test_vertex_sharded_mesh_equals_one_device(four):
    v = four["vertex"]
    assert v["err"] < TOL, v
    assert v["rest_devices"] == 4
    assert v["rest_split"] == (v["v"] % 4 == 0) and v["offdiag_split"] == (v["v"] % 4 == 0), v
    assert "vertex_sharded" in four["vertex_unsharded_model"]


@pytest.mark.slow
def test_bad_sharding_refused(four):
    assert "sharding" in four["bad_sharding"]


@pytest.mark.slow
def test_two_processes_equal_one(runs, four):
    assert runs["finished"], "killed on its timeout"
    for pid in ("p0", "p1"):
        assert runs["rc"][pid] == 0, f"process {pid}:\n{runs['logs'][pid][-4000:]}"
    d = runs["dir"]
    r0, r1 = (json.loads((d / f"p{pid}.json").read_text()) for pid in (0, 1))
    assert r0["processes"] == r1["processes"] == 2 and r0["devices"] == 4 and r0["local"] == 2
    assert r0["span"] == 4 and not r0["addressable"] and r0["shape"][0] == 8
    for name in ("whole", "numpy_in"):
        assert np.max(np.abs(np.load(d / f"{name}.npy") - four["ref"])) < TOL, name


# ---------------------------------------------------------------- many rigs: ctjax transfer --manifest


@pytest.mark.slow
def test_manifest_runs_rigs_in_turn_split_over_processes(four):
    r = four["manifest"]
    assert r["rc"] == 0
    assert r["written"] == ["out0.npz", "out2.npz"]  # process 0 of 2: entries 0 and 2 of 4
    assert r["compiles"] == 0, r["compiled"]  # both rigs reused the compiled code (same V, M, R, chunk)
    assert r["compiles_since"] > 0  # (the direct solve compiled afterwards was counted)
    assert r["err0"] < TOL and r["err1"] < TOL  # equal to the library


def test_manifest_errors(tmp_path, capsys):
    from ctjax._cli import main as _cli

    (tmp_path / "m.json").write_text(json.dumps([{"rough": "r.npz", "fine": "f.npz", "out": "o.npz"}]))
    (tmp_path / "bad.json").write_text(json.dumps([{"rough": "r.npz", "out": "o.npz", "colour": 1}]))
    cases = [(["--manifest", tmp_path / "bad.json"], "entry 0: missing or empty fine; unknown key(s) colour"),
             (["--manifest", tmp_path / "nope.json"], "no such file"),
             (["--manifest", tmp_path / "m.json", "-o", "x.npz"], "drop -o/--out"),
             (["--manifest", tmp_path / "m.json", "--process-index", "2", "--process-count", "2"],
              "not below the process count"),
             (["r.npz", "--fine", "f.npz", "-o", "o.npz", "--process-count", "2"], "go with --manifest"),
             (["r.npz", "--fine", "f.npz"], "required: -o/--out")]
    for argv, needle in cases:
        assert _cli.main(["transfer"] + [str(a) for a in argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (argv, err)


@pytest.mark.slow
def test_vertex_sharded_bad_input_is_a_clear_error():
    """In this (one-device) process: a mesh without the axis, a model that was not placed, inputs of
    the wrong vertex count: each an ``InputError`` naming what is wrong; on one device the split
    program equals the plain CG transfer."""
    import jax
    from conftest import Toy
    from jax.sharding import Mesh

    import ctjax

    t = Toy(k=2)
    model = ctjax.CharacterTransfer.fit(t.rest, t.tris, t.rough_train, t.fine_train, regions="single", method="paper")
    with pytest.raises(ctjax.InputError, match="no axis 'vertex'"):
        ctjax.vertex_sharded(model, Mesh(np.array(jax.devices()), ("batch",)))
    with pytest.raises(ctjax.InputError, match="ctjax.vertex_sharded"):
        ctjax.transfer_vertex_sharded(model, t.inputs)
    sm = ctjax.vertex_sharded(model)
    with pytest.raises(ctjax.InputError, match="rough_inputs"):
        ctjax.transfer_vertex_sharded(sm, t.inputs[:, :-1])
    out = ctjax.transfer_vertex_sharded(sm, t.inputs)
    assert np.max(np.abs(np.asarray(out) - model.transfer(t.inputs, solver="cg"))) < TOL
