"""What a trained MACF does over an autoregressive rollout, on the synthetic world (a diagnostic behind
docs/forecaster.md, *The rollout*; not part of the package).

    python experiments/diagnostics/rollout.py <forecaster.ckpt>

At the mid horizon (t+3: three steps of the context stride), each read out by the checkpoint's stage-1 segmenter
(mIoU / MO-mIoU): oracle, copy_last, df3 (the rollout), ``df3_flow_sum`` (f_T warped once by the sum of the flows
the rollout's three steps applied, no residual), ``df3_flow_x3`` (f_T warped by three times the first step's flow:
constant velocity), warp_ego and warp_true (f_T warped by the world's exact motion from T to T+3). Then, for each
rollout step, the mean length of the flow the warp branch applied and of the world's true cell flow of that step,
and their end-point error.
"""
import argparse
import json

import torch
from common import load_val, locate
from torch.utils.data import DataLoader

from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.ceiling import cell_flows
from df3.eval.metrics import SegmentationMetrics
from df3.fusion.warp import warp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--limit", type=int, default=0, help="val snippets (0: all)")
    args = parser.parse_args()
    module, world, snippets, ds, grid = load_val(args.checkpoint, "mid")
    if args.limit:
        ds = torch.utils.data.Subset(ds, range(args.limit))
    patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
    applied = []

    def keep_flow(branch, inputs, kwargs, out):  # the flow the warp branch applied: [B, hw, 2]
        q, motion = inputs[0], inputs[2] if len(inputs) > 2 else kwargs.get("motion")
        applied.append(branch.flow(q, motion, kwargs.get("film"), kwargs.get("ego_flow")))

    module.forecaster.fusion.warp.register_forward_hook(keep_flow, with_kwargs=True)
    rows = ["oracle", "copy_last", "df3", "df3_flow_sum", "df3_flow_x3", "warp_ego", "warp_true"]
    metrics = {m: SegmentationMetrics() for m in rows}
    steps_seen = {"df3": [], "true": [], "epe": []}
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
            context, layout = module.encode_clip(batch, "frames")  # [B, T, N, C]
            target = module.encode_clip(batch, "target_frames")[0][:, -1]
            last = context[:, -1]
            applied.clear()
            forecast = module.rollout_batch(batch, context, 1)  # [B, K, N, C]
            K = forecast.shape[1]
            step_flows = [f.transpose(1, 2).unflatten(2, grid) for f in applied[-K:]]  # K x [B, 2, h, w]
            cells = {"warp_ego": [], "warp_true": []}
            per_step = [[] for _ in range(K)]
            stride = int(batch["target_frame_ids"][0, 0] - batch["context_frame_ids"][0, -1])
            for b in range(last.shape[0]):
                index, t0, t1 = locate(batch, snippets, b)
                for name, flow in cell_flows(world, *index, t1, t0, patch).items():
                    cells[name].append(flow)
                for k in range(K):
                    per_step[k].append(cell_flows(world, *index, t0 + (k + 1) * stride, t0 + k * stride,
                                                  patch)["warp_true"])
            flows = {name: torch.cat(f).to(last) for name, f in cells.items()}  # [B, 2, h, w]
            flows["df3_flow_sum"] = sum(step_flows)
            flows["df3_flow_x3"] = K * step_flows[0]
            for k in range(K):
                true_k = torch.cat(per_step[k]).to(last)
                steps_seen["df3"].append((k, step_flows[k].norm(dim=1).mean().item()))
                steps_seen["true"].append((k, true_k.norm(dim=1).mean().item()))
                steps_seen["epe"].append((k, (step_flows[k] - true_k).norm(dim=1).mean().item()))
            tokens = {"oracle": target, "copy_last": last, "df3": forecast[:, -1]}
            last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)
            for name, flow in flows.items():
                tokens[name] = torch.cat([last[:, :P], warp(last_map, flow).flatten(2).transpose(1, 2)], 1)
            for name in rows:
                logits = module.segmenter.semantic_logits(tokens[name], module.window)
                metrics[name].update(stitch_windows(logits, layout).argmax(1), batch["label"])
    scores = {m: [round(float(v), 1) for v in (metrics[m].compute()["miou"], metrics[m].compute()["mo_miou"])]
              for m in rows}
    print(f"t+{K} steps, mIoU / MO-mIoU: {json.dumps(scores)}")
    for name, seen in steps_seen.items():
        by_step = [round(sum(v for k, v in seen if k == s) / max(1, sum(1 for k, _ in seen if k == s)), 3)
                   for s in range(K)]
        print(f"per rollout step, mean {'end-point error' if name == 'epe' else name + ' flow length'} (cells): "
              f"{by_step}")


if __name__ == "__main__":
    main()
