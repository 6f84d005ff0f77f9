"""df3-bench's pipelines: one class per kind of method, from context frames to the next frame's per-pixel class
logits (windows cut and stitched as in evaluation), timed and FLOP-counted by named stage through ``StageMeter``.
A method with ``dense: [depth, normals]`` also reads the forecast as depth and normals: DF³ and copy-last through
df3's read-out (one more pass of the terminal blocks, then a linear head per task), the DINO-Foresight-style
baseline through a DPT head per task, as DINO-Foresight does."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from contextlib import contextmanager

import torch
from torch import nn

from df3.data.cityscapes import NUM_CLASSES
from df3.data.vehicle import ACTION_DIM
from df3.data.windows import clip_windows, split_windows, stitch_windows

STAGES = ("embed", "context_blocks", "context_pass", "forecast_terminal", "fusion", "task",  # DF³, copy-last
          "backbone_blocks", "predictor", "dpt_head",  # the DINO-Foresight-style baseline
          "dense_readout", "depth_head", "normals_head")  # ``dense``: the read-outs' heads, and the rest of them


class StageMeter:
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


class Pipeline:
    """One method: its modules (built on the current default device), its inputs, one forecast."""

    def __init__(self, cfg: Mapping, spec: Mapping, backbone: nn.Module):
        self.cfg, self.spec, self.backbone = cfg, spec, backbone
        self.image_size = tuple(int(v) for v in cfg["image_size"])
        self.window = tuple(int(v) for v in (cfg["window"] or self.image_size))
        self.grid = backbone.grid_size(self.window)
        self.num_context = int(cfg["num_context"])
        self.num_classes = NUM_CLASSES  # the label set (df3.data.cityscapes)
        self.window_batch = window_batch(cfg)
        self.dense = tuple(spec.get("dense") or ())  # depth, normals: read out of the forecast too
        self.dense_outputs: dict[str, torch.Tensor] = {}  # the last window chunk's, for inspection

    def modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def inputs(self, batch: int, device) -> dict[str, torch.Tensor]:
        """Context frames [B, T, 3, H, W] at the full image size (random: cost does not depend on content)."""
        H, W = self.image_size
        return {"frames": torch.randn(batch, self.num_context, 3, H, W, device=device)}

    def state(self) -> list[torch.Tensor]:
        """Tensors a method keeps between forecasts (a streaming cache), for resident-memory accounting."""
        return []

    def run(self, inputs: Mapping[str, torch.Tensor], meter: StageMeter) -> torch.Tensor:
        """One forecast -> class logits [B, K, H, W]."""
        raise NotImplementedError

    def _by_windows(self, fn, *tensors):
        """``fn`` over chunks of ``bench.window_batch`` windows (None: all at once), outputs concatenated, so the
        working memory is one chunk's. tensors: [B*nw, ...] batch-major, None passed through -> [B*nw, ...]."""
        n = tensors[0].shape[0]
        step = self.window_batch or n
        outs = [fn(*(None if t is None else t[i:i + step] for t in tensors)) for i in range(0, n, step)]
        return outs[0] if len(outs) == 1 else torch.cat(outs)

    def _encode(self, images: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # images: [M, 3, h, w] -> L1 tokens [M, N, C]
        bb = self.backbone
        with meter("embed"):
            tokens = bb.embed(images)
        with meter("context_blocks"):
            return bb.run_blocks(bb.context_blocks, tokens, self.grid)

    def _encode_context(self, clips: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # clips: [M, T, 3, h, w] -> context [M, T, N, C], frame by frame as FrozenViT.encode_context
        return torch.stack([self._encode(clips[:, t], meter) for t in range(clips.shape[1])], 1)


class EoMTReadOutPipeline(Pipeline):
    """Read-out by EoMT task queries through the terminal blocks (DF³ and copy-last)."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        seg = dict(cfg["segmenter"] or {})
        from df3.segmenter import EoMTSegmenter  # lazy: df3.bench imports torch only
        self.segmenter = EoMTSegmenter(backbone, self.window, num_classes=self.num_classes, **seg).eval()
        self.readout = None
        if self.dense:
            from df3.dense_readout import DenseReadout  # lazy: df3.bench imports torch only
            self.readout = DenseReadout(backbone, self.window, tasks=self.dense).eval()

    def read_outs(self) -> list[nn.Module]:
        return [self.segmenter] + ([self.readout] if self.readout is not None else [])

    def _task(self, tokens: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # tokens: [M, N, C] -> logits [M, K, h, w] (and, with ``dense``, depth and normals in dense_outputs)
        with meter("task"):
            logits = self.segmenter.semantic_logits(tokens, self.window)
        if self.readout is not None:
            heads = {f"{t}_head": self.readout.heads[t] for t in self.readout.tasks}
            with meter("dense_readout", split=heads):
                self.dense_outputs = self.readout(tokens)
        return logits


BENCH_ACTIONS = ("off", "flow")  # bench.action: the paper's forecaster, or the action-conditioned one


def forecaster_class(action: str):
    """The forecaster class of ``bench.action``."""
    from df3.actions.forecaster import ActionConditionedForecaster  # lazy: df3.bench imports torch only
    from df3.forecaster import DF3Forecaster  # lazy: df3.bench imports torch only

    return {"off": DF3Forecaster, "flow": ActionConditionedForecaster}[action]


def is_conditioned(forecaster) -> bool:
    from df3.actions.forecaster import is_conditioned  # lazy: df3.bench imports torch only

    return is_conditioned(forecaster)


class DF3Pipeline(EoMTReadOutPipeline):
    """DF³: encode all T context frames, forecast L1 tokens inside the terminal blocks + fusion, task pass.
    With ``bench.action=flow`` it is the action extension's forecaster, and the forecast takes the step's action
    (zeros: the cost does not depend on it)."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        fusions = cfg["fusions"] or {}
        name = spec.get("fusion", "warp_xcorr")
        if name not in fusions:
            raise ValueError(f"bench method fusion={name!r} is not in bench.fusions ({sorted(fusions)})")
        action = "off" if cfg["action"] in (None, False) else str(cfg["action"])
        if action not in BENCH_ACTIONS:
            raise ValueError(f"bench.action={cfg['action']!r}; expected one of {list(BENCH_ACTIONS)} (off: the "
                             "paper's forecaster; flow: the action-conditioned one, df3.actions.forecaster)")
        self.forecaster = forecaster_class(action)(backbone, self.window, num_context=self.num_context,
                                                    fusion=dict(fusions[name]),
                                                    context_attention=spec.get("context_attention", "joint"),
                                                    compile=cfg["compile"]).eval()

    def modules(self):
        return [self.backbone, self.forecaster, *self.read_outs()]

    def inputs(self, batch, device):
        return {**super().inputs(batch, device), **self._action_input(batch, device)}

    def _action_input(self, batch: int, device) -> dict[str, torch.Tensor]:
        """The commanded motion of the step, action [B, A], when the forecaster is conditioned."""
        return {"action": torch.zeros(batch, ACTION_DIM, device=device)} if is_conditioned(self.forecaster) else {}

    @staticmethod
    def _window_action(inputs, num_windows: int) -> torch.Tensor | None:
        # action: [B, A] -> [B*nw, A], every window of an image its image's
        a = inputs.get("action")
        return None if a is None else a.repeat_interleave(num_windows, 0)

    def run(self, inputs, meter):
        # frames: [B, T, 3, H, W]; action: [B, A] (conditioned only)
        win, layout = clip_windows(inputs["frames"], self.window)

        def forecast(clips, action):  # clips: [M, T, 3, h, w], action: [M, A] or None -> logits [M, K, h, w]
            context = self._encode_context(clips, meter)  # [M, T, N, C]
            with meter("forecast_terminal", split={"fusion": self.forecaster.fusion}):
                tokens = self.forecaster(context, **({} if action is None else {"action": action}))
            return self._task(tokens, meter)

        return stitch_windows(self._by_windows(forecast, win, self._window_action(inputs, layout.num_windows)), layout)


class DF3StreamingPipeline(DF3Pipeline):
    """DF³ per new frame (context_attention=frame): one encode, the frame's context pass (its terminal-block K/V
    cached), the query pass over the cached K/V of the last T frames + fusion, the task pass.
    (With ``bench.window_batch`` each chunk of windows is its own stream.)"""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, {**spec, "context_attention": "frame"}, backbone)
        self.streams = []

    def inputs(self, batch, device):
        H, W = self.image_size
        win, _ = clip_windows(torch.randn(batch, self.num_context, 3, H, W, device=device), self.window)
        step = self.window_batch or win.shape[0]
        self.streams = []
        with torch.no_grad():
            for i in range(0, win.shape[0], step):  # fill the caches (not counted, not timed)
                stream = self.forecaster.init_stream()
                for t in range(self.num_context):
                    self.forecaster.stream_push(stream, self.backbone.encode(win[i:i + step, t]))
                self.streams.append(stream)
        return {"frame": torch.randn(batch, 3, H, W, device=device), **self._action_input(batch, device)}

    def state(self):
        return [t for s in self.streams
                for t in (*s.frames, *(x for frame in s.kv for kv in frame for x in (kv.k, kv.v)))]

    def run(self, inputs, meter):
        # frame: [B, 3, H, W], the newest; action: [B, A] (conditioned only)
        win, layout = split_windows(inputs["frame"], self.window)
        streams = iter(self.streams)

        def forecast(images, action):  # images: [M, 3, h, w] (one chunk, its own stream) -> logits [M, K, h, w]
            stream = next(streams)
            tokens = self._encode(images, meter)  # [M, N, C]
            with meter("context_pass"):
                self.forecaster.stream_push(stream, tokens)
            with meter("forecast_terminal", split={"fusion": self.forecaster.fusion}):
                out = self.forecaster.forecast_stream(stream, **({} if action is None else {"action": action}))
            return self._task(out, meter)

        return stitch_windows(self._by_windows(forecast, win, self._window_action(inputs, layout.num_windows)), layout)


class CopyLastPipeline(EoMTReadOutPipeline):
    """Copy-last: encode only the last context frame (all it needs) and read it out as the forecast."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.baselines.copy_last import CopyLast  # lazy: df3.bench imports torch only
        self.forecaster = CopyLast()

    def modules(self):
        return [self.backbone, *self.read_outs()]

    def run(self, inputs, meter):
        win, layout = clip_windows(inputs["frames"][:, -1:], self.window)

        def forecast(clips):  # clips: [M, 1, 3, h, w] -> logits [M, K, h, w]
            return self._task(self.forecaster(self._encode_context(clips, meter)), meter)

        return stitch_windows(self._by_windows(forecast, win), layout)


class ForesightPipeline(Pipeline):
    """DINO-Foresight-style: multi-layer features of all T frames, PCA, masked transformer, inverse PCA, DPT head."""

    def __init__(self, cfg, spec, backbone):
        super().__init__(cfg, spec, backbone)
        from df3.baselines.foresight import ForesightForecaster  # lazy: df3.bench imports torch only
        self.forecaster = ForesightForecaster(backbone, self.window, num_context=self.num_context,
                                              **dict(cfg["foresight"] or {})).eval()
        from df3.baselines.dpt import DPTHead  # lazy: df3.bench imports torch only
        self.head = DPTHead(backbone.embed_dim, num_layers=len(self.forecaster.layers), num_classes=self.num_classes,
                            patch_size=backbone.patch_size, **dict(cfg["dpt"] or {})).eval()
        self.dense_heads = None
        if self.dense:
            from df3.baselines.dpt import DenseHeads  # lazy: df3.bench imports torch only
            self.dense_heads = DenseHeads(backbone, len(self.forecaster.layers), cfg["dpt"], self.dense).eval()

    def modules(self):
        return [self.backbone, self.forecaster, self.head] + ([self.dense_heads] if self.dense_heads else [])

    def _features(self, images: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # images: [M, 3, h, w] -> [M, hw, 4C]
        with meter("embed"):
            tokens = self.backbone.embed(images)
        with meter("backbone_blocks"):
            return self.forecaster.layer_features(tokens, self.grid)

    def _context_features(self, clips: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # clips: [M, T, 3, h, w] -> [M, T, hw, 4C], frame by frame as ForesightForecaster.features
        return torch.stack([self._features(clips[:, t], meter) for t in range(clips.shape[1])], 1)

    def _read_out(self, feats: torch.Tensor, meter: StageMeter) -> torch.Tensor:
        # feats: [M, T, hw, 4C] -> logits [M, K, h, w]
        with meter("predictor"):
            pred = self.forecaster(feats)
        with meter("dpt_head"):
            logits = self.head(pred, self.grid, self.window)
        if self.dense_heads is not None:  # one DPT head per task, on the same forecast
            heads = {f"{t}_head": self.dense_heads.heads[t] for t in self.dense_heads.tasks}
            with meter("dense_readout", split=heads):
                self.dense_outputs = self.dense_heads(pred, self.grid, self.window)
        return logits

    def run(self, inputs, meter):
        win, layout = clip_windows(inputs["frames"], self.window)

        def forecast(clips):  # clips: [M, T, 3, h, w] -> logits [M, K, h, w]
            return self._read_out(self._context_features(clips, meter), meter)

        return stitch_windows(self._by_windows(forecast, win), layout)


class ForesightCachedPipeline(ForesightPipeline):
    """The baseline given the same streaming advantage: the T-1 earlier frames' features cached, one backbone pass
    per new frame; its predictor still runs over all T+1 frames."""

    def inputs(self, batch, device):
        H, W = self.image_size
        win, _ = clip_windows(torch.randn(batch, self.num_context - 1, 3, H, W, device=device), self.window)
        with torch.no_grad():
            self.cache = self._context_features(win, StageMeter())
        return {"frame": torch.randn(batch, 3, H, W, device=device)}

    def state(self):
        return [self.cache]

    def run(self, inputs, meter):
        win, layout = split_windows(inputs["frame"], self.window)

        def forecast(images, cache):  # images: [M, 3, h, w], cache: [M, T-1, hw, 4C] -> logits [M, K, h, w]
            return self._read_out(torch.cat([cache, self._features(images, meter)[:, None]], 1), meter)

        return stitch_windows(self._by_windows(forecast, win, self.cache), layout)


PIPELINES: dict[str, type[Pipeline]] = {
    "df3": DF3Pipeline,
    "df3_streaming": DF3StreamingPipeline,
    "copy_last": CopyLastPipeline,
    "foresight": ForesightPipeline,
    "foresight_cached": ForesightCachedPipeline,
}


def window_batch(cfg: Mapping) -> int | None:
    """``bench.window_batch``: windows per pass through the whole method (None: all of them at once)."""
    value = cfg.get("window_batch")
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise ValueError(f"bench.window_batch={value!r}; expected null (all windows at once) or a positive int")
    return value


def selected_methods(cfg: Mapping) -> dict[str, dict]:
    methods = {k: dict(v) for k, v in cfg["methods"].items()}
    only = cfg["only"]
    if only:
        unknown = [m for m in only if m not in methods]
        if unknown:
            raise ValueError(f"bench.only={list(only)}: unknown methods {unknown}; known: {sorted(methods)}")
        methods = {k: methods[k] for k in only}
    for name, spec in methods.items():
        if spec.get("pipeline") not in PIPELINES:
            raise ValueError(f"bench.methods.{name}.pipeline={spec.get('pipeline')!r}; "
                             f"expected one of {sorted(PIPELINES)}")
    return methods


# What a method may set for itself (bench.methods.<name>.<key>), e.g. a baseline in its own published setting.
SETTING_KEYS = ("backbone", "image_size", "window", "num_context", "segmenter", "foresight", "dpt", "action")


def method_setting(cfg: Mapping, spec: Mapping) -> dict:
    """The preset's config with the method's own setting keys (``SETTING_KEYS``) laid over it."""
    return {**cfg, **{k: spec[k] for k in SETTING_KEYS if k in spec}}


def build_backbone(cfg: Mapping) -> nn.Module:
    from df3.backbone import FrozenViT  # lazy: df3.bench imports torch only
    return FrozenViT(**dict(cfg["backbone"]))


def build(cfg: Mapping, names: Iterable[str], device) -> dict[str, Pipeline]:
    """The named pipelines on ``device`` (``meta`` builds without allocating); methods on the same backbone
    share one frozen backbone."""
    methods = selected_methods(cfg)
    torch.manual_seed(int(cfg["seed"]))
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
            except ValueError as e:  # e.g. bench.action=flow on a fusion without a warp branch
                raise ValueError(f"bench.methods.{n}: {e}") from e
    return pipes


def describe_setting(pipe: Pipeline) -> dict:
    """Backbone, input, windows and tokens per frame of one built method (what its cost is measured at)."""
    bb = pipe.backbone
    return {"backbone": bb.name, "image_size": list(pipe.image_size), "window": list(pipe.window),
            "num_windows": math.prod(math.ceil(i / w) for i, w in zip(pipe.image_size, pipe.window)),
            "tokens_per_window": bb.num_tokens(pipe.grid), "num_context": pipe.num_context}
