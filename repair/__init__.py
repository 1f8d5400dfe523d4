"""Regeneration and repair: the quality gate and merge (Alg. 3, gate.py), the repairers
(MeshFIM through infill.py, flip-back in flip.py, the reference grafted over a hole in
graft.py, the Liepa fills in fill.py over the hole loops of holes.py and Liepa's programme in
liepa.py, fitting to the reference in fit.py), the Modified Butterfly baseline (butterfly.py),
the paper's metrics (metrics.py), the reference's queries (reference.py), and MeshFIM itself
in the fim/ sub-package (the only code here that imports torch)."""
