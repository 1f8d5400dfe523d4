"""MeshFIM: tokenizer, training samples, network and training defaults.

Paper symbols: w (context rings, 3), delta (context augmentation, 0.002), the percolation
probability p ~ U(0.55, 0.85) on 30% of targets, the 1200-face target budget (paper scale),
d = 1536 / depth 24 / 16 heads (paper scale).  Everything else is ours and says so.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ._base import Overridable


@dataclass(frozen=True)
class TokenizerConfig(Overridable):
    bits: int = 8            # coordinate quantization (ours: chosen by bench/tokenizer_bench.py, docs/benchmarks.md)
    frame: str = "region"    # "region": the region's own bounding cube; "mesh": the whole mesh's unit sphere (paper)
    frame_margin: float = 0.05  # region frame: cube half-side = (1 + margin) * half the largest extent
    order: str = "sorted"    # target face order: "sorted" (paper: bottom to top, each face from its lowest
                             # vertex) or "front" (ours: an advancing front from the rim, each face starting
                             # with the front's lowest edge; closed and welded by construction)

    @property
    def levels(self) -> int:
        return 1 << self.bits


@dataclass(frozen=True)
class DataConfig(Overridable):
    w: int = 3                   # context = w BFS rings around the target (paper: 3)
    delta: float = 0.002         # context augmentation U(-delta, delta), unit-sphere frame (paper)
    percolation: float = 0.3     # share of targets grown by percolation (paper: 30%)
    p_min: float = 0.55          # percolation probability range (paper)
    p_max: float = 0.85
    min_faces: int = 3           # target face budget, drawn uniformly (paper: up to 1200)
    max_faces: int = 32
    max_ctx_faces: int = 160     # context truncated in BFS order beyond this (ours)
    n_points: int = 512          # points in P_gt and in P_lp (ours)
    samples_per_mesh: int = 4    # regions drawn from one loaded mesh (ours: amortizes parsing)


@dataclass(frozen=True)
class ModelConfig(Overridable):
    d: int = 256                 # face-level width
    d_tok: int = 128             # token-level width (the outer level of the hourglass)
    d_enc: int = 128             # point-cloud encoder width (the gate works at 2 d_enc)
    n_head: int = 4
    n_face_layers: int = 4       # hourglass middle: one position per face, cross-attends z_hat
    n_token_layers: int = 2      # hourglass outer level: one position per token
    n_enc_layers: int = 1        # Perceiver-IO self-attention blocks after the cross-attention
    n_queries: int = 64          # M, shared query positions q
    n_freqs: int = 8             # Fourier features of point and query positions
    max_ctx_faces: int = 160
    max_tgt_faces: int = 64
    levels: int = 256            # coordinate vocabulary = TokenizerConfig.levels
    # the five design choices of the paper, each switchable (ablation table)
    boundary_marker: bool = True
    ctx_pos_emb: bool = True
    lp_encoder: str = "gated"    # "gated" (paper), "concat" (naive token-axis concat), "off"
    shared_query: bool = True    # the lp branch reuses the gt query positions (paper)
    point_cloud: bool = True     # cross-attention to the reference at all
    # ours
    pointer: bool = True         # a vertex may be copied from the context / earlier target vertices
    ctx_tokens: bool = False     # also run the token level over context faces (False: face level only)


@dataclass(frozen=True)
class TrainConfig(Overridable):
    batch: int = 16
    lr: float = 1e-3
    min_lr: float = 1e-4
    warmup: int = 100
    steps: int = 40000
    weight_decay: float = 0.1
    betas: tuple = (0.9, 0.95)
    grad_clip: float = 1.0
    bf16: str = "auto"           # autocast: "auto" = on CUDA only (this EPYC has no native bf16:
                                 # a step 17x slower than fp32 on CPU, 51 s vs 3.0 s), "true", "false"
    eval_every: int = 500
    eval_batches: int = 8
    ckpt_every: int = 200
    seed: int = 0
    workers: int = 1             # data-loader processes (2 cores: one trains, one samples)


PRESETS = {
    "tiny": dict(
        model=ModelConfig(),
        data=DataConfig(),
        tokenizer=TokenizerConfig(),
        train=TrainConfig(),
    ),
    "paper": dict(
        model=ModelConfig(d=1536, d_tok=1536, d_enc=768, n_head=16, n_face_layers=20, n_token_layers=4, n_enc_layers=2,
                          n_queries=256, max_ctx_faces=1600, max_tgt_faces=1200),
        data=DataConfig(min_faces=8, max_faces=1200, max_ctx_faces=1600, n_points=8192),
        tokenizer=TokenizerConfig(bits=8, frame="mesh"),
        train=TrainConfig(batch=64, lr=2e-4, min_lr=2e-5, warmup=2000, steps=250000, workers=8),
    ),
}


def load_preset(name_or_file: str) -> dict:
    """'tiny', 'paper', or a JSON file {"base": "tiny", "model": {...}, "data": {...}, ...}."""
    if name_or_file in PRESETS:
        out = dict(PRESETS[name_or_file])
    else:
        path = Path(name_or_file)
        if not path.exists():
            raise KeyError(f"no preset or config file named {name_or_file!r} (presets: {', '.join(PRESETS)})")
        spec = json.loads(path.read_text())
        out = dict(PRESETS[spec.get("base", "tiny")])
        for key in ("model", "data", "tokenizer", "train"):
            if key in spec:
                out[key] = out[key].override(**spec[key])
    # one vocabulary, one set of sizes
    out["model"] = out["model"].override(levels=out["tokenizer"].levels,
                                         max_ctx_faces=out["data"].max_ctx_faces)
    return out
