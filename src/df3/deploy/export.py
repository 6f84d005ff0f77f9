"""The streaming step as one graph: ``df3-export`` writes it as ONNX, to run without torch (``df3.deploy.onnx_runner``).

One call of ``StreamStep`` is what one ``StreamingForecaster.push`` computes, with the stream's state made explicit:

    (frame uint8 [H, W, 3] at data.image_size, state) -> (class maps, logits and L1 tokens at t, t+h..., new state)

It normalises the frame (``df3.data.transforms.normalize``'s float32 arithmetic), cuts it into the training windows
(``split_windows``), encodes them (``FrozenViT.encode``), pushes the tokens into the forecaster's own stream state
(``DF3Forecaster.stream_push``: in frame mode the frame's terminal-block keys/values too), rolls the forecast out
(``rollout_stream``: the structured attention, the fusion, the anchored warp) and reads every token set out with the
segmenter (``semantic_logits``, ``stitch_windows``). The state tensors are stacked around those calls and unstacked
for them; nothing of the model is rewritten here.

The state, oldest frame first (``STATE_NAMES``; sizes fixed by the checkpoint's config):

- ``tokens`` [T, nw, N, C]: the last T frames' L1 tokens;
- ``kv`` [T, L2, 2, nw, heads, N, head_dim] (``model.context_attention=frame`` only): each frame's keys (0) and values
  (1) at every terminal block;
- ``count`` [] int64: how many of the T slots hold frames (the warm-up counter). A forecast is ready once it is T;
  until then the forecasts are computed on the empty (zero) slots, and the runner drops them.

An action-conditioned forecaster takes ``action`` [steps, A] as one more input (the ego's action of each forecast
step, ``StreamingForecaster.step_actions``'s layout).
"""

from __future__ import annotations

import io
import json
import logging
import os
import sys
import time
import warnings
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from df3.actions.forecaster import is_conditioned
from df3.attention import ContextKV, block_ops, context_block, context_kv, query_block
from df3.data.vehicle import ACTION_DIM, ACTION_NAMES
from df3.data.windows import WindowLayout, split_windows, stitch_windows
from df3.deploy.onnx_runner import OnnxStream
from df3.deploy.stream import StreamingForecaster
from df3.forecaster import DF3Forecaster, StreamingContext

log = logging.getLogger("df3.export")

FORMATS = ("onnx",)
EXPORTERS = ("torchscript", "dynamo")
OPSET = 20  # GridSample with mode "linear" (opset 20 names bilinear so); onnxruntime's CPU and CUDA providers run it
ARTIFACT_VERSION = 1  # of the metadata and state layout below; the runner refuses another
STATE_NAMES = ("tokens", "kv", "count")
OUTPUT_NAMES = ("labels", "logits", "features")


class ExportError(RuntimeError):
    """A part of the streaming step that cannot be exported, named."""


class StreamStep(nn.Module):
    """``StreamingForecaster.push`` as a pure function of (frame, state), for ``torch.onnx.export``.

    Args:
        stream: the torch reference (its backbone, forecaster, segmenter, image size, windows and horizons).
    """

    def __init__(self, stream: StreamingForecaster):
        super().__init__()
        if not isinstance(stream.forecaster, DF3Forecaster):
            raise ExportError(f"the forecaster ({type(stream.forecaster).__qualname__}) is not df3's DF3Forecaster "
                              "(model=df3 or df3_actions): only those export")
        self.backbone, self.forecaster, self.segmenter = stream.backbone, stream.forecaster, stream.segmenter
        self.image_size, self.window, self.stride = stream.image_size, stream.window, stream.stride
        self.layout, self.horizons = stream.layout, stream.horizons
        self.num_context = stream.num_context
        self.frame_mode = self.forecaster.context_attention == "frame"
        self.conditioned = is_conditioned(self.forecaster)
        self.pixel_flow = getattr(self.forecaster, "pixel_flow", None)  # the prior is an input (OpenCV, not a graph op)
        # normalize()'s float32 arithmetic exactly: x * (1 / (255 std)) - mean / std, per channel
        mean, std = stream.mean, stream.std
        self.register_buffer("scale", torch.tensor([np.float32(1.0 / (255.0 * s)) for s in std]).view(3, 1, 1),
                             persistent=False)
        self.register_buffer("shift", torch.tensor([np.float32(m / s) for m, s in zip(mean, std)]).view(3, 1, 1),
                             persistent=False)

    # --- the state -----------------------------------------------------------------------------------------
    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """Each state tensor's shape (``count`` is a scalar)."""
        f, b = self.forecaster, self.backbone
        nw, N, C = self.layout.num_windows, f.num_tokens, b.embed_dim
        shapes = {"tokens": (self.num_context, nw, N, C)}
        if self.frame_mode:
            heads = _num_heads(b.terminal_blocks[0])
            shapes["kv"] = (self.num_context, len(b.terminal_blocks), 2, nw, heads, N, C // heads)
        shapes["count"] = ()
        return shapes

    def empty_state(self) -> dict[str, torch.Tensor]:
        return {name: (torch.zeros(shape, dtype=torch.int64) if name == "count" else torch.zeros(shape))
                for name, shape in self.state_shapes().items()}

    def _unstack(self, tokens: torch.Tensor, kv: torch.Tensor | None) -> StreamingContext:
        # tokens: [T, nw, N, C]; kv: [T, L2, 2, nw, H, N, D] -> the forecaster's own stream state
        frames = list(tokens.unbind(0))
        kvs = [] if kv is None else [[ContextKV(blk[0], blk[1]) for blk in frame.unbind(0)] for frame in kv.unbind(0)]
        return StreamingContext(self.num_context, self.forecaster.context_attention, frames, kvs)

    @staticmethod
    def _stack(state: StreamingContext) -> tuple[torch.Tensor, torch.Tensor | None]:
        tokens = torch.stack(state.frames, 0)
        if not state.kv:
            return tokens, None
        return tokens, torch.stack([torch.stack([torch.stack([b.k, b.v]) for b in frame]) for frame in state.kv])

    # --- one frame -----------------------------------------------------------------------------------------
    def forward(self, frame: torch.Tensor, tokens: torch.Tensor, *rest: torch.Tensor):
        # frame: [H, W, 3] uint8 at image_size; tokens: [T, nw, N, C]; rest: kv [T, L2, 2, nw, H, N, D] (frame mode),
        # count [] int64, action [steps, A] (conditioned) -> labels [S, H, W] uint8, logits [S, K, H, W],
        # features [S, nw, N, C] (S = 1 + len(horizons): t, then each horizon), tokens, kv, count;
        # prior [nw, hw, 2] (model.pixel_flow): the warp branch's prior of the previous frame and this one
        rest = list(rest)
        kv = rest.pop(0) if self.frame_mode else None
        count = rest.pop(0)
        prior = rest.pop(0) if self.pixel_flow else None
        action = rest.pop(0) if self.conditioned else None
        new = self.encode_frame(frame)  # [nw, N, C]
        state = self.forecaster.stream_push(self._unstack(tokens, kv), new)
        steps, nw = self.horizons[-1], new.shape[0]
        extra = {} if action is None else {"actions": action.expand(nw, -1, -1)}  # [steps, A] -> [nw, steps, A]
        if prior is not None:
            extra["known_flows"] = prior[:, None].expand(-1, steps, -1, -1)  # held for every step, as in training
        rolled = self.forecaster.rollout_stream(state, steps, **extra)  # [nw, steps, N, C]
        sets = [new, *(rolled[:, h - 1] for h in self.horizons)]
        labels, logits = self.read_out(sets)
        new_tokens, new_kv = self._stack(state)
        new_count = torch.clamp(count + 1, max=self.num_context)
        return labels, logits, torch.stack(sets), new_tokens, *([] if new_kv is None else [new_kv]), new_count

    def encode_frame(self, frame: torch.Tensor) -> torch.Tensor:
        # frame: [H, W, 3] uint8 -> the frame's L1 tokens [nw, N, C]
        x = frame.permute(2, 0, 1).float() * self.scale - self.shift  # [3, H, W], as df3.data.transforms.normalize
        windows = split_windows(x[None], self.window, self.stride)[0]  # [nw, 3, h, w]
        return self.backbone.encode(windows)

    def read_out(self, sets: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        # sets: S token sets [nw, N, C] -> labels [S, H, W] uint8, logits [S, K, H, W] (windows stitched)
        scores = self.segmenter.semantic_logits(torch.cat(list(sets)), self.window)  # [S * nw, K, h, w]
        layout = WindowLayout(len(sets), self.layout.size, self.layout.window, self.layout.origins)
        logits = stitch_windows(scores.float(), layout)  # [S, K, H, W]
        return logits.argmax(1).to(torch.uint8), logits

    def example_inputs(self, frame: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """(frame, *state, [prior], [action]) to trace with: a zero frame, the empty state, zero prior and action."""
        frame = torch.zeros(*self.image_size, 3, dtype=torch.uint8) if frame is None else frame
        extra = (torch.zeros(self.horizons[-1], ACTION_DIM),) if self.conditioned else ()
        prior = (torch.zeros(self.prior_shape()),) if self.pixel_flow else ()
        return (frame, *self.empty_state().values(), *prior, *extra)

    def prior_shape(self) -> tuple[int, int, int]:
        """``model.pixel_flow``'s input: [nw, hw, 2]."""
        return (self.layout.num_windows, self.forecaster.grid[0] * self.forecaster.grid[1], 2)

    def input_names(self) -> list[str]:
        return ["frame", *self.state_shapes(), *(["prior"] if self.pixel_flow else []),
                *(["action"] if self.conditioned else [])]

    def output_names(self) -> list[str]:
        return [*OUTPUT_NAMES, *(f"new_{n}" for n in self.state_shapes())]

    def metadata(self) -> dict:
        """What the runner needs beside the graph (stored in the ONNX file's metadata as ``df3`` JSON)."""
        seg = self.segmenter
        return {
            "artifact_version": ARTIFACT_VERSION, "opset": OPSET,
            "image_size": list(self.image_size), "window": list(self.window), "stride": list(self.stride),
            "num_windows": self.layout.num_windows, "num_context": self.num_context,
            "horizons": list(self.horizons), "context_attention": self.forecaster.context_attention,
            "rollout_warp": self.forecaster.rollout_warp, "fusion": self.forecaster.fusion.name,
            "flow_prior": bool(getattr(self.forecaster.fusion, "flow_from_xcorr", False)),
            "num_classes": seg.num_classes, "action_conditioned": self.conditioned,
            "pixel_flow": self.pixel_flow, "patch_size": self.backbone.patch_size,
            "window_origins": [list(o) for o in self.layout.origins],
            "action_shape": [self.horizons[-1], ACTION_DIM] if self.conditioned else None,
            "action_names": list(ACTION_NAMES) if self.conditioned else None,
            "inputs": self.input_names(), "outputs": self.output_names(),
            "state": {name: list(shape) for name, shape in self.state_shapes().items()},
        }


def _num_heads(block: nn.Module) -> int:
    return block_ops(block).num_heads


@contextmanager
def eager_passes(forecaster: DF3Forecaster):
    """A forecaster built with ``model.compile`` runs its terminal-block passes through ``torch.compile``; the
    exporter traces the same functions uncompiled (the same numbers), and the forecaster gets its own back after."""
    own = forecaster._context_block, forecaster._context_kv, forecaster._query_block
    forecaster._context_block, forecaster._context_kv, forecaster._query_block = context_block, context_kv, query_block
    try:
        yield forecaster
    finally:
        forecaster._context_block, forecaster._context_kv, forecaster._query_block = own


def _parts(step: StreamStep):
    """(name, module, example args) of each part of the step, in the order they run, for ``locate_failure``."""
    f = step.forecaster
    with torch.no_grad():
        windows = split_windows(torch.zeros(1, 3, *step.image_size), step.window, step.stride)[0]
        tokens = step.backbone.encode(windows)
        context = tokens[:, None].expand(-1, step.num_context, -1, -1).contiguous()
        q, _ = f.structured_pass(context)
    P = f.num_prefix

    class Call(nn.Module):
        def __init__(self, fn, owner: nn.Module):
            super().__init__()
            self.owner, self.fn = owner, fn

        def forward(self, *args):
            return self.fn(*args)

    fusion = f.fusion
    return [
        (f"the backbone's encode ({type(step.backbone.vit).__qualname__}: patch embedding, context blocks)",
         Call(step.backbone.encode, step.backbone), (windows,)),
        (f"the structured attention (prediction queries in the terminal blocks, context_attention="
         f"{f.context_attention})", Call(lambda c: f.structured_pass(c)[0], f), (context,)),
        (f"the fusion (fusion={fusion.name}: {type(fusion).__module__}.{type(fusion).__qualname__})",
         Call(lambda qp, qf, c: fusion(qp, qf, c, f.new_anchor()), fusion), (q[:, P:], q[:, :P], context)),
        (f"the segmenter's read-out ({type(step.segmenter).__qualname__})",
         Call(lambda t: step.segmenter.semantic_logits(t, step.window), step.segmenter), (tokens,)),
    ]


def locate_failure(step: StreamStep, err: Exception, exporter: str) -> ExportError:
    """The step did not export: export each part alone to name the one that does not."""
    for name, part, args in _parts(step):
        try:
            _onnx_export(part, args, exporter=exporter)
        except Exception as part_err:  # the part's own error names the op
            return ExportError(f"{name} does not export to ONNX (opset {OPSET}): {_first_line(part_err)}")
    return ExportError(f"the streaming step does not export to ONNX (opset {OPSET}), though each part does alone: "
                       f"{_first_line(err)}")


def _first_line(err: Exception) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return f"{type(err).__name__}: {lines[0] if lines else ''}" + (f" ... {lines[-1]}" if len(lines) > 1 else "")


def _onnx_export(module: nn.Module, args: tuple, input_names=None, output_names=None, exporter: str = "torchscript"):
    """torch.onnx.export at ``OPSET``, weights inside the file: the dynamo exporter (torch.export, then onnxscript's
    translation) or the TorchScript one (a trace). Returns the ONNX model (onnx.ModelProto)."""
    import onnx  # lazy: a heavy optional dependency, for exporting only

    with torch.no_grad(), warnings.catch_warnings():
        # the trace reads every shape as a constant, which is what the fixed-size step is; and the TorchScript
        # exporter says it is the older of the two
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.simplefilter("ignore", DeprecationWarning)
        if exporter == "dynamo":
            program = torch.onnx.export(module, args, None, dynamo=True, opset_version=OPSET,
                                        input_names=input_names, output_names=output_names, external_data=False,
                                        verbose=False, report=False)
            model = program.model_proto
        else:
            buf = io.BytesIO()
            with _quiet_stdout():
                torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET, input_names=input_names,
                                  output_names=output_names, do_constant_folding=True)
            model = onnx.load_from_string(buf.getvalue())
    return model


@contextmanager
def _quiet_stdout():
    """The TorchScript exporter's C++ log prints the whole traced graph to stdout when an op fails to convert
    (thousands of lines, whatever its verbosity); ``locate_failure`` says what failed instead."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def check_exportable(stream: StreamingForecaster) -> None:
    """What the step cannot hold, named before anything is traced."""
    if stream.autocast_dtype is not None:
        raise ExportError(f"dtype={stream.autocast_dtype}: the ONNX step is exported in float32 (give dtype=float32)")
    if stream.device.type != "cpu":
        raise ExportError(f"device={stream.device}: export on the CPU (the artifact runs on any onnxruntime provider)")
    if stream.hooks:
        raise ExportError("planner hooks run in Python on each result: attach them to the runner's results instead")


def export_step(stream: StreamingForecaster, path: str | Path, exporter: str = "torchscript") -> dict:
    """Write ``stream``'s step (``StreamStep``) to ``path`` as ONNX, with its metadata; return the metadata.

    Raises ``ExportError`` naming the part that does not export.
    """
    import onnx  # lazy: a heavy optional dependency, for exporting only

    if exporter not in EXPORTERS:
        raise ValueError(f"exporter={exporter!r}; expected one of {EXPORTERS}")
    check_exportable(stream)
    step = StreamStep(stream).eval()
    path = Path(path).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with eager_passes(stream.forecaster):
        try:
            model = _onnx_export(step, step.example_inputs(), step.input_names(), step.output_names(), exporter)
        except Exception as err:
            raise locate_failure(step, err, exporter) from err
    meta = step.metadata()

    onnx.helper.set_model_props(model, {"df3": json.dumps(meta)})
    onnx.save(model, str(path))
    log.info("exported the streaming step to %s (opset %d, %.1f s)", path, OPSET, time.perf_counter() - t0)
    return meta


def default_artifact(checkpoint: str | Path) -> Path:
    """Where ``df3-export`` writes by default: ``<checkpoint_dir>/forecaster.onnx``, or ``<file>.onnx`` beside a
    ``.ckpt`` file."""
    path = Path(checkpoint).expanduser()
    return path / "forecaster.onnx" if path.is_dir() else path.with_suffix(".onnx")


def torch_logits(stream: StreamingForecaster, result) -> torch.Tensor:
    """The class scores [S, K, H, W] at image_size of a torch ``StreamResult``'s token sets (t, then each horizon),
    as ``StreamingForecaster.segment`` computes them before its argmax: what the step's ``logits`` output holds."""
    sets = [result.features, *result.forecasts.values()]
    with torch.no_grad():
        scores = stream.segmenter.semantic_logits(torch.cat(sets), stream.window)
    layout = WindowLayout(len(sets), stream.layout.size, stream.layout.window, stream.layout.origins)
    return stitch_windows(scores.float(), layout)


LOGITS_RTOL = 1e-4  # norm-relative: ||onnx - torch|| / ||torch|| per frame
LABELS_EQUAL = 0.999  # share of pixels of every class map


def verify(stream: StreamingForecaster, path: str | Path, frames: Sequence[np.ndarray], action=None) -> dict:
    """Stream ``frames`` through the ONNX file and through ``stream`` (reset first): the worst frame's
    norm-relative logits error and class-map agreement. Raises ``ExportError`` beyond LOGITS_RTOL / LABELS_EQUAL."""
    runner = OnnxStream(path, providers=["CPUExecutionProvider"])
    stream.reset()
    worst_rel, worst_eq = 0.0, 1.0
    for frame in frames:
        a, b = stream.push(frame, action), runner.push(frame, action)
        if a.ready != b.ready:
            raise ExportError(f"frame {a.frame_index}: torch ready={a.ready}, onnx ready={b.ready}")
        ref = torch_logits(stream, a).numpy()
        got = np.stack([b.logits, *b.forecast_logits.values()])
        worst_rel = max(worst_rel, float(np.linalg.norm(got - ref) / max(np.linalg.norm(ref), 1e-12)))
        maps = [(a.segmentation, b.segmentation),
                *((a.forecast_segmentations[h], b.forecast_segmentations[h]) for h in a.forecast_segmentations)]
        worst_eq = min(worst_eq, *(float(np.mean(x.numpy() == y)) for x, y in maps))
    stream.reset()
    report = {"frames": len(frames), "logits_rel_max": worst_rel, "labels_equal_min": worst_eq}
    if worst_rel > LOGITS_RTOL or worst_eq < LABELS_EQUAL:
        raise ExportError(f"{path}: the exported step differs from torch over {len(frames)} frames: logits "
                          f"{worst_rel:.2e} relative (at most {LOGITS_RTOL:g}), class maps {100 * worst_eq:.3f} % "
                          f"equal (at least {100 * LABELS_EQUAL:g} %)")
    return report


def export_checkpoint(checkpoint: str | Path, output: str | Path | None = None, fmt: str = "onnx",
                      horizons: Sequence[int] = (1, 3), exporter: str = "torchscript", verify_frames: int = 8) -> dict:
    """``df3-export``: a forecasting checkpoint's streaming step to ``output`` (default ``default_artifact``); with
    ``verify_frames`` > 0, checked against torch on that many random frames. Returns the metadata, with ``path``,
    ``exporter`` and ``verify``."""
    if fmt not in FORMATS:
        raise ValueError(f"format={fmt!r}; df3-export writes {FORMATS}")
    if exporter not in EXPORTERS:
        raise ValueError(f"exporter={exporter!r}; expected one of {EXPORTERS}")
    stream = StreamingForecaster.from_checkpoint(checkpoint, horizons=horizons)
    path = Path(output).expanduser() if output else default_artifact(checkpoint)
    meta = {**export_step(stream, path, exporter), "path": str(path), "exporter": exporter}
    if verify_frames:
        if verify_frames < stream.num_context + 1:
            raise ValueError(f"verify_frames={verify_frames}: at least model.num_context + 1 = "
                             f"{stream.num_context + 1}, so that the state's ring wraps")
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 256, (*stream.image_size, 3), dtype=np.uint8) for _ in range(verify_frames)]
        action = np.zeros(ACTION_DIM, np.float32) + 0.5 if is_conditioned(stream.forecaster) else None
        meta["verify"] = verify(stream, path, frames, action)
    return meta
