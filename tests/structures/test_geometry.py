"""Geometry: every grid derived from one point-cloud range and voxel size, with one rounding rule."""

import pytest

from nsmae.errors import ConfigError
from nsmae.structures import Geometry, grid_cells


def test_the_paper_nuscenes_grids_by_hand():
    # BEVFusion's nuScenes grid: [-54, 54] m at 0.075 m = 1440 cells; z [-5, 3] at 0.2 = 40 layers.
    g = Geometry([-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], [0.075, 0.075, 0.2], map_range=[-50, -50, 50, 50])
    assert g.grid_size == (1440, 1440, 40)
    assert g.voxel_shape == (40, 1440, 1440)
    assert g.sparse_shape == (41, 1440, 1440)  # BEVFusion's padded z
    assert g.height_bins == 40
    assert g.bev_shape(8) == (180, 180)
    assert g.bev_cell(8) == pytest.approx((0.6, 0.6))
    xb, yb = g.lss_bounds(4)  # LSS splats on 0.3 m cells (stride 8, downsample 2)
    assert xb == pytest.approx([-54.0, 54.0, 0.3]) and yb == pytest.approx([-54.0, 54.0, 0.3])
    assert g.map_shape == (200, 200)
    assert g.limit_range() == (-62.0, -62.0, -10.0, 62.0, 62.0, 10.0)


def test_kitti_grid_is_not_square_and_floating_point_extents_still_count_whole():
    g = Geometry([0.0, -40.0, -3.0, 70.4, 40.0, 1.0], [0.05, 0.05, 0.1])  # 70.4 / 0.05 = 1407.9999999999998
    assert g.sparse_shape == (41, 1600, 1408)
    assert g.bev_shape(8) == (200, 176)
    assert g.bev_range == (0.0, -40.0, 70.4, 40.0)


def test_a_range_that_is_not_whole_voxels_is_refused_with_the_axis_and_the_fix():
    with pytest.raises(ConfigError, match=r"along x .* 256\.4 cells of 0\.25.*use a max of 32 or 32\.25"):
        Geometry([-32.0, -32.0, -3.0, 32.1, 32.0, 5.0], [0.25, 0.25, 0.2])


def test_a_stride_that_does_not_divide_the_grid_is_refused():
    g = Geometry([-30.0, -30.0, -3.0, 30.0, 30.0, 5.0], [0.25, 0.25, 0.2])  # 240 cells
    assert g.bev_shape(8) == (30, 30)
    with pytest.raises(ConfigError, match="stride of 32 voxels does not divide the 240 x 240"):
        g.bev_shape(32)
    with pytest.raises(ConfigError, match="whole number of voxels"):
        g.bev_shape(2.5)


def test_the_map_grid_is_checked_where_it_is_used():
    g = Geometry([0.0, -40.0, -3.0, 70.4, 40.0, 1.0], [0.05, 0.05, 0.1], map_resolution=0.5)
    with pytest.raises(ConfigError, match="map_range along x"):
        _ = g.map_shape  # 70.4 / 0.5 = 140.8 cells


def test_build_accepts_dicts_and_refuses_none_and_unknown_keys():
    g = Geometry.build({"point_cloud_range": [-1, -1, -1, 1, 1, 1], "voxel_size": [0.5, 0.5, 0.5]})
    assert Geometry.build(g) is g and g == Geometry.build(g.to_dict())
    with pytest.raises(ConfigError, match="CenterHead needs a geometry"):
        Geometry.build(None, "CenterHead")
    with pytest.raises(ConfigError, match="unknown \\['voxels'\\]"):
        Geometry.build({"point_cloud_range": [-1, -1, -1, 1, 1, 1], "voxels": [1, 1, 1]})
    with pytest.raises(ConfigError, match="6 finite numbers"):
        Geometry([-1, -1, -1, 1, 1], [0.5, 0.5, 0.5])


def test_replace_lets_the_map_follow_a_new_range():
    g = Geometry([-32, -32, -3, 32, 32, 5], [0.25, 0.25, 0.2])
    h = g.replace(point_cloud_range=[-16, -16, -3, 16, 16, 5])
    assert h.map_range == (-16.0, -16.0, 16.0, 16.0) and h.voxel_shape == (40, 128, 128)


def test_grid_cells_is_the_one_rounding_rule():
    assert grid_cells(1.0, 60.0, 0.5) == 118
    with pytest.raises(ConfigError, match="not a whole number"):
        grid_cells(1.0, 60.0, 0.7)
    with pytest.raises(ConfigError, match="min < max"):
        grid_cells(1.0, 1.0, 0.5)
