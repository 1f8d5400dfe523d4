"""Exact point-to-surface distances (closest points on triangles), vectorized."""
from __future__ import annotations

import itertools

import numpy as np

from .graph import unique_pairs


# (point, triangle) pairs measured at once: closest_points_on_triangles holds about twenty
# (pairs, 3) float64 temporaries, so 2^18 pairs is about 130 MB; 2 x 10^6 was 1.5 GB and, with
# a 10^6-triangle reference's structures, a repair went over 3 GB
PAIR_CHUNK = 1 << 18


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point of each triangle (a, b, c) to p, all arrays (n, 3) (Ericson, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        res = a + ab * v[:, None] + ac * w[:, None]          # interior
        # edges
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_bc = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
    e_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    res = np.where(e_bc[:, None], b + (c - b) * t_bc[:, None], res)
    e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    res = np.where(e_ac[:, None], a + ac * t_ac[:, None], res)
    e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    res = np.where(e_ab[:, None], a + ab * t_ab[:, None], res)
    # vertices
    res = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, res)
    res = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, res)
    res = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, res)
    return res


def _closest_in_chunks(points: np.ndarray, tv: np.ndarray, chunk: int):
    """For chunks of points: (slice, closest points (n, T, 3) on each of the T triangles tv)."""
    step = max(1, chunk // len(tv))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        n, t = len(p), len(tv)
        rep = np.repeat(p, t, axis=0)
        a, b, c = (np.tile(tv[:, i], (n, 1)) for i in range(3))
        yield slice(s, s + n), closest_points_on_triangles(rep, a, b, c).reshape(n, t, 3)


def closest_on_triangles(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray,
                         max_dist: float = np.inf, chunk: int = PAIR_CHUNK,
                         facing: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(distance (n,), closest point (n, 3)) from each point to the nearest of the triangles
    (exact).  Triangles whose bounding box is farther than `max_dist` from every point's
    bounding box are skipped, so beyond `max_dist` a point may get inf and NaN (use it when only
    "within d" matters).  With `facing` = (point normals (n, 3), triangle normals (T, 3)), a
    point only looks at the triangles facing its way (positive dot product)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dist = np.full(len(points), np.inf)
    near = np.full((len(points), 3), np.nan)
    if len(points) == 0 or len(tris) == 0:
        return dist, near
    tv = vertices[tris]                                   # (T, 3, 3)
    if np.isfinite(max_dist):
        lo, hi = points.min(0) - max_dist, points.max(0) + max_dist
        keep = (tv.min(1) <= hi).all(1) & (tv.max(1) >= lo).all(1)
        tv = tv[keep]
        if facing is not None:
            facing = (facing[0], facing[1][keep])
        if len(tv) == 0:
            return dist, near
    for sl, cp in _closest_in_chunks(points, tv, chunk):
        d = np.linalg.norm(cp - points[sl, None], axis=2)
        if facing is not None:
            d = np.where(facing[0][sl] @ facing[1].T > 0, d, np.inf)
        j = d.argmin(1)
        dist[sl] = d[np.arange(len(j)), j]
        near[sl] = cp[np.arange(len(j)), j]
    return dist, near


def segment_distance(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(n,) distance of each point P to the nearest of the segments A[i] -> B[i]."""
    best = np.full(len(P), np.inf)
    d = B - A
    dd = np.maximum((d * d).sum(1), 1e-30)
    step = 4096                                    # chunks of points too: (4096, 256, 3) at most,
    for s in range(0, len(A), 256):                # not (n, 256, 3) for a dense reference's n
        for p in range(0, len(P), step):
            Pp = P[p:p + step]
            t = np.clip(np.einsum("nmk,mk->nm", Pp[:, None] - A[None, s:s + 256], d[s:s + 256]) / dd[s:s + 256], 0, 1)
            q = A[None, s:s + 256] + t[..., None] * d[None, s:s + 256]
            best[p:p + step] = np.minimum(best[p:p + step], np.linalg.norm(Pp[:, None] - q, axis=2).min(1))
    return best


def segments_along(P: np.ndarray, Q: np.ndarray, A: np.ndarray, B: np.ndarray, tol: float) -> np.ndarray:
    """(n,) bool: does each segment P[i] -> Q[i] lie along the segments A[j] -> B[j] (its
    ends and midpoint each within `tol` of one of them)?"""
    if len(P) == 0 or len(A) == 0:
        return np.zeros(len(P), bool)
    d = segment_distance(np.concatenate([P, Q, (P + Q) / 2]), A, B).reshape(3, -1)
    return (d <= tol).all(0)


def distance_to_triangles(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray,
                          max_dist: float = np.inf, chunk: int = PAIR_CHUNK) -> np.ndarray:
    """Distance from each point to the nearest of the triangles (exact); see
    `closest_on_triangles` for `max_dist`."""
    return closest_on_triangles(points, vertices, tris, max_dist, chunk)[0]


def bisect_triangles(tv: np.ndarray, max_radius: float, max_pieces: int = 4_000_000):
    """Triangles `tv` (T, 3, 3) cut by longest-edge bisection until every piece's corners lie
    within `max_radius` of its centroid (or the pieces number `max_pieces`): (pieces (P, 3, 3),
    the triangle each piece came from (P,)).  The pieces cover each triangle exactly, so a point's
    distance to a triangle is its distance to the nearest of its pieces."""
    tv = np.asarray(tv, dtype=np.float64)
    owner = np.arange(len(tv))
    done_v, done_o = [], []
    while len(tv):
        centre = tv.mean(1)
        radius = np.linalg.norm(tv - centre[:, None], axis=2).max(1)
        big = radius > max_radius
        if not big.any() or sum(map(len, done_o)) + len(tv) + big.sum() > max_pieces:
            done_v.append(tv)
            done_o.append(owner)
            break
        done_v.append(tv[~big])
        done_o.append(owner[~big])
        t, o = tv[big], owner[big]
        # corners rolled so the longest edge runs from corner 1 to corner 2; cut it at its middle
        edge = np.linalg.norm(t[:, [2, 0, 1]] - t[:, [1, 2, 0]], axis=2)      # edge opposite each corner
        first = edge.argmax(1)
        t = t[np.arange(len(t))[:, None], (first[:, None] + np.arange(3)) % 3]
        mid = (t[:, 1] + t[:, 2]) / 2
        tv = np.concatenate([np.stack([t[:, 0], t[:, 1], mid], 1), np.stack([t[:, 0], mid, t[:, 2]], 1)])
        owner = np.concatenate([o, o])
    if not done_v:
        return np.zeros((0, 3, 3)), np.zeros(0, np.int64)
    return np.concatenate(done_v), np.concatenate(done_o)


def _pairs_within(points: np.ndarray, tv: np.ndarray, eps: float, chunk: int, skip: np.ndarray | None = None):
    """Chunks of (point, triangle) pairs closer than eps (exact), triangles `tv` (T, 3, 3); a
    pair may come more than once.  Only the pairs that can be that close are measured: a point
    within eps of a triangle is within eps + R of its centroid, R the farthest corner's distance
    from it (a KD-tree on the points finds them).  A long or large triangle would make that ball
    hold most of the points (a fan of slivers: every pair), so triangles are first bisected into
    pieces of R at most a few eps or the points' own spacing, whichever is larger: the work
    grows with the pairs that are near, not with points x triangles.  `skip` (n,) bool: points
    that need no more pairs (read each chunk)."""
    from scipy.spatial import cKDTree

    lo, hi = points.min(0) - eps, points.max(0) + eps
    keep = np.flatnonzero((tv.min(1) <= hi).all(1) & (tv.max(1) >= lo).all(1))
    if len(keep) == 0:
        return
    tree = cKDTree(points)
    if len(points) > 1:
        spacing = float(np.median(tree.query(points, k=2)[0][:, 1]))
    else:
        spacing = 0.0
    pieces, owner = bisect_triangles(tv[keep], max(4 * eps, 4 * spacing, 1e-12))
    owner = keep[owner]
    centre = pieces.mean(1)
    radius = np.linalg.norm(pieces - centre[:, None], axis=2).max(1) + eps
    step = max(1, chunk // 64)
    for s in range(0, len(pieces), step):
        balls = tree.query_ball_point(centre[s:s + step], radius[s:s + step], return_sorted=False)
        sizes = np.fromiter(map(len, balls), np.int64, len(balls))
        if not sizes.any():
            continue
        pi = np.fromiter(itertools.chain.from_iterable(balls), np.int64, int(sizes.sum()))
        si = s + np.repeat(np.arange(len(balls)), sizes)
        if skip is not None:
            pi, si = pi[~skip[pi]], si[~skip[pi]]
        for a in range(0, len(pi), chunk):          # bounded memory however many pairs are near
            p, q = pi[a:a + chunk], si[a:a + chunk]
            cp = closest_points_on_triangles(points[p], pieces[q, 0], pieces[q, 1], pieces[q, 2])
            hit = np.linalg.norm(cp - points[p], axis=1) <= eps
            yield p[hit], owner[q[hit]]


def within_distance(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray, eps: float,
                    chunk: int = PAIR_CHUNK, facing: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Whether each point lies within eps of one of the triangles (exact, as
    `distance_to_triangles(...) <= eps`), measuring only the pairs that can be that close.
    With `facing` = (point normals (n, 3), triangle normals (T, 3)), only triangles facing the
    point's way (positive dot product) count, as in `closest_on_triangles`."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(points), bool)
    if len(points) == 0 or len(tris) == 0:
        return out
    for pi, ti in _pairs_within(points, vertices[tris], eps, chunk, skip=out):
        if facing is not None:
            pi = pi[np.einsum("ij,ij->i", facing[0][pi], facing[1][ti]) > 0]
        out[pi] = True              # points already found need no more pairs
    return out


def labels_within(points: np.ndarray, vertices: np.ndarray, tris: np.ndarray, labels: np.ndarray,
                  eps: float, chunk: int = PAIR_CHUNK) -> np.ndarray:
    """How many distinct `labels` (one per triangle, e.g. its connected part) the triangles
    within eps of each point carry (exact distances)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(tris) == 0:
        return np.zeros(len(points), np.int64)
    found = [np.stack([pi, labels[ti]], 1) for pi, ti in _pairs_within(points, vertices[tris], eps, chunk)]
    pairs = unique_pairs(np.concatenate(found)) if found else np.zeros((0, 2), np.int64)
    return np.bincount(pairs[:, 0], minlength=len(points))


class TriangleLocator:
    """Exact closest points on a triangle set, through a KD-tree of samples: the triangles are
    sampled (corners, centroid, and fans of points at most `spacing` apart), so the closest
    triangle of a point at distance D owns a sample within D + spacing, and the nearest sample
    is at least D away: the triangles of the samples within (nearest sample + spacing) hold the
    answer."""

    def __init__(self, vertices: np.ndarray, tris: np.ndarray, spacing: float,
                 box: tuple[np.ndarray, np.ndarray] | None = None):
        """`box` (lo, hi): when `tris` are a larger set's triangles reaching into that box,
        `distance_near` can tell which points they answer for."""
        from scipy.spatial import cKDTree

        from .sampling import sample_segments

        self.box = box
        self.tv = vertices[tris]                                        # (T, 3, 3)
        a, b, c = self.tv[:, 0], self.tv[:, 1], self.tv[:, 2]
        self.normals = np.cross(b - a, c - a)
        # spokes from each triangle's first corner to points of its opposite edge
        on_edge, edge_of = sample_segments(b, c, spacing)
        fan, fan_of = sample_segments(a[edge_of], on_edge, spacing)
        self.owner = np.concatenate([edge_of[fan_of], np.arange(len(tris))])
        self.tree = cKDTree(np.concatenate([fan, self.tv.mean(1)]))
        # no two neighbouring samples of a triangle are farther apart than its longest edge
        longest = np.linalg.norm(self.tv - np.roll(self.tv, 1, axis=1), axis=2).max() if len(tris) else 0.0
        self.spacing = min(spacing, float(longest))

    def candidates(self, points: np.ndarray, k: int = 16) -> np.ndarray:
        """(n, k') triangle ids per point, -1 padded, that hold each point's closest triangle."""
        n, m = len(points), len(self.owner)
        k = min(k, m)
        d, j = self.tree.query(points, k=k)
        d, j = d.reshape(n, k), j.reshape(n, k)
        short = d[:, -1] <= d[:, 0] + self.spacing        # the ball may hold more samples than k
        while short.any() and k < m:
            k = min(4 * k, m)
            d2, j2 = self.tree.query(points[short], k=k)
            d = np.pad(d, ((0, 0), (0, k - d.shape[1])), constant_values=np.inf)
            j = np.pad(j, ((0, 0), (0, k - j.shape[1])), constant_values=m)
            d[short], j[short] = d2.reshape(-1, k), j2.reshape(-1, k)
            short = short & (d[:, -1] <= d[:, 0] + self.spacing)
        keep = (d <= d[:, :1] + self.spacing) & (j < m)
        owner = np.append(self.owner, -1)
        tri = np.sort(np.where(keep, owner[np.minimum(j, m)], -1), axis=1)
        tri[:, 1:][tri[:, 1:] == tri[:, :-1]] = -1          # each triangle once per point
        tri = -np.sort(-tri, axis=1)
        return tri[:, :max(1, int((tri >= 0).sum(1).max()))]

    def closest(self, points: np.ndarray, normals: np.ndarray | None = None):
        """(distance (n,), closest point (n, 3)).  With `normals` (n, 3), only triangles facing
        the point's way (positive dot product) count, looked for among the candidates of the
        closest triangle overall: a point with none of them there gets inf and NaN."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        if n == 0 or len(self.owner) == 0:
            return np.full(n, np.inf), np.full((n, 3), np.nan)
        cand = self.candidates(points)
        k = cand.shape[1]
        flat = np.maximum(cand.reshape(-1), 0)
        rep = np.repeat(points, k, axis=0)
        cp = closest_points_on_triangles(rep, self.tv[flat, 0], self.tv[flat, 1], self.tv[flat, 2]).reshape(n, k, 3)
        d = np.where(cand >= 0, np.linalg.norm(cp - points[:, None], axis=2), np.inf)
        if normals is not None:
            d = np.where(np.einsum("nkj,nj->nk", self.normals[np.maximum(cand, 0)], normals) > 0, d, np.inf)
        j = d.argmin(1)
        dist = d[np.arange(n), j]
        near = np.where(np.isfinite(dist)[:, None], cp[np.arange(n), j], np.nan)
        return dist, near


def distance_near(points: np.ndarray, locator: TriangleLocator, vertices: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the triangles `tris`, of which `locator` holds the
    ones reaching into its box [lo, hi]: a point whose distance to the locator's triangles is
    within its distance to the box's outside has its answer there (a nearer triangle would
    reach into the box and be among them); the others are measured against every triangle."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d, _ = locator.closest(points)
    lo, hi = locator.box
    inside = np.minimum(points - lo, hi - points).min(1)
    far = ~(d <= inside)
    if far.any():
        d[far] = distance_to_triangles(points[far], vertices, tris)
    return d


class TriangleIndex:
    """Exact nearest-triangle queries on one fixed triangle set, built once and asked many times
    (a dense reference of 10^6 triangles: each query costs the triangles near the point, never
    all of them).  The triangles are cut by longest-edge bisection into pieces of radius at most
    R (corners from centroid), and a KD-tree holds the pieces' centroids: a triangle within d of
    a point has a piece whose centroid is within d + R of it.  Distances are always measured to
    the whole triangles, as `closest_on_triangles` does, and ties go to the lowest triangle id,
    so the answers are the brute-force ones."""

    def __init__(self, vertices: np.ndarray, tris: np.ndarray, normals: np.ndarray | None = None,
                 piece_radius: float | None = None, max_pieces: int = 4_000_000):
        """`normals` (T, 3): the triangles' normals, for the facing queries.  `piece_radius`:
        R, where the queries ask within a known small distance of large triangles (a low-poly
        mesh's); by default twice the median triangle's radius."""
        from scipy.spatial import cKDTree

        self.tv = np.asarray(vertices, dtype=np.float64)[tris]                # (T, 3, 3)
        self.normals = normals
        if len(self.tv) == 0:
            self.R, self.owner, self.tree = 0.0, np.zeros(0, np.int64), None
            return
        centre = self.tv.mean(1)
        radius = np.linalg.norm(self.tv - centre[:, None], axis=2).max(1)
        # pieces about the size of a typical triangle, and never so many that the index
        # outgrows the reference: a few large triangles among small ones are cut, the rest stay
        area = 0.5 * np.linalg.norm(np.cross(self.tv[:, 1] - self.tv[:, 0], self.tv[:, 2] - self.tv[:, 0]), axis=1)
        wanted = 2.0 * float(np.median(radius)) if piece_radius is None else piece_radius
        limit = max(wanted, float(np.sqrt(area.sum() / (max_pieces / 4))), 1e-12)
        pieces, self.owner = bisect_triangles(self.tv, limit, max_pieces)
        pc = pieces.mean(1)
        self.R = float(np.linalg.norm(pieces - pc[:, None], axis=2).max())
        self.tree = cKDTree(pc)
        self.middle, self.half = (pc.max(0) + pc.min(0)) / 2, (pc.max(0) - pc.min(0)) / 2

    def __len__(self) -> int:
        return len(self.tv)

    def _pairs(self, points: np.ndarray, radius: np.ndarray, chunk: int):
        """Chunks of (point, triangle) pairs of the triangles with a piece's centroid within
        radius[i] of point i (a pair may come more than once)."""
        n = len(points)
        sizes = self.tree.query_ball_point(points, radius, return_length=True)
        start = 0
        while start < n:
            stop = start + 1
            total = int(sizes[start])
            while stop < n and total + sizes[stop] <= chunk:
                total += int(sizes[stop])
                stop += 1
            balls = self.tree.query_ball_point(points[start:stop], radius[start:stop], return_sorted=False)
            pi = np.repeat(np.arange(start, stop), sizes[start:stop])
            ti = self.owner[np.fromiter(itertools.chain.from_iterable(balls), np.int64, len(pi))]
            if len(pi):
                yield pi, ti
            start = stop

    def _distances(self, pi: np.ndarray, ti: np.ndarray, points: np.ndarray):
        t = self.tv[ti]
        cp = closest_points_on_triangles(points[pi], t[:, 0], t[:, 1], t[:, 2])
        return np.linalg.norm(cp - points[pi], axis=1), cp

    def closest(self, points: np.ndarray, max_dist: float = np.inf, facing: np.ndarray | None = None,
                chunk: int = PAIR_CHUNK):
        """(distance (n,), closest point (n, 3), triangle (n,)) of each point's nearest
        triangle, as `closest_on_triangles`: a point with none within `max_dist` gets inf, NaN
        and -1.  `facing` (n, 3) or (3,): only triangles whose normal has a positive dot
        product with the point's count."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        dist, near, tri = np.full(n, np.inf), np.full((n, 3), np.nan), np.full(n, -1, np.int64)
        if n == 0 or self.tree is None:
            return dist, near, tri
        if facing is not None:
            facing = np.broadcast_to(np.asarray(facing, dtype=np.float64), (n, 3))
        # a point's nearest triangle is no farther than the nearest piece centroid; a point
        # with no centroid within max_dist + R has no triangle within max_dist (the bound
        # also cuts the tree's search short for such points: most of a graft's strip probes)
        c0, _ = self.tree.query(points, k=1, distance_upper_bound=max_dist + self.R)
        reach = np.minimum(c0, max_dist)
        todo = np.flatnonzero(np.isfinite(c0))
        while len(todo):
            radius = reach[todo] + self.R
            best = np.full(len(todo), np.inf)
            for pi, ti in self._pairs(points[todo], radius, chunk):
                if facing is not None:
                    keep = np.einsum("ij,ij->i", facing[todo[pi]], self.normals[ti]) > 0
                    pi, ti = pi[keep], ti[keep]
                    if not len(pi):
                        continue
                d, cp = self._distances(pi, ti, points[todo])
                d = np.where(d <= max_dist, d, np.inf)
                order = np.lexsort((ti, d, pi))           # per point: nearest first, then lowest id
                first = order[np.r_[True, pi[order][1:] != pi[order][:-1]]]
                p = pi[first]
                better = d[first] < best[p]
                p, first = p[better], first[better]
                best[p] = d[first]
                dist[todo[p]], near[todo[p]], tri[todo[p]] = d[first], cp[first], ti[first]
            # facing only: the nearest facing triangle may lie past the ball; widen it to that
            # distance, or, where none faced, to twice the ball (up to max_dist)
            if facing is None:
                break
            grown = np.minimum(np.maximum(2 * reach[todo], reach[todo] + self.R), max_dist)
            need = np.where(np.isfinite(best), best, grown)
            # a ball past every centroid already held every triangle
            every = np.linalg.norm(np.abs(points[todo] - self.middle) + self.half, axis=1) <= reach[todo]
            again = (need > reach[todo]) & ~every
            reach[todo[again]] = need[again]
            todo = todo[again]
        return dist, near, tri

    def distance(self, points: np.ndarray, max_dist: float = np.inf) -> np.ndarray:
        """Distance to the nearest triangle (inf past `max_dist`)."""
        return self.closest(points, max_dist)[0]

    def pairs_within(self, points: np.ndarray, eps: float, chunk: int = PAIR_CHUNK):
        """Chunks of every (point, triangle) pair closer than eps (a pair may come more than once)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0 or self.tree is None:
            return
        radius = np.full(len(points), eps + self.R)
        for pi, ti in self._pairs(points, radius, chunk):
            d, _ = self._distances(pi, ti, points)
            hit = d <= eps
            yield pi[hit], ti[hit]

    def within(self, points: np.ndarray, eps: float, facing: np.ndarray | None = None) -> np.ndarray:
        """Whether each point lies within eps of a triangle (facing its way, with `facing`)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(points)
        out = np.zeros(n, bool)
        if n == 0 or self.tree is None:
            return out
        if facing is not None:
            facing = np.broadcast_to(np.asarray(facing, dtype=np.float64), (n, 3))
        step = PAIR_CHUNK // 4                       # the first pass measures 4 pairs per point
        if n > step:
            for s in range(0, n, step):
                out[s:s + step] = self.within(points[s:s + step], eps, None if facing is None else facing[s:s + step])
            return out

        def hits(pi, ti):
            ok = self._distances(pi, ti, points)[0] <= eps
            if facing is not None:
                ok &= np.einsum("ij,ij->i", facing[pi], self.normals[ti]) > 0
            return pi[ok]

        # most points that are near are near one of their nearest pieces' triangles: those
        # first, then the whole ball only for the others
        k = min(4, len(self.owner))
        d, j = self.tree.query(points, k=k, distance_upper_bound=eps + self.R)
        d, j = d.reshape(n, k), j.reshape(n, k)
        pi, slot = np.nonzero(np.isfinite(d))
        out[hits(pi, self.owner[j[pi, slot]])] = True
        rest = np.flatnonzero(~out & np.isfinite(d[:, 0]))
        for pi, ti in self._pairs(points[rest], np.full(len(rest), eps + self.R), PAIR_CHUNK):
            out[hits(rest[pi], ti)] = True
        return out

    def labels_within(self, points: np.ndarray, eps: float, labels: np.ndarray) -> np.ndarray:
        """How many distinct `labels` (one per triangle) the triangles within eps of each point carry."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        found = [np.stack([pi, labels[ti]], 1) for pi, ti in self.pairs_within(points, eps)]
        pairs = unique_pairs(np.concatenate(found)) if found else np.zeros((0, 2), np.int64)
        return np.bincount(pairs[:, 0], minlength=len(points)) if len(points) else np.zeros(0, np.int64)


def mesh_index(mesh, piece_radius: float | None = None) -> TriangleIndex:
    """The `TriangleIndex` of a PolyMesh's render triangles (with their normals, for the facing
    queries), built once per mesh object and piece radius."""
    from .triangulate import triangle_normals, triangulate

    return mesh.cached(("triangle_index", piece_radius),
                       lambda: TriangleIndex(mesh.vertices, triangulate(mesh)[0], triangle_normals(mesh), piece_radius))
