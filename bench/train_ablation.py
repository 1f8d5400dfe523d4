"""Training choices measured one at a time on the same budget.

Each variant is the `tiny` preset with one model switch changed, trained from scratch by
`meshfim train` for the same number of steps on the same batches (batch s is a pure function
of the seed and s, and no switch below changes which regions are drawn):

- full: the shipped design (pointer, point cloud with the gated low-poly encoder);
- no pointer: every vertex spelled out as three coordinate tokens (`model.pointer=false`);
- no low-poly encoder: the reference's point cloud only, no P_lp branch (`model.lp_encoder=off`);
- no point cloud: no cross-attention to any point cloud (`model.point_cloud=false`).

The training's own validation loss is a mean over predicted tokens, and the pointer changes
which tokens are predicted (a copied vertex is one choice instead of three tokens), so it does
not compare across the pointer switch.  This script also reports what does: the negative
log-likelihood of each dev target's whole face sequence ([eos] included) per target face, in
nats, on the same dev regions for every variant.  The region-level figures (PMR, A-VMR,
Chamfer, overflow) come from `bench.infill_bench --compare LABEL=CKPT`, printed at the end.

    .venv/bin/python -m bench.train_ablation --steps 2000 --out bench_out/ablation [--batches 32]

A checkpoint already at the step count is not trained again (a shorter one is resumed), so a
run interrupted between variants continues where it stopped.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

VARIANTS = {
    "full": [],
    "no pointer": ["model.pointer=false"],
    "no low-poly encoder": ["model.lp_encoder=off"],
    "no point cloud": ["model.point_cloud=false"],
}


def slug(label: str) -> str:
    return label.replace(" ", "_").replace("-", "_")


def ckpt_step(path: Path) -> int:
    if not path.exists():
        return -1
    return int(torch.load(path, map_location="cpu", weights_only=True)["step"])


def train_variant(label: str, sets: list[str], steps: int, out: Path, data: str) -> float:
    """Train (or finish) one variant; the seconds spent in this call."""
    ck = out / f"{slug(label)}.pt"
    done = ckpt_step(ck)
    if done >= steps:
        return 0.0
    cmd = [sys.executable, "-m", "pipeline.cli", "train", "--model", "tiny", "--data", data, "--steps", str(steps),
           "--out", str(ck), "--log", str(out / f"{slug(label)}.jsonl"), "--quiet"]
    cmd += ["--resume", str(ck)] if done >= 0 else [a for s in sets for a in ("--set", s)]
    t = time.time()
    subprocess.run(cmd, check=True)
    return time.time() - t


@torch.no_grad()
def nats_per_face(model, batches) -> float:
    """Sum over dev targets of -log p(target's face sequence and [eos]), over their faces."""
    from repair.fim.train import to_torch

    model.eval()
    total, faces = 0.0, 0
    for b in batches:
        total += float(model.loss(to_torch(b, "cpu"), reduction="sum"))
        faces += int(b["n_tgt"].sum())
    return total / faces


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--out", default="bench_out/ablation")
    ap.add_argument("--batches", type=int, default=32, help="dev batches of 16 regions for the likelihood")
    ap.add_argument("--only", action="append", default=[], help="a variant label (repeatable; default all)")
    ap.add_argument("--also", action="append", default=[], metavar="LABEL=CKPT",
                    help="another checkpoint in the likelihood table, e.g. the shipped weights (repeatable)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    variants = {k: v for k, v in VARIANTS.items() if not args.only or k in args.only}
    for label, sets in variants.items():
        s = train_variant(label, sets, args.steps, out, args.data)
        if s:
            print(f"{label}: trained in {s / 60:.1f} min", flush=True)

    from repair.fim.train import load_checkpoint, split_paths, validation_set

    _, val_paths = split_paths(args.data)
    print(f"\n{args.steps} steps each, the same batches; likelihood on {args.batches} dev batches "
          "(the training's validation regions)\n")
    print("| variant | parameters | train loss (last 100 steps) | val loss (per predicted token) "
          "| nats per target face | minutes |")
    print("|---|---|---|---|---|---|")
    also = dict(item.split("=", 1) for item in args.also)
    for label in [*variants, *also]:
        ck = Path(also[label]) if label in also else out / f"{slug(label)}.pt"
        model, cfgs, meta = load_checkpoint(ck)
        ds = validation_set(val_paths, cfgs)     # the regions the training validated on
        npf = nats_per_face(model, [ds[i] for i in range(args.batches)])
        n_par = sum(p.numel() for p in model.parameters())
        log = out / f"{slug(label)}.jsonl"
        if label in also or not log.exists():        # no training log here: the likelihood only
            print(f"| {label} (step {meta['step']}) | {n_par / 1e6:.2f}M | | | {npf:.3f} | |", flush=True)
            continue
        rows = [json.loads(x) for x in log.read_text().splitlines() if x.strip()]
        val = [r for r in rows if "val_loss" in r]
        # elapsed_s restarts with each (resumed) call: sum each call's last record
        mins = sum(a["elapsed_s"] for a, b in zip(rows, rows[1:] + [None])
                   if b is None or b["elapsed_s"] < a["elapsed_s"]) / 60
        print(f"| {label} | {n_par / 1e6:.2f}M | {np.mean([r['loss'] for r in rows[-100:]]):.3f} "
              f"| {val[-1]['val_loss'] if val else float('nan'):.3f} | {npf:.3f} | {mins:.1f} |", flush=True)
    cmp = " ".join([f"--compare '{label}={out / (slug(label) + '.pt')}'" for label in variants if label != "full"]
                   + [f"--compare '{label}={ck}'" for label, ck in also.items()])
    print(f"\nregion figures: .venv/bin/python -m bench.infill_bench --meshes 8 --weights {out / 'full.pt'} {cmp}")


if __name__ == "__main__":
    main()
