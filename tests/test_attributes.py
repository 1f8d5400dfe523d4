"""polymesh/attributes.py: a repaired OBJ keeps every line the repair did not touch, and its
new faces get the rim's material and UVs."""
from __future__ import annotations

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
