"""Rebuild the bundled sample meshes in samples/ from the shared dev meshes (reproducible:
fixed seeds).  The committed files are its output; run it only to regenerate them.

    python -m bench.make_samples --data ../shared/data
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bench.inject import inject_flip, inject_hole, jitter, subdivide_reference, grow_region, visible_faces
from polymesh import load, save

SAMPLES = [
    # name, dev mesh, defect, size, seed, source, license
    ("rock_flipped", "0ad/art__meshes__gaia__rock_stone_bl01.dae.cached.obj", "flip", 1, 3,
     "0 A.D. (Debian package 0ad-data), art/meshes/gaia/rock_stone_bl01.dae", "CC-BY-SA-3.0"),
    ("terrace_hole", "flightgear/Models__Residential__Terrace17-1.obj", "hole", 3, 5,
     "FlightGear (Debian package flightgear-data), Models/Residential/Terrace17-1", "GPL-2+"),
    ("well_clean", "0ad/art__meshes__props__hele_well_structb.dae.cached.obj", "clean", 0, 7,
     "0 A.D. (Debian package 0ad-data), art/meshes/props/hele_well_structb.dae", "CC-BY-SA-3.0"),
]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--out", default="samples")
    args = ap.parse_args(argv)
    out = Path(args.out)
    truth = {}
    for name, rel, kind, size, seed, source, lic in SAMPLES:
        clean = load(Path(args.data) / "meshes" / rel)
        rng = np.random.default_rng(seed)
        entry = {"source": source, "license": lic, "kind": kind, "faces": int(clean.n_faces)}
        if kind == "clean":
            mesh = clean
        else:
            region = grow_region(clean, size, rng, visible_faces(clean))
            mesh, defect = (inject_hole if kind == "hole" else inject_flip)(clean, region)
            entry.update(size=size, gt_faces=defect.gt_faces.tolist(),
                         note="gt_faces: the flipped faces" if kind == "flip"
                         else "gt_faces: the faces around the hole")
        save(jitter(mesh, 1e-3, rng), out / "meshes" / f"{name}.obj")
        save(subdivide_reference(clean), out / "refs" / f"{name}.ply")
        truth[name + ".obj"] = entry
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")


if __name__ == "__main__":
    main()
