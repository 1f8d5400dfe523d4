"""The overnight batch: Alg. 4 over a folder of meshes, on Ray (or in-process).

OUT/meshes/<rel>      every input, repaired or an unchanged byte copy (atomic writes)
OUT/records/<rel>.json  one record per finished mesh, written last: the resume marker
OUT/renders/<rel>/    before/after pictures of every repaired region
OUT/stats.json, OUT/stats.md, OUT/report.html   the paper's tables and the report

A run killed at any moment and started again resumes: a mesh with a record is done (neither
redone nor rewritten); a mesh without one is done again from its input, which is never
written.  Each mesh's seed comes from the batch seed and its name, so results do not depend
on scheduling, and Ray and in-process runs give identical meshes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from configs import DetectConfig, GateConfig, RegionConfig, RoundsConfig, SamplingConfig
from polymesh import MeshError, load, save
from polymesh.io import atomic_write_bytes

from .check import find_meshes, reference_for
from .progress import Progress
from .report import png_bytes, render_region, report_html
from .rounds import repair_mesh
from .stats import repair_stats, stats_markdown


def mesh_seed(seed: int, rel: str) -> int:
    h = hashlib.blake2b(f"{seed}:{rel}".encode(), digest_size=4).digest()
    return int.from_bytes(h, "little")


class Worker:
    """Holds the MeshFIM model (loaded once) and repairs meshes one at a time."""

    def __init__(self, weights: str | None, use_meshfim: bool, threads: int = 1,
                 sampling: SamplingConfig = SamplingConfig()):
        self.meshfim = None
        self.warning = None
        if use_meshfim:
            try:
                from repair.infill import MeshFIMRepairer
                self.meshfim = MeshFIMRepairer(weights, threads=threads, sampling=sampling)
            except FileNotFoundError as exc:
                self.warning = f"MeshFIM repairer off: {exc}"

    def run(self, job: dict) -> dict:
        return repair_one(job, self.meshfim, self.warning)


def _record_path(out: Path, rel: str) -> Path:
    return out / "records" / (rel + ".json")


def repair_one(job: dict, meshfim=None, warning: str | None = None) -> dict:
    """Repair one mesh and write its outputs; never raises (errors become the record)."""
    out, rel = Path(job["out"]), job["rel"]
    src = Path(job["mesh"])
    t0 = time.perf_counter()
    rec = {"name": rel, "status": "error", "error": None}
    dst = out / "meshes" / rel
    try:
        cfg = RoundsConfig(**job["rounds"]).override(seed=job["seed"])
        det_cfg = DetectConfig(**job["detect"])
        reg_cfg = RegionConfig(**job.get("region", {}))
        gate_cfg = GateConfig(**job["gate"])
        if job["ref"] is None:
            raise MeshError("no reference mesh found")
        try:
            mesh = load(src).validate()
        except MeshError as exc:
            raise MeshError(f"mesh: {exc}") from None
        try:
            ref = load(job["ref"]).validate()
        except MeshError as exc:
            raise MeshError(f"reference {Path(job['ref']).name}: {exc}") from None
        res = repair_mesh(mesh, ref, det_cfg, reg_cfg, gate_cfg, cfg, meshfim=meshfim)
        changed = res.faces_changed > 0 or res.faces_added > 0
        if changed and src.suffix.lower() in (".obj", ".ply"):
            save(res.mesh, dst)
        elif changed:   # other formats are written as OBJ beside the name
            dst = dst.with_suffix(".obj")
            save(res.mesh, dst)
        else:
            atomic_write_bytes(dst, src.read_bytes())
        rec.update(status=res.status, fixed_round=res.fixed_round, rounds=res.rounds,
                   faces_changed=res.faces_changed, faces_added=res.faces_added,
                   seconds=res.seconds, output=str(dst.relative_to(out)))
        if warning:
            rec["warning"] = warning
        if changed:
            rec["pictures"] = _pictures(out, rel, mesh, res)
    except MeshError as exc:
        rec["error"] = str(exc)
    except Exception as exc:  # one mesh must never stop the batch
        rec["error"] = f"internal error: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    if rec["status"] == "error" and src.is_file():
        try:
            atomic_write_bytes(dst, src.read_bytes())     # nothing lost: the input, unchanged
            rec["output"] = str(dst.relative_to(out))
        except OSError:
            pass
    rec.setdefault("seconds", {})["wall"] = round(time.perf_counter() - t0, 3)
    atomic_write_bytes(_record_path(out, rel), json.dumps(rec, indent=1).encode())
    return rec


def _pictures(out: Path, rel: str, before, res) -> list:
    """Before/after renders of each repaired region (input coordinates, camera on the region)."""
    pics = []
    try:
        from polymesh.transform import Similarity, used_vertices
        frame = Similarity.unit_sphere(used_vertices(before))
        b_u, a_u = frame.apply_mesh(before), frame.apply_mesh(res.mesh)
        n_b = b_u.face_normals()
        centers_b = b_u.face_centroids()
        k = 0
        for rd in res.rounds:
            for e in rd.get("regions", []):
                if not e.get("fixed_by"):
                    continue
                c = frame.apply(np.asarray(e["center"])[None])[0]
                near = np.linalg.norm(centers_b - c, axis=1)
                idx = np.argsort(near)[:max(1, e["target_faces"])]
                direction = n_b[idx].sum(0)
                if np.linalg.norm(direction) < 1e-9:
                    direction = c if np.linalg.norm(c) > 1e-9 else np.array([0.0, 0.0, 1.0])
                radius = max(float(near[idx].max()), 0.05)
                folder = out / "renders" / rel
                names = []
                for tag, m in (("before", b_u), ("after", a_u)):
                    pic = render_region(m, c, direction, radius)
                    p = folder / f"r{rd['round']}-{k}-{tag}.png"
                    atomic_write_bytes(p, png_bytes(pic))
                    names.append(str(p.relative_to(out)))
                pics.append({"caption": f"round {rd['round']}, {e['target_faces']} faces, {e['fixed_by']}",
                             "before": names[0], "after": names[1]})
                k += 1
    except Exception as exc:  # pictures are a courtesy: never lose a repair over them
        pics.append({"caption": f"no pictures: {type(exc).__name__}: {exc}", "before": "", "after": ""})
    return pics


def _ray_start(workers: int, address: str | None):
    """An embedded local Ray on loopback only (files in a scratch folder), or join `address`."""
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    scratch = None
    if address:
        try:
            ray.init(address=address, log_to_driver=False)
        except Exception as exc:   # auth, network: one line, not a traceback
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"cannot join the Ray cluster at {address}: {first}") from None
    else:
        scratch = tempfile.mkdtemp(prefix="meshfim-ray-")
        token = Path(scratch) / "auth_token"
        token.write_text(hashlib.blake2b(os.urandom(32)).hexdigest())
        os.environ.setdefault("RAY_AUTH_TOKEN_PATH", str(token))
        ray.init(num_cpus=workers, include_dashboard=False, _temp_dir=scratch, log_to_driver=False,
                 _node_ip_address="127.0.0.1", configure_logging=False)
    return ray, scratch


def repair_batch(meshes: Path, ref_dir: Path | None, out: Path, workers: int = 0, address: str | None = None,
                 rounds: RoundsConfig = RoundsConfig(), det_cfg: DetectConfig = DetectConfig(),
                 gate_cfg: GateConfig = GateConfig(), weights: str | None = None, use_meshfim: bool = True,
                 reg_cfg: RegionConfig = RegionConfig(),
                 progress: bool = True, ref: Path | None = None, sampling: SamplingConfig = SamplingConfig()) -> dict:
    meshes, out = Path(meshes), Path(out)
    if meshes.is_dir() and (out.resolve() == meshes.resolve() or meshes.resolve() in out.resolve().parents):
        raise ValueError("OUT must not be inside the input folder (the input is never written)")
    paths = find_meshes(meshes)
    root = meshes if meshes.is_dir() else meshes.parent
    jobs, records = [], {}
    for p in paths:
        rel = str(p.relative_to(root))
        rpath = _record_path(out, rel)
        if rpath.exists():
            try:
                records[rel] = json.loads(rpath.read_text())
                continue
            except (OSError, json.JSONDecodeError):
                pass          # a torn record cannot exist (atomic), but never trust it blindly
        refp = ref if ref is not None else (reference_for(Path(rel), ref_dir) if ref_dir else None)
        jobs.append({"mesh": str(p), "ref": str(refp) if refp else None, "rel": rel, "out": str(out),
                     "seed": mesh_seed(rounds.seed, rel), "rounds": asdict(rounds),
                     "detect": asdict(det_cfg), "region": asdict(reg_cfg), "gate": asdict(gate_cfg)})
    use = use_meshfim and "meshfim" in rounds.repairers
    bar = Progress(len(paths), "repair", stream=sys.stderr) if progress else None
    done_before = len(records)
    if bar and done_before:
        bar.update(done_before, note=f"{done_before} already done")

    def note():
        fixed = sum(1 for r in records.values() if r["status"] == "repaired")
        dam = sum(1 for r in records.values() if r["status"] in ("repaired", "broken"))
        return f"repaired {fixed}/{dam} damaged" if dam else ""

    if jobs and workers == 0:
        w = Worker(weights, use, sampling=sampling)
        for job in jobs:
            r = w.run(job)
            records[r["name"]] = r
            if bar:
                bar.update(1, note=note())
    elif jobs:
        ray, scratch = _ray_start(workers, address)
        try:
            Actor = ray.remote(num_cpus=1)(Worker)
            n = workers if not address else max(1, int(ray.cluster_resources().get("CPU", 1)))
            actors = [Actor.remote(weights, use, sampling=sampling) for _ in range(min(n, len(jobs)))]
            pool = ray.util.ActorPool(actors)
            for r in pool.map_unordered(lambda a, j: a.run.remote(j), jobs):
                records[r["name"]] = r
                if bar:
                    bar.update(1, note=note())
        finally:
            ray.shutdown()
            if scratch:
                shutil.rmtree(scratch, ignore_errors=True)
    if bar:
        bar.update(0, note=note())
        print(file=sys.stderr)
    ordered = [records[k] for k in sorted(records)]
    stats = repair_stats(ordered, rounds.T)
    md = stats_markdown(stats, ordered)
    atomic_write_bytes(out / "stats.json", json.dumps({"stats": stats, "meshes": ordered}, indent=1).encode())
    atomic_write_bytes(out / "stats.md", md.encode())
    pictures = {r["name"]: [(p["caption"], p["before"], p["after"]) for p in r.get("pictures", []) if p["before"]]
                for r in ordered}
    atomic_write_bytes(out / "report.html", report_html(stats, md, ordered, pictures).encode())
    return stats
