"""The DF³ forecaster: prediction queries in the frozen terminal blocks, then a context fusion back to L1.

``[Q_pred ; F_L1(I_1) ... F_L1(I_T)]`` runs through the terminal blocks with the paper's structured mask, as
``context_block`` + ``query_block`` per block (context rows never see the queries; the queries see every token).
The queries' outputs are deeper than L1; the fusion (``df3.fusion``, MACF by default) maps them back to the L1
features of frame T+1 around an L1 proposal from the context. No final norm is applied to the queries: it belongs
to the last block's output space, while the target is the un-normalised residual stream at ``context_layer``.

Also here: the autoregressive ``rollout`` (the forecast appended to the context, the oldest frame dropped),
every-step supervision in one pass (``forward_all``), and the context state a rollout and a camera stream run on
(``StreamingContext``: ``init_stream``, ``stream_push``, ``forecast_stream``, ``rollout_stream``).

df3's extensions to the method, each off in the paper's configuration: the flow prior (``fusion.flow_from_xcorr``,
``df3.fusion.warp.ConstantVelocityPrior``), the anchored rollout (``rollout_warp=anchor``,
``df3.fusion.warp.WarpAnchor``) and a flow known from outside the images (``known_flow``, which df3's
ego-motion extension fills with the flow of the ego's own motion).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from df3.attention import ContextKV, context_block, context_kv, query_block
from df3.backbone import FrozenViT, param_count
from df3.fusion import build_fusion
from df3.fusion.pixel_flow import PIXEL_FLOWS
from df3.fusion.warp import WarpAnchor

CONTEXT_ATTENTION = ("joint", "frame", "causal")
ROLLOUT_WARPS = ("chain", "anchor")  # model.rollout_warp: what a rollout step's warp samples (DF3Forecaster)


@dataclass
class StreamingContext:
    """A ring buffer of the last T frames for ``DF3Forecaster.forecast_stream``.

    ``frames``: L1 tokens [B, N, C] per frame, oldest first. ``kv`` (context_attention="frame" only): per frame,
    each terminal block's context keys/values. In frame mode a frame's states do not depend on the other frames,
    so a new frame costs one context pass of that frame alone; in joint and causal mode only the L1 tokens are kept
    (a frame's states depend on the frames before it, and the oldest one drops out of the window).
    """

    num_context: int
    context_attention: str
    frames: list[torch.Tensor] = field(default_factory=list)
    kv: list[list[ContextKV]] = field(default_factory=list)

    @property
    def ready(self) -> bool:
        return len(self.frames) == self.num_context

    def context(self) -> torch.Tensor:
        # -> [B, T, N, C]
        return torch.stack(self.frames, 1)

    def push(self, l1_tokens: torch.Tensor, kv: list[ContextKV] | None = None) -> None:
        """Append one frame's L1 tokens [B, N, C] (and, in frame mode, its keys/values), dropping the oldest
        beyond T."""
        self.frames = [*self.frames, l1_tokens][-self.num_context:]
        if kv is not None:
            self.kv = [*self.kv, kv][-self.num_context:]

    def copy(self) -> StreamingContext:
        """A branch of this state: pushing into it leaves this one as it is."""
        return replace(self, frames=list(self.frames), kv=list(self.kv))

    def joined_kv(self) -> list[ContextKV]:
        """Frame mode: each terminal block's keys/values of the T frames, joined -> per block k, v [B, H, T*N, D]."""
        return [ContextKV.cat([frame[i] for frame in self.kv]) for i in range(len(self.kv[0]))]


def compile_options(value: bool | Mapping | None, key: str) -> dict | None:
    """None (no torch.compile) or torch.compile's keyword arguments, from False / True / a dict."""
    if value is None or value is False:
        return None
    if value is True:
        return {}
    if isinstance(value, Mapping):
        return dict(value)
    raise ValueError(f"{key}={value!r}; expected false, true or a dict of torch.compile arguments "
                     "(e.g. {mode: max-autotune})")


class DF3Forecaster(nn.Module):
    """Forecast the next frame's L1 tokens from T context frames' L1 tokens, inside the frozen ViT.

    Args:
        backbone: the frozen ViT (never trained; its terminal blocks run the queries).
        image_size: (H, W) the forecaster works at (the window size); grid = backbone.grid_size(image_size).
        num_context: T, context frames per forecast (>= 2: the fusion reads the two latest).
        fusion: ``{"name": <fusion>, **hyper-parameters}`` (conf/fusion/*.yaml); None = warp_xcorr defaults.
        context_attention: ``joint`` (context tokens attend across all T frames, the paper), ``frame`` (within
            their own frame only: the encoder's native regime, and the per-frame states can be cached) or ``causal``
            (frame j attends to frames <= j: what ``forward_all`` trains a joint forecaster on, so that a
            ``loss.supervise=all`` model trains and evaluates alike).
        query_init_std: std of the truncated-normal init of the prediction queries.
        compile: ``torch.compile`` the terminal-block passes (each block's context rows and query rows):
            False (default), True (torch.compile's defaults) or a dict of torch.compile keyword arguments,
            e.g. ``{mode: max-autotune}``. The same results; what it gains is measured on a GPU only.
        rollout_warp: what the warp of rollout step k > 1 samples: ``chain`` (default, the paper's autoregression:
            the frame forecast at step k - 1, by that step's flow) or ``anchor`` (df3's extension: the last
            observed frame, by the flows of steps 1..k composed, ``WarpAnchor``; one bilinear resample of an
            observed frame per forecast instead of one per step). The same model at t+1; a fusion without a warp
            branch (concat, attn, xcorr) has nothing to anchor and rolls out as in ``chain``.
        pixel_flow: None (the paper), ``dis`` or ``dis_fine`` (df3's extension, ``df3.fusion.pixel_flow``; the
            estimator, ``df3.utils.motion.DIS_ESTIMATORS``): the training and evaluation loops hand the warp branch
            the optical flow of the last two context frames' pixels as its ``known_flow``, held constant over a
            rollout. The forecaster only records it (it sees tokens, not pixels); it needs a fusion with a warp
            branch.
    """

    def __init__(self, backbone: FrozenViT, image_size: tuple[int, int], num_context: int = 4,
                 fusion: Mapping | None = None, context_attention: str = "joint", query_init_std: float = 0.02,
                 compile: bool | Mapping = False, rollout_warp: str = "chain", pixel_flow: str | None = None):
        super().__init__()
        if rollout_warp not in ROLLOUT_WARPS:
            raise ValueError(f"model.rollout_warp={rollout_warp!r}; expected one of {ROLLOUT_WARPS} (chain: each "
                             "step warps the previous forecast; anchor: the last observed frame by the composed flow)")
        self.rollout_warp = rollout_warp
        if context_attention not in CONTEXT_ATTENTION:
            raise ValueError(f"model.context_attention={context_attention!r}; expected one of {CONTEXT_ATTENTION}")
        if num_context < 2:
            raise ValueError(f"model.num_context={num_context}: expected >= 2 (the fusion reads frames T and T-1)")
        self.backbone = backbone
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid = backbone.grid_size(self.image_size)
        self.num_prefix = backbone.num_prefix_tokens
        self.num_tokens = backbone.num_tokens(self.grid)
        self.num_context = int(num_context)
        self.context_attention = context_attention
        dim = backbone.embed_dim
        self.prediction_queries = nn.Parameter(torch.empty(self.num_tokens, dim))
        nn.init.trunc_normal_(self.prediction_queries, std=query_init_std, a=-2 * query_init_std,
                              b=2 * query_init_std)
        self.fusion = build_fusion(fusion, dim, self.grid, self.num_prefix, self.num_context)
        if pixel_flow not in PIXEL_FLOWS:
            raise ValueError(f"model.pixel_flow={pixel_flow!r}; expected one of {list(PIXEL_FLOWS)} (null: the paper; "
                             "dis, dis_fine: the optical flow of the last two frames as the warp branch's prior, by "
                             "OpenCV's DIS at its preset or at full resolution)")
        if pixel_flow and not self.fusion.has_warp:
            raise ValueError(f"model.pixel_flow={pixel_flow!r} is a prior of the warp branch; fusion="
                             f"{self.fusion.name} has none (use warp, warp_xcorr or warp_xcorr_prior)")
        self.pixel_flow = pixel_flow
        self.compile_options = compile_options(compile, "model.compile")
        wrap = (lambda fn: fn) if self.compile_options is None else (
            lambda fn: torch.compile(fn, **self.compile_options))
        self._context_block, self._context_kv, self._query_block = (wrap(f) for f in
                                                                    (context_block, context_kv, query_block))

    # --- checks --------------------------------------------------------------------------------------------
    def _check_tokens(self, tokens: torch.Tensor, what: str, dims: int) -> None:
        shape = tuple(tokens.shape)
        expected = "[B, T, N, C]" if dims == 4 else "[B, N, C]"
        if tokens.dim() != dims or shape[-1] != self.backbone.embed_dim:
            raise ValueError(f"{what}: expected {expected} with C={self.backbone.embed_dim}, got {shape}")
        if shape[-2] != self.num_tokens:
            raise ValueError(f"{what}: N={shape[-2]} tokens, but the forecaster works at image_size="
                             f"{self.image_size} (grid {self.grid}, {self.num_prefix} prefix) = {self.num_tokens}")

    def _check_known_flow(self, flow: torch.Tensor | None, shape: tuple[int, ...], what: str) -> None:
        """``known_flow(s)``: None, or ``shape`` + [hw, 2] for a fusion with a warp branch."""
        if flow is None:
            return
        if not self.fusion.has_warp:
            raise ValueError(f"{what}: a known flow is added to a warp branch, but fusion={self.fusion.name} has none")
        expected = (*shape, self.grid[0] * self.grid[1], 2)
        if tuple(flow.shape) != expected:
            raise ValueError(f"{what}: known flow of shape {tuple(flow.shape)}, expected {expected} ((dx, dy) in "
                             "patches per cell)")

    def _check_context(self, context: torch.Tensor, num_frames: int | None = None) -> None:
        self._check_tokens(context, "context", 4)
        T = self.num_context if num_frames is None else num_frames
        if context.shape[1] != T:
            raise ValueError(f"context: T={context.shape[1]} frames, expected {T} (model.num_context="
                             f"{self.num_context}{' plus the target' if num_frames is not None else ''})")

    # --- the structured pass ------------------------------------------------------------------------------
    def _queries(self, batch: int, device) -> tuple[torch.Tensor, object]:
        """Prediction queries [B, N, C] with their cell's position (abs. embedding or RoPE), prefix none."""
        pos = self.backbone.positions(self.grid, device=device)
        q = self.backbone.add_positions(self.prediction_queries.expand(batch, -1, -1), pos, self.grid)
        return q, self.backbone.rope(pos, self.grid)

    def context_kvs(self, context_tokens: torch.Tensor, num_frames: int, mode: str,
                    states: list[torch.Tensor] | None = None) -> Iterator[ContextKV]:
        """The context rows of the structured mask through every terminal block, one block at a time.

        context_tokens: [B, T*N, C]. Yields each block's context keys/values (what the queries attend to) as it
        goes, so that a consumer that reads them in block order (``query_pass``) holds one block's at a time;
        appends the context tokens after every block to ``states`` if given (the last block's context output is
        otherwise skipped: nothing reads it).
        """
        rope = self.backbone.rope(self.backbone.positions(self.grid, num_frames, context_tokens.device), self.grid)
        blocks = self.backbone.terminal_blocks
        x = context_tokens
        for i, blk in enumerate(blocks):
            if i == len(blocks) - 1 and states is None:
                yield self._context_kv(blk, x, rope, num_frames)
                return
            x, kv = self._context_block(blk, x, rope, num_frames, mode)
            if states is not None:
                states.append(x)
            yield kv
            del kv  # before the next block runs: the consumer holds the only reference

    def context_pass(self, context_tokens: torch.Tensor, num_frames: int, mode: str,
                     keep_states: bool = False) -> tuple[list[ContextKV], list[torch.Tensor]]:
        """Every terminal block's context keys/values at once (to cache them, or to read prefixes of them), and
        with ``keep_states`` the context tokens after every block. context_tokens: [B, T*N, C]."""
        states: list[torch.Tensor] = []
        kvs = list(self.context_kvs(context_tokens, num_frames, mode, states if keep_states else None))
        return kvs, states

    def query_pass(self, kvs: Iterable[ContextKV], batch: int) -> torch.Tensor:
        """The query rows: prediction queries through every terminal block, attending to [queries ; context].

        ``kvs`` in block order: a list, or ``context_kvs`` itself, so that each block's context runs just before
        its query rows and its keys/values are dropped after them (same result, a quarter of the memory at four
        terminal blocks).
        """
        q = rope = None
        for blk, kv in zip(self.backbone.terminal_blocks, kvs, strict=True):
            if q is None:
                q, rope = self._queries(batch, kv.k.device)
            q = self._query_block(blk, q, rope, kv)
            del kv
        return q  # [B, N, C]

    def structured_pass(self, context: torch.Tensor, keep_context_states: bool = False):
        """Terminal-block outputs of the queries [B, N, C] (and the context states after every block, if asked)."""
        # context: [B, T, N, C]
        self._check_context(context)
        states = [] if keep_context_states else None
        kvs = self.context_kvs(context.flatten(1, 2), context.shape[1], self.context_attention, states)
        return self.query_pass(kvs, context.shape[0]), states

    def readout(self, q: torch.Tensor, context: torch.Tensor, anchor: WarpAnchor | None = None,
                known_flow: torch.Tensor | None = None) -> torch.Tensor:
        """The context fusion: query outputs back to the L1 features of the next frame."""
        # q: [B, N, C] query outputs; context: [B, T, N, C]; anchor: the rollout's warp state
        # (model.rollout_warp=anchor) or None; known_flow: [B, hw, 2] or None -> forecast L1 tokens [B, N, C]
        P = self.num_prefix
        patch, prefix = self.fusion(q[:, P:], q[:, :P], context, anchor, known_flow)
        return torch.cat([prefix, patch], 1)

    # --- forecasting -------------------------------------------------------------------------------------
    def forward(self, context: torch.Tensor, context_kv: list[list[ContextKV]] | None = None,
                known_flow: torch.Tensor | None = None) -> torch.Tensor:
        """Forecast frame T+1. context: [B, T, N, C] L1 tokens -> forecast [B, N, C], same layout.

        ``context_kv`` (frame mode): the context frames' keys/values at every terminal block, already computed
        (``StreamingContext.kv``'s layout; e.g. cached by the training loop). ``known_flow`` [B, hw, 2]: the
        fusion's (module doc)."""
        self._check_known_flow(known_flow, tuple(context.shape[:1]), "forward(context, known_flow)")
        if context_kv is not None:
            return self._forecast(self._stream_of(context, context_kv), known_flow)
        q, _ = self.structured_pass(context)
        return self.readout(q, context, known_flow=known_flow)

    def _stream_of(self, context: torch.Tensor, context_kv: list[list[ContextKV]]) -> StreamingContext:
        """The stream state of a context [B, T, N, C] whose per-frame keys/values are known (frame mode only:
        in joint and causal mode a frame's keys/values depend on the frames before it)."""
        self._check_context(context)
        if self.context_attention != "frame":
            raise ValueError(f"context_kv: per-frame keys/values exist only for model.context_attention=frame, "
                             f"this forecaster has {self.context_attention!r}")
        blocks = len(self.backbone.terminal_blocks)
        if len(context_kv) != context.shape[1] or any(len(frame) != blocks for frame in context_kv):
            raise ValueError(f"context_kv: expected {context.shape[1]} frames x {blocks} terminal blocks of keys/"
                             f"values, got {len(context_kv)} frames x {[len(f) for f in context_kv]}")
        return StreamingContext(self.num_context, "frame", list(context.unbind(1)), list(context_kv))

    def stream_of(self, context: torch.Tensor) -> StreamingContext:
        """A stream state holding the T frames of ``context`` [B, T, N, C]."""
        self._check_context(context)
        state = self.init_stream()
        for t in range(context.shape[1]):
            self.stream_push(state, context[:, t])
        return state

    def rollout(self, context: torch.Tensor, steps: int, context_kv: list[list[ContextKV]] | None = None,
                known_flows: torch.Tensor | None = None) -> torch.Tensor:
        """Autoregressive forecasts: append each forecast, drop the oldest frame. -> [B, steps, N, C].

        Runs on the streaming path, so in frame mode each step adds only one frame's context pass.
        ``context_kv`` as in ``forward``; ``known_flows`` [B, steps, hw, 2]: step k's is ``known_flows[:, k]``.
        """
        # context: [B, T, N, C]
        self._check_context(context)
        state = self.stream_of(context) if context_kv is None else self._stream_of(context, context_kv)
        return self._rollout(state, steps, known_flows)

    def new_anchor(self) -> WarpAnchor | None:
        """An empty warp state for one rollout (model.rollout_warp=anchor, a fusion with a warp branch), or None."""
        return WarpAnchor() if self.rollout_warp == "anchor" and self.fusion.has_warp else None

    def rollout_stream(self, state: StreamingContext, steps: int,
                       known_flows: torch.Tensor | None = None) -> torch.Tensor:
        """``rollout`` from the stream's last T frames -> [B, steps, N, C], on a copy of the stream: the stream
        keeps only the frames pushed into it. With model.rollout_warp=anchor every step's warp samples the stream's
        last frame by the composed flow."""
        return self._rollout(state, steps, known_flows)

    def _rollout(self, state: StreamingContext, steps: int, known_flows: torch.Tensor | None) -> torch.Tensor:
        self._check_ready(state, "rollout_stream")
        if steps < 1:
            raise ValueError(f"rollout steps={steps}: expected >= 1")
        self._check_known_flow(known_flows, (state.frames[-1].shape[0], steps), "rollout_stream(known_flows)")
        branch, forecasts, anchor = state.copy(), [], self.new_anchor()
        for step in range(steps):
            forecasts.append(self._forecast(branch, None if known_flows is None else known_flows[:, step], anchor))
            if step < steps - 1:
                self.stream_push(branch, forecasts[-1])
        return torch.stack(forecasts, 1)

    def forward_all(self, frames: torch.Tensor, context_kv: list[list[ContextKV]] | None = None,
                    known_flows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Every-step supervision (the paper's E_t over t = 1..T) in one context pass.

        frames: [B, T+1, N, C] = the T context frames then the target. Returns ``(forecasts, targets)``, both
        [B, T, N, C]: ``forecasts[:, t]`` predicts ``frames[:, t+1]`` from frames 0..t only. One query set per
        step attends to the context keys of frames <= t; its fusion sees the window left-padded with frame 0
        (at t = 0 the two latest frames coincide: no motion). Context rows attend per frame (frame mode) or
        frame-causally (joint and causal mode: frame j sees frames <= j, so that no step sees the future). In frame
        and causal mode the last step equals ``forward``; in joint mode it differs, because ``forward``'s context
        attends across all T frames: a joint model trains on a context it is not evaluated on. ``context_kv``
        (frame mode): the T context frames' keys/values, as in ``forward``; ``known_flows`` [B, T, hw, 2]: step t's.
        """
        self._check_context(frames, self.num_context + 1)
        B, T = frames.shape[0], self.num_context
        self._check_known_flow(known_flows, (B, T), "forward_all(known_flows)")
        context, N = frames[:, :T], frames.shape[2]
        if context_kv is not None:
            kvs = self._stream_of(context, context_kv).joined_kv()
        else:
            mode = "frame" if self.context_attention == "frame" else "causal"
            kvs, _ = self.context_pass(context.flatten(1, 2), T, mode)
        q = torch.stack([self.query_pass([ContextKV(kv.k[:, :, :(t + 1) * N], kv.v[:, :, :(t + 1) * N])
                                          for kv in kvs], B) for t in range(T)], 1)  # [B, T, N, C]
        steps = torch.arange(T, device=frames.device)
        window = (steps[:, None] + steps[None, :] - (T - 1)).clamp(min=0)  # [T steps, T frames]
        flows = None if known_flows is None else known_flows.flatten(0, 1)
        forecasts = self.readout(q.flatten(0, 1), context[:, window].flatten(0, 1),
                                 known_flow=flows).unflatten(0, (B, T))
        return forecasts, frames[:, 1:]

    # --- streaming ---------------------------------------------------------------------------------------
    def init_stream(self) -> StreamingContext:
        """An empty stream state for this forecaster."""
        return StreamingContext(self.num_context, self.context_attention)

    def stream_push(self, state: StreamingContext, l1_tokens: torch.Tensor) -> StreamingContext:
        """Add one frame's L1 tokens [B, N, C] (e.g. ``backbone.encode(image)``), dropping the oldest beyond T; in
        frame mode with the frame's own keys/values at every terminal block."""
        self._check_tokens(l1_tokens, "stream_push(l1_tokens)", 3)
        if state.num_context != self.num_context or state.context_attention != self.context_attention:
            raise ValueError(f"stream state was made for num_context={state.num_context}, context_attention="
                             f"{state.context_attention!r}; this forecaster has {self.num_context}, "
                             f"{self.context_attention!r}")
        if state.frames and state.frames[-1].shape[0] != l1_tokens.shape[0]:
            raise ValueError(f"stream_push: batch {l1_tokens.shape[0]}, but the stream holds batch "
                             f"{state.frames[-1].shape[0]}")
        kv = self.context_pass(l1_tokens, 1, "frame")[0] if self.context_attention == "frame" else None
        state.push(l1_tokens, kv)
        return state

    def _check_ready(self, state: StreamingContext, what: str) -> None:
        if not state.ready:
            raise ValueError(f"{what}: the stream holds {len(state.frames)} frame(s), the forecaster "
                             f"needs model.num_context={self.num_context}")

    def stream_kvs(self, state: StreamingContext) -> Iterable[ContextKV]:
        """The stream's context keys/values per terminal block: cached in frame mode, computed otherwise."""
        if self.context_attention == "frame":
            return state.joined_kv()
        return self.context_kvs(state.context().flatten(1, 2), self.num_context, self.context_attention)

    def forecast_stream(self, state: StreamingContext, known_flow: torch.Tensor | None = None) -> torch.Tensor:
        """Forecast the frame after the stream's last T frames -> [B, N, C]; equals ``forward(state.context())``."""
        return self._forecast(state, known_flow)

    def _forecast(self, state: StreamingContext, known_flow: torch.Tensor | None = None,
                  anchor: WarpAnchor | None = None) -> torch.Tensor:
        """``forecast_stream`` as one step of a rollout whose warp state is ``anchor`` (None: warp the last frame)."""
        self._check_ready(state, "forecast_stream")
        context = state.context()
        self._check_known_flow(known_flow, tuple(context.shape[:1]), "forecast_stream(known_flow)")
        q = self.query_pass(self.stream_kvs(state), context.shape[0])
        return self.readout(q, context, anchor, known_flow)

    # --- parameters --------------------------------------------------------------------------------------
    def trainable_parameters(self) -> list[nn.Parameter]:
        """The prediction queries and the fusion; the backbone is frozen."""
        return [p for p in self.parameters() if p.requires_grad]

    def num_trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.trainable_parameters())

    def extra_repr(self) -> str:
        return (f"grid={self.grid}, num_context={self.num_context}, context_attention={self.context_attention}, "
                f"fusion={self.fusion.name}, rollout_warp={self.rollout_warp}, "
                f"trainable={self.num_trainable_parameters()}, backbone={param_count(self.backbone)}")
