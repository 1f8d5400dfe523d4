"""The facing test: is a surface point wound the way the reference is there?  Shared by the
gate (no patch face turned away from the reference), the flip-back repairer, and detection's
inside-out faces."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .graph import open_parts
from .mesh import PolyMesh
from .proximity import closest_points_on_triangles
from .rays import AHEAD_OF_SHELL, RayScene
from .triangulate import face_widths, triangulate


def facing(scene: RayScene, points: np.ndarray, normals: np.ndarray, radius: float, tol: float = 0.003,
           shell: tuple | None = None, min_dot: float = 0.0) -> np.ndarray:
    """Look at the reference from just outside each point (offset `radius` along its normal,
    ray towards -normal) and keep the hits at the point's own depth (within `tol`): +1
    where one of them faces the same way, -1 where they all face the other way (the
    point's face is inside out), 0 where the reference is not there.  Judging hits at the
    point's depth, not the first hit, keeps thin walls and two-sided sheets (coincident
    opposite faces) from being misread.  With `shell` = (gap, clear, mesh scene, per point: on
    a part of the mesh with an open edge, a sheet; a closed part is a solid, never one): such a
    point inside a thin shell of the reference (a wall facing its way in front of it and one facing
    the other way behind it, within gap / 2, each at least `clear` times their spacing from it:
    inside the shell, not on a wall, as a face of a thin solid is) where the
    mesh has nothing ahead of it within AHEAD_OF_SHELL times the walls' spacing (`RayScene.nothing_ahead`)
    is a sheet the reference draws as a shell round it, and agrees (which wall lies within
    `tol` is noise there); a face flipped on a thin closed solid has the solid's other side
    ahead of it.  `min_dot`: a hit whose normal is within acos(min_dot) of perpendicular to the
    point's is no verdict either way (a reference surface across the face, such as a rounded
    crease of a dense reference beside a face narrower than its resolution, says nothing of
    the face's winding)."""
    out = np.zeros(len(points), np.int64)
    if len(points) == 0:
        return out
    ray, t, tri = scene.normal_hits(points, normals, radius)
    if len(ray) == 0:
        return out
    at = np.abs(t - radius) <= tol
    d = np.einsum("ij,ij->i", scene.normals[tri[at]], normals[ray[at]])
    agree = np.zeros(len(points), bool)
    against = np.zeros(len(points), bool)
    agree[ray[at][d > min_dot]] = True
    against[ray[at][d < -min_dot]] = True
    if shell is not None:
        gap, clear, own, sheet = shell
        d_all = np.einsum("ij,ij->i", scene.normals[tri], normals[ray])
        front = (t < radius) & (t >= radius - gap / 2) & (d_all > 0)
        behind = (t > radius) & (t <= radius + gap / 2) & (d_all < 0)
        first = np.full(len(points), np.inf)
        np.minimum.at(first, ray[front], radius - t[front])
        second = np.full(len(points), np.inf)
        np.minimum.at(second, ray[behind], t[behind] - radius)
        width = first + second
        inside = np.flatnonzero(np.isfinite(width) & (np.minimum(first, second) >= clear * width) & sheet)
        if len(inside):
            width = width[inside]
            agree[inside[own.nothing_ahead(points[inside], normals[inside], AHEAD_OF_SHELL * width)]] = True
    # Embree's repeated casts step a little past each hit before looking for the next, and
    # of coincident surfaces it reports one: of a two-sided sheet written as two layers, the
    # point's own layer may never be seen.  Where only the opposite layer was, look for a
    # parallel, same-facing reference triangle within `tol` of the point (exact distances
    # to the 16 triangles with the nearest centroids).
    look = np.flatnonzero(against & ~agree)
    if len(look):
        k = min(16, len(scene.tris))
        tv = scene.mesh.vertices[scene.tris]
        tree = scene.mesh.cached("facing_centroid_tree", lambda: cKDTree(tv.mean(axis=1)))
        cand = tree.query(points[look], k=k)[1].reshape(len(look), k)
        rep = np.repeat(points[look], k, axis=0)
        flat = cand.reshape(-1)
        d = np.linalg.norm(closest_points_on_triangles(rep, tv[flat, 0], tv[flat, 1], tv[flat, 2]) - rep,
                           axis=1).reshape(len(look), k)
        same = np.einsum("ikj,ij->ik", scene.normals[cand], normals[look]) > 0.9   # a parallel layer
        agree[look[((d <= tol) & same).any(axis=1)]] = True
    return np.where(agree, 1, np.where(against, -1, 0))


# fixed barycentric sample points: a face gets the same verdict whichever set it is judged in
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3],
                  [0.45, 0.45, 0.10], [0.10, 0.45, 0.45], [0.45, 0.10, 0.45]])
SAMPLES_PER_TRIANGLE = len(_BARY)


def inverted_faces(mesh: PolyMesh, scene: RayScene, radius: float, min_width: float = 0.0,
                   shell: tuple | None = None, min_share: float = 0.0, min_dot: float = 0.0) -> np.ndarray:
    """Faces (boolean per face) where samples seeing the reference turned the other way
    outnumber those seeing it the same way two to one: a face inside out against the
    reference (see `facing`).  Deterministic per face.  A face narrower than `min_width`
    (`triangulate.face_widths`: a sliver, whose normal is noise) is never judged inverted,
    and no ray is cast for it.  `shell`: see `facing`.  `min_share`: the samples seeing the
    reference turned the other way must also be at least this share of the face's samples
    (where most see no reference at the face's depth, a rounded crease of a dense reference
    is no verdict).  `min_dot`: see `facing`."""
    tris, face_of = triangulate(mesh)
    if min_width > 0:
        wide = (face_widths(mesh) >= min_width)[face_of]
        tris, face_of = tris[wide], face_of[wide]
    v = mesh.vertices
    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    n_tri = np.cross(b - a, c - a)
    norm = np.linalg.norm(n_tri, axis=1, keepdims=True)
    n_tri = n_tri / np.where(norm > 0, norm, 1)
    m = SAMPLES_PER_TRIANGLE
    pts = (_BARY[None, :, 0, None] * a[:, None] + _BARY[None, :, 1, None] * b[:, None]
           + _BARY[None, :, 2, None] * c[:, None])
    if shell is not None:
        shell = tuple(shell) + (np.repeat(open_parts(mesh)[face_of], m),)
    vote = facing(scene, pts.reshape(-1, 3), np.repeat(n_tri, m, 0), radius, shell=shell,
                  min_dot=min_dot).reshape(len(tris), m)
    agree = np.bincount(face_of, (vote > 0).sum(1), minlength=mesh.n_faces)
    against = np.bincount(face_of, (vote < 0).sum(1), minlength=mesh.n_faces)
    total = np.bincount(face_of, minlength=mesh.n_faces) * m
    return (against > 0) & (against > 2 * agree) & (against >= min_share * total)
