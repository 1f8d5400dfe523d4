"""Alg. 4, iterative repair of one mesh.

Each round detects (Alg. 1), stops when no broken point is found or at most tau_fp (a likely
false positive), extracts regions (Alg. 2), and for each region tries the repairers in order
(MeshFIM with K candidates, then the same with their cracks sealed; flip-back; the
reference's own surface grafted over the holes along the region; the Liepa fill of those
holes; the region rebuilt by the same fill, then by a graft; a loose fragment over surface
the mesh already has dropped) until one patch passes the gate (Alg. 3).  All accepted patches of a round are merged at
once (targets are disjoint), so face ids of a round all refer to the mesh that round started
from.  A region nothing repairs stays as it was, and a round after which the detector finds
more broken points than before it is undone (ours: every patch passed the gate, but the mesh
is worse by the paper's own criterion).  After the last round one more detection
says whether the mesh is repaired.

Input coordinates are kept: work happens in one unit-sphere frame fixed from the input, and
only new vertices are mapped back; every untouched vertex and face is bit-identical.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np

from configs import DetectConfig, GateConfig, RegionConfig, RoundsConfig
from detection.detect import detect, seed_reference_cache
from detection.regions import extract_regions, seen_inverted
from polymesh import PolyMesh
from polymesh.graph import nonmanifold_edges, open_half_edges
from polymesh.transform import Similarity, used_vertices
from repair import gate as gate_mod
from repair.drop import drop_candidates
from repair.flip import flip_candidates
from repair.fill import fill_candidates, refill_candidates
from repair.graft import graft_candidates
from repair.infill import hole_target
from repair.reference import ReferenceQueries
from repair.seal import seal


@dataclass
class RepairResult:
    mesh: PolyMesh                       # input coordinates
    status: str                          # "clean", "repaired", "broken"
    fixed_round: int | None              # round after which no defect was detected
    rounds: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    faces_changed: int = 0               # input faces removed or replaced
    faces_added: int = 0
    origin: np.ndarray | None = None     # per output face: its input face, -1 where new


def _round_seed(seed: int, r: int, g: int) -> int:
    return (seed * 1_000_003 + r * 1009 + g) % (2 ** 31)


@dataclass
class _Undo:
    """The mesh as it was before a round's merge (input coordinates, each face's input index),
    its broken points then, and the round's accepted (target, welded patch) pairs: what the
    next round goes back to if the merge left more broken points."""
    mesh: PolyMesh
    origin: np.ndarray
    broken_points: int
    accepted: list


def repair_mesh(mesh: PolyMesh, reference: PolyMesh, det_cfg: DetectConfig = DetectConfig(),
                reg_cfg: RegionConfig = RegionConfig(), gate_cfg: GateConfig = GateConfig(),
                cfg: RoundsConfig = RoundsConfig(), meshfim=None) -> RepairResult:
    """`meshfim`: a MeshFIMRepairer (or None: the MeshFIM repairer is skipped)."""
    t_all = time.perf_counter()
    secs = {"detect": 0.0, "generate": 0.0, "gate": 0.0}
    frame = Similarity.unit_sphere(np.concatenate([used_vertices(reference), used_vertices(mesh)]))
    ref_u = frame.apply_mesh(reference)
    ref_queries = ReferenceQueries(ref_u)
    reference_cache: dict = {}      # detection's copy of the reference, built once per frame:
    seed_reference_cache(reference_cache, frame, ref_u)   # ... the rounds' own, in the first round's frame

    def detect_points(m: PolyMesh):
        t = time.perf_counter()
        det = detect(m, reference, det_cfg, reference_cache)
        secs["detect"] += time.perf_counter() - t
        return det, int(sum(c.size for c in det.clusters))

    cur = mesh                      # input coordinates
    n_input = mesh.n_faces
    origin = np.arange(mesh.n_faces)   # input face index of each current face, -1 if new
    rounds = []
    status, fixed = "broken", None
    undo: _Undo | None = None
    banned = set()                  # patches that made the mesh worse (undone): never again
    suspects = set()                # faces (corner sets) an undone flip-back reversed: never the detector's extras again
    last_prints = set()
    for r in range(1, cfg.T + 2):
        t = time.perf_counter()
        det, n_points = detect_points(cur)
        rec = {"round": r, "broken_points": n_points, "clusters": len(det.clusters),
               "inside_out_clusters": sum(c.source == "facing" for c in det.clusters), "regions": [],
               "detect_s": round(time.perf_counter() - t, 3)}
        rounds.append(rec)
        if undo is not None and n_points > undo.broken_points:
            # never leave a mesh worse than it was (ours): the last round's patches passed the
            # gate but the detector finds more broken points after them; undo that round
            cur, origin = undo.mesh, undo.origin
            for e in rounds[-2]["regions"]:
                if e["fixed_by"]:
                    e["undone"], e["fixed_by"] = e["fixed_by"], None
            rec["verdict"] = (f"worse after round {r - 1} ({n_points} > {undo.broken_points} broken points): "
                              f"its patches undone")
            status = "broken"
            bad = _worse_alone(undo, frame, lambda m: detect_points(m)[1])
            banned |= bad or last_prints
            suspects |= _reversed_by_flips(undo, bad or last_prints)
            rec["barred"] = len(bad or last_prints)
            undo = None
            continue
        if n_points == 0 or n_points <= cfg.tau_fp:
            status, fixed = ("clean", 0) if r == 1 else ("repaired", r - 1)
            rec["verdict"] = "no defect" if n_points == 0 else f"{n_points} points <= tau_fp"
            break
        if r == cfg.T + 1:
            rec["verdict"] = "still broken"
            break
        cur_u = frame.apply_mesh(cur)
        groups = extract_regions(cur_u, det.clusters, reg_cfg)
        seen = seen_inverted(cur_u, det.clusters, det_cfg.tau_bp)
        if suspects:
            seen = np.array([f for f in seen if _corners(cur.faces[f]) not in suspects], dtype=np.int64)
        holed = hole_faces(cur_u, ref_queries, gate_cfg.reference_gap) if cfg.holes_first else None
        accepted = []
        for gi, grp in enumerate(groups):
            rec["regions"].append(_repair_region(grp, _round_seed(cfg.seed, r, gi), cur_u, frame, ref_u, ref_queries,
                                                 holed, seen, accepted, banned, gate_cfg, cfg, meshfim, secs))
        if cfg.defer_rebuilds:
            accepted = _defer_rebuilds(accepted, rec["regions"])
        rec["accepted"] = len(accepted)
        if not accepted:
            rec["verdict"] = "no patch passed the gate"
            status = "broken"
            # nothing changed: the next detection would find the same; stop here
            break
        undo = _Undo(cur, origin, n_points, accepted)
        last_prints = {_fingerprint(t, w) for t, w in accepted}
        cur, origin = _merge(cur, origin, cur_u, frame, accepted)
    kept_input = int((origin >= 0).sum())
    secs["total"] = time.perf_counter() - t_all
    return RepairResult(cur, status, fixed, rounds, {k: round(v, 3) for k, v in secs.items()},
                        faces_changed=n_input - kept_input, faces_added=int((origin < 0).sum()), origin=origin)


def _corners(row: np.ndarray) -> tuple:
    """A face's identity across rounds and windings: its sorted vertex ids (vertex ids never
    change in a repair; a merged patch's faces get new face ids)."""
    return tuple(sorted(int(v) for v in row if v >= 0))


def _reversed_by_flips(undo: _Undo, prints: set) -> set:
    """The faces (`_corners`) that the undone flip-backs among `prints` reversed.  A flip-back
    adds the faces the detector saw from behind (`seen_inverted`) that the facing test cannot
    judge; where one made the mesh worse, the detector's view of those faces was wrong (a face
    seen through a flipped neighbour), and later flip-backs no longer add them: their own
    candidates (the faces the facing test finds inverted, those wound against their
    neighbours) then get their turn without them."""
    out = set()
    for t, w in undo.accepted:
        if w.repairer != "flip" or _fingerprint(t, w) not in prints:
            continue
        t = np.unique(np.asarray(t, dtype=np.int64))
        rows = undo.mesh.faces[t]
        k = min(rows.shape[1], w.faces.shape[1])
        changed = (w.faces[:len(t), :k] != rows[:, :k]).any(1)
        out |= {_corners(row) for row in rows[changed]}
    return out


def _worse_alone(undo: _Undo, frame: Similarity, broken_points) -> set:
    """After a round that left the mesh worse (ours): the next round starts again from the
    mesh as it was, with the patches that made it worse barred, so the repairers' next
    candidates get their turn.  Where the round merged several, each is tried alone on the
    mesh as it was, and only those that alone leave more broken points are returned (a good
    flip-back is not lost with a bad fill of the same round); an empty set: bar them all."""
    bad = set()
    if len(undo.accepted) > 1:
        before_u = frame.apply_mesh(undo.mesh)
        for t, w in undo.accepted:
            alone = _merge(undo.mesh, undo.origin, before_u, frame, [(t, w)])[0]
            if broken_points(alone) > undo.broken_points:
                bad.add(_fingerprint(t, w))
    return bad


def _repair_region(grp, seed: int, cur_u: PolyMesh, frame: Similarity, ref_u: PolyMesh, ref_queries, holed, seen,
                   accepted: list, banned: set, gate_cfg: GateConfig, cfg: RoundsConfig, meshfim, secs: dict) -> dict:
    """One region of a round: its repairers in order, each one's candidates through the gate,
    until one passes (appended to `accepted`).  Returns the region's record."""
    target, context = np.asarray(grp.target), np.asarray(grp.context)
    entry = {"target_faces": int(len(target)), "center": frame.invert(
        cur_u.face_centroids()[target].mean(0)).tolist(), "tried": [], "fixed_by": None}
    closed = {lp for _, w in accepted for lp in w.info.get("loops", ())}   # holes closed this round
    region, region_ctx = target, context
    for name in _order(cfg.repairers, holed is not None and holed[region].any()):
        if name in ("liepa", "refill") and not cfg.liepa:
            continue
        target, context = region, region_ctx
        if name == "meshfim" and holed is not None:     # at a hole, a target the size the model learned
            target, context = hole_target(cur_u, region, region_ctx, holed, cfg.fim_hole_rings)
            if len(target) < len(region):
                entry["meshfim_target_faces"] = int(len(target))
        t = time.perf_counter()
        patches = propose(name, cur_u, target, context, ref_u, ref_queries, gate_cfg, cfg, meshfim, seed, seen,
                          closed)
        made = time.perf_counter() - t
        secs["generate"] += made
        if patches is None:
            entry["tried"].append({"repairer": name, "result": "not applicable", "seconds": round(made, 3)})
            continue
        t = time.perf_counter()
        verdicts = []
        for p in patches:
            res, welded = gate_mod.check(cur_u, target, context, p, ref_queries, gate_cfg, seed=seed)
            if res.ok and _fingerprint(target, welded) in banned:
                res.ok, res.reason = False, "made the mesh worse in an earlier round (undone)"
            others = _rivals(accepted, welded, cfg.defer_rebuilds)
            if res.ok and others and _clashes(cur_u, others, target, welded):
                res.ok, res.reason = False, "closes a hole another patch of this round closes"
            verdicts.append(res)
            if res.ok:
                accepted.append((target, welded))
                break
        gated = time.perf_counter() - t
        secs["gate"] += gated
        best = next((v for v in verdicts if v.ok), verdicts[0] if verdicts else None)
        entry["tried"].append({"repairer": name, "candidates": len(patches), "seconds": round(made, 3),
                               "gate_seconds": round(gated, 3),
                               "result": "accepted" if best is not None and best.ok else
                               (best.reason if best is not None else "no candidate"),
                               "gate": best.to_json() if best is not None else None,
                               "reasons": [v.reason for v in verdicts if not v.ok]})
        if best is not None and best.ok:
            entry["fixed_by"] = name
            entry["faces_out"] = int(len(accepted[-1][1].faces))
            entry["faces_added"] = entry["faces_out"] - int(len(target))
            entry["face_budget"] = best.face_budget
            break
    return entry


FIXES = ("flip", "graft", "liepa")          # repairers that undo a defect where it is ...
REBUILDS = ("refill", "regraft", "drop")    # ... and those that rebuild a region that only looks broken


def _defer_rebuilds(accepted: list, regions: list) -> list:
    """The round's accepted patches less the region rebuilds (refill, drop) where a fix
    (flip-back, hole fill) is among them (ours): a rebuilt region may only have looked broken
    because of a defect the round fixes (faces seen from behind through it), so it waits for
    the next round's detection.  Their region records say `deferred` instead of `fixed_by`."""
    if not any(w.repairer in FIXES for _, w in accepted):
        return accepted
    for e in regions:
        if e["fixed_by"] in REBUILDS:
            e["deferred"], e["fixed_by"] = e["fixed_by"], None
    return [(t, w) for t, w in accepted if w.repairer not in REBUILDS]


def hole_faces(mesh_u: PolyMesh, ref_queries, gap: float) -> np.ndarray:
    """Per face: does it border a hole (an open edge the reference does not share)?"""
    he, fo = open_half_edges(mesh_u)
    out = np.zeros(mesh_u.n_faces, bool)
    if len(he):
        out[fo[~ref_queries.rim_half_edges(mesh_u, gap)]] = True
    return out


HOLE_FILLS = ("graft", "liepa")   # repairers that close a hole


def _order(repairers: tuple, hole: bool) -> tuple:
    """The repairers in their configured order; at a hole, the hole fills (graft, liepa) move
    just before the flip-back, in their own order: a flip cannot close a hole, and one
    accepted there spends a round."""
    names = list(repairers)
    if not hole or "flip" not in names:
        return tuple(names)
    late = [n for n in names if n in HOLE_FILLS and names.index(n) > names.index("flip")]
    for n in late:
        names.remove(n)
    at = names.index("flip")
    return tuple(names[:at] + late + names[at:])


def _merge(cur: PolyMesh, origin: np.ndarray, cur_u: PolyMesh, frame, accepted) -> tuple[PolyMesh, np.ndarray]:
    """The accepted patches merged (unit-sphere frame) and brought back to input coordinates:
    old vertices exactly, new ones mapped; with each face's input index (-1 if new)."""
    merged_u = gate_mod.apply(cur_u, accepted)
    new_v = frame.invert(merged_u.vertices[cur.n_vertices:])
    keep = np.ones(cur.n_faces, bool)
    for target, _ in accepted:
        keep[target] = False
    origin = np.concatenate([origin[keep], np.full(merged_u.n_faces - int(keep.sum()), -1)])
    return PolyMesh(np.concatenate([cur.vertices, new_v]), merged_u.faces), origin


def _fingerprint(target, welded) -> str:
    """A patch's identity on the mesh it was made for: its target and its welded geometry."""
    h = hashlib.sha1(np.asarray(target, np.int64).tobytes())
    h.update(np.ascontiguousarray(welded.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(welded.faces, np.int64).tobytes())
    return h.hexdigest()


def _rivals(accepted: list, welded, defer: bool) -> list:
    """The round's accepted patches a new one must not clash with: all of them; or, where
    rebuilds wait for the next round once a fix is accepted (`defer`, _defer_rebuilds) and
    the new patch is a fix, the fixes only (a region rebuilt first must not bar the fill of
    the hole beside it: the rebuild would be deferred anyway)."""
    if defer and welded.repairer in FIXES:
        return [(t, w) for t, w in accepted if w.repairer not in REBUILDS]
    return accepted


def _clashes(mesh_u, accepted, target, welded) -> bool:
    """Each patch is gated against the round's mesh alone; two of them can close the same
    hole (its rim runs along both targets), which merged would make its edges non-manifold."""
    both = gate_mod.apply(mesh_u, accepted + [(target, welded)])
    key = lambda e: set(map(tuple, e.tolist()))
    return bool(key(nonmanifold_edges(both)) - key(nonmanifold_edges(mesh_u)))


def propose(name, mesh_u, target, context, ref_u, ref_queries, gate_cfg, cfg, meshfim, seed, seen=None,
             closed=None):
    """Candidate patches of one repairer, best first; None when it does not apply.  `seen`:
    faces the detector saw turned away (flip-back tries reversing them too, first);
    `closed`: holes the round's accepted patches already close (Liepa leaves them be)."""
    if name == "meshfim":
        if meshfim is None:
            return None
        cands = [c.patch for c in meshfim.candidates(mesh_u, target, ref_u, k=cfg.K, seed=seed, gate_cfg=gate_cfg)]
        if cfg.seal:       # the gate tries every plain patch first
            cands += [p for p in (seal(mesh_u, target, c) for c in cands) if p is not None]
        return cands or None
    if name == "flip":
        return flip_candidates(mesh_u, target, ref_queries, gate_cfg.facing_radius, seen) or None
    if name == "liepa":
        return fill_candidates(mesh_u, target, ref_queries, gate_cfg, closed) or None
    if name == "refill":
        return refill_candidates(mesh_u, target, ref_queries, gate_cfg) or None
    if name in ("graft", "regraft"):
        return graft_candidates(mesh_u, target, ref_queries, gate_cfg, rebuild=name == "regraft",
                                closed=closed) or None
    if name == "drop":
        return drop_candidates(mesh_u, target) or None
    raise KeyError(f"unknown repairer {name!r} (flip, graft, liepa, regraft, refill, meshfim, drop)")
