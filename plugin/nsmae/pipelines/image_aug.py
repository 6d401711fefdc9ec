"""Image steps: resize / crop / flip / rotate with the matching pixel transform, and normalisation.

Pixel coordinates follow OpenCV (and the intrinsics): ``(u, v)`` with integer
values at pixel CENTRES, u along the width, v down. A projected point is
``(u, v, d) = (x / z, y / z, z)`` of ``lidar2img @ p``; the augmentation
matrix acts on ``(u, v, d, 1)`` after that perspective division:
``pixel' = img_aug_matrix @ (u, v, d, 1)``, leaving ``d`` unchanged.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from nsmae.errors import ConfigError, DataError
from nsmae.registry import TRANSFORMS

__all__ = ["ImageAug3D", "NormalizeImages", "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _affine(a: np.ndarray) -> np.ndarray:
    """3x3 pixel affine -> 4x4 acting on (u, v, d, 1)."""
    m = np.eye(4)
    m[:2, :2], m[:2, 3] = a[:2, :2], a[:2, 2]
    return m


@TRANSFORMS.register_module()
class ImageAug3D:
    """Resize, crop, flip and rotate every camera image, recording the pixel map as ``img_aug_matrix``.

    BEVFusion's augmentation, per camera: resize by ``r``, crop a
    ``final_dim`` window (horizontally at random, vertically so that a
    fraction ``bot_pct`` of the resized image below the window is cut off),
    flip left-right, rotate by ``rot`` degrees counter-clockwise about the
    window's centre. Training (``is_train=True``) draws ``r ~ U(resize_lim)``,
    ``bot_pct ~ U(bot_pct_lim)``, a random crop, a flip with probability 0.5
    (``rand_flip``) and ``rot ~ U(rot_lim)``; testing uses the means of the
    ranges, a centred crop, no flip and no rotation, so it is deterministic.

    The resize is ``cv2.resize`` (area interpolation when shrinking, which
    avoids aliasing; its pixel map is ``u' = s (u + 0.5) - 0.5``, exact for
    OpenCV's centre-aligned resampling), then the crop, flip and rotation are
    one ``cv2.warpAffine`` (bilinear, zeros outside). The composed map, exact
    for the pixels written, is recorded.

    Args:
        final_dim: output (H, W).
        resize_lim: (lo, hi) resize factors relative to the original size.
        bot_pct_lim: (lo, hi) fraction of the resized height cut below the crop.
        rot_lim: (lo, hi) rotation in degrees.
        rand_flip: allow random left-right flips in training.
        is_train: random (True) or deterministic test-time (False) parameters.
    Reads ``img`` (N, H, W, 3) (or a list of differently sized images); writes
    ``img`` (N, fH, fW, 3) float32 in [0, 1], ``img_shape`` (N, 2) = (fH, fW),
    ``img_aug_matrix`` (N, 4, 4) float32 (composed after any earlier one),
    ``img_aug_params`` (per camera: resize, crop (x0, y0), flip, rotate).
    """

    def __init__(self, final_dim: Sequence[int], resize_lim: Sequence[float], bot_pct_lim: Sequence[float] = (0.0, 0.0),
                 rot_lim: Sequence[float] = (0.0, 0.0), rand_flip: bool = False, is_train: bool = False):
        if len(final_dim) != 2 or min(final_dim) < 1:
            raise ConfigError(f"ImageAug3D: final_dim must be (H, W) > 0, got {final_dim}")
        for name, lim in (("resize_lim", resize_lim), ("bot_pct_lim", bot_pct_lim), ("rot_lim", rot_lim)):
            if len(lim) != 2 or lim[0] > lim[1]:
                raise ConfigError(f"ImageAug3D: {name} must be (lo, hi) with lo <= hi, got {lim}")
        if resize_lim[0] <= 0:
            raise ConfigError(f"ImageAug3D: resize_lim must be > 0, got {resize_lim}")
        self.final_dim = (int(final_dim[0]), int(final_dim[1]))
        self.resize_lim = tuple(float(v) for v in resize_lim)
        self.bot_pct_lim = tuple(float(v) for v in bot_pct_lim)
        self.rot_lim = tuple(float(v) for v in rot_lim)
        self.rand_flip = rand_flip
        self.is_train = is_train

    def sample(self, h: int, w: int) -> dict:
        """Augmentation parameters for one (h, w) image."""
        fh, fw = self.final_dim
        if self.is_train:
            r = np.random.uniform(*self.resize_lim)
            nw, nh = int(w * r), int(h * r)
            crop_y = int((1 - np.random.uniform(*self.bot_pct_lim)) * nh) - fh
            crop_x = int(np.random.uniform(0, max(0, nw - fw)))
            flip = bool(self.rand_flip and np.random.rand() < 0.5)
            rot = float(np.random.uniform(*self.rot_lim))
        else:
            r = float(np.mean(self.resize_lim))
            nw, nh = int(w * r), int(h * r)
            crop_y = int((1 - float(np.mean(self.bot_pct_lim))) * nh) - fh
            crop_x = int(max(0, nw - fw) / 2)
            flip, rot = False, 0.0
        return {"resize": r, "resized": (max(nh, 1), max(nw, 1)), "crop": (crop_x, crop_y), "flip": flip,
                "rotate": rot}

    def apply(self, img: np.ndarray, p: dict) -> tuple[np.ndarray, np.ndarray]:
        """Augment one (H, W, 3) image; returns the (fH, fW, 3) float32 image and the 3x3 pixel map."""
        h, w = img.shape[:2]
        fh, fw = self.final_dim
        nh, nw = p["resized"]
        interp = cv2.INTER_AREA if nh < h or nw < w else cv2.INTER_LINEAR
        resized = cv2.resize(img, (nw, nh), interpolation=interp) if (nh, nw) != (h, w) else img
        sx, sy = nw / w, nh / h
        a_resize = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        cx, cy = p["crop"]
        a = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
        if p["flip"]:
            a = np.array([[-1.0, 0.0, fw - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ a
        if p["rotate"]:
            th = math.radians(p["rotate"])
            c, s = math.cos(th), math.sin(th)
            ox, oy = (fw - 1) / 2, (fh - 1) / 2
            # counter-clockwise on screen (v points down): u' = c u + s v, v' = -s u + c v about the centre
            rot = np.array([[c, s, ox - c * ox - s * oy], [-s, c, oy + s * ox - c * oy], [0.0, 0.0, 1.0]])
            a = rot @ a
        src = resized.astype(np.float32) / 255.0 if resized.dtype == np.uint8 else resized.astype(np.float32)
        out = cv2.warpAffine(src, a[:2], (fw, fh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=(0.0, 0.0, 0.0))
        return out, a @ a_resize

    def __call__(self, results: dict) -> dict:
        if "img" not in results:
            raise DataError("ImageAug3D: no 'img' in the sample; put LoadMultiViewImages before it")
        if "depth_per_target" in results:
            raise ConfigError("ImageAug3D runs after MakeDepthTargets; put it before, the targets use its matrix")
        images, mats, params = [], [], []
        for img in results["img"]:
            p = self.sample(*img.shape[:2])
            out, a = self.apply(img, p)
            images.append(out)
            mats.append(_affine(a))
            params.append(p)
        n = len(images)
        prev = np.asarray(results.get("img_aug_matrix", np.tile(np.eye(4), (n, 1, 1))), dtype=np.float64)
        results["img"] = np.stack(images)  # (N, fH, fW, 3)
        results["img_shape"] = np.tile(np.array(self.final_dim, dtype=np.int64), (n, 1))
        results["img_aug_matrix"] = (np.stack(mats) @ prev).astype(np.float32)
        results["img_aug_params"] = params
        return results


@TRANSFORMS.register_module()
class NormalizeImages:
    """``img = (img - mean) / std`` per RGB channel, keeping ``mean`` and ``std`` to undo it.

    The image is taken in [0, 1] (uint8 images are divided by 255 first), so
    ``mean`` / ``std`` are in [0, 1] units (ImageNet's by default). Writes
    ``img`` float32 and ``img_norm_mean`` / ``img_norm_std`` (3,) float32; the
    colour target is ``img * std + mean`` with exactly these float32 values.
    """

    def __init__(self, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD):
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ConfigError(f"NormalizeImages: mean and std take 3 values (RGB), std > 0; got {mean}, {std}")
        self.mean = np.asarray(mean, dtype=np.float32)
        self.std = np.asarray(std, dtype=np.float32)

    def __call__(self, results: dict) -> dict:
        img = results["img"]
        if isinstance(img, list):
            raise DataError("NormalizeImages: the cameras have different image sizes; put ImageAug3D before it "
                            "to bring them to one size")
        img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
        results["img"] = (img - self.mean) / self.std
        results["img_norm_mean"] = self.mean.copy()
        results["img_norm_std"] = self.std.copy()
        return results
