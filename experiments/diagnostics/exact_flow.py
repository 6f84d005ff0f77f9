"""What a trained DF³ would read out if its warp flow were the world's exact one, per moving class (a diagnostic
behind docs/actions.md, *Where t+3 MO-mIoU is decided*; not part of the package).

    python experiments/diagnostics/exact_flow.py <forecaster.ckpt>

At t+1 (short) and t+3 (mid), on the val split as logged, each read out by the checkpoint's stage-1 segmenter:
oracle, copy_last, warp_ego and warp_true (f_T warped once by the world's exact ego-only / full motion from T to
the target), ``df3`` (the checkpoint's rollout), and ``df3+exact_ego`` / ``df3+exact_true``: the same rollout with
the flow its warp branch computes at each step replaced by the world's exact flow of that step (everything else,
the residual, xcorr branch, gate and, with model.rollout_warp=anchor, the composition from the observed frame, as
trained). Printed: mIoU / MO-mIoU and the IoU of every moving class.
"""
import argparse

import torch
from common import load_val, locate
from torch.utils.data import DataLoader

from df3.data.cityscapes import CLASS_NAMES, MOVING_CLASS_IDS
from df3.data.datamodule import collate
from df3.data.windows import clip_windows, stitch_windows
from df3.eval.ceiling import cell_flows
from df3.eval.metrics import sample_confusions, scores_from_confusion
from df3.fusion.warp import warp

FLOWS = ("warp_ego", "warp_true")


def replace_flow(branch) -> dict:
    """Shadow the warp branch's ``flow`` method: while the returned state's "flows" holds the per-step flows
    [K][B, 2, h, w], step k of a rollout applies the k-th instead of its own; None: its own."""
    computed, exact = branch.flow, {"flows": None, "step": 0}

    def flow(q_patch, *args, **kwargs):  # -> [B, hw, 2]
        own = computed(q_patch, *args, **kwargs)
        if exact["flows"] is None:
            return own
        exact["step"] += 1
        return exact["flows"][exact["step"] - 1].flatten(2).transpose(1, 2).to(own)

    branch.flow = flow
    return exact


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    args = parser.parse_args()
    for horizon in ("short", "mid"):
        module, world, snippets, ds, grid = load_val(args.checkpoint, horizon)
        exact = replace_flow(module.forecaster.fusion.warp)
        P = module.backbone.num_prefix_tokens
        rows: dict[str, list[torch.Tensor]] = {}
        with torch.no_grad():
            for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
                context = module.encode_clip(batch, "frames")[0]  # [B, T, N, C]
                target = module.encode_clip(batch, "target_frames")[0][:, -1]  # [B, N, C]
                last = context[:, -1]
                steps = {n: [] for n in FLOWS}  # per sample: [K] flows of each rollout step
                totals = {n: [] for n in FLOWS}  # per sample: the flow from T to the last target
                for b in range(last.shape[0]):
                    index, t0, _ = locate(batch, snippets, b)
                    offset = int(batch["context_frame_ids"][b, -1]) - t0
                    ts = [t0] + [int(t) - offset for t in batch["target_frame_ids"][b]]
                    per_step = [cell_flows(world, *index, ts[k + 1], ts[k], module.backbone.patch_size)
                                for k in range(len(ts) - 1)]
                    total = cell_flows(world, *index, ts[-1], ts[0], module.backbone.patch_size)
                    for n in FLOWS:
                        steps[n].append([f[n] for f in per_step])
                        totals[n].append(total[n])
                tokens = {"oracle": target, "copy_last": last}
                last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)
                for n in FLOWS:
                    moved = warp(last_map, torch.cat(totals[n]).to(last))
                    tokens[n] = torch.cat([last[:, :P], moved.flatten(2).transpose(1, 2)], 1)
                tokens["df3"] = module.rollout_batch(batch, context, 1)[:, -1]
                for n in FLOWS:
                    exact.update(flows=[torch.cat(s) for s in zip(*steps[n], strict=True)], step=0)
                    tokens["df3+exact_" + n.split("_")[1]] = module.rollout_batch(batch, context, 1)[:, -1]
                    exact["flows"] = None
                layout = clip_windows(batch["frames"][:, :1], module.window, module.stride)[1]
                for name, t in tokens.items():
                    pred = stitch_windows(module.segmenter.semantic_logits(t, module.window), layout).argmax(1)
                    rows.setdefault(name, []).append(sample_confusions(pred, batch["label"]))
        print(f"== {horizon} ({len(ds)} val samples): mIoU / MO-mIoU, IoU of each moving class")
        for name, c in rows.items():
            m = scores_from_confusion(torch.cat(c).sum(0), CLASS_NAMES, MOVING_CLASS_IDS)
            per_class = " ".join(f"{CLASS_NAMES[i]} {float(m['per_class'][CLASS_NAMES[i]]):.1f}"
                                 for i in MOVING_CLASS_IDS)
            print(f"{name:16s} {float(m['miou']):5.1f} / {float(m['mo_miou']):5.1f}   {per_class}")


if __name__ == "__main__":
    main()
