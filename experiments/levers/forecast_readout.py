"""Lever "a read-out trained on forecast-like features" (docs/results.md): a copy of the stage-1 task
queries fine-tuned on the forecaster's own t+1 forecasts of training clips against the forecast frame's label (the
world labels every frame), the forecaster and backbone frozen. Prints the paper's rows (stage 1 read-out, trained on
true features only) and the tuned read-out's, with the paired bootstrap interval of the difference.

    python experiments/levers/forecast_readout.py outputs/demo/checkpoints/forecaster.ckpt STEPS LR
"""

import copy
import sys
import time

import torch
from torch.utils.data import DataLoader

from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.data.windows import label_windows, stitch_windows
from df3.eval.metrics import _metric, bootstrap_difference, bootstrap_gap_closed, sample_confusions
from df3.lit.build import load_forecasting
from df3.lit.common import build_datamodule

torch.set_num_threads(2)
ck, steps, lr = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
mix = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0  # share of true-target features mixed in
module, cfg = load_forecasting(ck, horizon="short")
module.eval()
d = cfg["data"]
cfg["data"]["augment"] = False
dm = build_datamodule({**cfg, "data": {**cfg["data"], "train_mode": "forecasting", "num_targets": 1}}, module.backbone)
dm.prepare_data()
dm.setup("fit")
readout = copy.deepcopy(module.segmenter)
for n, p in readout.named_parameters():
    p.requires_grad_(not n.startswith("backbone."))
readout.train()
params = [p for p in readout.parameters() if p.requires_grad]
opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.05)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
readout.set_mask_annealing(1.0)
step, t0 = 0, time.time()
g = torch.Generator().manual_seed(0)
while step < steps:
    for batch in dm.train_dataloader():
        if step >= steps:
            break
        with torch.no_grad():
            context, layout = module.encode_clip(batch, "frames")
            fc = module.rollout_batch(batch, context, layout.num_windows)[:, -1]
            if mix:
                tgt = module.encode_clip(batch, "target_frames")[0][:, 0]
                use = torch.rand(fc.shape[0], generator=g) < mix
                fc = torch.where(use[:, None, None], tgt, fc)
        keep = batch["has_label"]
        labels = label_windows(batch["label"], module.window, module.stride)
        losses = readout.loss(readout(fc[keep]), labels[keep])
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        sched.step()
        step += 1
        if step % 50 == 0:
            print(step, float(losses["loss"]), round(time.time() - t0), flush=True)
readout.eval()
ds = CityscapesSequences(
    d["root"],
    "val",
    "eval",
    horizon="short",
    image_size=d["image_size"],
    num_context=d["num_context"],
    eval_stride=d["eval_stride"],
    augment=False,
)
conf = {k: [] for k in ("oracle", "copy_last", "df3", "df3_tuned", "oracle_tuned", "copy_last_tuned")}
with torch.no_grad():
    for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
        context, layout = module.encode_clip(batch, "frames")
        tb = {
            **batch,
            "target_frames": batch["target_frames"][:, -1:],
            "target_frame_ids": batch["target_frame_ids"][:, -1:],
        }
        target = module.encode_clip(tb, "target_frames")[0][:, 0]
        fc = module.rollout_batch(batch, context, 1)[:, -1]
        for k, (seg, t) in {
            "oracle": (module.segmenter, target),
            "copy_last": (module.segmenter, context[:, -1]),
            "df3": (module.segmenter, fc),
            "df3_tuned": (readout, fc),
            "oracle_tuned": (readout, target),
            "copy_last_tuned": (readout, context[:, -1]),
        }.items():
            pred = stitch_windows(seg.semantic_logits(t, module.window), layout).argmax(1)
            conf[k].append(sample_confusions(pred, batch["label"]))
per = {k: torch.cat(v) for k, v in conf.items()}
for k in conf:
    m = {
        met: round(float(_metric(per, k, torch.ones(1, per[k].shape[0], dtype=torch.float64), met)), 1)
        for met in ("miou", "mo_miou")
    }
    g = (
        {
            met: tuple(round(bootstrap_gap_closed(per, k, met)[x]) for x in ("value", "low", "high"))
            for met in ("miou", "mo_miou")
        }
        if k.startswith("df3")
        else ""
    )
    print(k, m, g, flush=True)
print(
    "tuned - df3",
    {
        met: tuple(round(bootstrap_difference(per, "df3_tuned", "df3", met)[x], 1) for x in ("value", "low", "high"))
        for met in ("miou", "mo_miou")
    },
)
