"""`meshfim check`: exit codes, report fields, JUnit, and a one-line error per bad input."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from polymesh import PolyMesh, save

from bench.cluster import cmdline
from conftest import ROOT, SAMPLES

TRUTH = json.loads((SAMPLES / "truth.json").read_text())


def meshfim(*args, cwd=None):
    cmd = [sys.executable, "-m", "pipeline.cli", *map(str, args)]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd or ROOT, env=env, timeout=600)


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("check")
    proc = meshfim("check", SAMPLES / "meshes", "--ref-dir", SAMPLES / "refs",
                   "--report", out / "report.json", "--junit", out / "junit.xml")
    return proc, json.loads((out / "report.json").read_text()), ET.parse(out / "junit.xml")


def test_samples_exit_1_and_report_finds_each_injected_defect(sample_run):
    proc, report, _ = sample_run
    assert proc.returncode == 1, proc.stderr
    by = {m["mesh"]: m for m in report["meshes"]}
    assert set(by) == set(TRUTH)
    for name, truth in TRUTH.items():
        m = by[name]
        assert set(m) >= {"mesh", "status", "clusters", "groups", "seconds"}
        assert isinstance(m["seconds"], float) and m["seconds"] > 0
        if truth["kind"] == "clean":
            assert m["status"] == "clean" and m["clusters"] == [] and m["groups"] == []
            continue
        assert m["status"] == "defective"
        # one cluster of Alg. 1's pixels, and for a hole one more on its open rim
        assert sorted(c["source"] for c in m["clusters"]) == (["raster", "rim"] if truth["kind"] == "hole" else ["raster"])
        c = m["clusters"][0]
        assert c["source"] == "raster" and c["size"] >= 10 and len(c["center"]) == 3
        # their seeds may fall on more than one mesh component (a group each)
        targets = set().union(*(g["target_faces"] for g in m["groups"]))
        assert set(truth["gt_faces"]) <= targets
        for g in m["groups"]:
            assert not set(g["target_faces"]) & set(g["context_faces"])
            assert all(0 <= f < truth["faces"] for f in g["target_faces"] + g["context_faces"])
    assert report["exit_code"] == 1


def test_cluster_centers_are_in_input_coordinates(sample_run):
    from polymesh import load

    _, report, _ = sample_run
    m = next(x for x in report["meshes"] if x["mesh"] == "rock_flipped.obj")
    mesh = load(SAMPLES / "meshes" / "rock_flipped.obj")
    face = TRUTH["rock_flipped.obj"]["gt_faces"][0]
    dist = np.linalg.norm(np.array(m["clusters"][0]["center"]) - mesh.face_centroids()[face])
    radius = np.linalg.norm(mesh.vertices - mesh.vertices.mean(0), axis=1).max()
    assert dist < 0.05 * radius


def test_junit_has_one_case_per_mesh(sample_run):
    _, _, tree = sample_run
    suite = tree.getroot().find("testsuite")
    assert suite.get("tests") == "3" and suite.get("failures") == "2" and suite.get("errors") == "0"
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert cases["well_clean.obj"].find("failure") is None
    assert cases["rock_flipped.obj"].find("failure") is not None


def test_summary_and_progress_on_stderr(sample_run):
    proc, _, _ = sample_run
    assert "3 meshes: 1 clean, 2 defective, 0 could not be checked" in proc.stderr
    assert "ETA" in proc.stderr


def test_clean_folder_exits_0(tmp_path):
    (tmp_path / "m").mkdir()
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", tmp_path / "m")
    proc = meshfim("check", tmp_path / "m", "--ref-dir", SAMPLES / "refs", "--report", tmp_path / "r.json", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((tmp_path / "r.json").read_text())["meshes"][0]["status"] == "clean"


def test_single_file_with_ref(tmp_path):
    proc = meshfim("check", SAMPLES / "meshes" / "rock_flipped.obj", "--ref", SAMPLES / "refs" / "rock_flipped.ply",
                   "--report", tmp_path / "r.json", "--quiet")
    assert proc.returncode == 1
    (m,) = json.loads((tmp_path / "r.json").read_text())["meshes"]
    assert m["mesh"] == "rock_flipped.obj" and m["status"] == "defective"


def test_bad_inputs_each_get_one_line_and_the_rest_is_checked(tmp_path):
    meshes, refs = tmp_path / "meshes", tmp_path / "refs"
    meshes.mkdir()
    refs.mkdir()
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", meshes / "good.obj")
    shutil.copy(SAMPLES / "refs" / "well_clean.ply", refs / "good.ply")
    (meshes / "garbage.ply").write_bytes(b"\x00\x01\x02 not a mesh")
    (meshes / "empty.obj").write_text("# nothing here\n")
    (meshes / "nan.obj").write_text("v 0 0 0\nv nan 1 0\nv 0 1 0\nf 1 2 3\n")
    (meshes / "orphan.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (meshes / "badref.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    for name in ("garbage", "empty", "nan"):
        shutil.copy(SAMPLES / "refs" / "well_clean.ply", refs / f"{name}.ply")
    (refs / "badref.obj").write_text("v 0 0 0\nf 1 2 3\n")
    proc = meshfim("check", meshes, "--ref-dir", refs, "--report", tmp_path / "r.json", "--junit", tmp_path / "j.xml")
    assert proc.returncode == 2, proc.stderr
    by = {m["mesh"]: m for m in json.loads((tmp_path / "r.json").read_text())["meshes"]}
    assert by["good.obj"]["status"] == "clean"
    expect = {"garbage.ply": "not a PLY", "empty.obj": "empty mesh", "nan.obj": "NaN",
              "orphan.obj": "no reference", "badref.obj": "reference badref.obj"}
    for name, text in expect.items():
        assert by[name]["status"] == "error"
        assert text in by[name]["error"] and "\n" not in by[name]["error"]
        assert f"ERROR  {name}" in proc.stderr
    suite = ET.parse(tmp_path / "j.xml").getroot().find("testsuite")
    assert suite.get("errors") == "5"


def test_non_manifold_mesh_is_checked_with_a_warning(tmp_path):
    from conftest import cube_sphere

    s = cube_sphere(4)
    # a fin: an extra quad on an existing edge makes that edge non-manifold
    a, b = s.faces[0, 0], s.faces[0, 1]
    v = np.vstack([s.vertices, s.vertices[[a, b]] * 1.3])
    n = len(s.vertices)
    fin = np.array([[a, b, n + 1, n]])
    mesh = PolyMesh(v, np.vstack([s.faces, fin]))
    save(mesh, tmp_path / "fin.obj")
    save(mesh, tmp_path / "fin_ref.obj")
    proc = meshfim("check", tmp_path / "fin.obj", "--ref", tmp_path / "fin_ref.obj", "--report", tmp_path / "r.json", "--quiet")
    (m,) = json.loads((tmp_path / "r.json").read_text())["meshes"]
    assert proc.returncode == 0 and m["status"] == "clean"
    assert "non-manifold" in m["warnings"][0]


def test_usage_errors_exit_2(tmp_path):
    assert meshfim("check", tmp_path / "nope", "--ref-dir", tmp_path).returncode == 2
    assert meshfim("check", SAMPLES / "meshes").returncode == 2
    assert meshfim("check", SAMPLES / "meshes", "--ref-dir", SAMPLES / "refs", "--set", "bogus=1").returncode == 2


def test_parallel_workers_match_serial(tmp_path):
    proc = meshfim("check", SAMPLES / "meshes", "--ref-dir", SAMPLES / "refs", "--report", tmp_path / "r.json",
                   "--workers", "2", "--quiet")
    assert proc.returncode == 1
    par = {m["mesh"]: (m["status"], m["groups"]) for m in json.loads((tmp_path / "r.json").read_text())["meshes"]}
    proc = meshfim("check", SAMPLES / "meshes", "--ref-dir", SAMPLES / "refs", "--report", tmp_path / "s.json", "--quiet")
    ser = {m["mesh"]: (m["status"], m["groups"]) for m in json.loads((tmp_path / "s.json").read_text())["meshes"]}
    assert par == ser


def _descendants(pid: int) -> list[int]:
    """Every process under `pid` (by /proc's parent links)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    parent[int(d)] = int(fh.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                pass
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        todo += kids
    return out


def test_a_killed_worker_process_loses_no_mesh(tmp_path):
    """check --workers 2, one worker process killed with SIGKILL while it checks a mesh: its mesh
    is checked again on a fresh process, and the report is the serial run's."""
    meshes = tmp_path / "m"
    refs = tmp_path / "r"
    for k in range(4):
        shutil.copytree(SAMPLES / "meshes", meshes / f"copy{k}")
        shutil.copytree(SAMPLES / "refs", refs / f"copy{k}")
    cmd = [sys.executable, "-m", "pipeline.cli", "check", str(meshes), "--ref-dir", str(refs),
           "--report", str(tmp_path / "par.json"), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim = None
    deadline = time.time() + 120
    while victim is None and time.time() < deadline and proc.poll() is None:
        workers = [p for p in _descendants(proc.pid) if "spawn_main" in cmdline(p)]
        if len(workers) == 2:
            time.sleep(1.0)              # each worker holds a mesh from the moment it starts
            victim = workers[0]
            os.kill(victim, signal.SIGKILL)
            assert proc.poll() is None   # killed while the batch runs
        time.sleep(0.1)
    _, err = proc.communicate(timeout=600)
    assert victim is not None and proc.returncode == 1, err
    assert "Traceback" not in err
    serial = meshfim("check", meshes, "--ref-dir", refs, "--report", tmp_path / "ser.json", "--quiet")
    assert serial.returncode == 1
    par = json.loads((tmp_path / "par.json").read_text())["meshes"]
    ser = json.loads((tmp_path / "ser.json").read_text())["meshes"]
    assert [(m["mesh"], m["status"], m["groups"]) for m in par] == [(m["mesh"], m["status"], m["groups"]) for m in ser]
    assert len(par) == 12


def test_file_names_that_are_not_utf8_are_checked_and_reported(tmp_path):
    meshes = tmp_path / "m"
    meshes.mkdir()
    name = os.fsdecode(b"caf\xe9.obj")
    shutil.copy(SAMPLES / "meshes" / "rock_flipped.obj", meshes / name)
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", meshes / "well_clean.obj")
    refs = tmp_path / "r"
    refs.mkdir()
    shutil.copy(SAMPLES / "refs" / "rock_flipped.ply", refs / os.fsdecode(b"caf\xe9.ply"))
    shutil.copy(SAMPLES / "refs" / "well_clean.ply", refs / "well_clean.ply")
    proc = meshfim("check", meshes, "--ref-dir", refs, "--report", tmp_path / "r.json", "--junit", tmp_path / "j.xml",
                   "--quiet")
    assert proc.returncode == 1, proc.stderr
    by = {m["mesh"]: m["status"] for m in json.loads((tmp_path / "r.json").read_text())["meshes"]}
    assert by == {name: "defective", "well_clean.obj": "clean"}
    cases = ET.parse(tmp_path / "j.xml").getroot().iter("testcase")
    assert sorted(c.get("name") for c in cases) == ["caf\\xe9.obj", "well_clean.obj"]
    assert "DEFECT caf\\xe9.obj" in proc.stderr


def test_a_report_that_cannot_be_written_is_one_line_before_any_work(tmp_path):
    (tmp_path / "file").write_text("x")
    for flag in ("--report", "--junit"):
        proc = meshfim("check", SAMPLES / "meshes", "--ref-dir", SAMPLES / "refs", flag, tmp_path / "file" / "r.out",
                       "--quiet")
        assert proc.returncode == 2 and "Traceback" not in proc.stderr
        assert proc.stderr.count("\n") == 1 and "cannot write" in proc.stderr


def test_every_subcommands_help_says_its_exit_codes():
    for sub in ("check", "repair", "infill", "edit", "train", "export"):
        out = subprocess.run([sys.executable, "-m", "pipeline.cli", sub, "--help"], cwd=ROOT, capture_output=True,
                             text=True).stdout
        assert "exit codes: 0" in " ".join(out.split()), sub
