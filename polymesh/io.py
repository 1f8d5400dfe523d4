"""Reading and writing polygon meshes without triangulating.

OBJ and PLY (ASCII and binary) are read and written natively with quads and n-gons kept and
the file's face order preserved.  GLB/GLTF/STL/OFF are read and written through trimesh
(triangles).
Coordinates are written with 17 significant digits, so a written mesh reads back bit-exact.
Writes are atomic: a temporary file beside the target, then a rename.
"""
from __future__ import annotations

import io
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np

from .mesh import MeshError, PolyMesh

NATIVE = {".obj", ".ply"}
VIA_TRIMESH = {".glb", ".gltf", ".stl", ".off"}
SUPPORTED = NATIVE | VIA_TRIMESH


def _pack(face_lists: list[list[int]]) -> np.ndarray:
    if not face_lists:
        return np.zeros((0, 3), dtype=np.int64)
    k = max(len(f) for f in face_lists)
    out = np.full((len(face_lists), max(k, 3)), -1, dtype=np.int64)
    for i, f in enumerate(face_lists):
        out[i, : len(f)] = f
    return out


def _read_obj_fast(data: bytes) -> PolyMesh | None:
    """The common OBJ of a dense mesh (`v x y z` lines, faces all of one corner count with
    plain positive indices, single spaces, any other statement not v or f) read with numpy, or
    None: then the line-by-line reader decides (and names the line of any error)."""
    lines = data.splitlines()
    vl = [ln for ln in lines if ln[:2] == b"v "]
    fl = [ln for ln in lines if ln[:2] == b"f "]
    if len(vl) + len(fl) < 1000 or not fl:
        return None
    if any(ln.split(None, 1)[:1] in ([b"v"], [b"f"]) for ln in lines if ln[:2] not in (b"v ", b"f ")):
        return None                      # a v or f statement written otherwise
    spaces = {ln.count(b" ") for ln in vl} | {ln.count(b" ") + 10 for ln in fl}
    k = max(spaces) - 10
    if spaces != {3, k + 10} or k < 3:
        return None                      # not one corner count, or not single-spaced
    vb, fb = b" ".join(vl), b" ".join(fl)
    if b"\t" in vb or b"\t" in fb or b"/" in fb:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # a token that is not a number: the slow reader's error
        try:
            v = np.fromstring(vb.replace(b"v", b" "), dtype=np.float64, sep=" ")
            f = np.fromstring(fb.replace(b"f", b" "), dtype=np.int64, sep=" ")
        except (ValueError, DeprecationWarning):
            return None
    if len(v) != 3 * len(vl) or len(f) != k * len(fl):
        return None
    f = f.reshape(-1, k) - 1
    if f.min() < 0 or f.max() >= len(vl):
        return None
    return PolyMesh(v.reshape(-1, 3), f)


def _read_obj(path: Path) -> PolyMesh:
    data = path.read_bytes()
    fast = _read_obj_fast(data)
    if fast is not None:
        return fast
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    face_lines: list[int] = []         # the line of each face, to name it when an index is past the end
    # the bytes already read, split into lines as a text-mode file is (universal newlines)
    with io.StringIO(data.decode("utf-8", errors="replace"), newline=None) as fh:
        for lineno, line in enumerate(fh, 1):
            parts = line.split()          # a statement's tag is its first word (attributes.ObjDocument's rule too)
            tag = parts[0] if parts else ""
            if tag == "v":
                try:
                    verts.append([float(parts[1]), float(parts[2]), float(parts[3])])
                except (IndexError, ValueError):
                    raise MeshError(f"bad vertex on line {lineno}") from None
            elif tag == "f":
                idx = []
                for tok in parts[1:]:
                    try:
                        i = int(tok.split("/", 1)[0])
                    except ValueError:
                        raise MeshError(f"bad face on line {lineno}") from None
                    if i == 0:
                        raise MeshError(f"face on line {lineno} has vertex index 0 (OBJ indices start at 1)")
                    if i < 0 and -i > len(verts):
                        raise MeshError(f"face on line {lineno} has relative vertex index {i}, before the "
                                        f"first vertex ({len(verts)} vertices precede it)")
                    idx.append(i - 1 if i > 0 else len(verts) + i)
                faces.append(idx)
                face_lines.append(lineno)
    packed = _pack(faces)
    if len(packed):
        past = np.flatnonzero(packed.max(1) >= len(verts))
        if len(past):
            f = int(past[0])
            raise MeshError(f"face on line {face_lines[f]} has vertex index {int(packed[f].max()) + 1}, past the "
                            f"end ({len(verts)} vertices)")
    return PolyMesh(np.array(verts, dtype=np.float64).reshape(-1, 3), packed)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def ply_header(data: bytes) -> tuple[str | None, list[dict], int]:
    """A PLY file's format, its elements ({name, count, props: (name, type) or (name, "list",
    count type, item type)}, numpy type codes) and where its body starts."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshError("not a PLY file (no 'ply' magic or no end_header)")
    body_start = data.index(b"\n", end) + 1
    fmt = None
    elements: list[dict] = []
    for line in data[:end].decode("ascii", errors="replace").splitlines():
        p = line.split()
        if not p:
            continue
        if p[0] == "format":
            fmt = p[1]
        elif p[0] == "element":
            elements.append({"name": p[1], "count": int(p[2]), "props": []})
        elif p[0] == "property" and elements:
            if p[1] == "list":
                elements[-1]["props"].append((p[4], "list", _PLY_TYPES[p[2]], _PLY_TYPES[p[3]]))
            else:
                elements[-1]["props"].append((p[2], _PLY_TYPES[p[1]]))
    return fmt, elements, body_start


def _read_ply(path: Path) -> PolyMesh:
    data = path.read_bytes()
    fmt, elements, body_start = ply_header(data)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshError(f"unsupported PLY format {fmt!r}")
    verts = np.zeros((0, 3))
    faces = np.zeros((0, 3), dtype=np.int64)
    if fmt == "ascii":
        tokens = data[body_start:].split()
        pos = 0
        for el in elements:
            if all(len(pr) == 2 for pr in el["props"]):
                n = len(el["props"]) * el["count"]
                arr = np.array(tokens[pos : pos + n], dtype=np.float64).reshape(el["count"], -1)
                pos += n
                if el["name"] == "vertex":
                    names = [pr[0] for pr in el["props"]]
                    verts = arr[:, [names.index("x"), names.index("y"), names.index("z")]]
            else:
                rows = []
                for _ in range(el["count"]):
                    row = None
                    for pr in el["props"]:
                        if len(pr) == 2:
                            pos += 1
                        else:
                            k = int(tokens[pos])
                            vals = [int(t) for t in tokens[pos + 1 : pos + 1 + k]]
                            pos += 1 + k
                            if pr[0] in ("vertex_indices", "vertex_index"):
                                row = vals
                    rows.append(row or [])
                if el["name"] == "face":
                    faces = _pack(rows)
        return PolyMesh(verts, faces)
    end_char = "<" if fmt == "binary_little_endian" else ">"
    buf = memoryview(data)[body_start:]
    off = 0
    for el in elements:
        if all(len(pr) == 2 for pr in el["props"]):
            dt = np.dtype([(pr[0], end_char + pr[1]) for pr in el["props"]])
            arr = np.frombuffer(buf, dtype=dt, count=el["count"], offset=off)
            off += dt.itemsize * el["count"]
            if el["name"] == "vertex":
                verts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
            continue
        # Lists: try the fast path (every face has the same corner count, no other props).
        props = el["props"]
        if len(props) == 1 and el["count"] > 0:
            _, _, ct, it = props[0]
            cdt, idt = np.dtype(end_char + ct), np.dtype(end_char + it)
            k = int(np.frombuffer(buf, dtype=cdt, count=1, offset=off)[0])
            row = np.dtype([("n", cdt), ("i", idt, (k,))])
            if off + row.itemsize * el["count"] <= len(buf):
                arr = np.frombuffer(buf, dtype=row, count=el["count"], offset=off)
                if np.all(arr["n"] == k):
                    off += row.itemsize * el["count"]
                    if el["name"] == "face":
                        faces = arr["i"].astype(np.int64)
                    continue
        rows = []
        for _ in range(el["count"]):
            row = None
            for pr in props:
                if len(pr) == 2:
                    off += np.dtype(pr[1]).itemsize
                else:
                    cdt, idt = np.dtype(end_char + pr[2]), np.dtype(end_char + pr[3])
                    k = int(np.frombuffer(buf, dtype=cdt, count=1, offset=off)[0])
                    off += cdt.itemsize
                    vals = np.frombuffer(buf, dtype=idt, count=k, offset=off).tolist()
                    off += idt.itemsize * k
                    if pr[0] in ("vertex_indices", "vertex_index"):
                        row = vals
            rows.append(row or [])
        if el["name"] == "face":
            faces = _pack(rows)
    return PolyMesh(verts, faces)


def _read_trimesh(path: Path) -> PolyMesh:
    import trimesh

    loaded = trimesh.load(str(path), force="mesh", process=False)
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError("file holds no triangle mesh")
    m = loaded
    m.merge_vertices()  # STL/GLB store triangle soups; weld by position, face order kept
    return PolyMesh(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64))


def load(path) -> PolyMesh:
    """Read a mesh; raise MeshError with a one-line reason when it cannot be used."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in SUPPORTED:
        raise MeshError(f"unsupported mesh format {ext!r} (supported: {', '.join(sorted(SUPPORTED))})")
    if not path.is_file():
        raise MeshError(f"no such file: {path}")
    try:
        if ext == ".obj":
            mesh = _read_obj(path)
        elif ext == ".ply":
            mesh = _read_ply(path)
        else:
            mesh = _read_trimesh(path)
    except MeshError:
        raise
    except Exception as exc:  # any parser failure is one line for the report
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise MeshError(f"unreadable {ext[1:].upper()} file: {msg}") from None
    if len(mesh.faces) and mesh.faces.min(initial=0) < -1:
        raise MeshError("face refers to a negative vertex index")
    return mesh.validate()


def _fmt_vertices(v: np.ndarray) -> str:
    return "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v.tolist())


def obj_text(mesh: PolyMesh) -> str:
    lines = [_fmt_vertices(mesh.vertices)]
    for row in (mesh.faces + 1).tolist():
        lines.append("f " + " ".join(str(i) for i in row if i > 0) + "\n")
    return "".join(lines)


def ply_bytes(mesh: PolyMesh) -> bytes:
    """Binary little-endian PLY, float64 coordinates, one list per face (quads kept)."""
    sizes = mesh.face_sizes
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by meshfim\n"
        f"element vertex {mesh.n_vertices}\nproperty double x\nproperty double y\nproperty double z\n"
        f"element face {mesh.n_faces}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    parts = [header, mesh.vertices.astype("<f8").tobytes()]
    f32 = mesh.faces.astype("<i4")
    if len(np.unique(sizes)) <= 1:  # all faces the same size: one vectorized block
        k = int(sizes[0]) if len(sizes) else 3
        dt = np.dtype([("n", "u1"), ("i", "<i4", (k,))])
        arr = np.zeros(mesh.n_faces, dtype=dt)
        arr["n"] = k
        arr["i"] = f32[:, :k]
        parts.append(arr.tobytes())
    else:
        parts.extend(bytes([int(k)]) + row[:k].tobytes() for row, k in zip(f32, sizes))
    return b"".join(parts)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically: a temporary file in the same folder, fsync, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".part", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; give the file ordinary permissions
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _trimesh_bytes(mesh: PolyMesh, ext: str) -> bytes:
    """STL/OFF/GLB/GLTF through trimesh: triangles (what those files held when read), the
    vertex order kept; a GLTF with its buffer embedded, so the file stands alone."""
    import trimesh

    from .triangulate import triangulate

    tris, _ = triangulate(mesh)
    tm = trimesh.Trimesh(mesh.vertices, tris, process=False)
    if ext == ".gltf":
        from trimesh.exchange.gltf import export_gltf
        return export_gltf(tm, embed_buffers=True)["model.gltf"]
    data = tm.export(file_type=ext[1:])
    return data.encode("ascii") if isinstance(data, str) else data


def mesh_bytes(mesh: PolyMesh, ext: str) -> bytes:
    """The file of `mesh` in the format of extension `ext` (any of SUPPORTED): OBJ and PLY
    with quads and face order kept, the others as triangles."""
    ext = ext.lower()
    if ext == ".obj":
        return obj_text(mesh).encode("ascii")
    if ext == ".ply":
        return ply_bytes(mesh)
    if ext in VIA_TRIMESH:
        return _trimesh_bytes(mesh, ext)
    raise MeshError(f"cannot write {ext!r} (supported: {', '.join(sorted(SUPPORTED))})")


def load_bytes(data: bytes, ext: str) -> PolyMesh:
    """`load` of a file's bytes, `ext` its extension (the batch's workers get bytes, not paths)."""
    ext = ext.lower()
    if ext not in SUPPORTED:
        raise MeshError(f"unsupported mesh format {ext!r} (supported: {', '.join(sorted(SUPPORTED))})")
    with tempfile.TemporaryDirectory(prefix="meshfim-load-") as tmp:
        path = Path(tmp) / ("mesh" + ext)
        path.write_bytes(data)
        return load(path)


def save(mesh: PolyMesh, path) -> None:
    """Write the mesh in the format its extension names (see `mesh_bytes`), atomically."""
    path = Path(path)
    atomic_write_bytes(path, mesh_bytes(mesh, path.suffix))
