"""The paper's repair tables (App. "Repair Results") from the per-mesh records."""
from __future__ import annotations


def repair_stats(records: list[dict], T: int) -> dict:
    ok = [r for r in records if r["status"] != "error"]
    damaged = [r for r in ok if r["status"] != "clean"]
    repaired = [r for r in damaged if r["status"] == "repaired"]
    per_round = []
    cum = 0
    for t in range(1, T + 1):
        new = sum(1 for r in repaired if r.get("fixed_round") == t)
        cum += new
        per_round.append({"round": t, "newly_fixed": new, "cumulative_fixed": cum,
                          "cumulative_pct": round(100 * cum / len(damaged), 1) if damaged else 0.0})
    by_repairer: dict = {}
    added, over = [], 0
    for r in ok:
        for rd in r.get("rounds", []):
            for e in rd.get("regions", []):
                if e.get("fixed_by"):
                    by_repairer[e["fixed_by"]] = by_repairer.get(e["fixed_by"], 0) + 1
                    added.append(e.get("faces_added", 0))
                    over += e.get("faces_out", 0) > e.get("face_budget", float("inf"))
    return {
        "total": len(records),
        "errors": len(records) - len(ok),
        "initially_damaged": len(damaged),
        "never_damaged": len(ok) - len(damaged),
        "repaired": len(repaired),
        "still_broken": len(damaged) - len(repaired),
        "repaired_pct_of_damaged": round(100 * len(repaired) / len(damaged), 1) if damaged else 0.0,
        "per_round": per_round,
        "regions_fixed_by": by_repairer,
        # the low-poly kept low-poly: faces in and out over the meshes, faces each fixed region
        # added (its patch less the target it replaced), and regions over their face budget
        "faces": {"in": sum(r.get("faces_in", 0) for r in ok), "out": sum(r.get("faces_out", 0) for r in ok),
                  "added_per_region_max": max(added, default=0),
                  "added_per_region_mean": round(sum(added) / len(added), 2) if added else 0.0,
                  "regions_over_budget": int(over)},
        "seconds": {k: round(sum(r.get("seconds", {}).get(k, 0.0) for r in ok), 2)
                    for k in ("detect", "generate", "gate", "total")},
    }


def stats_markdown(s: dict, records: list[dict]) -> str:
    n = s["total"] - s["errors"]
    pct = lambda a, b: f"{100 * a / b:.1f}%" if b else "-"
    lines = [
        "| Category | Count | Percentage |", "|---|---:|---|",
        f"| Total objects | {s['total']} | --- |",
        f"| Initially damaged | {s['initially_damaged']} | {pct(s['initially_damaged'], n)} |",
        f"| Never damaged (no defects detected) | {s['never_damaged']} | {pct(s['never_damaged'], n)} |",
        f"| Successfully repaired | {s['repaired']} | {pct(s['repaired'], s['initially_damaged'])} of damaged |",
        f"| Still broken after {len(s['per_round'])} rounds | {s['still_broken']} | "
        f"{pct(s['still_broken'], s['initially_damaged'])} of damaged |",
        f"| Errors (not processed) | {s['errors']} | --- |",
        "", "| Round | Newly Fixed | Cumulative Fixed | Cumulative % |", "|---|---:|---:|---:|",
    ]
    lines += [f"| {r['round']} | {r['newly_fixed']} | {r['cumulative_fixed']} | {r['cumulative_pct']}% |"
              for r in s["per_round"]]
    f = s.get("faces", {})
    lines += ["", "Regions fixed by repairer: " + (", ".join(f"{k} {v}" for k, v in s["regions_fixed_by"].items()) or "none"),
              "", f"Faces: {f.get('in', 0)} in, {f.get('out', 0)} out; per fixed region at most "
              f"{f.get('added_per_region_max', 0)} added (mean {f.get('added_per_region_mean', 0.0)}); "
              f"{f.get('regions_over_budget', 0)} regions over the face budget",
              "", "| Mesh | Status | Defects found per round | Fixed by | Faces changed | Faces in → out | Seconds |",
              "|---|---|---|---|---:|---:|---:|"]
    for r in records:
        if r["status"] == "error":
            lines.append(f"| {r['name']} | error: {r['error']} | | | | | |")
            continue
        found = ", ".join(str(rd["clusters"]) for rd in r.get("rounds", []))
        fixers = ", ".join(e["fixed_by"] for rd in r.get("rounds", []) for e in rd.get("regions", []) if e.get("fixed_by"))
        inout = f"{r['faces_in']} → {r['faces_out']}" if "faces_in" in r else "-"
        lines.append(f"| {r['name']} | {r['status']} | {found} | {fixers or '-'} | {r.get('faces_changed', 0)} "
                     f"| {inout} | {r.get('seconds', {}).get('total', 0):.1f} |")
    return "\n".join(lines) + "\n"
