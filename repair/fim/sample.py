"""Sampling a target patch: K candidates in one batch, preallocated KV caches at both levels
of the hourglass, temperature / top-p, and grammar masks that only allow well-formed
sequences:

- [eos] only at the first slot of a block (a face boundary), after at least one face, and (the
  "done" signal, `cover_boundary`) only once every exposed boundary vertex of the context is
  used by a generated face; a block may then not start past the lowest boundary vertex still
  unused (faces come in the order of their lowest vertex, so that one could never be used);
- [eos] forced (`stop_when_closed`) once the faces so far close the hole exactly: every rim
  edge used once, every other edge of the patch twice;
- PAD only at the 4th vertex (a triangle), which then pads the block to its end;
- each block strictly after the previous one in token order (the canonical face order; a
  repeated face is impossible, so decoding cannot loop), no face on the vertex set of an
  earlier face (the same face reversed or rotated), each face starting at its lowest
  vertex (every later vertex strictly after the first, in YXZ order), no vertex twice in a face
  (`strict_order=False` drops the block order, for measuring what it buys);
- a new vertex may not equal a candidate vertex: the pointer is the one way to name it;
- with `manifold` (a pointer model), no edge used by more than two faces or twice the same
  way, the context's faces counted: a face that names two existing vertices in a row must
  traverse that edge against the face already on it, so the patch is manifold and wound like
  the rim by construction;
- with `surface` (repair/fim/surface.py), a new vertex only in a cell the reference crosses.

In front order (a model trained with TokenizerConfig.order = "front") the grammar is the
advancing front's instead (`_allowed_front`): each face's first two corners are the front's
lowest edge, copied; its other corners are front vertices or new ones, with every
edge either on the front (it leaves the front) or no edge of the mesh yet (it joins the front
reversed); [eos] in the third corner's place leaves the edge open (a border block: the edge
leaves the front; never a rim edge, which a target face always takes); the last [eos] exactly
when the front is empty.  A patch that ends is
manifold along its edges, welded to the rim and wound like it by construction, and closed
where no border block opened it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .model import SLOTS, MeshFIM
from .tokenizer import edge_rank

NEG = float("-inf")


@dataclass
class _Cand:
    """Decoding state of one candidate."""

    blocks: list = field(default_factory=list)     # finished blocks (12 tokens each)
    cur: list = field(default_factory=list)        # tokens of the current block
    copied: list = field(default_factory=list)     # per token of cur: part of a pointer copy
    forced: list = field(default_factory=list)     # tokens still forced (copy / padding)
    new: list = field(default_factory=list)        # new target vertex triples (pointer order)
    new_face: list = field(default_factory=list)   # face index that introduced each
    used: set = field(default_factory=set)         # vertex triples of finished blocks
    facesets: set = field(default_factory=set)     # vertex sets of finished blocks (frozensets)
    edges: dict = field(default_factory=dict)      # edge (frozenset of 2 triples) -> faces using it
    dedges: set = field(default_factory=set)       # directed edges (triple, triple) of finished blocks
    closed: bool = False                           # the blocks so far close the hole exactly
    done: bool = False
    ended: bool = False                            # reached [eos] (not cut by the face cap)
    stuck: bool = False                            # stopped where the grammar allowed nothing
    front: set = field(default_factory=set)        # front order: directed edges still to be matched

    def face_state(self) -> "_FaceState":
        """What drawing one face changes (the finished blocks and the vertex lists change only
        when the face closes), so that a redraw can start the face from here again."""
        return _FaceState(list(self.cur), list(self.copied), list(self.forced), self.done, self.ended)

    def restore(self, st: "_FaceState") -> None:
        self.cur, self.copied, self.forced = list(st.cur), list(st.copied), list(st.forced)
        self.done, self.ended = st.done, st.ended


@dataclass(frozen=True)
class _FaceState:
    cur: list
    copied: list
    forced: list
    done: bool
    ended: bool


@dataclass
class _Decoding:
    """What `Sampler.generate` keeps across faces: the device and dtype, the context's face
    count, both levels' KV caches and validity masks, the token position, the point-cloud
    memory and the face level's last state per candidate, the pointer keys, and the context's
    vertex candidates (tokens), count and pointer slots, boundary vertices, rim and edges."""
    device: torch.device
    dtype: torch.dtype
    Fc: int
    fc: list
    tc: list
    fvalid: torch.Tensor
    tvalid: torch.Tensor
    tpos: int
    zk: torch.Tensor | None
    h_last: torch.Tensor
    keys: torch.Tensor
    cand_tok: np.ndarray
    n_ctx: int
    n_slots: int
    bdry: frozenset
    rim: frozenset
    ctx_edges: tuple | None
    front: frozenset = frozenset()      # front order: the rim as the patch traverses it
    slot_of: dict = field(default_factory=dict)     # context triple -> its pointer slot
    max_faces: int = 0                  # the faces a candidate may have (the face budget)
    borders: object = True              # front order: border blocks allowed (off the rim), or on which edges


def _block_edges(blk, pad: int, boundary=None) -> list:
    """A block's edges as frozensets of two vertex triples (its polygon, PAD slots dropped);
    with `boundary` (a flag per vertex slot), only edges between two flagged vertices."""
    vs = [(tuple(blk[3 * i:3 * i + 3]), boundary[i] if boundary else True)
          for i in range(4) if blk[3 * i] != pad]
    out = []
    for i, (a, fa) in enumerate(vs):
        b, fb = vs[(i + 1) % len(vs)]
        if fa and fb and a != b:
            out.append(frozenset((a, b)))
    return out


def _block_dedges(blk, pad: int) -> list:
    """A block's directed edges (triple, triple) in winding order, PAD slots dropped."""
    vs = [tuple(blk[3 * i:3 * i + 3]) for i in range(4) if blk[3 * i] != pad]
    return [(a, b) for a, b in zip(vs, vs[1:] + vs[:1]) if a != b]


def edge_counts(blocks, pad: int) -> dict:
    """Edge (frozenset of two triples) -> how many of the blocks use it."""
    out: dict = {}
    for blk in blocks:
        for e in _block_edges(list(blk), pad):
            out[e] = out.get(e, 0) + 1
    return out


def closes_hole(edges: dict, rim: frozenset) -> bool:
    """Faces with these edge counts close the hole exactly: every rim edge used once, every
    other edge twice (a watertight patch welded to the rim)."""
    return bool(rim) and rim <= edges.keys() and all(n == (1 if e in rim else 2) for e, n in edges.items())


def _lex_ge(a, b, strict=False) -> bool:
    a, b = tuple(a), tuple(b)
    return a > b if strict else a >= b


class Sampler:
    def __init__(self, model: MeshFIM, cover_boundary: bool = False, strict_order: bool = True,
                 stop_when_closed: bool = False, face_retries: int = 0, face_on_share: float = 0.75, retry_temperature: float = 0.8,
                 manifold: bool = False, order: str = "sorted", close_in_budget: bool = False):
        if order not in ("sorted", "front"):
            raise ValueError(f"unknown face order {order!r} (sorted, front)")
        if order == "front" and not model.cfg.pointer:
            raise ValueError("front order names front vertices by the pointer: a pointer model is needed")
        self.front = order == "front"
        self.cover_boundary, self.strict_order = cover_boundary, strict_order
        self.manifold = manifold and model.cfg.pointer
        # a finished face with less than face_on_share of its lattice points on (or next to)
        # the reference's cells is drawn again, up to face_retries times (at retry_temperature
        # at least)
        self.face_retries, self.face_on_share, self.retry_temperature = face_retries, face_on_share, retry_temperature
        self.stop_when_closed = stop_when_closed
        self.close_in_budget = close_in_budget and self.front
        self.m = model.eval()
        self.cfg = model.cfg
        self.L = model.cfg.levels
        self.PAD, self.EOS = model.PAD, model.EOS

    @classmethod
    def from_config(cls, model: MeshFIM, sc, order: str = "sorted") -> "Sampler":
        """A sampler with the grammar switches of a `configs.SamplingConfig`, for a model
        trained in `order` (its TokenizerConfig.order)."""
        return cls(model, cover_boundary=sc.cover_boundary, strict_order=sc.strict_order,
                   stop_when_closed=sc.stop_when_closed, face_retries=sc.face_retries,
                   face_on_share=sc.face_on_share, retry_temperature=sc.temperature, manifold=sc.manifold,
                   order=order, close_in_budget=sc.close_in_budget)

    # --- caches -------------------------------------------------------------------------
    @staticmethod
    def _caches(blocks, B, T, device, dtype):
        out = []
        for blk in blocks:
            h = blk.attn.h
            hd = blk.attn.q.out_features // h
            out.append({"k": torch.zeros(B, h, T, hd, device=device, dtype=dtype),
                        "v": torch.zeros(B, h, T, hd, device=device, dtype=dtype)})
        return out

    def _run(self, blocks, x, caches, pos, mem=None):
        for blk, c in zip(blocks, caches):
            x = blk(x, mem=mem, cache=c, pos=pos)
        return x

    # --- grammar ------------------------------------------------------------------------
    def _allowed(self, c: _Cand, cand_tok: np.ndarray, n_ctx: int, n_slots: int, bdry=frozenset(),
                 surface=None, ctx_edges=None):
        """Boolean mask over [coordinate values, PAD, EOS, candidates] at the next slot;
        `bdry`: the boundary vertex triples that must be used before [eos]; `surface`: the
        SurfaceCells new vertices must lie in; `ctx_edges`: (directed edges, edge -> count) of
        the context faces, for the manifold rule."""
        L, PAD, EOS = self.L, self.PAD, self.EOS
        s = len(c.cur)
        ok = np.zeros(L + 2 + n_slots, bool)
        if c.forced:
            ok[c.forced[0]] = True
            return ok
        if s == 0 and c.closed and self.stop_when_closed:
            ok[EOS] = True                  # the hole is closed: any further face would overlap
            return ok
        prev = c.blocks[-1] if c.blocks and self.strict_order else None
        eq = prev is not None and list(c.cur) == list(prev[:s])
        v, k = divmod(s, 3)
        first = c.cur[0:3] if s >= 3 else None
        face_verts = [tuple(c.cur[3 * i:3 * i + 3]) for i in range(s // 3)]
        part = c.cur[3 * v:s]
        coords = np.ones(L, bool)
        # strictly after the previous block: the last free slot decides (slot 8 when the
        # previous block is a triangle, whose PAD tail nothing can exceed)
        strict_at = 8 if prev is not None and prev[9] >= L else SLOTS - 1
        if eq:
            lo = prev[s]
            if lo >= L:            # previous block has PAD here: no coordinate is >= PAD
                coords[:] = False
            else:
                coords[:lo + (1 if s == strict_at else 0)] = False
        if v >= 1 and list(part) == list(first[:k]):
            coords[:first[k] + (1 if k == 2 else 0)] = False
        if k == 2:
            bad = {t for t in face_verts}
            if self.cfg.pointer:
                bad |= {tuple(t) for t in cand_tok[:n_ctx].tolist()}
                bad |= {tuple(t) for t, f in zip(c.new, c.new_face) if f < len(c.blocks)}
            for t in bad:
                if tuple(t[:2]) == tuple(part):
                    coords[t[2]] = False
        # the done signal, kept reachable: faces come in the order of their first (lowest)
        # vertex, so a block may not start past the lowest boundary vertex still unused
        hi = None
        if self.cover_boundary and self.strict_order and s < 3:
            left = bdry - c.used
            hi = min(left) if left else None
            if hi is not None and list(c.cur) == list(hi[:s]):
                coords[hi[s] + 1:] = False
        # no face on the vertex set of an earlier one (a face twice, or reversed, is a loop too)
        if v == 3 and k == 2:
            for fs in c.facesets:
                if len(fs) == 4 and set(face_verts) < fs:
                    (r,) = fs - set(face_verts)
                    if tuple(r[:2]) == tuple(part):
                        coords[r[2]] = False
        if surface is not None:
            coords &= surface.allowed(part)
        ok[:L] = coords
        def edge_ok(a, b) -> bool:      # the manifold rule for the edge a -> b
            if ctx_edges is None:
                return True
            d, n = ctx_edges
            return ((a, b) not in d and (a, b) not in c.dedges
                    and n.get(frozenset((a, b)), 0) + c.edges.get(frozenset((a, b)), 0) < 2)

        if s == 9:   # a triangle: [PAD PAD PAD] as one choice, compared as a triple
            ok[PAD] = (not (eq and prev[9] >= L) and frozenset(face_verts) not in c.facesets
                       and edge_ok(face_verts[2], face_verts[0]))
        if s == 0 and len(c.blocks) >= 1:
            ok[EOS] = not (self.cover_boundary and not bdry <= c.used)
        if k == 0 and self.cfg.pointer:
            avail = list(range(n_ctx)) + [n_ctx + i for i, f in enumerate(c.new_face) if f < len(c.blocks)]
            for a in avail:
                t = cand_tok[a] if a < n_ctx else c.new[a - n_ctx]
                t = tuple(int(x) for x in t)
                if t in face_verts:
                    continue
                if eq and not _lex_ge(t, prev[s:s + 3], strict=(s + 2 >= strict_at)):
                    continue
                if v >= 1 and not t > tuple(first):
                    continue
                if hi is not None and s == 0 and t > hi:
                    continue
                if v == 3 and frozenset(face_verts + [t]) in c.facesets:
                    continue
                if v >= 1 and not (edge_ok(face_verts[-1], t) and (v < 3 or edge_ok(t, face_verts[0]))):
                    continue
                ok[L + 2 + a] = True
        return ok

    def _allowed_front(self, c: _Cand, st: "_Decoding", surface):
        """The advancing front's grammar at the next slot (same mask layout as `_allowed`)."""
        L, PAD, EOS = self.L, self.PAD, self.EOS
        n_slots = st.n_slots
        s = len(c.cur)
        ok = np.zeros(L + 2 + n_slots, bool)
        if c.forced:
            ok[c.forced[0]] = True
            return ok
        if s == 0 and not c.front:
            ok[EOS] = True                  # the front is closed: the patch is whole
            return ok
        v, k = divmod(s, 3)
        slots = self._slots(c, st)
        if s in (0, 3):                     # the front's lowest edge: its two ends, copied
            slot = slots.get(min(c.front, key=edge_rank)[v])
            if slot is not None and slot < n_slots:
                ok[L + 2 + slot] = True
            return ok                       # (nothing allowed: a front vertex the pointer cannot name)
        n = st.ctx_edges[1]

        def edge_ok(a, b) -> bool:          # on the front, or no edge of the mesh yet
            e = frozenset((a, b))
            return (a, b) in c.front or (n.get(e, 0) == 0 and c.edges.get(e, 0) == 0)

        face_verts = [tuple(c.cur[3 * i:3 * i + 3]) for i in range(s // 3)]
        part = c.cur[3 * v:s]
        coords = np.ones(L, bool)
        if k == 2:                          # a new vertex is none of the vertices the pointer names
            bad = set(face_verts) | set(slots)
            for t in bad:
                if tuple(t[:2]) == tuple(part):
                    coords[t[2]] = False
        if surface is not None:
            coords &= surface.allowed(part)
        if k == 0 and self.close_in_budget and not self._room_for_new(c, st, face_verts):
            coords[:] = False               # the face takes front vertices only: the front closes in budget
        ok[:L] = coords
        if s == 6:                          # no face on this edge: a border of the patch, never on
            edge = (face_verts[0], face_verts[1])      # never on the rim (a context face is there)
            ok[EOS] = edge not in st.front and (st.borders(*edge) if callable(st.borders) else bool(st.borders))
        if s == 9:                          # a triangle: its closing edge back to the first corner
            ok[PAD] = edge_ok(face_verts[2], face_verts[0])
        if k == 0:
            on_front = {t for e in c.front for t in e}
            for t, a in slots.items():
                if a >= n_slots or t not in on_front or t in face_verts or not edge_ok(face_verts[-1], t):
                    continue
                if v == 3 and not edge_ok(t, face_verts[0]):
                    continue
                ok[L + 2 + a] = True
        return ok

    @staticmethod
    def _room_for_new(c: _Cand, st: "_Decoding", face_verts: list) -> bool:
        """Front order with `close_in_budget`: may the face being drawn take one more new
        vertex and the front still close within the face budget?  A front of L edges closes in
        L - 2 faces of front vertices at most (each such face brings the faces a closing still
        needs down by one); a face with n new vertices lengthens it by n."""
        new = sum(1 for t in face_verts if t not in st.slot_of and t not in c.new)
        left = st.max_faces - len(c.blocks) - 1          # faces after this one
        return left >= len(c.front) + new + 1 - 2

    @staticmethod
    def _slots(c: _Cand, st: "_Decoding") -> dict:
        """Vertex triple -> pointer slot of every vertex the pointer can name now: the context's
        and the new vertices of finished faces."""
        out = dict(st.slot_of)
        for i, (t, f) in enumerate(zip(c.new, c.new_face)):
            if f < len(c.blocks):
                out[t] = st.n_ctx + i
        return out

    # --- decoding -----------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, b: dict, k: int = 1, temperature: float = 0.0, top_p: float = 1.0,
                 max_faces: int | None = None, seed: int = 0, record: bool = False, surface=None,
                 borders=True):
        """b: a collated batch of ONE example (no labels).  Returns a list of k dicts with
        'blocks' (n, 12) int tokens, 'ended' (reached [eos]) and 'stuck' (stopped at a slot where
        the grammar allowed nothing, the partial face dropped); with record=True also the
        logits at every step (for the cached-vs-full test); `surface`: SurfaceCells that new
        vertices are held to (None: anywhere); `borders`: front order, whether a border block
        may leave a front edge without a face (False: the patch closes every edge it opens), or
        a function of the edge's two vertex triples that says so edge by edge.

        The context is encoded once (`_prefill`); then, face by face, the token level draws
        the face's 12 slots for every candidate (`_draw_face`), a face off the reference is
        drawn again (`_redraw`), and the face level takes the finished face (`_close_face`)."""
        gen = torch.Generator(device="cpu").manual_seed(seed)
        max_faces = min(max_faces or self.cfg.max_tgt_faces, self.cfg.max_tgt_faces)
        st = self._prefill(b, k, max_faces)
        st.borders = borders
        cands = [_Cand(front=set(st.front)) for _ in range(k)]
        logs = [[] for _ in range(k)]
        retries = self.face_retries if surface is not None else 0     # redraws need the cells
        for j in range(max_faces + 1):
            up = self.m.upsample(st.h_last)                  # (k, dt)
            tpos0 = st.tpos
            before = [c.face_state() for c in cands]
            n_logged = [len(lg) for lg in logs]
            kept = [None] * k          # rows whose face of an earlier draw stands: its (token, copy) per slot
            for attempt in range(retries + 1):
                st.tpos = tpos0
                temp = temperature if attempt == 0 else max(temperature, self.retry_temperature)
                fed = self._draw_face(st, up, cands, kept, logs, temp, top_p, gen, surface, record)
                if attempt == retries or not self._redraw(cands, kept, fed, before, logs, n_logged, surface):
                    break
            if all(c.done for c in cands) or j == max_faces:
                break
            self._close_face(st, cands, j)
        out = []
        for i, c in enumerate(cands):
            r = {"blocks": np.array(c.blocks, np.int64).reshape(-1, SLOTS), "ended": c.ended, "stuck": c.stuck}
            if record:
                r["logits"] = torch.stack(logs[i]) if logs[i] else torch.zeros(0)
            out.append(r)
        return out

    def _prefill(self, b: dict, k: int, max_faces: int) -> "_Decoding":
        """Both levels' caches filled with the context (the face level conditioned on the
        point cloud), expanded to k candidates, and the context's vertex candidates, pointer
        keys, boundary vertices, rim and edges."""
        m, cfg = self.m, self.cfg
        dev = b["ctx"].device
        z, _ = m.condition(b)
        Fc = b["ctx"].shape[1]
        e_ctx = m.embed_ctx(b["ctx"], b["ctx_bdry"])
        x = torch.cat([m.s_ctx.view(1, 1, -1), m.face_vectors(e_ctx), m.e_ctx.view(1, 1, -1)], 1)
        Tf = Fc + 2 + max_faces
        dtype = x.dtype
        fc = self._caches(m.face_blocks, 1, Tf, dev, dtype)
        valid = torch.ones(Fc + 2, dtype=torch.bool, device=dev)
        valid[1:Fc + 1] = b["ctx_valid"][0]
        mask = torch.ones(Fc + 2, Fc + 2, dtype=torch.bool, device=dev).tril() & valid[None]
        h = x
        for blk, c in zip(m.face_blocks, fc):
            h = blk(h, mem=z, mask=mask[None, None], cache=c, pos=0)
        h = m.ln_face(h)
        ctx_keys = m.ctx_keys(b, h[:, 1:Fc + 1]) if cfg.pointer else None
        # expand everything to k candidates
        for c in fc:
            c["k"], c["v"] = c["k"].repeat(k, 1, 1, 1), c["v"].repeat(k, 1, 1, 1)
        zk = z.expand(k, -1, -1) if z is not None else None
        # padded context positions must stay masked for later queries
        fvalid = torch.ones(Tf, dtype=torch.bool, device=dev)
        fvalid[:Fc + 2] = valid
        n_tok = SLOTS * (max_faces + 1) + (SLOTS * Fc if cfg.ctx_tokens else 0)
        tc = self._caches(m.token_blocks, k, n_tok, dev, dtype)
        tvalid = torch.ones(n_tok, dtype=torch.bool, device=dev)
        tpos = 0
        if cfg.ctx_tokens:
            yc = m.token_items(h[:, :Fc], e_ctx).flatten(1, 2).expand(k, -1, -1)
            tvalid[:SLOTS * Fc] = b["ctx_valid"][0].repeat_interleave(SLOTS)
            tm = (torch.ones(SLOTS * Fc, SLOTS * Fc, dtype=torch.bool, device=dev).tril()
                  & tvalid[None, :SLOTS * Fc])
            for blk, c in zip(m.token_blocks, tc):
                yc = blk(yc, mask=tm[None, None], cache=c, pos=0)
            tpos = SLOTS * Fc
        h_last = h[:, -1].expand(k, -1)                     # state at [E_ctx]
        nc_all = int(b["cand_valid"][0].sum())              # distinct context triples (pointer or not)
        all_tok = b["cand"][0, :nc_all].cpu().numpy()
        n_ctx = nc_all if cfg.pointer else 0
        rim = self._rim(b) if self.stop_when_closed and not self.front else frozenset()
        ctx_edges = self._ctx_edges(b) if self.manifold or self.front else None
        front = frozenset()
        if self.front:
            fr = b["front"][0][b["front_valid"][0]].cpu().numpy().reshape(-1, 2, 3).tolist()
            front = frozenset((tuple(a), tuple(b_)) for a, b_ in fr if a != b_)
        bdry = frozenset(tuple(int(x) for x in t) for t in all_tok[b["cand_bdry"][0, :nc_all].cpu().numpy()])
        n_slots = n_ctx + 4 * max_faces if cfg.pointer else 0   # pointer choices after the L + 2 tokens
        keys = torch.zeros(k, n_slots, cfg.d_tok, device=dev, dtype=dtype)
        if cfg.pointer and n_ctx:
            keys[:, :n_ctx] = ctx_keys[0, :n_ctx]
        slot_of = {tuple(int(x) for x in t): i for i, t in enumerate(all_tok[:n_ctx].tolist())}
        return _Decoding(dev, dtype, Fc, fc, tc, fvalid, tvalid, tpos, zk, h_last, keys, all_tok[:n_ctx], n_ctx,
                         n_slots, bdry, rim, ctx_edges, front, slot_of, max_faces)

    def _draw_face(self, st: "_Decoding", up, cands: list, kept: list, logs: list, temp: float, top_p: float,
                   gen, surface, record: bool) -> list:
        """The token level's 12 slots of one face for every candidate (a row in `kept` fed
        the tokens of its earlier draw again), each slot drawn under the grammar's mask.
        Returns the (token, copied) fed per candidate and slot."""
        m, cfg, dev = self.m, self.cfg, st.device
        k = len(cands)
        prev_e = None
        fed = [[] for _ in range(k)]
        for s in range(SLOTS):
            item = up + m.slot.weight[s]
            if s > 0:
                item = item + prev_e
            tm = (torch.arange(st.tpos + 1, device=dev) <= st.tpos) & st.tvalid[:st.tpos + 1]
            y = item[:, None]
            for blk, c in zip(m.token_blocks, st.tc):
                y = blk(y, mask=tm[None, None, None], cache=c, pos=st.tpos)
            y = m.ln_out(y)[:, 0]
            logits = m.head(y)
            if cfg.pointer:
                sc = (m.ptr_q(y)[:, None] * st.keys).sum(-1) / np.sqrt(cfg.d_tok)
                logits = torch.cat([logits, sc], -1)
            st.tpos += 1
            chosen = []
            for i, c in enumerate(cands):
                if kept[i] is not None:
                    chosen.append(kept[i][s])       # fed again as drawn (same cache)
                    continue
                if c.done:
                    chosen.append((self.PAD, False))
                    continue
                ok = (self._allowed_front(c, st, surface) if self.front else
                      self._allowed(c, st.cand_tok, st.n_ctx, st.n_slots, st.bdry, surface, st.ctx_edges))
                if s % 3 != 0 or not cfg.pointer:
                    ok[self.L + 2:] = False
                lg = logits[i].float().masked_fill(~torch.from_numpy(ok).to(dev), NEG)
                if record:
                    logs[i].append(logits[i].float().clone())
                if not ok.any():
                    c.done = c.stuck = True             # dead end: drop the partial block
                    c.cur, c.copied, c.forced = [], [], []
                    chosen.append((self.PAD, False))
                    continue
                t = self._pick(lg, temp, top_p, gen)
                chosen.append(self._apply(c, t, st.cand_tok, st.n_ctx, s))
            for i in range(k):
                fed[i].append(chosen[i])
            toks = torch.tensor([t for t, _ in chosen], device=dev)
            cop = torch.tensor([cp for _, cp in chosen], device=dev, dtype=st.dtype)
            prev_e = m.tok(toks) + (cop[:, None] * m.copied if cfg.pointer else 0)
            if all(c.done for c in cands):
                break
        return fed

    def _redraw(self, cands: list, kept: list, fed: list, before: list, logs: list, n_logged: list,
                surface) -> bool:
        """After a draw: the candidates whose finished face lies off the reference (less than
        face_on_share of it in or next to its cells) go back to the face's start, and every
        other row keeps its draw (fed the same tokens again, so the token cache they share is
        rewritten as it was).  Whether any is drawn again."""
        again = [i for i, c in enumerate(cands) if kept[i] is None and not c.done and len(c.cur) == SLOTS
                 and c.cur[6] != self.EOS and surface.face_share(self._corners(c)) < self.face_on_share]
        if not again:
            return False
        for i in range(len(cands)):
            if kept[i] is None and i not in again:
                kept[i] = fed[i]
        for i in again:
            cands[i].restore(before[i])
            del logs[i][n_logged[i]:]              # record the draw that stands only
        return True

    def _close_face(self, st: "_Decoding", cands: list, j: int) -> None:
        """Block j closed: the face level takes each candidate's finished face (PAD for one
        done), and the face's new vertices become pointer candidates."""
        m, cfg, dev = self.m, self.cfg, st.device
        e = []
        for c in cands:
            blk_tok = c.cur if len(c.cur) == SLOTS and not c.done else [self.PAD] * SLOTS
            cp = c.copied if len(c.cur) == SLOTS and not c.done else [False] * SLOTS
            e.append((blk_tok, cp))
        tt = torch.tensor([t for t, _ in e], device=dev)[:, None]
        cc = torch.tensor([cp for _, cp in e], device=dev)[:, None]
        fvec = m.face_vectors(m.embed_tgt(tt, cc))[:, 0] + m.tgt_pos.weight[j]
        pos = st.Fc + 2 + j
        fm = st.fvalid[:pos + 1]
        hf = fvec[:, None]
        for blk, c in zip(m.face_blocks, st.fc):
            hf = blk(hf, mem=st.zk, mask=fm[None, None, None], cache=c, pos=pos)
        st.h_last = m.ln_face(hf)[:, 0]
        for i, c in enumerate(cands):
            if c.done or len(c.cur) != SLOTS:
                continue
            if self.front and c.cur[6] == self.EOS:      # a border block: its edge leaves the front
                c.blocks.append(list(c.cur))
                c.front.discard((tuple(c.cur[0:3]), tuple(c.cur[3:6])))
                c.closed = not c.front
                c.cur, c.copied = [], []
                continue
            c.blocks.append(list(c.cur))
            c.used.update(tuple(c.cur[3 * vi:3 * vi + 3]) for vi in range(4))
            c.facesets.add(frozenset(tuple(c.cur[3 * vi:3 * vi + 3]) for vi in range(4)
                                     if c.cur[3 * vi] != self.PAD))
            for e in _block_edges(c.cur, self.PAD):
                c.edges[e] = c.edges.get(e, 0) + 1
            dedges = _block_dedges(c.cur, self.PAD)
            c.dedges.update(dedges)
            if self.front:
                for a, b_ in dedges:
                    if (a, b_) in c.front:
                        c.front.discard((a, b_))
                    else:
                        c.front.add((b_, a))
                c.closed = not c.front
            elif self.stop_when_closed:
                c.closed = closes_hole(c.edges, st.rim)
            for vi in range(4):
                t = tuple(c.cur[3 * vi:3 * vi + 3])
                if t[0] == self.PAD or c.copied[3 * vi]:
                    continue
                c.new.append(t)
                c.new_face.append(j)
                slot = st.n_ctx + len(c.new) - 1
                if cfg.pointer and slot < st.n_slots:
                    st.keys[i, slot] = m.new_keys(torch.tensor([[t]], device=dev), st.h_last[i:i + 1, None])[0, 0]
            c.cur, c.copied = [], []

    def _corners(self, c: _Cand) -> np.ndarray:
        """The current block's triangles (T, 3, 3) in token coordinates (a quad as two)."""
        v = [tuple(c.cur[3 * i:3 * i + 3]) for i in range(4) if c.cur[3 * i] != self.PAD]
        tris = [(0, 1, 2)] + ([(0, 2, 3)] if len(v) == 4 else [])
        return np.array([[v[a] for a in t] for t in tris], np.float64)

    def _ctx_edges(self, b: dict) -> tuple[set, dict]:
        """The context faces' directed edges and how many faces use each edge (token space)."""
        ctx = b["ctx"][0][b["ctx_valid"][0]].cpu().numpy()
        d, n = set(), {}
        for blk in ctx.tolist():
            d.update(_block_dedges(blk, self.PAD))
            for e in _block_edges(blk, self.PAD):
                n[e] = n.get(e, 0) + 1
        return d, n

    def _rim(self, b: dict) -> frozenset:
        """The hole's rim in token space: edges between two boundary vertices that one context
        face uses (the other side was the target)."""
        ctx = b["ctx"][0][b["ctx_valid"][0]].cpu().numpy()
        bd = b["ctx_bdry"][0][b["ctx_valid"][0]].cpu().numpy()
        count: dict = {}
        for blk, fl in zip(ctx.tolist(), bd.tolist()):
            for e in _block_edges(blk, self.PAD, [fl[3 * i] for i in range(4)]):
                count[e] = count.get(e, 0) + 1
        return frozenset(e for e, n in count.items() if n == 1)

    @staticmethod
    def _pick(lg: torch.Tensor, temperature: float, top_p: float, gen) -> int:
        if temperature <= 0:
            return int(torch.argmax(lg))
        p = torch.softmax(lg / temperature, -1)
        if top_p < 1.0:
            sp, si = torch.sort(p, descending=True)
            keep = torch.cumsum(sp, 0) - sp < top_p
            p = torch.zeros_like(p).scatter(0, si[keep], sp[keep])
            p = p / p.sum()
        return int(torch.multinomial(p.cpu(), 1, generator=gen))

    def _apply(self, c: _Cand, t: int, cand_tok, n_ctx: int, s: int) -> tuple[int, bool]:
        """Record choice t at slot s; returns the token fed back and whether it is a copy."""
        L, PAD, EOS = self.L, self.PAD, self.EOS
        if c.forced:
            tok = c.forced.pop(0)
            c.cur.append(tok)
            c.copied.append(c.copied[-1] if c.copied else False)
            return tok, c.copied[-1]
        if t == EOS and self.front and s == 6:     # a border block: [eos], then PAD to its end
            c.cur.append(EOS)
            c.copied.append(False)
            c.forced = [PAD] * (SLOTS - 1 - s)
            return EOS, False
        if t == EOS:
            c.done = c.ended = True
            return EOS, False
        if t == PAD:
            c.cur.append(PAD)
            c.copied.append(False)
            c.forced = [PAD] * (SLOTS - 1 - s)
            return PAD, False
        if t >= L + 2:
            a = t - (L + 2)
            trip = cand_tok[a] if a < n_ctx else c.new[a - n_ctx]
            trip = [int(x) for x in trip]
            c.cur.append(trip[0])
            c.copied.append(True)
            c.forced = trip[1:]
            return trip[0], True
        c.cur.append(t)
        c.copied.append(False)
        return t, False
