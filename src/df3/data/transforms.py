"""Paired clip transforms: one flip and one crop drawn per sample, applied to every frame and to the label.

Forecasting learns motion between frames, so an augmentation that differs across frames of one sample would
invent motion; the same parameters go to every frame and the label (nearest-neighbour for labels).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ClipParams:
    """Crop box (y0, x0, h, w) in source pixels and whether to flip horizontally, shared by a whole clip."""

    box: tuple[int, int, int, int]
    flip: bool


def full_frame(source_hw: tuple[int, int]) -> ClipParams:
    return ClipParams((0, 0, int(source_hw[0]), int(source_hw[1])), False)


def sample_clip_params(
    rng: np.random.Generator,
    source_hw: tuple[int, int],
    crop_scale: Sequence[float] = (0.5, 1.0),
    flip_prob: float = 0.5,
) -> ClipParams:
    """A random crop (one scale in `crop_scale` for both sides, keeping the aspect ratio) and flip."""
    height, width = int(source_hw[0]), int(source_hw[1])
    scale = float(rng.uniform(crop_scale[0], crop_scale[1]))
    h, w = max(1, round(height * scale)), max(1, round(width * scale))
    y0 = int(rng.integers(0, height - h + 1))
    x0 = int(rng.integers(0, width - w + 1))
    return ClipParams((y0, x0, h, w), bool(rng.random() < flip_prob))


def apply_to_image(image: np.ndarray, params: ClipParams, out_hw: tuple[int, int]) -> np.ndarray:
    """Crop, flip and resize one image: area when shrinking, bilinear when enlarging."""
    # image: [H, W, 3] uint8 -> [out_h, out_w, 3] uint8
    y0, x0, h, w = params.box
    image = image[y0 : y0 + h, x0 : x0 + w]
    if params.flip:
        image = image[:, ::-1]
    if (h, w) != tuple(out_hw):
        shrink = out_hw[0] * out_hw[1] < h * w
        image = cv2.resize(np.ascontiguousarray(image), (out_hw[1], out_hw[0]),
                           interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)  # fmt: skip
    return np.ascontiguousarray(image)


def apply_to_label(label: np.ndarray, params: ClipParams, out_hw: tuple[int, int]) -> np.ndarray:
    """Crop, flip and resize a label map with nearest neighbour, so no id is invented (any per-pixel target:
    depth [H, W] float32, normals [H, W, 3] as well; a flip mirrors positions, not the normals' own x)."""
    # label: [H, W] uint8 (or [H, W, C] of any dtype) -> [out_h, out_w(, C)]
    y0, x0, h, w = params.box
    label = label[y0 : y0 + h, x0 : x0 + w]
    if params.flip:
        label = label[:, ::-1]
    if (h, w) != tuple(out_hw):
        label = cv2.resize(
            np.ascontiguousarray(label), (out_hw[1], out_hw[0]), interpolation=cv2.INTER_NEAREST
        )
    return np.ascontiguousarray(label)


def normalize(images: Sequence[np.ndarray], mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """uint8 RGB images -> float32 [T, 3, H, W], (x / 255 - mean) / std.

    Done in numpy, single-threaded: torch's intra-op threads on these small tensors stall under CPU contention
    (6x slower with num_workers=0 on a loaded 2-core machine)."""
    # images: T x [H, W, 3] uint8 -> [T, 3, H, W] float32
    x = np.stack(images)
    out = np.empty((x.shape[0], 3, x.shape[1], x.shape[2]), np.float32)
    for c in range(3):
        np.multiply(x[..., c], np.float32(1.0 / (255.0 * std[c])), out=out[:, c], casting="unsafe")
        out[:, c] -= np.float32(mean[c] / std[c])
    return torch.from_numpy(out)


def denormalize(frames: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """Inverse of `normalize`, back to [0, 1] floats (for visualisation and tests)."""
    # frames: [..., 3, H, W]
    shape = (3, 1, 1)
    mean_t = torch.tensor(mean, dtype=frames.dtype, device=frames.device).view(shape)
    std_t = torch.tensor(std, dtype=frames.dtype, device=frames.device).view(shape)
    return frames * std_t + mean_t


class ClipTransform:
    """Resize (and, with `augment`, randomly crop and flip) a clip of frames and its label identically."""

    def __init__(
        self,
        image_size: Sequence[int],
        mean: Sequence[float] = IMAGENET_MEAN,
        std: Sequence[float] = IMAGENET_STD,
        augment: bool = False,
        crop_scale: Sequence[float] = (0.5, 1.0),
        flip_prob: float = 0.5,
    ) -> None:
        if not (0 < crop_scale[0] <= crop_scale[1] <= 1):
            raise ValueError(f"crop_scale must satisfy 0 < low <= high <= 1, got {tuple(crop_scale)}")
        if len(mean) != 3 or len(std) != 3:
            raise ValueError(f"mean and std need 3 values (RGB), got mean={tuple(mean)} std={tuple(std)}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.mean, self.std = tuple(float(m) for m in mean), tuple(float(s) for s in std)
        self.augment = augment
        self.crop_scale = tuple(float(c) for c in crop_scale)
        self.flip_prob = float(flip_prob)

    def params(self, source_hw: tuple[int, int], rng: np.random.Generator) -> ClipParams:
        if not self.augment:
            return full_frame(source_hw)
        return sample_clip_params(rng, source_hw, self.crop_scale, self.flip_prob)

    def __call__(
        self, images: Sequence[np.ndarray], label: np.ndarray | None, rng: np.random.Generator
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        # images: T x [H, W, 3] uint8, label: [H, W] uint8 -> frames [T, 3, h, w] float32, label [h, w] int64
        return self.apply(images, label, self.params(images[0].shape[:2], rng))

    def apply(
        self, images: Sequence[np.ndarray], label: np.ndarray | None, params: ClipParams
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``__call__`` with the clip's parameters drawn already (a reader that must know whether it flipped)."""
        frames = normalize(
            [apply_to_image(im, params, self.image_size) for im in images], self.mean, self.std
        )
        if label is None:
            return frames, None
        return frames, torch.from_numpy(apply_to_label(label, params, self.image_size)).long()
