"""The one sliding window: split an image into windows the backbone sees, stitch per-window outputs back.

The paper runs 768x1536 inputs as two 768x768 windows. Windows advance by `stride`; the last one is aligned
to the right/bottom edge so the whole image is covered, and overlapping outputs are averaged.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class WindowLayout:
    """Where each window of `split_windows` came from: enough to stitch outputs back."""

    batch: int
    size: tuple[int, int]  # (H, W) of the input
    window: tuple[int, int]  # (h, w)
    origins: tuple[tuple[int, int], ...]  # (y0, x0) of each window, row-major

    @property
    def num_windows(self) -> int:
        return len(self.origins)


def _pair(value: int | Sequence[int], name: str) -> tuple[int, int]:
    if isinstance(value, int):
        return value, value
    if len(value) != 2:
        raise ValueError(f"{name} must be an int or (h, w), got {value!r}")
    return int(value[0]), int(value[1])


def window_starts(length: int, window: int, stride: int) -> list[int]:
    """Start offsets along one axis: 0, stride, 2*stride, ..., plus one flush with the end if needed."""
    if window > length:
        raise ValueError(f"window {window} is larger than the input side {length}")
    if stride <= 0 or stride > window:
        raise ValueError(f"stride must be in 1..window ({window}) so windows cover the input, got {stride}")
    starts = list(range(0, length - window + 1, stride))
    if starts[-1] + window < length:
        starts.append(length - window)
    return starts


def split_windows(
    x: torch.Tensor, window: int | Sequence[int], stride: int | Sequence[int] | None = None
) -> tuple[torch.Tensor, WindowLayout]:
    """Cut `x` into windows, batch-major (all windows of image 0, then of image 1, ...)."""
    # x: [B, C, H, W] -> windows: [B * nw, C, h, w]
    if x.dim() != 4:
        raise ValueError(f"split_windows expects [B, C, H, W], got shape {tuple(x.shape)}")
    window = _pair(window, "window")
    stride = window if stride is None else _pair(stride, "stride")
    B, C, H, W = x.shape
    ys = window_starts(H, window[0], stride[0])
    xs = window_starts(W, window[1], stride[1])
    origins = tuple((y, x0) for y in ys for x0 in xs)
    h, w = window
    windows = torch.stack([x[:, :, y : y + h, x0 : x0 + w] for y, x0 in origins], dim=1)
    return windows.reshape(B * len(origins), C, h, w), WindowLayout(B, (H, W), window, origins)


def stitch_windows(window_logits: torch.Tensor, layout: WindowLayout) -> torch.Tensor:
    """Place per-window outputs back and average where windows overlap.

    Outputs may be at a coarser resolution than the windows (e.g. one logit per 16x16 patch) as long as
    every window origin lands on a whole output pixel.
    """
    # window_logits: [B * nw, K, h', w'] -> [B, K, H * h'/h, W * w'/w]
    nw, (h, w), (H, W) = layout.num_windows, layout.window, layout.size
    if window_logits.dim() != 4 or window_logits.shape[0] != layout.batch * nw:
        raise ValueError(
            f"stitch_windows expects [B * nw, K, h, w] = [{layout.batch * nw}, K, h, w] for this layout, "
            f"got {tuple(window_logits.shape)}"
        )
    K, oh, ow = window_logits.shape[1:]
    if (H * oh) % h or (W * ow) % w or any((y * oh) % h or (x0 * ow) % w for y, x0 in layout.origins):
        raise ValueError(
            f"window outputs of size {oh}x{ow} do not tile an input of {H}x{W} cut into {h}x{w} windows at "
            f"origins {list(layout.origins)}: every origin must map to a whole output pixel"
        )
    per_image = window_logits.reshape(layout.batch, nw, K, oh, ow)
    out = window_logits.new_zeros(layout.batch, K, H * oh // h, W * ow // w)
    count = window_logits.new_zeros(1, 1, H * oh // h, W * ow // w)
    for i, (y, x0) in enumerate(layout.origins):
        y, x0 = y * oh // h, x0 * ow // w
        out[:, :, y : y + oh, x0 : x0 + ow] += per_image[:, i]
        count[:, :, y : y + oh, x0 : x0 + ow] += 1
    return out / count


def clip_windows(frames: torch.Tensor, window, stride=None) -> tuple[torch.Tensor, WindowLayout]:
    """Cut every frame of a clip into the same windows; each window becomes its own clip (stride None: the
    window, no overlap).

    frames: [B, T, 3, H, W] -> [B * nw, T, 3, h, w] (batch-major, like ``split_windows``).
    """
    B, T = frames.shape[:2]
    win, layout = split_windows(frames.flatten(0, 1), window, stride)  # [(B*T)*nw, 3, h, w]
    nw = layout.num_windows
    win = win.unflatten(0, (B, T, nw)).transpose(1, 2).flatten(0, 1)
    layout = WindowLayout(B, layout.size, layout.window, layout.origins)
    return win, layout


def label_windows(label: torch.Tensor, window, stride) -> torch.Tensor:
    """label: [B, H, W] -> [B * nw, h, w], the same windows as ``clip_windows``."""
    return split_windows(label[:, None], window, stride)[0][:, 0]
