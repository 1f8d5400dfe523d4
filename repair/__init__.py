"""MeshFIM regeneration, the quality gate and merge (Alg. 3), and classical repairers.

Not built yet: see the open issues (model, infill, repair pipeline)."""
