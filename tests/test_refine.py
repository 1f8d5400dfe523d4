"""Refining a patch on the reference (repair/refine.py): flips and splits, never the rim."""
import numpy as np

from polymesh import PolyMesh
from polymesh.graph import boundary_loops, half_edges
from polymesh.proximity import closest_on_triangles
from polymesh.triangulate import triangle_areas, triangulate
from repair.fit import fit_patch, patch_locator
from repair.refine import refine_patch, rim_edges_of


def _grid(height, n=8, half=1.0):
    """An n x n quad grid over [-half, half]^2 lifted to z = height(x, y), wound +z; and its
    triangulation (the reference), 4 triangles per quad around its centre, which is on the
    surface too (height evaluated there)."""
    t = np.linspace(-half, half, n + 1)
    x, y = np.meshgrid(t, t, indexing="ij")
    V = np.stack([x.ravel(), y.ravel(), height(x.ravel(), y.ravel())], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    c = V[quads].mean(1)
    c[:, 2] = height(c[:, 0], c[:, 1])
    ci = len(V) + np.arange(len(quads))
    tris = np.concatenate([np.stack([quads[:, k], quads[:, (k + 1) % 4], ci], 1) for k in range(4)])
    return V, quads, np.concatenate([V, c]), tris


def _hole(V, quads, lo, hi):
    """The quads whose centres lie in the box [lo, hi] in x and y."""
    c = V[quads].mean(1)[:, :2]
    return np.flatnonzero(((c > lo) & (c < hi)).all(1))


def _rim_loop(V, quads, target):
    """The target's boundary vertices in order (one loop), wound like the target."""
    (loop,) = boundary_loops(PolyMesh(V, quads[target]))
    return loop


def _check_weld(quads, target, faces):
    """The patch welded in: every edge used exactly twice, once each way (a closed, coherently
    wound disc in the grid's interior; the grid's own outer rim excluded)."""
    kept = np.delete(quads, target, axis=0)
    k = max(kept.shape[1], faces.shape[1])
    pad = lambda f: np.pad(f, ((0, 0), (0, k - f.shape[1])), constant_values=-1)
    he, _ = half_edges(np.concatenate([pad(kept), pad(faces)]))
    used_by_patch = np.unique(faces[faces >= 0])
    inner = np.isin(he, used_by_patch).all(1)
    directed = {(int(a), int(b)) for a, b in he[inner]}
    assert len(directed) == inner.sum()                       # no edge twice the same way
    assert all((b, a) in directed for a, b in directed)       # every edge of the patch closed


def _mean_distance(V, faces, rv, rt, n=4000):
    tris, _ = triangulate(PolyMesh(V, faces))
    rng = np.random.default_rng(0)
    a = triangle_areas(V, tris)
    t = tris[rng.choice(len(tris), size=n, p=a / a.sum())]
    u = rng.dirichlet(np.ones(3), size=n)
    return closest_on_triangles((u[:, :, None] * V[t]).sum(1), rv, rt)[0].mean()


def test_flips_lay_a_fan_across_a_ridge_onto_the_roof_exactly():
    """A roof ridge along x = 0; the hole spans it, and the patch fans the hole's rim from one
    corner, so its triangles cut chords under the ridge.  The rim's two vertices on the ridge
    are joined by flips alone: both halves then lie on the roof, to rounding."""
    V, quads, rv, rt = _grid(lambda x, y: 0.5 - 0.5 * np.abs(x))
    target = _hole(V, quads, -0.5, 0.5)
    loop = _rim_loop(V, quads, target)
    fan = np.stack([np.full(len(loop) - 2, loop[0]), loop[1:-1], loop[2:]], 1)
    kept = np.delete(quads, target, axis=0)
    loc = patch_locator(V, fan, rv, rt)
    nv, faces, before, after = refine_patch(V, np.zeros((0, 3)), fan, rim_edges_of(fan, kept), loc, budget=len(fan))
    assert before > 0.01
    assert after < 1e-9 and _mean_distance(V, faces, rv, rt) < 1e-9
    assert len(nv) == 0 and len(faces) == len(fan)
    _check_weld(quads, target, faces)


def test_splits_bring_a_coarse_patch_onto_a_dome_within_the_budget_and_keep_untouched_quads():
    """A dome (z = 1 - (x^2 + y^2) / 2); the hole (16 quads) is covered by 8 quads round one new
    vertex (fitted onto the dome first, as MeshFIM's candidates are), a coarse chord layout.
    With a budget of 32 faces (the target's 16 quads as triangles), splits (new vertices fitted
    onto the dome) and flips take the distance down to under a third; the result stays a
    closed, coherently wound disc welded to the rim, within the budget.  The mesh's own
    vertices are never moved."""
    dome = lambda x, y: 1.0 - 0.5 * (x ** 2 + y ** 2)
    V, quads, rv, rt = _grid(dome)
    target = _hole(V, quads, -0.5, 0.5)
    loop = _rim_loop(V, quads, target)                         # 16 vertices, 4 a side
    corner = [k for k in range(16) if np.isclose(np.abs(V[loop[k], :2]), 0.5).all()]
    k0 = corner[0]
    ring = np.roll(loop, -k0)                                  # starting at a corner
    c = len(V)
    quads_p = np.array([[ring[4 * s], ring[4 * s + 1], ring[4 * s + 2], c] for s in range(4)]
                       + [[ring[4 * s + 2], ring[4 * s + 3], ring[(4 * s + 4) % 16], c] for s in range(4)])
    new = np.array([[0.0, 0.0, 0.9]])
    kept = np.delete(quads, target, axis=0)
    V_before = V.copy()
    loc = patch_locator(np.concatenate([V, new]), quads_p, rv, rt)
    new, _, _ = fit_patch(V, new, quads_p, loc)
    nv, faces, before, after = refine_patch(V, new, quads_p, rim_edges_of(quads_p, kept), loc, budget=32)
    assert after < before / 3
    allv = np.concatenate([V, nv])
    assert _mean_distance(allv, faces, rv, rt) < _mean_distance(np.concatenate([V, new]), quads_p, rv, rt) / 3
    assert len(nv) > 1 and len(quads_p) < len(faces) <= 32
    np.testing.assert_array_equal(V, V_before)
    _check_weld(quads, target, faces)
    # a decoded face that no change touched comes back as it was
    untouched = {tuple(f) for f in quads_p} & {tuple(f) for f in faces}
    assert all(len(set(f) - {-1}) == 4 for f in untouched)


def test_a_patch_already_on_the_reference_is_left_as_it_is():
    V, quads, rv, rt = _grid(lambda x, y: 0.2 * x + 0.1 * y)  # a tilted plane
    target = _hole(V, quads, -0.5, 0.5)
    kept = np.delete(quads, target, axis=0)
    patch = quads[target]
    loc = patch_locator(V, patch, rv, rt)
    nv, faces, before, after = refine_patch(V, np.zeros((0, 3)), patch, rim_edges_of(patch, kept), loc,
                                            budget=3 * len(target))
    assert before < 1e-12
    np.testing.assert_array_equal(faces, patch)
    assert len(nv) == 0


def test_shipped_model_candidates_refined_lie_nearer_the_reference_and_stay_welded():
    """On a region of the bundled well, MeshFIM's best candidates come back refined: each
    refined one scores a lower Chamfer distance than the same candidate unrefined, has no
    more faces than the target allows, and uses no edge twice the same way or more than twice
    (the mesh's faces around it counted)."""
    from polymesh.graph import grow
    from polymesh.transform import Similarity
    from polymesh.io import load
    from repair.infill import MeshFIMRepairer
    from conftest import SAMPLES

    mesh = load(SAMPLES / "meshes" / "well_clean.obj")
    ref = load(SAMPLES / "refs" / "well_clean.ply")
    fr = Similarity.unit_sphere(np.concatenate([ref.vertices, mesh.vertices]))
    mesh_u, ref_u = fr.apply_mesh(mesh), fr.apply_mesh(ref)
    target = grow(mesh_u, [10], 2)
    kept = mesh_u.faces[np.setdiff1d(np.arange(mesh_u.n_faces), target)]
    rep = MeshFIMRepairer()
    plain = {c.patch.info["candidate"]: c for c in
             rep.with_sampling(refine_candidates=0).candidates(mesh_u, target, ref_u, k=8, seed=0)}
    refined = [c for c in rep.candidates(mesh_u, target, ref_u, k=8, seed=0) if c.patch.info.get("refined")]
    assert refined
    for c in refined:
        assert c.chamfer < plain[c.patch.info["candidate"]].chamfer
        assert len(c.patch.faces) <= len(target)
        he = np.concatenate([half_edges(kept)[0], half_edges(c.patch.faces)[0]])
        mine = np.isin(he, np.unique(c.patch.faces[c.patch.faces >= 0])).all(1)
        d = {(int(a), int(b)) for a, b in he[mine]}
        assert len(d) == mine.sum()                                  # no edge twice the same way
        assert np.unique(np.sort(he[mine], 1), axis=0, return_counts=True)[1].max() <= 2
