"""Ray casting against a polygon mesh with Embree (trimesh + embreex): the one BVH wrapper that
detection (confirmation against the reference, the sheet guard) and repair (the facing test,
projection of a fill onto the reference) share."""
from __future__ import annotations

import numpy as np

from .mesh import PolyMesh
from .triangulate import triangle_normals, triangulate


class EmbreeUnavailable(RuntimeError):
    pass


class RayScene:
    """A mesh behind an Embree BVH.  `tris` its render triangulation, `face_of` the polygon
    face of each triangle, `normals` the triangles' unit normals."""

    def __init__(self, mesh: PolyMesh):
        import trimesh

        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise EmbreeUnavailable("Embree ray casting needs embreex: pip install embreex") from exc
        self.mesh = mesh
        self.tris, self.face_of = triangulate(mesh)
        self.normals = triangle_normals(mesh)
        self.tm = trimesh.Trimesh(mesh.vertices, self.tris, process=False, validate=False)
        self.intersector = RayMeshIntersector(self.tm, scale_to_box=False)
        self._rim_trees: dict = {}  # open-edge samples, by spacing
        self._rim_loops = None

    def first_hits(self, origins: np.ndarray, dirs: np.ndarray):
        """For each ray: (hit?, hit location (n, 3), triangle or -1)."""
        n = len(dirs)
        tri = np.full(n, -1, dtype=np.int64)
        loc = np.full((n, 3), np.nan)
        if n == 0:
            return tri >= 0, loc, tri
        locations, index_ray, index_tri = self.intersector.intersects_location(
            origins, dirs, multiple_hits=False)
        tri[index_ray] = index_tri
        loc[index_ray] = locations
        return tri >= 0, loc, tri

    def all_hits(self, origins: np.ndarray, dirs: np.ndarray):
        """Every hit of every ray: (locations (m, 3), ray index (m,), triangle (m,))."""
        if len(dirs) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        return self.intersector.intersects_location(origins, dirs, multiple_hits=True)

    def normal_hits(self, points: np.ndarray, normals: np.ndarray, reach: float):
        """Every hit of the rays cast from `reach` outside each point back along its normal:
        (point index (m,), depth from the ray's origin (m,), triangle (m,)); a hit at depth
        reach is at the point itself."""
        if len(points) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
        origins = points + normals * reach
        loc, ray, tri = self.all_hits(origins, -normals)
        if len(ray) == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
        return ray, np.einsum("ij,ij->i", loc - origins[ray], -normals[ray]), tri

    def rim_distance(self, points: np.ndarray, spacing: float) -> np.ndarray:
        """Distance (to within spacing / 2) from each point to the mesh's open edges (inf if
        it has none)."""
        from scipy.spatial import cKDTree

        from . import graph
        from .sampling import sample_segments

        if spacing not in self._rim_trees:
            be = graph.boundary_edges(self.mesh)
            tree = None
            if len(be):
                tree = cKDTree(sample_segments(self.mesh.vertices[be[:, 0]], self.mesh.vertices[be[:, 1]], spacing)[0])
            self._rim_trees[spacing] = tree
        tree = self._rim_trees[spacing]
        if tree is None or len(points) == 0:
            return np.full(len(points), np.inf)
        return tree.query(points)[0]

    def along_rim(self, vertices: np.ndarray, edges: np.ndarray, gap: float) -> np.ndarray:
        """For each edge (k, 2) of `vertices`: does it run along an open edge of this mesh
        (every point of it within `gap` of one)?"""
        from .sampling import sample_segments

        if len(edges) == 0:
            return np.zeros(0, dtype=bool)
        pts, seg = sample_segments(vertices[edges[:, 0]], vertices[edges[:, 1]], gap / 2)
        far = self.rim_distance(pts, gap / 2) > gap
        return np.bincount(seg[far], minlength=len(edges)) == 0

    def rim_loops(self):
        """The mesh's open rims as vertex loops in face winding (graph.boundary_loops), and a
        KD-tree over their vertices: (loops, tree, loop of each tree point, its index there)."""
        from scipy.spatial import cKDTree

        from . import graph

        if self._rim_loops is None:
            loops = [lp for lp in graph.boundary_loops(self.mesh) if len(lp) >= 2]
            if loops:
                ids = np.concatenate(loops)
                which = np.concatenate([np.full(len(lp), i) for i, lp in enumerate(loops)])
                at = np.concatenate([np.arange(len(lp)) for lp in loops])
                self._rim_loops = (loops, cKDTree(self.mesh.vertices[ids]), which, at)
            else:
                self._rim_loops = ([], None, None, None)
        return self._rim_loops
