"""Scenes built in Blender itself (``bpy``) for the Blender round-trip tests, and what they hold.

A four-object head, each object a small generated mesh with shape keys under shared names:
``head`` (a latitude-longitude sphere, quads and pole triangles), ``mouth`` (a torus),
``eyes`` (two small spheres in one object) and ``lashes`` (a strip of quads, without ``jawOpen``:
a key missing on an object). Every key moves only part of each connected piece, so Deformation
Transfer's default anchors (the static vertices) hold every piece.

Variants (keywords of :func:`build_head`): ``flat`` (flat shading: the exporters split every
vertex per face), ``uvs`` (a UV map with a seam, and one material per object), ``parented``
(``eyes`` a child of ``head``, which has a non-identity location, rotation and non-uniform scale),
``lids`` (the ``eyes`` object also holds an upper and a lower lid around each eye whose rims lie
exactly on each other as separate vertices: coincident but not shared, as in the ICT head; ``blink``
lowers the upper lids, so that the rims move apart there), ``triangles`` (every face split into
triangles by a fan from its first vertex before Blender sees it, so that the mesh's own triangles
are those Blender exports), ``stretch`` (the positions scaled per axis: a character of another
shape, built without keys with ``keys=False``). :func:`head_arrays` gives the arrays of any variant.
"""

from __future__ import annotations

import numpy as np

KEYS = ("jawOpen", "smile", "blink")


def sphere(rings: int = 5, segments: int = 10, radius: float = 1.0, center=(0.0, 0.0, 0.0)):
    """A latitude-longitude sphere: ``(V, 3)`` vertices and faces (quads, triangles at the poles)."""
    theta = np.linspace(0, np.pi, rings + 2)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 0, 1]], ring, [[0, 0, -1]]]) * radius + np.asarray(center)
    idx = 1 + np.arange(rings * segments).reshape(rings, segments)
    nxt = np.roll(idx, -1, axis=1)
    faces = [[0, idx[0, j], nxt[0, j]] for j in range(segments)]
    faces += [[idx[i, j], idx[i + 1, j], nxt[i + 1, j], nxt[i, j]] for i in range(rings - 1) for j in range(segments)]
    last = len(verts) - 1
    faces += [[idx[-1, j], last, nxt[-1, j]] for j in range(segments)]
    return verts, [[int(v) for v in f] for f in faces]


def torus(n: int = 8, m: int = 4, big: float = 0.35, small: float = 0.08, center=(0.0, -0.9, -0.35)):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n, endpoint=False), np.linspace(0, 2 * np.pi, m, endpoint=False),
                       indexing="ij")
    x = (big + small * np.cos(v)) * np.cos(u)
    z = (big + small * np.cos(v)) * np.sin(u) * 0.4
    y = small * np.sin(v)
    verts = np.stack([x, y, z], -1).reshape(-1, 3) + np.asarray(center)
    idx = np.arange(n * m).reshape(n, m)
    faces = [[int(idx[i, j]), int(idx[(i + 1) % n, j]), int(idx[(i + 1) % n, (j + 1) % m]), int(idx[i, (j + 1) % m])]
             for i in range(n) for j in range(m)]
    return verts, faces


def strip(n: int = 6, center=(0.0, -0.95, 0.45)):
    x = np.linspace(-0.6, 0.6, n)
    verts = np.concatenate([np.stack([x, np.zeros(n), np.zeros(n)], -1),
                            np.stack([x, -0.1 * np.ones(n), 0.08 * np.ones(n)], -1)]) + np.asarray(center)
    faces = [[i, i + 1, n + i + 1, n + i] for i in range(n - 1)]
    return verts, faces


def key_offsets(name: str, part: str, co: np.ndarray) -> np.ndarray | None:
    """The offsets ``(V, 3)`` of key ``name`` on ``part`` at local positions ``co`` (None: no key)."""
    x, y, z = co[:, 0], co[:, 1], co[:, 2]
    if name == "jawOpen":
        if part == "lashes":
            return None
        lo = np.clip(z.min() + 0.5 * np.ptp(z) - z, 0, None)  # the bottom half of each piece only
        return np.stack([0 * x, 0.1 * lo, -0.4 * lo], -1)
    if name == "smile":
        side = np.clip(np.abs(x) - 0.3, 0, None) * np.clip(-y - 0.5, 0, None)  # the front corners only
        return np.stack([0.3 * side * np.sign(x), -0.1 * side, 0.5 * side], -1)
    if name == "blink":
        up = np.clip(z - z.min() - 0.6 * np.ptp(z), 0, None)  # the top of each piece only
        return np.stack([0 * x, 0.05 * up, -0.5 * up], -1)
    raise KeyError(name)


def lids(center, radius: float = 0.15, rings: int = 3, segments: int = 6):
    """Two lids around an eye ``sphere(rings, segments, radius, center)``: a sphere 15 % larger cut at
    its second ring into an upper and a lower cap, each with its own copy of that ring (their rims:
    coincident, not shared). Returns ``(verts, faces, upper)``: the upper lid's vertex ids."""
    verts, faces = sphere(rings, segments, 1.15 * radius, center)
    rim = 1 + segments + np.arange(segments)  # the second ring
    upper_n = 1 + 2 * segments
    lower = np.concatenate([rim, np.arange(upper_n, len(verts))])  # the lower cap's own vertices
    new_id = {int(v): upper_n + i for i, v in enumerate(lower)}
    up = [f for f in faces if max(f) < upper_n]
    down = [[new_id[v] for v in f] for f in faces if min(f) >= rim[0]]
    return np.concatenate([verts[:upper_n], verts[lower]]), up + down, np.arange(upper_n)


def _parts(with_lids: bool = False):
    eyes_v, eyes_f, upper = [], [], []
    for x in (0.35, -0.35):
        pieces = [(*sphere(3, 6, 0.15, (x, -0.75, 0.3)), np.zeros(0, np.int64))]
        if with_lids:
            pieces.append(lids((x, -0.75, 0.3)))
        for v, f, up in pieces:
            start = sum(len(p) for p in eyes_v)
            eyes_f += [[i + start for i in face] for face in f]
            upper += (up + start).tolist()
            eyes_v.append(v)
    return ({"head": sphere(), "mouth": torus(), "eyes": (np.concatenate(eyes_v), eyes_f), "lashes": strip()},
            np.asarray(upper, dtype=np.int64))


def head_arrays(*, lids: bool = False, triangles: bool = False, stretch=(1.0, 1.0, 1.0)) -> dict:
    """Per object of the head as :func:`build_head` makes it (no parenting): ``(verts (V, 3) world,
    faces (list of vertex-id lists), keys {name: (V, 3) offsets})``."""
    parts, lid_ids = _parts(with_lids=lids)
    out = {}
    for name, (verts, faces) in parts.items():
        if triangles:
            faces = [[f[0], f[k], f[k + 1]] for f in faces for k in range(1, len(f) - 1)]
        keys = {}
        for key in KEYS:
            d = key_offsets(key, name, verts)
            if d is not None:
                if key == "blink" and name == "eyes" and len(lid_ids):
                    d = d.copy()
                    d[lid_ids, 2] -= 0.04  # the upper lids close: their rims leave the lower lids'
                keys[key] = d
        out[name] = (verts * np.asarray(stretch), faces, keys)
    return out


def build_head(bpy, *, flat: bool = False, uvs: bool = False, parented: bool = False, lids: bool = False,
               triangles: bool = False, stretch=(1.0, 1.0, 1.0), keys: bool = True) -> None:
    """Replace Blender's scene by the four-object head (see the module docstring)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    objects = {}
    for name, (verts, faces, offsets) in head_arrays(lids=lids, triangles=triangles, stretch=stretch).items():
        mesh = bpy.data.meshes.new(name)
        mesh.from_pydata(verts.tolist(), [], faces)
        (mesh.shade_flat if flat else mesh.shade_smooth)()
        if uvs:
            _add_uvs(mesh, verts)
            mat = bpy.data.materials.new(f"{name}_mat")
            mat.diffuse_color = (0.2 + 0.2 * len(objects), 0.5, 0.7, 1.0)
            mesh.materials.append(mat)
        obj = bpy.data.objects.new(name, mesh)
        scene.collection.objects.link(obj)
        if keys:
            obj.shape_key_add(name="Basis", from_mix=False)
            for key, d in offsets.items():
                kb = obj.shape_key_add(name=key, from_mix=False)
                kb.data.foreach_set("co", (verts + d).astype(np.float32).ravel())
        objects[name] = obj
    if parented:
        head = objects["head"]
        head.location = (0.1, 0.2, 1.5)
        head.rotation_euler = (0.3, 0.0, 0.5)
        head.scale = (1.2, 1.0, 0.9)
        objects["eyes"].parent = head
        objects["eyes"].location = (0.0, -0.05, 0.02)
    bpy.context.view_layer.update()


def shuffle_scene(bpy, seed: int = 3) -> None:
    """Every object's vertices and faces put in a random order (``sort_elements`` RANDOMIZE), as
    another exporter or an edit in Blender numbers them."""
    for obj in bpy.context.scene.objects:
        bpy.context.view_layer.objects.active = obj
        obj.select_set(True)
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.select_all(action="SELECT")
        bpy.ops.mesh.sort_elements(type="RANDOMIZE", elements={"VERT", "FACE"}, seed=seed)
        bpy.ops.object.mode_set(mode="OBJECT")
        obj.select_set(False)


def _add_uvs(mesh, verts: np.ndarray) -> None:
    """A spherical UV map, cut where the longitude wraps (a seam: vertices there get two UVs)."""
    layer = mesh.uv_layers.new(name="UVMap")
    c = verts - verts.mean(axis=0)
    u = (np.arctan2(c[:, 1], c[:, 0]) / (2 * np.pi)) % 1.0
    v = 0.5 + np.arcsin(np.clip(c[:, 2] / np.maximum(np.linalg.norm(c, axis=1), 1e-12), -1, 1)) / np.pi
    for poly in mesh.polygons:
        ids = list(poly.vertices)
        us = u[ids].copy()
        if us.max() - us.min() > 0.5:  # the face crosses the seam: unwrap it on the far side
            us[us < 0.5] += 1.0
        for loop, uu, vid in zip(poly.loop_indices, us, ids):
            layer.data[loop].uv = (float(uu), float(v[vid]))


def scene_state(bpy) -> dict[str, dict]:
    """Per mesh object: its world matrix, parent name, materials, UV layer names and their per-loop
    values (name → ``(L, 2)``), world rest and world key positions (name → ``(V, 3)`` float64), and
    its faces (vertex-id tuples, in order)."""
    out = {}
    for obj in bpy.context.scene.objects:
        if obj.type != "MESH":
            continue
        m = np.array([list(r) for r in obj.matrix_world], dtype=np.float64)
        mesh = obj.data
        n = len(mesh.vertices)

        def world(data):
            flat = np.empty(3 * n, np.float32)
            data.foreach_get("co", flat)
            return flat.reshape(n, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]

        keys = {}
        rest = world(mesh.vertices)
        if mesh.shape_keys is not None:
            ref = mesh.shape_keys.reference_key.name
            rest = world(mesh.shape_keys.reference_key.data)
            keys = {kb.name: world(kb.data) for kb in mesh.shape_keys.key_blocks if kb.name != ref}
        uv_values = {}
        for layer in mesh.uv_layers:
            flat = np.empty(2 * len(mesh.loops), np.float32)
            layer.data.foreach_get("uv", flat)
            uv_values[layer.name] = flat.reshape(-1, 2)
        faces = [tuple(p.vertices) for p in mesh.polygons]
        out[obj.name] = dict(matrix=m, parent=obj.parent.name if obj.parent else None, faces=faces,
                             materials=[s.material.name for s in obj.material_slots if s.material],
                             uvs=[layer.name for layer in mesh.uv_layers], uv_values=uv_values, rest=rest, keys=keys,
                             smooth=bool(np.all([p.use_smooth for p in mesh.polygons])))
    return out


#: The ICT head (``shared/data/ict_facekit/ict_head.npz``) as four Blender objects, by its parts.
ICT_OBJECTS = {"head": ("face", "head_and_neck", "eye_socket_left", "eye_socket_right"),
               "mouth": ("mouth_socket", "gums_and_tongue", "teeth"),
               "eyes": ("eyeball_left", "eyeball_right", "lacrimal_fluid_left", "lacrimal_fluid_right",
                        "eye_blend_left", "eye_blend_right", "eye_occlusion_left", "eye_occlusion_right"),
               "lashes": ("eyelashes_left", "eyelashes_right")}


def build_ict_head(bpy, data, rest: np.ndarray, keys: dict, *, flat: bool = False) -> None:
    """Replace Blender's scene by the ICT head ``data`` (its npz arrays) with vertex positions
    ``rest`` ``(V, 3)`` as four objects (:data:`ICT_OBJECTS`), each under a transform, with shape
    keys ``{name: (V, 3) offsets}`` (none when empty)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    names = [str(n) for n in data["part_names"]]
    vertex_part, polygons = data["vertex_part"], data["polygons"]
    for obj_name, parts in ICT_OBJECTS.items():
        ids = [names.index(p) for p in parts]
        vs = np.flatnonzero(np.isin(vertex_part, ids))
        new = np.full(len(rest), -1)
        new[vs] = np.arange(len(vs))
        faces = [[int(new[v]) for v in p if v >= 0] for p in polygons[np.isin(vertex_part[polygons[:, 0]], ids)]]
        mesh = bpy.data.meshes.new(obj_name)
        mesh.from_pydata(rest[vs].tolist(), [], faces)
        (mesh.shade_flat if flat else mesh.shade_smooth)()
        obj = bpy.data.objects.new(obj_name, mesh)
        bpy.context.scene.collection.objects.link(obj)
        obj.location = (0.0, 1.0, 2.0)
        if keys:
            obj.shape_key_add(name="Basis", from_mix=False)
            for key, delta in keys.items():
                kb = obj.shape_key_add(name=key, from_mix=False)
                kb.data.foreach_set("co", (rest[vs] + delta[vs]).astype(np.float32).ravel())
    bpy.context.view_layer.update()
