"""Defaults of Alg. 1 (broken-point detection) and Alg. 2 (damage-region extraction)."""
from __future__ import annotations

from dataclasses import dataclass

from ._base import Overridable
from .repair import FACING_RADIUS


@dataclass(frozen=True)
class DetectConfig(Overridable):
    # --- Alg. 1, the paper's defaults ---------------------------------------------------
    N_v: int = 48              # viewpoints on a Fibonacci sphere
    H: int = 640               # rasterization resolution (H x H)
    eps_dot: float = 1e-4      # back-face test: candidate when n . d > -eps_dot
    eps_cls: float = 0.05      # DBSCAN radius (unit-sphere frame)
    tau_bp: int = 10           # clusters with fewer points are discarded
    # --- ours (the paper leaves them open) -----------------------------------------------
    view_distance: float = 3.0   # camera distance from the center of the unit sphere
    fov_margin: float = 1.05     # field of view covers the unit sphere times this margin
    # Back-face margin (ours): a back-face candidate needs n . d > back_facing; -eps_dot is
    # the paper's test.
    back_facing: float = 0.05
    # A confirmed reference hit must face the camera by at least this much
    # (n_ref . d < -ref_facing).  eps_dot is the paper's choice; see docs/benchmarks.md.
    ref_facing: float = 0.2
    # Sheet guards (ours; 0 disables, see docs/algorithms.md): no confirmation where the
    # reference has a surface facing away less than sheet_gap behind its first hit, or where
    # the mesh has a camera-facing surface less than mesh_sheet_gap behind the back face seen.
    sheet_gap: float = 0.01
    mesh_sheet_gap: float = 0.01
    # ... except (ours; 0 disables) where the mesh shows a back face with another facing away
    # less than double_back_gap behind it and no camera-facing one within mesh_sheet_gap: a
    # flip in a sheet drawn as two layers (both layers then face away).
    double_back_gap: float = 0.003
    # Single-sided sheets in a shell (ours; 0 = they are defects): a dense reference (marching
    # cubes of a distance field, as generators make) draws a sheet of the low-poly mesh (a
    # leaf, a sail) as a thin closed shell round it.  A back face seen, or an open edge, of
    # the mesh lying inside such a shell of the reference (walls on both sides along the
    # face's normal, facing away, less than shell_gap apart, each at least shell_clear times
    # their spacing from it: inside, not on a wall as a face of a thin solid is) on a part of
    # the mesh with an open edge, and with nothing of the mesh ahead of the face within 1.5
    # times their spacing, is the sheet as the low-poly draws it, not a defect.
    shell_gap: float = 0.03
    shell_clear: float = 0.2
    # Rim margin (ours): broken points closer than this to an open edge of the reference
    # are dropped (a jittered or approximate mesh ends a little short of the reference's rims).
    rim_gap: float = 0.01
    # Near-miss guard (ours; 0 disables): a confirmed point whose ray meets the mesh well
    # behind it (or not at all), but that the mesh passes within near_miss_gap of with a
    # surface facing the reference's way, is where the mesh is, only offset: a ray that
    # grazes past a jittered silhouette edge by a fraction of a pixel and meets a back face
    # behind it.  A missing surface is farther than that from the mesh except in a band along
    # its rim; a flip shows its surface at the point's depth, and is not guarded.
    near_miss_gap: float = 0.003
    # ... and on the reference (ours; 0 disables): a confirmed point where the mesh surface
    # seen lies in front of the reference's hit, but the reference has a surface within
    # ref_near_miss_gap of it along its face's normal: the ray grazed past the reference (a
    # thin sheet seen edge-on, its dense reference a little off the face) and met its far side.
    ref_near_miss_gap: float = 0.005
    # A broken point lies this much nearer the camera than the mesh surface its pixel shows
    # (or the pixel shows none): the mesh surface is missing there (a hole), else the mesh is
    # there facing the wrong way (a flip); the near-miss guard's "well behind" is the same.
    agree_gap: float = 0.01
    # Support filter (ours; False = the paper: every DBSCAN cluster of tau_bp points counts).
    # A cluster is kept when it has at least big_cluster points, or a support of min_support
    # (the share of the pixels showing its reference triangles, facing the camera, over all
    # views, that confirmed), or a local support of min_local_support (the same share counted
    # inside its own voxels of side local_voxel).  A defect is confirmed wherever it shows;
    # the disagreement of a mesh that is not exactly its reference shows in a thin band
    # (against a re-tessellated, noisy reference those bands reach a support of 0.09:
    # docs/benchmarks.md has the trade-off).
    support_filter: bool = True
    big_cluster: int = 100
    min_support: float = 0.1
    min_local_support: float = 0.3
    local_voxel: float = 0.01
    # Inside-out faces (ours): the faces the reference sees wound the other way (the gate's
    # facing test, polymesh/facing.py, rays from facing_radius outside 7 points of each
    # triangle), if at least facing_min_width wide (a sliver's normal is noise), are defects
    # too: one cluster per connected group that no raster cluster already covers.
    facing: bool = True
    facing_radius: float = FACING_RADIUS   # the gate's own test, the same ray (set each with --set)
    facing_min_width: float = 0.005
    # ... and seen turned the other way by at least this share of its 7 samples per triangle
    # (ours; the gate's test has none): against a dense reference most samples of a face at a
    # rounded crease see no surface at the face's depth, and one or two that do are no verdict
    facing_min_share: float = 0.5
    # ... and a sample's verdict only from a reference surface within acos(facing_min_dot) of
    # parallel to the face (ours; 0 = any): a surface across the face (a rounded crease
    # beside a face narrower than the reference's resolution) says nothing of its winding
    facing_min_dot: float = 0.5
    # Open rims (ours, detection/open_rims.py): a point of an open edge of the mesh, farther
    # than open_rim_gap from every open edge of the reference, is a hole's rim when, 1 or 3
    # times open_rim_probe beyond it (on arcs about the edge), the reference has surface and
    # the mesh has none, and its edge does not run within open_rim_seam of another face's
    # edge (a seam or a fin); within open_rim_tip of a sharp tip of the mesh's rim, which a
    # dense reference rounds off, a point must be farther than open_rim_tip from the
    # reference's open edges; one hole cluster per connected group of at least open_rim_min
    # such points, beside any raster cluster of the same hole (Alg. 2 merges their groups).
    open_rims: bool = True
    open_rim_gap: float = 0.0075
    open_rim_probe: float = 0.005
    open_rim_min: int = 2
    open_rim_seam: float = 0.0025
    open_rim_tip: float = 0.015
    # Coverage test (beyond the paper): the reference is seen at a pixel where the mesh shows
    # nothing, or shows a surface more than `coverage_gap` farther than the reference.
    coverage: bool = True
    coverage_gap: float = 0.02
    coverage_facing: float = 0.2  # the reference must face the camera: n_ref . d < -this
    coverage_erode: int = 1      # pixels eroded off coverage masks (silhouette jitter)
    # Cast rays only for candidates where the reference's raster (or a neighbouring pixel)
    # shows a camera-facing reference surface; Embree still decides each one.
    raster_prefilter: bool = True
    # Raster proxy (ours; 0 disables): a reference with more triangles than raster_proxy_above
    # times a view's pixels (H x H) is drawn into the views through a copy clustered on a grid
    # of raster_cell pixels (polymesh/clustering.py; a pixel's side at the unit sphere's
    # center): its own triangles are smaller than a pixel, and llvmpipe draws each one in each
    # of the N_v views.  The rasters only choose candidates: Embree still confirms each
    # against the reference itself, and a coverage candidate stays only where the reference's
    # hit is nearer than the mesh by coverage_gap.
    raster_proxy_above: float = 1.0
    raster_cell: float = 2.0
    dedupe_voxel: float = 0.005  # voxel size for the weighted DBSCAN dedupe
    # Rays cast per view at most (ours): a view with more candidates keeps an evenly strided
    # share of them.  A mesh that matches its reference has a few thousand candidates over all
    # 48 views (a bundled sample's: 1.5k to 39k); one that does not (another mesh's reference,
    # a disc against a sphere) has millions, which would take gigabytes to confirm.  Counts
    # are then a sample of the pixels, and the mesh is still defective.
    max_view_rays: int = 10_000


@dataclass(frozen=True)
class RegionConfig(Overridable):
    w_B: int = 3     # target grown by this many BFS rings around the seed faces
    w_ctx: int = 1   # context: BFS rings around the target's boundary
