"""What a per-cell ego-flow field can hold, fitted by least squares on the train split (a diagnostic behind
docs/actions.md, *Results*; not part of the package).

    python experiments/diagnostics/field_fit.py <forecaster.ckpt> [--radius 2] [--tau 0.03]

Fits ``flow(cell) = displacement x field(cell)`` (displacement: the step's metres, data.vehicle) to (a) the world's
exact ego flow (``gt``), (b) the flow a local soft match of the *true* next frame to f_T measures (``teacher``: the
negated expected offset of df3.fusion.xcorr.local_soft_match in a (2 radius + 1)^2 window at temperature tau),
(c) the same weighted by the cosine with the match minus the mean cosine over the window (``teacher_w``); prints each field's mean length per metre, then on the val split at t+1
and t+3 f_T warped by the field times the forecast steps' displacement, read out by the stage-1 segmenter, against
copy-last, warp_ego and warp_true (mIoU, MO-mIoU, end-point error against the true cell flow).
"""
import argparse
import math

import torch
import torch.nn.functional as F
from common import load_val, locate
from torch.utils.data import DataLoader

from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.ceiling import cell_flows
from df3.eval.metrics import SegmentationMetrics
from df3.fusion.warp import warp
from df3.fusion.xcorr import local_soft_match


def teacher(target, last, grid, radius, tau):
    # target, last: [B, hw, C] -> flow [B, 2, h, w] (destination convention), confidence [B, h, w]: the fusion's own
    # local soft match (df3.fusion.xcorr), and the target's cosine with its match minus its mean over the window
    matched, offsets = local_soft_match(target.unflatten(1, grid), last.unflatten(1, grid), [radius],
                                        torch.tensor([math.log(tau)]))
    n_target = F.normalize(target, dim=-1)
    peak = (n_target * F.normalize(matched[0].flatten(1, 2), dim=-1)).sum(-1)
    n_last = F.normalize(last, dim=-1).transpose(1, 2).unflatten(2, grid)  # [B, C, h, w]
    mean = F.avg_pool2d(F.pad(n_last, (radius,) * 4, mode="replicate"), 2 * radius + 1, stride=1)
    confidence = peak - (n_target * mean.flatten(2).transpose(1, 2)).sum(-1)
    return -offsets[0].permute(0, 3, 1, 2), confidence.unflatten(1, grid)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--radius", type=int, default=2)
    parser.add_argument("--tau", type=float, default=0.03)
    args = parser.parse_args()
    module, world, snippets, _, grid = load_val(args.checkpoint, "short")
    cfg = module.run_config["data"]
    patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens

    def items(split, horizon):
        ds = CityscapesSequences(cfg["root"], split, "eval", horizon=horizon, image_size=cfg["image_size"],
                                 num_context=cfg["num_context"], eval_stride=cfg["eval_stride"], augment=False,
                                 actions=True)
        with torch.no_grad():
            for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
                context, layout = module.encode_clip(batch, "frames")
                targets = module.encode_clip(batch, "target_frames")[0]
                flows = {"warp_ego": [], "warp_true": []}
                for b in range(context.shape[0]):
                    index, t0, t1 = locate(batch, snippets, b)
                    for name, f in cell_flows(world, *index, t1, t0, patch).items():
                        flows[name].append(f)
                steps = targets.shape[1]
                displacement = batch["actions"][:, -steps:, 0].sum(1)  # metres over the forecast steps
                yield batch, layout, context, targets, {k: torch.cat(v) for k, v in flows.items()}, displacement

    h, w = grid
    num = {k: torch.zeros(2, h, w) for k in ("gt", "teacher", "teacher_w")}
    den = {k: torch.zeros(1, h, w) for k in num}
    for _, _, context, targets, flows, displacement in items("train", "short"):
        a = displacement[:, None, None, None]
        measured, confidence = teacher(targets[:, 0, P:], context[:, -1, P:], grid, args.radius, args.tau)
        weight = confidence.clamp(min=0)[:, None]
        for k, flow, wt in (("gt", flows["warp_ego"], torch.ones_like(weight)), ("teacher", measured,
                            torch.ones_like(weight)), ("teacher_w", measured, weight)):
            num[k] += (wt * a * flow).sum(0)
            den[k] += (wt * a * a).sum(0)
    fields = {k: num[k] / den[k].clamp(min=1e-8) for k in num}
    print("field length per metre (cells):", {k: round(v.norm(dim=0).mean().item(), 3) for k, v in fields.items()})
    for horizon in ("short", "mid"):
        rows = ["copy_last", "warp_ego", "warp_true"] + [f"field_{k}" for k in fields]
        metrics, epe = {r: SegmentationMetrics() for r in rows}, {r: [] for r in rows}
        for batch, layout, context, _, flows, displacement in items("val", horizon):
            last = context[:, -1]
            flows = {"copy_last": torch.zeros_like(flows["warp_ego"]), **flows}
            flows.update({f"field_{k}": displacement[:, None, None, None] * f[None] for k, f in fields.items()})
            last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)
            for r in rows:
                epe[r].append((flows[r] - flows["warp_true"]).norm(dim=1).mean().item())
                tokens = torch.cat([last[:, :P], warp(last_map, flows[r]).flatten(2).transpose(1, 2)], 1)
                logits = module.segmenter.semantic_logits(tokens, module.window)
                metrics[r].update(stitch_windows(logits, layout).argmax(1), batch["label"])
        for r in rows:
            m = metrics[r].compute()
            print(f"{horizon} {r:16s} mIoU {float(m['miou']):5.1f}  MO-mIoU {float(m['mo_miou']):5.1f}  "
                  f"end-point error {sum(epe[r]) / len(epe[r]):.3f}")


if __name__ == "__main__":
    main()
