"""Masking never reaches the reconstruction targets (the authors' aliased depth target bug).

The authors' depth target was ``d.detach()`` of the depth input, which their
masking then zeroed in place: the target lost exactly the masked points. Here
targets are made before masking, the masked inputs are modified in place
afterwards, and the targets must be unchanged and share no storage with any
masked input.
"""

from __future__ import annotations

import torch

from nsmae.models.maskers import DepthPointMasker, ImagePatchMasker, VoxelMasker
from nsmae.models.renderers import make_color_target


def _storage(t: torch.Tensor) -> int:
    return t.untyped_storage().data_ptr()


def test_targets_made_before_masking_survive_in_place_edits_of_masked_inputs():
    gen = torch.Generator().manual_seed(0)
    img = torch.randn(2, 3, 3, 32, 48, generator=gen)
    mean, std = torch.tensor([123.675, 116.28, 103.53]), torch.tensor([58.395, 57.12, 57.375])
    depth_in = torch.zeros(2, 3, 1, 32, 48)
    hit = torch.rand(2, 3, 32, 48, generator=gen) < 0.2
    depth_in[:, :, 0][hit] = torch.rand(int(hit.sum()), generator=gen) * 40 + 1
    voxels = torch.rand(100, 4, 5, generator=gen)
    num_points = torch.randint(1, 5, (100,), generator=gen)
    coords = torch.stack([torch.randint(0, 2, (100,), generator=gen)] + [torch.randint(0, 50, (100,))] * 3, 1)

    # Targets, made the way the pipeline / the authors did: including an alias of the input.
    color_target = make_color_target(img, mean, std, size=(8, 12))
    depth_target_alias = depth_in.detach()[:, :, 0]  # shares storage with depth_in, as in the authors' code
    color_ref, depth_ref = color_target.clone(), depth_target_alias.clone()

    masked_img = ImagePatchMasker(patch_size=4, ratio=0.5)(img, generator=gen).img
    masked_depth = DepthPointMasker(ratio=0.9)(depth_in, generator=gen).depth
    masked_vox = VoxelMasker(ratio=0.9)(voxels, num_points, coords, generator=gen)

    for t in (masked_img, masked_depth, masked_vox.voxels):
        assert _storage(t) not in {_storage(color_target), _storage(depth_target_alias), _storage(img),
                                   _storage(depth_in), _storage(voxels)}
    # What an encoder or a buggy step might do to its inputs afterwards.
    masked_img.mul_(0).add_(7)
    masked_depth.zero_()
    masked_vox.voxels.zero_()

    assert torch.equal(color_target, color_ref)
    assert torch.equal(depth_target_alias, depth_ref)
    assert int((depth_target_alias > 0).sum()) == int(hit.sum())  # no depth point lost from the target
    assert _storage(color_target) != _storage(img)
