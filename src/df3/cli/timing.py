"""python -m df3.cli.timing: how long df3's parts take on this machine (df3.bench.timing), as JSON or a line.

    python -m df3.cli.timing stream --frames 40 --threads 1 experiment=demo model.context_attention=frame
    python -m df3.cli.timing data --batches 60 --num-workers 2
    python -m df3.cli.timing cache --steps 20 [--out cache_timing.json] [train overrides ...]
"""

from __future__ import annotations

import argparse
import json

import torch

from df3.bench.timing import cache_step_times, dataloader_throughput, stream_latency
from df3.data.synthetic import world_dir_name


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m df3.cli.timing", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawTextHelpFormatter, epilog=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    s = sub.add_parser("stream", help="per-frame latency of StreamingForecaster on a train config's architecture "
                                      "(random weights)")
    s.add_argument("overrides", nargs="*", help="train config overrides, e.g. model.context_attention=frame")
    s.add_argument("--frames", type=int, default=40)
    s.add_argument("--device", default="cpu")
    s.add_argument("--dtype", default=None)
    d = sub.add_parser("data", help="dataloader samples/s of forecasting training batches (augmentation on)")
    d.add_argument("--root", default=f"data/{world_dir_name(None)}",
                   help="where the synthetic world (the generator's defaults) lives; generated if absent")
    d.add_argument("--batches", type=int, default=30)
    d.add_argument("--batch-size", type=int, default=8)
    d.add_argument("--num-workers", type=int, default=0)
    c = sub.add_parser("cache", help="stage-2 step time without caches, with the L1 feature cache and with the "
                                     "context cache too (demo config)")
    c.add_argument("overrides", nargs="*", help="train config overrides on top of experiment=demo stage=forecasting")
    c.add_argument("--steps", type=int, default=20)
    c.add_argument("--out", default=None, help="also write the JSON here")
    for p in (s, d, c):
        p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.what == "stream":
        print(json.dumps(stream_latency(args.overrides, args.frames, args.device, args.dtype), indent=2))
    elif args.what == "data":
        dataloader_throughput(args.root, args.batches, args.batch_size, args.num_workers)
    else:
        result = cache_step_times(args.steps, args.overrides)
        print(json.dumps(result, indent=2))
        if args.out:
            with open(args.out, "w") as f:
                json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
