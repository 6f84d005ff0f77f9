"""What the lever scripts share: a forecasting checkpoint's t+1 val batches, encoded, and the rows they print."""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import torch
from torch.utils.data import DataLoader

from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.metrics import _metric, bootstrap_gap_closed, sample_confusions
from df3.lit.build import load_forecasting

METRICS = ("miou", "mo_miou")


def load(checkpoint: str):
    """The ForecastingModule of ``checkpoint`` (eval mode) and its run config, scoring t+1."""
    module, cfg = load_forecasting(checkpoint, horizon="short")
    return module.eval(), cfg


def val_short(module, cfg: Mapping, split: str = "val") -> Iterator[tuple[dict, torch.Tensor, object, torch.Tensor]]:
    """Per batch of the t+1 protocol on ``split``: (batch, context [B, T, N, C], window layout, target [B, N, C])."""
    d = cfg["data"]
    ds = CityscapesSequences(d["root"], split, "eval", horizon="short", image_size=d["image_size"],
                             num_context=d["num_context"], eval_stride=d["eval_stride"], augment=False)
    with torch.no_grad():
        for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
            context, layout = module.encode_clip(batch, "frames")
            last = {**batch, "target_frames": batch["target_frames"][:, -1:],
                    "target_frame_ids": batch["target_frame_ids"][:, -1:]}
            yield batch, context, layout, module.encode_clip(last, "target_frames")[0][:, 0]


def confusions(segmenter, tokens: torch.Tensor, layout, label: torch.Tensor, window) -> torch.Tensor:
    """Per-sample confusion matrices [B, K, K] of ``segmenter``'s read-out of ``tokens`` [B, N, C]."""
    pred = stitch_windows(segmenter.semantic_logits(tokens, window), layout).argmax(1)
    return sample_confusions(pred, label)


def report(per_sample: Mapping[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Print each row's mIoU / MO-mIoU and, for every row but oracle and copy_last, the gap it closes with its
    bootstrap interval; ``per_sample[name]``: a list of [B, K, K] per batch. Returns them concatenated."""
    per = {k: torch.cat(v) for k, v in per_sample.items()}
    for name, c in per.items():
        scores = {m: round(float(_metric(per, name, torch.ones(1, c.shape[0], dtype=torch.float64), m)), 1)
                  for m in METRICS}
        gap = "" if name in ("oracle", "copy_last") else {
            m: tuple(round(bootstrap_gap_closed(per, name, m)[x]) for x in ("value", "low", "high")) for m in METRICS}
        print(name, scores, gap, flush=True)
    return per
