"""The pixel-flow prior's core (``model.pixel_flow``, df3.fusion.pixel_flow) in NumPy and OpenCV only, so that
the torch loops and the torch-free ONNX runner compute the same motion: OpenCV's DIS optical flow from frame T to
frame T-1, negated (the motion that brought each pixel's content there, in ``df3.fusion.warp.warp``'s convention),
averaged over each patch.

``DIS_ESTIMATORS``: the estimators ``model.pixel_flow`` names, as settings on top of OpenCV's MEDIUM preset.
``dis``: the preset. ``dis_fine``: down to the full-resolution pyramid level, 8-px patches every 2 px, 10
variational refinement iterations: slower, and it warps f_T closer to the future on moving objects (docs/results.md,
*Which link limits*; its cost per frame is in docs/deployment.md, *Latency*)."""

from __future__ import annotations

import numpy as np

DIS_ESTIMATORS: dict[str, dict[str, int]] = {
    "dis": {},
    "dis_fine": {"FinestScale": 0, "PatchSize": 8, "PatchStride": 2, "VariationalRefinementIterations": 10},
}


def dis_estimator(name: str):
    """OpenCV's DIS optical flow with the settings of ``DIS_ESTIMATORS[name]``."""
    import cv2

    if name not in DIS_ESTIMATORS:
        raise ValueError(f"pixel-flow estimator {name!r}; expected one of {list(DIS_ESTIMATORS)}")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    for setting, value in DIS_ESTIMATORS[name].items():
        getattr(dis, f"set{setting}")(value)
    return dis


def motion_cells(previous: np.ndarray, current: np.ndarray, patch: int, estimator: str = "dis") -> np.ndarray:
    """The constant-velocity motion of every patch cell, in patches, from two batches of 8-bit luminance images
    [B, h, w] (frames T-1 and T) -> [B, hw, 2] float32 = (dx, dy) per cell, row-major, by the DIS ``estimator``
    (``DIS_ESTIMATORS``). NumPy and OpenCV only: the ONNX runner (df3.deploy.onnx_runner) computes the exported
    step's prior with it, without torch."""
    if previous.shape != current.shape:
        raise ValueError(f"motion_cells: frames of shapes {previous.shape} and {current.shape}")
    B, h, w = current.shape
    if h % patch or w % patch:
        raise ValueError(f"motion_cells: frames of {h}x{w} are not a whole number of {patch}-pixel patches")
    dis = dis_estimator(estimator)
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
