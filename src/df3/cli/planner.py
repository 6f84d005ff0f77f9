"""python -m df3.cli.planner: docs/deployment.md's planner figure, a snippet streamed through a forecasting
checkpoint with ``df3.deploy.planner.CostMapPlanner`` attached (segmentations and cost maps now, at t+1 and at t+3).

    python -m df3.cli.planner --checkpoint outputs/demo/checkpoints --out docs/figures/planner_cost_maps.png
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from df3.actions.forecaster import is_conditioned
from df3.data.cityscapes import frame_name, index_snippets, read_image
from df3.data.vehicle import FPS, read_vehicle, stream_actions, vehicle_path
from df3.deploy.frames import FrameSource
from df3.deploy.planner import CostMapPlanner
from df3.deploy.stream import StreamingForecaster
from df3.lit.build import load_forecasting
from df3.lit.checkpoint import checkpoint_file
from df3.lit.common import build_datamodule
from df3.viz import planner_figure

HORIZONS = (1, 3)


def _own_snippet(run_cfg, module, num_frames: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The last ``num_frames`` frames of the first validation snippet of the checkpoint's own (synthetic) world,
    generated if absent, and their logged odometry [F, 2] (empty when the world has no vehicle files needed)."""
    data = run_cfg["data"]
    dm = build_datamodule(run_cfg, module.backbone)
    dm.prepare_data()
    snippet = index_snippets(data["root"], data["val_split"])[0]
    ids = list(snippet.frame_ids)[-num_frames:]
    folder = Path(data["root"]) / "leftImg8bit_sequence" / data["val_split"] / snippet.city
    frames = [read_image(folder / frame_name(snippet.city, snippet.sequence, f)) for f in ids]
    odometry = np.array([read_vehicle(vehicle_path(data["root"], data["val_split"], snippet.city, snippet.sequence,
                                                   f)) for f in ids]) if is_conditioned(module.forecaster) else None
    return frames, odometry


def make_figure(checkpoint: str | Path, path: str | Path, input: str | Path | None = None, num_frames: int = 12,
                rows: int = 3, grid: Sequence[int] = (8, 16), colors: int | None = 128) -> Path:
    """Stream ``input`` (a video or frame folder; default: the checkpoint's own world, first val snippet, with its
    logged actions for an action-conditioned forecaster) and draw ``viz.planner_figure``."""
    module, run_cfg = load_forecasting(checkpoint_file(checkpoint), data_overrides={"num_workers": 0},
                                       horizon="short")
    stream = StreamingForecaster.from_module(module, horizons=HORIZONS, hooks=[CostMapPlanner(grid)])
    if input is None:
        frames, odometry = _own_snippet(run_cfg, module, num_frames)
    elif is_conditioned(stream.forecaster):
        raise ValueError("planner figure: an action-conditioned checkpoint streams its own world's snippet (with the "
                         "logged actions); pass no --input")
    else:
        frames, odometry = list(FrameSource(input, max_frames=num_frames)), None
    actions = ([stream_actions(odometry, i, HORIZONS[-1], 1 / FPS) for i in range(len(frames))]
               if odometry is not None else [None] * len(frames))
    results = [stream.push(f, a) for f, a in zip(frames, actions)]
    return planner_figure(frames, results, path, horizon=HORIZONS[-1], rows=rows, colors=colors)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m df3.cli.planner", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a forecasting .ckpt or a dir with forecaster.ckpt")
    parser.add_argument("--input", default=None, help="video or frame folder (default: the checkpoint's synthetic "
                                                      "world, first val snippet)")
    parser.add_argument("--out", default="docs/figures/planner_cost_maps.png")
    parser.add_argument("--frames", type=int, default=12, help="frames to stream")
    parser.add_argument("--rows", type=int, default=3, help="ready frames shown, evenly spaced")
    parser.add_argument("--grid", type=int, nargs=2, default=(8, 16))
    args = parser.parse_args(argv)
    path = make_figure(args.checkpoint, args.out, input=args.input, num_frames=args.frames, rows=args.rows,
                       grid=tuple(args.grid))
    print(f"wrote {path} ({Path(path).stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
