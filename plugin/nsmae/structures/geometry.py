"""One geometry, every grid derived from it (docs/conventions.md, "Grids").

A config states ``geometry = dict(point_cloud_range=[...], voxel_size=[...])`` once, in its dataset base;
the runner (and :mod:`nsmae.apis`) hands the same :class:`Geometry` to the dataset (its pipeline steps),
the model (each part that takes ``geometry``) and the metrics. Nothing else types a grid size:

- the voxel grid ``(Z, Y, X)`` and the sparse encoder's ``sparse_shape`` ``(Z + 1, Y, X)``;
- the BEV grid ``(Y, X)`` at any stride (voxels per cell), its cell size and its LSS ``xbound`` / ``ybound``;
- the height bins of BEV rendering (one per voxel layer);
- the map grid (``map_range`` at ``map_resolution``, default the BEV range at 0.5 m);
- the detection heads' decoding limit range.

One rounding rule: an extent must be a whole number of cells (``(max - min) / step`` within 1e-6 of an
integer, relative to the count), a BEV stride must divide the voxel grid; anything else is a
:class:`~nsmae.errors.ConfigError` that names the axis and the nearest ranges that would work. Grids are
never rounded silently, because a grid that is half a cell off shifts every box by half a cell.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from nsmae.errors import ConfigError

__all__ = ["Geometry", "grid_cells", "geometry_context", "FROM_CONTEXT"]

#: The default of a ``geometry`` parameter that must be handed down (by the dataset or the detector) or set
#: explicitly to None where the step can work without one: "nobody gave a geometry" is then an error, never a
#: silently skipped target.
FROM_CONTEXT = "<handed down>"

_AXES = ("x", "y", "z")


def grid_cells(lo: float, hi: float, step: float, what: str = "grid") -> int:
    """The number of ``step``-sized cells in ``[lo, hi)``: a positive whole number, or a :class:`ConfigError`."""
    lo, hi, step = float(lo), float(hi), float(step)
    if not (math.isfinite(lo) and math.isfinite(hi) and math.isfinite(step)) or not hi > lo or not step > 0:
        raise ConfigError(f"{what}: need finite min < max and step > 0, got min {lo:g}, max {hi:g}, step {step:g}")
    n = (hi - lo) / step
    k = round(n)
    if k < 1 or abs(n - k) > 1e-6 * max(1.0, n):
        down, up = max(1, math.floor(n)), math.ceil(n)
        raise ConfigError(
            f"{what}: [{lo:g}, {hi:g}) is {n:.6g} cells of {step:g}, not a whole number; use a max of "
            f"{lo + down * step:g} or {lo + up * step:g} (or another step)"
        )
    return int(k)


def _floats(value: Any, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"geometry.{name} must be {n} numbers, got {value!r}") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise ConfigError(f"geometry.{name} must be {n} finite numbers, got {value!r}")
    return out


class Geometry:
    """The point-cloud range and voxel size of a model and its data, and every grid derived from them.

    Args:
        point_cloud_range: ``[x_min, y_min, z_min, x_max, y_max, z_max]`` in metres (lidar frame).
        voxel_size: ``[vx, vy, vz]`` in metres; each extent must be a whole number of voxels.
        map_range: ``[x_min, y_min, x_max, y_max]`` of the BEV map-segmentation grid (default: the BEV
            range of ``point_cloud_range``).
        map_resolution: metres per map cell (default 0.5, BEVFusion's); the map range must be whole cells
            where a map is used (a map head, map masks, the map metric).

    Grids are ``(Z, Y, X)`` / ``(Y, X)`` (rows along y, columns along x, origin at ``(x_min, y_min)``).
    """

    __slots__ = ("point_cloud_range", "voxel_size", "map_range", "map_resolution", "_grid")

    def __init__(self, point_cloud_range: Sequence[float], voxel_size: Sequence[float],
                 map_range: Sequence[float] | None = None, map_resolution: float = 0.5):
        self.point_cloud_range = _floats(point_cloud_range, 6, "point_cloud_range")
        self.voxel_size = _floats(voxel_size, 3, "voxel_size")
        pcr, vs = self.point_cloud_range, self.voxel_size
        self._grid = tuple(  # (X, Y, Z)
            grid_cells(pcr[a], pcr[a + 3], vs[a], f"geometry: point_cloud_range along {_AXES[a]} at voxel_size "
                                                  f"{vs[a]:g}")
            for a in range(3)
        )
        self.map_range = (self.bev_range if map_range is None else _floats(map_range, 4, "map_range"))
        self.map_resolution = float(map_resolution)  # the map grid is checked where it is used (map_shape)

    # ---------------------------------------------------------------- building
    @classmethod
    def build(cls, geometry: Geometry | Mapping | None, who: str = "this part") -> Geometry:
        """A :class:`Geometry` from itself or a config dict; a clear error for None or a bad dict."""
        if isinstance(geometry, Geometry):
            return geometry
        if geometry is None or geometry == FROM_CONTEXT:
            raise ConfigError(
                f"{who} needs a geometry: set geometry = dict(point_cloud_range=[...], voxel_size=[...]) in the "
                f"config (the runner and nsmae.apis pass it to the dataset, the model and its parts), or pass "
                f"geometry=... when building the part on its own"
            )
        if not isinstance(geometry, Mapping):
            raise ConfigError(f"{who}: geometry must be a dict or a Geometry, got {type(geometry).__name__}")
        known = {"point_cloud_range", "voxel_size", "map_range", "map_resolution"}
        unknown = set(geometry) - known
        missing = {"point_cloud_range", "voxel_size"} - set(geometry)
        if unknown or missing:
            raise ConfigError(f"{who}: geometry takes {sorted(known)}; unknown {sorted(unknown)}, missing "
                              f"{sorted(missing)}")
        return cls(**geometry)

    def to_dict(self) -> dict:
        return {"point_cloud_range": list(self.point_cloud_range), "voxel_size": list(self.voxel_size),
                "map_range": list(self.map_range), "map_resolution": self.map_resolution}

    def replace(self, **changes: Any) -> Geometry:
        """A copy with some fields changed (a pillar model's voxels, say)."""
        d = self.to_dict()
        if "point_cloud_range" in changes and "map_range" not in changes:
            d.pop("map_range")  # follows the new range unless given
        d.update(changes)
        return Geometry(**d)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Geometry) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash((self.point_cloud_range, self.voxel_size, self.map_range, self.map_resolution))

    def __repr__(self) -> str:
        return (f"Geometry(point_cloud_range={list(self.point_cloud_range)}, voxel_size={list(self.voxel_size)}, "
                f"grid (Z, Y, X)={self.voxel_shape}, map_range={list(self.map_range)}, "
                f"map_resolution={self.map_resolution:g})")

    # ------------------------------------------------------------------- grids
    @property
    def grid_size(self) -> tuple[int, int, int]:
        """``(X, Y, Z)`` voxels (mmdetection3d's order)."""
        return self._grid

    @property
    def voxel_shape(self) -> tuple[int, int, int]:
        """``(Z, Y, X)`` voxels: the dense grid of the voxel coordinates ``(z, y, x)``."""
        x, y, z = self._grid
        return z, y, x

    @property
    def sparse_shape(self) -> tuple[int, int, int]:
        """``(Z + 1, Y, X)``: the SECOND / BEVFusion sparse encoder's grid (z padded by one so that the
        stride-2 stages end on whole slices: 41 -> 21 -> 11 -> 5 -> 2 for 40 layers)."""
        z, y, x = self.voxel_shape
        return z + 1, y, x

    @property
    def height_bins(self) -> int:
        """Voxel layers along z (BEV rendering samples one point per layer)."""
        return self._grid[2]

    @property
    def bev_range(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)``."""
        p = self.point_cloud_range
        return p[0], p[1], p[3], p[4]

    def bev_shape(self, stride: int = 1) -> tuple[int, int]:
        """``(Y, X)`` cells of ``stride x stride`` voxels; ``stride`` must divide the voxel grid."""
        stride = self._stride(stride)
        x, y, _ = self._grid
        return y // stride, x // stride

    def bev_cell(self, stride: int = 1) -> tuple[float, float]:
        """``(cx, cy)`` metres per BEV cell at ``stride``."""
        stride = self._stride(stride)
        return self.voxel_size[0] * stride, self.voxel_size[1] * stride

    def lss_bounds(self, stride: int) -> tuple[list[float], list[float]]:
        """LSS ``xbound``, ``ybound`` (``[min, max, step]``) of the BEV grid at ``stride`` voxels per cell
        (the stride may be fractional when LSS splats on a finer grid and then downsamples)."""
        p, v = self.point_cloud_range, self.voxel_size
        stride = float(stride)
        xb, yb = [p[0], p[3], v[0] * stride], [p[1], p[4], v[1] * stride]
        for a, b in enumerate((xb, yb)):
            grid_cells(*b, what=f"geometry: the LSS {_AXES[a]}bound at {stride:g} voxels per cell")
        return xb, yb

    @property
    def map_shape(self) -> tuple[int, int]:
        """``(Y, X)`` cells of the map grid."""
        r, s = self.map_range, self.map_resolution
        return tuple(grid_cells(r[a], r[a + 2], s, f"geometry: map_range along {_AXES[a]} at map_resolution {s:g}")
                     for a in (1, 0))

    def limit_range(self, margin: float = 8.0, z: tuple[float, float] = (-10.0, 10.0)) -> tuple[float, ...]:
        """Decoded box centres outside this ``[x_min, y_min, z_min, x_max, y_max, z_max]`` are dropped: the
        BEV range grown by ``margin`` metres (a centre regressed past the last cell is still kept)."""
        x0, y0, x1, y1 = self.bev_range
        return x0 - margin, y0 - margin, float(z[0]), x1 + margin, y1 + margin, float(z[1])

    def _stride(self, stride: int) -> int:
        if isinstance(stride, bool) or not float(stride).is_integer() or stride < 1:
            raise ConfigError(f"geometry: a BEV stride is a whole number of voxels >= 1, got {stride!r}")
        stride = int(stride)
        x, y, _ = self._grid
        if x % stride or y % stride:
            raise ConfigError(
                f"geometry: a BEV stride of {stride} voxels does not divide the {y} x {x} (Y, X) voxel grid of "
                f"{list(self.point_cloud_range)} at {list(self.voxel_size)}; make the x and y extents multiples "
                f"of {stride} voxels ({self.voxel_size[0] * stride:g} m, {self.voxel_size[1] * stride:g} m)"
            )
        return stride


def geometry_context(geometry: Geometry | Mapping | None, who: str) -> dict[str, Geometry]:
    """The build context a parent hands its parts: ``{"geometry": Geometry}``, or ``{}`` when it has none (a part
    that needs one then says so itself)."""
    return {} if geometry is None else {"geometry": Geometry.build(geometry, who)}
