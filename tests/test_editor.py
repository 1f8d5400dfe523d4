"""The brush editor's selection rules and local server (editor/)."""
from __future__ import annotations

import json
import shutil
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from editor import selection as sel
from editor.server import MAX_BODY, Session, serve
from polymesh import load
from polymesh.graph import bfs_rings, grow, is_connected

from conftest import SAMPLES, cube_sphere


def test_2d_and_3d_brushes():
    m = cube_sphere(6)
    assert np.array_equal(sel.brush_2d(m, 10, 2), grow(m, [10], 2))
    c = m.face_centroids()
    got = sel.brush_3d(m, c[10], 0.3)
    assert set(got.tolist()) == {i for i in range(m.n_faces) if np.linalg.norm(c[i] - c[10]) <= 0.3}
    # the back-face test keeps only faces facing a camera on the +x axis
    vis = sel.facing_camera(m, np.arange(m.n_faces), [5.0, 0, 0])
    assert len(vis) and (m.face_normals()[vis] @ np.array([1.0, 0, 0]) > -0.6).all()
    assert len(vis) < m.n_faces


def test_connectivity_rules():
    m = cube_sphere(6)
    s, st = sel.commit_stroke(m, [], grow(m, [10], 1))
    assert st == "added" and is_connected(m, s)
    far = grow(m, [m.n_faces - 1], 0)
    s2, st2 = sel.commit_stroke(m, s, far)
    assert st2 == "orphan" and np.array_equal(s2, s)                  # refused, unchanged
    ring = np.setdiff1d(grow(m, s, 1), s)
    near = np.intersect1d(grow(m, [ring[0]], 1), ring)          # a connected stroke on the ring
    assert is_connected(m, near)
    s3, st3 = sel.commit_stroke(m, s, near)
    assert st3 == "added" and set(near.tolist()) <= set(s3.tolist())
    # a two-piece stroke keeps its largest piece; erasing keeps the target one connected patch
    two = np.concatenate([grow(m, [100], 1), [m.n_faces - 1]])
    s4, _ = sel.commit_stroke(m, [], two)
    assert m.n_faces - 1 not in s4 and is_connected(m, s4)
    s5, st5 = sel.commit_stroke(m, s3, s3[:2], erase=True)
    assert st5 == "erased" and (len(s5) == 0 or is_connected(m, s5)) and not np.isin(s3[:2], s5).any()


@pytest.mark.parametrize("width", [1, 3])
def test_context_ring(width):
    m = cube_sphere(6)
    t = grow(m, [10], 1)
    assert np.array_equal(sel.context_ring(m, t, width), np.sort(np.concatenate(bfs_rings(m, t, width)[1:])))


@pytest.fixture
def server(tmp_path, small_ckpt):
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", tmp_path / "well.obj")
    session = Session(tmp_path / "well.obj", SAMPLES / "refs" / "well_clean.ply", weights=str(small_ckpt))
    srv = serve(session)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    base = f"http://127.0.0.1:{srv.server_address[1]}"
    TOKENS[base] = srv.token
    yield base, session, tmp_path
    srv.shutdown()
    srv.server_close()


TOKENS = {}    # base URL -> that server's per-launch token (the page's own requests carry it)


def call(base, path, body=None, raw=None, headers=None):
    """A request as the editor's own page sends it (JSON, the token), `headers` changed."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    req = urllib.request.Request(base + path, data=data, method="POST" if data is not None else "GET")
    if data is not None:
        req.add_header("Content-Type", "application/json")
        req.add_header("X-Meshfim-Token", TOKENS.get(base, ""))
    for k, v in (headers or {}).items():
        req.remove_header(k.capitalize())
        req.add_header(k, v)
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_server_selection_matches_its_own_bfs_and_refuses_bad_requests(server):
    base, session, _ = server
    st, mesh = call(base, "/api/mesh")
    assert st == 200 and len(mesh["faces"]) == session.mesh.n_faces
    st, r = call(base, "/api/stroke", {"mode": "2d", "face": 5, "rings": 2})
    assert st == 200 and r["status"] == "added" and r["selection"] == grow(session.mesh, [5], 2).tolist()
    st, r = call(base, "/api/context", {"width": 1})
    assert r["context"] == sel.context_ring(session.mesh, grow(session.mesh, [5], 2), 1).tolist()
    assert call(base, "/api/stroke", {"mode": "2d", "face": 10 ** 6, "rings": 1})[0] == 400
    assert call(base, "/api/stroke", {"mode": "4d"})[0] == 400
    assert call(base, "/api/stroke", raw=b"{not json")[0] == 400
    assert call(base, "/api/stroke", raw=b"x" * (MAX_BODY + 1))[0] == 413
    assert call(base, "/static/../server.py")[0] == 404
    assert call(base, "/static/%2e%2e/server.py")[0] == 404
    assert call(base, "/api/nothing", {})[0] == 404


def test_regenerate_accept_undo_save(server):
    base, session, folder = server
    before = load(folder / "well.obj")
    call(base, "/api/stroke", {"mode": "2d", "face": 20, "rings": 1})
    target = np.array(call(base, "/api/state")[1]["selection"])
    st, r = call(base, "/api/regenerate", {"samples": 2})
    assert st == 200, r
    assert r["boundary"] > 0 and 0 <= r["matched"] <= r["boundary"]
    assert call(base, "/api/accept", {})[1]["undo"] == 1
    st, r = call(base, "/api/save", {})
    saved = load(r["saved"])
    assert r["saved"].endswith("well.edited.obj")
    keep = np.setdiff1d(np.arange(before.n_faces), target)
    k = before.faces.shape[1]
    assert np.array_equal(saved.faces[:len(keep), :k], before.faces[keep])          # outside unchanged
    assert np.array_equal(saved.vertices[:before.n_vertices], before.vertices)
    assert (folder / "well.obj").read_bytes() == (SAMPLES / "meshes" / "well_clean.obj").read_bytes()
    assert call(base, "/api/undo", {})[1]["redo"] == 1 and session.mesh.n_faces == before.n_faces


def test_non_local_clients_are_refused(tmp_path):
    from editor.server import make_handler
    shutil.copy(SAMPLES / "meshes" / "well_clean.obj", tmp_path / "well.obj")
    Handler = make_handler(Session(tmp_path / "well.obj", SAMPLES / "refs" / "well_clean.ply"))
    sent = []
    for addr, ok in (("10.1.2.3", False), ("192.168.0.7", False), ("127.0.0.1", True), ("::1", True)):
        h = Handler.__new__(Handler)          # the request plumbing is not needed for the check
        h.client_address = (addr, 50000)
        h.server = type("S", (), {"server_address": ("127.0.0.1", 8123), "url": "http://127.0.0.1:8123/"})()
        h.headers = {"Host": "127.0.0.1:8123"}
        h._json = lambda code, obj: sent.append((code, obj))
        assert h._local() is ok
    assert [c for c, _ in sent] == [403, 403] and "local" in sent[0][1]["error"]


# --- nobody but the user's own page drives the editor (real HTTP on loopback) -------------

def raw_request(base: str, data: bytes, split: bool = False, timeout: float = 10.0) -> tuple[int, dict]:
    """Send bytes as they are (headers, then the body after a pause when `split`); the status
    and the JSON answer."""
    import socket
    import time

    host, port = base.rsplit("/", 1)[-1].split(":")
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        if split:
            head, body = data.split(b"\r\n\r\n", 1)
            s.sendall(head + b"\r\n\r\n")
            time.sleep(0.05)
            s.sendall(body)
        else:
            s.sendall(data)
        reply = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


def test_a_foreign_page_cannot_drive_the_editor_or_touch_the_input(server):
    base, session, folder = server
    mesh_bytes = (folder / "well.obj").read_bytes()
    evil = {"Origin": "http://evil.example"}
    # what a cross-site form or fetch can send: no token, text/plain, a foreign Origin
    assert call(base, "/api/save", raw=b"{}", headers={**evil, "Content-Type": "text/plain",
                                                        "X-Meshfim-Token": ""})[0] == 403
    assert call(base, "/api/save", raw=b"{}", headers={"Content-Type": "text/plain"})[0] == 415
    assert call(base, "/api/save", raw=b"{}", headers={**evil, "X-Meshfim-Token": ""})[0] == 403
    assert call(base, "/api/save", {}, headers=evil)[0] == 403            # even holding the token
    assert call(base, "/api/stroke", {"mode": "2d", "face": 5, "rings": 1}, headers={"X-Meshfim-Token": "guess"})[0] == 403
    assert session.selection.size == 0
    # DNS rebinding: a page on another name that resolves to 127.0.0.1
    for path, body in (("/api/mesh", None), ("/", None), ("/api/stroke", {"mode": "2d", "face": 5})):
        st, r = call(base, path, body, headers={"Host": "evil.example"})
        assert st == 403 and "Host" in r["error"]
    assert not list(folder.glob("*.edited*")) and (folder / "well.obj").read_bytes() == mesh_bytes
    # the user's own page: the token is in the page it was served
    page = urllib.request.urlopen(base + "/", timeout=10).read().decode()
    assert f'content="{TOKENS[base]}"' in page
    st, r = call(base, "/api/save", {"overwrite": True}, headers={"Origin": base})
    assert st == 200 and r["saved"].endswith("well.edited.obj")        # never over the input
    assert (folder / "well.obj").read_bytes() == mesh_bytes
    (folder / "well.edited.obj").unlink()
    (folder / "well.edited.obj").symlink_to(folder / "well.obj")         # a symlink at the target
    assert call(base, "/api/save", {})[0] == 400
    assert (folder / "well.obj").read_bytes() == mesh_bytes


def test_malformed_requests_get_a_json_400_and_never_hang(server):
    base, session, _ = server
    port = base.rsplit(":", 1)[1]
    token = TOKENS[base]
    post = lambda body, length=None: (f"POST /api/stroke HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                                      f"Content-Type: application/json\r\nX-Meshfim-Token: {token}\r\n"
                                      f"Content-Length: {len(body) if length is None else length}\r\n\r\n"
                                      ).encode() + body
    deep = b"[" * 200000 + b"]" * 200000
    assert len(deep) < 1 << 20
    st, r = raw_request(base, post(deep[:1 << 19] + deep[-(1 << 19):]))
    assert st == 400 and "nested too deeply" in r["error"]
    st, r = raw_request(base, post(b"", length=-1))
    assert st == 400 and "Content-Length" in r["error"]
    st, r = raw_request(base, f"GET /static/a\x00b HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    assert st == 400 and "error" in r
    for body in ({"mode": "2d", "face": 5, "eye": "abc"}, {"mode": "2d", "face": 5, "rings": 10 ** 9},
                 {"mode": "2d", "face": 10 ** 29}, {"mode": "3d", "center": [0, 0, float("nan")], "radius": 1},
                 {"mode": "2d", "face": True}):
        st, r = call(base, "/api/stroke", body)
        assert st == 400 and r["error"], body
    assert call(base, "/api/regenerate", {"samples": 0})[0] == 400
    assert session.selection.size == 0


def test_a_burst_of_concurrent_requests_is_answered_in_full(server):
    from concurrent.futures import ThreadPoolExecutor

    base, session, _ = server
    port = base.rsplit(":", 1)[1]
    body = json.dumps({"width": 2}).encode()
    req = (f"POST /api/context HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
           f"X-Meshfim-Token: {TOKENS[base]}\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n"
           ).encode() + body
    with ThreadPoolExecutor(100) as ex:
        got = list(ex.map(lambda _: raw_request(base, req, split=True, timeout=60)[0], range(200)))
    assert got == [200] * 200 and session.width == 2
