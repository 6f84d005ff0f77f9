"""DF³ in a perception loop: one camera frame in; its segmentation, the forecasts at t+1 / t+3 and theirs out.

Each frame is encoded once (every window of it, folded into the batch: the stream state holds [B * nw, N, C])
and pushed into the forecaster's stream (``DF3Forecaster.stream_push``; with ``context_attention=frame`` the
terminal-block keys/values of each frame are cached too). t+1 is ``forecast_stream``; later horizons roll out on
a copy of the stream's context, exactly as ``DF3Forecaster.rollout`` does, so the stream itself only ever holds
true frames. Until T frames have arrived there is no forecast: a result says it is warming up instead.

An action-conditioned forecaster (``model=df3_actions``, df3.actions.forecaster) takes, with each frame, the ego's
commanded action of the forecast steps ahead (``push(frame, action=...)``: displacement m and heading change rad
per step, df3.data.vehicle), and can imagine K candidate actions from the same context (``push(..., candidates=...)``,
``imagine``): one shared context pass, then the K query passes, fusions and read-outs as one batch; a planner
hook scores them (``df3.deploy.planner.CostMapPlanner``).

The frames ``df3-predict`` streams through it come from ``df3.deploy.frames`` (a video file or a folder of frames).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from df3.actions.forecaster import is_conditioned
from df3.data.transforms import apply_to_image, full_frame, normalize
from df3.data.vehicle import ACTION_DIM, ACTION_NAMES
from df3.data.windows import WindowLayout, split_windows, stitch_windows
from df3.fusion.pixel_flow import dis_cell_flow
from df3.lit.build import build_module, load_forecasting
from df3.lit.checkpoint import checkpoint_file
from df3.utils.cfg import plain
from df3.utils.device import resolve_device, resolve_dtype

SIZE_CHANGE_POLICIES = ("resize", "reject")
TIMING_KEYS = ("preprocess", "encode", "forecast", "segmentation", "hooks", "total")


class FrameSizeError(ValueError):
    """A frame whose size differs from the stream's first frame, with ``on_size_change=reject``."""


@dataclass
class StreamResult:
    """What ``StreamingForecaster.push`` returns for one frame.

    Class maps are [H, W] int64 trainIds at the input frame's resolution, on the CPU; features are L1 tokens
    [nw, N, C] (one row per window of the frame), on the stream's device. ``forecasts`` and
    ``forecast_segmentations`` map a horizon (1 = t+1, 3 = t+3) to its forecast; both are empty while warming up.
    ``timings`` are milliseconds: preprocess, encode, forecast (imagining candidates included), segmentation,
    hooks, total. ``hooks`` maps each planner hook's name to what it returned for this result.
    ``actions`` [steps, A]: the actions the forecasts were made with (conditioned forecasters); ``candidates``
    [K, steps, A] and ``imagined`` / ``imagined_segmentations`` (horizon -> [K, nw, N, C] / [K, H, W]): the
    candidate actions pushed with this frame and their forecasts (empty while warming up or without candidates).
    With a depth read-out, ``depth`` [H, W] and ``forecast_depths`` (horizon -> [H, W]) are metres (float32, CPU) at
    the input's resolution, and ``timings`` has ``readout``.
    """

    frame_index: int
    ready: bool
    message: str
    input_size: tuple[int, int]
    segmentation: torch.Tensor
    features: torch.Tensor
    forecasts: dict[int, torch.Tensor] = field(default_factory=dict)
    forecast_segmentations: dict[int, torch.Tensor] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    hooks: dict[str, Any] = field(default_factory=dict)
    actions: torch.Tensor | None = None
    candidates: torch.Tensor | None = None
    imagined: dict[int, torch.Tensor] = field(default_factory=dict)
    imagined_segmentations: dict[int, torch.Tensor] = field(default_factory=dict)
    depth: torch.Tensor | None = None
    forecast_depths: dict[int, torch.Tensor] = field(default_factory=dict)


PlannerHook = Callable[[StreamResult], Any]
"""A planner hook: called with every ``StreamResult`` (ready or not, in frame order) right after the forecast.

Whatever it returns is stored in ``result.hooks[name]`` (name = the hook's ``name`` attribute, else its
``__name__``, else its class name). A hook must not modify the result's tensors. ``df3.deploy.planner.CostMapPlanner``
is the example: image-space cost maps at t+1 and t+3.
"""


def hook_name(hook: PlannerHook) -> str:
    return str(getattr(hook, "name", None) or getattr(hook, "__name__", None) or type(hook).__name__)


def as_rgb_uint8(frame: np.ndarray | torch.Tensor) -> np.ndarray:
    """One RGB frame as [H, W, 3] uint8: numpy HxWx3 uint8, or a tensor [3, H, W] (uint8, or float in [0, 1],
    rounded to 8 bits: the training frames are 8-bit PNGs, and the loader's resize works on uint8)."""
    if isinstance(frame, torch.Tensor):
        if frame.dim() != 3 or frame.shape[0] != 3:
            raise ValueError(f"push(frame): a tensor frame must be [3, H, W] RGB, got shape {tuple(frame.shape)}")
        frame = frame.detach().cpu()
        if frame.is_floating_point():
            lo, hi = float(frame.min()), float(frame.max())
            if lo < 0.0 or hi > 1.0:
                raise ValueError(f"push(frame): a float tensor frame must hold values in [0, 1], got [{lo:.3g}, "
                                 f"{hi:.3g}] (pass uint8 for 0..255)")
            frame = (frame * 255.0).round().to(torch.uint8)
        elif frame.dtype != torch.uint8:
            raise ValueError(f"push(frame): tensor dtype {frame.dtype}; expected uint8 or a float in [0, 1]")
        return np.ascontiguousarray(frame.permute(1, 2, 0).numpy())
    if isinstance(frame, np.ndarray):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"push(frame): a numpy frame must be [H, W, 3] uint8 RGB, got shape {frame.shape} "
                             f"dtype {frame.dtype}")
        return frame
    raise TypeError(f"push(frame): expected a numpy array [H, W, 3] uint8 or a tensor [3, H, W], got "
                    f"{type(frame).__name__}")


class StreamingForecaster:
    """A trained DF³ forecaster and its frozen segmenter, fed one frame at a time.

    Args:
        backbone, forecaster, segmenter: the frozen ViT, a ``DF3Forecaster`` and an ``EoMTSegmenter`` on it.
        image_size: (H, W) every frame is resized to (the training ``data.image_size``).
        window, stride: the windows the models run on (``window.size``/``window.stride``; default: the image).
        horizons: forecast horizons in frames (1 = t+1); the largest one sets the rollout length.
        device: ``cpu``, ``cuda[:i]`` or ``auto``. dtype: ``float32`` (default) or ``bfloat16``/``float16``, run
            under autocast (meant for a GPU).
        hooks: planner hooks (``PlannerHook``) called with every result.
        on_size_change: a frame whose size differs from the stream's first one is ``resize``d to it or
            ``reject``ed (``FrameSizeError``).
        readout: a ``df3.dense_readout.DenseReadout`` with depth on the same backbone, or None: the frame's depth
            and each forecast's, read out as the segmentation is.
    """

    def __init__(self, backbone, forecaster, segmenter, image_size: Sequence[int],
                 window: Sequence[int] | None = None, stride: Sequence[int] | None = None,
                 horizons: Sequence[int] = (1, 3), device: str | torch.device | None = "cpu",
                 dtype: str | torch.dtype | None = None, hooks: Iterable[PlannerHook] = (),
                 on_size_change: str = "resize", readout=None):
        if segmenter is None:
            raise ValueError("StreamingForecaster needs a segmenter (task queries): this forecaster was trained "
                             "without a stage-1 segmenter (stage.segmenter_ckpt)")
        horizons = sorted({int(h) for h in horizons})
        if not horizons or horizons[0] < 1:
            raise ValueError(f"horizons={list(horizons)}: expected one or more positive frame counts, e.g. [1, 3]")
        if on_size_change not in SIZE_CHANGE_POLICIES:
            raise ValueError(f"on_size_change={on_size_change!r}; expected one of {SIZE_CHANGE_POLICIES}")
        self.device = resolve_device(device)
        self.autocast_dtype = resolve_dtype(dtype)
        self.backbone = backbone.to(self.device).eval()
        self.forecaster = forecaster.to(self.device).eval()
        self.segmenter = segmenter.to(self.device).eval()
        if readout is not None and "depth" not in readout.tasks:
            raise ValueError(f"the stream renders depth: its read-out reads {list(readout.tasks)}, without depth")
        self.readout = None if readout is None else readout.to(self.device).eval()
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.window = self.image_size if window is None else (int(window[0]), int(window[1]))
        self.stride = self.window if stride is None else (int(stride[0]), int(stride[1]))
        if tuple(self.forecaster.image_size) != self.window:
            raise ValueError(f"the forecaster works at {self.forecaster.image_size}, but window={self.window}")
        self.layout = split_windows(torch.empty(1, 1, *self.image_size, device="meta"), self.window, self.stride)[1]
        self.horizons = tuple(horizons)
        self.num_context = self.forecaster.num_context
        self.mean, self.std = tuple(self.backbone.mean), tuple(self.backbone.std)
        self.on_size_change = on_size_change
        self.hooks: list[PlannerHook] = []
        for hook in hooks:
            self.add_hook(hook)
        self.reset()

    # --- construction ------------------------------------------------------------------------------------
    @classmethod
    def from_module(cls, module, **kwargs) -> StreamingForecaster:
        """From a ``df3.lit.forecasting.ForecastingModule`` (its backbone, forecaster, segmenter, config and, where
        it was trained with one that reads depth, its read-out; ``readout=`` gives another)."""
        readout = getattr(module, "readout", None)
        readout = readout if readout is not None and "depth" in readout.tasks else None
        kwargs.setdefault("readout", readout)
        return cls(module.backbone, module.forecaster, module.segmenter, module.run_config["data"]["image_size"],
                   module.window, module.stride, **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | Path, **kwargs) -> StreamingForecaster:
        """From a forecasting checkpoint (df3-train's ``<run>/checkpoints/last.ckpt``) or a directory holding
        ``forecaster.ckpt`` (the demo's ``outputs/demo/checkpoints``); the frozen backbone comes from its config."""
        module, _ = load_forecasting(checkpoint_file(path), horizon="short")
        return cls.from_module(module, **kwargs)

    @classmethod
    def from_config(cls, cfg, **kwargs) -> StreamingForecaster:
        """Fresh modules from a composed ``train`` config (random-init heads; the backbone from ``cfg.backbone``).

        The segmenter is ``cfg.segmenter`` unless ``stage.segmenter_ckpt``/``stage.segmenter_cfg`` name one.
        """
        cfg = plain(cfg)
        cfg["stage"] = dict(cfg.get("stage") or {})
        if not cfg["stage"].get("segmenter_ckpt"):
            cfg["stage"].setdefault("segmenter_cfg", cfg["segmenter"])
        return cls.from_module(build_module(cfg), **kwargs)

    def add_hook(self, hook: PlannerHook) -> PlannerHook:
        if not callable(hook):
            raise TypeError(f"a planner hook must be callable with a StreamResult, got {type(hook).__name__}")
        self.hooks.append(hook)
        return hook

    def reset(self) -> None:
        """Start a new stream: no context frames, frame index 0, no reference frame size."""
        self.state = self.forecaster.init_stream()
        self.previous_windows: torch.Tensor | None = None  # model.pixel_flow: the last frame's windows, for its prior
        self.frame_index = 0
        self.frame_size: tuple[int, int] | None = None

    # --- one frame -----------------------------------------------------------------------------------------
    def preprocess(self, image: np.ndarray) -> torch.Tensor:
        """RGB uint8 [H, W, 3] -> normalised windows [nw, 3, h, w] on the device (the training loader's resize
        and normalisation, ``df3.data.transforms``, then ``split_windows``)."""
        resized = apply_to_image(image, full_frame(image.shape[:2]), self.image_size)
        x = normalize([resized], self.mean, self.std).to(self.device)  # [1, 3, H, W]
        return split_windows(x, self.window, self.stride)[0]

    def _check_size(self, image: np.ndarray) -> np.ndarray:
        size = (int(image.shape[0]), int(image.shape[1]))
        if self.frame_size is None:
            self.frame_size = size
        elif size != self.frame_size:
            what = (f"frame {self.frame_index} is {size[0]}x{size[1]} (HxW), but the stream's frames are "
                    f"{self.frame_size[0]}x{self.frame_size[1]}")
            if self.on_size_change == "reject":
                raise FrameSizeError(f"{what} (on_size_change=reject)")
            image = cv2.resize(image, (self.frame_size[1], self.frame_size[0]), interpolation=cv2.INTER_AREA)
        return image

    def _sync(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _autocast(self):
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)

    def step_actions(self, action: torch.Tensor | np.ndarray | Sequence | None, what: str = "action",
                     candidates: bool = False) -> torch.Tensor | None:
        """One action per forecast step up to the largest horizon, on the device: [A] (held for every step) or
        [steps, A] -> [steps, A]; with ``candidates`` [K, A] or [K, steps, A] -> [K, steps, A]. None stays None."""
        if action is None:
            return None
        if not is_conditioned(self.forecaster):
            raise ValueError(f"push({what}=...): this forecaster is the paper's (model=df3, observation only); "
                             "it takes no actions")
        a = torch.as_tensor(np.asarray(action, dtype=np.float32) if not isinstance(action, torch.Tensor) else action)
        a = a.float().to(self.device)
        steps, dims = self.horizons[-1], (1 if candidates else 0)
        if a.dim() == dims + 1:
            a = a.unsqueeze(-2).expand(*a.shape[:-1], steps, a.shape[-1])
        want = ("K, " if candidates else "") + f"{steps}, {ACTION_DIM}"
        if a.dim() != dims + 2 or tuple(a.shape[-2:]) != (steps, ACTION_DIM):
            raise ValueError(f"push({what}=...) of shape {tuple(a.shape)}; expected [{want}] (one action per forecast "
                             f"step up to t+{steps}: {', '.join(ACTION_NAMES)}) or one action held for every step")
        return a

    def forecast(self, actions: torch.Tensor | None = None, prior: torch.Tensor | None = None
                 ) -> dict[int, torch.Tensor]:
        """Forecast L1 tokens [nw, N, C] per horizon from the stream's last T frames; {} while warming up.

        Later horizons roll out on a copy of the stream (``DF3Forecaster.rollout_stream``: forecasts appended, oldest
        frames dropped), so the stream keeps only true frames. ``actions`` [steps, A] (``step_actions``): the step's
        action, the same for every window of the frame. ``prior`` [nw, hw, 2] (``model.pixel_flow``): the warp
        branch's prior of the last two frames (``pixel_prior``), held for every step as in training.
        """
        if not self.state.ready:
            return {}
        steps, nw = self.horizons[-1], self.state.frames[-1].shape[0]
        extra = {} if actions is None else {"actions": actions.expand(nw, -1, -1)}  # [steps, A] -> [nw, steps, A]
        if prior is not None:
            extra["known_flows"] = prior[:, None].expand(-1, steps, -1, -1)  # [nw, hw, 2] -> [nw, steps, hw, 2]
        tokens = self.forecaster.rollout_stream(self.state, steps, **extra)  # [nw, steps, N, C]
        return {h: tokens[:, h - 1] for h in self.horizons}

    def pixel_prior(self, windows: torch.Tensor) -> torch.Tensor | None:
        """``model.pixel_flow``: the prior of the previous frame's windows and these [nw, 3, h, w] -> [nw, hw, 2]
        (``df3.fusion.pixel_flow.dis_cell_flow``, as the training loop computes it); None without the option or
        before a second frame. Remembers ``windows`` for the next frame."""
        previous, self.previous_windows = self.previous_windows, windows
        if not getattr(self.forecaster, "pixel_flow", None) or previous is None:
            return None
        return dis_cell_flow(previous, windows, self.backbone.patch_size, self.mean, self.std,
                             self.forecaster.pixel_flow)

    def imagine(self, candidates: torch.Tensor) -> dict[int, torch.Tensor]:
        """Forecasts under K candidate action sequences from the stream's context: horizon -> [K, nw, N, C]
        ({} while warming up). candidates: [K, steps, A] (``step_actions(..., candidates=True)``). One context pass
        (the stream's) serves every candidate: ``ActionConditionedForecaster.forecast_candidates``."""
        if not self.state.ready:
            return {}
        nw = self.state.frames[-1].shape[0]
        tokens = self.forecaster.forecast_candidates(self.state, candidates.expand(nw, *candidates.shape))
        return {h: tokens[:, :, h - 1].transpose(0, 1) for h in self.horizons}  # [nw, K, ...] -> [K, nw, N, C]

    def segment(self, token_sets: Sequence[torch.Tensor], size: tuple[int, int]) -> list[torch.Tensor]:
        """Class maps [H, W] (int64, CPU) at ``size`` of each L1 token set [nw, N, C], in one segmenter batch.

        Scored per window at the window size, stitched at image_size, then resized (nearest) to ``size``.
        """
        tokens = torch.cat(list(token_sets))  # [S * nw, N, C]
        scores = self.segmenter.semantic_logits(tokens, self.window)  # [S * nw, K, h, w]
        layout = WindowLayout(len(token_sets), self.layout.size, self.layout.window, self.layout.origins)
        # max(1).indices: the argmax over classes, faster than argmax(1) on CPU for [S, K, H, W]
        maps = stitch_windows(scores.float(), layout).max(1).indices.to(torch.uint8).cpu().numpy()  # [S, H', W']
        if maps.shape[1:] != tuple(size):
            maps = np.stack([cv2.resize(m, (size[1], size[0]), interpolation=cv2.INTER_NEAREST) for m in maps])
        return [torch.from_numpy(m).long() for m in maps]

    def read_depth(self, token_sets: Sequence[torch.Tensor], size: tuple[int, int]) -> list[torch.Tensor]:
        """Depth maps [H, W] (metres, float32, CPU) at ``size`` of each L1 token set [nw, N, C], in one read-out
        batch: per window, stitched at image_size, then resized bilinearly to ``size``."""
        tokens = torch.cat(list(token_sets))  # [S * nw, N, C]
        depth = self.readout(tokens)["depth"][:, None].float()  # [S * nw, 1, h, w]
        layout = WindowLayout(len(token_sets), self.layout.size, self.layout.window, self.layout.origins)
        depth = F.interpolate(stitch_windows(depth, layout), size=size, mode="bilinear", align_corners=False)
        return list(depth[:, 0].cpu())

    def push(self, frame: np.ndarray | torch.Tensor, action=None, candidates=None) -> StreamResult:
        """Add one RGB frame; return its segmentation and, once T frames are in, the forecasts (``StreamResult``).

        action (conditioned forecasters, required): the ego's commanded action of the steps ahead, [A] or
        [steps, A] (``step_actions``). candidates: K candidate actions to imagine as well, [K, A] or [K, steps, A].
        """
        t0 = self._sync()
        if is_conditioned(self.forecaster) and action is None:
            raise ValueError("push(frame, action=...): this forecaster is action-conditioned (model=df3_actions); "
                             f"give the ego's action of the next steps ({', '.join(ACTION_NAMES)}), e.g. df3-predict "
                             "actions=<folder of *_vehicle.json | CSV with speed, yawRate>")
        actions = self.step_actions(action)
        candidates = self.step_actions(candidates, "candidates", candidates=True)
        image = self._check_size(as_rgb_uint8(frame))
        size = (int(image.shape[0]), int(image.shape[1]))
        windows = self.preprocess(image)  # [nw, 3, h, w]
        t1 = self._sync()
        with torch.no_grad(), self._autocast():
            tokens = self.backbone.encode(windows)  # [nw, N, C]: the frame's true L1 features, encoded once
            t2 = self._sync()
            self.forecaster.stream_push(self.state, tokens)
            forecasts = self.forecast(actions, self.pixel_prior(windows))
            imagined = {} if candidates is None else self.imagine(candidates)
            t3 = self._sync()
            sets = [tokens, *forecasts.values(), *(k for h in imagined.values() for k in h)]
            maps = self.segment(sets, size)
            t4 = self._sync()
            depths = [] if self.readout is None else self.read_depth(sets[:1 + len(forecasts)], size)
        t_depth = self._sync()
        K = 0 if candidates is None else candidates.shape[0]
        rest = maps[1 + len(forecasts):]
        imagined_maps = {h: torch.stack(rest[i * K:(i + 1) * K]) for i, h in enumerate(imagined)}
        have, T = len(self.state.frames), self.num_context
        ready = bool(forecasts)
        message = (f"forecasting {', '.join(f't+{h}' for h in self.horizons)}" if ready
                   else f"warming up: {have}/{T} frames")
        result = StreamResult(
            frame_index=self.frame_index, ready=ready, message=message, input_size=size, segmentation=maps[0],
            features=tokens, forecasts=forecasts, forecast_segmentations=dict(zip(forecasts, maps[1:])),
            actions=actions, candidates=candidates, imagined=imagined, imagined_segmentations=imagined_maps,
            depth=depths[0] if depths else None, forecast_depths=dict(zip(forecasts, depths[1:])),
        )  # fmt: skip
        for hook in self.hooks:
            result.hooks[hook_name(hook)] = hook(result)
        t5 = self._sync()
        result.timings = {k: 1e3 * v for k, v in zip(TIMING_KEYS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3,
                                                                   t5 - t_depth, t5 - t0))}
        if self.readout is not None:
            result.timings["readout"] = 1e3 * (t_depth - t4)
        self.frame_index += 1
        return result

    def run(self, frames: Iterable[np.ndarray | torch.Tensor],
            actions: Iterable | None = None) -> Iterator[StreamResult]:
        """``push`` every frame of an iterable (with its action, from an iterable of them), yielding each result."""
        actions = iter(actions) if actions is not None else None
        for frame in frames:
            yield self.push(frame, None if actions is None else next(actions))

    def describe(self) -> dict:
        return {"image_size": list(self.image_size), "window": list(self.window), "stride": list(self.stride),
                "num_windows": self.layout.num_windows, "num_context": self.num_context,
                "horizons": list(self.horizons), "context_attention": self.forecaster.context_attention,
                "action_conditioned": is_conditioned(self.forecaster),
                "device": str(self.device), "dtype": str(self.autocast_dtype or "float32").removeprefix("torch.")}


def nearest_rank(values: Sequence[float], q: float) -> float:
    """The ``q`` quantile of ``values`` by the nearest-rank rule (a value that occurred, no interpolation)."""
    values = sorted(values)
    return values[min(len(values) - 1, int(np.ceil(q * len(values))) - 1)]


def latency_summary(results: Sequence[Mapping]) -> dict:
    """Median / p90 of per-frame timings (ms), over the frames that forecast (all frames if none did); the keys
    are the first record's (``TIMING_KEYS``; the ONNX runner's are df3.deploy.onnx_runner.TIMING_KEYS)."""
    ready = [r for r in results if r["ready"]]
    pool = ready or list(results)
    summary: dict[str, Any] = {"frames": len(results), "warmup_frames": len(results) - len(ready),
                               "ready_frames": len(ready), "over": "ready frames" if ready else "all frames"}
    for key in (pool[0]["timings"] if pool else TIMING_KEYS):
        values = sorted(r["timings"][key] for r in pool)
        if values:
            summary[f"{key}_ms_median"] = round(statistics.median(values), 3)
            summary[f"{key}_ms_p90"] = round(nearest_rank(values, 0.9), 3)
    return summary
