"""df3-probe: is the shipped small ViT a foundation model for the synthetic world? (df3.eval.probe's report)"""

import argparse
import json

import hydra
import torch
from omegaconf import OmegaConf

from df3.config import CONF_DIR  # importing df3.config registers ${df3_asset:...}
from df3.data.datamodule import DF3DataModule
from df3.data.synthetic import world_dir_name
from df3.eval.probe import __doc__ as PROBE_DOC
from df3.eval.probe import format_report, foundation_report


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="df3-probe", description=PROBE_DOC, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--backbone", default=str(CONF_DIR / "backbone" / "tiny.yaml"), help="backbone YAML")
    p.add_argument("--data-root", default=None,
                   help="synthetic world root (generated if absent); default data/<the default world's folder>")
    p.add_argument("--samples", type=int, default=None, help="at most this many frames per split")
    p.add_argument("--out", default=None, help="also write the report as JSON here")
    args = p.parse_args(argv)
    cfg = OmegaConf.load(args.backbone)
    shipped = hydra.utils.instantiate(cfg)
    cfg.checkpoint = None
    torch.manual_seed(0)
    random_init = hydra.utils.instantiate(cfg)
    synth = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "data" / "synthetic.yaml").synthetic)
    if args.data_root is None:
        args.data_root = f"data/{world_dir_name(synth)}"

    def loader(train_mode, val_sets):
        dm = DF3DataModule(args.data_root, "synthetic", synth, train_mode=train_mode, val_sets=val_sets,
                           batch_size=8, num_workers=0, mean=shipped.mean, std=shipped.std, augment=False,
                           max_train_samples=args.samples, max_val_samples=args.samples)
        dm.prepare_data()
        dm.setup("fit")
        return dm

    seg = loader("segmentation", ["segmentation", "eval_short"])
    report = foundation_report({"shipped": shipped, "random_init": random_init}, seg.train_dataloader(),
                               seg.val_dataloader()[0], seg.val_dataloader()[1])
    print(format_report(report))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
