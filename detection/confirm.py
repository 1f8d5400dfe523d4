"""Alg. 1, line 7: confirm candidates by casting the pixel's ray against the reference with
Embree; a candidate is confirmed when the first reference hit is a correctly oriented
(camera-facing) face.  The broken point is recorded where the reference surface is."""
from __future__ import annotations

import numpy as np

from polymesh.rays import RayScene


class ReferenceSurface(RayScene):
    """A mesh (unit-sphere frame) behind an Embree BVH: the reference, for confirmation, or
    the mesh under test, for the sheet guard."""

    def front_behind(self, points: np.ndarray, dirs: np.ndarray, gap: float) -> np.ndarray:
        """For each ray continuing from a surface point: is there a camera-facing surface less
        than `gap` behind it?"""
        step = 1e-6
        o = points + dirs * step
        hit, loc, tri = self.first_hits(o, dirs)
        out = np.zeros(len(points), dtype=bool)
        if hit.any():
            near = np.linalg.norm(loc[hit] - o[hit], axis=1) + step < gap
            facing = np.einsum("ij,ij->i", self.normals[tri[hit]], dirs[hit]) < 0
            out[np.flatnonzero(hit)[near & facing]] = True
        return out

    def confirm(self, origins: np.ndarray, dirs: np.ndarray, ref_facing: float, sheet_gap: float = 0.0):
        """Confirmed mask, reference hit points and reference triangles of candidate rays.

        With `sheet_gap` > 0, a hit is not confirmed when the reference itself has a surface
        facing away within `sheet_gap` behind it along the ray: a two-sided sheet (or two
        crossing sheets) whose depth order a little vertex noise in the mesh can swap."""
        hit, loc, tri = self.first_hits(origins, dirs)
        facing = np.zeros(len(dirs), dtype=bool)
        facing[hit] = np.einsum("ij,ij->i", self.normals[tri[hit]], dirs[hit]) < -ref_facing
        if sheet_gap > 0 and facing.any():
            idx = np.flatnonzero(facing)
            step = 1e-6
            o2 = loc[idx] + dirs[idx] * step
            hit2, loc2, tri2 = self.first_hits(o2, dirs[idx])
            gap = np.linalg.norm(loc2 - o2, axis=1) + step
            away = np.zeros(len(idx), dtype=bool)
            away[hit2] = np.einsum("ij,ij->i", self.normals[tri2[hit2]], dirs[idx][hit2]) >= -ref_facing
            facing[idx[hit2 & away & (gap < sheet_gap)]] = False
        return facing, loc, tri
