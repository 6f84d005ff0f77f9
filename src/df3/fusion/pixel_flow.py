"""df3 extension (``model.pixel_flow=dis|dis_fine``): the warp branch's motion prior from the last two frames' pixels.

MACF's flow branch estimates Delta p from the queries (and, with ``flow_from_xcorr``, the latent match offsets) at
patch resolution. On the embedded default its flow is barely closer to the true motion on moving objects than no
flow at all, while the same forecaster warping by the exact motion closes the copy-last -> oracle gap as the exact
warp does (docs/results.md, "Which link limits"). Pixels resolve motion below a patch; tokens do not. So this prior
reads the motion where it is resolved: a dense optical flow of frames T-1 -> T (OpenCV's DIS, Kroeger et al. 2016:
a classical, training-free estimator, a few ms on a CPU at the embedded default's size; ``dis`` its preset,
``dis_fine`` a finer and slower setting, ``df3.utils.motion.DIS_ESTIMATORS``), pooled to the patch grid, held
constant for the next step, and handed to the warp branch as ``known_flow``, to which it adds its own learned
Delta p (zero at init: an untrained forecaster warps by the prior).

Convention: ``df3.fusion.warp.warp`` moves a map by a flow defined at the *output* position (output(p) =
input(p - flow(p))). DIS(frame T, frame T-1) gives the backward flow b at frame T's pixels (T(p) ~ T-1(p + b(p))),
so the motion that brought content to p is -b(p); constant velocity uses it for T -> T+1 at the same position.
"""

from __future__ import annotations

import numpy as np
import torch

from df3.utils.motion import DIS_ESTIMATORS, motion_cells

PIXEL_FLOWS = (None, *DIS_ESTIMATORS)  # model.pixel_flow


def _gray(images: torch.Tensor, mean, std) -> np.ndarray:
    import cv2  # lazy: the forecaster imports PIXEL_FLOWS without needing OpenCV

    # images: [B, 3, h, w] normalised with the backbone's mean/std -> [B, h, w] uint8 luminance (the frames' 8 bits)
    m = torch.as_tensor(mean, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    s = torch.as_tensor(std, dtype=images.dtype, device=images.device).view(1, 3, 1, 1)
    rgb = ((images * s + m).clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    return np.stack([cv2.cvtColor(np.ascontiguousarray(x), cv2.COLOR_RGB2GRAY) for x in rgb])


def dis_cell_flow(previous: torch.Tensor, current: torch.Tensor, patch: int, mean, std,
                  estimator: str = "dis") -> torch.Tensor:
    """``motion_cells`` of two batches of normalised frames, by the ``estimator`` ``model.pixel_flow`` names.

    previous, current: [B, 3, h, w] (frames T-1 and T, normalised) -> [B, hw, 2] = (dx, dy) per cell, row-major,
    the layout of ``known_flow``.
    """
    if previous.shape != current.shape:
        raise ValueError(f"dis_cell_flow: frames of shapes {tuple(previous.shape)} and {tuple(current.shape)}")
    cells = motion_cells(_gray(previous, mean, std), _gray(current, mean, std), patch, estimator)
    return torch.from_numpy(cells).to(current)


def clip_pixel_flow(windows: torch.Tensor, patch: int, mean, std, estimator: str = "dis") -> torch.Tensor:
    """``dis_cell_flow`` of a clip's last two frames. windows: [B, T, 3, h, w] -> [B, hw, 2]."""
    if windows.shape[1] < 2:
        raise ValueError(f"model.pixel_flow needs two context frames; the clip has {windows.shape[1]}")
    return dis_cell_flow(windows[:, -2], windows[:, -1], patch, mean, std, estimator)
