"""``SparseEncoder``: the SECOND / VoxelNet sparse 3D conv encoder, voxels -> lidar BEV map e_L^BEV.

The layout of mmdetection3d's ``SparseEncoder`` (SECOND, Part-A2, CenterPoint)
and BEVFusion's ``SparseEncoder``, on our pure-PyTorch sparse conv
(:mod:`nsmae.ops.sparse`):

1. ``conv_input``: a submanifold 3x3x3 conv ``in_channels -> base_channels``.
2. Four stages (``encoder_channels``). ``block_type='conv_module'`` (SECOND):
   every stage but the first starts with a strided 3x3x3 ``SparseConv3d``
   (stride 2, the stage's first padding) followed by submanifold convs.
   ``block_type='basicblock'`` (BEVFusion, CenterPoint): every stage is
   residual submanifold ``SparseBasicBlock`` s and every stage but the last ends
   with a strided 3x3x3 conv. Either way three strided convs: output stride 8
   in x and y.
3. ``conv_out``: a ``(3, 1, 1)`` conv with stride ``(2, 1, 1)`` along z.
4. Densify ``(B, C, Z', Y', X')`` and fold z into channels: the BEV map
   ``(B, C * Z', Y', X')``, channel ``c * Z' + z``, rows along y and columns along
   x with the origin at (x_min, y_min) (docs/conventions.md, "Grids").

Coordinates are ``(b, z, y, x)`` (mmdetection3d's order too; BEVFusion's
torchsparse port stores ``(b, x, y, z)``, so its ``sparse_shape`` and paddings read
backwards: its ``[1440, 1440, 41]`` and padding ``[1, 1, 0]`` are our
``(41, 1440, 1440)`` and ``(0, 1, 1)``). Norms are ``BatchNorm1d`` on the active
sites' features (eps 1e-3, momentum 0.01 by default).

Geometry of the paper / BEVFusion nuScenes config (0.075 m x 0.075 m x 0.2 m,
x, y in [-54, 54], z in [-5, 3]): ``sparse_shape=(41, 1440, 1440)``,
``encoder_channels=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128))``,
``encoder_paddings=((0, 0, 1), (0, 0, 1), (0, 0, (0, 1, 1)), (0, 0))``,
``block_type='basicblock'``: z goes 41 -> 21 -> 11 -> 5 -> 2, so e_L^BEV is
``(B, 256, 180, 180)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import Tensor, nn

from nsmae.errors import ConfigError
from nsmae.models.backbones.frozen import FreezeMixin
from nsmae.models.layers import BN1D_MMDET3D, build_norm
from nsmae.ops.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d, conv_output_shape
from nsmae.ops.sparse.indices import to_triple
from nsmae.registry import MODELS
from nsmae.structures import Geometry

__all__ = ["SparseConvModule", "SparseBasicBlock", "SparseEncoder"]

_CONV_TYPES = {"SubMConv3d": SubMConv3d, "SparseConv3d": SparseConv3d, "SparseInverseConv3d": SparseInverseConv3d}
def _make_norm(norm_cfg: Mapping | None, channels: int, who: str) -> nn.Module:
    norm = build_norm(norm_cfg, channels, who, dims=1)
    return nn.Identity() if norm is None else norm


def _make_act(activation: str, who: str) -> nn.Module:
    acts = {"relu": nn.ReLU, "swish": nn.SiLU, "silu": nn.SiLU}
    if activation not in acts:
        raise ConfigError(f"{who}: activation must be one of {sorted(acts)}, got {activation!r}")
    return acts[activation](inplace=True)


@MODELS.register_module()
class SparseConvModule(nn.Module):
    """A sparse conv with a norm and an activation on the features, in a chosen order.

    Args:
        in_channels, out_channels: C_in, C_out.
        kernel_size, stride, padding: of the conv (int or ``(z, y, x)``).
        conv_type: ``'SubMConv3d'``, ``'SparseConv3d'`` or ``'SparseInverseConv3d'``.
        indice_key: the conv's index-pair key.
        norm_cfg: ``dict(type='BN1d', eps=..., momentum=...)`` (eps 1e-3, momentum 0.01 by default); None: no
            norm.
        order: a permutation of ``('conv', 'norm', 'act')`` or ``('conv',)``;
            a norm before the conv normalises C_in channels.
        activation: ``'relu'`` or ``'swish'`` / ``'silu'``.
        bias: whether the conv has a bias; None: only when no norm follows it.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | Sequence[int] = 3,
        stride: int | Sequence[int] = 1,
        padding: int | Sequence[int] = 0,
        conv_type: str = "SubMConv3d",
        indice_key: str | None = None,
        norm_cfg: Mapping | None = BN1D_MMDET3D,
        order: Sequence[str] = ("conv", "norm", "act"),
        activation: str = "relu",
        bias: bool | None = None,
    ):
        super().__init__()
        order = tuple(order)
        if order != ("conv",) and (len(order) != 3 or set(order) != {"conv", "norm", "act"}):
            raise ConfigError(
                f"SparseConvModule: order must be a permutation of ('conv', 'norm', 'act') or ('conv',), got {order}"
            )
        if conv_type not in _CONV_TYPES:
            raise ConfigError(f"SparseConvModule: conv_type must be one of {sorted(_CONV_TYPES)}, got {conv_type!r}")
        self.order = order
        has_norm_after = "norm" in order and order.index("norm") > order.index("conv")
        bias = not has_norm_after if bias is None else bool(bias)
        if conv_type == "SparseInverseConv3d":
            conv = SparseInverseConv3d(in_channels, out_channels, kernel_size, indice_key=indice_key, bias=bias)
        else:
            conv = _CONV_TYPES[conv_type](
                in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=bias,
                indice_key=indice_key,
            )
        self.conv = conv
        if "norm" in order:
            norm_channels = out_channels if has_norm_after else in_channels
            self.norm = _make_norm(norm_cfg, norm_channels, "SparseConvModule")
            self.act = _make_act(activation, "SparseConvModule")

    def forward(self, x: SparseTensor) -> SparseTensor:
        """(V_in, C_in) features on ``x``'s sites -> (V_out, C_out) on the conv's output sites."""
        for step in self.order:
            if step == "conv":
                x = self.conv(x)
            elif step == "norm":
                x = x.replace_feature(self.norm(x.features))
            else:
                x = x.replace_feature(self.act(x.features))
        return x


@MODELS.register_module()
class SparseBasicBlock(nn.Module):
    """Residual block of two submanifold 3x3x3 convs: ``act(bn2(conv2(act(bn1(conv1(x))))) + x)``.

    Args:
        in_channels, out_channels: must be equal (the identity shortcut).
        norm_cfg: as in :class:`SparseConvModule`.
        indice_key: key of both convs (they share pairs anyway).
        activation: ``'relu'`` or ``'swish'`` / ``'silu'``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        norm_cfg: Mapping | None = BN1D_MMDET3D,
        indice_key: str | None = None,
        activation: str = "relu",
    ):
        super().__init__()
        if in_channels != out_channels:
            raise ConfigError(
                f"SparseBasicBlock: the identity shortcut needs in_channels == out_channels, got "
                f"{in_channels} and {out_channels}"
            )
        self.conv1 = SubMConv3d(in_channels, out_channels, 3, bias=False, indice_key=indice_key)
        self.bn1 = _make_norm(norm_cfg, out_channels, "SparseBasicBlock")
        self.conv2 = SubMConv3d(out_channels, out_channels, 3, bias=False, indice_key=indice_key)
        self.bn2 = _make_norm(norm_cfg, out_channels, "SparseBasicBlock")
        self.act = _make_act(activation, "SparseBasicBlock")

    def forward(self, x: SparseTensor) -> SparseTensor:
        """(V, C) -> (V, C) on the same sites."""
        identity = x.features
        out = self.conv1(x)
        out = out.replace_feature(self.act(self.bn1(out.features)))
        out = self.conv2(out)
        return out.replace_feature(self.act(self.bn2(out.features) + identity))


@MODELS.register_module()
class SparseEncoder(FreezeMixin, nn.Module):
    """SECOND / VoxelNet sparse encoder: voxel features -> lidar BEV map (B, C * Z', Y', X').

    Args:
        in_channels: voxel feature channels (4 from the mean VFE on x, y, z, intensity).
        geometry: the model's :class:`~nsmae.structures.Geometry` (handed down by the detector); the grid is
            its ``sparse_shape``, ``(Z + 1, Y, X)`` voxels.
        order: conv module order, ``('conv', 'norm', 'act')`` (post-activation)
            or a pre-activation permutation (then ``conv_input`` is a bare conv).
        norm_cfg: ``dict(type='BN1d', eps=1e-3, momentum=0.01)`` by default; None: no norm.
        base_channels: output channels of ``conv_input``.
        output_channels: output channels of ``conv_out`` (C).
        encoder_channels: channels of each layer of each stage.
        encoder_paddings: padding of each layer of each stage (int or
            ``(z, y, x)``); only the strided convs' paddings matter (submanifold
            convs centre their kernel).
        block_type: ``'conv_module'`` (SECOND) or ``'basicblock'`` (BEVFusion).
        activation: ``'relu'`` or ``'swish'`` / ``'silu'``.
        frozen: freeze all parameters and norm statistics.

    Attributes:
        output_shape: ``(Z', Y', X')`` after ``conv_out``.
        out_channels: ``output_channels * Z'``, the BEV map's channels.
    """

    def __init__(
        self,
        in_channels: int,
        geometry: Geometry | Mapping | None = None,
        order: Sequence[str] = ("conv", "norm", "act"),
        norm_cfg: Mapping | None = BN1D_MMDET3D,
        base_channels: int = 16,
        output_channels: int = 128,
        encoder_channels: Sequence[Sequence[int]] = ((16,), (32, 32, 32), (64, 64, 64), (64, 64, 64)),
        encoder_paddings: Sequence[Sequence] = ((1,), (1, 1, 1), (1, 1, 1), ((0, 1, 1), 1, 1)),
        block_type: str = "conv_module",
        activation: str = "relu",
        frozen: bool = False,
    ):
        super().__init__()
        if block_type not in ("conv_module", "basicblock"):
            raise ConfigError(f"SparseEncoder: block_type must be 'conv_module' or 'basicblock', got {block_type!r}")
        order = tuple(order)
        if len(order) != 3 or set(order) != {"conv", "norm", "act"}:
            raise ConfigError(f"SparseEncoder: order must be a permutation of ('conv', 'norm', 'act'), got {order}")
        if len(encoder_paddings) != len(encoder_channels) or any(
            len(tuple(p)) != len(tuple(c)) for p, c in zip(encoder_paddings, encoder_channels)
        ):
            raise ConfigError(
                f"SparseEncoder: encoder_paddings must have one entry per layer of encoder_channels, got "
                f"encoder_channels {encoder_channels} and encoder_paddings {encoder_paddings}"
            )
        self.geometry = Geometry.build(geometry, "SparseEncoder")
        self.sparse_shape = self.geometry.sparse_shape
        self.in_channels = int(in_channels)
        self.block_type = block_type
        common = dict(norm_cfg=norm_cfg, order=order, activation=activation)
        shape = self.sparse_shape

        # Pre-activation: a bare conv whose output the next module normalises (so no bias either).
        self.conv_input = SparseConvModule(
            in_channels, base_channels, 3, padding=1, conv_type="SubMConv3d", indice_key="subm1",
            norm_cfg=norm_cfg, order=order if order[0] == "conv" else ("conv",), activation=activation, bias=False,
        )
        c_in = base_channels
        self.encoder_layers = nn.Sequential()
        num_stages = len(encoder_channels)
        for i, (channels, paddings) in enumerate(zip(encoder_channels, encoder_paddings)):
            blocks: list[nn.Module] = []
            channels = tuple(channels)
            for j, (c_out, pad) in enumerate(zip(channels, tuple(paddings))):
                strided = (block_type == "conv_module" and i != 0 and j == 0) or (
                    block_type == "basicblock" and j == len(channels) - 1 and i != num_stages - 1
                )
                if strided:
                    blocks.append(SparseConvModule(
                        c_in, c_out, 3, stride=2, padding=pad, conv_type="SparseConv3d",
                        indice_key=f"spconv{i + 1}", **common,
                    ))
                    shape = conv_output_shape(shape, (3, 3, 3), (2, 2, 2), to_triple(pad, "padding"), (1, 1, 1))
                elif block_type == "basicblock":
                    blocks.append(SparseBasicBlock(
                        c_in, c_out, norm_cfg=norm_cfg, indice_key=f"subm{i + 1}", activation=activation,
                    ))
                else:
                    blocks.append(SparseConvModule(
                        c_in, c_out, 3, padding=pad, conv_type="SubMConv3d", indice_key=f"subm{i + 1}", **common,
                    ))
                c_in = c_out
            self.encoder_layers.add_module(f"encoder_layer{i + 1}", nn.Sequential(*blocks))

        self.conv_out = SparseConvModule(
            c_in, output_channels, (3, 1, 1), stride=(2, 1, 1), padding=0, conv_type="SparseConv3d",
            indice_key="spconv_down2", norm_cfg=norm_cfg, activation=activation,
        )
        self.output_shape = conv_output_shape(shape, (3, 1, 1), (2, 1, 1), (0, 0, 0), (1, 1, 1))
        self.out_channels = int(output_channels) * self.output_shape[0]
        if frozen:
            self.freeze()

    def forward(self, voxel_features: Tensor, voxel_coords: Tensor, batch_size: int) -> Tensor:
        """Encode the active voxels into the lidar BEV map e_L^BEV.

        Args:
            voxel_features: (V, in_channels), e.g. the mean VFE's output.
            voxel_coords: (V, 4) int ``(b, z, y, x)`` inside ``sparse_shape``, unique.
            batch_size: B.

        Returns:
            (B, out_channels, Y', X') with ``out_channels = output_channels * Z'``;
            rows along y, columns along x, stride 8 in both.
        """
        if voxel_features.dim() != 2 or voxel_features.shape[1] != self.in_channels:
            raise ValueError(
                f"SparseEncoder: voxel_features must be (V, {self.in_channels}), got {tuple(voxel_features.shape)}"
            )
        x = SparseTensor(voxel_features, voxel_coords, self.sparse_shape, batch_size)
        x.check_bounds()
        x = self.conv_input(x)
        x = self.encoder_layers(x)
        x = self.conv_out(x)
        dense = x.dense()  # (B, C, Z', Y', X')
        b, c, z, y, w = dense.shape
        return dense.reshape(b, c * z, y, w)  # (B, C * Z', Y', X'), channel c * Z' + z
