"""Box utilities of nsmae.structures against direct float64 counts."""

import numpy as np

from nsmae.structures import points_in_boxes


def test_points_in_boxes_against_a_direct_count():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-6, 6, (4000, 3))
    boxes = np.array([[0.5, -1.0, 0.2, 3.0, 1.5, 2.0, 0.4], [-3.0, 2.0, -1.0, 1.0, 4.0, 1.0, -1.2]])
    counts = points_in_boxes(pts, boxes, margin=0.05)
    for k, b in enumerate(boxes):
        c, s = np.cos(b[6]), np.sin(b[6])
        d = pts - b[:3]
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)  # box frame
        inside = np.all(np.abs(local) <= b[3:6] / 2 + 0.05, axis=1)
        assert counts[k] == inside.sum()


def test_valid_box_mask_numpy_and_torch():
    import torch

    from nsmae.structures import valid_box_mask

    boxes = np.array([[0, 0, 0, 4.0, 2.0, 1.5, 0.3],  # a box
                      [0, 0, 0, 4.0, 0.0, 1.5, 0.3],  # exp(log-size) underflowed
                      [0, 0, 0, np.inf, 2.0, 1.5, 0.3],  # overflowed
                      [np.nan, 0, 0, 4.0, 2.0, 1.5, 0.3],
                      [0, 0, 0, 4.0, 2.0, 1.5, 0.3]], np.float32)
    want = [True, False, False, False, True]
    assert valid_box_mask(boxes).tolist() == want
    assert valid_box_mask(torch.from_numpy(boxes)).tolist() == want
    # (B, K, 9) with velocity: only the first seven columns count, a NaN velocity is allowed
    vel = np.concatenate([boxes, np.full((5, 2), np.nan, np.float32)], 1)[None]
    assert valid_box_mask(torch.from_numpy(vel)).tolist() == [want]
