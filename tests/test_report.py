"""The batch's report (pipeline/report.py): HTML tables and region pictures."""
from __future__ import annotations

import numpy as np

from pipeline.report import markdown_tables_html, render_region
from pipeline.stats import repair_stats, stats_markdown

from conftest import cube_sphere


def _records():
    region = {"fixed_by": "liepa", "target_faces": 12, "faces_out": 20, "faces_added": 8, "face_budget": 24}
    return [{"name": "a<b>.obj", "status": "repaired", "fixed_round": 1, "faces_in": 100, "faces_out": 108,
             "faces_changed": 0, "rounds": [{"round": 1, "clusters": 1, "regions": [region]}],
             "seconds": {"total": 1.0}},
            {"name": "c.obj", "status": "clean", "faces_in": 50, "faces_out": 50, "rounds": [{"round": 1, "clusters": 0}]}]


def test_the_stats_count_the_faces_each_region_added_and_those_over_budget():
    recs = _records()
    s = repair_stats(recs, 4)
    assert s["faces"] == {"in": 150, "out": 158, "added_per_region_max": 8, "added_per_region_mean": 8.0,
                          "regions_over_budget": 0}
    recs[0]["rounds"][0]["regions"][0]["face_budget"] = 19
    assert repair_stats(recs, 4)["faces"]["regions_over_budget"] == 1
    assert "| 100 → 108 |" in stats_markdown(s, recs)


def test_the_reports_tables_are_html_tables_with_every_cell_escaped():
    recs = _records()
    md = stats_markdown(repair_stats(recs, 4), recs)
    out = markdown_tables_html(md)
    n_tables = sum(1 for block in md.split("\n\n") if block.lstrip().startswith("|"))
    assert out.count("<table>") == n_tables == 3 and "<pre>" not in out and "|---" not in out
    assert "<td>a&lt;b&gt;.obj</td>" in out and "a<b>" not in out
    assert '<td class="n">100 → 108</td>' in out            # a right-aligned column stays so
    assert "<p>Regions fixed by repairer: liepa 1</p>" in out


def test_a_region_picture_tints_the_highlighted_faces_blue_and_only_those():
    """The sphere seen from +z: the faces whose centre is nearest the camera, highlighted,
    come out blue; without a highlight nothing is."""
    mesh = cube_sphere(6)
    c = mesh.face_centroids()
    near = np.flatnonzero(c[:, 2] > 0.9)
    blue = lambda img: ((img[..., 2].astype(int) - img[..., 0]) > 40).sum()
    plain = render_region(mesh, np.zeros(3), np.array([0, 0, 1.0]), 1.0)
    marked = render_region(mesh, np.zeros(3), np.array([0, 0, 1.0]), 1.0, highlight=near)
    assert blue(plain) == 0 and blue(marked) > 500
    assert np.array_equal(plain[blue_mask := ((marked[..., 2].astype(int) - marked[..., 0]) <= 40)],
                          marked[blue_mask])              # every other pixel as it was
