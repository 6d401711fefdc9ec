"""Small geometric building blocks of the synthetic world: oriented boxes (``Solids``) and rectangle tests.

Boxes follow the nsmae convention (``nsmae.structures``): ``(x, y, z)`` the
geometric centre, ``(dx, dy, dz)`` the size with ``dx`` along the heading, ``yaw``
counter-clockwise about +z. Every box stands upright (rotation about z only),
which is what the slab test in :mod:`.sensors` assumes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["Solids", "rect_corners", "rects_overlap", "rect_strip_range", "yaw_matrix", "pose_matrix"]


@dataclass
class Solids:
    """M upright oriented boxes as the sensors see them, in one frame (the global frame in the world).

    Attributes:
        centers: (M, 3) float64 geometric centres.
        sizes: (M, 3) float64 ``(dx, dy, dz)``.
        yaws: (M,) float64 heading angles.
        kinds: (M,) int index into :data:`.textures.KINDS` (classes first, then scenery).
        variants: (M,) int per-instance style (e.g. cycle with / without rider).
        colours: (M, 3) float32 primary albedo; ``colours2``: (M, 3) secondary albedo.
        seeds: (M,) int texture seeds.
        owners: (M,) int index of the labelled object a box is part of (-1: scenery).
    """

    centers: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    kinds: np.ndarray
    variants: np.ndarray
    colours: np.ndarray
    colours2: np.ndarray
    seeds: np.ndarray
    owners: np.ndarray | None = None

    def __post_init__(self):
        self.centers = np.asarray(self.centers, np.float64).reshape(-1, 3)
        M = len(self.centers)
        self.sizes = np.asarray(self.sizes, np.float64).reshape(M, 3)
        self.yaws = np.asarray(self.yaws, np.float64).reshape(M)
        self.kinds = np.asarray(self.kinds, np.int64).reshape(M)
        self.variants = np.asarray(self.variants, np.int64).reshape(M)
        self.colours = np.asarray(self.colours, np.float32).reshape(M, 3)
        self.colours2 = np.asarray(self.colours2, np.float32).reshape(M, 3)
        self.seeds = np.asarray(self.seeds, np.int64).reshape(M)
        self.owners = np.full(M, -1, np.int64) if self.owners is None else np.asarray(self.owners, np.int64).reshape(M)

    def __len__(self) -> int:
        return len(self.centers)

    @classmethod
    def empty(cls) -> Solids:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, int), np.zeros(0, int),
                   np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, int))

    @classmethod
    def make(cls, centers, sizes, yaws, kinds, colours=(0.5, 0.5, 0.5), colours2=None, variants=0, seeds=None,
             owners=None):
        """Build from broadcastable arrays (a convenience for hand-built test scenes)."""
        centers = np.asarray(centers, np.float64).reshape(-1, 3)
        M = len(centers)
        colours = np.broadcast_to(np.asarray(colours, np.float32), (M, 3))
        colours2 = colours if colours2 is None else np.broadcast_to(np.asarray(colours2, np.float32), (M, 3))
        seeds = np.arange(M) if seeds is None else seeds
        return cls(centers, np.broadcast_to(np.asarray(sizes, np.float64), (M, 3)),
                   np.broadcast_to(np.asarray(yaws, np.float64), (M,)),
                   np.broadcast_to(np.asarray(kinds), (M,)), np.broadcast_to(np.asarray(variants), (M,)),
                   colours, colours2, np.broadcast_to(np.asarray(seeds), (M,)),
                   None if owners is None else np.broadcast_to(np.asarray(owners), (M,)))

    @staticmethod
    def concat(parts) -> Solids:
        parts = list(parts)
        if not parts:
            return Solids.empty()
        return Solids(*[np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Solids)])

    def take(self, index) -> Solids:
        return Solids(*[getattr(self, f.name)[index] for f in fields(Solids)])

    def corners(self) -> np.ndarray:
        """(M, 8, 3) corners; bit 0 of the corner index picks +x, bit 1 +y, bit 2 +z (box frame)."""
        signs = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64) * 2 - 1
        local = signs[None] * (self.sizes[:, None, :] / 2)  # (M, 8, 3)
        c, s = np.cos(self.yaws)[:, None], np.sin(self.yaws)[:, None]
        x = local[..., 0] * c - local[..., 1] * s
        y = local[..., 0] * s + local[..., 1] * c
        return np.stack([x, y, local[..., 2]], -1) + self.centers[:, None, :]


def yaw_matrix(yaw: float) -> np.ndarray:
    """3x3 rotation about +z by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """4x4 ``a2b`` of a frame at ``(x, y, z)`` in b, rotated by ``yaw`` about +z."""
    m = np.eye(4)
    m[:3, :3] = yaw_matrix(yaw)
    m[:3, 3] = (x, y, z)
    return m


def rect_corners(centres: np.ndarray, sizes: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    """(M, 4, 2) counter-clockwise corners of BEV rectangles with (M, 2) centres and (M, 2) (dx, dy) sizes."""
    sx = np.array([1.0, -1.0, -1.0, 1.0])
    sy = np.array([1.0, 1.0, -1.0, -1.0])
    lx = sx[None] * sizes[:, :1] / 2
    ly = sy[None] * sizes[:, 1:2] / 2
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    return np.stack([centres[:, :1] + lx * c - ly * s, centres[:, 1:2] + lx * s + ly * c], -1)


def rects_overlap(ca, sa, ya, cb, sb, yb, margin: float = 0.0) -> np.ndarray:
    """(N, M) whether BEV rectangles a and b overlap (separating-axis test, exact).

    Args:
        ca, cb: (N, 2), (M, 2) centres; sa, sb: (N, 2), (M, 2) sizes ``(dx, dy)``; ya, yb: yaws.
        margin: clearance in metres: rectangles closer than this (along some axis) count as overlapping.
    """
    ca, sa, ya = np.asarray(ca, float), np.asarray(sa, float), np.asarray(ya, float)
    cb, sb, yb = np.asarray(cb, float), np.asarray(sb, float), np.asarray(yb, float)
    d = cb[None, :, :] - ca[:, None, :]  # (N, M, 2)
    axes_a = np.stack([np.stack([np.cos(ya), np.sin(ya)], -1), np.stack([-np.sin(ya), np.cos(ya)], -1)], 1)
    axes_b = np.stack([np.stack([np.cos(yb), np.sin(yb)], -1), np.stack([-np.sin(yb), np.cos(yb)], -1)], 1)
    overlap = np.ones(d.shape[:2], bool)
    for k in range(2):  # axes of a
        ax = axes_a[:, k][:, None, :]  # (N, 1, 2)
        ra = sa[:, k][:, None] / 2
        rb = (np.abs((axes_b[None, :, 0] * ax).sum(-1)) * sb[None, :, 0] / 2
              + np.abs((axes_b[None, :, 1] * ax).sum(-1)) * sb[None, :, 1] / 2)
        overlap &= np.abs((d * ax).sum(-1)) < ra + rb + margin
    for k in range(2):  # axes of b
        ax = axes_b[:, k][None, :, :]  # (1, M, 2)
        rb = sb[:, k][None, :] / 2
        ra = (np.abs((axes_a[:, None, 0] * ax).sum(-1)) * sa[:, None, 0] / 2
              + np.abs((axes_a[:, None, 1] * ax).sum(-1)) * sa[:, None, 1] / 2)
        overlap &= np.abs((d * ax).sum(-1)) < ra + rb + margin
    return overlap


def rect_strip_range(centres, sizes, yaws, origin, normal):
    """(M,), (M,) min and max of the signed offset ``(p - origin) . normal`` over each rectangle."""
    corners = rect_corners(np.asarray(centres, float), np.asarray(sizes, float), np.asarray(yaws, float))
    u = (corners - np.asarray(origin, float)) @ np.asarray(normal, float)
    return u.min(1), u.max(1)
