"""Which link limits DF³ at t+1 (docs/results.md): the same forecaster with its warp branch's flow
replaced by a given one (the world's exact motion, the camera's motion only, a DIS optical flow of the last two
frames), f_T warped by the exact motion, by the exact motion of the previous step (constant velocity), by the exact
motion of the two steps before extrapolated to second order (constant acceleration), by the exact motion of the step
before carried to where it lands (constant velocity splatted forward onto frame T+1's pixels, nearer content
winning) and by DIS;
and the mean end-point error (in patches) of each flow against the exact motion, on all cells and on the cells of
moving objects (where the exact motion differs from the camera's by more than a quarter patch); and f_T warped by
``dis_fine`` of frames T -> T+1, the motion observed into the forecast frame (it reads the target frame: what a
forecast flow as good as DIS's could give at most).

    python experiments/levers/which_flow.py outputs/demo/checkpoints/forecaster.ckpt
"""

import sys

import numpy as np
import torch
import torch.nn.functional as F
from common import confusions, load, report, val_short

from df3.data import synthetic
from df3.eval.ceiling import cell_flows, snippet_index
from df3.fusion.pixel_flow import dis_cell_flow  # model.pixel_flow's prior, untrained here
from df3.fusion.warp import warp

torch.set_num_threads(2)
module, cfg = load(sys.argv[1])
world = synthetic.SyntheticCityConfig.from_dict(cfg["data"]["synthetic"])
snippets = snippet_index(world)
patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
grid = (cfg["data"]["image_size"][0] // patch, cfg["data"]["image_size"][1] // patch)

# the warp branch's own flow, recorded, or replaced by the known flow it is handed
branch, own_flow, recorded = module.forecaster.fusion.warp, module.forecaster.fusion.warp.flow, []


def replaced(q, motion=None, known_flow=None):
    recorded.append(own_flow(q, motion))
    return recorded[-1] if known_flow is None else known_flow


branch.flow = replaced


def land(flow: np.ndarray, nearness: np.ndarray) -> torch.Tensor:
    """Constant velocity sampled where it lands: the content at pixel x of frame T moved the last step by flow(x)
    [2, H, W] (pixels); it will be at x + flow(x) in frame T+1, moving the same, so flow(x) is written there (of two
    contents landing on one pixel, the larger ``nearness`` [H, W] wins; a pixel nothing lands on keeps frame T's own
    flow). -> cells [1, 2, h, w]."""
    H, W = flow.shape[1:]
    ys, xs = np.mgrid[0:H, 0:W]
    tx, ty = np.rint(xs + flow[0]).astype(int), np.rint(ys + flow[1]).astype(int)
    inside = (tx >= 0) & (tx < W) & (ty >= 0) & (ty < H)
    order = np.argsort(nearness[inside], kind="stable")  # the farthest first: a nearer content written later wins
    landed = flow.copy()
    landed[:, ty[inside][order], tx[inside][order]] = flow[:, inside][:, order]
    return F.avg_pool2d(torch.from_numpy(landed)[None], patch) / patch


def landed_flow(split: str, index: int, t_last: int, t_prev: int) -> torch.Tensor:
    """``land`` of the exact motion of frame T since T-1, the nearer content (by the world's depth) winning."""
    renderer = synthetic.renderer_of(world, split, index)
    geometry = renderer.frame(t_last)
    flow = synthetic.true_flow(synthetic.Camera.of(world), renderer.plan, geometry, t_last, t_prev)  # [2, H, W]
    return land(flow, -np.where(np.isfinite(geometry["depth"]), geometry["depth"], 1e9))


def dis_landed(previous: torch.Tensor, current: torch.Tensor) -> torch.Tensor:
    """DIS's motion of frames T-1 -> T (``model.pixel_flow=dis``'s estimator) carried to where it lands (``land``, the
    faster-moving content winning: no depth in pixels, and in a street nearer content moves faster).
    previous, current: [B, 3, h, w] normalised -> [B, hw, 2]."""
    from df3.fusion.pixel_flow import _gray
    from df3.utils.motion import dis_estimator

    dis, cells = dis_estimator("dis"), []
    for p, c in zip(_gray(previous, module.backbone.mean, module.backbone.std),
                    _gray(current, module.backbone.mean, module.backbone.std)):
        motion = -dis.calc(c, p, None).transpose(2, 0, 1)  # [2, h, w]: what brought each pixel's content there
        cells.append(land(motion, np.linalg.norm(motion, axis=0)))
    return torch.cat(cells).flatten(2).transpose(1, 2)


def tokens_of(flow):  # [B, hw, 2] -> the flow as df3.fusion.warp.warp's map [B, 2, h, w]
    return flow.transpose(1, 2).unflatten(2, grid)


def warped(last, flow):  # f_T [B, N, C] moved by a cell flow [B, hw, 2]
    moved = warp(last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2), tokens_of(flow))
    return torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)


conf = {k: [] for k in ("oracle", "copy_last", "warp_true", "warp_cv_true", "warp_ca_true", "warp_cv_dis", "df3",
                        "df3_true_flow", "df3_ego_flow", "df3_ca_true", "warp_cv_landed", "df3_cv_dis",
                        "warp_dis_landed", "df3_dis_landed", "warp_dis_fine", "df3_dis_fine", "warp_dis_observed")}
errors = {k: [] for k in ("df3", "none", "ego", "cv_true", "ca_true", "cv_landed", "cv_dis", "dis_landed",
                          "dis_fine", "dis_observed")}
moving_cells = []
for batch, context, layout, target in val_short(module, cfg):
    last = context[:, -1]
    flows = {"warp_ego": [], "warp_true": [], "cv_true": [], "ca_true": [], "cv_landed": []}
    for b in range(last.shape[0]):
        key = snippets[(batch["city"][b], batch["sequence"][b], int(batch["annotated_frame_id"][b]))]
        offset = int(batch["annotated_frame_id"][b]) - synthetic.ANNOTATED_INDEX
        t_last, t_prev, t_prev2 = (int(batch["context_frame_ids"][b, i]) - offset for i in (-1, -2, -3))
        cells = cell_flows(world, *key, int(batch["target_frame_ids"][b, -1]) - offset, t_last, patch)
        flows["warp_ego"].append(cells["warp_ego"])
        flows["warp_true"].append(cells["warp_true"])
        d1 = cell_flows(world, *key, t_last, t_prev, patch)["warp_true"]  # frame T's content, one step back
        d2 = cell_flows(world, *key, t_last, t_prev2, patch)["warp_true"]  # the same content, two steps back
        flows["cv_true"].append(d1)  # the step before, again
        flows["ca_true"].append(3 * d1 - d2)  # positions T-2, T-1, T of each point fitted by a parabola, one step on
        flows["cv_landed"].append(landed_flow(*key, t_last, t_prev))
    true, ego, cv_true, ca_true, cv_landed = (torch.cat(flows[k]).to(last).flatten(2).transpose(1, 2) for k in
                                              ("warp_true", "warp_ego", "cv_true", "ca_true", "cv_landed"))
    cv_dis = dis_cell_flow(batch["frames"][:, -2], batch["frames"][:, -1], patch, module.backbone.mean,
                           module.backbone.std)
    landed_dis = dis_landed(batch["frames"][:, -2], batch["frames"][:, -1]).to(last)
    dis_fine = dis_cell_flow(batch["frames"][:, -2], batch["frames"][:, -1], patch, module.backbone.mean,
                             module.backbone.std, "dis_fine")
    dis_observed = dis_cell_flow(batch["frames"][:, -1], batch["target_frames"][:, -1], patch, module.backbone.mean,
                                 module.backbone.std, "dis_fine")  # frames T -> T+1: the future, observed
    with torch.no_grad():
        recorded.clear()
        forecast = module.forecaster(context)
        moving = (true - ego).norm(dim=-1) > 0.25
        moving_cells.append(moving.flatten())
        for name, flow in (("df3", recorded[0]), ("none", torch.zeros_like(true)), ("ego", ego),
                           ("cv_true", cv_true), ("ca_true", ca_true), ("cv_landed", cv_landed), ("cv_dis", cv_dis),
                           ("dis_landed", landed_dis), ("dis_fine", dis_fine), ("dis_observed", dis_observed)):
            errors[name].append((flow - true).norm(dim=-1).flatten())
        tokens = {"oracle": target, "copy_last": last, "warp_true": warped(last, true),
                  "warp_cv_true": warped(last, cv_true), "warp_ca_true": warped(last, ca_true),
                  "warp_cv_landed": warped(last, cv_landed),
                  "warp_cv_dis": warped(last, cv_dis), "df3": forecast,
                  "df3_true_flow": module.forecaster(context, known_flow=true),
                  "df3_ego_flow": module.forecaster(context, known_flow=ego),
                  "df3_ca_true": module.forecaster(context, known_flow=ca_true),
                  "df3_cv_dis": module.forecaster(context, known_flow=cv_dis),
                  "warp_dis_landed": warped(last, landed_dis),
                  "df3_dis_landed": module.forecaster(context, known_flow=landed_dis),
                  "warp_dis_fine": warped(last, dis_fine),
                  "df3_dis_fine": module.forecaster(context, known_flow=dis_fine),
                  "warp_dis_observed": warped(last, dis_observed)}
    for k, t in tokens.items():
        conf[k].append(confusions(module.segmenter, t, layout, batch["label"], module.window))
moving = torch.cat(moving_cells)
print(f"flow end-point error against the exact motion (patches), all cells / the {int(moving.sum())} of "
      f"{moving.numel()} cells on moving objects:")
for name, e in errors.items():
    e = torch.cat(e)
    print(f"  {name}: {float(e.mean()):.3f} / {float(e[moving].mean()):.3f}")
report(conf)
