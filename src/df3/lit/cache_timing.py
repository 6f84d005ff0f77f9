"""Step time of stage 2 with and without the feature cache, side by side in one process.

    python -m df3.lit.cache_timing [--steps 20] [--out cache_timing.json] [hydra overrides ...]

The backbone is frozen, so with augmentation off (``data.augment=false``) each frame's L1 features can be
computed once and reused (``stage.feature_cache=true``). This times real optimiser steps of the
ForecastingModule on the demo configuration: a warm-up pass fills the cache, then cached and uncached steps
alternate so drift on a shared machine hits both alike.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from hydra import compose, initialize_config_dir

from df3.config import CONF_DIR


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m df3.lit.cache_timing", description=__doc__,
                                formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", default=None)
    p.add_argument("overrides", nargs="*")
    args = p.parse_args(argv)

    from df3.config import plain
    from df3.lit.common import build_datamodule
    from df3.lit.forecasting import ForecastingModule

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = plain(compose("train", overrides=["experiment=demo", "stage=forecasting", "data.augment=false",
                                                "data.num_workers=0", "paths.output_dir=.", *args.overrides]))
    modules = {}
    for cached in (False, True):
        c = {**cfg, "stage": {**cfg["stage"], "feature_cache": cached}}
        torch.manual_seed(0)
        modules[cached] = ForecastingModule(c)
    dm = build_datamodule(cfg, modules[False].backbone)
    dm.prepare_data()
    dm.setup("fit")
    batches = [b for _, b in zip(range(args.steps), dm.train_dataloader())]
    opts = {k: torch.optim.AdamW(m.forecaster.parameters(), lr=1e-4) for k, m in modules.items()}

    def step(cached: bool, batch) -> float:
        m, opt = modules[cached], opts[cached]
        t = time.perf_counter()
        loss = m.training_step(batch, 0)
        loss.backward()
        opt.step()
        opt.zero_grad()
        return time.perf_counter() - t

    for b in batches:  # warm-up: fills the cache with every frame these batches use
        step(True, b)
    times = {False: [], True: []}
    for b in batches:
        for cached in (False, True):
            times[cached].append(step(cached, b))
    med = {k: statistics.median(v) * 1000 for k, v in times.items()}
    result = {"steps": len(batches), "batch_size": cfg["data"]["batch_size"], "step_ms_no_cache": med[False],
              "step_ms_cache": med[True], "ratio_cache_over_no_cache": med[True] / med[False],
              "cache_entries": len(modules[True].cache.store)}
    print(json.dumps(result, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
