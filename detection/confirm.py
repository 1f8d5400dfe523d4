"""Alg. 1, line 7: confirm candidates by casting the pixel's ray against the reference with
Embree; a candidate is confirmed when the first reference hit is a correctly oriented
(camera-facing) face.  The broken point is recorded where the reference surface is."""
from __future__ import annotations

import numpy as np

from polymesh.rays import RayScene


class ReferenceSurface(RayScene):
    """A mesh (unit-sphere frame) behind an Embree BVH: the reference, for confirmation, or
    the mesh under test, for the sheet guard."""

    def layer_behind(self, points: np.ndarray, dirs: np.ndarray, gap: float, facing: bool,
                     margin: float = 0.0, layers: int = 4) -> np.ndarray:
        """For each ray continuing from a surface point: does it meet, less than `gap` behind
        the point, a surface facing the camera (`facing`: n . d < -margin) or facing away
        (n . d >= -margin)?  Up to `layers` surfaces are passed through, so a stack of
        near-coincident cards (leaves drawn as several layers) counts as one sheet."""
        step = 1e-6
        out = np.zeros(len(points), dtype=bool)
        active = np.arange(len(points))
        o = points + dirs * step
        travelled = np.full(len(points), step)
        for _ in range(layers):
            if len(active) == 0:
                break
            hit, loc, tri = self.first_hits(o, dirs[active])
            d = np.where(hit, np.linalg.norm(loc - o, axis=1), np.inf)
            travelled = travelled + d
            within = hit & (travelled < gap)
            nd = np.einsum("ij,ij->i", self.normals[np.maximum(tri, 0)], dirs[active])
            want = within & ((nd < -margin) if facing else (nd >= -margin))
            out[active[want]] = True
            go = within & ~want
            active, o, travelled = active[go], loc[go] + dirs[active[go]] * step, travelled[go] + step
        return out

    def front_behind(self, points: np.ndarray, dirs: np.ndarray, gap: float) -> np.ndarray:
        """Is there a camera-facing surface less than `gap` behind each point (along its ray)?"""
        return self.layer_behind(points, dirs, gap, facing=True)

    def confirm(self, origins: np.ndarray, dirs: np.ndarray, ref_facing: float):
        """Confirmed mask (the first hit faces the camera by more than `ref_facing`), reference
        hit points and reference triangles of candidate rays.  The sheet guards that then
        withdraw confirmations are in `detection.detect`."""
        hit, loc, tri = self.first_hits(origins, dirs)
        facing = np.zeros(len(dirs), dtype=bool)
        facing[hit] = np.einsum("ij,ij->i", self.normals[tri[hit]], dirs[hit]) < -ref_facing
        return facing, loc, tri
