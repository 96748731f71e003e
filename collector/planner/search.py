"""Open-path tour search on a cost matrix: seeds, then vectorised 2-opt and or-opt; the MST lower bound.

Node 0 is the fixed first node (the drone's position). The local search works on an extended matrix
with one more, virtual, free end node (cost 0 to all), which turns the open path into a closed one.
The lower bound is the minimum spanning tree (scipy) of the straight-line graph including the start:
a Hamiltonian path from the start is a spanning tree and detours only add time, so MST <= optimum.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree

_EPS = 1e-9


def _apply_reversals(path: np.ndarray, i: np.ndarray, j: np.ndarray, delta: np.ndarray) -> bool:
    """Apply the improving reversals path[i..j], best first, skipping any that overlap one taken."""
    good = np.flatnonzero(delta < -_EPS)
    if good.size == 0:
        return False
    taken: list[tuple[int, int]] = []
    for g in good[np.argsort(delta[good])][:256]:
        lo, hi = int(i[g]) - 1, int(j[g]) + 1  # the two removed edges lie within [lo, hi]
        if all(hi < a or lo > b for a, b in taken):
            path[lo + 1:hi] = path[lo + 1:hi][::-1].copy()
            taken.append((lo, hi))
    return True


def _two_opt(path: np.ndarray, c: np.ndarray, k: int = 12) -> bool:
    """Open-path 2-opt, path[0] fixed, virtual free end node = len(c) - 1 (cost 0 to all).

    Reversing path[i..j] swaps edges (i-1, i), (j, j+1) for (i-1, j), (i, j+1). Candidate moves come
    from each node's k nearest neighbours (cheap); once those are exhausted one full O(n^2) pass
    confirms a true 2-opt optimum.
    """
    end = len(c) - 1
    m = len(path)
    real = c[:end, :end]
    nbrs = np.argpartition(real + np.diag(np.full(end, np.inf)), min(k, end - 1) - 1, axis=1)[:, :k]
    improved = False
    while True:
        ext = np.append(path, end)
        pos = np.empty(len(c), int)
        pos[ext] = np.arange(m + 1)
        x = np.repeat(pos[path], nbrs.shape[1])
        y = pos[nbrs[path].ravel()]
        x, y = np.minimum(x, y), np.maximum(x, y)  # new edge joins positions x < y
        i = np.concatenate([x + 1, x])
        j = np.concatenate([y, y - 1])
        ok = (i >= 1) & (j > i) & (j <= m - 1)
        i, j = i[ok], j[ok]
        if _apply_reversals(path, i, j, _reversal_delta(ext, i, j, c)):
            improved = True
            continue
        ii, jj = np.triu_indices(m, 1)
        keep = ii >= 1
        ii, jj = ii[keep], jj[keep]
        if not _apply_reversals(path, ii, jj, _reversal_delta(ext, ii, jj, c)):
            return improved
        improved = True


def _reversal_delta(ext: np.ndarray, i: np.ndarray, j: np.ndarray, c: np.ndarray) -> np.ndarray:
    a, b, e, d = ext[i - 1], ext[i], ext[j], ext[j + 1]
    return c[a, e] + c[b, d] - c[a, b] - c[e, d]


def _or_opt(path: np.ndarray, c: np.ndarray, max_len: int = 3) -> bool:
    """Move segments of 1..max_len nodes (maybe reversed) to better places; True if any moved.

    Each segment's best insertion is found in one vectorised pass; improving moves that touch
    disjoint positions are independent, so all of them are applied at once.
    """
    end = len(c) - 1
    ext = np.append(path, end)
    m = len(path)
    moves = []  # (delta, s, L, k, reverse)
    for L in range(1, min(max_len, m - 1) + 1):
        s = np.arange(1, m - L + 1)                      # segment ext[s .. s+L-1]
        first, last, prev, nxt = ext[s], ext[s + L - 1], ext[s - 1], ext[s + L]
        removal = c[prev, first] + c[last, nxt] - c[prev, nxt]
        k = np.arange(0, m)                              # insert into edge ext[k] -> ext[k+1]
        u, v = ext[k], ext[k + 1]
        base = -c[u, v][None, :] - removal[:, None]
        bad = (k[None, :] >= (s - 1)[:, None]) & (k[None, :] <= (s + L - 1)[:, None])
        fwd = np.where(bad, np.inf, base + c[np.ix_(first, u)] + c[np.ix_(last, v)])  # u -> first..last -> v
        rev = np.where(bad, np.inf, base + c[np.ix_(last, u)] + c[np.ix_(first, v)])  # u -> last..first -> v
        for reverse, delta in ((False, fwd), (True, rev)):
            col = np.argmin(delta, axis=1)
            val = delta[np.arange(len(s)), col]
            for r in np.flatnonzero(val < -_EPS):
                moves.append((float(val[r]), int(s[r]), L, int(col[r]), reverse))
    if not moves:
        return False
    moves.sort()
    pos = np.arange(m, dtype=float)
    used: set[int] = set()
    for _, s0, L, k0, reverse in moves:
        touched = set(range(s0 - 1, s0 + L + 1)) | {k0, k0 + 1}
        if touched & used:
            continue
        used |= touched
        offs = (np.arange(L) + 1) / (L + 1)
        pos[s0:s0 + L] = k0 + (offs[::-1] if reverse else offs)  # lands strictly between k0 and k0 + 1
    path[:] = path[np.argsort(pos, kind="stable")]
    return True


def improve(path: np.ndarray, c_ext: np.ndarray) -> np.ndarray:
    """A 2-opt and or-opt optimum reached from `path` (node 0 first), on the extended matrix `c_ext`."""
    path = path.copy()
    while True:
        _two_opt(path, c_ext)
        if not _or_opt(path, c_ext):
            return path


def path_cost(path: np.ndarray, c: np.ndarray) -> float:
    return float(c[path[:-1], path[1:]].sum())


def serpentine(p: np.ndarray, outer: str) -> np.ndarray:
    """Boustrophedon order of points 1..n (start = 0 first); outer 'z' = layer by layer, 'xy' = columns.

    Near optimal on a regular grid, so a good seed for the local search."""
    key = np.round(p[1:], 3)
    zs, ys, xs = (np.unique(key[:, k], return_inverse=True)[1] for k in (2, 1, 0))
    if outer == "z":
        row_snake = np.where(zs % 2 == 0, ys, -ys)
        x_snake = np.where((zs * 1000 + row_snake) % 2 == 0, xs, -xs)
        order = np.lexsort((x_snake, row_snake, zs))
    else:
        x_snake = np.where(ys % 2 == 0, xs, -xs)
        col = np.unique(ys * 100000 + x_snake + 50000, return_inverse=True)[1]
        order = np.lexsort((np.where(col % 2 == 0, zs, -zs), x_snake, ys))
    return np.concatenate([[0], order + 1])


def greedy(c: np.ndarray) -> np.ndarray:
    """networkx `greedy_tsp` from the start (node 0), closing edge dropped: an open path."""
    rows = c.tolist()  # dict-of-dicts builds the complete graph ~2x faster than from_numpy_array
    g = nx.Graph({i: {j: {"weight": w} for j, w in enumerate(r) if j != i} for i, r in enumerate(rows)})
    cycle = nx.approximation.greedy_tsp(g, source=0)
    return np.array(cycle[:-1], dtype=int)


def mst_cost(c: np.ndarray) -> float:
    """Minimum spanning tree weight of the complete graph (scipy: ~30x faster than networkx here)."""
    w = np.where(c > 0, c, _EPS)  # csgraph reads 0 as "no edge"; equal points still are connected
    np.fill_diagonal(w, 0.0)
    return float(minimum_spanning_tree(w).sum())
