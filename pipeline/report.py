"""Pictures and the HTML report of a repair batch.

Region renders use the detection rasterizer (moderngl, headless EGL): the camera looks at the
region from the side its faces face, front faces shaded grey by their angle to the camera,
back faces dark red (broken regions stand out), and the region's faces tinted blue.
"""
from __future__ import annotations

import base64
import html
import struct
import zlib

import numpy as np

from polymesh import PolyMesh
from polymesh.triangulate import triangle_normals

SIZE = 256


def png_bytes(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 -> PNG file bytes (no imaging library needed)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(tag, data):
        c = struct.pack(">I", len(data)) + tag + data
        return c + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def render_region(mesh: PolyMesh, center: np.ndarray, direction: np.ndarray, radius: float,
                  highlight: np.ndarray | None = None, size: int = SIZE) -> np.ndarray:
    """(size, size, 3) uint8 picture of the mesh around `center` seen from `direction`."""
    from detection.raster import rasterizer
    from detection.views import Camera

    r = max(float(radius), 1e-6) * 1.6
    local = PolyMesh((mesh.vertices - center) / r, mesh.faces)
    d = np.asarray(direction, dtype=np.float64)
    d = d / (np.linalg.norm(d) or 1.0)
    cam = Camera.looking_at_origin(d, 3.0, size, 1.0)
    rast = rasterizer(size)
    face_of = rast.upload_mesh("report", local)
    img = rast.render("report", cam, 1e-4)
    rast.release_mesh("report")
    sid = img[:, 0]
    hit = sid != 0
    tri = np.abs(sid).astype(np.int64) - 1
    n = triangle_normals(local)
    shade = np.zeros(len(sid))
    shade[hit] = np.abs(n[tri[hit]] @ d)
    out = np.full((len(sid), 3), 245, np.float64)
    g = 60 + 170 * shade
    front = hit & (sid > 0)
    back = hit & (sid < 0)
    out[front] = np.stack([g[front]] * 3, 1)
    out[back] = np.stack([90 + 80 * shade[back], 20 + 10 * shade[back], 20 + 10 * shade[back]], 1)
    if highlight is not None and len(highlight):
        mark = np.zeros(mesh.n_faces, bool)
        mark[np.asarray(highlight)] = True
        hl = hit & mark[face_of[np.maximum(tri, 0)]] & front
        out[hl] = out[hl] * np.array([0.55, 0.7, 1.0]) + np.array([0, 20, 60])
    pic = np.clip(out, 0, 255).astype(np.uint8).reshape(size, size, 3)
    return pic[::-1]          # rows from the bottom -> image rows from the top


def data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode()


def markdown_tables_html(md: str) -> str:
    """stats.md as HTML: each markdown table a <table> (cells escaped, the columns the
    separator row right-aligns kept right-aligned), every other line a paragraph."""
    esc = html.escape
    out, table = [], []

    def cells(line):
        return [c.strip() for c in line.strip().strip("|").split("|")]

    def flush():
        if not table:
            return
        head, sep, body = cells(table[0]), cells(table[1]) if len(table) > 1 else [], table[2:]
        right = [c.endswith(":") for c in sep]
        td = lambda i, c: f'<td class="n">{esc(c)}</td>' if i < len(right) and right[i] else f"<td>{esc(c)}</td>"
        out.append("<table><tr>" + "".join(f"<th>{esc(c)}</th>" for c in head) + "</tr>"
                   + "".join("<tr>" + "".join(td(i, c) for i, c in enumerate(cells(r))) + "</tr>" for r in body)
                   + "</table>")
        table.clear()

    for line in md.splitlines():
        if line.lstrip().startswith("|"):
            table.append(line)
            continue
        flush()
        if line.strip():
            out.append(f"<p>{esc(line)}</p>")
    flush()
    return "\n".join(out)


def report_html(stats: dict, stats_md: str, records: list[dict], pictures: dict) -> str:
    """The report: the paper's tables, then per mesh its rounds and before/after pictures.
    `pictures`: mesh name -> list of (caption, before png path, after png path) relative to OUT."""
    esc = html.escape
    rows = []
    for r in records:
        name = r["name"]
        status = r["status"]
        detail = r.get("error") or ", ".join(
            f"round {rd['round']}: {rd['broken_points']} broken points"
            + (f", fixed {sum(1 for e in rd.get('regions', []) if e.get('fixed_by'))}/{len(rd.get('regions', []))} regions"
               if rd.get("regions") else "")
            for rd in r.get("rounds", []))
        pics = "".join(
            f'<figure><img src="{esc(b)}" alt="before"><img src="{esc(a)}" alt="after">'
            f"<figcaption>{esc(c)}</figcaption></figure>" for c, b, a in pictures.get(name, []))
        rows.append(f'<section class="{esc(status)}"><h3>{esc(name)} — {esc(status)}</h3>'
                    f"<p>{esc(detail)}</p>{pics}</section>")
    md_html = markdown_tables_html(stats_md)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>meshfim repair report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; color: #222; }}
table {{ border-collapse: collapse; margin: 1em 0; }}
th, td {{ border: 1px solid #ccc; padding: .2em .6em; text-align: left; }}
td.n {{ text-align: right; }} th {{ background: #f5f5f5; }}
section {{ border-top: 1px solid #ddd; padding: .5em 0; }}
section.error h3 {{ color: #a00; }} section.broken h3 {{ color: #b60; }} section.repaired h3 {{ color: #070; }}
figure {{ display: inline-block; margin: .5em; }} img {{ width: 256px; height: 256px; border: 1px solid #ccc; }}
</style></head><body>
<h1>meshfim repair report</h1>
<p>{stats['total']} meshes; {stats['repaired']} repaired, {stats['still_broken']} still broken,
{stats['never_damaged']} never damaged, {stats['errors']} errors. Left: before, right: after
(back faces dark red, the repaired region blue).</p>
{md_html}
{''.join(rows)}
</body></html>
"""
