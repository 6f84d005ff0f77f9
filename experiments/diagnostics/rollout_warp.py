"""t+3 of a checkpoint under each ``model.rollout_warp`` (a diagnostic behind docs/forecaster.md, *The rollout's
warp*; not part of the package).

    python experiments/diagnostics/rollout_warp.py <forecaster.ckpt> [more.ckpt ...]

For each checkpoint, on its synthetic world's val split at the mid horizon, read out by its stage-1 segmenter
(mIoU / MO-mIoU): ``chain`` (the paper's rollout), ``anchor`` (the observed frame warped by the composed flow) and
``anchor_added`` (the same with the step flows summed cell by cell instead of composed).
"""
import argparse

import torch
from common import load_val
from torch.utils.data import DataLoader

from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.metrics import SegmentationMetrics
from df3.fusion.warp import WarpAnchor


def added(self, step_flow, grid):  # WarpAnchor.compose without the composition: total = step + before
    return step_flow if self.flow is None else step_flow + self.flow


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    args = parser.parse_args()
    composed = WarpAnchor.compose
    for checkpoint in args.checkpoints:
        module, _, _, ds, _ = load_val(checkpoint, "mid")
        scores = {}
        for name, mode, compose in (("chain", "chain", composed), ("anchor", "anchor", composed),
                                    ("anchor_added", "anchor", added)):
            module.forecaster.rollout_warp, WarpAnchor.compose = mode, compose
            metrics = SegmentationMetrics()
            with torch.no_grad():
                for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
                    context, layout = module.encode_clip(batch, "frames")
                    forecast = module.rollout_batch(batch, context, layout.num_windows)[:, -1]
                    logits = module.segmenter.semantic_logits(forecast, module.window)
                    metrics.update(stitch_windows(logits, layout).argmax(1), batch["label"])
            m = metrics.compute()
            scores[name] = f"{float(m['miou']):.1f} / {float(m['mo_miou']):.1f}"
        WarpAnchor.compose = composed
        print(checkpoint, "t+3 mIoU / MO-mIoU:", scores)


if __name__ == "__main__":
    main()
