"""Alg. 1, line 9: DBSCAN of the confirmed broken points; small clusters are dropped.

Tens of thousands of points fall on a few defects, so points are first deduplicated onto a
fine voxel grid and DBSCAN runs on the voxel means weighted by their point counts
(`sample_weight`), which gives the same clusters as on the raw points up to the voxel size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.cluster import DBSCAN


@dataclass
class Cluster:
    size: int              # number of broken points (pixels) in the cluster
    center: np.ndarray     # mean point (unit-sphere frame)
    points: np.ndarray     # (n, 3) voxel-mean points, for region extraction
    weights: np.ndarray    # (n,) raw points per voxel point
    members: np.ndarray    # indices of the raw input points in this cluster
    normals: np.ndarray | None = None  # (n, 3) mean reference normal per voxel point
    hole: np.ndarray | None = None     # (n,) voxel point lies where the mesh surface is missing
    support: float = 1.0               # confirmed share of the reference pixels under it (detect)
    local_support: float = 1.0         # the same, counted in the cluster's own voxels (detect)
    source: str = "raster"             # "raster" (Alg. 1's pixels), "facing" (inside-out faces), "rim" (open rims)


def cluster_points(points: np.ndarray, eps: float, tau_bp: int, voxel: float,
                   normal: np.ndarray | None = None, hole: np.ndarray | None = None) -> list[Cluster]:
    """DBSCAN clusters of at least `tau_bp` points (`normal`, `hole`: per point, averaged
    and voted per voxel point)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < tau_bp:
        return []
    keys = np.floor(points / voxel).astype(np.int64)
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    reps = np.zeros((len(counts), 3))
    np.add.at(reps, inv, points)
    reps /= counts[:, None]
    vox_normal = vox_hole = None
    if normal is not None:
        vox_normal = np.zeros((len(counts), 3))
        np.add.at(vox_normal, inv, normal)
        ln = np.linalg.norm(vox_normal, axis=1, keepdims=True)
        vox_normal /= np.where(ln > 0, ln, 1.0)
    if hole is not None:
        vox_hole = np.bincount(inv, weights=hole.astype(float), minlength=len(counts)) > counts / 2
    labels = DBSCAN(eps=eps, min_samples=tau_bp).fit(reps, sample_weight=counts).labels_
    out = []
    point_label = labels[inv]
    for lab in np.unique(labels[labels >= 0]):
        sel = labels == lab
        w = counts[sel]
        size = int(w.sum())
        members = np.flatnonzero(point_label == lab)
        if size < tau_bp:
            continue
        pts = reps[sel]
        out.append(Cluster(size, (pts * w[:, None]).sum(0) / size, pts, w, members,
                           None if vox_normal is None else vox_normal[sel],
                           None if vox_hole is None else vox_hole[sel]))
    out.sort(key=lambda c: -c.size)
    return out
