"""Red-green edge splitting of a triangle set with its boundary kept (the fills' and the
graft's refinement toward a reference)."""
from __future__ import annotations

import numpy as np

from .graph import unique_pairs


def split_edges(vertices: np.ndarray, tris: np.ndarray, max_edge: float, levels: int = 3, split_if=None):
    """Red-green refinement of a triangle set: every interior edge longer than `max_edge`
    (or, with `split_if(vertices, edges) -> mask`, every interior edge it picks) is split at
    its midpoint (a triangle with 3 split edges becomes 4, with 2 becomes 3, with 1 becomes
    2), up to `levels` times.  Boundary edges (used by one triangle: a fill's loop) are never
    split, so a fill stays welded to its loop with no T-junction; interior chords across a
    hole get vertices that can then be moved onto the surface.  Winding is kept.
    Returns (new vertex coordinates (N, 3), triangles indexing vertices then the new ones)."""
    base = len(vertices)
    allv = np.asarray(vertices, dtype=np.float64)
    cur = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    for _ in range(levels):
        e = np.stack([cur, np.roll(cur, -1, axis=1)], 2).reshape(-1, 2)        # (3T, 2): ab, bc, ca
        key = np.sort(e, 1)
        uniq, inv, cnt = unique_pairs(key, return_inverse=True, return_counts=True)
        inv = inv.reshape(-1)
        if split_if is None:
            split = (cnt >= 2) & (np.linalg.norm(allv[uniq[:, 0]] - allv[uniq[:, 1]], axis=1) > max_edge)
        else:
            split = (cnt >= 2) & split_if(allv, uniq)
        if not split.any():
            break
        mid = np.full(len(uniq), -1, np.int64)
        mid[split] = len(allv) + np.arange(int(split.sum()))
        allv = np.concatenate([allv, allv[uniq[split]].mean(1)])
        s = split[inv].reshape(-1, 3)                 # per triangle: ab, bc, ca split?
        m = mid[inv].reshape(-1, 3)
        # rotate each triangle so its split edges come first (1: ab; 2: ab and bc)
        code = s.sum(1)
        r = np.zeros(len(cur), np.int64)
        one = code == 1
        r[one] = np.argmax(s[one], 1)
        two = code == 2
        r[two] = (np.argmin(s[two], 1) + 1) % 3        # the unsplit edge becomes ca
        idx = (r[:, None] + np.arange(3)) % 3
        t = np.take_along_axis(cur, idx, 1)
        mm = np.take_along_axis(m, idx, 1)
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        m0, m1, m2 = mm[:, 0], mm[:, 1], mm[:, 2]
        out = [cur[code == 0]]
        out += [np.stack([a, m0, c], 1)[one], np.stack([m0, b, c], 1)[one]]
        out += [np.stack([a, m0, c], 1)[two], np.stack([m0, b, m1], 1)[two], np.stack([m0, m1, c], 1)[two]]
        three = code == 3
        out += [np.stack([a, m0, m2], 1)[three], np.stack([m0, b, m1], 1)[three],
                np.stack([m2, m1, c], 1)[three], np.stack([m0, m1, m2], 1)[three]]
        cur = np.concatenate(out)
    return allv[base:], cur
