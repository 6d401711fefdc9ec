"""Linear sum assignment (the Hungarian matching of DETR-style heads) in NumPy, without SciPy.

``linear_sum_assignment(cost)`` solves min sum_i cost[i, col(i)] over injective row -> column maps of a
rectangular matrix, the same problem, answer and errors as ``scipy.optimize.linear_sum_assignment``.
The algorithm is the one SciPy implements (``scipy/optimize/rectangular_lsap/rectangular_lsap.cpp``,
after Crouse, "On implementing 2D rectangular assignment algorithms", IEEE TAES 52(4), 2016, pp.
1685-1686): a shortest augmenting path (Jonker-Volgenant) method that adds one row at a time, finds a
shortest alternating path from it to a free column by Dijkstra's method on reduced costs
``cost[i, j] - u[i] - v[j]``, updates the dual variables ``u``, ``v`` and flips the path. The outer
loop over rows and the Dijkstra steps are sequential by nature; each step's scan over the remaining
columns is one vectorised NumPy operation. Ties are broken as SciPy breaks them (columns scanned
in SciPy's order, a free column preferred among equal path costs), so the two give the same answer
on matrices with ties, too.

``+inf`` entries mark forbidden pairs; a matrix with no feasible complete assignment of the smaller
side raises ``ValueError("cost matrix is infeasible")``; NaN or ``-inf`` entries raise
``ValueError("matrix contains invalid numeric entries")``, as SciPy does.
"""

from __future__ import annotations

import numpy as np

__all__ = ["linear_sum_assignment"]


def _augmenting_path(cost: np.ndarray, u: np.ndarray, v: np.ndarray, path: np.ndarray, row4col: np.ndarray,
                     i: int) -> tuple[int, float, np.ndarray, np.ndarray, np.ndarray]:
    """Shortest augmenting path from free row ``i`` to a free column (SciPy's ``augmenting_path``).

    Returns the sink column, the path length ``min_val``, the shortest path costs and the visited
    row / column masks (``SR``, ``SC``); ``path[j]`` is left holding each column's predecessor row.
    The sink is -1 where no finite path exists (infeasible).
    """
    nr, nc = cost.shape
    # SciPy fills `remaining` in reverse (a constant matrix then gives the identity, scipy#11602) and
    # removes a column by moving the last one into its slot; the scan order decides ties, so keep both.
    remaining = np.arange(nc - 1, -1, -1)
    num_remaining = nc
    sr = np.zeros(nr, dtype=bool)
    sc = np.zeros(nc, dtype=bool)
    spc = np.full(nc, np.inf)
    min_val = 0.0
    while True:
        sr[i] = True
        rem = remaining[:num_remaining]
        r = min_val + cost[i, rem] - u[i] - v[rem]
        better = r < spc[rem]
        path[rem[better]] = i
        spc[rem[better]] = r[better]
        costs = spc[rem]
        lowest = costs.min()
        if lowest == np.inf:
            return -1, np.inf, spc, sr, sc
        # The C++ scan keeps the first strict minimum, then moves to every later equal one that is free:
        # the last free column among the minima, or else the first minimum.
        at_min = np.flatnonzero(costs == lowest)
        free = at_min[row4col[rem[at_min]] == -1]
        index = int(free[-1]) if free.size else int(at_min[0])
        min_val = float(lowest)
        j = int(rem[index])
        sc[j] = True
        remaining[index] = remaining[num_remaining - 1]
        num_remaining -= 1
        if row4col[j] == -1:
            return j, min_val, spc, sr, sc
        i = int(row4col[j])


def linear_sum_assignment(cost: np.ndarray, maximize: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Solve the rectangular linear sum assignment problem (SciPy's ``linear_sum_assignment``).

    Args:
        cost: (N, M) cost matrix (anything ``np.asarray`` turns into a real 2-D array; booleans and
            integers are converted to float64). ``+inf`` marks a forbidden pair.
        maximize: maximise the total instead of minimising it.
    Returns:
        ``(row_ind, col_ind)``: int64 arrays of length ``min(N, M)``, sorted by ``row_ind``, such that
        ``cost[row_ind, col_ind].sum()`` is optimal. Every row is assigned when ``N <= M``, every
        column when ``N > M``.
    Raises:
        ValueError: ``cost`` is not 2-D, contains NaN or ``-inf`` (``+inf`` when
            maximising), or admits no assignment of finite total.
    """
    c = np.asarray(cost)
    if c.ndim != 2:
        raise ValueError(f"linear_sum_assignment: expected a matrix (2-D array), got a {c.ndim}-D array "
                         f"of shape {c.shape}")
    if not (np.issubdtype(c.dtype, np.number) or c.dtype == np.bool_) or np.iscomplexobj(c):
        raise ValueError(f"linear_sum_assignment: expected a real numeric matrix, got dtype {c.dtype}")
    c = c.astype(np.float64)
    transpose = c.shape[1] < c.shape[0]
    if transpose:
        c = c.T  # SciPy solves the wide problem: each Dijkstra run then adds one row of the smaller side
    if maximize:
        c = -c
    if np.isnan(c).any() or np.isneginf(c).any():
        raise ValueError("linear_sum_assignment: matrix contains invalid numeric entries (NaN or -inf"
                         f"{', or +inf with maximize=True' if maximize else ''})")
    nr, nc = c.shape
    if nr == 0 or nc == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    c = np.ascontiguousarray(c)
    u = np.zeros(nr)
    v = np.zeros(nc)
    path = np.full(nc, -1, dtype=np.int64)
    col4row = np.full(nr, -1, dtype=np.int64)
    row4col = np.full(nc, -1, dtype=np.int64)
    for cur_row in range(nr):
        sink, min_val, spc, sr, sc = _augmenting_path(c, u, v, path, row4col, cur_row)
        if sink < 0:
            raise ValueError(f"linear_sum_assignment: cost matrix is infeasible (no assignment of finite total "
                             f"cost for a {_shape_text(cost)} matrix; +inf marks forbidden pairs)")
        # Dual update of the visited rows and columns (Crouse's step 4).
        u[cur_row] += min_val
        others = sr.copy()
        others[cur_row] = False
        u[others] += min_val - spc[col4row[others]]
        v[sc] -= min_val - spc[sc]
        # Flip the alternating path from the sink back to cur_row (its length is at most the rows so far).
        j = sink
        while True:
            i = int(path[j])
            row4col[j] = i
            col4row[i], j = j, int(col4row[i])
            if i == cur_row:
                break
    if transpose:
        order = np.argsort(col4row, kind="stable")
        return col4row[order], order.astype(np.int64)
    return np.arange(nr, dtype=np.int64), col4row


def _shape_text(cost) -> str:
    """``'N x M'`` of the caller's matrix, for error messages."""
    shape = np.shape(cost)
    return " x ".join(str(s) for s in shape)
