"""A defect injector with ground truth, for the detection benchmark, the tests and the
bundled samples.

From a clean mesh it makes:
- a reference: a different, denser mesh of the same surface (every polygon fan-triangulated,
  then 1-to-4 midpoint subdivided, so it lies exactly on the clean surface);
- damaged copies: a hole (a connected region of faces seen from outside, deleted) or a
  flipped region (winding reversed), both with a small vertex jitter so the damaged mesh never
  coincides with its reference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polymesh import PolyMesh, Similarity
from polymesh import graph
from polymesh.transform import used_vertices
from polymesh.triangulate import triangulate


def subdivide_reference(mesh: PolyMesh) -> PolyMesh:
    """Fan-triangulate and split every triangle into four at its edge midpoints."""
    tris, _ = triangulate(mesh)
    v = mesh.vertices
    e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    mids = (v[uniq[:, 0]] + v[uniq[:, 1]]) / 2
    base = len(v)
    t = len(tris)
    m01, m12, m20 = (base + inv[i * t:(i + 1) * t] for i in range(3))
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    new = np.concatenate([
        np.stack([a, m01, m20], 1), np.stack([m01, b, m12], 1),
        np.stack([m20, m12, c], 1), np.stack([m01, m12, m20], 1)])
    return PolyMesh(np.concatenate([v, mids]), new)


def jitter(mesh: PolyMesh, sigma_unit: float, rng: np.random.Generator) -> PolyMesh:
    """Gaussian vertex noise of `sigma_unit` times the bounding-sphere radius."""
    radius = 1.0 / Similarity.unit_sphere(used_vertices(mesh)).scale
    return PolyMesh(mesh.vertices + rng.normal(0.0, sigma_unit * radius, mesh.vertices.shape), mesh.faces)


def visible_faces(mesh: PolyMesh, n_views: int = 48, size: int = 320, min_pixels: int = 4) -> np.ndarray:
    """Faces seen front-facing by at least `min_pixels` pixels from some Fibonacci view."""
    from detection.raster import rasterizer
    from detection.views import cameras

    unit = Similarity.unit_sphere(used_vertices(mesh)).apply_mesh(mesh)
    rast = rasterizer(size)
    face_of = rast.upload_mesh("inject", unit)
    best = np.zeros(mesh.n_faces, dtype=np.int64)
    for cam in cameras(n_views, size, 3.0, 1.05):
        ids = rast.render("inject", cam, 1e-4)[:, 0]
        front = ids[ids > 0].astype(np.int64) - 1
        counts = np.bincount(face_of[front], minlength=mesh.n_faces)
        best = np.maximum(best, counts)
    rast.release_mesh("inject")
    return np.flatnonzero(best >= min_pixels)


def grow_region(mesh: PolyMesh, n: int, rng: np.random.Generator, allowed: np.ndarray) -> np.ndarray | None:
    """A connected region of exactly `n` faces among `allowed`, grown from a random seed by
    adding random frontier faces; None when the seed's component is too small."""
    if len(allowed) == 0:
        return None
    ok = np.zeros(mesh.n_faces, dtype=bool)
    ok[allowed] = True
    adj = graph.face_adjacency(mesh)
    seed = int(rng.choice(allowed))
    region = [seed]
    inside = {seed}
    frontier = set(int(f) for f in adj[seed].indices if ok[f])
    while len(region) < n and frontier:
        f = int(rng.choice(sorted(frontier)))
        frontier.discard(f)
        region.append(f)
        inside.add(f)
        frontier.update(int(g) for g in adj[f].indices if ok[g] and g not in inside)
    return np.array(sorted(region)) if len(region) == n else None


@dataclass
class Defect:
    kind: str              # "hole" | "flip"
    size: int              # faces deleted or flipped
    gt_faces: np.ndarray   # face ids of the damaged mesh that the repair region must reach
    center: np.ndarray     # centroid of the affected faces, input coordinates


def inject_flip(mesh: PolyMesh, faces: np.ndarray) -> tuple[PolyMesh, Defect]:
    f = mesh.faces.copy()
    sizes = mesh.face_sizes
    for k in np.unique(sizes[faces]):
        sel = faces[sizes[faces] == k]
        f[sel, :k] = f[sel, :k][:, ::-1]
    center = mesh.face_centroids()[faces].mean(0)
    return PolyMesh(mesh.vertices, f), Defect("flip", len(faces), np.asarray(faces), center)


def inject_hole(mesh: PolyMesh, faces: np.ndarray) -> tuple[PolyMesh, Defect]:
    keep = np.ones(mesh.n_faces, dtype=bool)
    keep[faces] = False
    new_id = np.cumsum(keep) - 1
    rim = graph.neighbors(mesh, faces)
    center = mesh.face_centroids()[faces].mean(0)
    damaged = PolyMesh(mesh.vertices, mesh.faces[keep])
    return damaged, Defect("hole", len(faces), np.sort(new_id[rim]), center)


def make_damaged(clean: PolyMesh, kind: str, size: int, rng: np.random.Generator,
                 visible: np.ndarray | None = None, sigma_unit: float = 1e-3):
    """A jittered damaged copy of `clean` and its Defect, or None if no region fits."""
    if visible is None:
        visible = visible_faces(clean)
    for _ in range(10):  # a hole must leave a rim: deleting a whole component is not a hole
        region = grow_region(clean, size, rng, visible)
        if region is None:
            continue
        damaged, defect = (inject_hole if kind == "hole" else inject_flip)(clean, region)
        if len(defect.gt_faces):
            return jitter(damaged, sigma_unit, rng), defect
    return None
