"""Training samples from real meshes (Sec. 3.2-3.3, the percolation appendix).

A sample: a target region grown on the face graph (BFS, or percolation with p ~ U(0.55, 0.85)
for 30% of them), its context (w = 3 BFS rings), the reference cloud P_gt sampled from the
mesh's surface and P_lp from the mesh with the target removed, shared query positions q,
context augmentation U(-delta, delta) on every context vertex (boundary ones included).

`StepDataset` makes batch s a pure function of (seed, s): training resumes exactly, workers
need no shared state, and no corpus is held in memory (meshes are read as needed).
"""
from __future__ import annotations

import csv
import hashlib
from functools import lru_cache
from pathlib import Path

import numpy as np

from configs import DataConfig, TokenizerConfig
from polymesh import PolyMesh
from polymesh.graph import bfs_rings, face_adjacency, region_boundary_vertices, region_rim
from polymesh.io import load
from polymesh.sampling import sample_surface
from polymesh.transform import Similarity

from .tokenizer import SLOTS, VERTS, Example, Frame, encode, pointer_targets, special_tokens

MESH_EXT = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


# --- the corpus -----------------------------------------------------------------------------
def mesh_paths(data, split: str | None = None) -> list[Path]:
    """Every mesh under a folder (recursively), or the rows of a manifest CSV (columns
    `out_file` or `path`, and `split`) whose split is `split` (all rows when None)."""
    data = Path(data)
    if data.is_dir():
        if split is not None and (data / "manifest.csv").exists():
            return mesh_paths(data / "manifest.csv", split)
        return sorted(p for p in data.rglob("*") if p.suffix.lower() in MESH_EXT)
    rows = list(csv.DictReader(data.open()))
    base = data.parent / "meshes" if (data.parent / "meshes").is_dir() else data.parent
    out = []
    for r in rows:
        if split is not None and r.get("split") != split:
            continue
        if r.get("status", "ok") not in ("ok", ""):
            continue
        rel = r.get("out_file") or r.get("path")
        if rel:
            out.append(base / rel)
    return out


@lru_cache(maxsize=32)
def load_unit(path: str) -> PolyMesh:
    """A mesh in its unit-sphere frame (adjacency cached on it)."""
    mesh = load(path).validate()
    return Similarity.unit_sphere(mesh.vertices).apply_mesh(mesh)


# --- target regions -------------------------------------------------------------------------
def bfs_region(mesh: PolyMesh, seed: int, n: int) -> np.ndarray:
    """The first n faces of a BFS from `seed` (the last ring cut in BFS order)."""
    rings = bfs_rings(mesh, [seed], rings=n)
    return np.concatenate(rings)[:n]


def percolation_region(mesh: PolyMesh, seed: int, n: int, p: float, rng) -> np.ndarray:
    """The appendix's stochastic growth: each frontier face joins with probability p; a round
    that accepts none falls back to the whole frontier, so the region stays connected."""
    adj = face_adjacency(mesh)
    inside = np.zeros(mesh.n_faces, bool)
    inside[seed] = True
    order = [seed]
    while len(order) < n:
        members = np.asarray(order)
        front = np.unique(adj[members].indices)
        front = front[~inside[front]]
        if len(front) == 0:
            break
        take = front[rng.random(len(front)) < p]
        if len(take) == 0:
            take = front
        take = rng.permutation(take)[: n - len(order)]
        inside[take] = True
        order.extend(take.tolist())
    return np.asarray(order)


def sample_target(mesh: PolyMesh, rng, cfg: DataConfig, n_faces: int | None = None) -> np.ndarray:
    n = n_faces or int(rng.integers(cfg.min_faces, cfg.max_faces + 1))
    seed = int(rng.integers(mesh.n_faces))
    if rng.random() < cfg.percolation:
        return percolation_region(mesh, seed, n, rng.uniform(cfg.p_min, cfg.p_max), rng)
    return bfs_region(mesh, seed, n)


def context_of(mesh: PolyMesh, target: np.ndarray, w: int, limit: int) -> np.ndarray:
    """The faces within w BFS rings of the target (the target excluded), nearest rings first,
    cut at `limit` faces."""
    rings = bfs_rings(mesh, target, rings=w)[1:]
    return np.concatenate(rings)[:limit] if rings else np.zeros(0, np.int64)


# --- point clouds ---------------------------------------------------------------------------
def crop_cloud(mesh: PolyMesh, faces: np.ndarray, frame: Frame, n: int, rng, box: float = 1.25) -> np.ndarray:
    """n points (frame units) on `faces` of the mesh, inside the frame's cube scaled by `box`.
    Faces are prefiltered by their bounding boxes; points outside are resampled away."""
    if len(faces) == 0:
        return np.zeros((n, 3), np.float32)
    pos = frame.to_unit(mesh.corner_positions()[faces])        # (F, k, 3), NaN padding
    lo, hi = np.nanmin(pos, 1), np.nanmax(pos, 1)
    near = faces[(lo <= box).all(1) & (hi >= -box).all(1)]
    if len(near) == 0:
        return np.zeros((n, 3), np.float32)
    pts, _ = sample_surface(mesh, 2 * n, rng, faces=near)
    u = frame.to_unit(pts)
    u = u[(np.abs(u) <= box).all(1)]
    if len(u) == 0:
        return np.zeros((n, 3), np.float32)
    return u[rng.integers(len(u), size=n)].astype(np.float32) if len(u) < n else u[:n].astype(np.float32)


def farthest_points(p: np.ndarray, m: int, rng) -> np.ndarray:
    """m query positions by farthest-point sampling (random start)."""
    idx = np.empty(m, np.int64)
    idx[0] = rng.integers(len(p))
    d = np.full(len(p), np.inf)
    for i in range(1, m):
        d = np.minimum(d, ((p - p[idx[i - 1]]) ** 2).sum(1))
        idx[i] = int(np.argmax(d))
    return p[idx]


# --- one example ----------------------------------------------------------------------------
def build_example(mesh: PolyMesh, target: np.ndarray, context: np.ndarray, tcfg: TokenizerConfig,
                  dcfg: DataConfig, n_queries: int, rng, augment: bool, reference: PolyMesh | None = None,
                  with_target: bool = True) -> tuple[Example, dict]:
    """Tokens and clouds of one region of a unit-sphere-frame mesh.  P_gt is sampled from
    `reference` (the mesh itself in training), P_lp from the mesh without the target."""
    V = mesh.vertices
    used = np.unique(mesh.faces[np.concatenate([target, context])].ravel())
    used = used[used >= 0]
    frame = Frame.region(V[used], tcfg) if tcfg.frame == "region" else Frame.unit(tcfg)
    if augment and dcfg.delta > 0:
        cv = np.unique(mesh.faces[context].ravel())
        cv = cv[cv >= 0]
        V = V.copy()
        V[cv] += rng.uniform(-dcfg.delta, dcfg.delta, size=(len(cv), 3))
    bdry = region_boundary_vertices(mesh, target)
    ex = encode(V, mesh.faces[context], mesh.faces[target] if with_target else None, bdry, frame,
                rim=region_rim(mesh, target), order=tcfg.order)
    ref = reference if reference is not None else mesh
    keep = np.ones(mesh.n_faces, bool)
    keep[target] = False
    pc_gt = crop_cloud(ref, np.arange(ref.n_faces), frame, dcfg.n_points, rng)
    pc_lp = crop_cloud(mesh, np.flatnonzero(keep), frame, dcfg.n_points, rng)
    q = farthest_points(pc_gt, n_queries, rng)
    q_lp = farthest_points(pc_lp, n_queries, rng)
    return ex, dict(pc_gt=pc_gt, pc_lp=pc_lp, q=q.astype(np.float32), q_lp=q_lp.astype(np.float32))


def random_example(mesh: PolyMesh, rng, tcfg, dcfg, n_queries, max_tgt_faces):
    """A training example from a random region of `mesh`, or None when it does not fit."""
    for _ in range(4):
        target = sample_target(mesh, rng, dcfg)
        if len(target) < dcfg.min_faces or len(target) >= mesh.n_faces:
            continue
        context = context_of(mesh, target, dcfg.w, dcfg.max_ctx_faces)
        if len(context) == 0:
            continue
        ex, clouds = build_example(mesh, target, context, tcfg, dcfg, n_queries, rng, augment=True)
        if 0 < len(ex.tgt) <= max_tgt_faces and 0 < len(ex.ctx) <= dcfg.max_ctx_faces:
            return ex, clouds
    return None


# --- batches --------------------------------------------------------------------------------
def collate(items: list[tuple[Example, dict]], levels: int, with_labels: bool = True,
            pointer: bool = True) -> dict:
    """Pad examples into one batch of numpy arrays (see MeshFIM.forward for the keys).

    Labels: the token (or n_vocab + candidate index where the vertex is a copy) at every target
    position and at the [eos] slot; -100 elsewhere and at the two slots after a copy, which
    the copy determines.  In front order (`Example.order`) the grammar decides each face's
    first two corners (the front's lowest edge), the PAD after a border block's [eos] and the
    last [eos] (the front is empty): no label.
    `front` (B, R, 6) / `front_valid` (B, R): the rim in tokens (the front's start)."""
    pad, eos = special_tokens(levels)
    n_vocab = levels + 2
    B = len(items)
    Fc = max(len(e.ctx) for e, _ in items)
    Ft1 = max(len(e.tgt) for e, _ in items) + 1
    Nc = max(max(len(e.cand) for e, _ in items), 1)
    ptrs = [pointer_targets(e, levels) for e, _ in items]
    if not pointer:  # every vertex spelled out in tokens; no candidates
        ptrs = [np.where(p == -2, -2, -1) for p in ptrs]
    Nt = max(int((p == -1).sum()) for p in ptrs)
    R = max(max(len(e.front) for e, _ in items), 1)
    out = dict(
        ctx=np.full((B, Fc, SLOTS), pad, np.int64), ctx_bdry=np.zeros((B, Fc, SLOTS), bool),
        ctx_valid=np.zeros((B, Fc), bool),
        tgt=np.full((B, Ft1, SLOTS), pad, np.int64), copied=np.zeros((B, Ft1, SLOTS), bool),
        n_tgt=np.zeros(B, np.int64),
        cand=np.zeros((B, Nc, 3), np.int64), cand_bdry=np.zeros((B, Nc), bool),
        cand_valid=np.zeros((B, Nc), bool), inc=np.zeros((B, Nc, Fc), np.float32),
        new_tok=np.zeros((B, Nt, 3), np.int64), new_face=np.zeros((B, Nt), np.int64),
        front=np.zeros((B, R, 6), np.int64), front_valid=np.zeros((B, R), bool),
        new_valid=np.zeros((B, Nt), bool),
        labels=np.full((B, Ft1, SLOTS), -100, np.int64),
    )
    for k in ("pc_gt", "pc_lp", "q", "q_lp"):
        out[k] = np.stack([c[k] for _, c in items]).astype(np.float32)
    for i, ((e, _), ptr) in enumerate(zip(items, ptrs)):
        fc, ft = len(e.ctx), len(e.tgt)
        out["ctx"][i, :fc], out["ctx_bdry"][i, :fc], out["ctx_valid"][i, :fc] = e.ctx, e.ctx_bdry, True
        out["tgt"][i, :ft] = e.tgt
        out["tgt"][i, ft, 0] = eos
        out["n_tgt"][i] = ft
        nc = len(e.cand)
        out["cand"][i, :nc], out["cand_bdry"][i, :nc], out["cand_valid"][i, :nc] = e.cand, e.cand_bdry, True
        out["front"][i, :len(e.front)], out["front_valid"][i, :len(e.front)] = e.front, True
        if nc:
            out["inc"][i, e.ctx_inc[0], e.ctx_inc[1]] = 1.0
        # new target vertices, in order of first appearance
        trip = e.tgt.reshape(-1, VERTS, 3)
        jj, ss = np.nonzero(ptr == -1)
        nt = len(jj)
        out["new_tok"][i, :nt], out["new_face"][i, :nt], out["new_valid"][i, :nt] = trip[jj, ss], jj, True
        lab = out["labels"][i]
        lab[:ft] = e.tgt
        lab[ft, 0] = eos
        copy = ptr >= 0
        cls = np.where(ptr < nc, ptr, Nc + ptr - nc)            # batch candidate index
        for s in range(VERTS):
            cj = np.flatnonzero(copy[:, s])
            lab[cj, 3 * s] = n_vocab + cls[cj, s]
            lab[cj, 3 * s + 1] = -100
            lab[cj, 3 * s + 2] = -100
            out["copied"][i, cj, 3 * s:3 * s + 3] = True
        if e.order == "front":
            lab[:ft, :6] = -100
            lab[:ft, 7:][e.tgt[:, 6] == eos] = -100      # a border block: PAD after its [eos]
            lab[ft, 0] = -100
    rs = out["inc"].sum(2, keepdims=True)
    out["inc"] = out["inc"] / np.maximum(rs, 1)
    out["labels"] = out["labels"].reshape(B, Ft1 * SLOTS)
    if not with_labels:
        del out["labels"]
    return out


def _rng(seed: int, *keys) -> np.random.Generator:
    h = hashlib.blake2b(repr((seed,) + keys).encode(), digest_size=8).digest()
    return np.random.default_rng(int.from_bytes(h, "little"))


class StepDataset:
    """Map-style: item s is the whole batch of training step s (a pure function of the seed
    and s).  Meshes that fail to load or give no example are skipped deterministically."""

    def __init__(self, paths: list[Path], tcfg: TokenizerConfig, dcfg: DataConfig, batch: int,
                 n_queries: int, max_tgt_faces: int, seed: int = 0, length: int = 10 ** 9,
                 pointer: bool = True):
        self.paths = [str(p) for p in paths]
        if not self.paths:
            raise ValueError("no training meshes found")
        self.tcfg, self.dcfg, self.batch = tcfg, dcfg, batch
        self.n_queries, self.max_tgt_faces = n_queries, max_tgt_faces
        self.seed, self.length, self.pointer = seed, length, pointer

    def __len__(self):
        return self.length

    def __getitem__(self, step: int) -> dict:
        rng = _rng(self.seed, step)
        items = []
        tries = 0
        while len(items) < self.batch and tries < 20 * self.batch:
            path = self.paths[int(rng.integers(len(self.paths)))]
            tries += 1
            try:
                mesh = load_unit(path)
            except Exception:
                continue
            for _ in range(self.dcfg.samples_per_mesh):
                if len(items) == self.batch:
                    break
                ex = random_example(mesh, rng, self.tcfg, self.dcfg, self.n_queries, self.max_tgt_faces)
                if ex is not None:
                    items.append(ex)
        if not items:
            raise RuntimeError("no usable training example in 20 x batch meshes")
        return collate(items, self.tcfg.levels, pointer=self.pointer)
