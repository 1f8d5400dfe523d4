"""Flip-back (repair/flip.py): faces the reference sees inside out wound back."""
from __future__ import annotations

import numpy as np

from configs import GateConfig
from repair.flip import flip_back
from repair.gate import apply, check

from conftest import flip_faces, region


def test_flip_back_repairs_flipped_faces(ref, normals):
    bad = flip_faces(ref, [20, 21])
    t, c = region(bad, seed=20, rings=2)
    p = flip_back(bad, t, normals, 0.01)
    assert p is not None and p.info["flipped"] == 2
    res, w = check(bad, t, c, p, normals, GateConfig())
    assert res.ok
    out = apply(bad, [(t, w)])
    keep = np.setdiff1d(np.arange(bad.n_faces), t)
    assert np.array_equal(out.faces[:len(keep)], bad.faces[keep])
    assert flip_back(ref, t, normals, 0.01) is None                 # nothing inverted: not applicable


def test_flip_back_never_reverses_a_detector_face_into_one_turned_away(ref, normals):
    """`also` (faces the detector saw from behind) adds faces to reverse, but not one that
    the facing test says would then face away from the reference."""
    bad = flip_faces(ref, [100, 101])
    p = flip_back(bad, np.arange(bad.n_faces), normals, 0.01, also=[50, 100])
    assert p.info["flipped"] == 2                            # 100 and 101; 50 is right as it is
    cycles = lambda f: {tuple(np.roll(x, -int(np.argmin(x))).tolist()) for x in f}
    assert cycles(p.faces) == cycles(ref.faces)


def test_a_flip_back_is_no_farther_off_a_rounding_reference_than_the_region_was(ref):
    """A reference 0.012 inside every face (a dense reference that rounds the mesh: more than
    the gate's reference_gap): the flip-back puts the region's faces back as they were, no
    farther off than they are, and passes; a patch 0.05 farther off still fails."""
    from polymesh import PolyMesh
    from polymesh.graph import region_boundary_vertices
    from repair.gate import Patch
    from repair.reference import ReferenceQueries

    rounded = ReferenceQueries(PolyMesh(ref.vertices * 0.988, ref.faces))
    bad = flip_faces(ref, [20, 21])
    t, c = region(bad, seed=20, rings=2)
    p = flip_back(bad, t, rounded, 0.03)
    assert p is not None and p.info["flipped"] == 2
    res, _ = check(bad, t, c, p, rounded, GateConfig())
    assert res.ok, res.reason
    assert res.off_reference > GateConfig().max_off_reference                  # all of it off, as the region is
    rows = p.faces.copy()
    inner = np.setdiff1d(np.unique(rows[rows >= 0]), region_boundary_vertices(bad, t))
    moved = np.arange(bad.n_vertices)
    moved[inner] = bad.n_vertices + np.arange(len(inner))       # the inner vertices 5% farther out
    lifted = Patch(bad.vertices[inner] * 1.05, np.where(rows >= 0, moved[np.maximum(rows, 0)], -1), "x")
    res, _ = check(bad, t, c, lifted, rounded, GateConfig())
    assert not res.ok and "off the reference" in res.reason, res.reason
