"""polymesh/attributes.py: a repaired OBJ keeps every line the repair did not touch, and its
new faces get the rim's material and UVs."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from polymesh import PolyMesh, load
from polymesh.attributes import ObjDocument, carry

from conftest import SAMPLES


def textured_grid(n: int = 6, seam: bool = False) -> str:
    """An n x n grid of quads on z = 0 with UV = (x, y) / n, two materials (left and right
    half), groups, smoothing, normals and comments.  With `seam`, the middle column of
    vertices has a second UV for the right half's faces (a chart seam)."""
    lines = ["# a textured grid\n", "mtllib grid.mtl\n", "o grid\n"]
    vid = lambda i, j: i * (n + 1) + j + 1
    for i in range(n + 1):
        for j in range(n + 1):
            lines.append(f"v {j}.0 {i}.0 0.0\n")
    for i in range(n + 1):
        for j in range(n + 1):
            lines.append(f"vt {j / n!r} {i / n!r}\n")
    lines.append("vn 0 0 1\n")
    extra = {}
    if seam:
        for i in range(n + 1):
            extra[i] = (n + 1) ** 2 + 1 + i
            lines.append(f"vt {0.5 + 1e-3!r} {i / n!r}\n")
    for half, mat in ((0, "left"), (1, "right")):
        lines.append(f"g {mat}_half\nusemtl {mat}\ns {half + 1}\n")
        for i in range(n):
            for j in range(half * n // 2, (half + 1) * n // 2):
                corners = [(i, j), (i, j + 1), (i + 1, j + 1), (i + 1, j)]
                toks = []
                for a, b in corners:
                    t = extra[a] if seam and half == 1 and b == n // 2 else vid(a, b)
                    toks.append(f"{vid(a, b)}/{t}/1")
                lines.append("f " + " ".join(toks) + "\n")
    return "".join(lines)


def fill_hole(mesh: PolyMesh, remove: list[int]) -> PolyMesh:
    """What a repair does: the faces `remove` gone, the hole fanned from a new vertex at the
    centre of its rim, the new faces appended."""
    from polymesh.graph import boundary_loops

    keep = np.setdiff1d(np.arange(mesh.n_faces), remove)
    kept = PolyMesh(mesh.vertices, mesh.faces[keep])
    holes = [l for l in boundary_loops(kept) if len(l) <= 4 * len(remove) + 4]
    loop = min(holes, key=len)
    centre = mesh.vertices[loop].mean(0) + [0.013, -0.021, 0.0]    # off-centre: a real test of the map
    c = mesh.n_vertices
    tris = [[loop[k], loop[(k + 1) % len(loop)], c] for k in range(len(loop))]
    new = np.full((len(tris), mesh.faces.shape[1]), -1)
    new[:, :3] = tris
    return PolyMesh(np.vstack([mesh.vertices, centre]), np.vstack([mesh.faces[keep], new]))


def _untouched(before: str, after: str, removed_lines: set) -> None:
    kept = [l for i, l in enumerate(before.splitlines(keepends=True)) if i not in removed_lines]
    assert after.splitlines(keepends=True)[:len(kept)] == kept


@pytest.mark.parametrize("remove", [[7, 8], [8, 24, 11, 27]])     # within one half; across both
def test_a_filled_hole_keeps_every_other_line_and_gets_the_known_uv_map(tmp_path, remove):
    text = textured_grid()
    (tmp_path / "g.obj").write_text(text)
    before = load(tmp_path / "g.obj")
    after = fill_hole(before, remove)
    out = carry(text.encode(), ".obj", before, after)
    assert out.no_uv == []
    doc_in = ObjDocument.parse(text)
    _untouched(text, out.data.decode(), {doc_in.faces[i].line for i in remove})
    (tmp_path / "o.obj").write_text(out.data.decode())
    got = load(tmp_path / "o.obj")
    assert np.array_equal(got.vertices, after.vertices) and np.array_equal(got.faces, after.faces)
    doc = ObjDocument.parse(out.data.decode())
    n_kept = before.n_faces - len(remove)
    for f, row in zip(doc.faces[n_kept:], after.faces[n_kept:]):
        xy = after.vertices[row[row >= 0], :2]
        np.testing.assert_allclose(doc.uv[f.vt], xy / 6, atol=1e-6)      # the grid's own map
        assert min(f.vn) >= 1                                          # a new normal of its own
    mats = {doc.faces[i].material for i in range(n_kept, len(doc.faces))}
    sides = {"left" if (before.face_centroids()[i, 0] < 3) else "right" for i in remove}
    assert mats <= sides and len(mats) == 1                            # the rim's majority


def test_a_face_flipped_back_keeps_its_own_corners_reversed(tmp_path):
    text = textured_grid()
    (tmp_path / "g.obj").write_text(text)
    before = load(tmp_path / "g.obj")
    keep = np.array([i for i in range(before.n_faces) if i != 7])
    flipped = before.faces[7][::-1].copy()
    after = PolyMesh(before.vertices, np.vstack([before.faces[keep], flipped]))
    out = carry(text.encode(), ".obj", before, after)
    doc_in, doc = ObjDocument.parse(text), ObjDocument.parse(out.data.decode())
    assert doc.faces[-1].vt == doc_in.faces[7].vt[::-1] and doc.faces[-1].material == doc_in.faces[7].material


def test_a_patch_whose_rim_spans_a_uv_seam_gets_no_uvs_and_says_why(tmp_path):
    text = textured_grid(seam=True)
    (tmp_path / "g.obj").write_text(text)
    before = load(tmp_path / "g.obj")
    after = fill_hole(before, [8, 24])                 # the two faces either side of the seam
    out = carry(text.encode(), ".obj", before, after)
    n_kept = before.n_faces - 2
    assert out.no_uv == list(range(n_kept, after.n_faces)) and "seam" in out.why
    doc = ObjDocument.parse(out.data.decode())
    assert all(t == -1 for f in doc.faces[n_kept:] for t in f.vt)


def test_a_repaired_textured_sample_keeps_every_untouched_face_line(tmp_path):
    from configs import RoundsConfig
    from pipeline.batch import repair_batch

    src = (SAMPLES / "meshes" / "terrace_hole.obj").read_text().splitlines(keepends=True)
    m = load(SAMPLES / "meshes" / "terrace_hole.obj")
    uv = (m.vertices[:, :2] - m.vertices[:, :2].min(0)) / np.ptp(m.vertices[:, :2], 0)
    lines = ["mtllib t.mtl\n"] + [l for l in src if l.startswith("v ")]
    lines += [f"vt {a!r} {b!r}\n" for a, b in uv.tolist()] + ["usemtl stone\n"]
    lines += ["f " + " ".join(f"{a + 1}/{a + 1}" for a in r[r >= 0]) + "\n" for r in m.faces]
    (tmp_path / "in").mkdir()
    (tmp_path / "refs").mkdir()
    (tmp_path / "in" / "t.obj").write_text("".join(lines))
    shutil.copy(SAMPLES / "refs" / "terrace_hole.ply", tmp_path / "refs" / "t.ply")
    stats = repair_batch(tmp_path / "in", tmp_path / "refs", tmp_path / "out", workers=0, progress=False,
                         rounds=RoundsConfig(repairers=("flip", "graft", "liepa")))
    assert stats["repaired"] == 1
    out = (tmp_path / "out" / "meshes" / "t.obj").read_text()
    before, after = load(tmp_path / "in" / "t.obj"), load(tmp_path / "out" / "meshes" / "t.obj")
    from polymesh.attributes import kept_faces
    kept = set(kept_faces(before, after).tolist())
    doc_in = ObjDocument.parse("".join(lines))
    _untouched("".join(lines), out, {f.line for i, f in enumerate(doc_in.faces) if i not in kept})
    doc = ObjDocument.parse(out)
    assert all(min(f.vt) >= 0 and f.material == "stone" for f in doc.faces)   # every face textured


def test_the_editors_save_carries_the_input_files_attributes(tmp_path):
    from editor.server import Session

    text = textured_grid()
    (tmp_path / "g.obj").write_text(text)
    session = Session(tmp_path / "g.obj", tmp_path / "g.obj")
    session.mesh = fill_hole(session.mesh, [7, 8])          # an accepted edit
    saved = session.save({})["saved"]
    out = open(saved).read()
    _untouched(text, out, {ObjDocument.parse(text).faces[i].line for i in (7, 8)})
    doc = ObjDocument.parse(out)
    assert all(min(f.vt) >= 0 for f in doc.faces) and (tmp_path / "g.obj").read_text() == text


@pytest.mark.parametrize("ascii", [False, True])
def test_a_repaired_ply_keeps_every_vertex_and_face_property(tmp_path, ascii):
    from polymesh.attributes import PlyElement, read_ply_elements, write_ply_elements

    text = textured_grid()
    (tmp_path / "g.obj").write_text(text)
    grid = load(tmp_path / "g.obj")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (grid.n_vertices, 3)).astype("u1")
    mat = (grid.face_centroids()[:, 0] > 3).astype("i4") + 7
    props_v = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
               ("quality", "f8")]
    vcols = {"x": grid.vertices[:, 0].astype("f4"), "y": grid.vertices[:, 1].astype("f4"),
             "z": grid.vertices[:, 2].astype("f4"), "red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2],
             "quality": rng.random(grid.n_vertices)}
    faces = [r[r >= 0].astype("i4") for r in grid.faces]
    data = write_ply_elements([PlyElement("vertex", props_v, vcols),
                               PlyElement("face", [("vertex_indices", "list", "u1", "i4"), ("material", "i4")],
                                          {"vertex_indices": faces, "material": mat})])
    if ascii:                                    # the same file as ASCII
        head, body = data.split(b"end_header\n")
        lines = [" ".join(repr(float(vcols[p][i])) if p in ("x", "y", "z", "quality") else str(vcols[p][i])
                          for p, _ in props_v) for i in range(grid.n_vertices)]
        lines += [f"{len(f)} " + " ".join(map(str, f)) + f" {mat[k]}" for k, f in enumerate(faces)]
        data = head.replace(b"binary_little_endian", b"ascii") + b"end_header\n" + "\n".join(lines).encode() + b"\n"
    (tmp_path / "g.ply").write_bytes(data)
    before = load(tmp_path / "g.ply")
    after = fill_hole(before, [7, 8])
    out = carry(data, ".ply", before, after)
    v, f = read_ply_elements(out.data)
    keep = [i for i in range(before.n_faces) if i not in (7, 8)]
    for name, _ in props_v:
        np.testing.assert_array_equal(v.columns[name][:grid.n_vertices], vcols[name].astype(v.columns[name].dtype))
    assert v.count == after.n_vertices and v.columns["red"].dtype == np.uint8
    np.testing.assert_array_equal(f.columns["material"][:len(keep)], mat[keep])          # kept faces exactly
    assert set(f.columns["material"][len(keep):].tolist()) == {7}                       # the rim's (left half)
    (tmp_path / "o.ply").write_bytes(out.data)
    got = load(tmp_path / "o.ply")
    assert np.array_equal(got.faces, after.faces)
    np.testing.assert_allclose(got.vertices, after.vertices, atol=1e-6)


def textured_glb(n: int = 6, drop: tuple = ()) -> bytes:
    """A glTF binary of the grid (triangles), UV = (x, y) / n, normals, under a node that moves
    and scales it, with a material whose base colour is a PNG texture embedded in the buffer."""
    from pipeline.report import png_bytes
    from polymesh.attributes import _join_glb

    xs, ys = np.meshgrid(np.arange(n + 1.0), np.arange(n + 1.0))
    pos = np.c_[xs.ravel(), ys.ravel(), np.zeros(xs.size)].astype("f4")
    uv = (pos[:, :2] / n).astype("f4")
    nrm = np.tile([0, 0, 1], (len(pos), 1)).astype("f4")
    vid = lambda i, j: i * (n + 1) + j
    tris = np.array([t for i in range(n) for j in range(n) for t in
                     ([vid(i, j), vid(i, j + 1), vid(i + 1, j + 1)], [vid(i, j), vid(i + 1, j + 1), vid(i + 1, j)])],
                    dtype="u4")
    tris = np.delete(tris, list(drop), axis=0)
    png = png_bytes(np.full((4, 4, 3), 200, np.uint8))
    blob, views = b"", []
    for arr in (pos, nrm, uv, tris.ravel(), np.frombuffer(png, np.uint8)):
        blob += b"\x00" * (-len(blob) % 4)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": arr.nbytes})
        blob += arr.tobytes()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": [{"mesh": 0, "translation": [1.0, 2.0, 3.0], "scale": [2.0, 2.0, 2.0], "name": "grid"}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}, "indices": 3,
                                       "material": 0}]}],
           "materials": [{"name": "painted", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                                      "metallicFactor": 0.0}}],
           "textures": [{"source": 0, "sampler": 0}], "samplers": [{"magFilter": 9729}],
           "images": [{"bufferView": 4, "mimeType": "image/png"}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3",
                          "min": pos.min(0).tolist(), "max": pos.max(0).tolist()},
                         {"bufferView": 1, "componentType": 5126, "count": len(pos), "type": "VEC3"},
                         {"bufferView": 2, "componentType": 5126, "count": len(pos), "type": "VEC2"},
                         {"bufferView": 3, "componentType": 5125, "count": tris.size, "type": "SCALAR"}],
           "buffers": [{"byteLength": len(blob)}], "bufferViews": views}
    return _join_glb(doc, blob)


def _as_gltf(glb: bytes) -> bytes:
    """The same document as a .gltf with its buffer embedded as a data URI."""
    import base64
    import json

    from polymesh.attributes import _split_glb
    doc, blob = _split_glb(glb)
    doc["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    return json.dumps(doc).encode()


def _parts(data: bytes, ext: str):
    import base64
    import json

    from polymesh.attributes import _split_glb
    if ext == ".glb":
        return _split_glb(data)
    doc = json.loads(data)
    return doc, base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])


@pytest.mark.parametrize("ext", [".glb", ".gltf"])
def test_a_repaired_gltf_keeps_its_document_texture_and_untouched_triangles(tmp_path, ext):
    from polymesh.attributes import _accessor

    data = textured_glb() if ext == ".glb" else _as_gltf(textured_glb())
    (tmp_path / f"g{ext}").write_bytes(data)
    before = load(tmp_path / f"g{ext}")
    after = fill_hole(before, [14, 15])                     # the two triangles of one quad
    out = carry(data, ext, before, after)
    assert out.no_uv == []
    doc0, bin0 = _parts(data, ext)
    doc1, bin1 = _parts(out.data, ext)
    for key in ("materials", "textures", "samplers", "images", "nodes", "scenes", "asset"):
        assert doc1[key] == doc0[key], key
    iv = doc0["bufferViews"][doc0["images"][0]["bufferView"]]
    view = lambda b: b[iv["byteOffset"]:iv["byteOffset"] + iv["byteLength"]]
    assert view(bin1) == view(bin0)                          # the texture, byte for byte
    prim0, prim1 = doc0["meshes"][0]["primitives"][0], doc1["meshes"][0]["primitives"][0]
    get = lambda doc, b, i: _accessor(doc, [b], i)
    t0 = get(doc0, bin0, prim0["indices"]).reshape(-1, 3)
    t1 = get(doc1, bin1, prim1["indices"]).reshape(-1, 3)
    keep = [i for i in range(len(t0)) if i not in (14, 15)]
    for name in ("POSITION", "NORMAL", "TEXCOORD_0"):        # kept triangles: every attribute exact
        a0, a1 = get(doc0, bin0, prim0["attributes"][name]), get(doc1, bin1, prim1["attributes"][name])
        np.testing.assert_array_equal(a1[t1[:len(keep)]], a0[t0[keep]])
    pos = get(doc1, bin1, prim1["attributes"]["POSITION"])
    uv = get(doc1, bin1, prim1["attributes"]["TEXCOORD_0"])
    new = t1[len(keep):].ravel()
    np.testing.assert_allclose(uv[new], pos[new, :2] / 6, atol=1e-6)   # the known map, in the node's frame
    nrm = get(doc1, bin1, prim1["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.abs(nrm[new, 2]), 1, atol=1e-6)
    (tmp_path / f"o{ext}").write_bytes(out.data)
    got = load(tmp_path / f"o{ext}")
    assert got.n_faces == after.n_faces
    np.testing.assert_allclose(np.sort(got.vertices, 0), np.sort(after.vertices, 0), atol=1e-5)


def test_the_batch_repairs_a_hole_in_a_textured_glb_and_keeps_its_texture(tmp_path):
    from configs import RoundsConfig
    from pipeline.batch import repair_batch
    from polymesh import save
    from polymesh.attributes import _accessor, _split_glb

    (tmp_path / "in").mkdir()
    (tmp_path / "refs").mkdir()
    damaged = textured_glb(n=8, drop=(36, 37, 38, 39))
    (tmp_path / "in" / "g.glb").write_bytes(damaged)
    (tmp_path / "full.glb").write_bytes(textured_glb(n=8))
    save(load(tmp_path / "full.glb"), tmp_path / "refs" / "g.ply")
    stats = repair_batch(tmp_path / "in", tmp_path / "refs", tmp_path / "out", workers=0, progress=False,
                         rounds=RoundsConfig(repairers=("flip", "graft", "liepa")))
    assert stats["repaired"] == 1, stats
    out = (tmp_path / "out" / "meshes" / "g.glb").read_bytes()
    doc0, bin0 = _split_glb(damaged)
    doc1, bin1 = _split_glb(out)
    assert doc1["materials"] == doc0["materials"] and doc1["images"] == doc0["images"]
    iv = doc0["bufferViews"][doc0["images"][0]["bufferView"]]
    assert bin1[iv["byteOffset"]:iv["byteOffset"] + iv["byteLength"]] == bin0[iv["byteOffset"]:iv["byteOffset"] + iv["byteLength"]]
    p0, p1 = doc0["meshes"][0]["primitives"][0], doc1["meshes"][0]["primitives"][0]
    t0 = _accessor(doc0, [bin0], p0["indices"]).reshape(-1, 3)
    t1 = _accessor(doc1, [bin1], p1["indices"]).reshape(-1, 3)
    uv0 = _accessor(doc0, [bin0], p0["attributes"]["TEXCOORD_0"])
    uv1 = _accessor(doc1, [bin1], p1["attributes"]["TEXCOORD_0"])
    pos1 = _accessor(doc1, [bin1], p1["attributes"]["POSITION"])
    pos0 = _accessor(doc0, [bin0], p0["attributes"]["POSITION"])
    rec = json.loads((tmp_path / "out" / "records" / "g.glb.json").read_text())
    n_kept = len(t0) - rec["faces_changed"]
    corners = lambda pos, uv, tris: [tuple(np.c_[pos[t], uv[t]].ravel().tolist()) for t in tris]
    old, kept = corners(pos0, uv0, t0), corners(pos1, uv1, t1[:n_kept])
    it = iter(old)
    assert all(any(k == o for o in it) for k in kept)       # the untouched triangles, in order, exact
    new = t1[n_kept:].ravel()
    np.testing.assert_allclose(uv1[new], pos1[new, :2] / 8, atol=1e-6)        # the grid's own map


def test_attributes_that_cannot_be_carried_never_cost_the_repair(tmp_path):
    """A malformed `vt` index, or a glTF of two meshes: the repaired geometry is written all
    the same, and `not_carried` says why."""
    import json as _json

    from polymesh.attributes import _split_glb, _join_glb

    text = textured_grid().replace("/8/1 ", "/x/1 ", 1)
    (tmp_path / "g.obj").write_text(text.replace("/x/1 ", "/8/1 ", 1))
    before = load(tmp_path / "g.obj")
    after = fill_hole(before, [7, 8])
    out = carry(text.encode(), ".obj", before, after)
    assert out.not_carried and "not carried" in out.notes()["attributes"]
    (tmp_path / "o.obj").write_bytes(out.data)
    assert np.array_equal(load(tmp_path / "o.obj").faces, after.faces)
    doc, blob = _split_glb(textured_glb())
    doc["meshes"].append(_json.loads(_json.dumps(doc["meshes"][0])))
    two = _join_glb(doc, blob)
    (tmp_path / "g.glb").write_bytes(textured_glb())
    before = load(tmp_path / "g.glb")
    after = fill_hole(before, [14, 15])
    out = carry(two, ".glb", before, after)
    assert "more than one mesh" in out.not_carried
    (tmp_path / "o.glb").write_bytes(out.data)
    assert load(tmp_path / "o.glb").n_faces == after.n_faces
