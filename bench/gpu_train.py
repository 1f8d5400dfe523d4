"""A prepared GPU run: MeshFIM trained for at most a few minutes on CUDA from a checkpoint,
the new checkpoint and its exported weights written into a folder.  A GPU, when one is lent,
is there for minutes; this is the one script to run then.

    python -m bench.gpu_train --out OUT [--from CKPT] [--minutes 9] [--steps TOTAL] [--order front]
                              [--data ../shared/data/manifest.csv] [--device cuda]

`--from`: a training checkpoint (its optimizer state and step carry on) or shipped weights
(the default, `repair/weights/meshfim-tiny.pt`: the learning rate warms up again).  `--steps`:
the schedule's total (default: the checkpoint's step plus 20,000, so a few minutes stay on the
schedule's plateau).  `--order`: the target face order to train in from here (sorted, front;
default: the checkpoint's).  OUT gets `ckpt.pt` (resumable: `--from OUT/ckpt.pt` goes on),
`meshfim-tiny.pt` (fp16 weights, what `--weights` and the repository ship), `log.jsonl`
(one record per step) and `summary.json` (steps, seconds, last losses).  Tested on CPU with a
tiny step count (tests/test_gpu_train.py); the shipped weights change only when the benches
say the new ones are better.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--from", dest="start", type=Path, default=ROOT / "repair" / "weights" / "meshfim-tiny.pt")
    ap.add_argument("--minutes", type=float, default=9.0)
    ap.add_argument("--steps", type=int, help="the schedule's total steps (default: the start's + 20000)")
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "manifest.csv"))
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--workers", type=int, help="loader processes (default: the checkpoint's train.workers)")
    ap.add_argument("--order", choices=("sorted", "front"), help="face order (default: the checkpoint's)")
    args = ap.parse_args(argv)

    import torch

    import shutil

    from repair.fim.train import WeightsError, export_weights, load_checkpoint, train

    if args.device == "cuda" and not torch.cuda.is_available():
        print("gpu_train: no CUDA device here (--device cpu to try it on the CPU)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt = args.out / "ckpt.pt"
    try:
        model, cfgs, ck = load_checkpoint(args.start)
    except WeightsError as exc:
        print(f"gpu_train: {exc}", file=sys.stderr)
        return 2
    start = int(ck.get("step", 0))
    del model
    if args.start.resolve() != ckpt.resolve():
        shutil.copyfile(args.start, ckpt)          # resumed from, then overwritten as it trains
    total = args.steps or start + 20000
    t0 = time.time()
    overrides = {"train": {"workers": args.workers} if args.workers is not None else {},
                 "tokenizer": {"order": args.order} if args.order else {}}
    last = train("", args.data, steps=total, out=ckpt, resume=ckpt, log=args.out / "log.jsonl",
                 device=args.device, progress=True, max_seconds=60 * args.minutes, overrides=overrides)
    export_weights(ckpt, args.out / "meshfim-tiny.pt")
    end = torch.load(ckpt, map_location="cpu", weights_only=True)
    done = int(end["step"])
    summary = {"from": str(args.start), "start_step": start, "end_step": done, "total_steps": total,
               "seconds": round(time.time() - t0, 1), "device": args.device,
               "order": end["configs"]["tokenizer"].get("order", "sorted"),
               "last_loss": last.get("loss"), "last_val_loss": last.get("val_loss")}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
