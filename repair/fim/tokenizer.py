"""Face tokenization and the FIM sequence (Sec. 3.1-3.2).

A face is a block of 12 tokens: 4 vertices x (y, x, z) quantized coordinates, triangles
padded with PAD, n-gons split into quads and triangles.  Each face starts at its lowest
vertex (YXZ order, winding kept) and faces are sorted bottom to top, so the block of face
j+1 never sorts before the block of face j.  The FIM sequence is

    [S_ctx] Tok(context) [E_ctx] Tok(target) [eos]

where the sentinels live at the face level of the hourglass and [eos] is the first token
of the block after the last target face.

With `order="front"` (TokenizerConfig.order) the target is an advancing front from the rim
instead: the front starts as the rim (the region's half-edges shared with the context, as the
patch must traverse them); each face starts with the front's lowest edge (`edge_rank`), so its
first two corners are known before it is drawn; the face's edges that are on the front leave
it and its other edges join it reversed; the front is empty exactly after the last face.  A
front edge no face takes (the mesh's own border) is a border block: the edge's two corners,
then [eos] where the third corner would be; the edge leaves the front.

Weld in token space: a generated vertex whose three tokens equal a context vertex's tokens
IS that context vertex (its exact input coordinates are kept), so the seam is exact even
when the input is not on the quantization grid.  The pointer targets follow the same rule:
a target vertex equal to an earlier vertex (context, or earlier in the target) is a copy.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from configs import TokenizerConfig
from polymesh import PolyMesh

SLOTS = 12          # tokens per face block
VERTS = 4           # vertices per block


def special_tokens(levels: int) -> tuple[int, int]:
    """(PAD, EOS) token ids: right after the coordinate values 0..levels-1."""
    return levels, levels + 1


@dataclass(frozen=True)
class Frame:
    """unit = (p - center) / half; quantized q = floor((unit + 1) / 2 * levels)."""

    center: np.ndarray
    half: float
    levels: int

    @classmethod
    def region(cls, points: np.ndarray, cfg: TokenizerConfig) -> "Frame":
        lo, hi = points.min(0), points.max(0)
        half = float((hi - lo).max()) / 2 * (1 + cfg.frame_margin)
        return cls((lo + hi) / 2, half if half > 0 else 1.0, cfg.levels)

    @classmethod
    def unit(cls, cfg: TokenizerConfig) -> "Frame":
        """The mesh's unit sphere frame (points already normalized): the paper's global frame."""
        return cls(np.zeros(3), 1.0, cfg.levels)

    def to_unit(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.center) / self.half

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        return np.asarray(u, dtype=np.float64) * self.half + self.center

    def quantize(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) xyz -> (..., 3) tokens in (y, x, z) order."""
        u = self.to_unit(p)
        q = np.floor((u + 1) / 2 * self.levels).astype(np.int64)
        q = np.clip(q, 0, self.levels - 1)
        return q[..., [1, 0, 2]]

    def dequantize(self, tok: np.ndarray) -> np.ndarray:
        """(..., 3) (y, x, z) tokens -> (..., 3) xyz at the cell centers."""
        t = np.asarray(tok)[..., [1, 0, 2]].astype(np.float64)
        return self.from_unit((t + 0.5) / self.levels * 2 - 1)

    def step(self) -> float:
        """Quantization step in the frame's input units."""
        return 2 * self.half / self.levels


def split_faces(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Padded (F, k) faces -> (G, 4) quads/triangles (-1 padded) and the source face of each.
    An n-gon (n > 4) is fanned from its first corner into quads, a triangle last if n is odd."""
    faces = np.asarray(faces, dtype=np.int64)
    if faces.shape[1] < 4:
        faces = np.pad(faces, ((0, 0), (0, 4 - faces.shape[1])), constant_values=-1)
    n = (faces >= 0).sum(1)
    small = n <= 4
    out = [faces[small, :4]]
    src = [np.flatnonzero(small)]
    for i in np.flatnonzero(~small):  # n-gons are rare in low-poly meshes
        f = faces[i, : n[i]]
        k = 1
        while k < n[i] - 1:
            if k + 2 < n[i]:
                out.append(np.array([[f[0], f[k], f[k + 1], f[k + 2]]]))
                k += 2
            else:
                out.append(np.array([[f[0], f[k], f[k + 1], -1]]))
                k += 1
            src.append(np.array([i]))
    return np.concatenate(out).astype(np.int64), np.concatenate(src).astype(np.int64)


def _lex_key(tok3: np.ndarray, levels: int) -> np.ndarray:
    """Scalar key whose order is the lexicographic (y, x, z) order of token triples."""
    t = tok3.astype(np.int64)
    return (t[..., 0] * levels + t[..., 1]) * levels + t[..., 2]


def face_blocks(vtok: np.ndarray, faces4: np.ndarray, levels: int):
    """Token blocks of faces, sorted canonically: vtok (V, 3) vertex tokens, faces4 (G, 4) ->
    (blocks (G', 12), vertex id of each block corner (G', 4), -1 for padding, source row of
    each block).

    Corners that quantize onto an earlier corner of the same face are merged; a face left with
    fewer than 3 distinct vertices is degenerate and dropped."""
    pad, _ = special_tokens(levels)
    if len(faces4) == 0:
        return np.zeros((0, SLOTS), np.int64), np.zeros((0, VERTS), np.int64), np.zeros(0, np.int64)
    valid = faces4 >= 0
    key = np.where(valid, _lex_key(vtok[np.maximum(faces4, 0)], levels), -1)
    dup = np.zeros_like(valid)
    for a in range(1, VERTS):
        for b in range(a):
            dup[:, a] |= valid[:, a] & valid[:, b] & (key[:, a] == key[:, b])
    valid &= ~dup
    keep = valid.sum(1) >= 3
    faces4, valid, key = faces4[keep], valid[keep], key[keep]
    kept = np.flatnonzero(keep)
    # compact the corners left (winding kept), then rotate to start at the lowest vertex
    order = np.argsort(~valid, axis=1, kind="stable")
    faces4 = np.take_along_axis(np.where(valid, faces4, -1), order, 1)
    key = np.take_along_axis(key, order, 1)
    valid = faces4 >= 0
    n = valid.sum(1)
    start = np.argmin(np.where(valid, key, np.iinfo(np.int64).max), axis=1)
    idx = (start[:, None] + np.arange(VERTS)[None]) % n[:, None]
    rot = np.take_along_axis(faces4, idx, 1)
    rot[~valid] = -1          # triangles: the 4th corner stays padding
    blocks = np.full((len(rot), VERTS, 3), pad, np.int64)
    ok = rot >= 0
    blocks[ok] = vtok[rot[ok]]
    blocks = blocks.reshape(-1, SLOTS)
    srt = np.lexsort(blocks.T[::-1])
    return blocks[srt], rot[srt], kept[srt]


def edge_rank(edge) -> tuple:
    """The front's order of a directed edge (a, b) of vertex triples: by its lower end, then
    its higher one (YXZ), then its direction.  The front's lowest edge starts the next face."""
    a, b = edge
    return (a, b, 0) if a <= b else (b, a, 1)


def front_blocks(vtok: np.ndarray, faces4: np.ndarray, rim: np.ndarray, levels: int, named=frozenset()):
    """Token blocks of target faces in advancing-front order from the rim: vtok (V, 3) vertex
    tokens, faces4 (G, 4), rim (R, 2) half-edges (vertex ids) the patch traverses -> (blocks
    (G', 12), vertex id of each block corner (G', 4)), each block starting at its front edge
    (a border block where no face takes it); None where the target is no patch the front can
    lay from the rim (a face wound against its neighbour, a non-manifold edge, a face the
    front never reaches, a corner that is an existing vertex off the front: `named`, the
    context's triples, and earlier faces' corners are existing).

    Corners that quantize onto an earlier corner of the same face are merged; a face left with
    fewer than 3 distinct vertices is dropped, as in `face_blocks`."""
    pad, eos = special_tokens(levels)
    trip = [tuple(t) for t in np.asarray(vtok).tolist()]
    polys = []
    for f in np.asarray(faces4).tolist():
        vs, seen = [], set()
        for v in f:
            if v >= 0 and trip[v] not in seen:
                seen.add(trip[v])
                vs.append(v)
        if len(vs) >= 3:
            polys.append(vs)
    owner: dict = {}
    for i, vs in enumerate(polys):
        for a, b in zip(vs, vs[1:] + vs[:1]):
            owner.setdefault((trip[a], trip[b]), []).append(i)
    front = {(trip[a], trip[b]) for a, b in np.asarray(rim).reshape(-1, 2).tolist() if trip[a] != trip[b]}
    done: set = set()                      # undirected edges with both their faces
    seen_before: set = set()               # corners of the faces laid so far
    used = [False] * len(polys)
    blocks, ids = [], []
    while front:
        e = min(front, key=edge_rank)
        i = next((i for i in owner.get(e, ()) if not used[i]), None)
        if i is None:                      # no face on this side: a border of the patch
            front.discard(e)
            done.add(frozenset(e))
            blocks.append(list(e[0]) + list(e[1]) + [eos] + [pad] * 5)
            ids.append([-1] * VERTS)
            continue
        used[i] = True
        vs = polys[i]
        r = next(k for k in range(len(vs)) if (trip[vs[k]], trip[vs[(k + 1) % len(vs)]]) == e)
        vs = vs[r:] + vs[:r]
        on_front = {t for edge in front for t in edge}
        if any(trip[v] not in on_front and (trip[v] in named or trip[v] in seen_before) for v in vs[2:]):
            return None
        seen_before.update(trip[v] for v in vs)
        for a, b in zip(vs, vs[1:] + vs[:1]):
            ta, tb = trip[a], trip[b]
            if (ta, tb) in front:
                front.discard((ta, tb))
                done.add(frozenset((ta, tb)))
            elif (tb, ta) in front or frozenset((ta, tb)) in done:
                return None
            else:
                front.add((tb, ta))
        blk = [x for v in vs for x in trip[v]] + [pad] * (3 * (VERTS - len(vs)))
        blocks.append(blk)
        ids.append(vs + [-1] * (VERTS - len(vs)))
    if not all(used):
        return None
    return np.array(blocks, np.int64).reshape(-1, SLOTS), np.array(ids, np.int64).reshape(-1, VERTS)


@dataclass
class Example:
    """One FIM example in tokens, plus what the pointer and the decoder need.

    ctx (Fc, 12) / tgt (Ft, 12) token blocks; ctx_bdry (Fc, 12) marks tokens of exposed
    boundary vertices; cand (Nc, 3) the distinct context vertex triples in order of first
    appearance (pointer candidates); cand_bdry (Nc,) boundary flag; ctx_inc (2, n) pairs
    (candidate, context face) for key pooling; frame; ctx_vid (Nc,) one input vertex id per
    candidate (for welding back); front (R, 6) the rim in tokens, each half-edge as the patch
    traverses it (the advancing front's start); order: the target's face order."""

    ctx: np.ndarray
    ctx_bdry: np.ndarray
    tgt: np.ndarray
    cand: np.ndarray
    cand_bdry: np.ndarray
    ctx_inc: np.ndarray
    frame: Frame
    ctx_vid: np.ndarray
    front: np.ndarray = field(default_factory=lambda: np.zeros((0, 6), np.int64))
    order: str = "sorted"


def encode(vertices: np.ndarray, ctx_faces: np.ndarray, tgt_faces: np.ndarray,
           boundary: np.ndarray, frame: Frame, ctx_vertices: np.ndarray | None = None,
           rim: np.ndarray | None = None, order: str = "sorted") -> Example:
    """Tokenize a context (faces (Fc, k)) and a target (faces (Ft, k), may be empty) over one
    vertex array.  `boundary` holds the vertex ids of the exposed boundary.  `ctx_vertices`
    (optional) gives the context's coordinates (context augmentation) while the target keeps
    the exact ones.  `rim` (R, 2): the half-edges the patch traverses (`graph.region_rim`);
    `order` "front" lays the target from it (no target blocks where it cannot)."""
    if order not in ("sorted", "front"):
        raise ValueError(f"unknown face order {order!r} (sorted, front)")
    L = frame.levels
    vtok = frame.quantize(vertices)
    ctok = vtok if ctx_vertices is None else frame.quantize(ctx_vertices)
    c4, _ = split_faces(ctx_faces)
    ctx, cvid, _ = face_blocks(ctok, c4, L)
    bmask = np.zeros(len(vertices), bool)
    bmask[np.asarray(boundary, dtype=np.int64)] = True
    real = (cvid >= 0).reshape(-1)
    vb = (cvid >= 0) & bmask[np.maximum(cvid, 0)]            # (Fc, 4)
    ctx_bdry = np.repeat(vb, 3, axis=1)
    # pointer candidates: the distinct context triples, in order of first appearance
    trip = ctx.reshape(-1, 3)[real]
    vids = cvid.reshape(-1)[real]
    isb = vb.reshape(-1)[real]
    faceof = np.repeat(np.arange(len(ctx)), VERTS)[real]
    _, first, inv = np.unique(_lex_key(trip, L), return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    corner_cand = rank[inv.reshape(-1)]
    n = len(first)
    cand = np.zeros((n, 3), np.int64)
    cand[corner_cand] = trip
    cand_bdry = np.zeros(n, bool)
    np.logical_or.at(cand_bdry, corner_cand, isb)
    # one input vertex per candidate, a boundary vertex where the triple has one
    cand_vid = np.full(n, -1, np.int64)
    pref = np.argsort(~isb, kind="stable")[::-1]             # boundary corners written last
    cand_vid[corner_cand[pref]] = vids[pref]
    inc = np.unique(np.stack([corner_cand, faceof]), axis=1) if n else np.zeros((2, 0), np.int64)
    rim = np.zeros((0, 2), np.int64) if rim is None else np.asarray(rim, np.int64).reshape(-1, 2)
    front = ctok[rim].reshape(-1, 6)
    tgt = np.zeros((0, SLOTS), np.int64)
    if tgt_faces is not None and len(tgt_faces):
        if order == "front":
            laid = front_blocks(vtok, split_faces(tgt_faces)[0], rim, L, {tuple(t) for t in cand.tolist()})
            tgt = laid[0] if laid is not None else tgt
        else:
            tgt, _, _ = face_blocks(vtok, split_faces(tgt_faces)[0], L)
    return Example(ctx, ctx_bdry, tgt, cand, cand_bdry, inc, frame, cand_vid, front, order)


def pointer_targets(ex: Example, levels: int) -> np.ndarray:
    """(Ft, 4) pointer class per target vertex: c in [0, Nc) copies context candidate c,
    Nc + t copies the t-th new target vertex (in order of first appearance), -1 a new vertex,
    -2 padding.  A new target vertex is a candidate from the face after the one that
    introduced it."""
    trip = ex.tgt.reshape(-1, VERTS, 3)
    pad, _ = special_tokens(levels)
    lut = {tuple(c): i for i, c in enumerate(ex.cand.tolist())}
    nc = len(ex.cand)
    out = np.full(trip.shape[:2], -2, np.int64)
    new: dict = {}
    for j in range(len(trip)):
        intro = []
        for s in range(VERTS):
            t = tuple(trip[j, s].tolist())
            if t[0] >= pad:                # padding, or the [eos] of a border block
                continue
            if t in lut:
                out[j, s] = lut[t]
            elif t in new:
                out[j, s] = nc + new[t]
            else:
                out[j, s] = -1
                intro.append(t)
        for t in intro:
            new[t] = len(new)
    return out


def decode(blocks: np.ndarray, ex: Example, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generated token blocks -> (new vertex coordinates (N, 3), faces (G, 4) with ids into
    `vertices` for context vertices and len(vertices) + i for new vertex i).

    A triple equal to a context candidate's is that input vertex (weld in token space); a
    triple seen earlier in the patch is that new vertex; otherwise a new vertex at the
    cell center.  Blocks with fewer than 3 distinct vertices are dropped."""
    L = ex.frame.levels
    pad, _ = special_tokens(L)
    lut = {tuple(c): int(v) for c, v in zip(ex.cand.tolist(), ex.ctx_vid)}
    new: dict = {}
    new_tok = []
    faces = []
    base = len(vertices)
    for blk in np.asarray(blocks).reshape(-1, VERTS, 3):
        f = []
        for t in blk.tolist():
            t = tuple(t)
            if t[0] == pad or any(x >= L for x in t):
                continue
            if t in lut:
                v = lut[t]
            elif t in new:
                v = new[t]
            else:
                v = base + len(new_tok)
                new[t] = v
                new_tok.append(t)
            if v not in f:
                f.append(v)
        if len(f) >= 3:
            faces.append(f[:4] + [-1] * (4 - len(f[:4])))
    nv = ex.frame.dequantize(np.array(new_tok, np.int64).reshape(-1, 3)) if new_tok else np.zeros((0, 3))
    return nv, np.array(faces, np.int64).reshape(-1, 4)


def apply_patch(mesh: PolyMesh, target: np.ndarray, new_vertices: np.ndarray,
                patch_faces: np.ndarray) -> PolyMesh:
    """The mesh with the target faces removed and the patch appended: every other face and
    vertex exactly as in the input (same coordinates, same order); new vertices appended."""
    keep = np.ones(mesh.n_faces, bool)
    keep[np.asarray(target, dtype=np.int64)] = False
    faces = mesh.faces
    k = max(faces.shape[1], patch_faces.shape[1] if len(patch_faces) else 0)
    pf = np.pad(faces[keep], ((0, 0), (0, k - faces.shape[1])), constant_values=-1)
    nf = np.pad(patch_faces, ((0, 0), (0, k - patch_faces.shape[1])), constant_values=-1) \
        if len(patch_faces) else np.zeros((0, k), np.int64)
    return PolyMesh(np.concatenate([mesh.vertices, new_vertices]), np.concatenate([pf, nf]))
