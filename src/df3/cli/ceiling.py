"""python -m df3.cli.ceiling: the warp ceilings of a forecasting checkpoint on its synthetic world (df3.eval.ceiling),
or the same question on the exact labels (``--labels N``)."""

import argparse
import json
from pathlib import Path

from df3.data.synthetic import SyntheticCityConfig
from df3.eval.ceiling import (
    dense_cell_ceilings,
    format_ceilings,
    format_label_ceilings,
    label_ceilings,
    warp_ceilings,
)
from df3.lit.build import load_forecasting
from df3.lit.common import build_datamodule


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m df3.cli.ceiling", description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="?", help="a forecasting checkpoint trained on the synthetic world")
    parser.add_argument("--labels", type=int, default=0, metavar="N",
                        help="instead: the label ceilings (label_ceilings) of a world on N val snippets")
    parser.add_argument("--seed", type=int, default=None,
                        help="another world: with --labels the default world with data.synthetic.seed=SEED (default "
                             "0); with a checkpoint, its own world with that seed (generated under --data-dir)")
    parser.add_argument("--data-dir", default="data", help="with a checkpoint and --seed: where that world lives")
    parser.add_argument("--patch", type=int, default=8,
                        help="with --labels: the cell size in pixels (8: the shipped ViT's 16x16 cells)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--horizon", default="both", choices=["short", "mid", "both"])
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args(argv)
    if args.labels:
        seed = args.seed or 0
        world = SyntheticCityConfig(seed=seed)
        results = [{"seed": seed, **label_ceilings(world, args.split, args.labels, args.patch, steps=k)}
                   for k in (1, 3)]
        dense = dense_cell_ceilings(world, args.split, args.labels, args.patch)
        results.append({"seed": seed, "dense_cells": dense})
        print("\n\n".join(format_label_ceilings(r) for r in results[:2]))
        d, n = dense["depth"], dense["normals"]
        print(f"\nper-cell read-out of the exact depth and normals (dense_cell_ceilings: the best a read-out of one "
              f"value per {args.patch}-px cell does): AbsRel {d['abs_rel']:.3f}, RMSE {d['rmse']:.2f} m, delta1 "
              f"{d['delta1']:.1f} %; normals {n['mean_angle']:.1f} deg mean angle, {n['within_11_25']:.1f} % within "
              "11.25 deg")
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
        return
    if args.checkpoint is None:
        parser.error("a checkpoint is needed (or --labels N)")
    other = None if args.seed is None else {"synthetic": {"seed": args.seed}}
    module, cfg = load_forecasting(args.checkpoint, other, data_dir=args.data_dir)
    if other:
        build_datamodule(cfg, module.backbone).prepare_data()  # that world, written on first use
    horizons = ["short", "mid"] if args.horizon == "both" else [args.horizon]
    results = [warp_ceilings(module, h, args.split) for h in horizons]
    for r in results:
        print(format_ceilings(r) + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
