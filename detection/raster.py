"""Alg. 1, lines 4-6: rasterize a mesh from a viewpoint on a headless EGL context and
apply the back-face test per pixel.

Each pixel stores the signed id of the triangle it sees (+id+1 front-facing, -(id+1) when
n . d > -eps_dot, 0 for background) and its distance from the eye.  The back-face test runs
in the fragment shader with the exact view direction d = p - v of the pixel's surface point.
"""
from __future__ import annotations


import numpy as np

from polymesh import PolyMesh
from polymesh.triangulate import triangulate

from .views import Camera

_VERTEX = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec3 in_nrm;
in float in_id;
out vec3 v_pos;
flat out vec3 v_nrm;
flat out float v_id;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_pos = in_pos;
    v_nrm = in_nrm;
    v_id = in_id;
}
"""

_FRAGMENT = """
#version 330
uniform vec3 eye;
uniform float eps_dot;
in vec3 v_pos;
flat in vec3 v_nrm;
flat in float v_id;
out vec2 out_val;
void main() {
    vec3 d = v_pos - eye;
    float dist = length(d);
    float nd = dot(v_nrm, d / dist);
    out_val = vec2(nd > -eps_dot ? -(v_id + 1.0) : (v_id + 1.0), dist);
}
"""


class RendererUnavailable(RuntimeError):
    pass


_CONTEXT = None


def _context():
    """One headless EGL context per process (creating one costs about a second)."""
    global _CONTEXT
    if _CONTEXT is None:
        try:
            import moderngl
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise RendererUnavailable("moderngl is not installed: pip install moderngl") from exc
        try:
            _CONTEXT = moderngl.create_context(standalone=True, backend="egl")
        except Exception as exc:  # pragma: no cover - depends on the machine
            raise RendererUnavailable(
                "no headless EGL context: install Mesa's EGL (Debian: apt-get install "
                f"libegl1 libegl-mesa0 libgl1-mesa-dri): {exc}") from exc
    return _CONTEXT


class Rasterizer:
    """Renders triangle soups into a float framebuffer (signed triangle id, distance)."""

    def __init__(self, size: int):
        import moderngl

        self.ctx = _context()
        self.size = size
        self.prog = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.color = self.ctx.renderbuffer((size, size), components=2, dtype="f4")
        self.depth = self.ctx.depth_renderbuffer((size, size))
        self.fbo = self.ctx.framebuffer(color_attachments=[self.color], depth_attachment=self.depth)
        self.moderngl = moderngl
        self._vaos: dict[str, tuple] = {}
        self._sources: dict[str, tuple] = {}   # key -> (the mesh uploaded, its face map)

    def upload(self, key: str, vertices: np.ndarray, tris: np.ndarray) -> None:
        """Upload triangles (unit-sphere frame) under `key`; triangle i gets id i."""
        self.release_mesh(key)
        pos = vertices[tris].astype(np.float32)                     # (T, 3, 3)
        nrm = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]).astype(np.float64)
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        nrm = (nrm / np.where(ln > 0, ln, 1.0)).astype(np.float32)
        ids = np.repeat(np.arange(len(tris), dtype=np.float32), 3)
        data = np.concatenate([pos.reshape(-1, 3), np.repeat(nrm, 3, axis=0), ids[:, None]], axis=1)
        vbo = self.ctx.buffer(np.ascontiguousarray(data, dtype=np.float32).tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 1f", "in_pos", "in_nrm", "in_id")])
        self._vaos[key] = (vao, vbo)

    def upload_mesh(self, key: str, mesh: PolyMesh) -> np.ndarray:
        """Upload a polygon mesh; returns the triangle -> polygon face map.  The same mesh
        object under the same key again is not uploaded again (a repair's rounds detect
        against one reference: a 10^6-triangle upload costs a third of a second)."""
        held = self._sources.get(key)
        if held is not None and held[0] is mesh and key in self._vaos:
            return held[1]
        tris, face_of = triangulate(mesh)
        self.upload(key, mesh.vertices, tris)
        self._sources[key] = (mesh, face_of)
        return face_of

    def render(self, key: str, cam: Camera, eps_dot: float) -> np.ndarray:
        """(H*H, 2) float32: signed triangle id and distance, rows from the bottom."""
        self.fbo.use()
        self.ctx.enable(self.moderngl.DEPTH_TEST)
        self.ctx.disable(self.moderngl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.prog["mvp"].write(cam.view_projection().T.astype(np.float32).tobytes())
        self.prog["eye"].value = tuple(float(x) for x in cam.eye)
        self.prog["eps_dot"].value = float(eps_dot)
        self._vaos[key][0].render(self.moderngl.TRIANGLES)
        raw = self.fbo.read(components=2, dtype="f4")
        return np.frombuffer(raw, dtype=np.float32).reshape(-1, 2)

    def release_mesh(self, key: str) -> None:
        self._sources.pop(key, None)
        if key in self._vaos:
            for obj in self._vaos.pop(key):
                obj.release()

    def release(self):
        for key in list(self._vaos):
            self.release_mesh(key)
        self.fbo.release()
        self.color.release()
        self.depth.release()
        self.prog.release()


_RASTERIZERS: dict[int, Rasterizer] = {}


def rasterizer(size: int) -> Rasterizer:
    if size not in _RASTERIZERS:
        _RASTERIZERS[size] = Rasterizer(size)
    return _RASTERIZERS[size]
