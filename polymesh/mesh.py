"""The polygon mesh: one type everywhere.

Vertices are float64 (V, 3).  Faces are a padded int64 array (F, k) with -1 for missing
corners, so triangles and quads (and n-gons) live in one array and every graph operation
vectorizes.  Face order is the file's face order: face i is the (i+1)-th face of the file.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


# The unit-sphere normalization squares coordinates: past these, squares overflow or underflow
# in float64 and a mesh would normalize to a point (and be silently "clean").
MAX_COORDINATE = 1e150
MIN_EXTENT = 1e-150


class MeshError(ValueError):
    """An input mesh that cannot be used; the message is one line, fit for a report."""


def first_line(exc: BaseException) -> str:
    """An exception's message as one line for a report ('' when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


@dataclass
class PolyMesh:
    vertices: np.ndarray
    faces: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(self.faces, dtype=np.int64)
        if faces.ndim != 2:
            faces = faces.reshape(len(faces), -1)
        self.faces = np.ascontiguousarray(faces)

    # --- basic properties -------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def face_sizes(self) -> np.ndarray:
        """Number of corners of each face (3 for a triangle, 4 for a quad)."""
        return (self.faces >= 0).sum(axis=1)

    def copy(self) -> "PolyMesh":
        return PolyMesh(self.vertices.copy(), self.faces.copy())

    def cached(self, key, fn):
        """Memoize a derived quantity (adjacency, triangulation) on this mesh.

        Meshes are treated as immutable once built; code that edits arrays in place must
        make a new PolyMesh.
        """
        if key not in self._cache:
            self._cache[key] = fn()
        return self._cache[key]

    def is_cached(self, key) -> bool:
        """Is the derived quantity `key` already held (so asking for it costs nothing)?"""
        return key in self._cache

    def validate(self) -> "PolyMesh":
        """Raise MeshError (one line) when the mesh cannot be processed at all."""
        if self.n_faces == 0 or self.n_vertices == 0:
            raise MeshError("empty mesh (no faces)")
        if not np.all(np.isfinite(self.vertices)):
            bad = int((~np.isfinite(self.vertices)).any(axis=1).sum())
            raise MeshError(f"mesh has {bad} vertices with NaN or infinite coordinates")
        extent = float(np.abs(self.vertices).max())
        if extent > MAX_COORDINATE:
            raise MeshError(f"coordinates too large (|x| up to {extent:.3g}; meshfim needs |x| <= "
                            f"{MAX_COORDINATE:.0e}): rescale the mesh")
        size = float((self.vertices.max(0) - self.vertices.min(0)).max())
        if size < MIN_EXTENT:
            raise MeshError(f"mesh too small to normalize (it spans {size:.3g}; meshfim needs at least "
                            f"{MIN_EXTENT:.0e}): rescale the mesh")
        if self.faces.shape[1] < 3:
            raise MeshError("faces with fewer than 3 corners")
        if (self.face_sizes < 3).any():
            raise MeshError(f"{int((self.face_sizes < 3).sum())} faces have fewer than 3 corners")
        if self.faces.max() >= self.n_vertices:
            raise MeshError("face refers to a vertex index past the end of the vertex list")
        return self

    # --- geometry --------------------------------------------------------------------
    def corner_positions(self) -> np.ndarray:
        """(F, k, 3) corner coordinates, NaN for padding corners."""
        pos = self.vertices[np.maximum(self.faces, 0)]
        pos[self.faces < 0] = np.nan
        return pos

    def face_centroids(self) -> np.ndarray:
        return np.nanmean(self.corner_positions(), axis=1)

    def face_normals(self) -> np.ndarray:
        """Unit normals by Newell's method (exact for planar polygons, robust for warped quads)."""
        pos = self.corner_positions()
        valid = self.faces >= 0
        nxt = _next_corner_index(self.faces)
        p = np.where(valid[..., None], pos, 0.0)
        q = np.take_along_axis(pos, nxt[..., None], axis=1)
        q = np.where(valid[..., None], q, 0.0)
        n = np.stack(
            [
                ((p[..., 1] - q[..., 1]) * (p[..., 2] + q[..., 2])).sum(1),
                ((p[..., 2] - q[..., 2]) * (p[..., 0] + q[..., 0])).sum(1),
                ((p[..., 0] - q[..., 0]) * (p[..., 1] + q[..., 1])).sum(1),
            ],
            axis=1,
        )
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(norm > 0, norm, 1.0)

    def bounds(self) -> np.ndarray:
        used = self.vertices[np.unique(self.faces[self.faces >= 0])]
        return np.stack([used.min(0), used.max(0)])

    def submesh(self, face_ids) -> "PolyMesh":
        """The faces `face_ids` (in that order) with only the vertices they use, renumbered."""
        faces = self.faces[np.asarray(face_ids, dtype=np.int64)]
        used = np.unique(faces[faces >= 0])
        remap = np.full(self.n_vertices, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        new = np.where(faces >= 0, remap[np.maximum(faces, 0)], -1)
        return PolyMesh(self.vertices[used], new)


def _next_corner_index(faces: np.ndarray) -> np.ndarray:
    """For each corner slot, the slot of the next corner of the same face (cyclic)."""
    sizes = (faces >= 0).sum(axis=1)
    k = faces.shape[1]
    slots = np.arange(k)[None, :]
    nxt = slots + 1
    return np.where(nxt >= sizes[:, None], 0, nxt) * (slots < sizes[:, None])
