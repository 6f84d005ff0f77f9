"""The warp ceilings' true motion: warping a frame's labels by it gives the next frame's labels."""

import numpy as np
import torch

from df3.ceiling import true_flow
from df3.data import synthetic as S
from df3.data.cityscapes import LABEL_ID_TO_TRAIN_ID, MOVING_CLASS_IDS
from df3.fusion.warp import warp

WORLD = {"image_size": [128, 256], "num_sequences": {"train": 3, "val": 0}, "num_objects": [4, 6]}


def _warp_labels(label: np.ndarray, flow: np.ndarray) -> np.ndarray:
    # nearest-neighbour backward warp of a label map [H, W] by a pixel flow [H, W] (dx only)
    onehot = torch.nn.functional.one_hot(torch.from_numpy(label).long().clamp(max=19), 20).permute(2, 0, 1)
    f = torch.from_numpy(flow)[None]
    moved = warp(onehot[None].float(), torch.cat([f, torch.zeros_like(f)])[None])
    return moved[0].argmax(0).numpy()


def test_true_flow_moves_frame_labels_onto_the_next_frame():
    cfg = S.SyntheticCityConfig.from_dict(WORLD)
    acc = {"copy": [], "ego": [], "true": []}  # all pixels
    moving_acc = {"copy": [], "true": []}  # pixels of the moving classes at the destination frame
    for index in range(3):
        plan = S.plan_of(cfg, "train", index)
        labels = [LABEL_ID_TO_TRAIN_ID[lab] for _, lab in S.render_snippet(cfg, "train", index)]
        for t in range(6, 26, 4):
            src, dst = labels[t - 1], labels[t]
            moved = {"copy": src, "ego": _warp_labels(src, true_flow(plan, dst, t, t - 1, ego_only=True)),
                     "true": _warp_labels(src, true_flow(plan, dst, t, t - 1))}
            moving = np.isin(dst, list(MOVING_CLASS_IDS))
            for k, v in moved.items():
                acc[k].append((v == dst).mean())
                if k in moving_acc:
                    moving_acc[k].append((v == dst)[moving].mean())
    err = {k: 1 - np.mean(v) for k, v in acc.items()}
    assert err["true"] < err["ego"] < err["copy"], err
    # what the objects' flow leaves wrong is content that enters the view or is uncovered
    assert np.mean(moving_acc["true"]) > 0.85 and np.mean(moving_acc["copy"]) < 0.7, moving_acc
