"""The warp ceilings' true motion: warping a frame's labels by it gives the next frame's labels."""

import numpy as np
import torch

from df3.data import synthetic as S
from df3.data.cityscapes import LABEL_ID_TO_TRAIN_ID, MOVING_CLASS_IDS
from df3.eval.ceiling import cell_flows
from df3.fusion.warp import warp

WORLD = {"num_sequences": {"train": 3, "val": 0}}


def _warp_labels(label: np.ndarray, flow: np.ndarray) -> np.ndarray:
    # backward warp of a label map [H, W] by a pixel flow [2, H, W] (one-hot, bilinear, argmax)
    onehot = torch.nn.functional.one_hot(torch.from_numpy(label).long().clamp(max=19), 20).permute(2, 0, 1)
    return warp(onehot[None].float(), torch.from_numpy(flow)[None])[0].argmax(0).numpy()


def test_true_flow_moves_frame_labels_onto_a_later_frame():
    cfg = S.SyntheticCityConfig.from_dict(WORLD)
    cam = S.Camera.of(cfg)
    err = {"copy": [], "ego": [], "true": []}  # pixels whose label changed between the two frames
    moving = {"copy": [], "true": []}  # pixels of the moving classes at the destination frame
    for index in range(3):
        r = S.renderer_of(cfg, "train", index)
        frames = [r.frame(t) for t in range(S.SNIPPET_LENGTH)]
        for t in range(7, 29, 3):  # context steps of stride 3
            src, dst = (LABEL_ID_TO_TRAIN_ID[frames[k]["label"]] for k in (t - 3, t))
            flows = {name: S.true_flow(cam, r.plan, frames[t], t, t - 3, ego_only=name == "ego")
                     for name in ("ego", "true")}
            moved = {"copy": src, **{k: _warp_labels(src, f) for k, f in flows.items()}}
            changed, mo = (src != dst) & (dst != 255), np.isin(dst, list(MOVING_CLASS_IDS))  # 255: the hood
            for k, v in moved.items():
                err[k].append((v != dst)[changed].mean() if changed.any() else 0.0)
                if k in moving and mo.any():
                    moving[k].append((v == dst)[mo].mean())
    err = {k: float(np.mean(v)) for k, v in err.items()}
    assert err["true"] < err["ego"] < err["copy"] == 1.0, err
    # what is left: background uncovered behind passing facades and objects, label boundaries at pixel resolution
    assert err["true"] < 0.45, err
    assert np.mean(moving["true"]) > 0.85 > np.mean(moving["copy"]) + 0.05, moving


def test_exact_warp_errors_lie_where_the_content_was_not_visible():
    """seen_before: the true flow's backward warp of the labels is right on the pixels whose content was visible
    in the source frame; what it gets wrong is (nearly all) uncovered background or content entering the view."""
    cfg = S.SyntheticCityConfig.from_dict(WORLD)
    cam = S.Camera.of(cfg)
    wrong_seen, wrong_unseen, seen_share = [], [], []
    for index in range(3):
        r = S.renderer_of(cfg, "train", index)
        for t in (10, 19, 28):
            a, b = r.frame(t - 3), r.frame(t)
            flow = S.true_flow(cam, r.plan, b, t, t - 3)
            seen = S.seen_before(b, a, flow, cam.hood_row)
            src, dst = LABEL_ID_TO_TRAIN_ID[a["label"]], LABEL_ID_TO_TRAIN_ID[b["label"]]
            wrong = (_warp_labels(src, flow) != dst) & (dst != 255)
            wrong_seen.append(wrong[seen].mean())
            wrong_unseen.append(wrong[~seen & (dst != 255)].mean())
            seen_share.append(seen[dst != 255].mean())
    assert np.mean(wrong_seen) < 0.03 < 0.5 < np.mean(wrong_unseen), (wrong_seen, wrong_unseen)
    assert 0.6 < np.mean(seen_share) < 1.0, seen_share


def test_cell_flows_average_the_pixel_flow_in_cells():
    cfg = S.SyntheticCityConfig.from_dict(WORLD)
    flows = cell_flows(cfg, "train", 0, 19, 16, patch=8)
    assert set(flows) == {"warp_ego", "warp_true"}
    assert all(f.shape == (1, 2, 16, 16) for f in flows.values())
    ego = flows["warp_ego"][0]
    # the camera drives forward: the lower left of the image moves left and down, the lower right right and down
    assert ego[0, 12, :4].mean() < 0 < ego[0, 12, -4:].mean() and ego[1, 12:14].mean() > 0


def test_label_ceilings_compare_the_same_cells_and_grow_with_the_horizon():
    from df3.eval.ceiling import label_ceilings

    cfg = S.SyntheticCityConfig.from_dict({"num_sequences": {"train": 0, "val": 2}})
    short, mid = (label_ceilings(cfg, "val", snippets=2, steps=k) for k in (1, 3))
    assert (short["from_t"], mid["from_t"]) == (16, 10)
    for r in (short, mid):
        assert set(r["l1"]) == {"copy_last", "warp_cells", "warp_pixels_then_pool"}
        assert all(0 < v < 2 for v in r["l1"].values())
    assert mid["l1"]["copy_last"] > short["l1"]["copy_last"]  # further ahead, more has changed
    for scope in ("all", "seen"):  # mIoU of the same rows: the cells' own shares bound every cell row
        rows = short["scores"][scope]
        assert all(rows["oracle_cells"]["miou"] >= rows[k]["miou"] for k in ("copy_last", "warp_cells"))
    # the exact warp recovers nearly all of what was visible, far less of the whole frame
    assert short["scores"]["seen"]["warp_pixels"]["miou"] > 85 > short["scores"]["all"]["warp_pixels"]["miou"]
    assert 0.6 < short["visible_share"] < 1.0
    errors = short["pixel_errors"]  # the exact warp fixes pixels copy-last gets wrong; what is left was hidden
    assert errors["warp_pixels"] < errors["copy_last"] and errors["warp_pixels_at_unseen"] > 0.8
