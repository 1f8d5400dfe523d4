"""Shared polygon-mesh primitives: the mesh type, I/O, the face graph, sampling, normalization."""
from .mesh import MeshError, PolyMesh
from .io import load, save, SUPPORTED
from .transform import Similarity

__all__ = ["MeshError", "PolyMesh", "load", "save", "SUPPORTED", "Similarity"]
