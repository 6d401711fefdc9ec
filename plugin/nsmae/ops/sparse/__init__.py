"""Sparse 3D convolution in pure PyTorch: ``SparseTensor`` and submanifold / strided / inverse conv layers.

See :mod:`nsmae.ops.sparse.conv` for the layers and the weight layout
``(out, kz, ky, kx, in)`` (spconv's), and :mod:`nsmae.ops.sparse.indices` for
how the per-offset index pairs are built (sorted int64 keys + ``searchsorted``) and laid out for the
conv's gather - matmul - segmented sum.
"""

from nsmae.ops.sparse.conv import SparseConv3d, SparseInverseConv3d, SubMConv3d, sparse_conv
from nsmae.ops.sparse.indices import (
    IndicePairs,
    build_conv_pairs,
    build_submanifold_pairs,
    conv_output_shape,
)
from nsmae.ops.sparse.tensor import SparseTensor

__all__ = [
    "SparseTensor",
    "SubMConv3d",
    "SparseConv3d",
    "SparseInverseConv3d",
    "sparse_conv",
    "IndicePairs",
    "build_submanifold_pairs",
    "build_conv_pairs",
    "conv_output_shape",
]
