"""Regeneration and repair: the quality gate and merge (Alg. 3, gate.py), the repairers
(MeshFIM through infill.py, flip-back in flip.py, the reference grafted over a hole in
graft.py, the Liepa fill in liepa.py), the Modified
Butterfly baseline (butterfly.py), the paper's metrics (metrics.py), and MeshFIM itself in the
fim/ sub-package (the only code here that imports torch)."""
