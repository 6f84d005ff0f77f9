"""Lever "a forecast that commits to real tokens" (docs/results.md): DF³'s t+1 forecast with each patch
cell replaced by the f_T token within (2R+1)^2 cells most cosine-similar to it (hard, R = 1, 2, 3), or their
softmax blend at a temperature (soft). Rows t+1 on the checkpoint's val split, gap closed with its bootstrap interval.

    python experiments/levers/snap_to_tokens.py outputs/demo/checkpoints/forecaster.ckpt
"""

import sys

import torch
import torch.nn.functional as F
from common import confusions, load, report, val_short

torch.set_num_threads(1)
module, cfg = load(sys.argv[1])
P, patch = module.backbone.num_prefix_tokens, module.backbone.patch_size
gh, gw = cfg["data"]["image_size"][0] // patch, cfg["data"]["image_size"][1] // patch


def snap(forecast, last, R, temp=None):
    # forecast, last: [B, N, C] -> [B, N, C]: each patch cell of the forecast replaced by the token of `last` within
    # (2R+1)^2 cells most cosine-similar to it (temp None), or their softmax blend at temperature `temp`
    B, N, C = forecast.shape
    f = forecast[:, P:].transpose(1, 2).unflatten(2, (gh, gw))
    ref = last[:, P:].transpose(1, 2).unflatten(2, (gh, gw))
    k = 2 * R + 1
    nb = F.unfold(F.pad(ref, (R, R, R, R), mode="replicate"), k).view(B, C, k * k, gh * gw)  # [B, C, K, hw]
    sim = (F.normalize(nb, dim=1) * F.normalize(f.flatten(2), dim=1)[:, :, None]).sum(1)  # [B, K, hw]
    if temp is None:
        idx = sim.argmax(1)  # [B, hw]
        out = torch.gather(nb, 2, idx[:, None, None].expand(B, C, 1, gh * gw))[:, :, 0]
    else:
        out = (nb * (sim / temp).softmax(1)[:, None]).sum(2)
    return torch.cat([forecast[:, :P], out.transpose(1, 2)], 1)


variants = {f"snap{R}": (R, None) for R in (1, 2, 3)} | {"soft2_t0.02": (2, 0.02), "soft2_t0.05": (2, 0.05)}
conf = {k: [] for k in ("oracle", "copy_last", "df3", *variants)}
for batch, context, layout, target in val_short(module, cfg):
    last, forecast = context[:, -1], module.rollout_batch(batch, context, 1)[:, -1]
    tokens = {"oracle": target, "copy_last": last, "df3": forecast}
    tokens |= {k: snap(forecast, last, *v) for k, v in variants.items()}
    for k, t in tokens.items():
        conf[k].append(confusions(module.segmenter, t, layout, batch["label"], module.window))
report(conf)
