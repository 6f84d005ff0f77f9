"""df3-bench: what one forecast costs. GFLOPs, parameters, latency and peak memory of DF³ and its baselines.

Every method is a *pipeline* from context frames to per-pixel class logits of the next frame at the preset's full
image size (windows cut and stitched as in evaluation), the frozen backbone's work and the segmentation read-out
included: EoMT task queries for DF³ and copy-last, the DPT head for the DINO-Foresight-style baseline.

* FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` (2 FLOPs per multiply-add) per named stage, on the meta device,
  so a paper-scale count is instant; on CPU tensors the counter misses the fused SDPA kernel, on meta it is counted.
* Parameters: every parameter the method needs to forecast and read out, the shared frozen backbone included once
  (what the paper's "forecast parameters" column suggests), and the trainable part separately.
* Latency: median and spread over repeats after warm-up, all methods interleaved round-robin in one process so that
  drift hits them alike; real tensors on the run device.
* Peak memory: on a GPU ``torch.cuda.max_memory_allocated`` during the forward minus what was allocated before it,
  plus the method's resident weights, inputs and state; on a CPU a fresh ``python -m df3.bench --peak-rss METHOD``
  process per method (see ``MEMORY_MEASURE``).
* Candidate actions (``bench.action=queries|fusion``, docs/actions.md): the DF³ methods become action-conditioned
  (``model.action``) and each gets the GFLOPs of one full forecast of a new frame and of K candidate actions
  imagined from its one shared context (``candidate_flops``, the one place this is counted).

Importing this module imports torch only; df3's models are imported when a pipeline is built.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections.abc import Iterable, Mapping
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import nn

from df3.data.windows import clip_windows, stitch_windows
from df3.device import resolve_device

MEASURES = ("flops", "params", "latency", "memory", "memory_stages", "train_flops")
STAGES = ("embed", "context_blocks", "context_pass", "forecast_terminal", "fusion", "task",  # DF³, copy-last
          "backbone_blocks", "predictor", "dpt_head")  # the DINO-Foresight-style baseline
MEMORY_MEASURE = {
    "cpu": "peak_rss_mb: peak resident set size during a forward (VmHWM, reset through /proc/self/clear_refs "
           "after {warmup} warm-up forward(s)) minus the RSS before building the method, less the "
           "growth of file-backed pages (library code), in a fresh process per method: weights + inputs + state + "
           "working memory",
    "cpu_fallback": "peak_rss_mb: ru_maxrss of a fresh process per method (peak over its whole life, "
                    "construction included) minus the RSS before building it: an upper bound",
    "cuda": "peak_cuda_mb: torch.cuda.max_memory_allocated during the forward minus the memory allocated before it, "
            "plus the method's resident parameters, buffers, inputs and state",
}


# --------------------------------------------------------------------------------------------------------
# Stages
# --------------------------------------------------------------------------------------------------------


class Meter:
    """Names the stages of one forecast; counts each stage's FLOPs when ``count``, else does nothing.

    ``split={part: module}`` books the FLOPs spent inside ``module``'s calls as stage ``part`` and the rest as
    ``stage`` (a nested counter entered and left by the module's forward hooks), so the stages still sum up.
    """

    def __init__(self, count: bool = False):
        self.count = count
        self.flops: dict[str, int] = {}

    def _add(self, stage: str, flops: int) -> None:
        self.flops[stage] = self.flops.get(stage, 0) + flops

    @contextmanager
    def __call__(self, stage: str, split: Mapping[str, nn.Module] | None = None):
        if not self.count:
            yield
            return
        from torch.utils.flop_counter import FlopCounterMode

        inside = dict.fromkeys(split or {}, 0)
        handles = []
        for part, module in (split or {}).items():
            nested = FlopCounterMode(display=False)

            def enter(mod, args, nested=nested):
                nested.__enter__()

            def leave(mod, args, out, nested=nested, part=part):
                nested.__exit__(None, None, None)
                inside[part] += nested.get_total_flops()

            handles += [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]
        try:
            with FlopCounterMode(display=False) as counter:
                yield
        finally:
            for h in handles:
                h.remove()
        for part, flops in inside.items():
            self._add(part, flops)
        self._add(stage, counter.get_total_flops() - sum(inside.values()))


# --------------------------------------------------------------------------------------------------------
# Pipelines: one class per kind of method; the registry is the only place a kind name is read.
# --------------------------------------------------------------------------------------------------------


class Pipeline:
    """One method: its modules (built on the current default device), its inputs, one forecast."""

    def __init__(self, cfg: Mapping, spec: Mapping, backbone: nn.Module):
        self.cfg, self.spec, self.backbone = cfg, spec, backbone
        self.image_size = tuple(int(v) for v in cfg["image_size"])
        self.window = tuple(int(v) for v in (cfg.get("window") or self.image_size))
        self.grid = backbone.grid_size(self.window)
        self.num_context = int(cfg["num_context"])
        self.num_classes = int(cfg["num_classes"])

    def modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def inputs(self, batch: int, device) -> dict[str, torch.Tensor]:
        """Context frames [B, T, 3, H, W] at the full image size (random: cost does not depend on content)."""
        H, W = self.image_size
        return {"frames": torch.randn(batch, self.num_context, 3, H, W, device=device)}

    def state(self) -> list[torch.Tensor]:
        """Tensors a method keeps between forecasts (a streaming cache), for resident-memory accounting."""
        return []

    def run(self, inputs: Mapping[str, torch.Tensor], meter: Meter) -> torch.Tensor:
        """One forecast -> class logits [B, K, H, W]."""
        raise NotImplementedError

    def _encode(self, images: torch.Tensor, meter: Meter) -> torch.Tensor:
        # images: [M, 3, h, w] -> L1 tokens [M, N, C]
        bb = self.backbone
        with meter("embed"):
            tokens = bb.embed(images)
        with meter("context_blocks"):
            return bb.run_blocks(bb.context_blocks, tokens, self.grid)

    def _encode_context(self, clips: torch.Tensor, meter: Meter) -> torch.Tensor:
        # clips: [M, T, 3, h, w] -> context [M, T, N, C], frame by frame as FrozenViT.encode_context
        return torch.stack([self._encode(clips[:, t], meter) for t in range(clips.shape[1])], 1)


class _Segmented(Pipeline):
    """Read-out by EoMT task queries through the terminal blocks (DF³ and copy-last)."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.segmenter import EoMTSegmenter

        seg = dict(cfg.get("segmenter") or {})
        self.segmenter = EoMTSegmenter(backbone, self.window, num_classes=self.num_classes, **seg).eval()

    def _task(self, tokens: torch.Tensor, meter: Meter) -> torch.Tensor:
        with meter("task"):
            return self.segmenter.semantic_logits(tokens, self.window)


class DF3Pipeline(_Segmented):
    """DF³: encode all T context frames, forecast L1 tokens inside the terminal blocks + fusion, task pass.
    With ``action`` (queries, fusion) the forecast takes the step's action (zeros: cost does not depend on it)."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.forecaster import DF3Forecaster

        fusions = cfg.get("fusions") or {}
        name = spec.get("fusion", "warp_xcorr")
        if name not in fusions:
            raise ValueError(f"bench method fusion={name!r} is not in bench.fusions ({sorted(fusions)})")
        self.forecaster = DF3Forecaster(backbone, self.window, num_context=self.num_context,
                                        fusion=dict(fusions[name]),
                                        context_attention=spec.get("context_attention", "joint"),
                                        compile=cfg.get("compile", False), action=cfg.get("action", "off")).eval()

    def modules(self):
        return [self.backbone, self.forecaster, self.segmenter]

    def inputs(self, batch, device):
        return {**super().inputs(batch, device), **self._action_input(batch, device)}

    def _action_input(self, batch: int, device) -> dict[str, torch.Tensor]:
        """The commanded motion of the step, action [B, A], when the forecaster is conditioned."""
        from df3.forecaster import ACTION_DIM

        return {"action": torch.zeros(batch, ACTION_DIM, device=device)} if self.forecaster.conditioned else {}

    @staticmethod
    def _window_action(inputs, num_windows: int) -> torch.Tensor | None:
        # action: [B, A] -> [B*nw, A], every window of an image its image's
        a = inputs.get("action")
        return None if a is None else a.repeat_interleave(num_windows, 0)

    def run(self, inputs, meter):
        # frames: [B, T, 3, H, W]; action: [B, A] (conditioned only)
        win, layout = clip_windows(inputs["frames"], self.window)
        context = self._encode_context(win, meter)  # [B*nw, T, N, C]
        with meter("forecast_terminal", split={"fusion": self.forecaster.fusion}):
            forecast = self.forecaster(context, self._window_action(inputs, layout.num_windows))
        return stitch_windows(self._task(forecast, meter), layout)


class DF3StreamingPipeline(DF3Pipeline):
    """DF³ per new frame (context_attention=frame): one encode, the frame's context pass (its terminal-block K/V
    cached), the query pass over the cached K/V of the last T frames + fusion, the task pass."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, {**spec, "context_attention": "frame"}, backbone)
        self.stream = None

    def inputs(self, batch, device):
        H, W = self.image_size
        win, _ = clip_windows(torch.randn(batch, self.num_context, 3, H, W, device=device), self.window)
        with torch.no_grad():
            self.stream = self.forecaster.init_stream()
            for t in range(self.num_context):  # fill the cache (not counted, not timed)
                self.forecaster.stream_push(self.stream, self.backbone.encode(win[:, t]))
        return {"frame": torch.randn(batch, 3, H, W, device=device), **self._action_input(batch, device)}

    def state(self):
        s = self.stream
        return [] if s is None else [*s.frames, *(t for frame in s.kv for kv in frame for t in (kv.k, kv.v))]

    def run(self, inputs, meter):
        # frame: [B, 3, H, W], the newest; action: [B, A] (conditioned only)
        from df3.data.windows import split_windows

        win, layout = split_windows(inputs["frame"], self.window)
        tokens = self._encode(win, meter)  # [B*nw, N, C]
        with meter("context_pass"):
            self.forecaster.stream_push(self.stream, tokens)
        with meter("forecast_terminal", split={"fusion": self.forecaster.fusion}):
            forecast = self.forecaster.forecast_stream(self.stream, self._window_action(inputs, layout.num_windows))
        return stitch_windows(self._task(forecast, meter), layout)


class CopyLastPipeline(_Segmented):
    """Copy-last: encode only the last context frame (all it needs) and read it out as the forecast."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.baselines.copy_last import CopyLast

        self.forecaster = CopyLast()

    def modules(self):
        return [self.backbone, self.segmenter]

    def run(self, inputs, meter):
        win, layout = clip_windows(inputs["frames"][:, -1:], self.window)
        context = self._encode_context(win, meter)  # [B*nw, 1, N, C]
        return stitch_windows(self._task(self.forecaster(context), meter), layout)


class ForesightPipeline(Pipeline):
    """DINO-Foresight-style: multi-layer features of all T frames, PCA, masked transformer, inverse PCA, DPT head."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.baselines.dpt import DPTHead
        from df3.baselines.foresight import ForesightForecaster

        self.forecaster = ForesightForecaster(backbone, self.window, num_context=self.num_context,
                                              **dict(cfg.get("foresight") or {})).eval()
        self.head = DPTHead(backbone.embed_dim, num_layers=len(self.forecaster.layers), num_classes=self.num_classes,
                            patch_size=backbone.patch_size, **dict(cfg.get("dpt") or {})).eval()

    def modules(self):
        return [self.backbone, self.forecaster, self.head]

    def _features(self, images: torch.Tensor, meter: Meter) -> torch.Tensor:
        # images: [M, 3, h, w] -> [M, hw, 4C]
        with meter("embed"):
            tokens = self.backbone.embed(images)
        with meter("backbone_blocks"):
            return self.forecaster.layer_features(tokens, self.grid)

    def _context_features(self, clips: torch.Tensor, meter: Meter) -> torch.Tensor:
        # clips: [M, T, 3, h, w] -> [M, T, hw, 4C], frame by frame as ForesightForecaster.features
        return torch.stack([self._features(clips[:, t], meter) for t in range(clips.shape[1])], 1)

    def _read_out(self, feats: torch.Tensor, layout, meter: Meter) -> torch.Tensor:
        with meter("predictor"):
            pred = self.forecaster(feats)
        with meter("dpt_head"):
            logits = self.head(pred, self.grid, self.window)
        return stitch_windows(logits, layout)

    def run(self, inputs, meter):
        win, layout = clip_windows(inputs["frames"], self.window)
        feats = self._context_features(win, meter)  # [B*nw, T, hw, 4C]
        return self._read_out(feats, layout, meter)


class ForesightCachedPipeline(ForesightPipeline):
    """The baseline given the same streaming advantage: the T-1 earlier frames' features cached, one backbone pass
    per new frame; its predictor still runs over all T+1 frames."""

    def inputs(self, batch, device):
        H, W = self.image_size
        win, _ = clip_windows(torch.randn(batch, self.num_context - 1, 3, H, W, device=device), self.window)
        with torch.no_grad():
            self.cache = self._context_features(win, Meter())
        return {"frame": torch.randn(batch, 3, H, W, device=device)}

    def state(self):
        return [self.cache]

    def run(self, inputs, meter):
        from df3.data.windows import split_windows

        win, layout = split_windows(inputs["frame"], self.window)
        feats = self._features(win, meter)  # [B*nw, hw, 4C]
        return self._read_out(torch.cat([self.cache, feats[:, None]], 1), layout, meter)


PIPELINES: dict[str, type[Pipeline]] = {
    "df3": DF3Pipeline,
    "df3_streaming": DF3StreamingPipeline,
    "copy_last": CopyLastPipeline,
    "foresight": ForesightPipeline,
    "foresight_cached": ForesightCachedPipeline,
}


def selected_methods(cfg: Mapping) -> dict[str, dict]:
    methods = {k: dict(v) for k, v in cfg["methods"].items()}
    only = cfg.get("only")
    if only:
        unknown = [m for m in only if m not in methods]
        if unknown:
            raise ValueError(f"bench.only={list(only)}: unknown methods {unknown}; known: {sorted(methods)}")
        methods = {k: methods[k] for k in only}
    for name, spec in methods.items():
        if spec.get("pipeline") not in PIPELINES:
            raise ValueError(f"bench.methods.{name}.pipeline={spec.get('pipeline')!r}; expected one of {sorted(PIPELINES)}")
    return methods


# What a method may set for itself (bench.methods.<name>.<key>), e.g. a baseline in its own published setting.
SETTING_KEYS = ("backbone", "image_size", "window", "num_context", "segmenter", "foresight", "dpt", "action")


def method_setting(cfg: Mapping, spec: Mapping) -> dict:
    """The preset's config with the method's own setting keys (``SETTING_KEYS``) laid over it."""
    return {**cfg, **{k: spec[k] for k in SETTING_KEYS if k in spec}}


def build_backbone(cfg: Mapping) -> nn.Module:
    from df3.backbone import FrozenViT

    return FrozenViT(**dict(cfg["backbone"]))


def build(cfg: Mapping, names: Iterable[str], device) -> dict[str, Pipeline]:
    """The named pipelines on ``device`` (``meta`` builds without allocating); methods on the same backbone
    share one frozen backbone."""
    methods = selected_methods(cfg)
    torch.manual_seed(int(cfg.get("seed", 0)))
    backbones: dict[str, nn.Module] = {}
    pipes = {}
    with torch.device(device):
        for n in names:
            setting = method_setting(cfg, methods[n])
            key = json.dumps(setting["backbone"], sort_keys=True)
            if key not in backbones:
                backbones[key] = build_backbone(setting)
            try:
                pipes[n] = PIPELINES[methods[n]["pipeline"]](setting, methods[n], backbones[key])
            except ValueError as e:  # e.g. bench.action=fusion on a fusion without a flow branch
                raise ValueError(f"bench.methods.{n}: {e}") from e
    return pipes


def describe_setting(pipe: Pipeline) -> dict:
    """Backbone, input, windows and tokens per frame of one built method (what its cost is measured at)."""
    bb = pipe.backbone
    return {"backbone": bb.name, "image_size": list(pipe.image_size), "window": list(pipe.window),
            "num_windows": math.prod(math.ceil(i / w) for i, w in zip(pipe.image_size, pipe.window)),
            "tokens_per_window": bb.num_tokens(pipe.grid), "num_context": pipe.num_context}


# --------------------------------------------------------------------------------------------------------
# Measures
# --------------------------------------------------------------------------------------------------------


def _unique(tensors: Iterable[torch.Tensor]) -> list[torch.Tensor]:
    seen, out = set(), []
    for t in tensors:
        if id(t) not in seen:
            seen.add(id(t))
            out.append(t)
    return out


def count_params(pipe: Pipeline) -> dict[str, float]:
    params = _unique(p for m in pipe.modules() for p in m.parameters())
    buffers = _unique(b for m in pipe.modules() for b in m.buffers())
    size = sum(t.numel() * t.element_size() for t in params + buffers)
    return {"params_total": sum(p.numel() for p in params),
            "params_trainable": sum(p.numel() for p in params if p.requires_grad),
            "params_mb": size / 2**20}


def count_flops(pipe: Pipeline, batch: int) -> dict[str, float]:
    """GFLOPs per forecast (per image) by stage, on the meta device."""
    inputs = pipe.inputs(batch, "meta")
    meter = Meter(count=True)
    # grad mode on (free on meta): under no_grad a view of a parameter requires grad without a grad_fn, which
    # FlopCounterMode's module tracker cannot hook
    with torch.enable_grad():
        pipe.run(inputs, meter)
    breakdown = {k: v / batch / 1e9 for k, v in meter.flops.items()}
    return {"gflops": sum(breakdown.values()), "flops_breakdown": breakdown}


def count_train_flops(pipe: Pipeline, batch: int) -> dict[str, float] | None:
    """GFLOPs of one training clip (per image) of each of DF³'s two stages, on the meta device; None for a method
    that is not DF³. What the GPU-hour estimates of docs/cluster.md start from.

    stage 1 (segmentation): the frozen encode of one frame + 3x the forward of the EoMT task queries through the
    terminal blocks in training mode (every block's prediction). stage 2 (forecasting): the frozen encode of the
    T context frames and the target + the context rows of the forecast pass (no gradient reaches them) + 3x its
    query rows and the fusion. 3x = forward + a backward of twice the forward, the
    usual rule (an upper bound here: the frozen blocks need input gradients only); FlopCounterMode's own count
    of the backward is not used, it overcounts transposed convolutions. The losses' own FLOPs (the matching
    loss's point sampling, the InfoNCE similarities) are left out.
    """
    if not isinstance(pipe, DF3Pipeline):
        return None
    from torch.utils.flop_counter import FlopCounterMode

    def flops(fn) -> float:
        with FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops() / batch / 1e9

    H, W = pipe.image_size
    win, _ = clip_windows(torch.randn(batch, pipe.num_context + 1, 3, H, W, device="meta"), pipe.window)
    with torch.enable_grad():  # on meta, as count_flops
        tokens, clip = pipe.backbone.encode(win[:, -1]), pipe.backbone.encode_context(win)  # [M, N, C], [M, T+1, N, C]
        pipe.segmenter.train()
        try:
            segmentation = flops(lambda: pipe.segmenter(tokens))
        finally:
            pipe.segmenter.eval()
        action = pipe._window_action(pipe._action_input(batch, "meta"), win.shape[0] // batch)  # [M, A] or None
        forecasting = flops(lambda: pipe.forecaster(clip[:, :-1], action))
        T = pipe.num_context
        context_rows = flops(lambda: pipe.forecaster.context_pass(clip[:, :-1].flatten(1, 2), T,
                                                                  pipe.forecaster.context_attention))
        encode = flops(lambda: pipe.backbone.encode(win[:, -1]))
    # the context rows never see the queries: no gradient flows through them
    return {"segmentation": encode + 3 * segmentation,
            "forecasting": (T + 1) * encode + context_rows + 3 * (forecasting - context_rows)}


def candidate_flops(backbone: nn.Module, forecaster: nn.Module, segmenter: nn.Module, window,
                    ks: Iterable[int] = (1, 2, 4), steps: Iterable[int] = (1, 3), windows: int = 1) -> dict:
    """GFLOPs of imagining K candidate actions for a new frame against one full forecast of it (issue 16,
    docs/actions.md), for an action-conditioned ``forecaster``; the one place df3 counts this.

    A new frame of ``windows`` windows of ``window`` size, the earlier T - 1 frames in the stream already. One full
    forecast at ``s`` steps: the frame's encode and context pass (``context_attention=frame``; nothing in joint
    mode, whose forecast passes the whole window), ``rollout_stream`` of s steps, one read-out (``forecast``: the
    rollout alone). K candidates: the same encode and context pass once, ``forecast_candidates`` (K query passes
    from the shared context as one batch; from step 2 on each candidate's own context pass) and K read-outs.
    ``extra_candidate``: what each candidate beyond the smallest K adds; ``full_forecast_from_scratch``: all T
    frames encoded. FlopCounterMode on the meta device, on meta copies when the parts live elsewhere (on CPU
    tensors the counter misses the fused attention kernel).
    """
    import copy

    from df3.forecaster import ACTION_DIM, flops_of

    if not forecaster.conditioned:
        raise ValueError("candidate_flops: an observation-only forecaster (model.action=off) takes no candidate "
                         "actions; use model.action=queries or fusion (bench.action in df3-bench)")
    ks, steps = sorted({int(k) for k in ks}), sorted({int(s) for s in steps})
    if len(ks) < 2 or ks[0] < 1:
        raise ValueError(f"candidate_flops ks={ks}: expected two or more candidate counts K >= 1")
    if not steps or steps[0] < 1:
        raise ValueError(f"candidate_flops steps={steps}: expected forecast steps >= 1")
    if next(forecaster.parameters()).device.type != "meta":
        backbone, forecaster, segmenter = (m.to("meta") for m in copy.deepcopy((backbone, forecaster, segmenter)))

    def gflops(fn) -> float:
        return flops_of(fn) / 1e9

    fc, T, window = forecaster, forecaster.num_context, tuple(int(v) for v in window)
    frame = torch.zeros(windows, 3, *window, device="meta")
    with torch.enable_grad():  # as count_flops: FlopCounterMode's module tracker needs autograd on
        tokens = backbone.encode(frame)  # [M, N, C]
        stream = fc.init_stream()
        for _ in range(T):  # the stream as a new frame leaves it (not counted)
            fc.stream_push(stream, tokens)
        out = {"encode_frame": gflops(lambda: backbone.encode(frame)),
               "context_pass": gflops(lambda: fc.stream_push(fc.init_stream(), tokens)),
               "readout": gflops(lambda: segmenter.semantic_logits(tokens, window))}
        new_frame = out["encode_frame"] + out["context_pass"]
        for s in steps:
            actions = torch.zeros(windows, 1, s, ACTION_DIM, device="meta")  # [M, 1, steps, A]
            forecast = gflops(lambda s=s, a=actions: fc.rollout_stream(stream, s, a[:, 0]))
            full = new_frame + forecast + out["readout"]
            candidates = {k: new_frame + out["readout"] * k
                          + gflops(lambda k=k, a=actions: fc.forecast_candidates(stream, a.expand(-1, k, -1, -1)))
                          for k in ks}
            extra = (candidates[ks[-1]] - candidates[ks[0]]) / (ks[-1] - ks[0])
            out[f"t+{s}"] = {"forecast": forecast, "full_forecast": full,
                             "full_forecast_from_scratch": T * new_frame + forecast + out["readout"],
                             "candidates": candidates, "extra_candidate": extra, "extra_share": extra / full}
    return out


def count_candidate_flops(pipe: Pipeline, cfg: Mapping) -> dict | None:
    """``candidate_flops`` of an action-conditioned DF³ method, per image (all its windows) at the preset's
    ``candidates`` (K and forecast steps); None for any other method."""
    if not isinstance(pipe, DF3Pipeline) or not pipe.forecaster.conditioned:
        return None
    spec = dict(cfg.get("candidates") or {})
    unknown = sorted(set(spec) - {"ks", "steps"})
    if unknown:
        raise ValueError(f"bench.candidates has unknown keys {unknown}; expected ks (candidate counts K) and steps")
    windows = describe_setting(pipe)["num_windows"]
    return {"action": pipe.forecaster.action,
            **candidate_flops(pipe.backbone, pipe.forecaster, pipe.segmenter, pipe.window, windows=windows, **spec)}


def candidate_table(rows: Mapping[str, Mapping]) -> list[str]:
    """Markdown rows of ``candidate_flops`` results ({name: result}), one per name and horizon."""
    ks = sorted({int(k) for r in rows.values() for h, v in r.items() if h.startswith("t+") for k in v["candidates"]})
    lines = ["| Method | horizon | one full forecast | " + " | ".join(f"K={k}" for k in ks)
             + " | each extra candidate | extra / full |", "|---|---|---|" + "---|" * len(ks) + "---|---|"]
    for name, r in rows.items():
        for h, v in r.items():
            if h.startswith("t+"):
                cells = [_gflops(v["candidates"][k]) if k in v["candidates"] else "–" for k in ks]
                lines.append(f"| {name} | {h} | {_gflops(v['full_forecast'])} | " + " | ".join(cells)
                             + f" | {_gflops(v['extra_candidate'])} | {100 * v['extra_share']:.0f} % |")
    return lines


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    pos = (len(s) - 1) * q
    lo, hi = math.floor(pos), math.ceil(pos)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def measure_latency(pipes: Mapping[str, Pipeline], batch: int, device: torch.device, repeats: int,
                    warmup: int) -> dict[str, dict[str, float]]:
    """Round-robin over the methods, ``warmup`` untimed rounds then ``repeats`` timed ones. ms per forecast call."""
    inputs = {n: p.inputs(batch, device) for n, p in pipes.items()}
    times: dict[str, list[float]] = {n: [] for n in pipes}
    with torch.inference_mode():
        for r in range(warmup + repeats):
            for n, p in pipes.items():
                _sync(device)
                t0 = time.perf_counter()
                p.run(inputs[n], Meter())
                _sync(device)
                if r >= warmup:
                    times[n].append((time.perf_counter() - t0) * 1e3)
    return {n: {"latency_ms": statistics.median(t),
                "latency_spread_ms": _percentile(t, 0.75) - _percentile(t, 0.25),
                "latency_p10_ms": _percentile(t, 0.10), "latency_p90_ms": _percentile(t, 0.90),
                "latency_repeats": len(t)} for n, t in times.items()}


def _resident_bytes(pipe: Pipeline, inputs: Mapping[str, torch.Tensor]) -> int:
    tensors = _unique([t for m in pipe.modules() for t in (*m.parameters(), *m.buffers())]
                      + list(inputs.values()) + list(pipe.state()))
    return sum(t.numel() * t.element_size() for t in tensors)


def measure_cuda_memory(pipes: Mapping[str, Pipeline], batch: int, device: torch.device) -> dict[str, float]:
    out = {}
    with torch.inference_mode():
        for n, p in pipes.items():
            inputs = p.inputs(batch, device)
            p.run(inputs, Meter())  # warm-up: kernels, workspaces
            torch.cuda.synchronize(device)
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
            before = torch.cuda.memory_allocated(device)
            p.run(inputs, Meter())
            torch.cuda.synchronize(device)
            extra = torch.cuda.max_memory_allocated(device) - before
            out[n] = (extra + _resident_bytes(p, inputs)) / 2**20
    return out


def _proc_status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_child(cfg: Mapping, name: str) -> dict:
    """In a fresh process: the peak RSS of one method's forward above the RSS before building it, file-backed
    pages (library code mapped in on first use) left out (``MEMORY_MEASURE``)."""
    import resource

    build(cfg, [name], "meta")  # imports everything the method needs, allocates nothing
    rss0, file0 = _proc_status_kb("VmRSS"), _proc_status_kb("RssFile")
    if rss0 is None or file0 is None:
        rss0, file0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, 0
    pipe = build(cfg, [name], "cpu")[name]
    inputs = pipe.inputs(int(cfg.get("batch_size", 1)), torch.device("cpu"))
    warmup = int(cfg.get("memory_warmup", 1))
    with torch.inference_mode():
        for _ in range(warmup):
            pipe.run(inputs, Meter())
        reset = _reset_peak_rss() and _proc_status_kb("VmHWM") is not None
        pipe.run(inputs, Meter())
    if reset:
        peak, files = _proc_status_kb("VmHWM"), _proc_status_kb("RssFile") - file0
    else:
        peak, files = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, 0
    return {"peak_mem_mb": (peak - rss0 - files) / 1024,
            "memory_measure": MEMORY_MEASURE["cpu" if reset else "cpu_fallback"].format(warmup=warmup)}


# What a peak-RSS child has imported before its baseline RSS is read (a name that fails to import is skipped).
CHILD_PRELOAD = ["df3.bench", "df3.backbone", "df3.segmenter", "df3.forecaster", "df3.baselines"]


class _StageMeter(Meter):
    """Only names the stage in progress (for ``peak_heap_child``)."""

    def __init__(self):
        super().__init__()
        self.stage = "other"

    @contextmanager
    def __call__(self, stage: str, split: Mapping[str, nn.Module] | None = None):
        outer, self.stage = self.stage, stage
        try:
            yield
        finally:
            self.stage = outer


def peak_heap_child(cfg: Mapping, name: str) -> dict:
    """In a fresh process: where one method's working memory goes. The peak live CPU heap (glibc mallinfo2, read
    after every tensor op) during each stage of a forward, above the heap before building the method; ``resident``
    is the heap once weights, inputs and state are in place. Live bytes, not RSS: what the allocator keeps after
    freeing is not in it. None without glibc."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from df3.heap import glibc_live_heap  # torch-free helper; this module imports df3 lazily

    live = glibc_live_heap()
    if live is None:
        return {"peak_heap_by_stage": None}
    build(cfg, [name], "meta")
    base = live()
    pipe = build(cfg, [name], "cpu")[name]
    inputs = pipe.inputs(int(cfg.get("batch_size", 1)), torch.device("cpu"))
    meter, peaks = _StageMeter(), {"resident": live() - base}

    class Probe(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            peaks[meter.stage] = max(peaks.get(meter.stage, 0), live() - base)
            return out

    with torch.inference_mode(), Probe():
        pipe.run(inputs, meter)
    return {"peak_heap_by_stage": {k: v / 2**20 for k, v in peaks.items()}}


def in_fresh_processes(child, cfg: Mapping, names: Iterable[str], jobs: int = 1) -> dict[str, dict]:
    """``child(cfg, name)`` for each method in a fresh process of its own, ``jobs`` at a time.

    The processes are forked from a forkserver that has only imported df3 (no tensor op has run there), so each
    starts clean without paying the imports again.
    """
    import multiprocessing as mp

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(CHILD_PRELOAD)
    names = list(names)
    with ctx.Pool(processes=max(1, min(int(jobs), len(names))), maxtasksperchild=1) as pool:
        return dict(zip(names, pool.starmap(child, [(dict(cfg), n) for n in names], chunksize=1)))


def measure_cpu_memory(cfg: Mapping, names: Iterable[str], jobs: int = 1) -> tuple[dict[str, float], str]:
    """Peak RSS of each method in a fresh process of its own (``peak_rss_child``), ``jobs`` at a time;
    ``python -m df3.bench --peak-rss METHOD`` is the same measurement from the shell."""
    results = in_fresh_processes(peak_rss_child, cfg, names, jobs)
    measures = {r["memory_measure"] for r in results.values()}
    return {n: r["peak_mem_mb"] for n, r in results.items()}, " / ".join(sorted(measures))


# --------------------------------------------------------------------------------------------------------
# The benchmark
# --------------------------------------------------------------------------------------------------------


def describe_device(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"cpu: {model} ({torch.get_num_threads()} threads)"


def _ratio(value, base):
    return None if value is None or not base else value / base


def run_bench(cfg: Mapping, output: str | Path | None = None, echo: bool = True) -> dict:
    """Measure every selected method; write ``bench.json`` (or ``output``) and ``bench.md`` next to it."""
    measures = list(cfg.get("measure") or MEASURES)
    bad = [m for m in measures if m not in MEASURES]
    if bad:
        raise ValueError(f"bench.measure={measures}: unknown {bad}; expected a subset of {list(MEASURES)}")
    names = list(selected_methods(cfg))
    batch = int(cfg.get("batch_size", 1))
    device = resolve_device(str(cfg.get("device", "auto")))
    results: dict[str, dict] = {n: {"pipeline": selected_methods(cfg)[n]["pipeline"]} for n in names}

    tf32 = bool(cfg.get("tf32", False))
    if device.type == "cuda":
        torch.set_float32_matmul_precision("high" if tf32 else "highest")
    meta = build(cfg, names, "meta")
    for n, p in meta.items():
        results[n]["setting"] = describe_setting(p)
    if "flops" in measures or "params" in measures:
        for n, p in meta.items():
            if "params" in measures:
                results[n].update(count_params(p))
            if "flops" in measures:
                results[n].update(count_flops(p, batch))
    if "train_flops" in measures:
        for n, p in meta.items():
            results[n]["train_gflops"] = count_train_flops(p, batch)
    if "flops" in measures:
        for n, p in meta.items():
            candidates = count_candidate_flops(p, cfg)
            if candidates is not None:
                results[n]["candidate_actions"] = candidates
    del meta
    memory_measure = None
    if "latency" in measures or ("memory" in measures and device.type == "cuda"):
        pipes = build(cfg, names, device)
        if "latency" in measures:
            for n, r in measure_latency(pipes, batch, device, int(cfg["repeats"]), int(cfg["warmup"])).items():
                results[n].update(r)
        if "memory" in measures and device.type == "cuda":
            for n, mb in measure_cuda_memory(pipes, batch, device).items():
                results[n]["peak_mem_mb"] = mb
            memory_measure = MEMORY_MEASURE["cuda"]
        del pipes
    if "memory_stages" in measures:
        for n, r in in_fresh_processes(peak_heap_child, dict(cfg), names, int(cfg.get("memory_jobs", 1))).items():
            results[n].update(r)
    if "memory" in measures and device.type != "cuda":
        mem, memory_measure = measure_cpu_memory(dict(cfg), names, int(cfg.get("memory_jobs", 1)))
        for n, mb in mem.items():
            results[n]["peak_mem_mb"] = mb

    for r in results.values():
        for key in ("gflops", "params_total", "params_trainable", "params_mb", "latency_ms", "latency_spread_ms",
                    "peak_mem_mb", "flops_breakdown"):
            r.setdefault(key, None)
    bases = cfg.get("ratios_vs", "foresight")
    bases = [bases] if isinstance(bases, str) else list(bases)
    comparisons = {}
    for base_name in bases:
        if base_name not in results:
            continue
        base = results[base_name]
        comparisons[base_name] = {n: {"gflops": _ratio(r["gflops"], base["gflops"]),
                                      "params": _ratio(r["params_total"], base["params_total"]),
                                      "latency": _ratio(r["latency_ms"], base["latency_ms"]),
                                      "peak_mem": _ratio(r["peak_mem_mb"], base["peak_mem_mb"])}
                                  for n, r in results.items()}
    base_name = bases[0]
    ratios = comparisons.get(base_name, {})
    targets = {}
    for key, t in (cfg.get("targets") or {}).items():
        vs = t.get("vs", base_name)
        ratio = comparisons.get(vs, {}).get(t["method"], {}).get(t["metric"])
        targets[key] = {"method": t["method"], "metric": t["metric"], "vs": vs, "max": t["max"],
                        "paper": t.get("paper"), "ratio": ratio, "met": None if ratio is None else bool(ratio <= t["max"])}
    report = {"device": describe_device(device), "preset": cfg.get("preset"), "batch_size": batch,
              "image_size": list(cfg["image_size"]), "window": list(cfg.get("window") or cfg["image_size"]),
              "num_context": int(cfg["num_context"]), "measures": measures, "methods": results,
              "ratios_vs": base_name, "ratios": ratios, "comparisons": comparisons, "targets": targets,
              "targets_preset": cfg.get("targets_preset"), "memory_measure": memory_measure,
              "compile": cfg.get("compile", False), "tf32": tf32 if device.type == "cuda" else None,
              "flops_note": "FlopCounterMode on the meta device; 2 FLOPs per multiply-add; per image"}
    if output is not None:
        path = Path(output)
        path = path / "bench.json" if path.suffix != ".json" else path
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2))
        path.with_suffix(".md").write_text(markdown(report))
        report["output"] = str(path)
    if echo:
        print(markdown(report))
        if output is not None:
            print(f"wrote {report['output']} and {Path(report['output']).with_suffix('.md')}")
    return report


# --------------------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------------------


def _cell(value, ratio, fmt: str, spread=None) -> str:
    if value is None:
        return "–"
    text = format(value, fmt) + ("" if spread is None else f" ±{format(spread / 2, fmt)}")
    return text if ratio is None else f"{text} (×{ratio:.2f})"


def _gflops(v: float) -> str:
    return f"{v:.1f}" if v >= 10 else f"{v:.3g}"


def _setting(s: Mapping) -> str:
    win = "one window" if s["num_windows"] == 1 else f"{s['num_windows']} windows of {s['window'][0]}x{s['window'][1]}"
    return (f"{s['backbone']}, {s['image_size'][0]}x{s['image_size'][1]} as {win}, {s['tokens_per_window']} tokens "
            f"per window and frame, T={s['num_context']}")


def markdown(report: Mapping) -> str:
    """The paper's efficiency columns, one table per baseline of ``ratios_vs`` with each method's ratio to it;
    then the methods' settings where they differ, stages and targets."""
    comparisons = report.get("comparisons") or {report["ratios_vs"]: report["ratios"]}
    lines = [f"# df3-bench: preset `{report['preset']}` on {report['device']}", "",
             f"Input {report['image_size'][0]}x{report['image_size'][1]} as {report['window'][0]}x"
             f"{report['window'][1]} windows, T={report['num_context']} context frames, batch {report['batch_size']}"
             + (", torch.compile on the terminal-block passes" if report.get("compile") else "")
             + (", TF32 matmuls" if report.get("tf32") else "") + ".", ""]
    for base, ratios in comparisons.items():
        lines += [f"Ratios (×) are to `{base}`:", "",
                  "| Method | GFLOPs ↓ | Latency (ms) ↓ | Memory (MB) ↓ | Params (M) ↓ | Trainable (M) |",
                  "|---|---|---|---|---|---|"]
        for n, r in report["methods"].items():
            q = ratios.get(n, {})
            lat = _cell(r["latency_ms"], q.get("latency"), ".1f", r.get("latency_spread_ms"))
            params = None if r["params_total"] is None else r["params_total"] / 1e6
            train = "–" if r["params_trainable"] is None else f"{r['params_trainable'] / 1e6:.2f}"
            lines.append(f"| {n} | {_cell(r['gflops'], q.get('gflops'), '.1f')} | {lat} | "
                         f"{_cell(r['peak_mem_mb'], q.get('peak_mem'), '.0f')} | "
                         f"{_cell(params, q.get('params'), '.1f')} | {train} |")
        lines.append("")
    lines += ["Latency: median ± half the interquartile range. "
              f"Memory: {report['memory_measure'] or 'not measured'}. "
              "Params: every parameter needed to forecast and read out, the frozen backbone once.", ""]
    settings = {n: r["setting"] for n, r in report["methods"].items() if r.get("setting")}
    if len({json.dumps(s, sort_keys=True) for s in settings.values()}) > 1:
        lines += ["Settings:", ""] + [f"- {n}: {_setting(s)}" for n, s in settings.items()] + [""]
    found = {s for r in report["methods"].values() for s in (r.get("flops_breakdown") or {})}
    stages = [s for s in STAGES if s in found] + sorted(found - set(STAGES))
    if stages:
        lines += ["GFLOPs by stage:", "", "| Method | " + " | ".join(stages) + " |",
                  "|---|" + "---|" * len(stages)]
        for n, r in report["methods"].items():
            b = r.get("flops_breakdown") or {}
            lines.append(f"| {n} | " + " | ".join(_gflops(b[s]) if s in b else "–" for s in stages) + " |")
        lines.append("")
    heap = {n: r["peak_heap_by_stage"] for n, r in report["methods"].items() if r.get("peak_heap_by_stage")}
    if heap:
        cols = ["resident"] + [s for s in (*STAGES, "other") if any(s in h for h in heap.values())]
        lines += ["Peak live CPU heap by stage (MiB above the start; resident = weights + inputs + state; "
                  "glibc mallinfo2 after every op):", "", "| Method | " + " | ".join(cols) + " |",
                  "|---|" + "---|" * len(cols)]
        lines += [f"| {n} | " + " | ".join(f"{h[c]:.0f}" if c in h else "–" for c in cols) + " |"
                  for n, h in heap.items()]
        lines.append("")
    cands = {n: r["candidate_actions"] for n, r in report["methods"].items() if r.get("candidate_actions")}
    if cands:
        actions = ", ".join(sorted({c["action"] for c in cands.values()}))
        lines += [f"Candidate actions (model.action={actions}; GFLOPs per new frame, the earlier T-1 frames in the "
                  "stream; K candidates from one shared context: forecast_candidates + K read-outs):", "",
                  *candidate_table(cands), ""]
    train = {n: r["train_gflops"] for n, r in report["methods"].items() if r.get("train_gflops")}
    if train:
        lines += ["Training GFLOPs per clip (frozen passes once, 3x the differentiated ones; losses left out):", "",
                  "| Method | stage 1 (segmentation) | stage 2 (forecasting) |", "|---|---|---|"]
        lines += [f"| {n} | {t['segmentation']:.1f} | {t['forecasting']:.1f} |" for n, t in train.items()]
        lines.append("")
    if report["targets"]:
        where = report.get("targets_preset")
        note = f" (targets are set for bench={where})" if where and where != report["preset"] else ""
        lines += [f"Targets{note}:", ""]
        for key, t in report["targets"].items():
            if t["ratio"] is None:
                verdict = "not measured"
            else:
                verdict = f"{t['ratio']:.3f} <= {t['max']}: " + ("met" if t["met"] else "MISSED")
            paper = "" if t.get("paper") is None else f" (paper: {t['paper']})"
            lines.append(f"- {key} ({t['method']} / {t.get('vs', report['ratios_vs'])} {t['metric']}): {verdict}{paper}")
        lines.append("")
    return "\n".join(lines)


def _main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m df3.bench",
                                     description="df3-bench internals; run the benchmark with `df3-bench`.")
    parser.add_argument("--peak-rss", metavar="METHOD", required=True, help="measure one method's peak RSS")
    parser.add_argument("--config", required=True, help="the resolved bench config (bench.json's inputs) as JSON")
    args = parser.parse_args(argv)
    cfg = json.loads(Path(args.config).read_text())
    print(json.dumps(peak_rss_child(cfg, args.peak_rss)))


if __name__ == "__main__":
    _main()
