"""Lever "a forecast that commits to real tokens" (docs/results.md): DF³'s t+1 forecast with each patch
cell replaced by the f_T token within (2R+1)^2 cells most cosine-similar to it (hard, R = 1, 2, 3), or their
softmax blend at a temperature (soft). Rows t+1 on the checkpoint's val split, gap closed with its bootstrap interval.

    python experiments/levers/snap_to_tokens.py outputs/demo/checkpoints/forecaster.ckpt
"""

import sys

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from df3.data.cityscapes import CityscapesSequences
from df3.data.datamodule import collate
from df3.data.windows import stitch_windows
from df3.eval.metrics import _metric, bootstrap_gap_closed, sample_confusions
from df3.lit.build import load_forecasting

torch.set_num_threads(1)
ck = sys.argv[1]
module, cfg = load_forecasting(ck, horizon="short")
module.eval()
d = cfg["data"]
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
P = module.backbone.num_prefix_tokens
gh, gw = d["image_size"][0] // module.backbone.patch_size, d["image_size"][1] // module.backbone.patch_size


def snap(fc, last, R, temp=None):
    # fc, last: [B, N, C]; each patch cell of fc -> the token of last within (2R+1)^2 cells most cosine-similar
    B, N, C = fc.shape
    f = fc[:, P:].transpose(1, 2).unflatten(2, (gh, gw))
    l = last[:, P:].transpose(1, 2).unflatten(2, (gh, gw))
    k = 2 * R + 1
    nb = F.unfold(F.pad(l, (R, R, R, R), mode="replicate"), k).view(B, C, k * k, gh * gw)  # [B, C, K, hw]
    fq = f.flatten(2)  # [B, C, hw]
    sim = (F.normalize(nb, dim=1) * F.normalize(fq, dim=1)[:, :, None]).sum(1)  # [B, K, hw]
    if temp is None:
        idx = sim.argmax(1)  # [B, hw]
        out = torch.gather(nb, 2, idx[:, None, None].expand(B, C, 1, gh * gw))[:, :, 0]
    else:
        w = (sim / temp).softmax(1)
        out = (nb * w[:, None]).sum(2)
    return torch.cat([fc[:, :P], out.transpose(1, 2)], 1)


variants = {"oracle": None, "copy_last": None, "df3": None}
for R in (1, 2, 3):
    variants[f"snap{R}"] = (R, None)
variants["soft2_t0.02"] = (2, 0.02)
variants["soft2_t0.05"] = (2, 0.05)
conf = {k: [] for k in variants}
with torch.no_grad():
    for batch in DataLoader(ds, batch_size=8, collate_fn=collate):
        context, layout = module.encode_clip(batch, "frames")
        tb = {
            **batch,
            "target_frames": batch["target_frames"][:, -1:],
            "target_frame_ids": batch["target_frame_ids"][:, -1:],
        }
        target = module.encode_clip(tb, "target_frames")[0][:, 0]
        last = context[:, -1]
        fc = module.rollout_batch(batch, context, 1)[:, -1]
        toks = {"oracle": target, "copy_last": last, "df3": fc}
        for k, v in variants.items():
            if v is not None:
                toks[k] = snap(fc, last, *v)
        for k, t in toks.items():
            pred = stitch_windows(module.segmenter.semantic_logits(t, module.window), layout).argmax(1)
            conf[k].append(sample_confusions(pred, batch["label"]))
per = {k: torch.cat(v) for k, v in conf.items()}

for k in variants:
    m = {
        met: float(_metric(per, k, torch.ones(1, per[k].shape[0], dtype=torch.float64), met))
        for met in ("miou", "mo_miou")
    }
    g = (
        {met: bootstrap_gap_closed(per, k, met) for met in ("miou", "mo_miou")}
        if k not in ("oracle", "copy_last")
        else None
    )
    print(
        k,
        {a: round(b, 1) for a, b in m.items()},
        "" if g is None else {a: (round(b["value"]), round(b["low"]), round(b["high"])) for a, b in g.items()},
        flush=True,
    )
