"""`meshfim check`: Alg. 1 + Alg. 2 over a folder of generator outputs, for CI.

Exit codes: 0 no mesh has a defect, 1 some mesh has one, 2 some input could not be checked.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from configs import BatchConfig, DetectConfig, RegionConfig
from detection.detect import detect
from detection.regions import extract_regions
from polymesh import MeshError, SUPPORTED, load
from polymesh import graph
from polymesh.mesh import first_line
from polymesh.io import atomic_write_bytes

from .limits import MeshMemory, MeshTimeout, mesh_limits
from .pool import run_supervised
from .progress import Progress

REFERENCE_PREFERENCE = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


def find_meshes(root: Path) -> list[Path]:
    """Every supported mesh under `root` (recursively), sorted, or `root` itself if a file."""
    if root.is_file():
        return [root]
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in SUPPORTED)


def display_name(name: str) -> str:
    """A file name (or a text holding file names) fit for a report: the bytes of a name that
    are not UTF-8 (kept by Python as surrogate escapes) shown as \\xNN."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def reference_for(mesh_rel: Path, ref_dir: Path) -> Path | None:
    """REFS/<same relative path and stem>.<any supported extension>; the first in
    REFERENCE_PREFERENCE order when several exist."""
    stem = ref_dir / mesh_rel.parent / mesh_rel.stem
    for ext in REFERENCE_PREFERENCE:
        for cand in (stem.with_name(stem.name + ext), stem.with_name(stem.name + ext.upper())):
            if cand.is_file():
                return cand
    return None


@dataclass
class CheckResult:
    mesh: str
    status: str                  # clean | defective | error
    error: str | None = None
    clusters: list = field(default_factory=list)
    groups: list = field(default_factory=list)
    seconds: float = 0.0
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = {"mesh": self.mesh, "status": self.status}
        if self.error is not None:
            d["error"] = self.error
        d.update(clusters=self.clusters, groups=self.groups, seconds=round(self.seconds, 4))
        if self.warnings:
            d["warnings"] = self.warnings
        if self.timings:
            d["timings"] = {k: round(v, 4) for k, v in self.timings.items()}
        return d


def check_one(mesh_path: Path, ref_path: Path | None, rel: str,
              det_cfg: DetectConfig = DetectConfig(), reg_cfg: RegionConfig = RegionConfig(),
              batch: BatchConfig = BatchConfig()) -> CheckResult:
    """Check one mesh; every failure (a time or memory limit of `batch` too) becomes a one-line
    error in the result."""
    t0 = time.perf_counter()
    try:
        with mesh_limits(batch.mesh_seconds, batch.memory_bytes):
            return _check(mesh_path, ref_path, rel, det_cfg, reg_cfg, t0)
    except (MeshError, MeshTimeout, MeshMemory) as exc:
        return CheckResult(rel, "error", str(exc), seconds=time.perf_counter() - t0)
    except Exception as exc:  # an unexpected failure on one mesh must not stop the batch
        msg = f"{type(exc).__name__}: {first_line(exc)}".strip()
        return CheckResult(rel, "error", f"internal error: {msg}", seconds=time.perf_counter() - t0)


def _check(mesh_path: Path, ref_path: Path | None, rel: str, det_cfg: DetectConfig, reg_cfg: RegionConfig,
           t0: float) -> CheckResult:
    if ref_path is None:
        raise MeshError("no reference mesh found")
    try:
        mesh = load(mesh_path)
    except MeshError as exc:
        raise MeshError(f"mesh: {exc}") from None
    try:
        ref = load(ref_path)
    except MeshError as exc:
        raise MeshError(f"reference {display_name(ref_path.name)}: {exc}") from None
    warnings = []
    nm = len(graph.nonmanifold_edges(mesh))
    if nm:
        warnings.append(f"{nm} non-manifold edges (checked anyway)")
    det = detect(mesh, ref, det_cfg)
    if det.strided_views:
        warnings.append(f"mesh and reference disagree over much of the surface: candidates sampled in "
                        f"{det.strided_views} of {det_cfg.N_v} views (is this the mesh's reference?)")
    groups = extract_regions(det.mesh_unit, det.clusters, reg_cfg)
    clusters = [{"size": int(c.size), "center": det.transform.invert(c.center).tolist(), "source": c.source}
                for c in det.clusters]
    status = "defective" if det.clusters else "clean"
    return CheckResult(rel, status, None, clusters, [g.to_json() for g in groups],
                       time.perf_counter() - t0, warnings, det.timings)


def _lost(job: tuple, reason: str) -> CheckResult:
    return CheckResult(job[2], "error", reason)


def exit_code(results: list[CheckResult]) -> int:
    if any(r.status == "error" for r in results):
        return 2
    if any(r.status == "defective" for r in results):
        return 1
    return 0


def junit_xml(results: list[CheckResult]) -> str:
    fails = sum(r.status == "defective" for r in results)
    errs = sum(r.status == "error" for r in results)
    total_t = sum(r.seconds for r in results)
    out = [f'<?xml version="1.0" encoding="UTF-8"?>\n<testsuites>\n<testsuite name="meshfim.check" '
           f'tests="{len(results)}" failures="{fails}" errors="{errs}" time="{total_t:.3f}">\n']
    for r in results:
        out.append(f'  <testcase classname="meshfim.check" name={quoteattr(display_name(r.mesh))} '
                   f'time="{r.seconds:.3f}"')
        if r.status == "clean":
            out.append("/>\n")
        elif r.status == "defective":
            msg = f"{len(r.clusters)} defect cluster(s), {sum(c['size'] for c in r.clusters)} broken points"
            out.append(f">\n    <failure message={quoteattr(msg)} type=\"defect\"/>\n  </testcase>\n")
        else:
            out.append(f">\n    <error message={quoteattr(display_name(r.error or ''))} type=\"input\"/>\n"
                       f"  </testcase>\n")
    out.append("</testsuite>\n</testsuites>\n")
    return "".join(out)


def summary(results: list[CheckResult], max_lines: int = 20) -> str:
    n = len(results)
    clean = sum(r.status == "clean" for r in results)
    bad = [r for r in results if r.status == "defective"]
    err = [r for r in results if r.status == "error"]
    secs = [r.seconds for r in results if r.status != "error"]
    lines = [f"meshfim check: {n} meshes: {clean} clean, {len(bad)} defective, {len(err)} could not be checked"
             + (f"; median {np.median(secs):.2f} s per mesh" if secs else "")]
    shown = 0
    for r in bad:
        if shown >= max_lines:
            break
        sizes = ", ".join(str(c["size"]) for c in r.clusters[:5])
        faces = sum(len(g["target_faces"]) for g in r.groups)
        lines.append(f"  DEFECT {display_name(r.mesh)}: {len(r.clusters)} cluster(s) of {sizes} points; "
                     f"{len(r.groups)} region(s), {faces} target faces")
        shown += 1
    for r in err:
        if shown >= max_lines:
            break
        lines.append(f"  ERROR  {display_name(r.mesh)}: {display_name(r.error or '')}")
        shown += 1
    if len(bad) + len(err) > shown:
        lines.append(f"  ... and {len(bad) + len(err) - shown} more in the report")
    return "\n".join(lines)


def run_check(meshes: Path, ref_dir: Path | None = None, ref: Path | None = None,
              workers: int = 1, det_cfg: DetectConfig = DetectConfig(),
              reg_cfg: RegionConfig = RegionConfig(), progress: bool = True,
              batch: BatchConfig = BatchConfig()) -> list[CheckResult]:
    """Every mesh checked, in file order.  With workers > 1 each runs in a worker process; a
    mesh whose process died (`batch.worker_retries` retries) or ran past the time limit is an
    error of that mesh alone."""
    meshes = Path(meshes)
    if not meshes.exists():
        raise FileNotFoundError(f"no such file or folder: {meshes}")
    files = find_meshes(meshes)
    jobs = []
    for f in files:
        if meshes.is_file():
            rel = Path(f.name)
            ref_path = Path(ref) if ref is not None else (reference_for(rel, Path(ref_dir)) if ref_dir else None)
            if ref_path is not None and not ref_path.is_file():
                ref_path = None
        else:
            rel = f.relative_to(meshes)
            ref_path = reference_for(rel, Path(ref_dir)) if ref_dir else None
        jobs.append((f, ref_path, rel.as_posix(), det_cfg, reg_cfg, batch))
    bar = Progress(len(jobs), "check") if progress else None
    counts = {"defective": 0, "error": 0}

    def note(r):
        if r.status in counts:
            counts[r.status] += 1
        if bar:
            bar.update(1, f"{counts['defective']} defective, {counts['error']} errors")

    if workers > 1 and len(jobs) > 1:
        hard = batch.mesh_seconds + batch.hard_grace if batch.mesh_seconds > 0 else None
        return run_supervised(check_one, jobs, workers, _lost, seconds=hard, retries=batch.worker_retries,
                              on_result=note)
    results = []
    for j in jobs:
        r = check_one(*j)
        results.append(r)
        note(r)
    return results


def write_report(results: list[CheckResult], path: Path, config: DetectConfig) -> None:
    doc = {"tool": "meshfim check", "exit_code": exit_code(results),
           "config": {k: getattr(config, k) for k in config.__dataclass_fields__},
           "meshes": [r.to_json() for r in results]}
    atomic_write_bytes(path, (json.dumps(doc, indent=1) + "\n").encode())
