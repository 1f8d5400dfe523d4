import numpy as np
import pytest

from bench.inject import jitter, subdivide_reference
from configs import DetectConfig
from detection.detect import COVERAGE, detect
from detection.regions import extract_regions
from polymesh import graph, load

from conftest import SAMPLES, flip_faces, grid_plane, remove_faces


def groups_of(det):
    return extract_regions(det.mesh_unit, det.clusters)


def test_clean_mesh_against_itself_has_no_defect(sphere):
    assert detect(sphere, sphere).clusters == []


def test_open_sheet_against_itself_has_no_defect(plane):
    # seen from behind, an open sheet shows back faces; the reference agrees, so nothing
    assert detect(plane, plane).clusters == []
    # without the raster pre-filter every back-face pixel reaches Embree, which rejects it
    det = detect(plane, plane, DetectConfig(raster_prefilter=False))
    assert det.candidates > 1000 and det.points.shape == (0, 3)


def test_jittered_clean_mesh_against_denser_reference_has_no_defect(sphere):
    noisy = jitter(sphere, 1e-3, np.random.default_rng(0))
    assert detect(noisy, subdivide_reference(sphere)).clusters == []


def test_real_clean_sample_has_no_defect():
    mesh = load(SAMPLES / "meshes" / "well_clean.obj")
    ref = load(SAMPLES / "refs" / "well_clean.ply")
    assert detect(mesh, ref).clusters == []


def test_flipped_face_found_at_the_right_face_ids(sphere):
    from detection.regions import nearest_faces

    bad = flip_faces(sphere, 40)
    det = detect(bad, subdivide_reference(sphere))
    assert len(det.clusters) == 1
    c = det.clusters[0]
    assert not c.hole.any()  # the mesh is there, facing the wrong way: a flip, not a hole
    seeds = nearest_faces(det.mesh_unit, c.points, normals=c.normals, same_side=c.hole)
    assert np.average(seeds == 40, weights=c.weights) > 0.99  # (a voxel on its edge may fall next door)
    assert set(seeds) <= set(graph.grow(bad, [40], 1))
    groups = groups_of(det)
    assert len(groups) == 1
    assert set(graph.grow(bad, [40], 3)) <= set(groups[0].target) <= set(graph.grow(bad, [40], 4))
    assert np.array_equal(groups[0].context, np.setdiff1d(graph.grow(bad, groups[0].target, 1), groups[0].target))
    center = det.transform.invert(c.center)
    assert np.linalg.norm(center - sphere.face_centroids()[40]) < 0.05


def test_hole_is_found_where_the_reference_surface_is(sphere):
    holed = remove_faces(sphere, [40])
    rim_old = graph.neighbors(sphere, [40])
    rim_new = rim_old - (rim_old > 40)
    det = detect(holed, subdivide_reference(sphere))
    # one raster cluster, and one on the hole's rim (detection/open_rims.py)
    assert sorted(c.source for c in det.clusters) == ["raster", "rim"]
    (c,) = [c for c in det.clusters if c.source == "raster"]
    assert c.hole.mean() > 0.9  # the surface is missing there
    # the broken points lie on the missing face (where the reference is), not on the far wall
    center = det.transform.invert(c.center)
    assert np.linalg.norm(center - sphere.face_centroids()[40]) < 0.05
    (g,) = groups_of(det)     # the two clusters' groups overlap: merged
    assert set(rim_new) <= set(g.target)


def test_coverage_test_finds_hole_in_open_sheet_that_back_faces_cannot(plane):
    holed = remove_faces(plane, [27, 28])
    off = detect(holed, plane, DetectConfig(coverage=False, open_rims=False))
    assert off.clusters == []
    on = detect(holed, plane, DetectConfig(open_rims=False))
    assert len(on.clusters) == 1 and np.all(on.source == COVERAGE)
    center = on.transform.invert(on.clusters[0].center)
    assert np.linalg.norm(center - plane.face_centroids()[[27, 28]].mean(0)) < 0.05


def test_rejects_nothing_silently_when_configured_like_the_paper(sphere):
    paper = DetectConfig(coverage=False, sheet_gap=0.0)
    det = detect(flip_faces(sphere, 7), sphere, paper)
    (g,) = groups_of(det)
    assert 7 in g.target


def test_unknown_setting_is_refused():
    with pytest.raises(KeyError):
        DetectConfig().override(no_such_thing=1)


def test_sparse_morphology_equals_scipy():
    from scipy import ndimage

    from detection.detect import _dilated_at, _erode

    rng = np.random.default_rng(0)
    size = 64
    mask = ndimage.binary_dilation(rng.random((size, size)) > 0.93, iterations=2)
    mask |= rng.random((size, size)) > 0.97
    flat = mask.reshape(-1)
    pix = np.arange(size * size)
    assert np.array_equal(_dilated_at(flat, pix, size), ndimage.binary_dilation(mask).reshape(-1))
    assert np.array_equal(_erode(flat, size, 1), ndimage.binary_erosion(mask).reshape(-1))
    assert np.array_equal(_erode(flat, size, 2), ndimage.binary_erosion(mask, iterations=2).reshape(-1))


def test_jittered_open_sheet_has_no_defect_at_its_rim(plane):
    noisy = jitter(plane, 1e-3, np.random.default_rng(3))
    assert detect(noisy, subdivide_reference(plane)).clusters == []


def test_paper_defaults_live_in_configs():
    from configs import RegionConfig

    c, r = DetectConfig(), RegionConfig()
    assert (c.N_v, c.H, c.eps_dot, c.eps_cls, c.tau_bp) == (48, 640, 1e-4, 0.05, 10)
    assert (r.w_B, r.w_ctx) == (3, 1)


def two_sided_sheet(gap=0.003):
    """A sheet facing +z and, `gap` below it, a copy facing -z: the usual two-sided leaf."""
    from polymesh import PolyMesh

    a = grid_plane(8)
    b = flip_faces(grid_plane(8), np.arange(64))
    verts = np.vstack([a.vertices, b.vertices + [0, 0, -gap]])
    return PolyMesh(verts, np.vstack([a.faces, b.faces + len(a.vertices)]))


def test_two_sided_sheet_whose_layers_swap_under_jitter_is_no_defect():
    two = two_sided_sheet()
    ref = subdivide_reference(two)
    noisy = jitter(two, 1e-3, np.random.default_rng(1))
    assert detect(noisy, ref).clusters == []
    # without the sheet guards the swapped layers are (wrongly) flagged: the guards matter
    unguarded = detect(noisy, ref, DetectConfig(sheet_gap=0.0, mesh_sheet_gap=0.0))
    assert unguarded.clusters and not any(c.hole.any() for c in unguarded.clusters)


def test_flip_in_a_two_sided_sheet_needs_only_the_mesh_side_guard():
    # Flipping a face of the lower (-z facing) layer leaves both layers facing +z there.
    # Seen from below, the reference's lower layer faces the camera with the upper layer
    # 0.003 behind it facing away, so the reference-side guard (sheet_gap) rejects most views
    # (the double-back rule, next test, lifts it there).  The mesh-side guard alone finds the
    # flip from many views.
    two = two_sided_sheet()
    bad = jitter(flip_faces(two, [64 + 27]), 1e-3, np.random.default_rng(2))
    det = detect(bad, subdivide_reference(two), DetectConfig(sheet_gap=0.0))
    best = det.clusters[0]
    assert len(np.unique(det.view[best.members])) >= 10 and not best.hole.any()
    g = extract_regions(det.mesh_unit, [best])[0]
    assert 64 + 27 in g.target


def test_flip_in_a_two_sided_sheet_is_found_where_both_mesh_layers_face_away():
    # The same flip with the reference-side guard on: where the mesh shows a back face with
    # another facing away right behind it and no camera-facing one, the guard yields (both
    # layers of a two-layer sheet turned from the camera are a flip, not swapped layers).
    two = two_sided_sheet()
    bad = jitter(flip_faces(two, [64 + 27]), 1e-3, np.random.default_rng(2))
    ref = subdivide_reference(two)
    det = detect(bad, ref)
    assert det.clusters and not any(c.hole.any() for c in det.clusters)
    g = extract_regions(det.mesh_unit, [det.clusters[0]])[0]
    assert 64 + 27 in g.target
    views = lambda d: len(np.unique(d.view[np.concatenate([c.members for c in d.clusters] + [[]]).astype(int)]))  # noqa: E731
    without = detect(bad, ref, DetectConfig(double_back_gap=0.0))   # the guard alone: 1 view (540 points)
    assert views(det) >= 10 and views(det) >= 2 * views(without)


def test_support_of_a_real_defect_is_high_and_the_filter_keeps_only_what_is_supported(sphere):
    bad = flip_faces(sphere, 40)
    ref = subdivide_reference(sphere)
    det = detect(bad, ref, measure_all=True)
    (c,) = det.clusters
    # most pixels showing the reference under a flipped face confirm it (grazing views and
    # pixels at its edges do not), counted by triangle and inside the cluster's own voxels
    assert 0.3 < c.support <= 1.0 and 0.5 < c.local_support <= 1.0
    # any one criterion keeps it; failing all three drops it
    none = dict(big_cluster=c.size + 1, min_support=c.support * 1.01, min_local_support=c.local_support * 1.01,
                facing=False)
    assert detect(bad, ref, DetectConfig(**none)).clusters == []
    for k in ("big_cluster", "min_support", "min_local_support"):
        kept = detect(bad, ref, DetectConfig(**{**none, k: DetectConfig().__getattribute__(k) * 0}))
        assert len(kept.clusters) == 1
    assert len(detect(bad, ref, DetectConfig(**none, support_filter=False)).clusters) == 1
    # the facing test finds the same face on its own when the raster cluster is filtered out
    (f,) = detect(bad, ref, DetectConfig(**{**none, "facing": True})).clusters
    assert f.source == "facing" and extract_regions(det.mesh_unit, [f])[0].target.tolist().count(40) == 1


def test_the_support_filter_drops_the_thin_bands_of_a_jittered_clean_mesh():
    # A real dev mesh, jittered by 1e-3 of its radius against its subdivided self: the
    # paper's clusters are bands where the two disagree by a fraction of a pixel.
    mesh = load(SAMPLES / "meshes" / "well_clean.obj")
    rng = np.random.default_rng(3)
    ref = subdivide_reference(mesh)
    found = None
    for _ in range(6):
        noisy = jitter(mesh, 2e-3, rng)
        det = detect(noisy, ref, measure_all=True)
        if det.unfiltered:
            found = det
            break
    assert found is not None, "no jittered copy disagreed with its reference"
    assert found.clusters == []
    assert all(c.size < 100 and c.support < 0.02 and c.local_support < 0.3 for c in found.unfiltered)


def _slit_box(width: float):
    """A closed box (8 x 8 quads a side) whose front face (z = 0.5) is cut along x = 0 into
    two halves, unwelded and pulled `width` apart: a slit the rays pass through."""
    from conftest import box_grid

    box = box_grid((1.0, 1.0, 1.0), (8, 8, 8))
    c = box.face_centroids()
    v, f = box.vertices, box.faces.copy()
    line = np.flatnonzero(np.isclose(v[:, 0], 0) & np.isclose(v[:, 2], 0.5))
    new = [v]
    for side in (-1, 1):
        half = np.isclose(c[:, 2], 0.5) & (np.sign(c[:, 0]) == side)
        ids = np.full(len(v), -1)
        ids[line] = sum(len(x) for x in new) + np.arange(len(line))
        new.append(v[line] + [side * width / 2, 0, 0])
        rows = f[half]
        f[half] = np.where(np.isin(rows, line), ids[rows], rows)
    from polymesh import PolyMesh

    return PolyMesh(np.concatenate(new), f), box


def test_a_slit_narrower_than_the_near_miss_gap_is_no_defect_and_a_hole_still_is():
    """The rays that pass through a slit 0.002 wide (unit-sphere frame) meet the box's back
    face from inside and confirm on the reference's front face: a defect by Alg. 1, though
    the mesh surface lies within 0.001 of every such point (a jittered seam).  The near-miss
    guard drops them; a real hole of one face in the same front keeps its points."""
    mesh, ref = _slit_box(0.002 / 1.1547)                     # the box's radius is sqrt(3) / 2
    assert detect(mesh, ref, DetectConfig(near_miss_gap=0.0)).n_broken > 100
    # (the slit's two ends, where the halves leave the top and bottom, are tiny notches the
    # open rims see; the raster finds nothing)
    assert [c for c in detect(mesh, ref).clusters if c.source == "raster"] == []
    c = mesh.face_centroids()
    hole = int(np.flatnonzero(np.isclose(c[:, 2], 0.5) & np.isclose(c[:, 0], 0.3125) & np.isclose(c[:, 1], 0.0625))[0])
    det = detect(remove_faces(mesh, [hole]), ref)
    assert det.n_broken > 100 and det.hole[np.concatenate([cl.members for cl in det.clusters if cl.source == "raster"])].all()


def _sheet_in_a_shell():
    """A single-sided 8 x 8 sheet (z = 0, the square [-0.8, 0.8]^2) and, as a dense reference
    would draw it, a closed slab 0.008 thick round it, 0.004 beyond its border."""
    from conftest import box_grid

    sheet = grid_plane(8)
    slab = box_grid((1.608, 1.608, 0.008), (16, 16, 1))
    return sheet, slab


def test_a_single_sided_sheet_inside_the_references_shell_is_no_defect():
    """Seen from behind, the sheet shows back faces where the slab shows its underside, and
    seen edge-on, nothing where the slab's rim goes on: both are how a dense reference draws a
    sheet.  With the shell rule off (shell_gap 0) the same mesh is a defect."""
    sheet, slab = _sheet_in_a_shell()
    assert detect(sheet, slab).clusters == []
    off = detect(sheet, slab, DetectConfig(shell_gap=0.0))
    assert sum(c.size for c in off.clusters if c.source == "raster") > 1000


def test_a_flip_on_a_thin_solid_is_still_found_beside_the_shell_rule():
    """A closed slab 0.008 thick as mesh and reference, one face of its top flipped: the
    flipped face lies on the reference's wall, not inside the shell, and is found."""
    from conftest import box_grid

    slab = box_grid((1.6, 1.6, 0.008), (8, 8, 1))
    top = int(np.argmax(slab.face_centroids()[:, 2] + (np.abs(slab.face_centroids()[:, :2]) < 0.2).all(1)))
    det = detect(flip_faces(slab, [top]), subdivide_reference(slab))
    (g,) = groups_of(det)
    assert top in g.target


def test_the_reference_near_miss_guard_drops_only_rays_that_grazed_past_the_reference():
    """Three confirmations, each a mesh face (z = 0, facing +z) seen in front of the
    reference's hit: where the reference lies 0.003 under the face, the ray only grazed past
    it (withdrawn); where the reference has nothing under the face, or where the mesh is seen
    behind the reference's hit (a hole), the point stays."""
    from detection.confirm import ReferenceSurface
    from detection.detect import BACKFACE, _Rays, _reference_near_miss

    sheet = grid_plane(4)                                    # [-0.8, 0.8]^2, z = 0
    ref = ReferenceSurface(type(sheet)(sheet.vertices * [0.5, 0.5, 1] - [0.4, 0, 0.003], sheet.faces))
    origin = np.array([[-0.4, 0.0, 1.0], [0.6, 0.0, 1.0], [-0.4, 0.0, 1.0]])
    d = np.array([[0.0, 0.0, -1.0]] * 3)
    seen = np.array([1.0, 1.0, 1.6])                         # the mesh point: z = 0, 0, -0.6
    loc = origin + d * 1.5                                   # the reference's hit: z = -0.5
    rays = _Rays(origin, d, np.full(3, BACKFACE), np.zeros(3, int), seen, np.zeros(3, int))
    normals = np.array([[0.0, 0.0, 1.0]])
    out = _reference_near_miss(rays, np.ones(3, bool), loc, ref, normals, DetectConfig())
    assert out.tolist() == [True, False, False]
    assert not _reference_near_miss(rays, np.ones(3, bool), loc, ref, normals, DetectConfig(ref_near_miss_gap=0)).any()


def test_a_reference_offset_outside_a_closed_mesh_is_no_defect_and_a_hole_still_is():
    """A closed box against a reference 0.012 outside it everywhere (unit-sphere frame), as a
    dense reference's cap merged or rounded over parts that intersect lies outside the mesh's:
    seen obliquely the mesh's surface is more than coverage_gap behind along the ray, and at the
    box's edges the pixels past the mesh see nothing.  Measured along the reference's normal,
    and with the mesh's own surface that near and no open edge, that is no defect; a hole in
    the box is one."""
    from conftest import box_grid

    d = 0.012 * np.sqrt(3) / 2                                  # the reference's radius is ~sqrt(3) / 2
    mesh = box_grid((1.0, 1.0, 1.0), (8, 8, 8))
    ref = subdivide_reference(box_grid((1 + 2 * d,) * 3, (8, 8, 8)))
    assert detect(mesh, ref).clusters == []
    det = detect(remove_faces(mesh, [27]), ref)
    assert det.clusters and det.hole[np.concatenate([c.members for c in det.clusters if c.source == "raster"])].all()


def test_a_repairs_detections_draw_the_reference_once(sphere, monkeypatch):
    """With a reference_cache (a repair's rounds), the reference is rasterized in the first
    detection only, and a later detection of another mesh in the same frame finds exactly
    what a detection with no cache finds."""
    from detection import raster

    ref = subdivide_reference(sphere)
    flipped = flip_faces(sphere, [3, 4])
    fresh = detect(flipped, ref)
    drawn = []
    render = raster.Rasterizer.render
    monkeypatch.setattr(raster.Rasterizer, "render", lambda self, key, cam, eps: (drawn.append(key), render(self, key, cam, eps))[1])
    cache: dict = {}
    detect(sphere, ref, DetectConfig(), cache)
    assert drawn.count("ref") == DetectConfig().N_v
    drawn.clear()
    again = detect(flipped, ref, DetectConfig(), cache)
    assert drawn.count("ref") == 0 and drawn.count("mesh") == DetectConfig().N_v
    assert np.array_equal(again.points, fresh.points) and np.array_equal(again.hole, fresh.hole)
    assert [(c.size, c.support) for c in again.clusters] == [(c.size, c.support) for c in fresh.clusters]


def test_a_dense_reference_drawn_through_its_proxy_finds_the_same_defects(sphere, monkeypatch):
    """With the raster proxy on (a threshold low enough for a 27k-triangle reference, cells
    wide enough to merge its triangles), the rasters draw under half the reference's
    triangles, and a flip and a hole give the same damage regions as drawing the reference
    itself; a jittered clean copy stays clean."""
    from detection import raster

    ref = subdivide_reference(subdivide_reference(subdivide_reference(sphere)))
    proxy = DetectConfig().override(raster_proxy_above=0.01, raster_cell=20.0)
    assert ref.n_faces > proxy.raster_proxy_above * proxy.H ** 2
    drawn = {}
    upload = raster.Rasterizer.upload
    monkeypatch.setattr(raster.Rasterizer, "upload",
                        lambda self, key, v, t: (drawn.__setitem__(key, len(t)), upload(self, key, v, t))[1])
    for bad in (flip_faces(sphere, [3, 4]), remove_faces(sphere, [40])):
        plain = detect(bad, ref)
        assert drawn["ref"] == ref.n_faces
        through = detect(bad, ref, proxy)
        assert drawn["ref"] < 0.5 * ref.n_faces
        assert sorted(c.source for c in through.clusters) == sorted(c.source for c in plain.clusters)
        assert [sorted(g.target) for g in groups_of(through)] == [sorted(g.target) for g in groups_of(plain)]
    assert detect(jitter(sphere, 1e-3, np.random.default_rng(0)), ref, proxy).clusters == []


def test_a_hole_in_an_open_sheet_is_covered_through_the_proxy(plane):
    """The coverage test through the raster proxy (the only test that sees a hole in an open
    sheet): the same points, all coverage, at the hole, as drawing the dense reference itself."""
    ref = subdivide_reference(subdivide_reference(subdivide_reference(plane)))
    holed = remove_faces(plane, [27, 28])
    cfg = DetectConfig(open_rims=False)
    plain = detect(holed, ref, cfg)
    through = detect(holed, ref, cfg.override(raster_proxy_above=0.01, raster_cell=20.0))
    assert len(through.clusters) == 1 and np.all(through.source == COVERAGE)
    assert abs(len(through.points) - len(plain.points)) < 0.02 * len(plain.points)
    center = through.transform.invert(through.clusters[0].center)
    assert np.linalg.norm(center - plane.face_centroids()[[27, 28]].mean(0)) < 0.05
