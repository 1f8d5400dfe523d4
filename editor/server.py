"""The brush editor's local server: `meshfim edit MESH --ref REF [--port P]`.

It listens on 127.0.0.1 only, refuses clients that are not local, serves the page's static
files from its own folder only, and answers a small JSON API over one editing session:

    GET  /api/mesh, /api/reference     the meshes (vertices, faces padded with -1)
    GET  /api/state                    selection, context, undo/redo depth
    POST /api/stroke    {mode: "2d", face, rings} | {mode: "3d", center, radius}, erase?, eye?
    POST /api/context   {width}
    POST /api/clear
    POST /api/regenerate {samples?, seed?}   MeshFIM on the selection (the `infill` function)
    POST /api/accept | /api/reject | /api/undo | /api/redo
    POST /api/save      next to the input (<stem>.edited<ext>), never over the input or the reference

Nobody but the user's own page may drive it:
- every request must name the server itself in `Host` (127.0.0.1:PORT or localhost:PORT), so a
  page on another name that resolves to loopback (DNS rebinding) gets a 403;
- every POST must carry the per-launch token in `X-Meshfim-Token` (the page gets it inside
  index.html; another site's page cannot read that), have `Content-Type: application/json`, and,
  when the browser sends an `Origin`, come from the server's own origin.  A cross-site page can
  neither read the token nor send that header without a CORS preflight, which is never granted.
Malformed or oversized requests get a 400 / 413 with a one-line JSON error; a threaded server
with a real listen backlog and a read timeout answers many clients at once.
"""
from __future__ import annotations

import hmac
import json
import math
import secrets
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from polymesh import PolyMesh, load
from polymesh.io import atomic_write_bytes

from . import selection as sel

STATIC = Path(__file__).resolve().parent / "static"
THREE = Path(__file__).resolve().parents[1] / "node_modules" / "three"   # `npm install` at the root
MAX_BODY = 1 << 20          # 1 MiB: a stroke is a few numbers
DRAIN_LIMIT = 16 * MAX_BODY # oversized bodies up to this are read and dropped before the 413
LOCAL = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}
MAX_RINGS = 64              # brush and context widths beyond this select the whole mesh anyway
MAX_SAMPLES = 64
READ_TIMEOUT = 30.0         # seconds a client may take to send its request
TOKEN_HEADER = "X-Meshfim-Token"


class BadRequest(ValueError):
    pass


def _mesh_json(m: PolyMesh) -> dict:
    return {"vertices": m.vertices.tolist(), "faces": m.faces.tolist()}


class Session:
    """One editing session: the mesh as edited so far, the selection, a pending patch, undo."""

    def __init__(self, mesh_path: Path, ref_path: Path, weights: str | None = None):
        self.path = Path(mesh_path).resolve()
        self.ref_path = Path(ref_path).resolve()
        self.source = self.path.read_bytes()     # the input file, whose attributes a save carries
        self.mesh = self.original = load(self.path).validate()
        self.ref = load(self.ref_path).validate()
        self.weights = weights
        self.selection = np.zeros(0, np.int64)
        self.width = 3
        self.pending: PolyMesh | None = None
        self.undo: list[PolyMesh] = []
        self.redo: list[PolyMesh] = []
        self.lock = threading.Lock()
        self._repairer = None

    def state(self) -> dict:
        return {"selection": self.selection.tolist(),
                "context": sel.context_ring(self.mesh, self.selection, self.width).tolist() if len(self.selection) else [],
                "width": self.width, "pending": self.pending is not None,
                "undo": len(self.undo), "redo": len(self.redo), "faces": self.mesh.n_faces}

    def stroke(self, req: dict) -> dict:
        mode = req.get("mode")
        if mode == "2d":   # one face or the faces a drag passed over, each grown by `rings`
            hits = req.get("faces", [req.get("face")])
            rings = _int(req, "rings", 0, 0, MAX_RINGS)
            if not (isinstance(hits, list) and hits and len(hits) <= 10000
                    and all(isinstance(f, int) and not isinstance(f, bool) for f in hits)):
                raise BadRequest("face (or faces) must be integer face ids")
            bad = [f for f in hits if not 0 <= f < self.mesh.n_faces]
            if bad:
                raise BadRequest(f"face {bad[0]} does not exist (the mesh has {self.mesh.n_faces})")
            faces = sel.brush_2d(self.mesh, hits, rings)
        elif mode == "3d":
            centers = req.get("centers", [req.get("center")])
            if not (isinstance(centers, list) and centers and len(centers) <= 10000 and all(
                    _is_point(c) for c in centers)):
                raise BadRequest("center (or centers) must be [x, y, z]")
            radius = req.get("radius", 0)
            if not _is_number(radius) or radius < 0:
                raise BadRequest("radius must be a number >= 0")
            faces = np.unique(np.concatenate([sel.brush_3d(self.mesh, c, float(radius)) for c in centers]))
        else:
            raise BadRequest('mode must be "2d" or "3d"')
        if req.get("eye") is not None:
            if not _is_point(req["eye"]):
                raise BadRequest("eye must be [x, y, z]")
            faces = sel.facing_camera(self.mesh, faces, req["eye"])
        self.selection, status = sel.commit_stroke(self.mesh, self.selection, faces, bool(req.get("erase")))
        return {"status": status, "stroke": faces.tolist(), **self.state()}

    def regenerate(self, req: dict) -> dict:
        if len(self.selection) == 0:
            raise BadRequest("nothing selected")
        from repair.infill import MeshFIMRepairer, infill
        if self._repairer is None:
            self._repairer = MeshFIMRepairer(self.weights)
        out, best = infill(self.mesh, self.selection, self.ref, self._repairer,
                           k=_int(req, "samples", 4, 1, MAX_SAMPLES), seed=_int(req, "seed", 0, 0, 2 ** 63 - 1))
        self.pending = out
        n_keep = self.mesh.n_faces - len(self.selection)
        return {"patch": {"vertices": out.vertices[self.mesh.n_vertices:].tolist(),
                          "faces": out.faces[n_keep:].tolist(), "first_new_vertex": self.mesh.n_vertices},
                "matched": best.matched, "boundary": best.boundary, "overflow": best.overflow,
                "chamfer": best.chamfer}

    def accept(self) -> dict:
        if self.pending is None:
            raise BadRequest("no patch to accept: regenerate first")
        self.undo.append(self.mesh)
        self.redo.clear()
        self.mesh, self.pending = self.pending, None
        self.selection = np.zeros(0, np.int64)
        return self.state()

    def step(self, back: bool) -> dict:
        src, dst = (self.undo, self.redo) if back else (self.redo, self.undo)
        if not src:
            raise BadRequest("nothing to " + ("undo" if back else "redo"))
        dst.append(self.mesh)
        self.mesh = src.pop()
        self.pending, self.selection = None, np.zeros(0, np.int64)
        return self.state()

    def save(self, req: dict) -> dict:
        """Next to the input as <stem>.edited<ext>; never over the input or the reference,
        whatever the request says (a symlink there is replaced, not written through)."""
        target = self.path.with_name(self.path.stem + ".edited" + self.path.suffix)
        if target.resolve() in (self.path, self.ref_path):
            raise BadRequest(f"{target} is the input or the reference: not written")
        from polymesh.attributes import carry
        atomic_write_bytes(target, carry(self.source, target.suffix, self.original, self.mesh).data)
        return {"saved": str(target)}


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _is_point(c) -> bool:
    return isinstance(c, list) and len(c) == 3 and all(_is_number(x) for x in c)


def _int(req: dict, key: str, default=None, lo: int | None = None, hi: int | None = None) -> int:
    v = req.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise BadRequest(f"{key} must be an integer" + (f" in {lo}..{hi}" if lo is not None else ""))
    return v


def _parse_json(raw: bytes):
    def no_constant(name):
        raise ValueError(f"{name} is not a number here")
    try:
        return json.loads(raw, parse_constant=no_constant)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def make_handler(session: Session):
    class Handler(BaseHTTPRequestHandler):
        server_version = "meshfim-edit"
        timeout = READ_TIMEOUT             # a client that stops sending is dropped, not waited on

        def log_message(self, *args):      # quiet
            pass

        def _send(self, code: int, body: bytes, ctype: str = "application/json"):
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, code: int, obj):
            self._send(code, json.dumps(obj).encode())

        def _local(self) -> bool:
            if self.client_address[0] not in LOCAL:
                self._json(403, {"error": "only local clients may use this editor"})
                return False
            port = self.server.server_address[1]
            host = self.headers.get("Host", "")
            if host not in {f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"}:
                self._json(403, {"error": f"Host {host!r} is not this editor (open {self.server.url})"})
                return False
            return True

        def _same_site(self) -> bool:
            """A state-changing request from the user's own page: our origin, JSON, the token."""
            origin = self.headers.get("Origin")
            if origin is not None and origin != f"http://{self.headers.get('Host')}":
                self._json(403, {"error": f"cross-origin request from {origin!r} refused"})
                return False
            ctype = (self.headers.get("Content-Type") or "").split(";", 1)[0].strip().lower()
            if ctype != "application/json":
                self._json(415, {"error": "the body must be sent as application/json"})
                return False
            if not hmac.compare_digest(self.headers.get(TOKEN_HEADER, "").encode(), self.server.token.encode()):
                self._json(403, {"error": f"missing or wrong {TOKEN_HEADER}: reload the editor's page"})
                return False
            return True

        def do_GET(self):
            try:
                self._get()
            except Exception as exc:   # a bad path must not leave the client without an answer
                self._json(400, {"error": f"bad request: {type(exc).__name__}"})

        def _get(self):
            if not self._local():
                return
            path = self.path.split("?", 1)[0]
            if "\x00" in path or not path.startswith("/"):
                return self._json(400, {"error": "bad path"})
            if path == "/api/mesh":
                return self._json(200, _mesh_json(session.mesh))
            if path == "/api/reference":
                return self._json(200, _mesh_json(session.ref))
            if path == "/api/state":
                return self._json(200, session.state())
            if path in ("/", "/static/index.html"):
                page = (STATIC / "index.html").read_text()
                page = page.replace("__MESHFIM_TOKEN__", self.server.token)
                return self._send(200, page.encode(), "text/html")
            for prefix, root in (("/static/", STATIC), ("/vendor/three/", THREE)):
                if not path.startswith(prefix):
                    continue
                f = (root / path[len(prefix):]).resolve()
                if root.resolve() in f.parents and f.is_file():
                    ctype = {".html": "text/html", ".js": "text/javascript", ".css": "text/css"}.get(
                        f.suffix, "application/octet-stream")
                    return self._send(200, f.read_bytes(), ctype)
            return self._json(404, {"error": f"no such resource: {path}"})

        def _drain(self, n: int) -> None:
            """Read (and drop) a body of up to DRAIN_LIMIT bytes before an error: closing with
            unread bytes makes the kernel reset the connection, and the client would see a
            broken pipe instead of the answer."""
            left = n if 0 < n <= DRAIN_LIMIT else 0
            while left > 0:
                chunk = self.rfile.read(min(left, 1 << 16))
                if not chunk:
                    break
                left -= len(chunk)
            self.close_connection = True

        def do_POST(self):
            try:
                n = int(self.headers.get("Content-Length") or 0)
                if n < 0:
                    raise ValueError
            except ValueError:
                self.close_connection = True
                return self._json(400, {"error": "bad Content-Length"})
            if n > MAX_BODY:
                self._drain(n)
                return self._json(413, {"error": f"request too large ({n} bytes > {MAX_BODY})"})
            try:
                raw = self.rfile.read(n) if n else b"{}"
            except OSError:                  # the client stopped sending (READ_TIMEOUT)
                self.close_connection = True
                return
            if len(raw) < n:
                self.close_connection = True
                return self._json(400, {"error": "the body is shorter than its Content-Length"})
            if not (self._local() and self._same_site()):
                self.close_connection = True
                return
            try:
                req = _parse_json(raw or b"{}")
                if not isinstance(req, dict):
                    raise ValueError("not an object")
            except ValueError as exc:
                return self._json(400, {"error": f"the body must be a JSON object ({exc})"})
            routes = {"/api/stroke": lambda: session.stroke(req),
                      "/api/context": lambda: (setattr(session, "width", _int(req, "width", None, 0, MAX_RINGS)),
                                               session.state())[1],
                      "/api/clear": lambda: (setattr(session, "selection", np.zeros(0, np.int64)), session.state())[1],
                      "/api/regenerate": lambda: session.regenerate(req),
                      "/api/accept": session.accept,
                      "/api/reject": lambda: (setattr(session, "pending", None), session.state())[1],
                      "/api/undo": lambda: session.step(True),
                      "/api/redo": lambda: session.step(False),
                      "/api/save": lambda: session.save(req)}
            fn = routes.get(self.path)
            if fn is None:
                return self._json(404, {"error": f"no such endpoint: {self.path}"})
            try:
                with session.lock:
                    return self._json(200, fn())
            except BadRequest as exc:
                return self._json(400, {"error": str(exc)})
            except Exception as exc:   # one bad request must not stop the editor
                return self._json(500, {"error": f"{type(exc).__name__}: {exc}"})

    return Handler


class EditorServer(ThreadingHTTPServer):
    """A thread per request, a listen backlog for a burst of them, the per-launch token."""
    request_queue_size = 128
    daemon_threads = True

    def __init__(self, address, handler):
        super().__init__(address, handler)
        self.token = secrets.token_urlsafe(24)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/"


def serve(session: Session, port: int = 0) -> EditorServer:
    """A server on 127.0.0.1 (a free port when 0); call serve_forever() on it."""
    return EditorServer(("127.0.0.1", port), make_handler(session))
