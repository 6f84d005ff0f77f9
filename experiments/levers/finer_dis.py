"""Measure first: the demo's stage 2 trained with a full-resolution DIS prior (docs/results.md, *Which link limits*:
f_T warped by it closes 30 / 37 % of the t+1 gap against DIS MEDIUM's 28 / 32 %). The one change to the demo's
recipe is the estimator behind model.pixel_flow=dis: finest scale 0, 8-px patches every 2 px, 10 variational
refinement iterations, on top of OpenCV's MEDIUM preset. Prints the rows stage 2 validates (t+1, t+3).

    python experiments/levers/finer_dis.py [output dir, default outputs/levers/finer_dis]
"""

import sys

import numpy as np
from hydra import compose, initialize_config_dir

import df3.fusion.pixel_flow as pixel_flow
from df3.cli.runner import train
from df3.config import ASSETS_DIR, CONF_DIR
from df3.eval.results import rows_table


def finest_motion_cells(previous: np.ndarray, current: np.ndarray, patch: int) -> np.ndarray:
    """df3.utils.motion.motion_cells with the finer DIS (the same sign and pooling)."""
    import cv2

    B, h, w = current.shape
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(0), dis.setPatchSize(8), dis.setPatchStride(2), dis.setVariationalRefinementIterations(10)
    backward = np.stack([dis.calc(c, p, None) for p, c in zip(previous, current)])  # [B, h, w, 2]
    cells = -backward.reshape(B, h // patch, patch, w // patch, patch, 2).mean((2, 4)) / patch
    return np.ascontiguousarray(cells.reshape(B, -1, 2), dtype=np.float32)


pixel_flow.motion_cells = finest_motion_cells  # what dis_cell_flow, hence the training loop, calls
out = sys.argv[1] if len(sys.argv) > 1 else "outputs/levers/finer_dis"
with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
    cfg = compose("train", overrides=["experiment=demo", "stage=forecasting", "stage.feature_cache=true",
                                      "stage.context_cache=true", "data.augment=false",
                                      f"stage.segmenter_ckpt={ASSETS_DIR / 'tiny_segmenter_synthetic.ckpt'}",
                                      f"paths.output_dir={out}"])
print(rows_table(train(cfg)["rows"]))
