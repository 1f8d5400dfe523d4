"""What a mesh file carries beside its geometry, written back after a repair.

A repair's output mesh keeps the input's faces that no region touched, in their file order and
with the same vertex ids, and appends the new faces (and new vertices) after them
(`pipeline.rounds`).  This module writes that mesh back *in the input's file*, changed only
where the repair changed it:

OBJ: every line of the input is written as it was (comments, `mtllib`, `usemtl`, `g`/`o`/`s`,
every `v`/`vt`/`vn`, and each untouched face's line with its `v/vt/vn` corners), except the
lines of the faces the repair removed.  After them come the new vertices, and the new faces
grouped by material, each group under the `usemtl` (and `s`) that the faces around its rim
carry (the majority where they differ).  A new face that is a removed face again (a flip-back
reverses one) keeps that face's corners, reversed with it.  Other new faces get UVs by a
harmonic map (cotangent weights) of their patch pinned to the rim's own UVs, when every rim
vertex has one UV among the kept faces around it (the rim lies in one chart); otherwise they
get none, and `carry` says which and why.  Where the input has normals, each new face gets
its own (flat) normal.

PLY: every element and every vertex and face property (colours, normals, custom) with its
declared type, the kept vertices' and faces' values exactly; a new vertex takes the values of
the nearest input vertex (its position its own), the faces of a new patch those of its rim's
most common face.  Written as binary little-endian PLY.

GLB and GLTF (`_carry_gltf`): the whole document is kept and only the mesh primitive's
accessors are new.  STL and OFF carry nothing more than their triangles.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .mesh import MeshError, PolyMesh, first_line


@dataclass
class ObjFace:
    line: int                    # index of its line in ObjDocument.lines
    vt: list[int]                # 0-based texture coordinate per corner, -1 where none
    vn: list[int]                # 0-based normal per corner, -1 where none
    material: str | None         # the `usemtl` in effect
    smooth: str | None           # the `s` in effect


@dataclass
class ObjDocument:
    lines: list[str]
    faces: list[ObjFace]
    n_vertices: int
    uv: np.ndarray               # (T, 2) texture coordinates, file order
    n_normals: int

    @classmethod
    def parse(cls, text: str) -> "ObjDocument":
        lines = text.splitlines(keepends=True)
        faces: list[ObjFace] = []
        nv = nvn = 0
        uv: list[list[float]] = []
        material = smooth = None
        for i, line in enumerate(lines):
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            if tag == "v":
                nv += 1
            elif tag == "vt":
                try:
                    uv.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
                except (IndexError, ValueError):
                    raise MeshError(f"bad texture coordinate on line {i + 1}") from None
            elif tag == "vn":
                nvn += 1
            elif tag == "usemtl":
                material = line.strip()[len("usemtl"):].strip() or None
            elif tag == "s":
                smooth = parts[1] if len(parts) > 1 else None
            elif tag == "f":
                vt, vn = [], []
                for tok in parts[1:]:
                    sub = tok.split("/")
                    vt.append(_index(sub[1], len(uv)) if len(sub) > 1 and sub[1] else -1)
                    vn.append(_index(sub[2], nvn) if len(sub) > 2 and sub[2] else -1)
                faces.append(ObjFace(i, vt, vn, material, smooth))
        return cls(lines, faces, nv, np.array(uv, dtype=np.float64).reshape(-1, 2), nvn)


def _index(tok: str, count: int) -> int:
    i = int(tok)
    return i - 1 if i > 0 else count + i


@dataclass
class Carried:
    data: bytes
    no_uv: list[int] = field(default_factory=list)   # new faces (output ids) left without UVs
    why: str = ""
    not_carried: str = ""        # why the file holds the geometry only, when it does

    def notes(self) -> dict:
        """What a record says of it."""
        if self.not_carried:
            return {"attributes": f"not carried: {self.not_carried}"}
        return {"no_uv_faces": self.no_uv, "no_uv_why": self.why} if self.no_uv else {}


def kept_faces(before: PolyMesh, after: PolyMesh) -> np.ndarray:
    """(n_kept,) the input face of each of the output's leading kept faces: the output's faces
    start with a subsequence of the input's, in order (a repair only removes and appends)."""
    b = [tuple(r[r >= 0]) for r in before.faces]
    out = []
    j = 0
    for i, row in enumerate(after.faces):
        f = tuple(row[row >= 0])
        while j < len(b) and b[j] != f:
            j += 1
        if j == len(b):
            break
        out.append(j)
        j += 1
    return np.array(out, dtype=np.int64)


def carry(data: bytes, ext: str, before: PolyMesh, after: PolyMesh) -> Carried:
    """The file of `after` in the format of `ext`, carrying what the input file `data` (whose
    mesh is `before`) holds beside the geometry, where the format allows it.  Never loses the
    repair: a file whose attributes cannot be carried (a glTF of several meshes, a malformed
    `vt` index, ...) is written as geometry only, and `not_carried` says why."""
    from .io import mesh_bytes

    ext = ext.lower()
    try:
        if ext == ".ply":
            return _carry_ply(data, before, after)
        if ext in (".glb", ".gltf"):
            return _carry_gltf(data, ext, before, after)
        if ext == ".obj":
            return _carry_obj(ObjDocument.parse(data.decode("utf-8", errors="surrogateescape")), before, after)
    except Exception as exc:      # attributes are carried where they can be; the geometry always is
        return Carried(mesh_bytes(after, ext), not_carried=first_line(exc) or type(exc).__name__)
    return Carried(mesh_bytes(after, ext))


def _cycle_key(f) -> tuple:
    f = list(f)
    k = int(np.argmin(f))
    return tuple(f[k:] + f[:k])


def _carry_obj(doc: ObjDocument, before: PolyMesh, after: PolyMesh) -> Carried:
    if len(doc.faces) != before.n_faces or doc.n_vertices != before.n_vertices:
        raise MeshError("the OBJ file does not match its mesh")
    kept = kept_faces(before, after)
    n_kept = len(kept)
    removed = np.setdiff1d(np.arange(before.n_faces), kept)
    dropped = {doc.faces[i].line for i in removed}
    new_rows = [r[r >= 0].tolist() for r in after.faces[n_kept:]]

    # a new face that is a removed face again, the same way round or reversed (a flip-back)
    by_cycle = {}
    for i in removed:
        r = before.faces[i]
        by_cycle[_cycle_key(r[r >= 0].tolist())] = (int(i), False)
        by_cycle.setdefault(_cycle_key(r[r >= 0].tolist()[::-1]), (int(i), True))
    corners_vt: list[list[int] | None] = []
    corners_vn: list[list[int] | None] = []
    origin: list[int | None] = []
    for row in new_rows:
        hit = by_cycle.get(_cycle_key(row))
        if hit is None:
            corners_vt.append(None)
            corners_vn.append(None)
            origin.append(None)
            continue
        i, rev = hit
        src = before.faces[i][before.faces[i] >= 0].tolist()
        pos = {v: k for k, v in enumerate(src)}
        f = doc.faces[i]
        corners_vt.append([f.vt[pos[v]] for v in row])
        corners_vn.append([f.vn[pos[v]] for v in row] if not rev else [-1] * len(row))
        origin.append(i)

    # material and smoothing of each new face: its own where it is a removed face again,
    # else the majority around its patch's rim (faces kept that share a vertex with it)
    # the faces whose attributes are known: the kept ones and the removed ones made again
    known = [(before.faces[i][before.faces[i] >= 0].tolist(), int(i), doc.faces[i].vt) for i in kept]
    known += [(new_rows[n], origin[n], corners_vt[n]) for n in range(len(new_rows)) if origin[n] is not None]
    vert_faces: dict[int, list[int]] = {}
    for row, i, _ in known:
        for v in row:
            vert_faces.setdefault(v, []).append(i)
    patches = _patches(new_rows)
    material: list[str | None] = [None] * len(new_rows)
    smooth: list[str | None] = [None] * len(new_rows)
    for patch in patches:
        around = [i for n in patch for v in new_rows[n] for i in vert_faces.get(v, [])]
        mats = Counter(doc.faces[i].material for i in around)
        sms = Counter(doc.faces[i].smooth for i in around)
        m = mats.most_common(1)[0][0] if mats else (doc.faces[-1].material if doc.faces else None)
        s = sms.most_common(1)[0][0] if sms else None
        for n in patch:
            if origin[n] is not None:
                material[n], smooth[n] = doc.faces[origin[n]].material, doc.faces[origin[n]].smooth
            else:
                material[n], smooth[n] = m, s

    # UVs of the other new faces: a harmonic map pinned to the rim's UVs, where one chart
    new_uv = np.zeros((0, 2))
    no_uv: list[int] = []
    why = ""
    has_uv = len(doc.uv) > 0 and any(t >= 0 for f in doc.faces for t in f.vt)
    if has_uv:
        vert_uv: dict[int, set[int]] = {}
        for row, _, vts in known:
            for v, t in zip(row, vts):
                if t >= 0:
                    vert_uv.setdefault(v, set()).add(t)
        pending = [n for n in range(len(new_rows)) if corners_vt[n] is None]
        uv_rows: list[list[float]] = []
        for patch in _patches([new_rows[n] for n in pending]):
            faces_p = [pending[n] for n in patch]
            verts = sorted({v for n in faces_p for v in new_rows[n]})
            pinned = {v: vert_uv[v] for v in verts if v in vert_uv}
            if not pinned or any(len(t) > 1 for t in pinned.values()):
                no_uv += faces_p
                why = ("the rim spans a UV seam (a rim vertex has two UVs)" if pinned
                       else "no kept face with UVs touches the patch")
                continue
            fixed = {v: doc.uv[next(iter(t))] for v, t in pinned.items()}
            solved = harmonic_uv(after.vertices, [new_rows[n] for n in faces_p], fixed)
            base = len(doc.uv) + len(uv_rows)
            free = [v for v in verts if v not in pinned]
            uv_rows += [solved[v].tolist() for v in free]
            slot = {v: base + k for k, v in enumerate(free)}
            index = {v: (next(iter(pinned[v])) if v in pinned else slot[v]) for v in verts}
            for n in faces_p:
                corners_vt[n] = [index[v] for v in new_rows[n]]
        new_uv = np.array(uv_rows, dtype=np.float64).reshape(-1, 2)

    # normals: a flat one per new face that has none, where the input uses normals
    has_vn = doc.n_normals > 0
    normals = []
    if has_vn:
        fn = PolyMesh(after.vertices, after.faces[n_kept:]).face_normals()
        for n in range(len(new_rows)):
            if corners_vn[n] is None or any(t < 0 for t in corners_vn[n]):
                corners_vn[n] = [doc.n_normals + len(normals)] * len(new_rows[n])
                normals.append(fn[n])

    out = [line for i, line in enumerate(doc.lines) if i not in dropped]
    if out and not out[-1].endswith("\n"):
        out[-1] += "\n"
    extra_v = after.vertices[before.n_vertices:]
    if len(extra_v) or len(new_uv) or normals or new_rows:
        out.append("# meshfim: the repair's new vertices and faces\n")
    out += [f"v {x!r} {y!r} {z!r}\n" for x, y, z in extra_v.tolist()]
    out += [f"vt {u!r} {v!r}\n" for u, v in new_uv.tolist()]
    out += [f"vn {x!r} {y!r} {z!r}\n" for x, y, z in np.asarray(normals).reshape(-1, 3).tolist()]
    state = (object(), object())
    for n in sorted(range(len(new_rows)), key=lambda n: (str(material[n]), str(smooth[n]), n)):
        if (material[n], smooth[n]) != state:
            if material[n] is not None:
                out.append(f"usemtl {material[n]}\n")
            out.append(f"s {smooth[n] if smooth[n] is not None else 'off'}\n")
            state = (material[n], smooth[n])
        out.append("f " + " ".join(_corner(v, corners_vt[n][k] if corners_vt[n] else -1,
                                            corners_vn[n][k] if corners_vn[n] else -1)
                                   for k, v in enumerate(new_rows[n])) + "\n")
    no_uv_ids = sorted(n_kept + n for n in no_uv)
    return Carried("".join(out).encode("utf-8", errors="surrogateescape"), no_uv_ids, why)


def _corner(v: int, t: int, n: int) -> str:
    if t < 0 and n < 0:
        return str(v + 1)
    if n < 0:
        return f"{v + 1}/{t + 1}"
    return f"{v + 1}/{t + 1 if t >= 0 else ''}/{n + 1}"


def _patches(rows: list[list[int]]) -> list[list[int]]:
    """The rows grouped into edge-connected patches (indices into `rows`)."""
    parent = list(range(len(rows)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    owner: dict[tuple, int] = {}
    for n, r in enumerate(rows):
        for a, b in zip(r, r[1:] + r[:1]):
            e = (min(a, b), max(a, b))
            if e in owner:
                parent[find(n)] = find(owner[e])
            else:
                owner[e] = n
    groups: dict[int, list[int]] = {}
    for n in range(len(rows)):
        groups.setdefault(find(n), []).append(n)
    return list(groups.values())


def harmonic_uv(vertices: np.ndarray, faces: list[list[int]], fixed: dict) -> dict:
    """UVs of the faces' free vertices: the harmonic map (cotangent weights on the faces' fan
    triangles) with the vertices of `fixed` pinned to their UVs.  It reproduces any map that
    is linear on a flat patch exactly."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    verts = sorted({v for f in faces for v in f})
    free = [v for v in verts if v not in fixed]
    if not free:
        return {}
    col = {v: k for k, v in enumerate(free)}
    rows, cols, vals = [], [], []
    rhs = np.zeros((len(free), 2))
    diag = np.zeros(len(free))
    for f in faces:
        for j in range(1, len(f) - 1):
            tri = (f[0], f[j], f[j + 1])
            for k in range(3):
                i, a, b = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
                # the angle at i weighs the edge (a, b)
                u, w = vertices[a] - vertices[i], vertices[b] - vertices[i]
                cot = float(np.dot(u, w) / max(np.linalg.norm(np.cross(u, w)), 1e-300)) / 2
                for p, q in ((a, b), (b, a)):
                    if p not in col:
                        continue
                    diag[col[p]] += cot
                    if q in col:
                        rows.append(col[p])
                        cols.append(col[q])
                        vals.append(-cot)
                    else:
                        rhs[col[p]] += cot * np.asarray(fixed[q], dtype=np.float64)
    A = sp.csr_matrix((vals + diag.tolist(), (rows + list(range(len(free))), cols + list(range(len(free))))),
                      shape=(len(free), len(free)))
    sol = np.column_stack([spsolve(A.tocsc(), rhs[:, 0]), spsolve(A.tocsc(), rhs[:, 1])])
    return {v: sol[col[v]] for v in free}


# --- PLY: every element and property as the input had them -----------------------------------

@dataclass
class PlyElement:
    name: str
    props: list                  # (name, type) or (name, "list", count type, item type)
    columns: dict                # name -> (count,) array, or a list of (k,) arrays for a list property

    @property
    def count(self) -> int:
        c = next(iter(self.columns.values()), [])
        return len(c)


def read_ply_elements(data: bytes) -> list[PlyElement]:
    """Every element of a PLY file with every property (ASCII or binary)."""
    from .io import ply_header

    fmt, header, body = ply_header(data)
    elements = [(el["name"], el["count"], el["props"]) for el in header]
    out = []
    if fmt == "ascii":
        tokens = data[body:].split()
        pos = 0
        for name, count, props in elements:
            cols = {pr[0]: [] for pr in props}
            for _ in range(count):
                for pr in props:
                    if len(pr) == 2:
                        cols[pr[0]].append(float(tokens[pos]))
                        pos += 1
                    else:
                        k = int(tokens[pos])
                        cols[pr[0]].append(np.array(tokens[pos + 1:pos + 1 + k], dtype=np.dtype(pr[3])))
                        pos += 1 + k
            out.append(PlyElement(name, props, {pr[0]: (np.array(cols[pr[0]], dtype=np.dtype(pr[1]))
                                                        if len(pr) == 2 else cols[pr[0]]) for pr in props}))
        return out
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise MeshError(f"unsupported PLY format {fmt!r}")
    e = "<" if fmt == "binary_little_endian" else ">"
    buf = memoryview(data)[body:]
    off = 0
    for name, count, props in elements:
        if all(len(pr) == 2 for pr in props):
            dt = np.dtype([(pr[0], e + pr[1]) for pr in props])
            arr = np.frombuffer(buf, dtype=dt, count=count, offset=off)
            off += dt.itemsize * count
            out.append(PlyElement(name, props, {pr[0]: arr[pr[0]].astype(np.dtype(pr[1])) for pr in props}))
            continue
        cols = {pr[0]: [] for pr in props}
        for _ in range(count):
            for pr in props:
                if len(pr) == 2:
                    dt = np.dtype(e + pr[1])
                    cols[pr[0]].append(np.frombuffer(buf, dtype=dt, count=1, offset=off)[0])
                    off += dt.itemsize
                else:
                    cdt, idt = np.dtype(e + pr[2]), np.dtype(e + pr[3])
                    k = int(np.frombuffer(buf, dtype=cdt, count=1, offset=off)[0])
                    off += cdt.itemsize
                    cols[pr[0]].append(np.frombuffer(buf, dtype=idt, count=k, offset=off).astype(np.dtype(pr[3])))
                    off += idt.itemsize * k
        out.append(PlyElement(name, props, {pr[0]: (np.array(cols[pr[0]], dtype=np.dtype(pr[1])) if len(pr) == 2
                                                    else cols[pr[0]]) for pr in props}))
    return out


_PLY_NAMES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort", "i4": "int", "u4": "uint",
              "f4": "float", "f8": "double"}


def write_ply_elements(elements: list[PlyElement], comment: str = "written by meshfim") -> bytes:
    """Binary little-endian PLY of the elements, every property with its declared type."""
    head = ["ply", "format binary_little_endian 1.0", f"comment {comment}"]
    for el in elements:
        head.append(f"element {el.name} {el.count}")
        for pr in el.props:
            if len(pr) == 2:
                head.append(f"property {_PLY_NAMES[pr[1]]} {pr[0]}")
            else:
                head.append(f"property list {_PLY_NAMES[pr[2]]} {_PLY_NAMES[pr[3]]} {pr[0]}")
    parts = [("\n".join(head) + "\nend_header\n").encode("ascii")]
    for el in elements:
        if all(len(pr) == 2 for pr in el.props):
            dt = np.dtype([(pr[0], "<" + pr[1]) for pr in el.props])
            arr = np.zeros(el.count, dtype=dt)
            for pr in el.props:
                arr[pr[0]] = el.columns[pr[0]]
            parts.append(arr.tobytes())
            continue
        for r in range(el.count):
            for pr in el.props:
                if len(pr) == 2:
                    parts.append(np.asarray(el.columns[pr[0]][r], dtype="<" + pr[1]).tobytes())
                else:
                    items = np.asarray(el.columns[pr[0]][r])
                    parts.append(np.asarray(len(items), dtype="<" + pr[2]).tobytes())
                    parts.append(items.astype("<" + pr[3]).tobytes())
    return b"".join(parts)


def _face_values(el: PlyElement, i: int) -> list:
    """A face's values of every property but its vertex list."""
    return [el.columns[pr[0]][i] if len(pr) == 2 else tuple(el.columns[pr[0]][i]) for pr in el.props
            if pr[0] not in ("vertex_indices", "vertex_index")]


def _carry_ply(data: bytes, before: PolyMesh, after: PolyMesh) -> Carried:
    """Every vertex and face property of the input, for the vertices and faces kept exactly;
    a new vertex takes the properties of the nearest input vertex (its own position), the
    faces of a new patch those of its rim's most common face."""
    from scipy.spatial import cKDTree

    elements = read_ply_elements(data)
    names = [el.name for el in elements]
    if "vertex" not in names or "face" not in names:
        raise MeshError("a PLY without vertex and face elements")
    vx, fx = elements[names.index("vertex")], elements[names.index("face")]
    if vx.count != before.n_vertices or fx.count != before.n_faces:
        raise MeshError("the PLY file does not match its mesh")
    kept = kept_faces(before, after)
    n_new_v = after.n_vertices - before.n_vertices
    near = cKDTree(before.vertices).query(after.vertices[before.n_vertices:])[1] if n_new_v else np.zeros(0, int)
    cols = {}
    for pr in vx.props:
        c = vx.columns[pr[0]]
        if pr[0] in ("x", "y", "z"):
            cols[pr[0]] = after.vertices[:, "xyz".index(pr[0])].astype(np.dtype(pr[1]))
            cols[pr[0]][:before.n_vertices] = c              # the input's own values, its own type
        elif len(pr) == 2:
            cols[pr[0]] = np.concatenate([c, c[near]])
        else:
            cols[pr[0]] = list(c) + [c[i] for i in near]
    vx2 = PlyElement("vertex", vx.props, cols)
    new_rows = [r[r >= 0] for r in after.faces[len(kept):]]
    by_vertex: dict[int, list[int]] = {}
    for i in kept:
        for v in before.faces[i][before.faces[i] >= 0].tolist():
            by_vertex.setdefault(v, []).append(int(i))
    donor = [0] * len(new_rows)
    for patch in _patches([r.tolist() for r in new_rows]):     # one donor per patch: its rim's majority
        rim = sorted({i for n in patch for v in new_rows[n].tolist() for i in by_vertex.get(v, [])})
        d = int(kept[0]) if len(kept) else 0
        if rim:          # the first rim face whose values are the most common among the rim's faces
            values = [tuple(_face_values(fx, i)) for i in rim]
            common = Counter(values).most_common(1)[0][0]
            d = rim[values.index(common)]
        for n in patch:
            donor[n] = d
    index_prop = next(pr[0] for pr in fx.props if pr[0] in ("vertex_indices", "vertex_index"))
    fcols = {}
    for pr in fx.props:
        c = fx.columns[pr[0]]
        if pr[0] == index_prop:
            fcols[pr[0]] = [c[i] for i in kept] + [r.astype(np.dtype(pr[3])) for r in new_rows]
        elif len(pr) == 2:
            fcols[pr[0]] = np.concatenate([c[kept], c[np.array(donor, dtype=np.int64)]]) if len(donor) else c[kept]
        else:
            fcols[pr[0]] = [c[i] for i in kept] + [c[i] for i in donor]
    fx2 = PlyElement("face", fx.props, fcols)
    out = [vx2 if el.name == "vertex" else fx2 if el.name == "face" else el for el in elements]
    return Carried(write_ply_elements(out))


# --- GLB / GLTF: the document kept, the mesh's primitive rebuilt ---------------------------

_COMPONENT = {5120: "i1", 5121: "u1", 5122: "i2", 5123: "u2", 5125: "u4", 5126: "f4"}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _split_glb(data: bytes) -> tuple[dict, bytes]:
    import json
    import struct

    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise MeshError("not a glTF 2 binary")
    doc, binary, off = None, b"", 12
    while off < length:
        n, kind = struct.unpack_from("<I4s", data, off)
        chunk = data[off + 8:off + 8 + n]
        if kind == b"JSON":
            doc = json.loads(chunk)
        elif kind == b"BIN\x00":
            binary = bytes(chunk)
        off += 8 + n
    if doc is None:
        raise MeshError("a GLB without its JSON chunk")
    return doc, binary


def _join_glb(doc: dict, binary: bytes) -> bytes:
    import json
    import struct

    js = json.dumps(doc, separators=(",", ":")).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\x00" * (-len(binary) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(binary), b"BIN\x00") + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def _accessor(doc: dict, buffers: list[bytes], i: int) -> np.ndarray:
    a = doc["accessors"][i]
    if "bufferView" not in a or a.get("sparse"):
        raise MeshError("a sparse or empty glTF accessor")
    bv = doc["bufferViews"][a["bufferView"]]
    dt = np.dtype("<" + _COMPONENT[a["componentType"]])
    k = _WIDTH[a["type"]]
    stride = bv.get("byteStride") or dt.itemsize * k
    start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
    raw = np.frombuffer(buffers[bv["buffer"]], dtype=np.uint8)
    rows = np.lib.stride_tricks.as_strided(raw[start:], shape=(a["count"], dt.itemsize * k), strides=(stride, 1))
    return np.ascontiguousarray(rows).view(dt).reshape(a["count"], k)


def _node_matrix(node: dict) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.array(node.get("translation", [0, 0, 0]), dtype=np.float64)
    x, y, z, w = node.get("rotation", [0, 0, 0, 1])
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.array(node.get("scale", [1, 1, 1]), dtype=np.float64)
    m[:3, 3] = t
    return m


def _world_matrix(doc: dict, mesh_index: int) -> np.ndarray:
    nodes = doc.get("nodes", [])
    users = [k for k, n in enumerate(nodes) if n.get("mesh") == mesh_index]
    if len(users) != 1:
        raise MeshError(f"the glTF mesh is used by {len(users)} nodes")
    parent = {c: k for k, n in enumerate(nodes) for c in n.get("children", [])}
    m, k = np.eye(4), users[0]
    while k is not None:
        m = _node_matrix(nodes[k]) @ m
        k = parent.get(k)
    return m


def _carry_gltf(data: bytes, ext: str, before: PolyMesh, after: PolyMesh) -> Carried:
    """The input's glTF document kept whole (nodes, materials, textures, images, samplers,
    extensions), its one mesh primitive given new accessors: the kept triangles exactly as they
    were (their vertices and every vertex attribute), the new ones appended; a new vertex takes
    each attribute from its nearest input vertex, except its position, its TEXCOORD_0 (the
    harmonic map pinned to the rim's UVs, as for OBJ) and its NORMAL (its faces')."""
    import base64
    import json

    from scipy.spatial import cKDTree

    from .triangulate import triangulate

    if ext == ".glb":
        doc, binary = _split_glb(data)
        buffers = [binary]
    else:
        doc = json.loads(data)
        buffers = []
        for b in doc.get("buffers", []):
            uri = b.get("uri", "")
            if not uri.startswith("data:"):
                raise MeshError("a GLTF whose buffers are separate files")
            buffers.append(base64.b64decode(uri.split(",", 1)[1]))
    meshes = doc.get("meshes", [])
    if len(meshes) != 1 or len(meshes[0].get("primitives", [])) != 1:
        raise MeshError("a glTF with more than one mesh or primitive")
    prim = meshes[0]["primitives"][0]
    if prim.get("mode", 4) != 4 or "indices" not in prim or "targets" in prim:
        raise MeshError("a glTF primitive that is not indexed triangles (or has morph targets)")
    tris = _accessor(doc, buffers, prim["indices"]).reshape(-1, 3).astype(np.int64)
    attrs = {name: _accessor(doc, buffers, i) for name, i in prim["attributes"].items()}
    if len(tris) != before.n_faces or before.faces.shape[1] != 3:
        raise MeshError("the glTF file does not match its mesh")
    to_before = np.full(len(attrs["POSITION"]), -1, np.int64)
    to_before[tris.reshape(-1)] = before.faces.reshape(-1)
    world = _world_matrix(doc, 0)
    inv = np.linalg.inv(world)

    kept = kept_faces(before, after)
    n_kept = len(kept)
    new_rows = [r[r >= 0].tolist() for r in after.faces[n_kept:]]
    # each input vertex of `before` as one glTF vertex (the first that welded into it)
    first = {}
    for g in range(len(to_before) - 1, -1, -1):
        if to_before[g] >= 0:
            first[int(to_before[g])] = g
    n_old = len(attrs["POSITION"])
    new_v = list(range(before.n_vertices, after.n_vertices))
    gl_of = {v: first[v] for v in first}
    gl_of.update({v: n_old + k for k, v in enumerate(new_v)})
    # vertices of the new faces that are input vertices but in no glTF face any more (rare): new too
    for r in new_rows:
        for v in r:
            if v not in gl_of:
                gl_of[v] = n_old + len(new_v)
                new_v.append(v)
    pos_new = after.vertices[new_v] if new_v else np.zeros((0, 3))
    local = (np.c_[pos_new, np.ones(len(pos_new))] @ inv.T)[:, :3]
    near = cKDTree(before.vertices).query(pos_new)[1] if len(new_v) else np.zeros(0, np.int64)
    near_gl = np.array([first.get(int(v), 0) for v in near], dtype=np.int64)
    out_attrs = {}
    no_uv: list[int] = []
    why = ""
    for name, arr in attrs.items():
        if name == "POSITION":
            extra = local.astype(arr.dtype)
        elif name == "NORMAL" and len(new_v):
            fn = PolyMesh(after.vertices, after.faces[n_kept:]).face_normals()
            acc = np.zeros((len(new_v), 3))
            slot = {v: k for k, v in enumerate(new_v)}
            for n, r in enumerate(new_rows):
                for v in r:
                    if v in slot:
                        acc[slot[v]] += fn[n]
            acc = acc @ world[:3, :3]          # normals back to the node's frame: M^T n
            ln = np.linalg.norm(acc, axis=1, keepdims=True)
            extra = (acc / np.where(ln > 0, ln, 1)).astype(arr.dtype)
        elif name == "TEXCOORD_0" and len(new_v):
            extra = arr[near_gl].copy()
            uv_of: dict[int, set] = {}
            for g, v in enumerate(to_before.tolist()):
                if v >= 0:
                    uv_of.setdefault(v, set()).add(tuple(arr[g].tolist()))
            for patch in _patches(new_rows):
                verts = sorted({v for n in patch for v in new_rows[n]})
                pinned = {v: uv_of[v] for v in verts if v in uv_of and v not in set(new_v)}
                if not pinned or any(len(t) > 1 for t in pinned.values()):
                    no_uv += [n_kept + n for n in patch]
                    why = ("the rim spans a UV seam (a rim vertex has two UVs)" if pinned
                           else "no kept face with UVs touches the patch")
                    continue
                solved = harmonic_uv(after.vertices, [new_rows[n] for n in patch],
                                     {v: np.array(next(iter(t))) for v, t in pinned.items()})
                for v, uv in solved.items():
                    if gl_of[v] >= n_old:
                        extra[gl_of[v] - n_old] = uv
        else:
            extra = arr[near_gl]
        out_attrs[name] = np.concatenate([arr, extra.reshape(-1, arr.shape[1]).astype(arr.dtype)])
    new_tris = triangulate(PolyMesh(after.vertices, after.faces[n_kept:]))[0] if new_rows else np.zeros((0, 3), int)
    faces = np.concatenate([tris[kept], np.vectorize(gl_of.get, otypes=[np.int64])(new_tris)
                            if len(new_tris) else np.zeros((0, 3), np.int64)]).astype(np.uint32)

    # new accessors appended to buffer 0; the old ones stay as they were, unused by the primitive
    blob = bytearray(buffers[0] if buffers else b"")
    views, accessors = doc.setdefault("bufferViews", []), doc.setdefault("accessors", [])

    def add(arr: np.ndarray, like: dict | None, target: int, bounds: bool = False) -> int:
        blob.extend(b"\x00" * (-len(blob) % 4))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": arr.nbytes, "target": target})
        blob.extend(np.ascontiguousarray(arr).tobytes())
        kind = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}[arr.shape[1] if arr.ndim > 1 else 1]
        comp = {v: k for k, v in _COMPONENT.items()}[arr.dtype.str.lstrip("<|")]
        acc = {"bufferView": len(views) - 1, "componentType": comp, "count": int(len(arr)), "type": kind}
        if like and like.get("normalized"):
            acc["normalized"] = True
        if bounds or (like is not None and "min" in like):       # POSITION must say its bounds
            acc["min"], acc["max"] = arr.min(0).tolist(), arr.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    for name in list(prim["attributes"]):
        prim["attributes"][name] = add(out_attrs[name], doc["accessors"][prim["attributes"][name]], 34962,
                                       bounds=name == "POSITION")
    prim["indices"] = add(faces.reshape(-1, 1), None, 34963)
    if ext == ".glb":
        if not doc.get("buffers"):
            doc["buffers"] = [{}]
        doc["buffers"][0]["byteLength"] = len(blob)
        doc["buffers"][0].pop("uri", None)
        return Carried(_join_glb(doc, bytes(blob)), no_uv, why)
    doc["buffers"][0] = {"byteLength": len(blob),
                         "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(blob)).decode()}
    return Carried(json.dumps(doc).encode(), no_uv, why)
