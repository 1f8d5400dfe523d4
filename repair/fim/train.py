"""Training MeshFIM: AdamW, warm-up + cosine decay, gradient clipping, bf16 autocast, periodic
validation on the dev split, checkpoints that resume exactly (batch s is a pure function of
the seed and s, so a resumed run sees the very batches the uninterrupted one would have)."""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from configs import DataConfig, ModelConfig, TokenizerConfig, TrainConfig, load_preset
from polymesh.mesh import first_line

from .data import StepDataset, mesh_paths
from .model import MeshFIM


def to_torch(batch: dict, device) -> dict:
    return {k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v).to(device, non_blocking=True)
            for k, v in batch.items()}


def split_paths(data) -> tuple[list[Path], list[Path]]:
    """(train, validation) meshes: a manifest's `train` / `dev` rows, or for a plain folder
    every 20th mesh (sorted by name) held out for validation."""
    data = Path(data)
    manifest = data if data.suffix == ".csv" else (data / "manifest.csv" if (data / "manifest.csv").exists() else None)
    if manifest is None and data.is_dir() and (data.parent / "manifest.csv").exists() and data.name == "meshes":
        manifest = data.parent / "manifest.csv"
    if manifest is not None:
        return mesh_paths(manifest, "train"), mesh_paths(manifest, "dev")
    paths = mesh_paths(data)
    val = paths[::20] if len(paths) >= 20 else paths[:1]
    train = [p for p in paths if p not in set(val)] or paths
    return train, val


def lr_at(step: int, cfg: TrainConfig, total: int) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    t = min(1.0, (step - cfg.warmup) / max(1, total - cfg.warmup))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * t))


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig):
    decay = [p for n, p in model.named_parameters() if p.dim() >= 2 and "emb" not in n]
    other = [p for n, p in model.named_parameters() if not (p.dim() >= 2 and "emb" not in n)]
    return torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                              {"params": other, "weight_decay": 0.0}],
                             lr=cfg.lr, betas=tuple(cfg.betas))


def configs_to_dict(cfgs: dict) -> dict:
    return {k: v.to_dict() for k, v in cfgs.items()}


def configs_from_dict(d: dict) -> dict:
    return dict(model=ModelConfig(**d["model"]), data=DataConfig(**d["data"]),
                tokenizer=TokenizerConfig(**d["tokenizer"]),
                train=TrainConfig(**{**d["train"], "betas": tuple(d["train"]["betas"])}))


def save_checkpoint(path: Path, model, opt, step: int, cfgs: dict, extra: dict | None = None):
    """Atomic: written under a temporary name, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict() if opt is not None else None,
                "step": step, "configs": configs_to_dict(cfgs), "extra": extra or {}}, tmp)
    os.replace(tmp, path)


class WeightsError(ValueError):
    """A weights file that cannot be used; the message is one line."""


def load_checkpoint(path, device="cpu") -> tuple[MeshFIM, dict, dict]:
    """The model, its configs and the whole checkpoint; WeightsError (one line) for a missing
    file or anything that is not a MeshFIM checkpoint (nothing in it runs: weights_only)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"no such weights file: {path}")
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # torch's notes on pickle protocols: not the user's concern
            ck = torch.load(path, map_location=device, weights_only=True)
    except Exception:
        raise WeightsError(f"not a MeshFIM checkpoint: {path} (not a torch weights file, or one that holds "
                           f"more than weights)") from None
    try:
        cfgs = configs_from_dict(ck["configs"])
        model = MeshFIM(cfgs["model"]).to(device)
        model.load_state_dict(ck["model"])
    except Exception as exc:
        raise WeightsError(f"not a MeshFIM checkpoint: {path}: {type(exc).__name__}: "
                           f"{first_line(exc)[:200]}") from None
    return model, cfgs, ck


def export_weights(src, dst, half: bool = True) -> Path:
    """The shippable form of a checkpoint: weights only (no optimizer state), fp16 by default
    (half the bytes; a fp32 model loads them by rounding nothing further), with the step, the
    configs and the checkpoint's `extra` kept.  Written atomically."""
    ck = torch.load(src, map_location="cpu", weights_only=True)
    sd = {k: (v.half() if half and v.is_floating_point() else v) for k, v in ck["model"].items()}
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save({"model": sd, "opt": None, "step": ck["step"], "configs": ck["configs"],
                "extra": ck.get("extra", {})}, tmp)
    os.replace(tmp, dst)
    return dst


def validation_set(val_paths, cfgs: dict) -> StepDataset:
    """The dev batches a training run validates on (their own seed, the run's batch size)."""
    mcfg, tcfg = cfgs["model"], cfgs["train"]
    return StepDataset(val_paths, cfgs["tokenizer"], cfgs["data"], tcfg.batch, mcfg.n_queries,
                       mcfg.max_tgt_faces, seed=10 ** 6 + tcfg.seed, pointer=mcfg.pointer)


def use_bf16(cfg: TrainConfig, device) -> bool:
    if cfg.bf16 == "auto":
        return device.type == "cuda"
    return str(cfg.bf16).lower() == "true"


def count_tokens(batch: dict) -> int:
    """Sequence tokens of a batch: context and target blocks, the two sentinels and [eos]."""
    return int(batch["ctx_valid"].sum()) * 12 + int((batch["n_tgt"] * 12 + 3).sum())


@torch.no_grad()
def evaluate(model, batches, device, bf16: bool) -> float:
    model.eval()
    losses = []
    for b in batches:
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            losses.append(float(model.loss(to_torch(b, device))))
    model.train()
    return float(np.mean(losses))


def train(model_spec: str, data, steps: int | None = None, out="ckpt.pt", resume=None, log=None,
          device="cpu", progress=True, overrides: dict | None = None, stop_after: int | None = None,
          max_seconds: float | None = None) -> dict:
    """Train (or resume) and return the last step's record.  `overrides`: {"model": {...}, ...}
    (on resume only "train" settings and the tokenizer's face `order` apply: the model is the
    checkpoint's, and the order changes what it is taught, not its shape);
    `stop_after`: stop (with a checkpoint) after that many steps of this call, as if killed;
    `max_seconds`: stop (with a checkpoint) after the step that reaches this much time."""
    device = torch.device(device)
    if resume:
        model, cfgs, ck = load_checkpoint(resume, device)
        start = int(ck["step"])
        if (overrides or {}).get("train"):
            cfgs["train"] = cfgs["train"].override(**overrides["train"])
        if "order" in (overrides or {}).get("tokenizer", {}):
            cfgs["tokenizer"] = cfgs["tokenizer"].override(order=overrides["tokenizer"]["order"])
    else:
        cfgs = load_preset(model_spec)
        for k, v in (overrides or {}).items():
            cfgs[k] = cfgs[k].override(**v)
        cfgs["model"] = cfgs["model"].override(levels=cfgs["tokenizer"].levels,
                                               max_ctx_faces=cfgs["data"].max_ctx_faces)
        torch.manual_seed(cfgs["train"].seed)
        model = MeshFIM(cfgs["model"]).to(device)
        ck, start = None, 0
    tcfg: TrainConfig = cfgs["train"]
    if steps is not None and steps != tcfg.steps:
        tcfg = cfgs["train"] = tcfg.override(steps=steps)
    total = tcfg.steps
    opt = make_optimizer(model, tcfg)
    # resuming from shipped weights (`export_weights` keeps no optimizer state): AdamW starts
    # with empty moments, so the learning rate warms up again over `warmup` steps from `start`
    rewarm = ck is not None and not ck.get("opt")
    if ck is not None and not rewarm:
        opt.load_state_dict(ck["opt"])
    train_paths, val_paths = split_paths(data)
    mcfg = cfgs["model"]
    ds = StepDataset(train_paths, cfgs["tokenizer"], cfgs["data"], tcfg.batch, mcfg.n_queries,
                     mcfg.max_tgt_faces, seed=tcfg.seed, pointer=mcfg.pointer)
    val_ds = validation_set(val_paths, cfgs)
    val_batches = None
    loader = torch.utils.data.DataLoader(
        ds, batch_size=None, sampler=range(start, total if stop_after is None else min(total, start + stop_after)), num_workers=tcfg.workers,
        prefetch_factor=4 if tcfg.workers else None, persistent_workers=False)
    bf16 = use_bf16(tcfg, device)
    logf = open(log, "a") if log else None
    t0 = time.time()
    tok_sum = samp_sum = 0
    step = start
    last = {}
    model.train()
    try:
        for step, batch in enumerate(loader, start):
            lr = lr_at(step, tcfg, total)
            if rewarm:
                lr *= min(1.0, (step - start + 1) / tcfg.warmup)
            for g in opt.param_groups:
                g["lr"] = lr
            tb = to_torch(batch, device)
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
                loss = model.loss(tb)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip))
            opt.step()
            tok_sum += count_tokens(batch)
            samp_sum += len(batch["n_tgt"])
            el = time.time() - t0
            rec = {"step": step + 1, "loss": float(loss.detach()), "lr": opt.param_groups[0]["lr"],
                   "grad_norm": gnorm, "tokens_per_s": tok_sum / el, "samples_per_s": samp_sum / el,
                   "elapsed_s": el}
            done = step + 1
            if tcfg.eval_every and (done % tcfg.eval_every == 0 or done == total):
                if val_batches is None:
                    val_batches = [val_ds[i] for i in range(tcfg.eval_batches)]
                rec["val_loss"] = evaluate(model, val_batches, device, bf16)
            if logf:
                logf.write(json.dumps(rec) + "\n")
                logf.flush()
            if progress and (done % 10 == 0 or done == total or "val_loss" in rec):
                eta = (total - done) * el / max(1, done - start)
                msg = (f"\rstep {done}/{total} loss {rec['loss']:.3f}"
                       + (f" val {rec['val_loss']:.3f}" if "val_loss" in rec else "")
                       + f" | {rec['tokens_per_s']:.0f} tok/s {rec['samples_per_s']:.1f} samples/s"
                       + f" | ETA {eta / 60:.1f} min")
                print(msg, end="\n" if "val_loss" in rec else "", file=sys.stderr, flush=True)
            if tcfg.ckpt_every and done % tcfg.ckpt_every == 0 and out:
                save_checkpoint(out, model, opt, done, cfgs)
            last = rec
            if max_seconds is not None and el >= max_seconds:
                break
        step = done if last else start
    finally:
        if logf:
            logf.close()
    if out:
        save_checkpoint(out, model, opt, step, cfgs)
    if progress:
        print(file=sys.stderr)
    return last
