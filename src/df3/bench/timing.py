"""Timings of df3's parts on this machine, each side by side in one process where it compares two things:
the streaming forecaster's per-frame latency, the dataloader's throughput, and stage 2's step with and without
the L1 feature cache, and a video loader against the step it feeds. ``python -m df3.cli.timing {stream,data,cache}``
prints them."""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from df3.config import CONF_DIR
from df3.data.datamodule import DF3DataModule
from df3.deploy.stream import StreamingForecaster, latency_summary
from df3.lit.build import build_module
from df3.lit.common import build_datamodule
from df3.utils.cfg import plain


def stream_latency(overrides: Sequence[str] = (), frames: int = 40, device: str = "cpu", dtype: str | None = None,
                   seed: int = 0) -> dict:
    """Stream ``frames`` random frames through a ``train`` config's modules (random init: latency does not depend
    on the weights, so ``backbone.checkpoint=null``) and summarise the per-frame timings."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["backbone.checkpoint=null", "paths.output_dir=.", *overrides])
    torch.manual_seed(seed)
    stream = StreamingForecaster.from_config(cfg, device=device, dtype=dtype)
    rng = np.random.default_rng(seed)
    records = []
    for _ in range(frames):
        r = stream.push(rng.integers(0, 256, (*stream.image_size, 3), dtype=np.uint8))
        records.append({"ready": r.ready, "timings": r.timings})
    return {"stream": stream.describe(), "torch_threads": torch.get_num_threads(), "summary": latency_summary(records)}


def dataloader_throughput(root: str | Path, batches: int = 30, batch_size: int = 8, num_workers: int = 0,
                          warmup: int = 3, synthetic: Mapping | None = None) -> float:  # fmt: skip
    """Samples/s of forecasting training batches (augmentation on), by default on the embedded default world."""
    dm = DF3DataModule(root, source="synthetic", synthetic=synthetic, train_mode="forecasting",
                       batch_size=batch_size, num_workers=num_workers, val_sets=[])  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    loader = dm.train_dataloader()

    def endless():
        while True:
            yield from loader

    stream = endless()
    for _ in range(warmup):  # worker start-up and first reads are not throughput
        next(stream)
    seen, start = 0, time.perf_counter()
    for _ in range(batches):
        batch = next(stream)
        seen += batch["frames"].shape[0]
    elapsed = time.perf_counter() - start
    print(f"forecasting batches frames {tuple(batch['frames'].shape)} + target_frames "
          f"{tuple(batch['target_frames'].shape)}: {seen} samples in {elapsed:.2f} s = {seen / elapsed:.1f} "
          f"samples/s (batch_size={batch_size}, num_workers={num_workers}, root={dm.root})")  # fmt: skip
    return seen / elapsed


def video_throughput(root: str | Path, batches: int = 30, batch_size: int = 8, num_workers: int = 0,
                     step_batches: int = 4, overrides: Sequence[str] = ()) -> dict:
    """Frames/s a ``data=video`` forecasting loader yields from the videos under ``root`` (every source a training
    source), against the frames/s the demo's stage-2 step consumes, uncached, on batches of the same loader: both
    measured in this process (``step_batches=0``: the loader alone)."""
    from df3.data.video import loader_throughput  # lazy: PyAV is needed only for data=video

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = plain(compose("train", overrides=["experiment=demo", "stage=forecasting", "data=video",
                                                f"data.root={root}", "data.val_fraction=0", "stage.val_sets=[]",
                                                f"data.batch_size={batch_size}", f"data.num_workers={num_workers}",
                                                "paths.output_dir=.", *overrides]))
    torch.manual_seed(0)
    module = build_module(cfg)
    module.log_dict = module.log = lambda *a, **k: None  # no Trainer attached
    dm = build_datamodule(cfg, module.backbone)
    dm.prepare_data()
    dm.setup("fit")
    loader = dm.train_dataloader()
    result = {"loader": loader_throughput(loader, batches), "threads": torch.get_num_threads()}
    if step_batches:
        opt = torch.optim.AdamW(module.forecaster.parameters(), lr=1e-4)
        times, frames = [], 0
        for _, batch in zip(range(step_batches + 1), loader):
            t = time.perf_counter()
            loss = module.training_step(batch, 0)
            loss.backward()
            opt.step()
            opt.zero_grad()
            times.append(time.perf_counter() - t)
            frames = batch["frames"].shape[0] * (batch["frames"].shape[1] + batch["target_frames"].shape[1])
        step_s = statistics.median(times[1:])  # the first step is warm-up
        result["step"] = {"step_ms": 1e3 * step_s, "frames_per_step": frames, "frames_per_s": frames / step_s}
        ratio = result["loader"]["frames_per_s"] / result["step"]["frames_per_s"]
        print(f"stage-2 step (experiment=demo, no caches, batch {batch_size}, {result['threads']} thread(s)): "
              f"{1e3 * step_s:.0f} ms for {frames} frames = {frames / step_s:.1f} frames/s; the loader yields "
              f"{ratio:.1f}x that")
        result["loader_over_step"] = ratio
    return result


CACHE_VARIANTS = {"no_cache": (False, False), "cache": (True, False), "context_cache": (True, True)}


def cache_step_times(steps: int = 20, overrides: Sequence[str] = ()) -> dict:
    """Median stage-2 optimiser step (ms) without caches, with the L1 feature cache, and with the L1 and the
    context cache, side by side in one process.

    The backbone is frozen, so with augmentation off (``data.augment=false``) each frame's L1 features can be
    computed once and reused (``stage.feature_cache=true``), and with frame-local context attention each context
    frame's keys/values at every terminal block too (``stage.context_cache=true``). Real optimiser steps of the
    ForecastingModule on the demo configuration: a warm-up pass fills the caches, then the variants' steps
    alternate so drift on a shared machine hits them alike."""
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        cfg = plain(compose("train", overrides=["experiment=demo", "stage=forecasting", "data.augment=false",
                                                "data.num_workers=0", "paths.output_dir=.", *overrides]))
    variants = dict(CACHE_VARIANTS)
    if cfg["model"]["context_attention"] != "frame":  # the context cache needs frame-local context attention
        variants.pop("context_cache")
    modules = {}
    for name, (features, context) in variants.items():
        module_cfg = {**cfg["stage"]["module"], "feature_cache": features, "context_cache": context}
        torch.manual_seed(0)
        modules[name] = build_module({**cfg, "stage": {**cfg["stage"], "module": module_cfg}})
        modules[name].log_dict = modules[name].log = lambda *a, **k: None  # no Trainer attached
    dm = build_datamodule(cfg, modules["no_cache"].backbone)
    dm.prepare_data()
    dm.setup("fit")
    batches = [b for _, b in zip(range(steps), dm.train_dataloader())]
    opts = {k: torch.optim.AdamW(m.forecaster.parameters(), lr=1e-4) for k, m in modules.items()}

    def step(name: str, batch) -> float:
        m, opt = modules[name], opts[name]
        t = time.perf_counter()
        loss = m.training_step(batch, 0)
        loss.backward()
        opt.step()
        opt.zero_grad()
        return time.perf_counter() - t

    for b in batches:  # warm-up: fills the caches with every frame these batches use
        for name in modules:
            if name != "no_cache":
                step(name, b)
    times = {name: [] for name in modules}
    for b in batches:
        for name in modules:
            times[name].append(step(name, b))
    med = {k: statistics.median(v) * 1000 for k, v in times.items()}
    result = {"steps": len(batches), "batch_size": cfg["data"]["batch_size"], "threads": torch.get_num_threads(),
              **{f"step_ms_{k}": v for k, v in med.items()},
              **{f"ratio_{k}_over_no_cache": v / med["no_cache"] for k, v in med.items() if k != "no_cache"},
              "cache_entries": len(modules["cache"].cache.store)}
    return result
