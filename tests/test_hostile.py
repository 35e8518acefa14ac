"""Files from strangers: a hostile corpus, generated here, each file read by ``ctjax info`` in a fresh
process under an address-space limit and a timeout. Every case must exit 2 within 5 s with exactly
one line on stderr that names the file and the rule it broke: no traceback, no MemoryError, no hang.

Then the readers' rules in process: bounded reads of regular files, the folder rule and its opt-in,
the cap and its three settings (keyword, command-line option, environment variable), checked
``.npy`` headers, and writes that stay in the output's folder whatever names the input holds.

The limit is 2 GiB of address space (``RLIMIT_AS``): JAX and XLA still start and compile under it
(checked below), 1 GiB is too little for them, and every case here is refused long before it.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ctjax._base.files import (
    DEFAULT_MAX_FILE_BYTES,
    MAX_FILE_BYTES_ENV,
    FileRuleError,
    npy_array,
    npz_arrays,
    parse_size,
    read_regular,
)
from ctjax._rigs.gltf import MAX_NODE_DEPTH
from ctjax._rigs.io import load_rig, save_rig
from ctjax._rigs.reading import Source, policy, reading
from ctjax._rigs.rig import Rig, RigError

REPO = Path(__file__).resolve().parents[1]
LIMIT_AS = 2 << 30
TIME_LIMIT = 5.0
LINUX = sys.platform.startswith("linux")
linux_only = pytest.mark.skipif(not LINUX, reason="needs /dev/zero, FIFOs and symlinks as Linux has them")


# --------------------------------------------------------------------------------------------
# Small valid files to break


def _blob() -> tuple[bytes, dict]:
    """A triangle with one morph target: the binary buffer and the glTF document using it."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], "<f4")
    off = np.array([[0, 0, 0.1], [0, 0, 0], [0, 0, 0]], "<f4")
    idx = np.array([0, 1, 2], "<u4")
    blob = pos.tobytes() + off.tobytes() + idx.tobytes()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"name": "tri", "mesh": 0}],
           "meshes": [{"name": "tri", "extras": {"targetNames": ["up"]},
                       "primitives": [{"attributes": {"POSITION": 0}, "indices": 2, "targets": [{"POSITION": 1}]}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                          "min": [0, 0, 0], "max": [1, 1, 0]},
                         {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC3"},
                         {"bufferView": 2, "componentType": 5125, "count": 3, "type": "SCALAR"}],
           "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36}, {"buffer": 0, "byteOffset": 36,
                                                                               "byteLength": 36},
                           {"buffer": 0, "byteOffset": 72, "byteLength": 12}],
           "buffers": [{"byteLength": len(blob)}]}
    return blob, doc


def gltf(folder: Path, uri: str | None = None, name: str = "rig.gltf", edit=None) -> Path:
    """``folder/name``: the triangle, its buffer at ``uri`` (default: a ``rig.bin`` beside it)."""
    blob, doc = _blob()
    folder.mkdir(parents=True, exist_ok=True)
    if uri is None:
        (folder / "rig.bin").write_bytes(blob)
        uri = "rig.bin"
    doc["buffers"][0]["uri"] = uri
    if edit is not None:
        edit(doc)
    (folder / name).write_text(json.dumps(doc))
    return folder / name


def glb(doc: dict, blob: bytes) -> bytes:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
    return b"glTF" + struct.pack("<II", 2, 12 + len(chunks)) + chunks


def outside_bin(tmp: Path) -> Path:
    """A valid buffer in a folder beside the rig's folder."""
    (tmp / "elsewhere").mkdir(exist_ok=True)
    (tmp / "elsewhere" / "outside.bin").write_bytes(_blob()[0])
    return tmp / "elsewhere" / "outside.bin"


def npz_declaring(path: Path, shape: tuple[int, ...], holds: int | None = None) -> Path:
    """An ``.npz`` rig whose ``rest.npy`` header declares ``shape`` float64, and whose zip entry
    says it holds that many bytes (``holds``: another count) while its data stops after 1 KiB:
    numpy would allocate the whole array before it found the data short."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    head = header.getvalue()  # the magic string and the header
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("polygons.npy", _npy(np.array([[0, 1, 2]])))
        with z.open("rest.npy", "w", force_zip64=True) as f:
            f.write(head + b"\0" * 1024)
        z.filelist[-1].file_size = len(head) + (int(np.prod(shape)) * 8 if holds is None else holds)
    return path


def _npy(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    np.save(b, a, allow_pickle=False)
    return b.getvalue()


USDA_MESH = """#usda 1.0
(
    defaultPrim = "Root"
)
def Xform "Root" (
    prepend references = @{ref}@
)
{{
    def Mesh "tri"
    {{
        int[] faceVertexCounts = [3]
        int[] faceVertexIndices = [0, 1, 2]
        point3f[] points = [(0, 0, 0), (1, 0, 0), (0, 1, 0)]
    }}
}}
"""


# --------------------------------------------------------------------------------------------
# The corpus: each case makes its file in ``tmp`` and returns it with the rule its line must name


def case_dev_zero(tmp):
    return gltf(tmp / "a", "/dev/zero"), r"buffer 0 uri '/dev/zero' is an absolute path, outside the folder"


def case_dev_urandom(tmp):
    return gltf(tmp / "a", "/dev/urandom"), r"buffer 0 uri '/dev/urandom' is an absolute path"


def case_symlink_to_dev_zero(tmp):
    path = gltf(tmp / "a", "link.bin")
    (tmp / "a" / "link.bin").symlink_to("/dev/zero")
    return path, r"buffer 0 uri 'link\.bin' is a symlink that leaves the folder"


def case_absolute_path_to_valid_bin(tmp):
    return gltf(tmp / "a", str(outside_bin(tmp))), r"buffer 0 uri '.*outside\.bin' is an absolute path"


def case_dotdot_outside(tmp):
    outside_bin(tmp)
    return gltf(tmp / "a", "../elsewhere/outside.bin"), r"buffer 0 uri '\.\./elsewhere/outside\.bin' is outside"


def case_etc_hostname(tmp):
    return gltf(tmp / "a", "/etc/hostname"), r"buffer 0 uri '/etc/hostname' is an absolute path"


def case_etc_passwd_by_dotdot(tmp):
    return gltf(tmp / "a", "../../../../etc/passwd"), r"buffer 0 uri '\.\./\.\./\.\./\.\./etc/passwd' is outside"


def case_percent_encoded_dotdot(tmp):
    outside_bin(tmp)
    return gltf(tmp / "a", "%2e%2e/elsewhere/outside.bin"), r"buffer 0 uri '%2e%2e/elsewhere/outside\.bin' is outside"


def case_npz_declaring_8_gib(tmp):
    return npz_declaring(tmp / "big.npz", (1 << 30, 1)), \
        r"its arrays take the bytes it declares to \d+ or more, over the cap of 4294967296 bytes"


def case_npz_header_larger_than_member(tmp):
    return npz_declaring(tmp / "short.npz", (1 << 27, 1), holds=1024), \
        r"member 'rest\.npy' declares \(134217728, 1\) float64 \(1073741824 bytes\) but holds 1024"


def case_fifo_buffer(tmp):
    path = gltf(tmp / "a", "pipe.bin")
    os.mkfifo(tmp / "a" / "pipe.bin")
    return path, r"buffer 0 '.*pipe\.bin' is a FIFO \(named pipe\); ctjax reads only regular files"


def case_fifo_rig_file(tmp):
    os.mkfifo(tmp / "rig.glb")
    return tmp / "rig.glb", r"is a FIFO \(named pipe\); ctjax reads only regular files"


def case_fbx_symlink_to_dev_zero(tmp):
    """Refused before Blender is started: Blender would read it without end."""
    (tmp / "rig.fbx").symlink_to("/dev/zero")
    return tmp / "rig.fbx", r"is a character device; ctjax reads only regular files"


def case_symlink_leaving_the_folder(tmp):
    path = gltf(tmp / "a", "link.bin")
    (tmp / "a" / "link.bin").symlink_to(outside_bin(tmp))
    return path, r"buffer 0 uri 'link\.bin' is a symlink that leaves the folder"


def case_image_uri_leaving_the_folder(tmp):
    (tmp / "secret.png").write_bytes(b"\x89PNG")
    path = gltf(tmp / "a", edit=lambda d: d.update(images=[{"uri": "../secret.png"}]))
    return path, r"image 0 uri '\.\./secret\.png' is outside the folder"


def case_buffer_shorter_than_declared(tmp):
    path = gltf(tmp / "a", edit=lambda d: d["buffers"][0].update(byteLength=10 ** 9))
    return path, r"buffer 0 '.*rig\.bin' is 84 bytes, shorter than the 1000000000 declared"


def case_data_uri_shorter_than_declared(tmp):
    blob = _blob()[0]
    uri = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    path = gltf(tmp / "a", uri, edit=lambda d: d["buffers"][0].update(byteLength=len(blob) + 1))
    return path, r"buffer 0: byteLength 85 but its data: URI holds 84 bytes"


def case_glb_json_chunk_past_the_end(tmp):
    blob, doc = _blob()
    data = bytearray(glb(doc, blob))
    struct.pack_into("<I", data, 12, 10 ** 9)  # the JSON chunk's length
    (tmp / "rig.glb").write_bytes(bytes(data))
    return tmp / "rig.glb", r"chunk at byte 12 overruns the file"


def case_glb_bin_chunk_shorter_than_buffer(tmp):
    blob, doc = _blob()
    doc["buffers"][0]["byteLength"] = 4096
    (tmp / "rig.glb").write_bytes(glb(doc, blob))
    return tmp / "rig.glb", r"buffer 0: byteLength 4096 but the GLB binary chunk holds 84 bytes"


def case_accessor_count_times_stride_overflows(tmp):
    def edit(d):
        d["accessors"][0]["count"] = 1 << 62  # x 252 bytes of stride: past 2^64
        d["bufferViews"][0]["byteStride"] = 252
    return gltf(tmp / "a", edit=edit), r"accessor out of range, needs \d{20,} bytes but its bufferView has 36"


def case_accessor_without_buffer_view_of_2_to_the_40(tmp):
    def edit(d):
        d["accessors"][1] = {"componentType": 5126, "count": 1 << 40, "type": "VEC3"}
    return gltf(tmp / "a", edit=edit), r"accessor 1 of 1099511627776 elements takes the bytes it declares .* over " \
                                       r"the cap of 4294967296 bytes"


def case_100000_morph_targets_sharing_one_accessor(tmp):
    pos = np.zeros((3000, 3), "<f4")
    pos[:, 0] = np.arange(3000)
    pos[1::3, 1] = 1
    blob = pos.tobytes() + np.arange(3000, dtype="<u4").tobytes()
    doc = {"asset": {"version": "2.0"}, "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1,
                                       "targets": [{"POSITION": 0}] * 100_000}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3000, "type": "VEC3"},
                         {"bufferView": 1, "componentType": 5125, "count": 3000, "type": "SCALAR"}],
           "bufferViews": [{"buffer": 0, "byteLength": 36000}, {"buffer": 0, "byteOffset": 36000, "byteLength": 12000}],
           "buffers": [{"byteLength": len(blob)}]}
    (tmp / "rig.glb").write_bytes(glb(doc, blob))
    return tmp / "rig.glb", r"100000 morph targets of 3000 positions takes the bytes it declares .* over the cap"


def case_node_graph_100000_levels_deep(tmp):
    def edit(d):
        n = 100_000
        d["nodes"] = [{"children": [i + 1]} for i in range(n - 1)] + [{"name": "tri", "mesh": 0}]
    return gltf(tmp / "a", edit=edit), rf"node graph is deeper than {MAX_NODE_DEPTH} levels"


def case_json_nested_100000_deep(tmp):
    (tmp / "rig.gltf").write_text('{"asset": ' + "[" * 100_000 + "]" * 100_000 + "}")
    return tmp / "rig.gltf", r"not a valid glTF 2.0 file \(JSON nested too deeply to read\)"


def case_obj_billion_vertex_index(tmp):
    (tmp / "mesh.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 1000000000\n")
    return tmp / "mesh.obj", r"line 4: face indexes vertex 1000000000 but the file has 3 vertices"


def case_obj_padding_bomb(tmp):
    """One face of 90,000 corners among 7,000 triangles: the padded polygon array would be 5 GB."""
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f " + " ".join(["1", "2", "3"] * 30_000) + "\n" + "f 1 2 3\n" * 7000
    (tmp / "mesh.obj").write_text(text)
    return tmp / "mesh.obj", r"7001 faces padded to the longest, 90000 vertices takes the bytes .* over the cap"


def case_obj_folder_shape_symlink_leaving(tmp):
    folder = tmp / "rig"
    folder.mkdir()
    tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    (folder / "neutral.obj").write_text(tri)
    (tmp / "secret.obj").write_text(tri)
    (folder / "smile.obj").symlink_to(tmp / "secret.obj")
    return folder, r"smile\.obj' is a symlink that leaves the folder"


def case_usda_reference_to_dev_zero(tmp):
    (tmp / "a").mkdir()
    (tmp / "a" / "rig.usda").write_text(USDA_MESH.format(ref="/dev/zero"))
    return tmp / "a" / "rig.usda", r"reference or payload of rig\.usda @/dev/zero@ is an absolute path"


def case_usda_reference_outside_its_folder(tmp):
    (tmp / "a").mkdir()
    (tmp / "other.usda").write_text('#usda 1.0\ndef Xform "Root" {}\n')
    (tmp / "a" / "rig.usda").write_text(USDA_MESH.format(ref="../other.usda"))
    return tmp / "a" / "rig.usda", r"reference or payload of rig\.usda @\.\./other\.usda@ '.*other\.usda' is outside"


def case_usda_sublayer_symlink_to_dev_zero(tmp):
    (tmp / "a").mkdir()
    (tmp / "a" / "zero.usda").symlink_to("/dev/zero")
    (tmp / "a" / "rig.usda").write_text('#usda 1.0\n(\n    subLayers = [@./zero.usda@]\n)\n')
    return tmp / "a" / "rig.usda", r"sublayer of rig\.usda @\./zero\.usda@ '.*zero\.usda' is a symlink that leaves"


CASES = [v for k, v in sorted(globals().items()) if k.startswith("case_")]


def limited(code: str) -> list[str]:
    """``python -c`` that limits its own address space, then runs ``code``.

    Not ``preexec_fn``: that forks through Python's fork hooks, which JAX, once started in this
    process, warns about."""
    return [sys.executable, "-c", f"import resource; resource.setrlimit(resource.RLIMIT_AS, ({LIMIT_AS}, {LIMIT_AS}))"
                                  f"\n{code}"]


#: ``python -m ctjax ARGS``, under the limit.
CTJAX = "import runpy, sys; sys.argv[0] = 'ctjax'; runpy.run_module('ctjax', run_name='__main__', alter_sys=True)"


def run_cli(*args: str, timeout: float = 60) -> tuple[subprocess.CompletedProcess, float]:
    """``python -m ctjax ARGS`` from this checkout, under the address-space limit; (result, seconds)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop(MAX_FILE_BYTES_ENV, None)
    start = time.perf_counter()
    done = subprocess.run([*limited(CTJAX), *args], capture_output=True, text=True, env=env, timeout=timeout,
                          stdin=subprocess.DEVNULL)
    return done, time.perf_counter() - start


@linux_only
@pytest.mark.parametrize("case", CASES, ids=[c.__name__[5:] for c in CASES])
def test_hostile_file_exits_2_with_one_line_naming_file_and_rule(tmp_path, case):
    if "usda" in case.__name__ and not _has_pxr():
        pytest.skip("usd-core is not installed")
    path, rule = case(tmp_path)
    done, seconds = run_cli("info", str(path))
    lines = done.stderr.splitlines()
    assert done.returncode == 2, done.stderr[-2000:]
    assert len(lines) == 1, done.stderr[-2000:]
    assert lines[0].startswith(f"ctjax: error: {path}: "), lines[0]  # names the file given
    assert re.search(rule, lines[0]), lines[0]
    assert done.stdout == ""
    assert seconds < TIME_LIMIT, f"{seconds:.1f} s"


@pytest.mark.slow
@linux_only
def test_jax_starts_and_compiles_under_the_address_space_limit():
    """The limit the corpus runs under leaves room for JAX itself (1 GiB does not)."""
    code = "import jax, jax.numpy as jnp; print(float(jax.jit(lambda x: (x @ x.T).sum())(jnp.ones((64, 64)))))"
    done = subprocess.run(limited(code), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and float(done.stdout) == 64.0 ** 3, done.stderr[-1000:]


@linux_only
def test_info_reads_without_importing_jax(tmp_path):
    path = gltf(tmp_path)
    code = (f"import sys; from ctjax._cli.main import main; code = main(['info', {str(path)!r}]); "
            "print('jax' in sys.modules, code)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.stdout.splitlines()[-1] == "False 0", done.stdout + done.stderr


def test_cli_opt_ins_allow_external_files_and_the_cap(tmp_path, capsys, monkeypatch):
    """``--allow-external-files`` (before or after the command) reads what the folder rule refuses;
    ``--max-file-bytes`` and ``CTJAX_MAX_FILE_BYTES`` set the cap (the option wins over the
    variable); a bad value is a usage error. In process: the corpus above covers the fresh process."""
    from ctjax._cli.main import main

    def cli(*args: str) -> tuple[int, str, str]:
        code = main(list(args))
        out = capsys.readouterr()
        return code, out.out, out.err

    monkeypatch.delenv(MAX_FILE_BYTES_ENV, raising=False)
    outside_bin(tmp_path)
    path = gltf(tmp_path / "a", "../elsewhere/outside.bin")
    code, _, err = cli("info", str(path))
    assert code == 2 and err.endswith("is outside the folder of rig.gltf; ctjax reads only files inside it "
                                      "(--allow-external-files or allow_external=True reads it)\n"), err
    for args in (("info", str(path), "--allow-external-files"), ("--allow-external-files", "info", str(path))):
        code, out, err = cli(*args)
        assert code == 0 and "1 part(s), 1 shape(s), 3 vertices" in out, err
    inside = gltf(tmp_path / "b")
    size = inside.stat().st_size
    code, _, err = cli("info", str(inside), "--max-file-bytes", str(size))  # the file alone fills the cap
    assert code == 2 and f"over the cap of {size} bytes for one file (--max-file-bytes, CTJAX_MAX_FILE_BYTES " \
        "or max_file_bytes= raise it)" in err, err
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "1K")
    code, _, err = cli("info", str(inside))
    assert code == 2 and "over the cap of 1024 bytes" in err, err
    code, _, err = cli("info", str(inside), "--max-file-bytes", "1M")
    assert code == 0, err
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "lots")
    code, _, err = cli("info", str(inside))
    assert code == 2 and err.count("\n") == 1 and f"{MAX_FILE_BYTES_ENV}: expected a size" in err, err
    code, _, err = cli("info", str(inside), "--max-file-bytes", "0")
    assert code == 2 and "--max-file-bytes: expected a positive size" in err, err


# --------------------------------------------------------------------------------------------
# The bounded readers, in process


@linux_only
def test_read_regular_refuses_devices_fifos_and_folders_without_blocking(tmp_path):
    os.mkfifo(tmp_path / "pipe")
    start = time.perf_counter()
    for path, kind in [("/dev/zero", "a character device"), (tmp_path / "pipe", "a FIFO"), (tmp_path, "a folder")]:
        with pytest.raises(FileRuleError, match=f"is {kind}"):
            read_regular(path, 10)
    assert time.perf_counter() - start < 1.0


def test_read_regular_reads_exactly_the_declared_length(tmp_path):
    (tmp_path / "f").write_bytes(bytes(range(100)))
    assert read_regular(tmp_path / "f", 10) == bytes(range(10))  # never further than declared
    assert read_regular(tmp_path / "f") == bytes(range(100))
    assert read_regular(tmp_path / "f", 0) == b""
    with pytest.raises(FileRuleError, match=r"is 100 bytes, shorter than the 101 declared \(truncated\?\)"):
        read_regular(tmp_path / "f", 101)
    with pytest.raises(FileRuleError, match=r"100 bytes, over the cap of 99 bytes"):
        read_regular(tmp_path / "f", limit=99)
    with pytest.raises(FileNotFoundError):
        read_regular(tmp_path / "missing")


def test_parse_size():
    assert [parse_size(t) for t in ("1", "4G", "4g", "4GiB", "4GB", "512M", "1.5K", " 2T ")] == \
        [1, 4 << 30, 4 << 30, 4 << 30, 4 << 30, 512 << 20, 1536, 2 << 40]
    for bad in ("", "G", "-1", "0", "4X", "lots", "nan"):
        with pytest.raises(ValueError):
            parse_size(bad)


def test_npz_headers_are_checked_before_any_member_is_read(tmp_path):
    ok = {"a": np.arange(6.0).reshape(2, 3), "b": np.array(["x", "yz"])}
    buf = io.BytesIO()
    np.savez(buf, **ok)
    arrays = npz_arrays(buf.getvalue(), limit=1 << 20)
    assert sorted(arrays) == ["a", "b"] and all(np.array_equal(arrays[k], ok[k]) for k in ok)
    with pytest.raises(FileRuleError, match=r"its arrays take the bytes it declares to \d+ or more, over the cap "
                                            r"of 40 bytes"):
        npz_arrays(buf.getvalue(), limit=40)  # a holds 48 bytes
    with pytest.raises(FileRuleError, match=r"member 'rest\.npy' declares \(1073741824, 1\) float64 \(8589934592 "
                                            r"bytes\) but holds 1024"):
        npz_arrays(npz_declaring(tmp_path / "r.npz", (1 << 30, 1), holds=1024).read_bytes(), limit=1 << 40)
    with pytest.raises(FileRuleError, match=r"over the cap of 4294967296 bytes"):
        npz_arrays(npz_declaring(tmp_path / "s.npz", (1 << 30, 1)).read_bytes(), limit=DEFAULT_MAX_FILE_BYTES)
    obj = io.BytesIO()
    with zipfile.ZipFile(obj, "w") as z:
        b = io.BytesIO()
        np.save(b, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        z.writestr("rest.npy", b.getvalue())
    with pytest.raises(FileRuleError, match=r"member 'rest\.npy' holds Python objects; ctjax does not unpickle"):
        npz_arrays(obj.getvalue(), limit=1 << 20)
    with pytest.raises(FileRuleError, match="holds a single .npy array"):
        npz_arrays(_npy(np.zeros(3)), limit=1 << 20)


def test_npy_header_checked_before_the_array_is_read(tmp_path):
    """A single ``.npy`` (``ctjax transfer --regions``) is read the same way."""
    np.save(tmp_path / "ok.npy", np.arange(5))
    assert np.array_equal(npy_array(tmp_path / "ok.npy", limit=1 << 20), np.arange(5))
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<i8", "fortran_order": False, "shape": (1 << 40,)})
    (tmp_path / "big.npy").write_bytes(header.getvalue() + b"\0" * 64)
    with pytest.raises(FileRuleError, match=r"the array declares \(1099511627776,\) int64 \(8796093022208 bytes\) "
                                            r"but holds 64"):
        npy_array(tmp_path / "big.npy", limit=1 << 20)
    with pytest.raises(FileRuleError, match="over the cap of 10 bytes"):
        npy_array(tmp_path / "ok.npy", limit=10)


@linux_only
def test_folder_rule_and_its_opt_in(tmp_path):
    """Inside the folder: plain names, subfolders and symlinks that stay inside are read; absolute
    paths, ``..`` and symlinks out are refused unless external files are allowed; scheme URIs never."""
    folder = tmp_path / "a"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "x.bin").write_bytes(b"12345")
    (folder / "in.bin").symlink_to(folder / "sub" / "x.bin")
    (tmp_path / "out.bin").write_bytes(b"678")
    (folder / "out.bin").symlink_to(tmp_path / "out.bin")
    src = Source(folder / "rig.gltf", policy(False, 1 << 20))
    assert src.read(src.locate("sub/x.bin", "buffer"), "buffer") == b"12345"
    assert src.read(src.locate("in.bin", "buffer"), "buffer", 3) == b"123"
    assert src.read(src.locate("sub/../sub/x.bin", "buffer"), "buffer") == b"12345"
    refused = {"../out.bin": "is outside the folder", str(tmp_path / "out.bin"): "is an absolute path",
               "out.bin": "is a symlink that leaves the folder", "sub/../../out.bin": "is outside the folder",
               "%2E%2E/out.bin": "is outside the folder"}
    for uri, rule in refused.items():
        with pytest.raises(RigError, match=re.escape(rule) + r".*--allow-external-files or allow_external=True"):
            src.locate(uri, "buffer")
    free = Source(folder / "rig.gltf", policy(True, 1 << 20))
    assert all(free.read(free.locate(u, "buffer"), "buffer") == b"678" for u in refused)
    for uri in ("file:///etc/passwd", "http://example.com/x.bin", "a%00b.bin"):
        with pytest.raises(RigError, match="not a relative file reference|NUL byte"):
            free.locate(uri, "buffer")
    assert src.declared == 5 + 3 + 5


def test_policy_keyword_over_block_over_environment(monkeypatch):
    monkeypatch.delenv(MAX_FILE_BYTES_ENV, raising=False)
    assert policy() == policy(False, DEFAULT_MAX_FILE_BYTES)
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "2M")
    assert policy().max_bytes == 2 << 20
    with reading(allow_external=True, max_bytes=1000):
        assert policy() == policy(True, 1000)
        assert policy(False, 5) == policy(False, 5)
        assert policy(max_bytes=5).allow_external
        with reading():
            assert policy().max_bytes == 1000
    assert policy().max_bytes == 2 << 20 and not policy().allow_external
    monkeypatch.setenv(MAX_FILE_BYTES_ENV, "many")
    with pytest.raises(RigError, match=f"{MAX_FILE_BYTES_ENV}: expected a size"):
        policy()
    with pytest.raises(RigError, match="max_file_bytes: expected a positive number of bytes"):
        policy(max_bytes=0)


def test_load_rig_keywords(tmp_path):
    outside_bin(tmp_path)
    path = gltf(tmp_path / "a", "../elsewhere/outside.bin")
    with pytest.raises(RigError, match=r"rig\.gltf: buffer 0 uri '\.\./elsewhere/outside\.bin' is outside"):
        load_rig(path)
    rig = load_rig(path, allow_external=True)
    assert rig.n_vertices == 3 and rig.names == ("up",)
    np.testing.assert_allclose(rig.shapes[0] - rig.rest, [[0, 0, 0.1], [0, 0, 0], [0, 0, 0]], atol=1e-7)
    with reading(allow_external=True):
        assert load_rig(path).n_vertices == 3
        with pytest.raises(RigError, match="is outside"):
            load_rig(path, allow_external=False)
    size = path.stat().st_size
    with pytest.raises(RigError, match=rf"the file takes the bytes it declares to {size}, over the cap of "
                                       rf"{size - 1} bytes"):
        load_rig(path, allow_external=True, max_file_bytes=size - 1)
    # The cap counts the file, its buffer and the arrays built from it: a little more than both files.
    with pytest.raises(RigError, match="over the cap"):
        load_rig(path, allow_external=True, max_file_bytes=size + 84)
    assert load_rig(path, allow_external=True, max_file_bytes=size + 84 + 4096).n_vertices == 3


@linux_only
def test_allowing_external_files_keeps_the_other_rules(tmp_path):
    """With external files allowed, devices and FIFOs are still refused, and nothing blocks."""
    os.mkfifo(tmp_path / "pipe")
    start = time.perf_counter()
    for target in ("/dev/zero", str(tmp_path / "pipe")):
        with pytest.raises(RigError, match=r"buffer 0 '.*' is a (character device|FIFO).*; ctjax reads only regular"):
            load_rig(gltf(tmp_path / "g", target), allow_external=True)
    if _has_pxr():
        (tmp_path / "u").mkdir()
        (tmp_path / "u" / "rig.usda").write_text(USDA_MESH.format(ref="/dev/zero"))
        with pytest.raises(RigError, match=r"@/dev/zero@ '/dev/zero' is a character device; ctjax reads only regular"):
            load_rig(tmp_path / "u" / "rig.usda", allow_external=True)
    assert time.perf_counter() - start < 5


def _has_pxr() -> bool:
    try:
        import pxr  # noqa: F401
    except ImportError:
        return False
    return True


@linux_only
def test_usd_clip_outside_the_folder_refused(tmp_path):
    pytest.importorskip("pxr")
    (tmp_path / "a").mkdir()
    (tmp_path / "clip.usda").write_text('#usda 1.0\ndef Xform "Root" {}\n')
    text = USDA_MESH.format(ref="./inner.usda").replace(
        'def Xform "Root" (\n', 'def Xform "Root" (\n    clips = {\n        dictionary default = {\n'
        '            asset[] assetPaths = [@../clip.usda@]\n            string primPath = "/Root"\n'
        '            double2[] active = [(0, 0)]\n        }\n    }\n')
    (tmp_path / "a" / "inner.usda").write_text('#usda 1.0\ndef Xform "Inner" {}\n')
    (tmp_path / "a" / "rig.usda").write_text(text)
    with pytest.raises(RigError, match=r"value clip of /Root @\.\./clip\.usda@ '.*clip\.usda' is outside the folder"):
        load_rig(tmp_path / "a" / "rig.usda")
    assert load_rig(tmp_path / "a" / "rig.usda", allow_external=True).n_vertices == 3


# --------------------------------------------------------------------------------------------
# Writes stay in the output's folder


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@linux_only
def test_writes_stay_in_the_output_folder_whatever_names_the_input_holds(tmp_path):
    """A .gltf whose image URIs climb out of the folder by every spelling (read with external files
    allowed), written into another folder: only the output, its .bin and the images inside the
    input's folder land there, nothing outside it changes; a symlinked folder inside the output's
    folder that would take a companion out is refused, and nothing is written."""
    src = tmp_path / "in"
    (src / "tex").mkdir(parents=True)
    (src / "tex" / "skin.png").write_bytes(b"skin")
    (tmp_path / "x.png").write_bytes(b"outside")
    uris = ["tex/skin.png", "../x.png", "tex/../../x.png", "%2e%2e/x.png", str(tmp_path / "x.png"),
            "..%2F..%2Fetc%2Fpasswd", "tex/%2e%2e/%2e%2e/%2e%2e/y.png", "a%00b.png", "https://example.com/t.png"]
    path = gltf(src, edit=lambda d: d.update(images=[{"uri": u} for u in uris]))
    with pytest.raises(RigError, match="image 1 uri '../x.png' is outside the folder"):
        load_rig(path)
    rig = load_rig(path, allow_external=True)
    out = tmp_path / "out" / "deep"
    out.mkdir(parents=True)
    before = {k: v for k, v in _files(tmp_path).items() if not k.startswith("out/")}
    save_rig(rig, out / "r.gltf")
    after = _files(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("out/")} == before  # nothing outside changed
    assert sorted(k for k in after if k.startswith("out/")) == ["out/deep/r.bin", "out/deep/r.gltf",
                                                                "out/deep/tex/skin.png"]
    images = [im["uri"] for im in json.loads((out / "r.gltf").read_text())["images"]]
    assert images[0] == "tex/skin.png" and images[7:] == uris[7:]  # copied; kept as they were
    assert all((out / Path(u)).resolve() == (tmp_path / "x.png").resolve() for u in images[1:4])  # referenced
    # The output's own folder holds a symlink "tex" to elsewhere: the copied texture would leave it.
    other = tmp_path / "other"
    (other / "tex").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (other / "tex").rmdir()
    (other / "tex").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(RigError, match=r"its skin\.png would be written outside its folder"):
        save_rig(rig, other / "r.gltf")
    assert sorted(p.name for p in other.iterdir()) == ["tex"] and not any((tmp_path / "elsewhere").iterdir())


def test_obj_folder_names_from_the_input_stay_file_names(tmp_path):
    """Shape names and mtllib names from a file never become paths: names with a folder or a
    leading dot are refused for an OBJ folder, and an mtllib naming a path is kept as a line, never
    read or copied."""
    tri = "mtllib ../../evil.mtl\nmtllib good.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "mesh.obj").write_text(tri)
    (tmp_path / "in" / "good.mtl").write_text("newmtl a\n")
    (tmp_path / "evil.mtl").write_text("newmtl evil\n")
    rig = load_rig(tmp_path / "in" / "mesh.obj")
    for bad in ("../up", "a/b", ".hidden", "..", "neutral"):
        with pytest.raises(RigError, match="cannot be an OBJ file name"):
            save_rig(rig.with_shapes([bad], rig.rest[None]), tmp_path / "o1")
    save_rig(rig.with_shapes(["up"], rig.rest[None]), tmp_path / "o2")
    assert sorted(p.name for p in (tmp_path / "o2").iterdir()) == ["good.mtl", "neutral.obj", "shapes.txt", "up.obj"]
    assert "mtllib ../../evil.mtl" in (tmp_path / "o2" / "neutral.obj").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evil.mtl", "in", "o2"]


def test_obj_text_counts_for_what_parsing_holds(tmp_path):
    """Parsing an OBJ holds Python tokens, about 21 times its text (measured): the cap counts 24
    times the text while it is parsed, so that a file under the cap cannot take 20 times the cap."""
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"
    (tmp_path / "m.obj").write_text(text)
    n = len(text)
    assert load_rig(tmp_path / "m.obj", max_file_bytes=25 * n + 1000).n_vertices == 3
    with pytest.raises(RigError, match=rf"parsing its {n} bytes of text would take about {25 * n} bytes .* over the "
                                       rf"cap of {25 * n - 1} bytes"):
        load_rig(tmp_path / "m.obj", max_file_bytes=25 * n - 1)


@linux_only
def test_obj_mtllib_symlink_leaving_the_folder_refused(tmp_path):
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "mesh.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "secret").write_text("private\n")
    (tmp_path / "in" / "m.mtl").symlink_to(tmp_path / "secret")
    with pytest.raises(RigError, match=r"mtllib 'm\.mtl' is a symlink that leaves the folder"):
        load_rig(tmp_path / "in" / "mesh.obj")
    assert isinstance(load_rig(tmp_path / "in" / "mesh.obj", allow_external=True), Rig)
