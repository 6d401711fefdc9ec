"""One vocabulary for tensor dimensions, used in every shape annotation and comment.

    B  batch                      N  cameras per sample
    P  points                     V  voxels (non-empty), over the whole batch
    R  rays                       S  samples per ray
    C  channels                   D  depth bins (LSS frustum / PER rendering)
    H, W   image height, width    X, Y, Z   grid cells along x, y, z
    M  boxes (objects)            K  points per voxel (max)

Mask values mean the same everywhere: 1 (True) = masked out / hidden from the
encoder, 0 = visible. Target validity masks are named ``*_valid``.
See :mod:`nsmae.structures` for frames, transforms, boxes and grids.
"""

from typing import Any

import torch

Tensor = torch.Tensor
#: A batch dict as the collate function makes it and models receive it.
Batch = dict[str, Any]
