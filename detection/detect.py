"""Alg. 1, broken-point detection, end to end.

The paper: normalize mesh and reference to the unit sphere; rasterize the mesh from N_v
Fibonacci views; a pixel whose face is seen from behind (n . d > -eps_dot) is a candidate;
its ray is cast against the reference and confirmed when the first reference hit faces the
camera, and the broken point is recorded there; confirmed points are clustered with DBSCAN.

Ours, each a switch in configs/detection.py, measured in bench/detection_bench.py:
- coverage candidates: the reference is seen where the mesh shows nothing or a surface
  much farther away (holes in open surfaces, where a back-face test sees only background);
- margins that tell a defect from a mesh that is merely not exactly its reference: the
  reference must face the camera (ref_facing) and a back face must be seen as such
  (back_facing), not edge-on; two-sided sheets and folded slivers whose depth order a small
  offset swapped (sheet guards); rims where one ends a little short of the other (rim_gap);
- the support filter: a cluster counts when it is big, or well confirmed over the pixels
  that show the reference under it (thin bands of disagreement are not);
- inside-out faces: faces the reference sees wound the other way (the gate's facing test)
  are defects too, even where too few pixels show them;
- open rims: open edges of the mesh where the reference goes on and the mesh has nothing
  beyond them (a hole's own rim, detection/open_rims.py), even where too few pixels show it;
- single-sided sheets in a shell: a dense reference draws a sheet of the low-poly mesh as a
  thin closed shell round it; a back face seen inside such a shell, and the shell's rim round
  the sheet's border, are no defect (`shell_gap`; 0 makes them defects);
- a raster pre-filter that sends to Embree only rays where the reference's own raster shows a
  camera-facing surface.
Each confirmed point is also classified: a hole (the mesh surface is missing there) or a flip
(the mesh is there, facing the wrong way), which Alg. 2 uses to seed a hole on its rim.
"""
from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from configs import DetectConfig
from polymesh import PolyMesh, Similarity, graph
from polymesh.clustering import cluster_vertices
from polymesh.facing import SAMPLES_PER_TRIANGLE, inverted_faces
from polymesh.graph import open_parts
from polymesh.transform import used_vertices
from polymesh.proximity import segment_distance, within_distance
from polymesh.triangulate import triangle_normals, triangulate

from .cluster import Cluster, cluster_points
from .confirm import ReferenceSurface
from .open_rims import edges_in_shell, open_rim_clusters
from .raster import rasterizer
from .views import cameras

BACKFACE, COVERAGE = 0, 1


@dataclass
class Detection:
    transform: Similarity            # input coordinates -> unit-sphere frame
    mesh_unit: PolyMesh              # the mesh in the unit-sphere frame
    points: np.ndarray               # (N, 3) confirmed broken points, unit-sphere frame
    source: np.ndarray               # (N,) BACKFACE or COVERAGE
    view: np.ndarray                 # (N,) index of the view that saw each point
    normal: np.ndarray               # (N, 3) reference normal at each point
    hole: np.ndarray                 # (N,) True where the mesh surface is missing there
    clusters: list[Cluster]
    candidates: int                  # candidate pixels before confirmation
    timings: dict = field(default_factory=dict)
    unfiltered: list[Cluster] = field(default_factory=list)  # the clusters without the support filter
    strided_views: int = 0           # views whose candidates were strided to DetectConfig.max_view_rays

    @property
    def n_broken(self) -> int:
        return int(sum(c.size for c in self.clusters))


def _cross(pix: np.ndarray, size: int):
    """The 4-neighbours of flat pixel indices, and whether each lies inside the image."""
    row, col = np.divmod(pix, size)
    nbr = np.stack([pix - 1, pix + 1, pix - size, pix + size])
    inside = np.stack([col > 0, col < size - 1, row > 0, row < size - 1])
    return np.where(inside, nbr, 0), inside


def _dilated_at(mask: np.ndarray, pix: np.ndarray, size: int) -> np.ndarray:
    """binary_dilation(mask) (3x3 cross) evaluated at `pix` only."""
    nbr, inside = _cross(pix, size)
    return mask[pix] | (mask[nbr] & inside).any(axis=0)


def _eroded_at(mask: np.ndarray, pix: np.ndarray, size: int) -> np.ndarray:
    """binary_erosion(mask) (3x3 cross, outside the image counts as False) at `pix` only."""
    nbr, inside = _cross(pix, size)
    return mask[pix] & (mask[nbr] & inside).all(axis=0)


def _erode(mask: np.ndarray, size: int, iterations: int) -> np.ndarray:
    pix = np.flatnonzero(mask)
    for _ in range(iterations):
        keep = _eroded_at(mask, pix, size)
        mask = np.zeros_like(mask)
        pix = pix[keep]
        mask[pix] = True
    return mask


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point: its voxel on a grid of side `voxel` (unit-sphere frame)."""
    k = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def _local_support(clusters, points, ref_tri, ref_images, cams, drawn: "RasterSurface", cfg) -> None:
    """Each cluster's local support (ours): of all the pixels, over every view, in which the
    reference is seen facing the camera inside the cluster's own voxels (side local_voxel),
    the share that confirmed a broken point.  A real defect is confirmed wherever it shows;
    the disagreement of a mesh that is not exactly its reference shows as a thin band in a
    few views, inside voxels that every other view sees unbroken.  `ref_images`: the
    reference's raster of each view, kept from the candidates' pass (rendering a dense
    reference is detection's largest cost); `drawn`: what those rasters drew of it."""
    keys, owner = [], []
    for i, c in enumerate(clusters):
        k = np.unique(_voxel_keys(points[c.members], cfg.local_voxel))
        keys.append(k)
        owner.append(np.full(len(k), i))
    keys, owner = np.concatenate(keys), np.concatenate(owner)
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], owner[order]
    under = np.zeros(len(drawn.normals) + 1, dtype=bool)  # by raster id (triangle + 1)
    under[np.unique(drawn.of(ref_tri[np.concatenate([c.members for c in clusters])])) + 1] = True
    under[0] = False
    seen = np.zeros(len(clusters), dtype=np.int64)
    for cam, rimg in zip(cams, ref_images):
        rid = rimg[:, 0].astype(np.int64)
        pix = np.flatnonzero((rid > 0) & under[np.maximum(rid, 0)])
        if len(pix) == 0:
            continue
        d = cam.pixel_rays(pix)
        facing = np.einsum("ij,ij->i", drawn.normals[rid[pix] - 1], d) < -cfg.ref_facing
        pix, d = pix[facing], d[facing]
        k = _voxel_keys(cam.eye + d * rimg[pix, 1, None].astype(np.float64), cfg.local_voxel)
        at = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        hit = keys[at] == k
        seen += np.bincount(owner[at[hit]], minlength=len(clusters))
    for c, s in zip(clusters, seen):
        c.local_support = float(min(1.0, c.size / s)) if s else 1.0


def _inside_out(mesh_u: PolyMesh, ref_surface: ReferenceSurface, mesh_surface, clusters: list[Cluster],
                cfg: DetectConfig) -> list[Cluster]:
    """Clusters of the faces the reference sees wound the other way (ours, `cfg.facing`):
    one per connected group of them, not within eps_cls of a raster cluster's points.  Its
    size is the number of facing samples on it (SAMPLES_PER_TRIANGLE, 7, per triangle)."""
    shell = (cfg.shell_gap, cfg.shell_clear, mesh_surface()) if cfg.shell_gap > 0 else None
    bad = np.flatnonzero(inverted_faces(mesh_u, ref_surface, cfg.facing_radius, cfg.facing_min_width, shell,
                                        cfg.facing_min_share, cfg.facing_min_dot))
    if len(bad) == 0:
        return []
    centroids = mesh_u.face_centroids()
    tree = cKDTree(np.concatenate([c.points for c in clusters])) if clusters else None
    tris_per_face = np.maximum(mesh_u.face_sizes - 2, 1)
    out = []
    for comp in graph.connected_components(mesh_u, bad):
        pts = centroids[comp]
        if tree is not None and np.isfinite(tree.query(pts, distance_upper_bound=cfg.eps_cls)[0]).any():
            continue
        out.append(Cluster(int(SAMPLES_PER_TRIANGLE * tris_per_face[comp].sum()), pts.mean(0), pts, np.ones(len(pts)),
                           np.zeros(0, dtype=np.int64), None, np.zeros(len(pts), dtype=bool), source="facing"))
    return out


def supported(c: Cluster, cfg: DetectConfig) -> bool:
    """The support filter's verdict on one cluster (see DetectConfig.support_filter)."""
    return c.size >= cfg.big_cluster or c.support >= cfg.min_support or c.local_support >= cfg.min_local_support


@dataclass
class _Rays:
    """The candidate rays of every view, one row each: from the camera `origin` along `dir`,
    its candidate `source` (BACKFACE or COVERAGE), `view`, `seen`, the distance to the mesh
    surface the pixel shows (inf: background), and `face`, the mesh triangle shown (-1: none)."""
    origin: np.ndarray
    dir: np.ndarray
    source: np.ndarray
    view: np.ndarray
    seen: np.ndarray
    face: np.ndarray

    def seen_points(self, idx: np.ndarray) -> np.ndarray:
        """The mesh surface points the rays `idx` (all with a finite `seen`) show."""
        return self.origin[idx] + self.dir[idx] * self.seen[idx, None]


def seed_reference_cache(cache: dict, transform: Similarity, reference_unit: PolyMesh) -> None:
    """Put the caller's copy of the reference in `transform`'s frame into a `reference_cache`
    (see `detect`), so that the detections share its structures (Embree BVH, triangle index)
    with the caller's own queries of the same mesh object instead of building their own."""
    cache.clear()
    cache[_frame_key(transform)] = (reference_unit, ReferenceSurface(reference_unit))


def _frame_key(transform: Similarity) -> tuple:
    """A `reference_cache` entry's key: the unit-sphere frame it was made in."""
    return transform.center.tobytes(), transform.scale


def _reference_scene(reference: PolyMesh, transform: Similarity, cache: dict | None):
    """The reference in the unit-sphere frame and its Embree scene, from `cache` when the
    frame is the one it holds."""
    key = _frame_key(transform)
    if cache is not None and key in cache:
        return cache[key]
    ref_u = transform.apply_mesh(reference)
    out = ref_u, ReferenceSurface(ref_u)
    if cache is not None:
        cache.clear()              # one frame kept: the rounds' frame rarely moves
        cache[key] = out
    return out


@dataclass
class RasterSurface:
    """What the views' rasters draw of the reference: the reference itself (`of_ref` None),
    or its clustered proxy (DetectConfig.raster_proxy_above), `of_ref` mapping each reference
    triangle to the proxy's (-1: none).  Raster ids and `normals` are the drawn triangles'."""
    mesh: PolyMesh
    normals: np.ndarray
    of_ref: np.ndarray | None = None

    def of(self, ref_tri: np.ndarray) -> np.ndarray:
        """The drawn triangles of reference triangles."""
        return ref_tri if self.of_ref is None else self.of_ref[ref_tri]


def raster_surface(ref_u: PolyMesh, ref_surface: ReferenceSurface, cam, cfg: DetectConfig) -> RasterSurface:
    """The reference as the rasters draw it (unit-sphere frame): through a proxy clustered on
    a grid of raster_cell pixels (of `cam`, one of the views) when it has more than
    raster_proxy_above x H^2 triangles."""
    if cfg.raster_proxy_above <= 0 or len(ref_surface.tris) <= cfg.raster_proxy_above * cfg.H ** 2:
        return RasterSurface(ref_u, ref_surface.normals)
    # a pixel's side at the unit sphere's center
    pixel = 2 * cfg.view_distance * cam.tan_half / cfg.H
    V, T, of_ref = cluster_vertices(ref_u.vertices, ref_surface.tris, cfg.raster_cell * pixel)
    proxy = PolyMesh(V, T)
    return RasterSurface(proxy, triangle_normals(proxy), of_ref)


def _view_candidates(cam, img: np.ndarray, rimg: np.ndarray | None, mesh_normals: np.ndarray,
                     drawn: "RasterSurface | None", cfg: DetectConfig):
    """One view's candidate pixels, their rays and sources: the paper's back faces (less
    those the reference's raster shows no front face near, `raster_prefilter`, and those
    seen almost edge-on, `back_facing`), and the coverage candidates (`coverage`)."""
    ids = img[:, 0]
    cand = ids < 0
    src = np.zeros(len(ids), dtype=np.int8)
    if rimg is not None and cfg.raster_prefilter:
        # The reference's own raster already says where its first surface faces away (or is
        # absent); only rays it sees front-facing are worth casting.
        cpix = np.flatnonzero(cand)
        cand[cpix[~_dilated_at(rimg[:, 0] > 0, cpix, cfg.H)]] = False
    if cfg.coverage:
        uncovered = (rimg[:, 0] > 0) & ((ids == 0) | (img[:, 1] > rimg[:, 1] + cfg.coverage_gap))
        # Only where the reference faces the camera squarely: at grazing angles a vertex
        # offset far below a pixel moves the silhouette or the depth by a lot.
        upix = np.flatnonzero(uncovered)
        if len(upix):
            tri = rimg[upix, 0].astype(np.int64) - 1
            nd = np.einsum("ij,ij->i", drawn.normals[tri], cam.pixel_rays(upix))
            uncovered[upix[nd >= -cfg.coverage_facing]] = False
        uncovered = _erode(uncovered, cfg.H, cfg.coverage_erode) & ~cand
        src[uncovered] = COVERAGE
        cand |= uncovered
    pix = np.flatnonzero(cand)
    strided = cfg.max_view_rays > 0 and len(pix) > cfg.max_view_rays
    if strided:
        pix = pix[::-(-len(pix) // cfg.max_view_rays)]
    d = cam.pixel_rays(pix)
    if len(pix) and cfg.back_facing > -cfg.eps_dot:
        # The back-face test with a margin (ours): a face seen almost edge-on flips sides
        # under a vertex offset far below a pixel.
        back = np.flatnonzero(src[pix] == BACKFACE)
        tri = (-ids[pix[back]]).astype(np.int64) - 1
        keep = np.ones(len(pix), dtype=bool)
        keep[back] = np.einsum("ij,ij->i", mesh_normals[tri], d[back]) > cfg.back_facing
        pix, d = pix[keep], d[keep]
    return pix, d, src[pix], strided


def _reference_sheet(rays: _Rays, ok, loc, ref_surface, mesh_surface, cfg: DetectConfig) -> np.ndarray:
    """Sheet guard (ours, `sheet_gap`): the confirmations withdrawn where the reference itself
    has a surface facing away within sheet_gap behind its hit (through up to 4 layers): a
    two-sided sheet (or two crossing sheets, or a stack of cards) whose depth order a little
    vertex noise in the mesh can swap; except (`double_back_gap`) where the mesh shows two
    layers there and both face away (a flip in a sheet drawn as two layers: the flipped face
    lies on the other layer's, both turned from the camera), with no camera-facing one behind
    them."""
    sheet = np.zeros(len(ok), bool)
    if cfg.sheet_gap <= 0 or not ok.any():
        return sheet
    idx = np.flatnonzero(ok)
    sheet[idx[ref_surface.layer_behind(loc[idx], rays.dir[idx], cfg.sheet_gap, facing=False,
                                       margin=cfg.ref_facing)]] = True
    if cfg.double_back_gap > 0:
        idx = np.flatnonzero(sheet & (rays.source == BACKFACE) & np.isfinite(rays.seen))
        if len(idx):
            seen_pt = rays.seen_points(idx)
            ms = mesh_surface()
            two = ms.layer_behind(seen_pt, rays.dir[idx], cfg.double_back_gap, facing=False)
            two &= ~ms.front_behind(seen_pt, rays.dir[idx], cfg.mesh_sheet_gap)
            sheet[idx[two]] = False
    return sheet


def _mesh_sheet(rays: _Rays, ok, mesh_surface, cfg: DetectConfig) -> np.ndarray:
    """Sheet guard on the mesh (ours, `mesh_sheet_gap`): the confirmations withdrawn where the
    mesh shows the back of a surface but right behind it (closer than mesh_sheet_gap) has the
    camera-facing surface the reference has: a two-sided sheet or a folded sliver whose depth
    order a small offset swapped, not a missing or inverted surface."""
    out = np.zeros(len(ok), bool)
    if cfg.mesh_sheet_gap <= 0:
        return out
    idx = np.flatnonzero(ok & (rays.source == BACKFACE) & np.isfinite(rays.seen))
    if len(idx):
        out[idx[mesh_surface().front_behind(rays.seen_points(idx), rays.dir[idx], cfg.mesh_sheet_gap)]] = True
    return out


def _rim_margin(rays: _Rays, ok, loc, ref_surface, cfg: DetectConfig) -> np.ndarray:
    """Rim margin (ours, `rim_gap`): the confirmations withdrawn where the reference hit or
    the mesh surface seen at the pixel lies within rim_gap of the reference's open edges: a
    mesh that is not exactly its reference ends a little short of (or beyond) its open rims,
    and a pixel that sees past a rim on one of them and not on the other is no defect."""
    out = np.zeros(len(ok), bool)
    if cfg.rim_gap <= 0:
        return out
    idx = np.flatnonzero(ok)
    near = ref_surface.rim_distance(loc[idx], cfg.rim_gap / 4) < cfg.rim_gap
    seen = np.flatnonzero(np.isfinite(rays.seen[idx]))
    near[seen] |= ref_surface.rim_distance(rays.seen_points(idx[seen]), cfg.rim_gap / 4) < cfg.rim_gap
    out[idx[near]] = True
    return out


def _near_miss(rays: _Rays, ok, loc, tri, mesh_u, mesh_normals, ref_surface, cfg: DetectConfig) -> np.ndarray:
    """Near-miss guard (ours, `near_miss_gap`): the confirmations withdrawn where the mesh
    surface seen lies well behind the broken point (or there is none), yet the mesh has a
    surface facing the reference's way right at it: the ray only missed it.  Where the mesh
    shows a surface at the point's depth (a flip), the guard does not apply."""
    out = np.zeros(len(ok), bool)
    if cfg.near_miss_gap <= 0 or not ok.any():
        return out
    missed = rays.seen > np.linalg.norm(loc - rays.origin, axis=1) + cfg.agree_gap
    idx = np.flatnonzero(ok & missed)
    out[idx[within_distance(loc[idx], mesh_u.vertices, triangulate(mesh_u)[0], cfg.near_miss_gap,
                            facing=(ref_surface.normals[tri[idx]], mesh_normals))]] = True
    return out


def _reference_near_miss(rays: _Rays, ok, loc, ref_surface, mesh_normals, cfg: DetectConfig) -> np.ndarray:
    """Near-miss guard on the reference (ours, `ref_near_miss_gap`): the confirmations
    withdrawn where the mesh surface seen lies in front of the reference's hit (by more than
    agree_gap) yet the reference has a surface within ref_near_miss_gap of it along the
    face's normal: the ray only grazed past the reference there (a thin sheet seen edge-on,
    whose dense reference lies a little off the mesh's face) and met the reference's far side
    behind.  A flip shows its surface at the reference's depth and a hole behind it: neither
    is guarded."""
    out = np.zeros(len(ok), bool)
    if cfg.ref_near_miss_gap <= 0 or not ok.any():
        return out
    ahead = rays.seen < np.linalg.norm(loc - rays.origin, axis=1) - cfg.agree_gap
    idx = np.flatnonzero(ok & ahead & (rays.face >= 0))
    if len(idx):
        gap = cfg.ref_near_miss_gap
        pts, n = rays.seen_points(idx), mesh_normals[rays.face[idx]]
        o = pts + n * gap
        hit, hl, _ = ref_surface.first_hits(o, -n)
        near = np.zeros(len(idx), bool)
        near[hit] = np.linalg.norm(hl[hit] - o[hit], axis=1) <= 2 * gap
        out[idx[near]] = True
    return out


def _sheet_in_shell(rays: _Rays, ok, mesh_u: PolyMesh, ref_surface, mesh_surface, mesh_normals,
                    cfg: DetectConfig) -> np.ndarray:
    """Shell guard (ours, `shell_gap`): the confirmations withdrawn where the back face the
    pixel shows lies inside a thin shell of the reference (walls on both sides of it along its
    normal, facing away from it, less than shell_gap apart) and where the mesh has nothing
    ahead of the face (`RayScene.sheet_in_shell`): a sheet, which a dense reference draws
    as a closed shell round it (a face flipped on a thin closed solid has the solid's other
    side ahead of it)."""
    out = np.zeros(len(ok), bool)
    if cfg.shell_gap <= 0 or not ok.any():
        return out
    idx = np.flatnonzero(ok & (rays.source == BACKFACE) & np.isfinite(rays.seen))
    idx = idx[open_parts(mesh_u)[triangulate(mesh_u)[1][rays.face[idx]]]]     # a closed part is no sheet
    if len(idx):
        out[idx[ref_surface.sheet_in_shell(mesh_surface(), rays.seen_points(idx), mesh_normals[rays.face[idx]],
                                           cfg.shell_gap, cfg.shell_clear)]] = True
    return out


def _shell_border(rays: _Rays, ok, loc, mesh_u: PolyMesh, ref_surface, mesh_surface, cfg: DetectConfig) -> np.ndarray:
    """Shell guard at a sheet's border (ours, `shell_gap`): the coverage confirmations
    withdrawn within shell_gap / 2 of an open edge of the mesh that lies inside a shell of the
    reference (`open_rims.edges_in_shell`): the shell's rounded rim round the sheet's border,
    which the sheet seen edge-on does not cover."""
    out = np.zeros(len(ok), bool)
    if cfg.shell_gap <= 0:
        return out
    idx = np.flatnonzero(ok & (rays.source == COVERAGE))
    if not len(idx):
        return out
    border = edges_in_shell(mesh_u, ref_surface, mesh_surface, cfg)
    if len(border):
        near = np.isfinite(cKDTree(border).query(loc[idx], distance_upper_bound=cfg.shell_gap / 2)[0])
        out[idx[near]] = True
    return out


def _offset_cover(rays: _Rays, ok, loc, tri, mesh_u: PolyMesh, mesh_normals, ref_surface,
                  cfg: DetectConfig) -> np.ndarray:
    """Offset-cover guard (ours, `coverage_gap`): the coverage confirmations withdrawn where
    a closed part of the mesh has a surface facing the reference's way within coverage_gap of
    the broken point and the mesh has no open edge within coverage_gap: the mesh has that
    surface, offset (a dense reference's cap merged or rounded over closed parts that
    intersect), where the pixel showed another one behind.  A hole opens its part and has its
    open rim near, so its points are kept."""
    out = np.zeros(len(ok), bool)
    idx = np.flatnonzero(ok & (rays.source == COVERAGE))
    if not len(idx):
        return out
    V = mesh_u.vertices
    tris, face_of = triangulate(mesh_u)
    closed = ~open_parts(mesh_u)[face_of]
    if not closed.any():
        return out
    near = within_distance(loc[idx], V, tris[closed], cfg.coverage_gap,
                           facing=(ref_surface.normals[tri[idx]], mesh_normals[closed]))
    rim = graph.boundary_edges(mesh_u)
    if len(rim) and near.any():
        i = np.flatnonzero(near)
        near[i] = segment_distance(loc[idx[i]], V[rim[:, 0]], V[rim[:, 1]]) > cfg.coverage_gap
    out[idx[near]] = True
    return out


def _proxy_depth(rays: _Rays, ok, loc, drawn: "RasterSurface | None", cfg: DetectConfig) -> np.ndarray:
    """Raster proxy guard (`raster_proxy_above`): the coverage confirmations withdrawn where the
    reference's own hit is not nearer than the mesh surface seen by coverage_gap (a proxy's
    depth is the reference's only to within a cell)."""
    out = np.zeros(len(ok), bool)
    if drawn is None or drawn.of_ref is None:
        return out
    cov = np.flatnonzero(ok & (rays.source == COVERAGE))
    near = np.linalg.norm(loc[cov] - rays.origin[cov], axis=1) + cfg.coverage_gap
    out[cov[~(rays.seen[cov] > near)]] = True
    return out


def _confirmed(rays: _Rays, ref_surface, mesh_surface, mesh_u, mesh_normals, drawn, cfg: DetectConfig):
    """Alg. 1, line 7: each candidate ray cast against the reference, confirmed where its first
    hit faces the camera; then the guards withdraw, in order, the confirmations that only say
    the mesh is not exactly its reference.  Returns (confirmed mask, hit points, hit triangles)."""
    ok, loc, tri = ref_surface.confirm(rays.origin, rays.dir, cfg.ref_facing)
    ok &= ~_reference_sheet(rays, ok, loc, ref_surface, mesh_surface, cfg)
    ok &= ~_mesh_sheet(rays, ok, mesh_surface, cfg)
    ok &= ~_rim_margin(rays, ok, loc, ref_surface, cfg)
    ok &= ~_near_miss(rays, ok, loc, tri, mesh_u, mesh_normals, ref_surface, cfg)
    ok &= ~_reference_near_miss(rays, ok, loc, ref_surface, mesh_normals, cfg)
    ok &= ~_sheet_in_shell(rays, ok, mesh_u, ref_surface, mesh_surface, mesh_normals, cfg)
    ok &= ~_shell_border(rays, ok, loc, mesh_u, ref_surface, mesh_surface, cfg)
    ok &= ~_offset_cover(rays, ok, loc, tri, mesh_u, mesh_normals, ref_surface, cfg)
    ok &= ~_proxy_depth(rays, ok, loc, drawn, cfg)
    return ok, loc, tri


def detect(mesh: PolyMesh, reference: PolyMesh, cfg: DetectConfig = DetectConfig(),
           reference_cache: dict | None = None, measure_all: bool = False) -> Detection:
    """Run Alg. 1 on `mesh` against `reference` (both in input coordinates).  With
    `measure_all`, every cluster's local support is computed, not only where the filter
    needs it (benchmarks).  `reference_cache`: a dict kept across the calls on one reference
    (the rounds of a repair), holding its unit-sphere copy and Embree scene per frame, so a
    dense reference's BVH is built once, not once per round."""
    t0 = time.perf_counter()
    transform = Similarity.unit_sphere(np.concatenate([used_vertices(reference), used_vertices(mesh)]))
    mesh_u = transform.apply_mesh(mesh)
    ref_u, ref_surface = _reference_scene(reference, transform, reference_cache)
    rast = rasterizer(cfg.H)
    rast.upload_mesh("mesh", mesh_u)
    mesh_normals = triangle_normals(mesh_u)
    mesh_surface = functools.cache(lambda: ReferenceSurface(mesh_u))  # only if a sheet guard needs it
    use_ref_raster = cfg.coverage or cfg.raster_prefilter
    cams = cameras(cfg.N_v, cfg.H, cfg.view_distance, cfg.fov_margin)
    # the reference's rasters depend on the frame and the views only: a repair's rounds (one
    # frame) draw them once (a 10^6-triangle reference: 4-5 s of llvmpipe per detection)
    raster_key = (_frame_key(transform), "raster", cfg.H, cfg.eps_dot, cfg.N_v, cfg.view_distance, cfg.fov_margin,
                  cfg.raster_proxy_above, cfg.raster_cell)
    held = reference_cache.get(raster_key) if reference_cache is not None and use_ref_raster else None
    keep = [] if held is None and reference_cache is not None and use_ref_raster else None
    drawn = None
    if use_ref_raster:
        drawn = held[2] if held is not None else raster_surface(ref_u, ref_surface, cams[0], cfg)
        if held is None:
            rast.upload_mesh("ref", drawn.mesh)
    footprint = np.zeros(len(drawn.normals) if drawn else 0, dtype=np.int64) if held is None else held[1]
    t_setup = time.perf_counter() - t0

    rows = []                       # per view: (origins, dirs, sources, views, seen, faces)
    ref_images = []                 # per view: the reference's raster, for the local support
    t_render = 0.0
    strided = 0
    for cam_index, cam in enumerate(cams):
        t = time.perf_counter()
        img = rast.render("mesh", cam, cfg.eps_dot)
        rimg = None
        if held is not None:
            rimg = held[0][cam_index]
        elif use_ref_raster:
            rimg = rast.render("ref", cam, cfg.eps_dot)
            front = rimg[:, 0] > 0
            footprint += np.bincount(rimg[front, 0].astype(np.int64) - 1, minlength=len(footprint))
            if keep is not None:
                keep.append(rimg)
        t_render += time.perf_counter() - t
        if rimg is not None and (cfg.support_filter or measure_all):
            ref_images.append(rimg)
        pix, d, src, cut = _view_candidates(cam, img, rimg, mesh_normals, drawn, cfg)
        strided += cut
        if len(pix):
            rows.append((np.broadcast_to(cam.eye, d.shape), d, src, np.full(len(pix), cam_index),
                         np.where(img[pix, 0] != 0, img[pix, 1], np.inf), np.abs(img[pix, 0]).astype(np.int64) - 1))
    if keep is not None:
        reference_cache[raster_key] = (keep, footprint, drawn)
    t = time.perf_counter()
    if rows:
        rays = _Rays(*(np.concatenate(c) for c in zip(*rows)))
        rays.origin = np.ascontiguousarray(rays.origin)
        ok, loc, tri = _confirmed(rays, ref_surface, mesh_surface, mesh_u, mesh_normals, drawn, cfg)
        points, source, view, ref_tri = loc[ok], rays.source[ok], rays.view[ok], tri[ok]
        normal = ref_surface.normals[ref_tri]
        # Where the mesh shows a surface at the reference's depth, the mesh is there but faces
        # the wrong way (a flip); elsewhere the surface is missing (a hole).
        hole = rays.seen[ok] > np.linalg.norm(points - rays.origin[ok], axis=1) + cfg.agree_gap
        n_cand = len(rays.dir)
    else:
        points, source, view, n_cand = np.zeros((0, 3)), np.zeros(0, dtype=np.int8), np.zeros(0, dtype=np.int64), 0
        normal, hole, ref_tri = np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64)
    t_ray = time.perf_counter() - t
    t = time.perf_counter()
    clusters = cluster_points(points, cfg.eps_cls, cfg.tau_bp, cfg.dedupe_voxel, normal, hole)
    for c in clusters:
        # support: the share of the pixels in which the reference triangles under the cluster
        # are seen facing the camera that confirmed a broken point (a defect is confirmed
        # wherever it shows; a seam in a thin band of it)
        under = np.unique(drawn.of(ref_tri[c.members])) if drawn is not None else np.zeros(0, dtype=np.int64)
        seen = footprint[under[under >= 0]].sum()
        c.support = float(c.size / seen) if seen else 1.0
    unfiltered = clusters
    weak = [c for c in clusters if c.size < cfg.big_cluster and c.support < cfg.min_support]
    if cfg.support_filter and use_ref_raster and weak:
        _local_support(weak, points, ref_tri, ref_images, cams, drawn, cfg)
    if cfg.support_filter:
        clusters = [c for c in clusters if supported(c, cfg)]
    if cfg.facing:
        inside = _inside_out(mesh_u, ref_surface, mesh_surface, clusters, cfg)
        clusters = clusters + inside
        unfiltered = unfiltered + inside
    if cfg.open_rims:
        rims = open_rim_clusters(mesh_u, ref_surface, mesh_surface, cfg)
        clusters = clusters + rims
        unfiltered = unfiltered + rims
    t_cluster = time.perf_counter() - t
    timings = {"setup": t_setup, "render": t_render, "raycast": t_ray, "cluster": t_cluster,
               "total": time.perf_counter() - t0}
    if measure_all and use_ref_raster:   # untimed: figures for the benchmark's trade-off tables
        done = {id(c) for c in weak} if cfg.support_filter else set()
        rest = [c for c in unfiltered if id(c) not in done and c.source == "raster"]
        if rest:
            _local_support(rest, points, ref_tri, ref_images, cams, drawn, cfg)
    return Detection(transform, mesh_u, points, source, view, normal, hole, clusters, n_cand, timings,
                     unfiltered, strided)
