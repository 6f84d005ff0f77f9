"""python -m df3.cli.timing: how long df3's parts take on this machine (df3.bench.timing), as JSON or a line.

    python -m df3.cli.timing stream --frames 40 --threads 1 experiment=demo model.context_attention=frame
    python -m df3.cli.timing data --batches 60 --num-workers 2
    python -m df3.cli.timing data --video data/synthetic_city-<id>-video17/train   # data=video against the step
    python -m df3.cli.timing cache --steps 20 [--out cache_timing.json] [train overrides ...]
    python -m df3.cli.timing runtimes --checkpoint outputs/demo/checkpoints --threads 1 --out runtimes.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from df3.bench.runtimes import RUNTIMES, markdown, measure_runtimes
from df3.bench.timing import cache_step_times, dataloader_throughput, stream_latency, video_throughput
from df3.config import CONF_DIR
from df3.data.synthetic import world_dir_name
from df3.deploy.stream import StreamingForecaster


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
    d.add_argument("--video", default=None, help="a folder of videos (data=video): its loader's frames/s against the "
                                                 "frames/s the demo's stage-2 step consumes")
    c = sub.add_parser("cache", help="stage-2 step time without caches, with the L1 feature cache and with the "
                                     "context cache too (demo config)")
    c.add_argument("overrides", nargs="*", help="train config overrides on top of experiment=demo stage=forecasting")
    c.add_argument("--steps", type=int, default=20)
    c.add_argument("--out", default=None, help="also write the JSON here")
    r = sub.add_parser("runtimes", help="the streaming step and the floor (encode + read-out) in torch eager, "
                                        "torch.compile and onnxruntime, side by side (df3.bench.runtimes)")
    r.add_argument("overrides", nargs="*", help="without --checkpoint: train config overrides on top of "
                                                "experiment=demo (random init)")
    r.add_argument("--checkpoint", default=None, help="a forecasting .ckpt or a directory holding forecaster.ckpt")
    r.add_argument("--frames", type=int, default=40, help="timed frames per runtime (after the warm-up)")
    r.add_argument("--runtimes", nargs="+", default=list(RUNTIMES), choices=list(RUNTIMES))
    r.add_argument("--out", default="outputs/bench/runtimes.json", help="the JSON (and .md beside it)")
    for p in (s, d, c, r):
        p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.what == "runtimes":
        return runtimes(args)
    if args.what == "stream":
        print(json.dumps(stream_latency(args.overrides, args.frames, args.device, args.dtype), indent=2))
    elif args.what == "data" and args.video:
        video_throughput(args.video, args.batches, args.batch_size, args.num_workers)
    elif args.what == "data":
        dataloader_throughput(args.root, args.batches, args.batch_size, args.num_workers)
    else:
        result = cache_step_times(args.steps, args.overrides)
        print(json.dumps(result, indent=2))
        if args.out:
            with open(args.out, "w") as f:
                json.dump(result, f, indent=2)


def runtimes(args) -> None:
    """Print the runtimes table and write it as JSON (``--out``) and markdown (beside it)."""
    if args.checkpoint:
        stream = StreamingForecaster.from_checkpoint(args.checkpoint)
    else:
        with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
            cfg = compose("train", overrides=["experiment=demo", "backbone.checkpoint=null", "paths.output_dir=.",
                                              *args.overrides])
        torch.manual_seed(0)
        stream = StreamingForecaster.from_config(cfg)
    result = measure_runtimes(stream, frames=args.frames, names=args.runtimes, threads=args.threads or 1)
    result["checkpoint"] = args.checkpoint
    table = markdown(result)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    out.with_suffix(".md").write_text(table + "\n")
    print(f"wrote {out} and {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
