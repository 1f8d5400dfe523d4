"""The `meshfim` command."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def parse_settings(items: list[str]) -> dict:
    """NAME=VALUE items as {NAME: value}: true/false, an int, a float, else the string."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"--set expects NAME=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        low = v.lower()
        if low in ("true", "false"):
            out[k] = low == "true"
        else:
            try:
                out[k] = int(v)
            except ValueError:
                try:
                    out[k] = float(v)
                except ValueError:
                    out[k] = v          # a string setting: tokenizer.frame=mesh, model.lp_encoder=off
    return out


def grouped_settings(items: list[str], groups: tuple, bare: str | None = None) -> dict:
    """--set GROUP.NAME=VALUE items as {group: {NAME: value}} for each of `groups`; a NAME with
    no group goes to `bare` (when given).  ValueError names an item that fits no group."""
    out = {g: {} for g in groups}
    for item in items or []:
        key, eq, val = item.partition("=")
        group, _, name = key.partition(".")
        if not name and bare is not None:
            group, name = bare, key
        if not eq or group not in out or not name:
            expect = ", ".join(f"{g}.NAME=V" for g in groups) + (" or NAME=V" if bare else "")
            raise ValueError(f"--set expects {expect}, got {item!r}")
        out[group].update(parse_settings([f"{name}={val}"]))
    return out


def cmd_check(args) -> int:
    from configs import BatchConfig, DetectConfig, RegionConfig
    from .check import display_name, exit_code, junit_xml, run_check, summary, write_report
    from .safety import check_writable
    from polymesh.io import atomic_write_bytes

    meshes = Path(args.meshes)
    if meshes.is_dir() and args.ref is not None:
        print("meshfim check: --ref is for a single mesh file; use --ref-dir for a folder", file=sys.stderr)
        return 2
    if args.ref_dir is None and args.ref is None:
        print("meshfim check: give --ref-dir REFS (or --ref FILE for one mesh)", file=sys.stderr)
        return 2
    if not meshes.exists():
        print(f"meshfim check: no such file or folder: {meshes}", file=sys.stderr)
        return 2
    if args.workers < 0:
        print("meshfim check: --workers must be 0 or more (0 and 1: in this process)", file=sys.stderr)
        return 2
    try:
        groups = grouped_settings(args.set, ("detect", "batch"), bare="detect")
        det_cfg = DetectConfig().override(**groups["detect"])
        batch = BatchConfig().override(**groups["batch"])
        for path in [args.report] + ([args.junit] if args.junit else []):
            check_writable(Path(path), folder=False)
    except KeyError as exc:
        print(f"meshfim check: {exc.args[0]}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"meshfim check: {exc}", file=sys.stderr)
        return 2
    try:
        results = run_check(meshes, ref_dir=args.ref_dir, ref=args.ref, workers=args.workers,
                            det_cfg=det_cfg, reg_cfg=RegionConfig(), progress=not args.quiet, batch=batch)
    except KeyboardInterrupt:
        print("\nmeshfim check: interrupted; no report written", file=sys.stderr)
        return 130
    if not results:
        print(f"meshfim check: no meshes found under {meshes}", file=sys.stderr)
        return 2
    write_report(results, Path(args.report), det_cfg)
    if args.junit:
        atomic_write_bytes(Path(args.junit), junit_xml(results).encode())
    print(summary(results), file=sys.stderr)
    print(f"report: {display_name(args.report)}", file=sys.stderr)
    return exit_code(results)


def cmd_train(args) -> int:
    from repair.fim.train import train

    try:
        overrides = {g: kv for g, kv in grouped_settings(args.set, ("model", "data", "tokenizer", "train")).items()
                     if kv}
    except ValueError as exc:
        print(f"meshfim train: {exc}", file=sys.stderr)
        return 2
    if not Path(args.data).exists():
        print(f"meshfim train: no such folder or manifest: {args.data}", file=sys.stderr)
        return 2
    if args.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            print("meshfim train: --device cuda but no CUDA device is available", file=sys.stderr)
            return 2
    try:
        last = train(args.model, args.data, steps=args.steps, out=args.out, resume=args.resume,
                     log=args.log, device=args.device, progress=not args.quiet, overrides=overrides)
    except (KeyError, ValueError) as exc:
        print(f"meshfim train: {exc.args[0] if exc.args else exc}", file=sys.stderr)
        return 2
    print(f"checkpoint: {args.out} (step {last.get('step', '?')}, loss {last.get('loss', float('nan')):.3f})",
          file=sys.stderr)
    return 0


def cmd_export(args) -> int:
    from repair.fim.train import export_weights

    if not Path(args.checkpoint).is_file():
        print(f"meshfim export: no such checkpoint: {args.checkpoint}", file=sys.stderr)
        return 2
    out = export_weights(args.checkpoint, args.out, half=not args.fp32)
    print(f"weights: {out} ({out.stat().st_size / 2 ** 20:.1f} MiB)", file=sys.stderr)
    return 0


def cmd_repair(args) -> int:
    import os

    from configs import BatchConfig, DetectConfig, GateConfig, RegionConfig, RoundsConfig, SamplingConfig
    from .batch import Interrupted, repair_batch

    meshes = Path(args.meshes)
    if not meshes.exists():
        print(f"meshfim repair: no such file or folder: {meshes}", file=sys.stderr)
        return 2
    if args.ref_dir is None and args.ref is None:
        print("meshfim repair: give --ref-dir REFS (or --ref FILE for one mesh)", file=sys.stderr)
        return 2
    try:
        groups = grouped_settings(args.set, ("detect", "region", "gate", "rounds", "sampling", "batch"))
    except ValueError as exc:
        print(f"meshfim repair: {exc}", file=sys.stderr)
        return 2
    try:
        det_cfg = DetectConfig().override(**groups["detect"])
        reg_cfg = RegionConfig().override(**groups["region"])
        gate_cfg = GateConfig().override(**groups["gate"])
        sampling = SamplingConfig().override(**groups["sampling"])
        batch = BatchConfig().override(**groups["batch"])
        given = {k: v for k, v in (("T", args.rounds), ("seed", args.seed)) if v is not None}
        rounds = RoundsConfig().override(**given, **groups["rounds"])
        if args.repairers:
            rounds = rounds.override(repairers=tuple(args.repairers.split(",")))
    except KeyError as exc:
        print(f"meshfim repair: {exc.args[0]}", file=sys.stderr)
        return 2
    workers = (os.cpu_count() or 1) if args.workers is None else args.workers
    if workers < 0:
        print("meshfim repair: --workers must be 0 (in-process) or more", file=sys.stderr)
        return 2
    if rounds.T < 1:
        print("meshfim repair: --rounds must be at least 1", file=sys.stderr)
        return 2
    try:
        stats = repair_batch(meshes, Path(args.ref_dir) if args.ref_dir else None, Path(args.out),
                             workers=workers, address=args.address, rounds=rounds, det_cfg=det_cfg,
                             reg_cfg=reg_cfg, gate_cfg=gate_cfg, weights=args.weights, sampling=sampling,
                             progress=not args.quiet, batch=batch,
                             ref=Path(args.ref) if args.ref else None)
    except ValueError as exc:
        print(f"meshfim repair: {exc}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"meshfim repair: {exc}", file=sys.stderr)
        return 130
    print(f"{stats['total']} meshes: {stats['repaired']} repaired of {stats['initially_damaged']} damaged "
          f"({stats['repaired_pct_of_damaged']}%), {stats['never_damaged']} clean, {stats['errors']} errors; "
          f"{args.out}/stats.md, {args.out}/report.html", file=sys.stderr)
    return 2 if stats["errors"] else 0


def _face_ids(text: str) -> list[int]:
    """FACES.json's face ids: a JSON list of non-negative integers (not booleans)."""
    import json

    try:
        faces = json.loads(text)
    except RecursionError:
        raise ValueError("FACES.json is nested too deeply") from None
    except ValueError as exc:
        raise ValueError(f"FACES.json is not JSON: {exc}") from None
    if not (isinstance(faces, list) and faces
            and all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in faces)):
        raise ValueError("FACES.json must be a non-empty list of 0-based integer face ids")
    return faces


def cmd_infill(args) -> int:
    import time

    from polymesh import MeshError, load, save
    from repair.fim.train import WeightsError

    t0 = time.perf_counter()
    if args.samples < 1:
        print("meshfim infill: --samples must be at least 1", file=sys.stderr)
        return 2
    try:
        mesh = load(args.mesh).validate()
        ref = load(args.ref).validate()
        faces = _face_ids(Path(args.faces).read_text(errors="replace"))
        big = max(faces)
        if big >= mesh.n_faces:
            raise ValueError(f"face {big} does not exist (the mesh has {mesh.n_faces} faces)")
    except OSError as exc:
        print(f"meshfim infill: {exc.strerror or exc}: {exc.filename}", file=sys.stderr)
        return 2
    except (MeshError, ValueError) as exc:
        print(f"meshfim infill: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.resolve() in (Path(args.mesh).resolve(), Path(args.ref).resolve()):
        print("meshfim infill: --out must not be the input mesh or the reference", file=sys.stderr)
        return 2
    from .safety import check_writable
    from repair.infill import InfillError, MeshFIMRepairer, check_target, infill
    try:
        check_writable(out, folder=False)
        check_target(mesh, faces)           # before the model loads: a bad target fails fast
        rep = MeshFIMRepairer(args.weights)
        result, best = infill(mesh, faces, ref, rep, k=args.samples, seed=args.seed)
        if out.suffix.lower() == Path(args.mesh).suffix.lower():     # the input's file, its attributes kept
            from polymesh.attributes import carry
            from polymesh.io import atomic_write_bytes
            atomic_write_bytes(out, carry(Path(args.mesh).read_bytes(), out.suffix, mesh, result).data)
        else:
            save(result, out)
    except (InfillError, FileNotFoundError, MeshError, WeightsError, ValueError) as exc:
        print(f"meshfim infill: {exc}", file=sys.stderr)
        return 2
    print(f"faces in {len(set(faces))}, faces out {len(best.patch.faces)}, boundary vertices matched "
          f"{best.matched}/{best.boundary}, overflow {100 * best.overflow:.1f}%, "
          f"{time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def cmd_edit(args) -> int:
    from editor.server import THREE, Session, serve
    from polymesh import MeshError

    if not (THREE / "build" / "three.module.js").is_file():
        print("meshfim edit: three.js is not installed: run `npm install` in the project root", file=sys.stderr)
        return 2
    from repair.fim.train import WeightsError, load_checkpoint
    if not 0 <= args.port <= 65535:
        print("meshfim edit: --port must be 0..65535", file=sys.stderr)
        return 2
    try:
        if args.weights is not None:
            load_checkpoint(args.weights)      # a bad --weights fails now, not at the first regenerate
        session = Session(Path(args.mesh), Path(args.ref), weights=args.weights)
        srv = serve(session, args.port)
    except (OSError, MeshError, WeightsError) as exc:
        print(f"meshfim edit: {exc}", file=sys.stderr)
        return 2
    print(f"meshfim edit: {srv.url}  (Ctrl+C to stop)", file=sys.stderr, flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0


def build_parser() -> argparse.ArgumentParser:
    from configs import RoundsConfig

    rounds = RoundsConfig()         # the defaults the help names
    p = argparse.ArgumentParser(prog="meshfim", description="Local low-poly mesh repair with MeshFIM.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="detect defects (Alg. 1 + 2) for CI; exit 0 clean, 1 defective, 2 error",
                       epilog="exit codes: 0 every mesh clean, 1 some mesh defective, 2 some mesh or argument could "
                              "not be used (each such mesh is one line in the report; the others are checked), "
                              "130 interrupted")
    c.add_argument("meshes", help="a folder of meshes (searched recursively) or one mesh file")
    c.add_argument("--ref-dir", help="folder of references: REFS/<name>.<any supported extension>")
    c.add_argument("--ref", help="the reference of a single mesh file")
    c.add_argument("--report", default="report.json", help="machine-readable report (JSON)")
    c.add_argument("--junit", help="also write a JUnit XML file (one test case per mesh)")
    c.add_argument("--workers", type=int, default=1, help="processes checking meshes in parallel")
    c.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override a detection setting of configs/detection.py, e.g. --set coverage=false")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_check)

    r = sub.add_parser("repair", help="the batch: detect, regenerate, gate and merge, up to T rounds per mesh",
                       epilog="exit codes: 0 every mesh processed (repaired, still broken or clean: see stats.md), "
                              "2 some mesh could not be processed (its record says why; its input is copied "
                              "through; the others run) or a bad argument (nothing done), 130 interrupted "
                              "(the same command resumes)")
    r.add_argument("meshes", help="a folder of meshes (searched recursively) or one mesh file")
    r.add_argument("--ref-dir", help="folder of references: REFS/<name>.<any supported extension>")
    r.add_argument("--ref", help="the reference of a single mesh file")
    r.add_argument("--out", required=True, help="output folder (meshes/, stats.json, stats.md, report.html)")
    r.add_argument("--rounds", type=int, help=f"max rounds T (rounds.T, default {rounds.T} as in the paper)")
    r.add_argument("--workers", type=int, help="Ray workers (default: all cores); 0 = in-process")
    r.add_argument("--address", help="join an existing Ray cluster at this address")
    r.add_argument("--weights", help="MeshFIM checkpoint (default: the shipped one)")
    r.add_argument("--repairers", help=f"comma-separated order (rounds.repairers, default {','.join(rounds.repairers)})")
    r.add_argument("--seed", type=int, help=f"MeshFIM's sampling seed (rounds.seed, default {rounds.seed})")
    r.add_argument("--set", action="append", metavar="GROUP.NAME=VALUE",
                   help="override a setting: detect.*, region.*, gate.*, rounds.*, sampling.* (MeshFIM's decoding), "
                        "e.g. --set sampling.face_retries=0")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_repair)

    i = sub.add_parser("infill", help="regenerate a set of faces with MeshFIM",
                       epilog="exit codes: 0 the edited mesh written, 2 a bad input or argument (nothing written)")
    i.add_argument("mesh")
    i.add_argument("--ref", required=True, help="the reference (dense) mesh")
    i.add_argument("--faces", required=True, help="JSON list of 0-based face ids (the file's face order)")
    i.add_argument("--out", required=True, help="the edited mesh (OBJ or PLY)")
    i.add_argument("--samples", type=int, default=8, help="K candidates; the best by the stated score is kept")
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--weights", help="checkpoint (default: the shipped one)")
    i.set_defaults(func=cmd_infill)

    e = sub.add_parser("edit", help="the brush editor in the browser (a local server on 127.0.0.1)",
                       epilog="exit codes: 0 stopped with Ctrl+C, 2 a bad input or argument")
    e.add_argument("mesh")
    e.add_argument("--ref", required=True, help="the reference (dense) mesh")
    e.add_argument("--port", type=int, default=0, help="port (default: a free one)")
    e.add_argument("--weights", help="MeshFIM checkpoint (default: the shipped one)")
    e.set_defaults(func=cmd_edit)

    t = sub.add_parser("train", help="train MeshFIM on a folder of meshes or a manifest CSV",
                       epilog="exit codes: 0 trained, 2 a bad input or argument, 130 interrupted (--resume continues)")
    t.add_argument("--model", default="tiny", help="preset (tiny, paper) or a JSON config file")
    t.add_argument("--data", required=True, help="a folder of meshes (recursive) or a manifest CSV with a split column")
    t.add_argument("--steps", type=int, help="total optimizer steps (default: the preset's)")
    t.add_argument("--out", default="ckpt.pt", help="checkpoint to write (atomically, periodically)")
    t.add_argument("--resume", help="continue from this checkpoint (its configs win)")
    t.add_argument("--log", help="append one JSON object per step to this file")
    t.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    t.add_argument("--set", action="append", metavar="GROUP.NAME=VALUE",
                   help="override a setting of configs/model.py, e.g. --set model.pointer=false")
    t.add_argument("--quiet", action="store_true", help="no progress line")
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("export", help="a checkpoint's weights only, fp16, for shipping or --weights",
                       epilog="exit codes: 0 written, 2 a bad input or argument")
    x.add_argument("checkpoint")
    x.add_argument("out")
    x.add_argument("--fp32", action="store_true", help="keep fp32 weights")
    x.set_defaults(func=cmd_export)
    return p


def main(argv=None) -> int:
    """Every failure is one line on stderr and an exit code, never a traceback (set
    MESHFIM_TRACEBACK=1 to see one for an internal error)."""
    import os

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"\nmeshfim {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:
        print(f"meshfim {args.command}: {exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else ""),
              file=sys.stderr)
        return 2
    except Exception as exc:
        if os.environ.get("MESHFIM_TRACEBACK"):
            raise
        from polymesh.mesh import first_line
        print(f"meshfim {args.command}: internal error: {type(exc).__name__}: {first_line(exc)} "
              f"(MESHFIM_TRACEBACK=1 shows where)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
