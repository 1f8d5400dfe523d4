"""The classical hole fills (Liepa's programme, repair/liepa.py, over the loops of
repair/holes.py), three repairers and one baseline:

- `fill_candidates` (the `liepa` repairer): the target unchanged plus the triangles that close
  every open loop running along it (a hole at the region); with a reference each fill is
  refined and moved onto it (repair/fit.py), in two ways, and the gate picks the first of the
  candidates that passes.
- `refill_candidates` (the `refill` repairer): the target removed and the loop it leaves
  filled the same way.
- `fill_holes`: one fill of the target's holes, by one projection.
- `fill_region`: the local-editing baseline.  The target is removed and the exposed loops
  filled (the "Liepa hole filling of the removed region" of the paper's comparison).
"""
from __future__ import annotations

import numpy as np

from configs import GateConfig
from polymesh import PolyMesh
from polymesh.facing import inverted_faces
from polymesh.graph import open_half_edges
from polymesh.sampling import sample_surface

from .fit import FIT_TOLERANCE, PROJECTIONS, decimate_on, decimation_tolerance, fit_fill
from .gate import Patch, fill_room, patch_area
from .holes import HoleLoop, fill_new_openings, target_loops, with_islands

# interior fill edges longer than one of these times the rim's mean edge are split (up to 3
# times); each loop gets the coarsest of them whose fill lies on the reference
REFINE_EDGES = (1.5, 0.75, 0.5)


def fill_candidates(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig,
                    closed: set | None = None) -> list[Patch]:
    """The hole fills the gate chooses among, in this order: refined and moved to the closest
    facing reference point; refined and moved along the fill's normal (better where sheets
    lie close together); the plain fill, no new vertex.  A variant that leaves every loop open
    (all off the reference) is not a candidate.  The loops are found and triangulated once.
    `closed`: loops (frozensets of vertex ids, `Patch.info["loops"]`) that another patch of
    the round already closes, left out here (a hole whose rim runs along two regions)."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    loops = target_loops(mesh, target, reference, gate)
    if closed:
        loops = [it for it in loops if frozenset(it.loop) not in closed]
    out = []
    ringed = with_islands(mesh, loops, reference, gate) if reference is not None else loops
    for found in ([ringed, loops] if ringed is not loops else [loops]):
        for how in PROJECTIONS:
            p = _fill(mesh, target, found, reference, how, gate)
            if p is not None:
                out.append(p)
    return out


def fill_holes(mesh: PolyMesh, target: np.ndarray, gate: GateConfig, reference=None,
               projection: str = "closest") -> Patch | None:
    """The target unchanged plus fills of the open loops (holes) that run along it: every loop
    of open edges with at least one edge on a target face.  With a `reference` (a
    ReferenceQueries), each loop's fill is refined to the rim's edge length and its new
    vertices moved onto the reference (`projection` closest / normal; none keeps the plain
    fill), and a loop whose fill lies off the reference (more than the gate's
    max_off_reference of it farther than its reference_gap) is left open: that is an opening
    the reference has too (a barrel's mouth), not a hole.  None when no loop is left to fill."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    return _fill(mesh, target, target_loops(mesh, target, reference, gate), reference, projection, gate)


def _fill(mesh: PolyMesh, target: np.ndarray, keep: list[HoleLoop], reference, projection: str,
          gate: GateConfig, with_target: bool = True, name: str = "liepa") -> Patch | None:
    """fill_holes on loops already found (`target_loops`); the patch is the target's faces
    and the fills, or (with_target False) the fills alone."""
    fills, news, pinned, n_new, skipped, plain = [], [], [], 0, 0, 0
    n_v = mesh.n_vertices

    def off(Vx, new_v, f) -> bool:
        pts, _ = sample_surface(PolyMesh(np.concatenate([Vx, new_v]), f), 200, np.random.default_rng(0))
        return bool(len(pts)) and (~reference.within(pts, gate.reference_gap)).mean() > gate.max_off_reference

    def turned(Vx, new_v, f) -> np.ndarray:
        """The faces of a fill turned away from the reference (the gate's facing test)."""
        return inverted_faces(PolyMesh(np.concatenate([Vx, new_v]), f), reference, gate.facing_radius)

    done = []
    for t, lp, extra in keep:
        if t is None:                            # an opening (HoleLoop.opening)
            skipped += 1
            continue
        Vx = np.concatenate([mesh.vertices, extra])  # the mesh's vertices, then the loop's rim points
        if reference is None or projection == "none":
            new_v, f = np.zeros((0, 3)), t
            if reference is not None and off(Vx, new_v, f):
                skipped += 1
                continue
        else:
            for factor in REFINE_EDGES:          # the coarsest fill that follows the reference
                new_v, f, away = fit_fill(Vx, t, np.asarray(lp), reference, projection, factor,
                                      lambda nv, ff: turned(Vx, nv, ff), FIT_TOLERANCE)
                if away is None:
                    away = bool(turned(Vx, new_v, f).any())
                if not away and not off(Vx, new_v, f):
                    break
            else:
                skipped += 1
                continue
        done.append(frozenset(lp))
        plain += len(t)
        fills.append(np.where(f >= n_v, f + n_new, f))
        news.append(np.concatenate([extra, new_v]))
        pinned.append(np.r_[np.ones(len(extra), bool), np.zeros(len(new_v), bool)])   # rim points stay
        n_new += len(extra) + len(new_v)
    if not fills:
        return None
    fill = np.concatenate(fills)
    new_v = np.concatenate(news)
    # against a dense reference a fill refined onto it takes its density: decimated toward the
    # face budget of what it replaces (the loops' own faces counted by their outline), each
    # collapse kept as near the reference as the mesh's own faces there are
    allv = np.concatenate([mesh.vertices, new_v])
    room = fill_room(mesh, target, patch_area(allv, fill), with_target, gate, plain)
    decimated = reference is not None and len(fill) > room
    if decimated:
        fixed = np.r_[np.ones(n_v, bool), np.concatenate(pinned)]
        fill = decimate_on(reference, allv, fill, fixed, room,
                           decimation_tolerance(reference, mesh, target, gate.reference_gap))
        used = np.unique(fill[fill >= n_v])
        remap = np.arange(len(allv))
        remap[used] = n_v + np.arange(len(used))
        fill, new_v = remap[fill], allv[used]
    k = max(mesh.faces.shape[1], 3)
    base = np.pad(mesh.faces[target if with_target else target[:0]], ((0, 0), (0, k - mesh.faces.shape[1])),
                  constant_values=-1)
    fill = np.pad(fill, ((0, 0), (0, k - 3)), constant_values=-1)
    return Patch(new_v, np.concatenate([base, fill]), name,
                 {"filled_loops": len(fills), "left_open": skipped, "fill_faces": int(len(fill)), "loops": done,
                  "new_vertices": int(len(new_v)), "projection": projection if reference is not None else "none",
                  "decimated": bool(decimated)})


def refill_candidates(mesh: PolyMesh, target: np.ndarray, reference, gate: GateConfig) -> list[Patch]:
    """The region rebuilt (ours, the pipeline's classical stand-in where MeshFIM's patches
    fail): the target removed, the loop it leaves filled (Liepa), refined and moved onto the
    reference as for a hole (`fill_candidates`, the same three projections).  For a region
    with nothing to fill and nothing to flip back: a crumpled earlier fill, a patch of faces
    the facing test cannot judge.  Only an interior region: a target that reaches the
    mesh's open edges leaves no closed loop of its own, and gets no candidate."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    _, fo = open_half_edges(mesh)
    if np.isin(fo, target).any():
        return []
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    tris, loops = fill_new_openings(mesh, PolyMesh(mesh.vertices, mesh.faces[keep]), reference, gate.facing_radius)
    if not tris:
        return []
    found = [HoleLoop(t, lp, np.zeros((0, 3))) for t, lp in zip(tris, loops)]
    out = []
    for how in PROJECTIONS:
        p = _fill(mesh, target, found, reference, how, gate, with_target=False, name="refill")
        if p is not None and p.info["left_open"] == 0:
            out.append(p)
    return out


def fill_region(mesh: PolyMesh, target: np.ndarray) -> Patch | None:
    """Remove the target and fill the loops it leaves (edges it shared with the rest)."""
    target = np.unique(np.asarray(target, dtype=np.int64))
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    rest = PolyMesh(mesh.vertices, mesh.faces[keep])
    tris, _ = fill_new_openings(mesh, rest)      # the exposed rim
    if not tris:
        return None
    fill = np.concatenate(tris)
    return Patch(np.zeros((0, 3)), fill, "liepa-region", {"fill_faces": int(len(fill))})
