"""Alg. 3 (quality gate and merge) and Alg. 4 (iterative repair): the paper's defaults and ours."""
from __future__ import annotations

from dataclasses import dataclass

from ._base import Overridable

# The facing test (polymesh/facing.py, ours): a ray from this far outside a point of a face.
# One number for the gate's test and the detector's inside-out clusters (configs/detection.py),
# so that a patch the gate passes is not one the detector flags.
FACING_RADIUS = 0.01


@dataclass(frozen=True)
class GateConfig(Overridable):
    eps_ovf: float = 1 / 256      # overflow distance, unit-sphere frame (paper)
    theta_ovf: float = 0.01       # reject when more than this share of the patch overflows (paper)
    tau_weld: float = 1e-6        # weld tolerance (paper)
    n_points: int = 2000          # points sampled on a patch for the overflow ratio (ours)
    # ours: while a verdict is within `recheck_sigmas` standard errors of the threshold, it
    # is measured on twice as many more points (pooled), up to this many in all, so that it
    # does not hang on the sample (the paper's metric uses 20,000 points on a patch)
    n_points_recheck: int = 20000
    recheck_sigmas: float = 3.0
    # ours: overflow counted beyond the region's own no-edit overflow (the target faces as they
    # are), so geometry that already touches K (two-sided walls, unwelded seams) is not held
    # against a patch; False = the paper's absolute test
    relative_overflow: bool = True
    # ours: a patch point where the reference itself has two surfaces within 2 eps_ovf along
    # the point's normal is not counted as overflow (stacked leaf cards, parts that touch)
    layered_overflow: bool = True
    # stricter than the paper (ours): an unattended batch must never make a mesh worse
    require_boundary: bool = True     # every exposed boundary vertex is used by the patch
    forbid_new_open: bool = True      # no open edge that the mesh did not have, except along
                                      # the reference's own open edges (within reference_gap)
    seam_open: bool = True            # ... or along an open edge of the mesh outside the target and
                                      # context (within reference_gap / 2): a seam between two parts
    forbid_new_nonmanifold: bool = True
    forbid_new_misoriented: bool = True   # no edge whose two faces' windings disagree that did not
                                          # (a flip-back undoes such edges, a wrong flip makes them)
    forbid_inverted: bool = True      # no patch face facing away from the reference near it (a target
                                      # face the patch keeps as it was is not counted)
    sliver_width: float = 0.0025      # ... except a face narrower than this (twice its area over its
                                      # longest edge): its facing is jitter, under a pixel of the
                                      # detector's views (ours)
    facing_radius: float = FACING_RADIUS   # facing test: ray from this far outside a patch point
    # the face budget (ours): a patch has at most max(face_budget x target faces, target faces
    # + face_budget_extra) faces, so that a repair against a dense reference leaves a low-poly
    # mesh low-poly (0 = no budget)
    face_budget: float = 2.0
    face_budget_extra: int = 8
    # ... and a graft that still has more than this many times the triangles the budget
    # leaves it once its flat parts are collapsed is refused before its decimation (ours;
    # 0 = never): against a curved, noisy reference far denser than the mesh the decimation
    # would have to remove nearly every triangle, each collapse held to the reference, and
    # its cost grows with the reference (docs/benchmarks.md); the fills make the low-poly
    # patch there
    graft_density: float = 8.0
    max_off_reference: float = 0.05   # at most this share of the patch farther than
    reference_gap: float = 0.01       # ... this from the reference (never close an intended opening)


@dataclass(frozen=True)
class RoundsConfig(Overridable):
    T: int = 4                    # max rounds (paper)
    tau_fp: int = 2               # at most this many broken points: a likely false positive (paper)
    # tried in this order (ours).  MeshFIM after the classical repairers, before drop: on the
    # 40-mesh repair bench it was tried first on 107 regions, passed the gate on none and took
    # 785 s of the batch's 1018 (docs/benchmarks.md); behind them it is tried only where they
    # all fail
    repairers: tuple = ("flip", "graft", "liepa", "regraft", "refill", "meshfim", "drop")
    K: int = 8                    # MeshFIM candidates per region, judged by the gate
    fim_hole_rings: int = 1       # MeshFIM's target at a hole: the region's faces along the hole and this many
                                  # rings around them (ours: the tiny model learned 3-32-face targets, a hole's
                                  # 3-ring region has up to hundreds); -1: the whole region (the paper's)
    seal: bool = True             # ... then the same with their cracks closed by Liepa (ours, repair/seal.py)
    liepa: bool = True            # the classical fills (liepa, refill) as a last resort
    defer_rebuilds: bool = True   # in a round where a flip-back or a hole fill is accepted, the
                                  # region rebuilds (refill, regraft, drop) wait for the next round (ours)
    holes_first: bool = True      # a region whose target borders a hole (an open edge the reference
                                  # does not share) tries the hole fills (graft, liepa) before the flip-back (ours)
    seed: int = 0


@dataclass(frozen=True)
class SamplingConfig(Overridable):
    """How MeshFIM candidates are drawn (ours; the paper samples K and lets the gate judge)."""
    temperature: float = 0.8      # candidates after the first (the first is greedy)
    top_p: float = 0.95
    cover_boundary: bool = True   # "done" signal: [eos] only once every exposed boundary vertex is used
    stop_when_closed: bool = True # ... and [eos] forced once the patch closes the hole exactly
    face_retries: int = 2         # a finished face is drawn again up to this often (0: never) ...
    face_on_share: float = 0.75   # ... while less than this share of it lies in or next to a reference cell
    strict_order: bool = True     # each face strictly after the previous one: decoding cannot loop
    on_reference: bool = True     # new vertices only in cells the reference surface crosses, then onto it
    reference_margin: float = 0.25  # ... within the region's box grown by this share of its size
    face_budget: float = 3.0      # at most this many faces per target face ...
    min_face_budget: int = 8      # ... and never fewer than this (capped by the model's max_tgt_faces)
    manifold: bool = True         # no edge used by more than two faces or twice the same way (context included)
    close_in_budget: bool = False  # front order: a new vertex only while the front can still close in the face budget
    borders_on_rim: bool = True   # front order: border blocks only where the target has an open edge along the
                                  # reference's rim (a sheet's own border); else the patch closes every edge it opens
    orient: bool = True           # each candidate's faces wound coherently with the rim (polymesh/orient.py)
    fit_iterations: int = 4       # new vertices then fitted to the reference (repair/fit.py); 0: not
    fit_density: int = 4          # ... lattice points per triangle edge in that fit
    refine_candidates: int = 2    # the best this many candidates then refined on the reference (repair/refine.py:
                                  # edge flips, edge splits), all re-ranked; 0: none
    refine_budget: float = 1.0    # ... a refined patch has at most this many faces per target face


@dataclass(frozen=True)
class BatchConfig(Overridable):
    """How `repair` and `check` run each mesh of a folder (ours): a mesh past a limit, or whose
    worker died, is recorded as an error with its input copied through, and the batch goes on."""
    mesh_seconds: float = 900.0   # a mesh still running after this is `error: timeout` (0: no limit)
    mesh_memory_gb: float = 6.0   # ... one whose work needs more memory than this, `error: memory` (0: no limit)
    hard_grace: float = 60.0      # a worker still busy this long past mesh_seconds is killed (a call that
                                  # never returns to Python cannot see its own timer)
    worker_retries: int = 1       # a mesh whose worker process died is tried again this often on a fresh one,
                                  # then recorded as `error: worker lost`
    start_timeout: float = 300.0  # with meshes queued and no worker alive, wait this long for one to start
                                  # (a cluster that lost its nodes), then record them as `worker lost`

    @property
    def memory_bytes(self) -> int:
        return int(self.mesh_memory_gb * 2 ** 30)
