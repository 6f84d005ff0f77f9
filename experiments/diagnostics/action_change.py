"""How much a training clip's action tells beyond its context, on a synthetic world's train split (a diagnostic
behind docs/actions.md, *Actions in the data*; not part of the package).

    python experiments/diagnostics/action_change.py [--root data/synthetic_city-7d2e0f6e] [--draws 10]

Draws every train snippet ``--draws`` times as forecasting training does (one target, no augmentation), once with
the context's stride ahead and once with ``target_strides=(2, 3, 4)``, and prints the forecast step's displacement
and its change against the context's last step (m), and the share of clips where that change exceeds 0.3 m.
"""
import argparse

import numpy as np
import torch

from df3.data.cityscapes import CityscapesSequences


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/synthetic_city-7d2e0f6e")
    parser.add_argument("--draws", type=int, default=10)
    args = parser.parse_args()
    for target_strides in (None, (2, 3, 4)):
        torch.manual_seed(0)
        ds = CityscapesSequences(args.root, "train", "forecasting", image_size=(128, 128), augment=False,
                                 actions=True, target_strides=target_strides)
        steps = np.stack([ds[i]["actions"][:, 0].numpy() for _ in range(args.draws) for i in range(len(ds))])
        ahead, change = steps[:, -1], steps[:, -1] - steps[:, -2]  # [clips]: the forecast step, minus the context's last
        print(f"target_strides={target_strides}: {len(steps)} clips; forecast step {ahead.mean():.2f} ± {ahead.std():.2f} m;"
              f" change against the context's last step {change.mean():.2f} ± {change.std():.2f} m; above 0.3 m in "
              f"{100 * (np.abs(change) > 0.3).mean():.0f} % of clips")


if __name__ == "__main__":
    main()
