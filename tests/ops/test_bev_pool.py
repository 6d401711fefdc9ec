"""BEV pooling against a float64 one-hot matmul reference, gradcheck, and hand-worked cell indices."""

from __future__ import annotations

import pytest
import torch

from nsmae.errors import ConfigError, NsmaeError
from nsmae.ops.bev_pool import bev_cell_index, bev_pool, grid_cells


def _onehot_reference(feats: torch.Tensor, index: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Loop-free float64 reference: (num_cells, P) one-hot membership matrix times the features."""
    cells = torch.arange(num_cells, dtype=torch.int64)
    member = (index.reshape(1, -1) == cells.reshape(-1, 1)).double()  # (num_cells, P); out-of-range rows match none
    return member @ feats.reshape(-1, feats.shape[-1]).double()


def test_matches_onehot_reference_with_dropped_points():
    g = torch.Generator().manual_seed(0)
    num_cells, channels = 37, 5
    feats = torch.randn(4, 60, channels, generator=g, dtype=torch.float64)
    index = torch.randint(-5, num_cells + 5, (4, 60), generator=g)  # some below 0, some past the end
    assert (index < 0).any() and (index >= num_cells).any()
    out = bev_pool(feats, index, num_cells)
    assert out.shape == (num_cells, channels)
    torch.testing.assert_close(out, _onehot_reference(feats, index, num_cells), rtol=1e-12, atol=1e-12)


def test_float32_close_to_float64():
    g = torch.Generator().manual_seed(1)
    feats = torch.rand(5000, 8, generator=g, dtype=torch.float64)
    index = torch.randint(0, 50, (5000,), generator=g)
    ref = _onehot_reference(feats, index, 50)
    out = bev_pool(feats.float(), index, 50).double()
    assert ((out - ref).abs() / ref.abs()).max() < 1e-5


def test_gradcheck_and_dropped_points_get_zero_gradient():
    g = torch.Generator().manual_seed(2)
    feats = torch.randn(3, 7, 4, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.randint(-2, 12, (3, 7), generator=g)
    assert torch.autograd.gradcheck(lambda f: bev_pool(f, index, 10), (feats,))
    weights = torch.randn(10, 4, generator=g, dtype=torch.float64)
    (bev_pool(feats, index, 10) * weights).sum().backward()
    dropped = (index < 0) | (index >= 10)
    assert dropped.any()
    assert torch.all(feats.grad[dropped] == 0)
    kept = ~dropped
    torch.testing.assert_close(feats.grad[kept], weights[index[kept]])  # d(sum w_cell * pooled)/d f_p = w_cell(p)


def test_cell_index_hand_worked():
    xb, yb, zb = [-2.0, 2.0, 1.0], [0.0, 3.0, 0.5], [-1.0, 1.0, 2.0]  # X=4, Y=6, Z=1
    pts = torch.tensor(
        [
            [[-2.0, 0.0, 0.0],  # x = x_min, y = y_min: cell (ix 0, iy 0)
             [1.999, 2.999, 0.9],  # last cell: ix 3, iy 5
             [2.0, 1.0, 0.0],  # x = x_max: outside
             [-2.5, 1.0, 0.0],  # half a cell below x_min: outside (not truncated into cell 0)
             [0.3, 1.2, -1.5]],  # below z_min: outside
            [[0.3, 1.2, 0.0],  # batch 1: ix 2, iy 2
             [-1.7, 0.1, -0.99],  # ix 0, iy 0
             [0.0, -0.1, 0.0],  # y < y_min: outside
             [0.0, 0.0, 1.0],  # z = z_max: outside
             [-0.2, 2.7, 0.5]],  # ix 1, iy 5
        ],
        dtype=torch.float64,
    )
    # flat = ((b * Z + iz) * Y + iy) * X + ix with X=4, Y=6, Z=1: one sample spans 24 cells
    expected = torch.tensor([[0, 5 * 4 + 3, -1, -1, -1], [24 + 2 * 4 + 2, 24 + 0, -1, -1, 24 + 5 * 4 + 1]])
    assert torch.equal(bev_cell_index(pts, xb, yb, zb), expected)
    assert torch.equal(bev_cell_index(pts.float(), xb, yb, zb), expected)


def test_cell_index_z_slices_are_slice_major():
    pts = torch.tensor([[[0.5, 0.5, 0.5], [0.5, 0.5, 1.5], [1.5, 0.5, 2.5]]])
    idx = bev_cell_index(pts, [0, 2, 1], [0, 1, 1], [0, 3, 1])  # X=2, Y=1, Z=3
    assert idx.tolist() == [[0, 2, 5]]  # (iz * Y + iy) * X + ix


def test_grid_cells_of_the_bevfusion_grid():
    assert grid_cells([-54, 54, 0.3]) == 360
    assert grid_cells([-20.4, 20.4, 0.1]) == 408  # 40.8 / 0.1 is 407.99999999999994: rounded, not truncated
    assert grid_cells([-10, 10, 20]) == 1
    assert grid_cells([1, 60, 0.5]) == 118
    with pytest.raises(ConfigError, match=r"xbound = \[0, 1, 0.3\].*3.33333 cells of 0.3, not a whole number; "
                                          r"use a max of 0.9 or 1.2"):
        grid_cells([0, 1, 0.3], "xbound")
    with pytest.raises(ConfigError, match=r"need finite min < max and step > 0"):
        grid_cells([1, 0, 0.5], "ybound")
    with pytest.raises(ConfigError, match=r"must be \[min, max, step\]"):
        grid_cells([0, 1], "zbound")


def test_input_errors():
    with pytest.raises(ValueError, match=r"index shape \(3,\) must equal the leading shape of feats \(4,\)") as err:
        bev_pool(torch.zeros(4, 2), torch.zeros(3, dtype=torch.long), 5)
    assert not isinstance(err.value, NsmaeError)  # an internal contract, not user input
    with pytest.raises(TypeError, match=r"index must be an int64"):
        bev_pool(torch.zeros(4, 2), torch.zeros(4), 5)
    with pytest.raises(ValueError, match=r"num_cells must be a positive int"):
        bev_pool(torch.zeros(4, 2), torch.zeros(4, dtype=torch.long), 0)
    with pytest.raises(ValueError, match=r"points must be a \(B, \.\.\., 3\) tensor, got \(4, 2\)"):
        bev_cell_index(torch.zeros(4, 2), [0, 1, 1], [0, 1, 1], [0, 1, 1])
    with pytest.raises(TypeError, match=r"must be floating point"):
        bev_cell_index(torch.zeros(1, 4, 3, dtype=torch.long), [0, 1, 1], [0, 1, 1], [0, 1, 1])
