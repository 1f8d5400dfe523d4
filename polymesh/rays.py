"""Ray casting against a polygon mesh with Embree (trimesh + embreex): the one BVH wrapper that
detection (confirmation against the reference, the sheet guard) and repair (the facing test,
projection of a fill onto the reference) share."""
from __future__ import annotations

import numpy as np

from .mesh import PolyMesh
from .triangulate import triangle_normals, triangulate


# a sheet inside a reference's shell has nothing of its own mesh ahead of it within this many
# times the shell's width; a face flipped on a thin closed solid has the solid's other side there
AHEAD_OF_SHELL = 1.5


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

        def build():
            tm = trimesh.Trimesh(mesh.vertices, self.tris, process=False, validate=False)
            return tm, RayMeshIntersector(tm, scale_to_box=False)

        # one BVH per mesh object, whichever scenes ask for it (a repair's queries and its
        # detections share the reference's: a few hundred MB at 10^6 triangles)
        self.tm, self.intersector = mesh.cached("embree_scene", build)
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

    def shell_walls(self, points: np.ndarray, dirs: np.ndarray, gap: float, clear: float) -> np.ndarray:
        """The width of the thin shell of this surface each point lies inside (inf where it
        does not): two walls that face away from it, the first hits along -dir and +dir, each
        facing its ray's way (outward), less than `gap` apart in all, and each at least `clear`
        times that width from the point (inside the shell, not on its wall as a face of a thin
        solid is).  A dense reference draws a
        single-sided sheet as such a shell."""
        n = len(points)
        if n == 0:
            return np.zeros(0)
        both = np.concatenate([-dirs, dirs])
        hit, loc, tri = self.first_hits(np.concatenate([points, points]), both)
        t = np.where(hit, np.linalg.norm(loc - np.concatenate([points, points]), axis=1), np.inf)
        outward = hit & (np.einsum("ij,ij->i", self.normals[np.maximum(tri, 0)], both) > 0)
        near, far = t[:n], t[n:]
        width = near + far
        inside = outward[:n] & outward[n:] & (width < gap) & (np.minimum(near, far) >= clear * width)
        return np.where(inside, width, np.inf)

    def nothing_ahead(self, points: np.ndarray, dirs: np.ndarray, gap) -> np.ndarray:
        """Has this surface nothing within `gap` (one, or one per point) ahead of each point
        (on it) along `dir`?  A face turned into a thin closed solid has the solid's other
        side ahead of it; a single-sided sheet, or a face of a thin solid facing out, does not."""
        n = len(points)
        if n == 0:
            return np.zeros(0, bool)
        o = points + dirs * 1e-5                                      # off the point's own face
        hit, loc, _ = self.first_hits(o, dirs)
        t = np.where(hit, np.linalg.norm(loc - o, axis=1), np.inf)
        return t >= np.broadcast_to(np.asarray(gap, dtype=np.float64), (n,))

    def sheet_in_shell(self, mesh: "RayScene", points: np.ndarray, normals: np.ndarray, gap: float,
                       clear: float) -> np.ndarray:
        """Is each point of `mesh` (with its face's normal) a sheet this surface draws as a
        shell round it: inside one of its thin shells (`shell_walls`) with nothing of the mesh
        ahead of the face within AHEAD_OF_SHELL times the shell's width (`nothing_ahead`)?"""
        width = self.shell_walls(points, normals, gap, clear)
        inside = np.isfinite(width)
        inside[inside] = mesh.nothing_ahead(points[inside], normals[inside], AHEAD_OF_SHELL * width[inside])
        return inside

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

    def along_rim(self, vertices: np.ndarray, edges: np.ndarray, gap: float,
                  normals: np.ndarray | None = None) -> np.ndarray:
        """For each edge (k, 2) of `vertices`: does it run along an open edge of this mesh
        (every point of it within `gap` of one)?  With `normals` (k, 3), the unit normal of
        the face each edge is open on (the edge then a half-edge in that face's winding):
        along the rim of the same surface, an open edge of a face of this mesh that faces
        within 60 degrees of it and lies on the same side of its edge, within 60 degrees in
        its plane (another part's rim may run beside a hole's edge: a roof's eave over a lost
        stretch of floor)."""
        from .sampling import sample_segments

        if len(edges) == 0:
            return np.zeros(0, dtype=bool)
        pts, seg = sample_segments(vertices[edges[:, 0]], vertices[edges[:, 1]], gap / 2)
        if normals is None:
            far = self.rim_distance(pts, gap / 2) > gap
        else:
            a, b = vertices[edges[:, 0]], vertices[edges[:, 1]]
            far = self._rim_distance_facing(pts, normals[seg], _inward(a, b, normals)[seg], gap / 2, gap) > gap
        return np.bincount(seg[far], minlength=len(edges)) == 0

    def open_along_rim(self, mesh: PolyMesh, half_edges: np.ndarray, faces: np.ndarray,
                       gap: float) -> np.ndarray:
        """For each open half-edge of `mesh` (in the winding of its face, faces[i]): is it
        along this mesh's rim of the same surface (`along_rim` with the faces' normals)?
        False where it is a hole's edge.  An edge shorter than `gap`, or of a face too thin
        for its normal to be more than noise (twice its area over its longest edge under
        gap / 2: a sliver), is judged by distance alone."""
        out = self.along_rim(mesh.vertices, half_edges, gap)
        if not len(half_edges):
            return out
        u, v = mesh.vertices[half_edges[:, 0]], mesh.vertices[half_edges[:, 1]]
        length = np.linalg.norm(v - u, axis=1)
        big = np.flatnonzero(out & (length >= gap) & (_thickness(mesh)[faces] >= gap / 2))
        out[big] = self.along_rim(mesh.vertices, half_edges[big], gap, mesh.face_normals()[faces[big]])
        return out

    def rim_half_edges(self, mesh: PolyMesh, gap: float) -> np.ndarray:
        """`open_along_rim` for every open half-edge of `mesh` (in `graph.open_half_edges`
        order), computed once per mesh: every region of a round, and each fill and graft of
        it, asks the same mesh."""
        from . import graph

        return mesh.cached(("rim_half_edges", id(self), gap),
                           lambda: self.open_along_rim(mesh, *graph.open_half_edges(mesh), gap))

    def _rim_distance_facing(self, points: np.ndarray, normals: np.ndarray, inward: np.ndarray,
                             spacing: float, reach: float) -> np.ndarray:
        """rim_distance over the open edges of faces facing within 60 degrees of each
        point's normal and lying within 60 degrees of its `inward` direction from the edge, up
        to `reach` (inf beyond, or where the nearest 16 rim samples within it are others)."""
        from scipy.spatial import cKDTree

        from . import graph
        from .sampling import sample_segments

        key = ("facing", spacing)
        if key not in self._rim_trees:
            he, fo = graph.open_half_edges(self.mesh)
            entry = None
            if len(he):
                a, b = self.mesh.vertices[he[:, 0]], self.mesh.vertices[he[:, 1]]
                q, s = sample_segments(a, b, spacing)
                n = self.mesh.face_normals()[fo]
                entry = (cKDTree(q), n[s], _inward(a, b, n)[s])
            self._rim_trees[key] = entry
        entry = self._rim_trees[key]
        if entry is None or len(points) == 0:
            return np.full(len(points), np.inf)
        tree, rim_n, rim_in = entry
        d, j = tree.query(points, k=16, distance_upper_bound=reach + spacing)
        found = np.isfinite(d)
        jj = np.where(found, j, 0)
        agree = (found & (np.einsum("pkc,pc->pk", rim_n[jj], normals) > 0.5)
                 & (np.einsum("pkc,pc->pk", rim_in[jj], inward) > 0.5))
        return np.where(agree, d, np.inf).min(1)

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


def _inward(a: np.ndarray, b: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Unit direction from each half-edge a -> b into its face (normal `normals`, the face to
    the edge's left), in the face's plane."""
    d = np.cross(normals, b - a)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def _thickness(mesh: PolyMesh) -> np.ndarray:
    """Per face: twice its area over its longest edge (a triangle's smallest height; twice a
    rectangle's width)."""
    def build():
        tris, face_of = triangulate(mesh)
        v = mesh.vertices
        area = np.bincount(face_of, 0.5 * np.linalg.norm(np.cross(v[tris[:, 1]] - v[tris[:, 0]],
                                                                   v[tris[:, 2]] - v[tris[:, 0]]), axis=1),
                           minlength=mesh.n_faces)
        f = mesh.faces
        nxt = np.where(np.roll(f, -1, 1) >= 0, np.roll(f, -1, 1), f[:, :1])
        ok = f >= 0
        e = np.where(ok, np.linalg.norm(v[np.where(ok, f, 0)] - v[np.where(ok, nxt, 0)], axis=2), 0.0)
        return 2 * area / np.maximum(e.max(1), 1e-12)

    return mesh.cached("face_thickness", build)
