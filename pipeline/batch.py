"""The overnight batch: Alg. 4 over a folder of meshes, on Ray (or in-process).

OUT/meshes/<rel>        every input, repaired or an unchanged byte copy, in the input's format
OUT/records/<rel>.json  one record per finished mesh, written last: the resume marker
OUT/renders/<rel>/      before/after pictures of every repaired region
OUT/stats.json, OUT/stats.md, OUT/report.html   the paper's tables and the report

Only the driver touches files.  It reads each mesh and its reference and hands their bytes to
a worker (a reference that several meshes share goes into Ray's object store once, and leaves
it when no mesh still to run needs it); the worker returns the output's bytes, the record and
the pictures, and the driver writes them, atomically.  So workers on other nodes need no shared
filesystem, and at most one mesh per worker is in flight, whatever the folder's size.

Nothing lost:
- OUT is refused when anything the batch writes would be, or lie inside, an input or a
  reference or their folders (symlinks resolved, hard links compared by inode).
- A mesh past its time or memory limit (`BatchConfig`), or whose worker process died on each of
  its tries (`BatchConfig.worker_retries`), is recorded as an error with its input copied
  through; the batch goes on and writes its stats and report.
- A run killed at any moment and started again resumes: a mesh whose record was made with the
  same settings and the same input and reference bytes (the record's `made_with`), and whose
  output is there, is done; every other mesh is done again from its input.  Each mesh's seed
  comes from the batch seed and its name, so results do not depend on scheduling, and Ray and
  in-process runs give identical meshes.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections import Counter, deque
from dataclasses import asdict
from pathlib import Path

import numpy as np

from configs import BatchConfig, DetectConfig, GateConfig, RegionConfig, RoundsConfig, SamplingConfig
from polymesh import MeshError
from polymesh.attributes import carry
from polymesh.io import atomic_write_bytes, load_bytes
from polymesh.mesh import first_line

from .check import display_name, find_meshes, reference_for
from .limits import MeshMemory, MeshTimeout, mesh_limits
from .progress import Progress
from .report import png_bytes, render_region, report_html
from .rounds import repair_mesh
from .safety import check_writable, refuse_overlap
from .scratch import clean_stale, make_scratch
from .stats import repair_stats, stats_markdown

VERSION = "meshfim 0.1.0 batch 2"     # part of every record's `made_with`: bump when outputs change


class Interrupted(Exception):
    """Ctrl+C during a batch: `done` of `total` meshes have their records."""

    def __init__(self, done: int, total: int):
        super().__init__(f"interrupted: {done} of {total} meshes done; the same command resumes")
        self.done, self.total = done, total


def mesh_seed(seed: int, rel: str) -> int:
    h = hashlib.blake2b(f"{seed}:".encode() + os.fsencode(rel), digest_size=4).digest()
    return int.from_bytes(h, "little")


def digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


class Worker:
    """Holds the MeshFIM model (loaded once) and repairs meshes one at a time."""

    def __init__(self, weights: str | None, use_meshfim: bool, threads: int = 1,
                 sampling: SamplingConfig = SamplingConfig()):
        self.meshfim = None
        self.warning = None
        if use_meshfim:
            from repair.fim.train import WeightsError
            try:
                from repair.infill import MeshFIMRepairer
                self.meshfim = MeshFIMRepairer(weights, threads=threads, sampling=sampling)
            except (FileNotFoundError, WeightsError) as exc:
                self.warning = f"MeshFIM repairer off: {exc}"

    def pid(self) -> int:
        return os.getpid()

    def run(self, job: dict, mesh_data: bytes, ref_data: bytes | None) -> dict:
        res = repair_one(job, mesh_data, ref_data, self.meshfim, self.warning)
        res["record"]["node"] = _node()
        return res


def _node() -> str:
    """The Ray node this runs on (its id), or "local" outside Ray."""
    try:
        ray = sys.modules.get("ray")          # imported only where Ray runs this
        if ray is not None and ray.is_initialized():
            return ray.get_runtime_context().get_node_id()
    except Exception:         # no Ray, or not inside a worker: in-process
        pass
    return "local"


def _record_path(out: Path, rel: str) -> Path:
    return out / "records" / (rel + ".json")


def _output_rel(rel: str) -> str:
    return "meshes/" + rel


def repair_one(job: dict, mesh_data: bytes, ref_data: bytes | None, meshfim=None,
               warning: str | None = None) -> dict:
    """Repair one mesh from its file's bytes: {"record": ..., "files": {path under OUT: bytes}}.
    Writes nothing and never raises: every failure is the record's one-line error, and its
    output is then the input, unchanged."""
    rel = job["rel"]
    ext = Path(rel).suffix
    t0 = time.perf_counter()
    rec = {"name": rel, "status": "error", "error": None}
    files: dict[str, bytes] = {}
    try:
        cfg = RoundsConfig(**job["rounds"]).override(seed=job["seed"])
        det_cfg = DetectConfig(**job["detect"])
        reg_cfg = RegionConfig(**job["region"])
        gate_cfg = GateConfig(**job["gate"])
        limits = BatchConfig(**job["batch"])
        with mesh_limits(limits.mesh_seconds, limits.memory_bytes):
            if ref_data is None:
                raise MeshError("no reference mesh found")
            try:
                mesh = load_bytes(mesh_data, ext).validate()
            except MeshError as exc:
                raise MeshError(f"mesh: {exc}") from None
            try:
                ref = load_bytes(ref_data, Path(job["ref"]).suffix).validate()
            except MeshError as exc:
                raise MeshError(f"reference {display_name(Path(job['ref']).name)}: {exc}") from None
            res = repair_mesh(mesh, ref, det_cfg, reg_cfg, gate_cfg, cfg, meshfim=meshfim)
            changed = res.faces_changed > 0 or res.faces_added > 0
            if changed:      # in the input's file, what it carries beside the geometry kept
                carried = carry(mesh_data, ext, mesh, res.mesh)
                files[_output_rel(rel)] = carried.data
                rec.update(carried.notes())
            else:
                files[_output_rel(rel)] = mesh_data
            rec.update(status=res.status, fixed_round=res.fixed_round, rounds=res.rounds,
                       faces_changed=res.faces_changed, faces_added=res.faces_added,
                       faces_in=mesh.n_faces, faces_out=res.mesh.n_faces,
                       seconds=res.seconds, output=_output_rel(rel))
            if warning:
                rec["warning"] = warning
            if changed:
                rec["pictures"], pics = _pictures(rel, mesh, res)
                files.update(pics)
    except (MeshError, MeshTimeout, MeshMemory) as exc:
        rec["error"] = str(exc)
    except Exception as exc:  # one mesh must never stop the batch
        rec["error"] = f"internal error: {type(exc).__name__}: {first_line(exc)}"
    if rec["status"] == "error":
        return error_result(job, mesh_data, rec["error"], time.perf_counter() - t0)
    rec.setdefault("seconds", {})["wall"] = round(time.perf_counter() - t0, 3)
    rec["made_with"] = job["made_with"]
    return {"record": rec, "files": files}


def error_result(job: dict, mesh_data: bytes | None, error: str, seconds: float = 0.0) -> dict:
    """A mesh that could not be repaired: its one-line error, and its input copied through."""
    rel = job["rel"]
    rec = {"name": rel, "status": "error", "error": error, "seconds": {"wall": round(seconds, 3)},
           "made_with": job["made_with"]}
    files = {}
    if mesh_data is not None:
        files[_output_rel(rel)] = mesh_data
        rec["output"] = _output_rel(rel)
    return {"record": rec, "files": files}


def _pictures(rel: str, before, res) -> tuple[list, dict]:
    """Before/after renders of each repaired region (input coordinates, camera on the region):
    (their captions and paths under OUT, {path: PNG bytes})."""
    pics, files = [], {}
    try:
        from polymesh.transform import Similarity, used_vertices
        frame = Similarity.unit_sphere(used_vertices(before))
        b_u, a_u = frame.apply_mesh(before), frame.apply_mesh(res.mesh)
        n_b = b_u.face_normals()
        centers_b = b_u.face_centroids()
        # blue: the input faces the repair took away, and the faces it made (a face a patch
        # put back as it was, as a fill keeps its target, is neither)
        key = lambda m: [tuple(f[f >= 0].tolist()) for f in m.faces]      # noqa: E731
        had, has = key(before), key(res.mesh)
        had_set, has_set = set(had), set(has)
        new = np.flatnonzero([f not in had_set for f in has])
        removed = np.flatnonzero([f not in has_set for f in had])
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
                names = []
                for tag, m, mark in (("before", b_u, removed), ("after", a_u, new)):
                    name = f"renders/{rel}/r{rd['round']}-{k}-{tag}.png"
                    files[name] = png_bytes(render_region(m, c, direction, radius, highlight=mark))
                    names.append(name)
                pics.append({"caption": f"round {rd['round']}, {e['target_faces']} faces, {e['fixed_by']}",
                             "before": names[0], "after": names[1]})
                k += 1
    except Exception as exc:  # pictures are a courtesy: never lose a repair over them
        pics.append({"caption": f"no pictures: {type(exc).__name__}: {exc}", "before": "", "after": ""})
    return pics, files


def write_result(out: Path, res: dict) -> None:
    """The driver's half of a mesh: its files, then its record (the resume marker), each atomic."""
    rel = res["record"]["name"]
    renders = out / "renders" / rel
    if renders.is_dir():
        shutil.rmtree(renders)          # pictures of an earlier run with other settings
    root = out.resolve()
    for name, data in res["files"].items():
        path = out / name
        if root not in path.resolve().parents:
            raise ValueError(f"a worker's file {name!r} lies outside OUT")
        atomic_write_bytes(path, data)
    atomic_write_bytes(_record_path(out, rel), json.dumps(res["record"], indent=1).encode())


def _ray_start(workers: int, address: str | None):
    """An embedded local Ray on loopback only (files in a scratch folder), or join `address`.
    Ray reads RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when it is first imported: set before that."""
    scratch = None
    if not address or address.rsplit(":", 1)[0] in ("127.0.0.1", "localhost"):
        # on loopback only (a cluster on this machine's loopback: find our node there, not on
        # the machine's outward address)
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    if address:
        try:
            ray.init(address=address, log_to_driver=False)
        except Exception as exc:   # auth, network: one line, not a traceback
            raise ValueError(f"cannot join the Ray cluster at {address}: "
                             f"{first_line(exc) or type(exc).__name__}") from None
    else:
        clean_stale()
        scratch = make_scratch()
        token = scratch / "auth_token"
        token.write_text(hashlib.blake2b(os.urandom(32)).hexdigest())
        os.environ["RAY_AUTH_TOKEN_PATH"] = str(token)    # this run's own; _run_on_ray puts it back
        ray.init(num_cpus=workers, include_dashboard=False, _temp_dir=str(scratch), log_to_driver=False,
                 _node_ip_address="127.0.0.1", configure_logging=False)
    return ray, scratch


def settings_of(rounds: RoundsConfig, det_cfg: DetectConfig, reg_cfg: RegionConfig, gate_cfg: GateConfig,
                sampling: SamplingConfig, batch: BatchConfig, weights: str | None, use_meshfim: bool) -> dict:
    """Everything a mesh's output depends on besides its input: the record's `made_with` hashes it."""
    w = None
    if use_meshfim:
        from repair.infill import DEFAULT_WEIGHTS
        path = Path(weights) if weights else DEFAULT_WEIGHTS
        w = digest(path.read_bytes()) if path.is_file() else "missing"
    return {"version": VERSION, "rounds": asdict(rounds), "detect": asdict(det_cfg), "region": asdict(reg_cfg),
            "gate": asdict(gate_cfg), "sampling": asdict(sampling) if use_meshfim else None,
            "batch": asdict(batch), "weights": w}


def _load_record(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None           # a torn record cannot exist (atomic), but never trust one blindly


def repair_batch(meshes: Path, ref_dir: Path | None, out: Path, workers: int = 0, address: str | None = None,
                 rounds: RoundsConfig = RoundsConfig(), det_cfg: DetectConfig = DetectConfig(),
                 gate_cfg: GateConfig = GateConfig(), weights: str | None = None, use_meshfim: bool = True,
                 reg_cfg: RegionConfig = RegionConfig(), progress: bool = True, ref: Path | None = None,
                 sampling: SamplingConfig = SamplingConfig(), batch: BatchConfig = BatchConfig()) -> dict:
    """Repair every mesh under `meshes`; ValueError (one line) for what must stop it before any
    work, Interrupted on Ctrl+C.  Returns the stats."""
    meshes, out = Path(meshes), Path(out)
    paths = find_meshes(meshes)
    root = meshes if meshes.is_dir() else meshes.parent
    plan = []
    for p in paths:
        rel = p.relative_to(root).as_posix()
        refp = Path(ref) if ref is not None else (reference_for(Path(rel), Path(ref_dir)) if ref_dir else None)
        plan.append((rel, p, refp if refp is not None and refp.is_file() else None))
    refuse_overlap(out, [p for _, p, _ in plan] + [r for _, _, r in plan if r is not None],
                   [meshes if meshes.is_dir() else None, Path(ref_dir) if ref_dir else None],
                   [f for rel, _, _ in plan for f in (_output_rel(rel), f"records/{rel}.json", f"renders/{rel}")]
                   + ["stats.json", "stats.md", "report.html"])
    use = use_meshfim and "meshfim" in rounds.repairers
    if use and weights is not None:
        from repair.fim.train import WeightsError, load_checkpoint
        try:
            load_checkpoint(weights)
        except WeightsError as exc:
            raise ValueError(f"--weights: {exc}") from None
    check_writable(out)
    settings = settings_of(rounds, det_cfg, reg_cfg, gate_cfg, sampling, batch, weights, use)
    base = json.dumps(settings, sort_keys=True, default=str)

    ref_digests: dict = {}
    jobs, records = [], {}
    configs = {"rounds": asdict(rounds), "detect": asdict(det_cfg), "region": asdict(reg_cfg),
               "gate": asdict(gate_cfg), "batch": asdict(batch)}
    for rel, p, refp in plan:
        try:
            mesh_d = digest(p.read_bytes())
            if refp is not None and refp not in ref_digests:
                ref_digests[refp] = digest(refp.read_bytes())
        except OSError as exc:
            mesh_d = f"unreadable: {exc.strerror}"
        made_with = digest(f"{base}|{mesh_d}|{ref_digests.get(refp)}".encode())
        rec = _load_record(_record_path(out, rel))
        if (rec is not None and rec.get("made_with") == made_with
                and (rec.get("output") is None or (out / rec["output"]).is_file())):
            records[rel] = rec
            continue
        jobs.append({"mesh": str(p), "ref": str(refp) if refp else None, "rel": rel, "made_with": made_with,
                     "seed": mesh_seed(rounds.seed, rel), **configs})     # one set of config dicts for all

    bar = Progress(len(paths), "repair", stream=sys.stderr) if progress else None
    if bar and records:
        bar.update(len(records), note=f"{len(records)} already done")

    tally = Counter(r["status"] for r in records.values())     # kept as meshes finish: flat per update

    def note():
        dam = tally["repaired"] + tally["broken"]
        return f"repaired {tally['repaired']}/{dam} damaged" if dam else ""

    def finish(res: dict):
        write_result(out, res)
        records[res["record"]["name"]] = res["record"]
        tally[res["record"]["status"]] += 1
        if bar:
            bar.update(1, note=note())

    try:
        if jobs and workers == 0:
            w = Worker(weights, use, sampling=sampling)
            for job in jobs:
                data, refd = _read_inputs(job)
                if data is None:
                    finish(error_result(job, None, refd))
                else:
                    finish(w.run(job, data, refd))
        elif jobs:
            _run_on_ray(jobs, workers, address, weights, use, sampling, batch, finish)
    except KeyboardInterrupt:
        if bar:
            print(file=sys.stderr)
        raise Interrupted(len(records), len(paths)) from None
    if bar:
        bar.update(0, note=note())
        print(file=sys.stderr)
    ordered = [records[k] for k in sorted(records)]
    stats = repair_stats(ordered, rounds.T)
    md = stats_markdown(stats, ordered)
    atomic_write_bytes(out / "stats.json", json.dumps({"stats": stats, "meshes": ordered}, indent=1).encode())
    atomic_write_bytes(out / "stats.md", display_name(md).encode())
    pictures = {r["name"]: [(p["caption"], p["before"], p["after"]) for p in r.get("pictures", []) if p["before"]]
                for r in ordered}
    atomic_write_bytes(out / "report.html", display_name(report_html(stats, md, ordered, pictures)).encode())
    return stats


def _read_inputs(job: dict) -> tuple[bytes | None, bytes | str | None]:
    """(mesh bytes, reference bytes or None); (None, the error) when a file cannot be read."""
    try:
        data = Path(job["mesh"]).read_bytes()
    except OSError as exc:
        return None, f"mesh: cannot read: {exc.strerror}"
    try:
        return data, Path(job["ref"]).read_bytes() if job["ref"] else None
    except OSError as exc:
        return None, f"reference: cannot read: {exc.strerror}"


def _run_on_ray(jobs: list, workers: int, address: str | None, weights, use: bool, sampling: SamplingConfig,
                batch: BatchConfig, finish) -> None:
    """The jobs on Ray actors, one mesh per actor at a time, each result handed to `finish`.

    An actor takes meshes once it has answered a first call (so a replacement that cannot be
    placed, its node gone, holds no mesh).  A dead actor is replaced; its mesh goes back to the
    queue for the next free actor, up to `batch.worker_retries` times, then is recorded as
    `worker lost`.  An actor still busy `hard_grace` past the time limit is killed and
    replaced, its mesh recorded as a timeout.  When no actor is left and none could be started
    for `batch.start_timeout` seconds, the meshes still queued are recorded as `worker lost`."""
    saved_env = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN_PATH", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    ray, scratch = _ray_start(workers, address)
    try:
        from ray.exceptions import RayActorError, RayError

        Actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(Worker)
        n = workers if not address else max(1, int(ray.cluster_resources().get("CPU", 1)))
        starting: dict = {}                           # an actor's first call -> the actor
        idle: list = []
        inflight: dict = {}                           # task -> (job, attempt, actor, started, mesh bytes)
        queue = deque((job, 0) for job in jobs)
        left = Counter(job["ref"] for job in jobs)     # meshes still to finish, per reference
        shared: dict = {}                             # reference path -> its bytes in the object store
        hard = batch.mesh_seconds + batch.hard_grace if batch.mesh_seconds > 0 else None
        stalled_since = None

        def spawn():
            actor = Actor.remote(weights, use, sampling=sampling)
            starting[actor.pid.remote()] = actor

        def done(job, res):
            left[job["ref"]] -= 1
            if left[job["ref"]] <= 0:
                shared.pop(job["ref"], None)          # out of the object store once nothing needs it
            finish(res)

        for _ in range(min(n, len(jobs))):
            spawn()
        while queue or inflight:
            while idle and queue:
                job, attempt = queue.popleft()
                data, refd = _read_inputs(job)
                if data is None:
                    done(job, error_result(job, None, refd))
                    continue
                if job["ref"] is not None and job["ref"] not in shared:
                    shared[job["ref"]] = ray.put(refd)
                actor = idle.pop()
                task = actor.run.remote(job, data, shared.get(job["ref"]))
                inflight[task] = (job, attempt, actor, time.monotonic(), data)
            ready, _ = ray.wait(list(inflight) + list(starting), num_returns=1, timeout=1.0)
            for ref in ready:
                if ref in starting:
                    actor = starting.pop(ref)
                    try:
                        ray.get(ref)
                        idle.append(actor)
                    except RayError:                  # could not start (its node died): try again
                        spawn()
                    continue
                job, attempt, actor, started, data = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                    idle.append(actor)
                except RayActorError:                 # the worker process or its node died
                    spawn()
                    if attempt < batch.worker_retries:
                        queue.appendleft((job, attempt + 1))
                        continue
                    res = error_result(job, data, f"worker lost: its worker process died on each of "
                                                  f"{attempt + 1} tries", time.monotonic() - started)
                except RayError as exc:
                    idle.append(actor)
                    res = error_result(job, data, f"internal error: {type(exc).__name__}: {first_line(exc)}",
                                       time.monotonic() - started)
                done(job, res)
            now = time.monotonic()
            if hard is not None:
                for task, (job, attempt, actor, started, data) in list(inflight.items()):
                    if now - started > hard:
                        ray.kill(actor)
                        del inflight[task]
                        spawn()
                        done(job, error_result(job, data, f"timeout: still running after {hard:g} s; its "
                                                          f"worker was stopped (BatchConfig.mesh_seconds)",
                                               now - started))
            if queue and not idle and not inflight:   # nothing runs: is any worker coming?
                stalled_since = stalled_since or now
                if now - stalled_since > batch.start_timeout:
                    while queue:
                        job, _ = queue.popleft()
                        data, _ = _read_inputs(job)
                        done(job, error_result(job, data, f"worker lost: no worker could be started for "
                                                          f"{batch.start_timeout:g} s"))
            else:
                stalled_since = None
    finally:
        ray.shutdown()
        for k, v in saved_env.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
