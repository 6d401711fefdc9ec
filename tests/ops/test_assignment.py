"""linear_sum_assignment against brute force over permutations (and SciPy when it happens to be installed)."""

import itertools

import numpy as np
import pytest

from nsmae.ops.assignment import linear_sum_assignment


def brute_force(cost: np.ndarray) -> float:
    """Minimum total over all injective maps of the smaller side into the larger (inf: infeasible)."""
    n, m = cost.shape
    if n <= m:
        return min(cost[np.arange(n), list(p)].sum() for p in itertools.permutations(range(m), n))
    return min(cost[list(p), np.arange(m)].sum() for p in itertools.permutations(range(n), m))


def check_valid(cost, rows, cols):
    n, m = cost.shape
    assert rows.dtype == np.int64 and cols.dtype == np.int64
    assert len(rows) == len(cols) == min(n, m)
    assert len(set(rows.tolist())) == len(rows) and len(set(cols.tolist())) == len(cols)
    assert np.all(np.diff(rows) > 0)  # sorted by row, like SciPy
    if n <= m:
        np.testing.assert_array_equal(rows, np.arange(n))
    else:
        assert sorted(cols.tolist()) == list(range(m))


@pytest.mark.parametrize("kind", ["float", "int_ties", "inf"])
def test_matches_brute_force(kind):
    rng = np.random.default_rng({"float": 0, "int_ties": 1, "inf": 2}[kind])
    shapes = [(n, m) for n in range(1, 6) for m in range(1, 6)] + [(2, 7), (7, 2), (6, 6), (3, 6), (6, 3)]
    for n, m in shapes:
        for _ in range(6):
            if kind == "float":
                cost = rng.normal(size=(n, m)) * 10  # negative entries too
            elif kind == "int_ties":
                cost = rng.integers(0, 3, size=(n, m)).astype(float)
            else:
                cost = rng.random((n, m))
                cost[rng.random((n, m)) < 0.35] = np.inf
            best = brute_force(cost)
            if not np.isfinite(best):
                with pytest.raises(ValueError, match="infeasible"):
                    linear_sum_assignment(cost)
                continue
            rows, cols = linear_sum_assignment(cost)
            check_valid(cost, rows, cols)
            assert cost[rows, cols].sum() == pytest.approx(best, rel=1e-12, abs=1e-12), (cost, rows, cols)


def test_hand_worked_and_tall():
    cost = np.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])  # SciPy's docstring example
    rows, cols = linear_sum_assignment(cost)
    np.testing.assert_array_equal(rows, [0, 1, 2])
    np.testing.assert_array_equal(cols, [1, 0, 2])
    assert cost[rows, cols].sum() == 5.0
    # Tall (5 proposals x 2 objects): the two columns go to rows 3 and 1, returned sorted by row.
    tall = np.array([[9.0, 9.0], [9.0, 1.0], [5.0, 9.0], [2.0, 3.0], [9.0, 9.0]])
    rows, cols = linear_sum_assignment(tall)
    np.testing.assert_array_equal(rows, [1, 3])
    np.testing.assert_array_equal(cols, [1, 0])


def test_ties_and_trivial_inputs():
    rows, cols = linear_sum_assignment(np.ones((4, 4)))
    np.testing.assert_array_equal(cols, np.arange(4))  # SciPy's identity for a constant matrix (scipy#11602)
    for shape in [(0, 0), (0, 3), (3, 0)]:
        rows, cols = linear_sum_assignment(np.zeros(shape))
        assert rows.shape == cols.shape == (0,)
    rows, cols = linear_sum_assignment([[3]])
    assert rows.tolist() == [0] and cols.tolist() == [0]
    rows, cols = linear_sum_assignment(np.array([[True, False], [False, True]]))
    assert cols.tolist() == [1, 0]


def test_maximize():
    rng = np.random.default_rng(5)
    for n, m in [(3, 5), (5, 3), (4, 4)]:
        cost = rng.random((n, m))
        rows, cols = linear_sum_assignment(cost, maximize=True)
        assert cost[rows, cols].sum() == pytest.approx(-brute_force(-cost))


def test_inf_entries_feasible_and_infeasible():
    cost = np.array([[np.inf, 1.0], [1.0, np.inf]])
    rows, cols = linear_sum_assignment(cost)
    assert cols.tolist() == [1, 0]
    with pytest.raises(ValueError, match="cost matrix is infeasible"):
        linear_sum_assignment(np.array([[np.inf, np.inf], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="cost matrix is infeasible"):  # tall: every column must be assigned
        linear_sum_assignment(np.array([[1.0, np.inf], [2.0, np.inf], [3.0, np.inf]]))
    with pytest.raises(ValueError, match="cost matrix is infeasible"):
        linear_sum_assignment(np.full((2, 3), np.inf))


def test_invalid_entries():
    with pytest.raises(ValueError, match="invalid numeric entries"):
        linear_sum_assignment(np.array([[0.0, np.nan]]))
    with pytest.raises(ValueError, match="invalid numeric entries"):
        linear_sum_assignment(np.array([[0.0, -np.inf]]))
    with pytest.raises(ValueError, match="invalid numeric entries"):
        linear_sum_assignment(np.array([[0.0, np.inf]]), maximize=True)
    with pytest.raises(ValueError, match="2-D"):
        linear_sum_assignment(np.zeros(3))
    with pytest.raises(ValueError, match="real numeric"):
        linear_sum_assignment(np.array([["a", "b"]]))


def test_against_scipy_when_available():
    scipy_opt = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(7)
    for n, m in [(5, 9), (9, 5), (20, 20), (30, 60), (60, 30)]:
        for cost in (rng.random((n, m)), rng.integers(0, 4, (n, m)).astype(float)):
            ours = linear_sum_assignment(cost)
            ref = scipy_opt.linear_sum_assignment(cost)
            assert cost[ours].sum() == pytest.approx(cost[ref].sum())
            np.testing.assert_array_equal(ours[0], ref[0])
            np.testing.assert_array_equal(ours[1], ref[1])  # same tie-breaking
