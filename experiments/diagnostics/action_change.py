"""How much a training clip's action tells beyond its context, on a synthetic world's train split (a diagnostic
behind docs/actions.md, *Actions in the data*; not part of the package).

    python experiments/diagnostics/action_change.py [--draws 10] [hydra overrides, e.g. data.synthetic.seed=3]

On the world ``experiment=actions`` composes (its root and image size, so a world of another config is read where
df3-train writes it), draws every train snippet ``--draws`` times as forecasting training does (one target, no augmentation), once with
the context's stride ahead and once with ``target_strides=(2, 3, 4)``, and prints the forecast step's displacement
and its change against the context's last step (m), and the share of clips where that change exceeds 0.3 m.
"""
import argparse

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from df3.config import conf_dir
from df3.data.cityscapes import CityscapesSequences


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=10)
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    with initialize_config_dir(conf_dir(), version_base="1.3"):
        data = compose("train", ["experiment=actions", "stage=forecasting", *args.overrides]).data
    for target_strides in (None, (2, 3, 4)):
        torch.manual_seed(0)
        ds = CityscapesSequences(data.root, data.train_split, "forecasting", image_size=data.image_size,
                                 num_context=data.num_context, train_strides=data.train_strides, augment=False,
                                 actions=True, target_strides=target_strides)
        steps = np.stack([ds[i]["actions"][:, 0].numpy() for _ in range(args.draws) for i in range(len(ds))])
        ahead, change = steps[:, -1], steps[:, -1] - steps[:, -2]  # [clips]: the forecast step, minus the context's last
        print(f"target_strides={target_strides}: {len(steps)} clips; forecast step {ahead.mean():.2f} ± {ahead.std():.2f} m;"
              f" change against the context's last step {change.mean():.2f} ± {change.std():.2f} m; above 0.3 m in "
              f"{100 * (np.abs(change) > 0.3).mean():.0f} % of clips")


if __name__ == "__main__":
    main()
