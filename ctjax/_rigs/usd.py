"""USD (``.usd`` / ``.usda`` / ``.usdc``) rigs as UsdSkel blend shapes, through ``usd-core``
(``pip install "ctjax[usd]"``): the format of Omniverse and Audio2Face pipelines.

Reading (:func:`load_usd`)
    Every ``Mesh`` prim of the composed stage is a part (named after the prim; a repeated name gets
    its prim path), in stage order, its ``points`` (the default value, else the earliest time
    sample) and faces (``faceVertexCounts`` / ``faceVertexIndices``; a ``leftHanded`` mesh is
    reversed) in world space (``ComputeLocalToWorldTransform``). Its shapes are its
    ``skel:blendShapes`` names, each the ``UsdSkelBlendShape`` prim of the same position in
    ``skel:blendShapeTargets``: ``offsets`` on the ``pointIndices`` (sparse) or on every point
    (dense), in the mesh's own frame. Shapes are matched by name across parts (in the order of the
    mesh with the most shapes, then of the others); a part without a
    shape has zero offsets there. In-betweens are not read. A mesh inside an instance (a shared
    prototype) is an error.
Writing back (a rig read from USD)
    The source stage, with each mesh's blend shapes replaced: one ``BlendShape`` per shape that
    moves the mesh (or that the mesh had), holding only the moved points (``pointIndices``; its
    old ``normalOffsets`` and in-betweens dropped, as they no longer match), its
    ``skel:blendShapes`` / ``skel:blendShapeTargets`` and its skeleton's animation ``blendShapes``
    set to the rig's names; everything else is the source's. The stage is flattened into one file.
Writing a rig from another format
    ``/Root`` (a ``SkelRoot``, the default prim; Y up, metres), ``/Root/Skeleton`` with an animation
    ``/Root/Skeleton/Animation`` listing the shapes at weight 0, and one ``Mesh`` per part (its
    polygons, ``rightHanded``, bound to the skeleton) with its ``BlendShape`` children. Prim names
    are the part and shape names made valid identifiers; the shape names themselves are kept in
    ``skel:blendShapes``.

Files from others
    Before usd-core composes the stage, every layer it would open (sublayers, references and
    payloads, in every variant, however deep) is checked, and value clips before any value is read:
    a regular file inside the folder of the file given (unless external files are allowed), no
    search-path lookups, its size counted against the cap (:mod:`ctjax._rigs.reading`). A
    ``.usdc`` crate can hold compressed arrays that usd-core expands before ctjax sees them; ctjax
    counts the points and offsets it builds from them.

Offsets and points are float32 in USD, so a round trip is exact to float32 rounding. Every problem
with a file raises :class:`~ctjax._rigs.rig.RigError` naming the file.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .reading import EXTERNAL_HINT, Source
from .rig import Rig, RigError

__all__ = ["UsdLayout", "load_usd", "usd_bytes"]


@dataclasses.dataclass(frozen=True)
class UsdLayout:
    """What the USD writer needs to write a rig back into its source stage: the file, each part's
    ``Mesh`` prim path and point count."""

    source: str
    meshes: tuple[str, ...]
    n_points: tuple[int, ...]


def _pxr(path: Path | str) -> Any:
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt
    except ImportError as e:
        raise RigError(f"{path}: USD files are read and written with usd-core, which is not installed ({e}); "
                       "install it with: pip install \"ctjax[usd]\"") from None
    return dict(Gf=Gf, Sdf=Sdf, Tf=Tf, Usd=Usd, UsdGeom=UsdGeom, UsdSkel=UsdSkel, Vt=Vt)


def _fail(path: Path | str, problem: str) -> RigError:
    return RigError(f"{path}: {problem}")


def _tf_message(e: Exception) -> str:
    """usd-core's own words in a Tf error (``Error in 'fn' at line N in file F : 'message'``), one line."""
    text = " ".join(s.strip() for s in str(e).splitlines() if s.strip()) or type(e).__name__
    _, _, said = text.partition(" : '")
    return (said.rstrip("'") if said else text)[:200]


def _layer(pxr: dict, name: str, path: Path) -> Any:
    """The Sdf layer at ``name`` (already checked), opened by usd-core; a RigError naming ``path`` if it cannot."""
    try:
        layer = pxr["Sdf"].Layer.FindOrOpen(name)
    except Exception as e:  # Tf.ErrorException, multi-line
        layer, said = None, f" ({_tf_message(e)})"
    else:
        said = ""
    if layer is None:
        which = "not a USD file" if name == str(path) else f"{name!r:.200} is not a USD layer"
        raise _fail(path, f"{which} usd-core can open{said}")
    return layer


def _asset_file(src: Source, asset: str, resolved: str, what: str) -> Path | None:
    """The file an asset path names, checked by the rules of ``src`` (inside the folder unless
    external files are allowed, a regular file, counted against the cap); None for a layer usd-core
    makes in memory (``anon:``)."""
    if asset.startswith("anon:"):
        return None
    if os.path.isabs(asset) and not src.rules.allow_external:
        raise src.fail(f"{what} @{asset}@ is an absolute path, outside the folder of {src.path.name}; ctjax reads "
                       f"only files inside it ({EXTERNAL_HINT})")
    outer = resolved.split("[", 1)[0]  # a file inside a .usdz package: the package
    if not outer or not os.path.isabs(outer) or not os.path.lexists(outer):
        raise src.fail(f"{what} @{asset}@ names no file beside it (ctjax reads only files inside the folder of "
                       f"{src.path.name}, and none from search paths)")
    file = src.check_inside(Path(outer), f"{what} @{asset}@")
    src.charge(src.size(file, f"{what} @{asset}@"), f"{what} @{asset}@")
    return file


def _check_layers(pxr: dict, path: Path, src: Source) -> list[Any]:
    """Every layer the stage at ``path`` composes (sublayers, references and payloads, in every
    variant, however deep), checked with :func:`_asset_file` before usd-core opens it; the layers,
    which the caller keeps while it opens the stage (usd-core then reuses them)."""
    src.check_self()
    root = _layer(pxr, str(path), path)
    layers, seen, todo = [root], {root.identifier}, [root]
    while todo:
        layer = todo.pop()
        subs = set(layer.subLayerPaths)
        for asset in layer.GetCompositionAssetDependencies():
            if not asset:
                continue
            what = f"{'sublayer' if asset in subs else 'reference or payload'} of {Path(layer.realPath).name}"
            resolved = layer.ComputeAbsolutePath(asset)
            if resolved in seen:
                continue
            if _asset_file(src, asset, resolved, what) is None:
                continue
            seen.add(resolved)
            child = _layer(pxr, resolved, path)
            layers.append(child)
            todo.append(child)
    return layers


def _check_clips(pxr: dict, stage: Any, src: Source) -> None:
    """Value clips (layers usd-core opens when values are read): checked like composed layers."""
    for prim in stage.Traverse(pxr["Usd"].TraverseInstanceProxies()):
        if not prim.HasAuthoredMetadata("clips"):
            continue
        api = pxr["Usd"].ClipsAPI(prim)
        for name in api.GetClips():
            assets = list(api.ComputeClipAssetPaths(name))
            manifest = api.GetClipManifestAssetPath(name)
            for asset in assets + ([manifest] if manifest and manifest.path else []):
                _asset_file(src, asset.path, asset.resolvedPath, f"value clip of {prim.GetPath()}")


def _open(pxr: dict, path: Path, src: Source | None = None) -> Any:
    """The composed stage, every layer and value clip it names checked first (:func:`_check_layers`)."""
    if not path.exists():
        raise _fail(path, "no such file")
    src = src if src is not None else Source(path)
    layers = _check_layers(pxr, path, src)
    try:
        stage = pxr["Usd"].Stage.Open(layers[0])
    except Exception as e:  # pxr raises Tf.ErrorException with a multi-line message for unreadable files
        raise _fail(path, f"not a USD file usd-core can open ({_tf_message(e)})") from None
    if stage is None:
        raise _fail(path, "not a USD file usd-core can open")
    _check_clips(pxr, stage, src)
    return stage


def _value(attr: Any) -> Any:
    """An attribute's default value, else its earliest time sample (None if it has neither)."""
    if not attr or not attr.HasAuthoredValue():
        return None
    value = attr.Get()
    if value is None and attr.GetNumTimeSamples():
        value = attr.Get(attr.GetTimeSamples()[0])
    return value


def _array(value: Any, what: str, path: Path, width: int, dtype: Any) -> np.ndarray:
    if value is None:
        raise _fail(path, f"{what} is missing")
    a = np.asarray(value, dtype=dtype)
    if width and a.reshape(-1).size != 0 and (a.ndim != 2 or a.shape[1] != width):
        raise _fail(path, f"{what} has shape {a.shape}, expected (n, {width})")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise _fail(path, f"{what} has a non-finite value at index {int(np.argwhere(~np.isfinite(a))[0, 0])}")
    return a.reshape(-1, width) if width else a.reshape(-1)


def _faces(mesh: Any, n: int, what: str, path: Path) -> list[np.ndarray]:
    counts = _array(_value(mesh.GetFaceVertexCountsAttr()), f"{what} faceVertexCounts", path, 0, np.int64)
    flat = _array(_value(mesh.GetFaceVertexIndicesAttr()), f"{what} faceVertexIndices", path, 0, np.int64)
    if (counts < 3).any() or counts.sum() != len(flat):
        raise _fail(path, f"{what}: faceVertexCounts (sum {counts.sum()}) do not match its "
                          f"{len(flat)} faceVertexIndices, or a face has fewer than 3 vertices")
    if flat.size and (flat.min() < 0 or flat.max() >= n):
        raise _fail(path, f"{what}: a face indexes point {int(flat.max() if flat.max() >= n else flat.min())} "
                          f"outside [0, {n})")
    faces = np.split(flat, np.cumsum(counts)[:-1])
    left = mesh.GetOrientationAttr().Get() == "leftHanded"
    return [f[::-1] if left else f for f in faces]


def _blend_shapes(pxr: dict, stage: Any, prim: Any, n: int, what: str, path: Path,
                  src: Source) -> dict[str, np.ndarray]:
    """The mesh's blend shapes: name → ``(n, 3)`` float64 offsets in its own frame."""
    binding = pxr["UsdSkel"].BindingAPI(prim)
    names = _value(binding.GetBlendShapesAttr())
    targets = binding.GetBlendShapeTargetsRel().GetTargets() if binding.GetBlendShapeTargetsRel() else []
    names = [] if names is None else [str(s) for s in names]
    if len(names) != len(targets):
        raise _fail(path, f"{what}: skel:blendShapes lists {len(names)} names but skel:blendShapeTargets "
                          f"{len(targets)} targets")
    out: dict[str, np.ndarray] = {}
    for name, target in zip(names, targets):
        shape = pxr["UsdSkel"].BlendShape(stage.GetPrimAtPath(target))
        where = f"{what} blend shape {name!r} ({target})"
        if not shape:
            raise _fail(path, f"{where} is not a BlendShape prim")
        offsets = _array(_value(shape.GetOffsetsAttr()), f"{where} offsets", path, 3, np.float64)
        indices = _value(shape.GetPointIndicesAttr())
        src.charge(n * 24, f"{where}: offsets of {n} points")
        delta = np.zeros((n, 3))
        if indices is None:
            if len(offsets) != n:
                raise _fail(path, f"{where}: {len(offsets)} offsets without pointIndices, the mesh has {n} points")
            delta[:] = offsets
        else:
            idx = _array(indices, f"{where} pointIndices", path, 0, np.int64)
            if len(idx) != len(offsets):
                raise _fail(path, f"{where}: {len(offsets)} offsets but {len(idx)} pointIndices")
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise _fail(path, f"{where}: pointIndices {int(idx.min())}..{int(idx.max())} outside [0, {n})")
            delta[idx] = offsets
        if name in out:
            raise _fail(path, f"{what}: blend shape name {name!r} occurs twice")
        out[name] = delta
    return out


def _world(pxr: dict, prim: Any) -> np.ndarray:
    """``(4, 4)`` local-to-world matrix in USD's row-vector convention (``x_world = [x, 1] @ M``)."""
    m = pxr["UsdGeom"].Xformable(prim).ComputeLocalToWorldTransform(pxr["Usd"].TimeCode.Default())
    return np.array(m, dtype=np.float64)


def load_usd(path: str | os.PathLike, source: Source | None = None) -> Rig:
    """Read a UsdSkel blend-shape rig (see the module docstring): one part per ``Mesh`` prim.

    ``source``: the reading rules (:mod:`ctjax._rigs.reading`; default: those in force). Every
    layer the stage composes (sublayers, references, payloads, value clips) must be a regular file
    inside the folder of ``path`` (of the file given, for layers nested in subfolders) and is
    checked before usd-core opens it; search-path assets are not looked up.

    Returns:
        A :class:`~ctjax._rigs.rig.Rig` with world-space ``rest`` ``(V, 3)`` and ``shapes``
        ``(N, V, 3)``, and a :class:`UsdLayout` for writing back.

    Raises:
        RigError: usd-core not installed, an unreadable file, no mesh, missing points or
            offsets, indices out of range, mismatched counts, non-finite values; naming the file.
    """
    path = Path(path)
    src = source if source is not None else Source(path)
    pxr = _pxr(path)
    stage = _open(pxr, path, src)
    Usd = pxr["Usd"]
    meshes = [p for p in stage.Traverse(Usd.TraverseInstanceProxies()) if p.IsA(pxr["UsdGeom"].Mesh)]
    shared = next((p for p in meshes if p.IsInstanceProxy()), None)
    if shared is not None:
        raise _fail(path, f"mesh {shared.GetPath()} is inside an instance (its prototype is shared); ctjax "
                          "needs each mesh once: make the instance uninstanceable")
    if not meshes:
        raise _fail(path, "has no Mesh prim")
    parts, rests, shapes, polygons, offset = [], [], [], [], 0
    for prim in meshes:
        what = f"mesh {prim.GetPath()}"
        mesh = pxr["UsdGeom"].Mesh(prim)
        points = _array(_value(mesh.GetPointsAttr()), f"{what} points", path, 3, np.float64)
        m = _world(pxr, prim)
        rests.append(points @ m[:3, :3] + m[3, :3])
        src.charge(points.nbytes, f"{what}: {len(points)} points")
        shapes.append({k: d @ m[:3, :3]
                       for k, d in _blend_shapes(pxr, stage, prim, len(points), what, path, src).items()})
        polygons += [f + offset for f in _faces(mesh, len(points), what, path)]
        offset += len(points)
        parts.append(str(prim.GetPath()) if prim.GetName() in parts else prim.GetName())
    names = list(dict.fromkeys(k for s in sorted(shapes, key=len, reverse=True) for k in s))
    src.charge(2 * len(names) * sum(r.size for r in rests) * 8, f"{len(names)} shapes of {len(meshes)} meshes")
    rest = np.concatenate(rests)
    deltas = [np.concatenate([s.get(k, np.zeros_like(r)) for s, r in zip(shapes, rests)]) for k in names]
    layout = UsdLayout(str(path), tuple(str(p.GetPath()) for p in meshes), tuple(len(r) for r in rests))
    vertex_part = np.repeat(np.arange(len(parts), dtype=np.int32), [len(r) for r in rests])
    return Rig(rest, polygons, names, rest[None] + np.asarray(deltas).reshape(len(names), *rest.shape),
               source=str(path), parts=tuple(parts), vertex_part=vertex_part, layout=layout)


def _moved(delta: np.ndarray, extent: float) -> np.ndarray:
    """Ids of the points a shape moves (beyond float32 resolution of the part's size)."""
    return np.flatnonzero(np.abs(delta).max(axis=1) > 1e-7 * max(extent, 1e-30))


def _set_shapes(pxr: dict, stage: Any, prim: Any, rest_world: np.ndarray, world_deltas: dict[str, np.ndarray],
                had: set[str], m: np.ndarray) -> list[str]:
    """Replace ``prim``'s blend shapes by ``world_deltas`` (name → ``(n, 3)`` world offsets); return
    the names written. A shape the mesh did not have is written only where it moves the mesh."""
    Sdf, Tf, Vt, UsdSkel = pxr["Sdf"], pxr["Tf"], pxr["Vt"], pxr["UsdSkel"]
    binding = UsdSkel.BindingAPI.Apply(prim)
    old = dict(zip([str(s) for s in (_value(binding.GetBlendShapesAttr()) or [])],
                   binding.GetBlendShapeTargetsRel().GetTargets()))
    inv = np.linalg.inv(m[:3, :3])
    extent = float(np.ptp(rest_world, axis=0).max()) if len(rest_world) else 0.0
    names, targets, taken = [], [], {str(p.GetName()) for p in prim.GetChildren()}
    for name, delta in world_deltas.items():
        moved = _moved(delta, extent)
        if name not in had and not moved.size:
            continue
        target = old.get(name)
        if target is None:
            base = Tf.MakeValidIdentifier(name)
            child = next(c for c in (base, *(f"{base}_{i}" for i in range(1, len(taken) + 2))) if c not in taken)
            taken.add(child)
            target = prim.GetPath().AppendChild(child)
        shape = UsdSkel.BlendShape.Define(stage, target)
        for stale in [a.GetName() for a in shape.GetPrim().GetAttributes()
                      if a.GetName() == "normalOffsets" or a.GetName().startswith("inbetweens:")]:
            shape.GetPrim().RemoveProperty(stale)  # normals and in-betweens of the old shape
        local = (delta[moved] @ inv).astype(np.float32)
        shape.CreateOffsetsAttr().Set(Vt.Vec3fArray.FromNumpy(local))
        shape.CreatePointIndicesAttr().Set(Vt.IntArray.FromNumpy(moved.astype(np.int32)))
        names.append(name)
        targets.append(target)
    for name, target in old.items():
        if name not in names and stage.GetPrimAtPath(target):
            stage.RemovePrim(target)
    binding.CreateBlendShapesAttr().Set(Vt.TokenArray(names))
    binding.CreateBlendShapeTargetsRel().SetTargets([Sdf.Path(str(t)) for t in targets])
    return names


def _animations(pxr: dict, stage: Any, names: list[str]) -> None:
    """Every SkelAnimation lists the rig's shapes (weight 0 for a shape it did not list)."""
    Vt, UsdSkel = pxr["Vt"], pxr["UsdSkel"]
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Animation):
            anim = UsdSkel.Animation(prim)
            old = [str(s) for s in (_value(anim.GetBlendShapesAttr()) or [])]
            weights = _value(anim.GetBlendShapeWeightsAttr())
            weights = dict(zip(old, [] if weights is None else list(weights)))
            anim.CreateBlendShapesAttr().Set(Vt.TokenArray(names))
            anim.CreateBlendShapeWeightsAttr().Set(Vt.FloatArray([float(weights.get(n, 0.0)) for n in names]))


def _part_ids(rig: Rig) -> list[np.ndarray]:
    return [np.flatnonzero(rig.vertex_part == p) for p in range(len(rig.parts))]


def _write_back(pxr: dict, rig: Rig, layout: UsdLayout, path: Path) -> Any:
    stage = pxr["Usd"].Stage.Open(_open(pxr, Path(layout.source)).Flatten())  # edits never touch the source
    for mesh_path, n, ids in zip(layout.meshes, layout.n_points, _part_ids(rig)):
        prim = stage.GetPrimAtPath(mesh_path)
        points = None if not prim else _value(pxr["UsdGeom"].Mesh(prim).GetPointsAttr())
        if points is None or len(points) != n or len(ids) != n:
            raise _fail(path, f"mesh {mesh_path} of {layout.source} changed since it was read")
        m = _world(pxr, prim)
        moved = float(np.abs(np.asarray(points, np.float64) @ m[:3, :3] + m[3, :3] - rig.rest[ids]).max(initial=0.0))
        if moved > 1e-5 * float(np.linalg.norm(np.ptp(rig.rest, axis=0))):  # float32 storage: 1e-7
            raise _fail(path, f"the rig's rest differs from mesh {mesh_path}'s by up to {moved:.3g}; writing back "
                              "changes only the blend shapes: save this rig to another format (.npz, an OBJ folder)")
        had = {str(s) for s in (_value(pxr["UsdSkel"].BindingAPI(prim).GetBlendShapesAttr()) or [])}
        deltas = {k: s[ids] - rig.rest[ids] for k, s in zip(rig.names, rig.shapes)}
        _set_shapes(pxr, stage, prim, rig.rest[ids], deltas, had, m)
    _animations(pxr, stage, list(rig.names))
    return stage


def _fresh(pxr: dict, rig: Rig) -> Any:
    Usd, UsdGeom, UsdSkel, Vt, Tf, Gf = (pxr[k] for k in ("Usd", "UsdGeom", "UsdSkel", "Vt", "Tf", "Gf"))
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdSkel.Root.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(stage, "/Root/Skeleton")
    skel.CreateJointsAttr().Set(Vt.TokenArray(["root"]))
    skel.CreateBindTransformsAttr().Set(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    skel.CreateRestTransformsAttr().Set(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    anim = UsdSkel.Animation.Define(stage, "/Root/Skeleton/Animation")
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    taken = {"Skeleton"}
    for name in rig.parts:
        base = Tf.MakeValidIdentifier(name)
        prim_name = next(c for c in (base, *(f"{base}_{i}" for i in range(1, len(taken) + 2))) if c not in taken)
        taken.add(prim_name)
        part, _ = rig.select_parts([name])
        mesh = UsdGeom.Mesh.Define(stage, f"/Root/{prim_name}")
        points = part.rest.astype(np.float32)
        mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(points))
        valid = part.polygons >= 0
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(valid.sum(axis=1).astype(np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(part.polygons[valid].astype(np.int32)))
        mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        _set_shapes(pxr, stage, mesh.GetPrim(), part.rest, dict(zip(part.names, part.deltas)), set(), np.eye(4))
    _animations(pxr, stage, list(rig.names))
    return stage


def usd_bytes(rig: Rig, path: Path) -> bytes:
    """The bytes of ``rig`` as a USD file (``.usda`` text, ``.usd`` / ``.usdc`` crate; see the module
    docstring)."""
    pxr = _pxr(path)
    stage = _write_back(pxr, rig, rig.layout, path) if isinstance(rig.layout, UsdLayout) else _fresh(pxr, rig)
    suffix = path.suffix.lower()
    with tempfile.TemporaryDirectory(prefix="ctjax-usd-") as tmp:
        out = Path(tmp) / f"out{suffix}"
        args = {"format": "usdc"} if suffix == ".usd" else {}
        if not stage.Flatten().Export(str(out), args=args):  # one self-contained layer
            raise _fail(path, "usd-core could not write it")
        return out.read_bytes()
