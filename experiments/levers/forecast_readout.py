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
from common import METRICS, confusions, load, report, val_short

from df3.data.windows import label_windows
from df3.eval.metrics import bootstrap_difference
from df3.lit.common import build_datamodule

torch.set_num_threads(2)
checkpoint, steps, lr = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
module, cfg = load(checkpoint)
data = {**cfg["data"], "augment": False, "train_mode": "forecasting", "num_targets": 1}
dm = build_datamodule({**cfg, "data": data}, module.backbone)
dm.prepare_data()
dm.setup("fit")

readout = copy.deepcopy(module.segmenter)
for name, p in readout.named_parameters():
    p.requires_grad_(not name.startswith("backbone."))
params = [p for p in readout.parameters() if p.requires_grad]
opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.05)
sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
readout.train()
readout.set_mask_annealing(1.0)  # stage 1 ended with its masks annealed away
step, t0 = 0, time.time()
while step < steps:
    for batch in dm.train_dataloader():
        if step >= steps:
            break
        with torch.no_grad():
            context, layout = module.encode_clip(batch, "frames")
            forecast = module.rollout_batch(batch, context, layout.num_windows)[:, -1]  # [B', N, C]
        keep = batch["has_label"]
        labels = label_windows(batch["label"], module.window, module.stride)
        loss = readout.loss(readout(forecast[keep]), labels[keep])["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        if step % 50 == 0:
            print(f"step {step}: loss {float(loss):.3f}, {time.time() - t0:.0f} s", flush=True)
readout.eval()

conf = {k: [] for k in ("oracle", "copy_last", "df3", "df3_tuned", "oracle_tuned", "copy_last_tuned")}
with torch.no_grad():
    for batch, context, layout, target in val_short(module, cfg):
        last, forecast = context[:, -1], module.rollout_batch(batch, context, 1)[:, -1]
        for name, (segmenter, tokens) in {
            "oracle": (module.segmenter, target), "copy_last": (module.segmenter, last),
            "df3": (module.segmenter, forecast), "df3_tuned": (readout, forecast),
            "oracle_tuned": (readout, target), "copy_last_tuned": (readout, last),
        }.items():
            conf[name].append(confusions(segmenter, tokens, layout, batch["label"], module.window))
per = report(conf)
print("df3_tuned - df3:", {m: tuple(round(bootstrap_difference(per, "df3_tuned", "df3", m)[x], 1)
                                    for x in ("value", "low", "high")) for m in METRICS})
