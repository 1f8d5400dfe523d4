"""The MeshFIM network (Sec. 3.3 and the gate appendix), top to bottom.

    points ──► PointEncoder E (Perceiver-IO, shared queries q) ──► z_gt, z_lp ──► Gate ──► z_hat
    tokens ──► embeddings (+ context positions, + boundary markers)
           ──► face level: one position per face   [S_ctx] ctx.. [E_ctx] tgt..   (x-attn to z_hat)
           ──► token level: the 12 tokens of each target face, predicted one by one from the
               face-level state of the faces before it (causally shifted) and the tokens so far
           ──► logits over coordinate values, PAD, EOS and (at the first slot of a vertex) a
               pointer over the candidate vertices (context vertices, earlier target vertices)

Shapes: B batch, Fc context faces, Ft target faces (+1 block for [eos]), T = 12 (Ft + 1)
token positions, M queries, N points, Nc context candidates, Nt new target vertices, d width.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from configs import ModelConfig

SLOTS = 12
VSTART = (0, 3, 6, 9)   # slots where a vertex begins (a pointer may be taken there)


# --- building blocks ------------------------------------------------------------------------
class Attention(nn.Module):
    """Multi-head attention with an optional preallocated KV cache (self-attention) or fixed
    memory of width d_kv (cross-attention)."""

    def __init__(self, d: int, n_head: int, d_kv: int | None = None):
        super().__init__()
        self.h = n_head
        self.q = nn.Linear(d, d)
        self.kv = nn.Linear(d_kv or d, 2 * d)
        self.o = nn.Linear(d, d)

    def split(self, x):  # (B, T, d) -> (B, h, T, d/h)
        B, T, d = x.shape
        return x.view(B, T, self.h, d // self.h).transpose(1, 2)

    def forward(self, x, mem=None, mask=None, causal=False, cache=None, pos=None):
        """cache: dict with preallocated 'k', 'v' (B, h, Tmax, d/h); x holds positions
        [pos, pos + T) and attends to every cached position before them and causally among
        themselves."""
        q = self.split(self.q(x))
        k, v = (self.split(t) for t in self.kv(x if mem is None else mem).chunk(2, -1))
        if cache is not None:
            T = x.shape[1]
            cache["k"][:, :, pos:pos + T] = k
            cache["v"][:, :, pos:pos + T] = v
            k, v = cache["k"][:, :, :pos + T], cache["v"][:, :, :pos + T]
            if mask is None:
                mask = torch.ones(T, pos + T, dtype=torch.bool, device=x.device).tril(pos)
            causal = False
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal and mask is None)
        return self.o(y.transpose(1, 2).reshape(x.shape))


class MLP(nn.Sequential):
    def __init__(self, d: int, hidden: int):
        super().__init__(nn.Linear(d, hidden), nn.GELU(), nn.Linear(hidden, d))


class Block(nn.Module):
    """Pre-LN transformer block: self-attention, optional cross-attention, MLP."""

    def __init__(self, d: int, n_head: int, d_mem: int = 0):
        super().__init__()
        self.ln1, self.attn = nn.LayerNorm(d), Attention(d, n_head)
        self.cross = d_mem > 0
        if self.cross:
            self.ln_x, self.xattn = nn.LayerNorm(d), Attention(d, n_head, d_kv=d_mem)
        self.ln2, self.mlp = nn.LayerNorm(d), MLP(d, 4 * d)

    def forward(self, x, mem=None, mask=None, causal=True, cache=None, pos=None):
        x = x + self.attn(self.ln1(x), mask=mask, causal=causal, cache=cache, pos=pos)
        if self.cross and mem is not None:
            x = x + self.xattn(self.ln_x(x), mem=mem)
        return x + self.mlp(self.ln2(x))


def fourier(p: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """(..., 3) -> (..., 3 + 6 n_freqs) positional features."""
    f = (2.0 ** torch.arange(n_freqs, device=p.device, dtype=p.dtype)) * math.pi
    a = p[..., None] * f                                   # (..., 3, n_freqs)
    return torch.cat([p, a.sin().flatten(-2), a.cos().flatten(-2)], -1)


# --- the point-cloud encoder E and the low-poly gate ----------------------------------------
class PointEncoder(nn.Module):
    """Perceiver-IO: M queries at positions q cross-attend the N points, then self-attend."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        n_in, d = 3 + 6 * cfg.n_freqs, cfg.d_enc
        self.n_freqs = cfg.n_freqs
        self.point_in = nn.Linear(n_in, d)
        self.query_in = nn.Linear(n_in, d)
        self.ln_q, self.ln_p = nn.LayerNorm(d), nn.LayerNorm(d)
        self.cross = Attention(d, cfg.n_head)
        self.ln_m, self.mlp = nn.LayerNorm(d), MLP(d, 4 * d)
        self.blocks = nn.ModuleList(Block(d, cfg.n_head) for _ in range(cfg.n_enc_layers))

    def forward(self, points, queries):                    # (B, N, 3), (B, M, 3) -> (B, M, d_enc)
        p = self.point_in(fourier(points, self.n_freqs))
        z = self.query_in(fourier(queries, self.n_freqs))
        z = z + self.cross(self.ln_q(z), mem=self.ln_p(p))
        z = z + self.mlp(self.ln_m(z))
        for blk in self.blocks:
            z = blk(z, causal=False)
        return z


class Gate(nn.Module):
    """N_gate of the appendix: g = sigmoid(head(TF1(h + FFN(LN(h + SA(h)))))) on
    h = [LN(sg(z_gt)); LN(sg(z_lp))]; head ~ N(0, 1e-3), bias -4, so g starts at ~0.018."""

    def __init__(self, d: int, n_head: int):
        super().__init__()
        D = 2 * d
        self.ln_gt, self.ln_lp = nn.LayerNorm(d), nn.LayerNorm(d)
        self.sa = nn.MultiheadAttention(D, n_head, batch_first=True)
        self.ln_ffn, self.ffn = nn.LayerNorm(D), MLP(D, 2 * D)
        self.tf = nn.TransformerEncoderLayer(D, n_head, dim_feedforward=2 * D, dropout=0.0,
                                             activation="gelu", batch_first=True, norm_first=True)
        self.head = nn.Linear(D, 1)
        nn.init.normal_(self.head.weight, std=1e-3)
        nn.init.constant_(self.head.bias, -4.0)
        self.head._keep = True      # MeshFIM's generic initialization leaves it alone

    def forward(self, z_gt, z_lp):                         # (B, M, d) x2 -> g (B, M)
        h = torch.cat([self.ln_gt(z_gt.detach()), self.ln_lp(z_lp.detach())], -1)
        h = h + self.sa(h, h, h, need_weights=False)[0]
        h = h + self.ffn(self.ln_ffn(h))
        h = self.tf(h)
        return torch.sigmoid(self.head(h).squeeze(-1))


# --- MeshFIM --------------------------------------------------------------------------------
class MeshFIM(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, dt, L = cfg.d, cfg.d_tok, cfg.levels
        self.PAD, self.EOS = L, L + 1
        self.n_vocab = L + 2
        # token embeddings (token-level width d_tok)
        self.tok = nn.Embedding(self.n_vocab, dt)
        self.slot = nn.Embedding(SLOTS, dt)                         # token level: slot in block
        self.ctx_pos = nn.Embedding(cfg.max_ctx_faces * SLOTS, dt)  # context positional embedding
        self.tgt_pos = nn.Embedding(cfg.max_tgt_faces + 1, d)       # face level: target face index
        self.marker = nn.Parameter(torch.zeros(dt))                 # boundary-vertex marker m_bdry
        self.copied = nn.Parameter(torch.zeros(dt))                 # this vertex was a pointer copy
        self.s_ctx, self.e_ctx = nn.Parameter(torch.zeros(d)), nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.marker, std=0.02)
        nn.init.normal_(self.copied, std=0.02)
        nn.init.normal_(self.s_ctx, std=0.02)
        nn.init.normal_(self.e_ctx, std=0.02)
        # hourglass: shorten (12 tokens -> 1 face), face level, upsample, token level
        self.shorten = nn.Linear(SLOTS * dt, d)
        d_mem = cfg.d_enc if cfg.point_cloud else 0
        self.face_blocks = nn.ModuleList(Block(d, cfg.n_head, d_mem=d_mem) for _ in range(cfg.n_face_layers))
        self.ln_face = nn.LayerNorm(d)
        self.upsample = nn.Linear(d, dt)
        self.token_blocks = nn.ModuleList(Block(dt, cfg.n_head) for _ in range(cfg.n_token_layers))
        self.ln_out = nn.LayerNorm(dt)
        self.head = nn.Linear(dt, self.n_vocab)
        # pointer: query from the token state, keys from candidate vertices
        self.vert = nn.Linear(3 * dt, dt)               # a vertex's three coordinate embeddings
        self.key_ctx = nn.Linear(d, dt)                 # face-level states around it
        self.ln_key, self.ptr_k, self.ptr_q = nn.LayerNorm(dt), nn.Linear(dt, dt), nn.Linear(dt, dt)
        # a bilinear score q.k whose factors both start at std 0.02 sits on a flat saddle:
        # the pointer keeps PyTorch's default (fan-in) initialization
        self.ptr_k._keep = self.ptr_q._keep = True
        # reference conditioning
        if cfg.point_cloud:
            self.encoder = PointEncoder(cfg)
            if cfg.lp_encoder == "gated":
                self.gate = Gate(cfg.d_enc, cfg.n_head)
        self.apply(self._init)

    @staticmethod
    def _init(m):
        if isinstance(m, nn.Linear) and not getattr(m, "_keep", False):
            nn.init.normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, std=0.02)

    # --- conditioning ---------------------------------------------------------------------
    def condition(self, b: dict):
        """z_hat (B, M', d) from the reference and low-poly clouds, and the gate g (or None)."""
        cfg = self.cfg
        if not cfg.point_cloud:
            return None, None
        z_gt = self.encoder(b["pc_gt"], b["q"])
        if cfg.lp_encoder == "off":
            return z_gt, None
        z_lp = self.encoder(b["pc_lp"], b["q"] if cfg.shared_query else b["q_lp"])
        if cfg.lp_encoder == "concat":
            return torch.cat([z_gt, z_lp], 1), None
        g = self.gate(z_gt, z_lp)
        return (1 - g)[..., None] * z_gt, g

    # --- embeddings -----------------------------------------------------------------------
    def embed_ctx(self, ctx, ctx_bdry):                    # (B, Fc, 12) -> (B, Fc, 12, d)
        e = self.tok(ctx)
        if self.cfg.ctx_pos_emb:
            Fc = ctx.shape[1]
            e = e + self.ctx_pos.weight[: Fc * SLOTS].view(1, Fc, SLOTS, -1)
        if self.cfg.boundary_marker:
            e = e + ctx_bdry[..., None].to(e.dtype) * self.marker
        return e

    def embed_tgt(self, tgt, copied):                      # (B, Ft, 12) -> (B, Ft, 12, d)
        e = self.tok(tgt)
        if self.cfg.pointer:
            e = e + copied[..., None].to(e.dtype) * self.copied
        return e

    def face_vectors(self, e):                             # (B, F, 12, d) -> (B, F, d)
        return self.shorten(e.flatten(-2))

    # --- pointer keys ---------------------------------------------------------------------
    def vertex_embed(self, trip):                          # (B, N, 3) tokens -> (B, N, d)
        return self.vert(self.tok(trip).flatten(-2))

    def ctx_keys(self, b, h_ctx):
        """Keys of the context candidates: the vertex's coordinates, its boundary marker and
        the mean face-level state of the context faces around it."""
        k = self.vertex_embed(b["cand"]) + self.key_ctx(torch.bmm(b["inc"].to(h_ctx.dtype), h_ctx))
        if self.cfg.boundary_marker:
            k = k + b["cand_bdry"][..., None].to(k.dtype) * self.marker
        return self.ptr_k(self.ln_key(k))

    def new_keys(self, trip, h_intro):
        """Keys of new target vertices: coordinates and the state of the face that made them."""
        return self.ptr_k(self.ln_key(self.vertex_embed(trip) + self.key_ctx(h_intro)))

    # --- full (teacher-forced) forward ----------------------------------------------------
    def forward(self, b: dict):
        """Logits (B, T, n_vocab + Nc + Nt) for every target token position (and [eos])."""
        cfg = self.cfg
        z, _ = self.condition(b)
        ctx, tgt = b["ctx"], b["tgt"]                      # (B, Fc, 12), (B, Ft1, 12)
        B, Fc, _ = ctx.shape
        Ft1 = tgt.shape[1]
        e_ctx = self.embed_ctx(ctx, b["ctx_bdry"])
        e_tgt = self.embed_tgt(tgt, b["copied"])
        # face level: [S_ctx] ctx [E_ctx] tgt (the [eos] block is never an input face)
        f_ctx = self.face_vectors(e_ctx)
        f_tgt = self.face_vectors(e_tgt[:, : Ft1 - 1]) + self.tgt_pos.weight[: Ft1 - 1]
        x = torch.cat([self.s_ctx.expand(B, 1, -1), f_ctx, self.e_ctx.expand(B, 1, -1), f_tgt], 1)
        Tf = x.shape[1]
        valid = torch.ones(B, Tf, dtype=torch.bool, device=x.device)
        valid[:, 1:Fc + 1] = b["ctx_valid"]
        mask = (torch.ones(Tf, Tf, dtype=torch.bool, device=x.device).tril()[None] & valid[:, None, :])[:, None]
        for blk in self.face_blocks:
            x = blk(x, mem=z, mask=mask)
        h = self.ln_face(x)                                # (B, Tf, d)
        # token level: block j is predicted from the face state before it (E_ctx for j = 0)
        h_prev = h[:, Fc + 1: Fc + 1 + Ft1]                # (B, Ft1, d)
        y = self.token_items(h_prev, e_tgt)                # (B, Ft1, 12, d)
        y = y.flatten(1, 2)
        if cfg.ctx_tokens:
            yc = self.token_items(h[:, :Fc], e_ctx).flatten(1, 2)
            y = torch.cat([yc, y], 1)
            tv = torch.cat([b["ctx_valid"].repeat_interleave(SLOTS, 1),
                            torch.ones(B, Ft1 * SLOTS, dtype=torch.bool, device=y.device)], 1)
            T = y.shape[1]
            tmask = (torch.ones(T, T, dtype=torch.bool, device=y.device).tril()[None] & tv[:, None, :])[:, None]
            for blk in self.token_blocks:
                y = blk(y, mask=tmask)
            y = y[:, Fc * SLOTS:]
        else:
            for blk in self.token_blocks:
                y = blk(y)
        y = self.ln_out(y)                                 # (B, T, d)
        logits = self.head(y)
        if not cfg.pointer:
            return logits
        # pointer scores at vertex starts; candidates: context vertices, then new target vertices
        keys = [self.ctx_keys(b, h[:, 1:Fc + 1])]
        avail = [b["cand_valid"][:, None, :].expand(B, Ft1, -1)]
        if b["new_tok"].shape[1]:
            h_intro = torch.gather(h, 1, (Fc + 2 + b["new_face"]).clamp(max=Tf - 1)[..., None].expand(-1, -1, h.shape[-1]))
            keys.append(self.new_keys(b["new_tok"], h_intro))
            j = torch.arange(Ft1, device=y.device)[None, :, None]
            avail.append(b["new_valid"][:, None, :] & (b["new_face"][:, None, :] < j))
        keys = torch.cat(keys, 1)                          # (B, Nc + Nt, d)
        avail = torch.cat(avail, 2)                        # (B, Ft1, Nc + Nt)
        q = self.ptr_q(y)
        s = torch.einsum("btd,bnd->btn", q, keys) / math.sqrt(q.shape[-1])
        s = s.view(B, Ft1, SLOTS, -1)
        ok = torch.zeros(SLOTS, dtype=torch.bool, device=y.device)
        ok[list(VSTART)] = True
        ok = ok[None, None, :, None] & avail[:, :, None, :]
        s = s.masked_fill(~ok, float("-inf")).view(B, Ft1 * SLOTS, -1)
        return torch.cat([logits, s.to(logits.dtype)], -1)

    def token_items(self, h_prev, e):
        """Token-level inputs of blocks: item s of block j carries the face state before the
        block (upsampled) and token s - 1 of the block (item 0: the face state alone), so that
        item s predicts token s and never sees it."""
        up = self.upsample(h_prev)[:, :, None, :]          # (B, F, 1, d)
        shifted = torch.cat([torch.zeros_like(e[:, :, :1]), e[:, :, :-1]], 2)
        return up + shifted + self.slot.weight

    # --- loss -----------------------------------------------------------------------------
    def loss(self, b: dict, reduction: str = "mean"):
        """Cross-entropy over the labelled tokens: their mean, or ("sum") the whole batch's
        negative log-likelihood."""
        logits = self.forward(b)
        return F.cross_entropy(logits.flatten(0, 1).float(), b["labels"].flatten(), ignore_index=-100,
                               reduction=reduction)
