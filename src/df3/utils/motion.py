"""The pixel-flow prior's core (``model.pixel_flow=dis``, df3.fusion.pixel_flow) in NumPy and OpenCV only, so that
the torch loops and the torch-free ONNX runner compute the same motion: OpenCV's DIS optical flow from frame T to
frame T-1, negated (the motion that brought each pixel's content there, in ``df3.fusion.warp.warp``'s convention),
averaged over each patch."""

from __future__ import annotations

import numpy as np


def motion_cells(previous: np.ndarray, current: np.ndarray, patch: int) -> np.ndarray:
    """The constant-velocity motion of every patch cell, in patches, from two batches of 8-bit luminance images
    [B, h, w] (frames T-1 and T) -> [B, hw, 2] float32 = (dx, dy) per cell, row-major. NumPy and OpenCV only: the
    ONNX runner (df3.deploy.onnx_runner) computes the exported step's prior with it, without torch."""
    import cv2

    if previous.shape != current.shape:
        raise ValueError(f"motion_cells: frames of shapes {previous.shape} and {current.shape}")
    B, h, w = current.shape
    if h % patch or w % patch:
        raise ValueError(f"motion_cells: frames of {h}x{w} are not a whole number of {patch}-pixel patches")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    backward = np.stack([dis.calc(c, p, None) for p, c in zip(previous, current)])  # [B, h, w, 2]: T(p) ~ T-1(p + b)
    cells = -backward.reshape(B, h // patch, patch, w // patch, patch, 2).mean((2, 4)) / patch  # [B, h/p, w/p, 2]
    return np.ascontiguousarray(cells.reshape(B, -1, 2), dtype=np.float32)


def gray_windows(frame: np.ndarray, window, origins) -> np.ndarray:
    """The 8-bit luminance of every window of an RGB uint8 frame [H, W, 3] -> [nw, h, w] (``window`` = (h, w),
    ``origins`` the windows' (y, x)): what ``motion_cells`` reads, the way the ONNX runner and the speed table
    cut a frame."""
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY)
    h, w = window
    return np.stack([gray[y : y + h, x : x + w] for y, x in origins])
