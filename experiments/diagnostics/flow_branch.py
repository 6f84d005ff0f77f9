"""What a trained MACF's flow branch moves, on the synthetic world (a diagnostic behind docs/forecaster.md, *The
flow branch*; not part of the package).

    python experiments/diagnostics/flow_branch.py <forecaster.ckpt> [--match-radius R]

Rows at t+1 on the val split, each read out by the checkpoint's stage-1 segmenter (mIoU / MO-mIoU):
oracle, copy_last, df3, ``df3_flow`` (f_T warped by the forecaster's own predicted flow, no residual), warp_ego and
warp_true (f_T warped by the world's exact ego / full flow, as df3.eval.ceiling), and with ``--match-radius`` two flows
from latent matching: ``match_future`` (each cell of the true next frame matched to its most similar f_T token
within R cells: uses the future, the best a "copy one real token" forecast could do) and ``match_const_vel`` (f_T
matched into f_{T-1}, extrapolated one step). Then the end-point error of each flow against the true cell flow.
"""
import argparse
import json
import math

import torch
from common import load_val, locate
from torch.utils.data import DataLoader

from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.ceiling import cell_flows
from df3.eval.metrics import SegmentationMetrics
from df3.fusion.warp import warp
from df3.fusion.xcorr import local_soft_match


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--match-radius", type=int, default=0)
    args = parser.parse_args()
    module, world, snippets, ds, grid = load_val(args.checkpoint, "short")
    patch, P = module.backbone.patch_size, module.backbone.num_prefix_tokens
    captured = {}

    def keep_flow(branch, inputs, kwargs, out):  # the flow the warp branch applied: [B, hw, 2]
        q, motion = inputs[0], inputs[2] if len(inputs) > 2 else kwargs.get("motion")
        captured["flow"] = branch.flow(q, motion, kwargs.get("film"), kwargs.get("ego_flow"))

    module.forecaster.fusion.warp.register_forward_hook(keep_flow, with_kwargs=True)
    matches = ["match_future", "match_const_vel"] if args.match_radius else []
    rows = ["oracle", "copy_last", "df3", "df3_flow", "warp_ego", "warp_true", *matches]
    metrics = {m: SegmentationMetrics() for m in rows}
    errors = {m: [] for m in ["copy_last", "df3_flow", "warp_ego", *matches]}
    log_tau = torch.tensor([math.log(0.01)])  # a near-hard match
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
            context, layout = module.encode_clip(batch, "frames")  # [B, T, N, C]
            last_target = {**batch, "target_frames": batch["target_frames"][:, -1:],
                           "target_frame_ids": batch["target_frame_ids"][:, -1:]}
            target = module.encode_clip(last_target, "target_frames")[0][:, 0]
            last = context[:, -1]
            cells = {"warp_ego": [], "warp_true": []}
            for b in range(last.shape[0]):
                index, t0, t1 = locate(batch, snippets, b)
                for name, flow in cell_flows(world, *index, t1, t0, patch).items():
                    cells[name].append(flow)
            flows = {name: torch.cat(f).to(last) for name, f in cells.items()}  # [B, 2, h, w]
            tokens = {"oracle": target, "copy_last": last, "df3": module.rollout_batch(batch, context, 1)[:, -1]}
            flows["df3_flow"] = captured["flow"].transpose(1, 2).unflatten(2, grid)
            flows["copy_last"] = torch.zeros_like(flows["warp_true"])
            if args.match_radius:
                cells_of = [t[:, P:].unflatten(1, grid) for t in (target, last, context[:, -2])]  # [B, h, w, C]
                r = [args.match_radius]
                _, future = local_soft_match(cells_of[0], cells_of[1], r, log_tau)
                _, history = local_soft_match(cells_of[1], cells_of[2], r, log_tau)
                flows["match_future"] = -future[0].permute(0, 3, 1, 2)  # where each cell came from -> flow
                flows["match_const_vel"] = -history[0].permute(0, 3, 1, 2)
            last_map = last[:, P:].unflatten(1, grid).permute(0, 3, 1, 2)
            for name, flow in flows.items():
                if name != "copy_last":
                    tokens[name] = torch.cat([last[:, :P], warp(last_map, flow).flatten(2).transpose(1, 2)], 1)
                if name in errors:
                    errors[name].append((flow - flows["warp_true"]).norm(dim=1).flatten())
            for name in rows:
                logits = module.segmenter.semantic_logits(tokens[name], module.window)
                metrics[name].update(stitch_windows(logits, layout).argmax(1), batch["label"])
    scores = {m: [round(float(v), 1) for v in (metrics[m].compute()["miou"], metrics[m].compute()["mo_miou"])]
              for m in rows}
    epe = {m: round(float(torch.cat(e).mean()), 3) for m, e in errors.items()}
    size = {m: round(float(torch.cat(e).median()), 3) for m, e in errors.items()}
    for name, part in (("mIoU / MO-mIoU", scores), ("mean end-point error vs the true cell flow", epe),
                       ("median end-point error", size)):
        print(f"{name}: {json.dumps(part)}")


if __name__ == "__main__":
    main()
