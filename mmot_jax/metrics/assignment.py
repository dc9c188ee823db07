"""Maximum-weight matchings of many small independent bipartite problems, given as one edge list.

The TrackEval metrics solve one Hungarian problem per frame (and one per sequence for IDF1). Each
frame's similarity matrix is sparse: most GT/tracker pairs do not overlap, and only the pairs with a
positive weight can be part of a match. So the problems are taken as the connected components of
the graph of positive-weight edges over every frame at once:

* a component of one edge is matched as it is (most of them, found with two bincounts);
* a component with one row or one column (a "star") takes its heaviest edge (one lexsort);
* components of one small shape (at most ``MAX_CANDIDATES`` one-to-one assignments of the smaller
  side, e.g. 2 x 2 up to 4 x 4) are solved together by scoring every candidate assignment;
* only the rest are solved with ``scipy.optimize.linear_sum_assignment``, each on its own small
  dense matrix.

The positive edges of a maximum-weight assignment of a frame's dense matrix are a maximum-weight
matching of its positive edges, and such a matching is the union of one per component. Where the
optimum is unique (any continuous similarity) this is the same set of pairs that the Hungarian on the
whole frame returns; only exact ties between different matchings can be broken differently.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
from collections.abc import Iterator

import numpy as np
import scipy.optimize
import scipy.sparse
import scipy.sparse.csgraph

MAX_CANDIDATES = 24  # brute force a shape if it has at most this many injections (4 x 4: 24)


@dataclasses.dataclass(frozen=True)
class Components:
    """Edges grouped into connected components, with component-local row/column indices.

    order: [E'] edge indices sorted by component; start: [C + 1] slice bounds into ``order``;
    local_row, local_col: [E'] local indices of the sorted edges; num_rows, num_cols: [C].
    """

    order: np.ndarray
    start: np.ndarray
    local_row: np.ndarray
    local_col: np.ndarray
    num_rows: np.ndarray
    num_cols: np.ndarray

    def problems(self, which: np.ndarray | None = None) -> Iterator[tuple[np.ndarray, ...]]:
        """Per component (all, or those in ``which``): (edge indices, local rows, local cols, rows, cols)."""
        comps = range(self.num_rows.size) if which is None else which
        for c in comps:
            lo, hi = self.start[c], self.start[c + 1]
            yield (self.order[lo:hi], self.local_row[lo:hi], self.local_col[lo:hi],
                   int(self.num_rows[c]), int(self.num_cols[c]))


def _local_index(comp: np.ndarray, node: np.ndarray, num_comps: int) -> tuple[np.ndarray, np.ndarray]:
    """Rank of each node within its component (nodes of a component numbered 0..n-1) and n per component."""
    span = int(node.max()) + 1
    keys, inverse = np.unique(comp * span + node, return_inverse=True)
    key_comp = keys // span
    first = np.searchsorted(key_comp, np.arange(num_comps))
    return inverse - first[comp], np.bincount(key_comp, minlength=num_comps)


def components(row: np.ndarray, col: np.ndarray, num_rows: int, num_cols: int) -> Components:
    """Connected components of the bipartite graph with edges (row[e], col[e]).

    Args:
      row: [E] row node of each edge, in 0..num_rows-1.
      col: [E] column node of each edge, in 0..num_cols-1.
      num_rows, num_cols: node counts.
    Returns:
      ``Components``; components are numbered by their lowest row node.
    """
    num_edges = row.size
    graph = scipy.sparse.coo_matrix(
        (np.ones(num_edges, np.int8), (row, num_rows + col)), shape=(num_rows + num_cols,) * 2
    )
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    # Renumber the components that hold edges 0..C-1 (labels of isolated nodes are dropped).
    used, comp = np.unique(labels[row], return_inverse=True)
    num_comps = used.size
    order = np.argsort(comp, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(comp, minlength=num_comps))])
    local_row, rows_per = _local_index(comp, row, num_comps)
    local_col, cols_per = _local_index(comp, col, num_comps)
    return Components(order, start, local_row[order], local_col[order], rows_per, cols_per)


def solve_dense(rows: np.ndarray, cols: np.ndarray, weight: np.ndarray, num_rows: int,
                num_cols: int) -> np.ndarray:
    """Maximum-weight matching of one small problem: [n] bool, which of the n edges are matched."""
    dense = np.zeros((num_rows, num_cols))
    dense[rows, cols] = weight
    edge = np.full((num_rows, num_cols), -1)
    edge[rows, cols] = np.arange(rows.size)
    match_r, match_c = scipy.optimize.linear_sum_assignment(dense, maximize=True)
    picked = edge[match_r, match_c]
    matched = np.zeros(rows.size, bool)
    matched[picked[picked >= 0]] = True
    return matched


def solve_small(rows: list[int], cols: list[int], weight: list[float], num_rows: int,
                num_cols: int) -> list[int]:
    """``solve_dense`` on Python lists, for a loop over many tiny problems: the matched edges' positions.

    Scores every injection of the smaller side in pure Python where there are at most
    ``MAX_CANDIDATES`` of them; otherwise the Hungarian.
    """
    small, large = min(num_rows, num_cols), max(num_rows, num_cols)
    if _num_injections(small, large) > MAX_CANDIDATES:
        matched = solve_dense(np.asarray(rows), np.asarray(cols), np.asarray(weight), num_rows, num_cols)
        return np.flatnonzero(matched).tolist()
    if num_rows > num_cols:
        rows, cols = cols, rows
    at = {(r, c): k for k, (r, c) in enumerate(zip(rows, cols, strict=True))}
    best, best_score = (), -1.0
    for cand in _injection_tuples(small, large):
        score = 0.0
        for r, c in enumerate(cand):
            k = at.get((r, c))
            if k is not None:
                score += weight[k]
        if score > best_score:
            best, best_score = cand, score
    return [at[(r, c)] for r, c in enumerate(best) if (r, c) in at]


@functools.cache
def _injection_tuples(num_small: int, num_large: int) -> tuple[tuple[int, ...], ...]:
    return tuple(itertools.permutations(range(num_large), num_small))


@functools.cache
def _injections(num_small: int, num_large: int) -> np.ndarray:
    """All one-to-one maps of 0..num_small-1 into 0..num_large-1: [P, num_small]."""
    return np.asarray(list(itertools.permutations(range(num_large), num_small)), np.int64)


def _num_injections(num_small: int, num_large: int) -> int:
    count = 1
    for k in range(num_small):
        count *= num_large - k
    return count


def _solve_same_shape(edge: np.ndarray, comp: np.ndarray, lr: np.ndarray, lc: np.ndarray,
                      weight: np.ndarray, num_comps: int, nr: int, nc: int) -> np.ndarray:
    """Maximum-weight matchings of components of one shape by scoring every injection; matched edges."""
    if nr > nc:  # score injections of the smaller side
        lr, lc, nr, nc = lc, lr, nc, nr
    dense = np.zeros((num_comps, nr, nc))
    dense[comp, lr, lc] = weight
    edge_at = np.full((num_comps, nr, nc), -1)
    edge_at[comp, lr, lc] = edge
    cand = _injections(nr, nc)  # [P, nr]
    rows = np.arange(nr)
    score = dense[:, rows[None, :], cand].sum(axis=2)  # [n, P]
    best = cand[np.argmax(score, axis=1)]  # [n, nr]
    picked = edge_at[np.arange(num_comps)[:, None], rows[None, :], best]
    return picked[picked >= 0]


def single_edges(row: np.ndarray, col: np.ndarray, num_rows: int, num_cols: int) -> np.ndarray:
    """[E] True for an edge whose row and column have no other edge (a component of its own)."""
    return (np.bincount(row, minlength=num_rows)[row] == 1) & (np.bincount(col, minlength=num_cols)[col] == 1)


def max_weight_matching(row: np.ndarray, col: np.ndarray, weight: np.ndarray, num_rows: int,
                        num_cols: int) -> np.ndarray:
    """Maximum-weight bipartite matching of a sparse graph of many small independent problems.

    Args:
      row: [E] int row node of each edge (e.g. a GT detection; the rows of one frame form one problem).
      col: [E] int column node (e.g. a tracker detection).
      weight: [E] float, > 0 (edges of weight <= 0 are never matched: leave them out).
      num_rows, num_cols: node counts.
    Returns:
      matched: [E] bool, one edge at most per row and per column, of maximum total weight.
    """
    row, col = np.asarray(row, np.int64), np.asarray(col, np.int64)
    weight = np.asarray(weight, np.float64)
    matched = np.zeros(row.size, bool)
    if row.size == 0:
        return matched
    single = single_edges(row, col, num_rows, num_cols)
    matched[single] = True
    rest = np.flatnonzero(~single)
    if rest.size == 0:
        return matched
    comps = components(row[rest], col[rest], num_rows, num_cols)
    is_star = (comps.num_rows == 1) | (comps.num_cols == 1)
    # Stars: the heaviest edge of each (lowest edge index among equal weights).
    comp_of = np.repeat(np.arange(is_star.size), np.diff(comps.start))
    edges = rest[comps.order]
    star_edges = is_star[comp_of]
    e_star, c_star = edges[star_edges], comp_of[star_edges]
    by_weight = np.lexsort((e_star, -weight[e_star], c_star))
    first = np.ones(by_weight.size, bool)
    first[1:] = c_star[by_weight][1:] != c_star[by_weight][:-1]
    matched[e_star[by_weight[first]]] = True
    general = ~is_star
    for nr, nc in set(zip(comps.num_rows[general].tolist(), comps.num_cols[general].tolist(), strict=True)):
        if _num_injections(min(nr, nc), max(nr, nc)) > MAX_CANDIDATES:
            continue
        group = (comps.num_rows == nr) & (comps.num_cols == nc)
        in_group = group[comp_of]
        rank = np.cumsum(group) - 1
        matched[_solve_same_shape(edges[in_group], rank[comp_of[in_group]], comps.local_row[in_group],
                                  comps.local_col[in_group], weight[edges[in_group]], int(group.sum()),
                                  nr, nc)] = True
        general &= ~group
    for idx, lr, lc, nr, nc in comps.problems(np.flatnonzero(general)):
        e = rest[idx]
        matched[e[solve_dense(lr, lc, weight[e], nr, nc)]] = True
    return matched
