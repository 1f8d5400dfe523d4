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
from polymesh.facing import SAMPLES_PER_TRIANGLE, inverted_faces
from polymesh.transform import used_vertices
from polymesh.proximity import within_distance
from polymesh.triangulate import triangle_normals, triangulate

from .cluster import Cluster, cluster_points
from .confirm import ReferenceSurface
from .open_rims import open_rim_clusters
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


def _near(mask: np.ndarray, pix: np.ndarray, size: int, radius: int) -> np.ndarray:
    """For each flat pixel index: is any pixel of `mask` within `radius` (Chebyshev)?"""
    row, col = np.divmod(pix, size)
    out = np.zeros(len(pix), dtype=bool)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            r, c = row + dy, col + dx
            inside = (r >= 0) & (r < size) & (c >= 0) & (c < size)
            out |= inside & mask[np.where(inside, r * size + c, 0)]
    return out


def _erode(mask: np.ndarray, size: int, iterations: int) -> np.ndarray:
    pix = np.flatnonzero(mask)
    for _ in range(iterations):
        keep = _eroded_at(mask, pix, size)
        mask = np.zeros_like(mask)
        pix = pix[keep]
        mask[pix] = True
    return mask


def _open_per_view(ok: np.ndarray, pix: np.ndarray, key: np.ndarray, size: int, it: int) -> np.ndarray:
    """Morphological opening (3x3 cross, `it` times) of the confirmed-pixel mask of each view
    and candidate source (`key`): bands one or two pixels wide, where a mesh that is not
    exactly its reference differs from it at silhouettes and open rims, vanish; any defect at
    least 3x3 pixels wide in a view stays."""
    out = np.zeros_like(ok)
    order = np.argsort(key, kind="stable")
    k = key[order]
    starts = np.r_[0, np.flatnonzero(np.diff(k)) + 1, len(k)]
    img = np.zeros(size * size, dtype=bool)
    for a, b in zip(starts[:-1], starts[1:]):
        idx = order[a:b][ok[order[a:b]]]
        if len(idx) == 0:
            continue
        p = pix[idx]
        img[p] = True
        eroded = _erode(img, size, it)
        for _ in range(it):  # dilation within the original set (exact opening for it == 1)
            kept_mask = _dilated_at(eroded, p, size)
            eroded = np.zeros_like(img)
            eroded[p[kept_mask]] = True
        out[idx] = eroded[p]
        img[p] = False
    return out


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point: its voxel on a grid of side `voxel` (unit-sphere frame)."""
    k = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def _local_support(clusters, points, ref_tri, rast, cams, ref_surface, cfg) -> None:
    """Each cluster's local support (ours): of all the pixels, over every view, in which the
    reference is seen facing the camera inside the cluster's own voxels (side local_voxel),
    the share that confirmed a broken point.  A real defect is confirmed wherever it shows;
    the disagreement of a mesh that is not exactly its reference shows as a thin band in a
    few views, inside voxels that every other view sees unbroken.  One more pass of the
    reference's raster, only for meshes with clusters, only over the triangles under them."""
    keys, owner = [], []
    for i, c in enumerate(clusters):
        k = np.unique(_voxel_keys(points[c.members], cfg.local_voxel))
        keys.append(k)
        owner.append(np.full(len(k), i))
    keys, owner = np.concatenate(keys), np.concatenate(owner)
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], owner[order]
    under = np.zeros(len(ref_surface.tris) + 1, dtype=bool)  # by raster id (triangle + 1)
    under[np.unique(ref_tri[np.concatenate([c.members for c in clusters])]) + 1] = True
    seen = np.zeros(len(clusters), dtype=np.int64)
    for cam in cams:
        rimg = rast.render("ref", cam, cfg.eps_dot)
        rid = rimg[:, 0].astype(np.int64)
        pix = np.flatnonzero((rid > 0) & under[np.maximum(rid, 0)])
        if len(pix) == 0:
            continue
        d = cam.pixel_rays(pix)
        facing = np.einsum("ij,ij->i", ref_surface.normals[rid[pix] - 1], d) < -cfg.ref_facing
        pix, d = pix[facing], d[facing]
        k = _voxel_keys(cam.eye + d * rimg[pix, 1, None].astype(np.float64), cfg.local_voxel)
        at = np.minimum(np.searchsorted(keys, k), len(keys) - 1)
        hit = keys[at] == k
        seen += np.bincount(owner[at[hit]], minlength=len(clusters))
    for c, s in zip(clusters, seen):
        c.local_support = float(min(1.0, c.size / s)) if s else 1.0


def _inside_out(mesh_u: PolyMesh, ref_surface: ReferenceSurface, clusters: list[Cluster],
                cfg: DetectConfig) -> list[Cluster]:
    """Clusters of the faces the reference sees wound the other way (ours, `cfg.facing`):
    one per connected group of them, not within eps_cls of a raster cluster's points.  Its
    size is the number of facing samples on it (SAMPLES_PER_TRIANGLE, 7, per triangle)."""
    bad = np.flatnonzero(inverted_faces(mesh_u, ref_surface, cfg.facing_radius, cfg.facing_min_width))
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
    key = (transform.center.tobytes(), transform.scale)
    if reference_cache is not None and key in reference_cache:
        ref_u, ref_surface = reference_cache[key]
    else:
        ref_u = transform.apply_mesh(reference)
        ref_surface = ReferenceSurface(ref_u)
        if reference_cache is not None:
            reference_cache.clear()              # one frame kept: the rounds' frame rarely moves
            reference_cache[key] = ref_u, ref_surface
    rast = rasterizer(cfg.H)
    rast.upload_mesh("mesh", mesh_u)
    mesh_normals = triangle_normals(mesh_u)
    mesh_surface = functools.cache(lambda: ReferenceSurface(mesh_u))  # only if the sheet guard needs it
    use_ref_raster = cfg.coverage or cfg.raster_prefilter
    if use_ref_raster:
        rast.upload_mesh("ref", ref_u)
    cams = cameras(cfg.N_v, cfg.H, cfg.view_distance, cfg.fov_margin)
    footprint = np.zeros(len(ref_surface.tris), dtype=np.int64)  # front-facing pixels per ref triangle
    t_setup = time.perf_counter() - t0

    origins, dirs, sources, pixels, views, mesh_dist = [], [], [], [], [], []
    t_render = 0.0
    strided = 0
    for cam_index, cam in enumerate(cams):
        t = time.perf_counter()
        img = rast.render("mesh", cam, cfg.eps_dot)
        t_render += time.perf_counter() - t
        ids = img[:, 0]
        cand = ids < 0
        src = np.zeros(len(ids), dtype=np.int8)
        if use_ref_raster:
            t = time.perf_counter()
            rimg = rast.render("ref", cam, cfg.eps_dot)
            t_render += time.perf_counter() - t
            ref_front = rimg[:, 0] > 0
            footprint += np.bincount(rimg[ref_front, 0].astype(np.int64) - 1, minlength=len(footprint))
            if cfg.raster_prefilter:
                # The reference's own raster already says where its first surface faces away
                # (or is absent); only rays it sees front-facing are worth casting.
                cpix = np.flatnonzero(cand)
                cand[cpix[~_dilated_at(ref_front, cpix, cfg.H)]] = False
        if cfg.coverage:
            uncovered = ref_front & ((ids == 0) | (img[:, 1] > rimg[:, 1] + cfg.coverage_gap))
            # Only where the reference faces the camera squarely: at grazing angles a vertex
            # offset far below a pixel moves the silhouette or the depth by a lot.
            upix = np.flatnonzero(uncovered)
            if len(upix):
                tri = rimg[upix, 0].astype(np.int64) - 1
                nd = np.einsum("ij,ij->i", ref_surface.normals[tri], cam.pixel_rays(upix))
                uncovered[upix[nd >= -cfg.coverage_facing]] = False
            uncovered = _erode(uncovered, cfg.H, cfg.coverage_erode) & ~cand
            src[uncovered] = COVERAGE
            cand |= uncovered
        if use_ref_raster and cfg.agree_radius > 0:
            # Where mesh and reference show the same front-facing surface at the same depth
            # they agree; a candidate within a pixel or two of agreement is the seam of a
            # mesh that is not exactly its reference (open rims, silhouettes), not a defect.
            agree = (ids > 0) & (rimg[:, 0] > 0) & (np.abs(img[:, 1] - rimg[:, 1]) < cfg.agree_gap)
            cpix = np.flatnonzero(cand)
            cand[cpix[_near(agree, cpix, cfg.H, cfg.agree_radius)]] = False
        pix = np.flatnonzero(cand)
        if cfg.max_view_rays > 0 and len(pix) > cfg.max_view_rays:
            pix = pix[::-(-len(pix) // cfg.max_view_rays)]
            strided += 1
        d = cam.pixel_rays(pix)
        if len(pix) and cfg.back_facing > -cfg.eps_dot:
            # The back-face test with a margin (ours): a face seen almost edge-on flips
            # sides under a vertex offset far below a pixel.
            back = np.flatnonzero(src[pix] == BACKFACE)
            tri = (-ids[pix[back]]).astype(np.int64) - 1
            keep = np.ones(len(pix), dtype=bool)
            keep[back] = np.einsum("ij,ij->i", mesh_normals[tri], d[back]) > cfg.back_facing
            pix, d = pix[keep], d[keep]
        if len(pix):
            dirs.append(d)
            origins.append(np.broadcast_to(cam.eye, d.shape))
            sources.append(src[pix])
            pixels.append(pix)
            mesh_dist.append(np.where(ids[pix] != 0, img[pix, 1], np.inf))
            views.append(np.full(len(pix), cam_index))
    t = time.perf_counter()
    if dirs:
        dirs_a = np.concatenate(dirs)
        orig_a = np.ascontiguousarray(np.concatenate(origins))
        src_a = np.concatenate(sources)
        view_a = np.concatenate(views)
        md = np.concatenate(mesh_dist)  # distance to the mesh surface seen (inf: background)
        ok, loc, tri = ref_surface.confirm(orig_a, dirs_a, cfg.ref_facing)
        sheet = np.zeros(len(ok), bool)
        if cfg.sheet_gap > 0 and ok.any():
            # Sheet guard (ours): no confirmation where the reference itself has a surface facing
            # away within sheet_gap behind its hit (through up to 4 layers): a two-sided sheet
            # (or two crossing sheets, or a stack of cards) whose depth order a little vertex
            # noise in the mesh can swap.
            idx = np.flatnonzero(ok)
            sheet[idx[ref_surface.layer_behind(loc[idx], dirs_a[idx], cfg.sheet_gap, facing=False,
                                               margin=cfg.ref_facing)]] = True
            if cfg.double_back_gap > 0:
                # ... except where the mesh shows two layers there and both face away (a flip in
                # a sheet drawn as two layers: the flipped face lies on the other layer's, both
                # turned from the camera), with no camera-facing one behind them
                idx = np.flatnonzero(sheet & (src_a == BACKFACE) & np.isfinite(md))
                if len(idx):
                    seen_pt = orig_a[idx] + dirs_a[idx] * md[idx, None]
                    ms = mesh_surface()
                    two = ms.layer_behind(seen_pt, dirs_a[idx], cfg.double_back_gap, facing=False)
                    two &= ~ms.front_behind(seen_pt, dirs_a[idx], cfg.mesh_sheet_gap)
                    sheet[idx[two]] = False
            ok &= ~sheet
        if cfg.confirm_open > 0:
            ok = _open_per_view(ok, np.concatenate(pixels), view_a * 2 + src_a, cfg.H, cfg.confirm_open)
        if cfg.mesh_sheet_gap > 0:
            # Sheet guard (ours): the mesh shows the back of a surface, but right behind it
            # (closer than mesh_sheet_gap) the mesh has the camera-facing surface the
            # reference has: a two-sided sheet or a folded sliver whose depth order a small
            # offset swapped, not a missing or inverted surface.
            idx = np.flatnonzero(ok & (src_a == BACKFACE) & np.isfinite(md))
            if len(idx):
                seen_pt = orig_a[idx] + dirs_a[idx] * md[idx, None]
                ok[idx[mesh_surface().front_behind(seen_pt, dirs_a[idx], cfg.mesh_sheet_gap)]] = False
        if cfg.rim_gap > 0:
            # Rim margin (ours): a mesh that is not exactly its reference ends a little short
            # of (or beyond) the reference's open rims, and a pixel that sees past a rim on
            # one of them and not on the other is no defect.  Both the reference hit and the
            # mesh surface seen at the pixel are checked against the reference's open edges.
            idx = np.flatnonzero(ok)
            near = ref_surface.rim_distance(loc[idx], cfg.rim_gap / 4) < cfg.rim_gap
            seen = np.flatnonzero(np.isfinite(md[idx]))
            seen_pt = orig_a[idx[seen]] + dirs_a[idx[seen]] * md[idx[seen], None]
            near[seen] |= ref_surface.rim_distance(seen_pt, cfg.rim_gap / 4) < cfg.rim_gap
            ok[idx[near]] = False
        if cfg.near_miss_gap > 0 and ok.any():
            # Near-miss guard (ours): the mesh surface seen lies well behind the broken point
            # (or there is none), yet the mesh has a surface facing the reference's way right
            # at it; the ray only missed it (see DetectConfig.near_miss_gap).  Where the mesh
            # shows a surface at the point's depth (a flip), the guard does not apply.
            missed = md > np.linalg.norm(loc - orig_a, axis=1) + cfg.agree_gap
            idx = np.flatnonzero(ok & missed)
            near = within_distance(loc[idx], mesh_u.vertices, triangulate(mesh_u)[0], cfg.near_miss_gap,
                                   facing=(ref_surface.normals[tri[idx]], mesh_normals))
            ok[idx[near]] = False
        points, source, view, ref_tri = loc[ok], src_a[ok], view_a[ok], tri[ok]
        normal = ref_surface.normals[ref_tri]
        # Where the mesh shows a surface at the reference's depth, the mesh is there but faces
        # the wrong way (a flip); elsewhere the surface is missing (a hole).
        hole = md[ok] > np.linalg.norm(points - orig_a[ok], axis=1) + cfg.agree_gap
        n_cand = len(dirs_a)
    else:
        points, source, view, n_cand = np.zeros((0, 3)), np.zeros(0, dtype=np.int8), np.zeros(0, dtype=np.int64), 0
        normal, hole, ref_tri = np.zeros((0, 3)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64)
    t_ray = time.perf_counter() - t
    t = time.perf_counter()
    clusters = cluster_points(points, cfg.eps_cls, cfg.tau_bp, cfg.dedupe_voxel, view, cfg.min_views,
                              normal, hole)
    for c in clusters:
        # support: the share of the pixels in which the reference triangles under the cluster
        # are seen facing the camera that confirmed a broken point (a defect is confirmed
        # wherever it shows; a seam in a thin band of it)
        seen = footprint[np.unique(ref_tri[c.members])].sum()
        c.support = float(c.size / seen) if seen else 1.0
    unfiltered = clusters
    weak = [c for c in clusters if c.size < cfg.big_cluster and c.support < cfg.min_support]
    if cfg.support_filter and use_ref_raster and weak:
        _local_support(weak, points, ref_tri, rast, cams, ref_surface, cfg)
    if cfg.support_filter:
        clusters = [c for c in clusters if supported(c, cfg)]
    if cfg.facing:
        inside = _inside_out(mesh_u, ref_surface, clusters, cfg)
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
            _local_support(rest, points, ref_tri, rast, cams, ref_surface, cfg)
    return Detection(transform, mesh_u, points, source, view, normal, hole, clusters, n_cand, timings,
                     unfiltered, strided)
