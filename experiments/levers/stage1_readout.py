"""Lever "the read-out's person class" (docs/results.md, *Trained on each world*: the oracle's share of each world's
per-cell label ceiling): stage-1 checkpoints side by side, each reading the true t+1 features of the val split of
worlds of the generator, with the per-cell label ceiling of each world (df3.eval.ceiling.label_ceilings, the same 48
snippets). The forecasting checkpoint gives the backbone, window and world config; its own read-out is the first row.

    python experiments/levers/stage1_readout.py FORECASTER.ckpt SEGMENTER.ckpt [SEGMENTER.ckpt ...] [--seeds 0 3 4 5]
"""

import argparse
import json

import torch
from common import confusions, val_short

from df3.data.cityscapes import CLASS_NAMES, MOVING_CLASS_IDS
from df3.data.synthetic import SyntheticCityConfig
from df3.eval.ceiling import label_ceilings
from df3.eval.metrics import scores_from_confusion
from df3.lit.build import load_forecasting, load_segmenter
from df3.lit.common import build_datamodule

torch.set_num_threads(2)
parser = argparse.ArgumentParser()
parser.add_argument("forecaster")
parser.add_argument("segmenters", nargs="+")
parser.add_argument("--seeds", type=int, nargs="+", default=[0, 3, 4, 5])
parser.add_argument("--data-dir", default="data")
parser.add_argument("--json")
args = parser.parse_args()

SHOWN = ("person", "rider", "car", "bicycle")
results = {}
for seed in args.seeds:
    module, cfg = load_forecasting(args.forecaster, {"synthetic": {"seed": seed}}, horizon="short",
                                   data_dir=args.data_dir)
    module.eval()
    build_datamodule(cfg, module.backbone).prepare_data()  # writes the world if it is not on disk yet
    readouts = {"forecaster's own": module.segmenter}
    readouts.update({path: load_segmenter(path, module) for path in args.segmenters})
    confs = {name: [] for name in readouts}
    with torch.no_grad():
        for batch, _, layout, target in val_short(module, cfg):
            for name, seg in readouts.items():
                confs[name].append(confusions(seg, target, layout, batch["label"], module.window).sum(0))
    ceiling = label_ceilings(SyntheticCityConfig.from_dict(cfg["data"]["synthetic"]), snippets=48,
                             patch=module.backbone.patch_size)["scores"]["all"]["oracle_cells"]
    print(f"world {seed}: label ceiling {ceiling['miou']:.1f} / {ceiling['mo_miou']:.1f}; "
          + ", ".join(f"{k} {ceiling['per_class'][k]:.0f}" for k in SHOWN if k in ceiling["per_class"]), flush=True)
    results[seed] = {"ceiling": ceiling, "oracle": {}}
    for name, cms in confs.items():
        s = scores_from_confusion(torch.stack(cms).sum(0), CLASS_NAMES, MOVING_CLASS_IDS)
        per = {k: float(v) for k, v in s["per_class"].items() if v == v}
        results[seed]["oracle"][name] = {"miou": float(s["miou"]), "mo_miou": float(s["mo_miou"]), "per_class": per}
        print(f"  {name}: {float(s['miou']):.1f} / {float(s['mo_miou']):.1f} "
              f"({100 * float(s['miou']) / ceiling['miou']:.0f} / {100 * float(s['mo_miou']) / ceiling['mo_miou']:.0f} "
              "% of the ceiling); " + ", ".join(f"{k} {per[k]:.0f}" for k in SHOWN if k in per), flush=True)
if args.json:
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
