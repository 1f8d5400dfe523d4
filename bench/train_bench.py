"""Training throughput of a preset on this machine: tokens/s and samples/s of the optimizer
step (forward, backward, AdamW) on real training batches, with the context carried at the
face level only (the default) and with the token level run over the context too.

    .venv/bin/python -m bench.train_bench [--model tiny] [--steps 6] [--batches 4] [--bf16]

--bf16 runs each step under bf16 autocast (what train.bf16=true does), to see whether this
CPU has the native bf16 that makes it pay.

Batches are built first (in training the loader builds them in a worker process, in
parallel), so the figures are the model's cost.
"""
from __future__ import annotations

import argparse
import time

import torch

from configs import load_preset
from repair.fim.data import StepDataset, mesh_paths
from repair.fim.model import MeshFIM
from repair.fim.train import count_tokens, make_optimizer, to_torch


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--manifest", default="../shared/data/manifest.csv")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--bf16", action="store_true", help="bf16 autocast (train.bf16=true)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfgs = load_preset(args.model)
    mc, tc = cfgs["model"], cfgs["train"]
    ds = StepDataset(mesh_paths(args.manifest, "train"), cfgs["tokenizer"], cfgs["data"], tc.batch,
                     mc.n_queries, mc.max_tgt_faces)
    t = time.time()
    batches = [ds[i] for i in range(args.batches)]
    build = (time.time() - t) / args.batches
    print(f"preset {args.model}: batch {tc.batch}, {torch.get_num_threads()} torch threads, "
          f"{'bf16 autocast' if args.bf16 else 'fp32'}; "
          f"building one batch takes {build:.2f} s (in the loader's worker)")
    print("| context at | params (M) | s/step | tokens/s | samples/s |")
    print("|---|---|---|---|---|")
    for ctx_tokens in (False, True):
        torch.manual_seed(0)
        m = MeshFIM(mc.override(ctx_tokens=ctx_tokens))
        opt = make_optimizer(m, tc)
        tb = [to_torch(b, "cpu") for b in batches]
        times, toks, samples = [], 0, 0
        for i in range(args.steps + 1):
            b = tb[i % len(tb)]
            t = time.time()
            with torch.autocast(device_type="cpu", dtype=torch.bfloat16, enabled=args.bf16):
                loss = m.loss(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i:  # the first step warms up
                times.append(time.time() - t)
                toks += count_tokens(batches[i % len(tb)])
                samples += len(batches[i % len(tb)]["n_tgt"])
        el = sum(times)
        n = sum(p.numel() for p in m.parameters()) / 1e6
        where = "token + face level" if ctx_tokens else "face level only"
        print(f"| {where} | {n:.1f} | {el / len(times):.2f} | {toks / el:.0f} | {samples / el:.1f} |")


if __name__ == "__main__":
    main()
