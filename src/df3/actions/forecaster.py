"""Action-conditioned DF³ (df3's extension; the paper names it as its limitation): forecasts that know what the
ego will do next.

``ActionConditionedForecaster`` is the paper's ``DF3Forecaster`` plus an ego-flow field: for a camera fixed on the
vehicle, the image flow of a static scene under a small ego motion is, to first order, the motion times a
per-cell field that depends on where the cell looks. The field (``EgoFlowField``, zero at init, so a new model
starts as the observation-only one, exactly) turns the action of each forecast step (displacement m, heading
change rad: ``df3.data.vehicle``) into a flow that is added to MACF's warp flow (the fusion's ``known_flow``).
The action enters after the context pass, so K candidate actions share one context pass
(``rollout_candidates``, ``forecast_candidates``). Every entry point takes one action per forecast step:
``forward(context, action [B, A])``, ``rollout(context, steps, actions [B, steps, A])``,
``forward_all(frames, actions [B, T, A])``, ``forecast_stream(state, action [B, A])``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from df3.attention import ContextKV
from df3.data.vehicle import ACTION_DIM, ACTION_NAMES
from df3.forecaster import DF3Forecaster, StreamingContext


def action_scale(scale: Sequence[float]) -> torch.Tensor:
    """``model.action_scale`` checked: one positive value per action component -> [A]."""
    if len(scale) != ACTION_DIM or min(float(s) for s in scale) <= 0:
        raise ValueError(f"model.action_scale={list(scale)}: expected {ACTION_DIM} positive values (one per "
                         f"action component: {', '.join(ACTION_NAMES)})")
    return torch.tensor([float(s) for s in scale])


class EgoFlowField(nn.Module):
    """The flow a step's ego motion induces, a learned field per cell and action component:
    ``ego_flow(cell) = sum_a (a / scale_a) * GAIN * F_a(cell)``.

    Zero at init. Read as ``GAIN * F`` so that Adam, whose steps are about the learning rate in the raw parameter,
    reaches flows of a few cells in a few hundred steps (docs/actions.md, *The ego-flow field*).
    """

    GAIN = 200.0

    def __init__(self, grid: Sequence[int], scale: Sequence[float]):
        super().__init__()
        self.register_buffer("scale", action_scale(scale), persistent=False)
        self.field = nn.Parameter(torch.zeros(ACTION_DIM, int(grid[0]) * int(grid[1]), 2))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        # action: [B, A] -> flow [B, hw, 2] in patches, (dx, dy) at the destination cell
        a = action / self.scale.to(action)
        return torch.einsum("ba,anc->bnc", a, self.GAIN * self.field.to(a))

    def per_step(self, actions: torch.Tensor) -> torch.Tensor:
        # actions: [B, steps, A] -> flows [B, steps, hw, 2], each step's from its own [B, A]
        return torch.stack([self(actions[:, k]) for k in range(actions.shape[1])], 1)


def is_conditioned(forecaster: nn.Module) -> bool:
    """Whether ``forecaster`` takes the action of every forecast step."""
    return isinstance(forecaster, ActionConditionedForecaster)


class ActionConditionedForecaster(DF3Forecaster):
    """``DF3Forecaster`` whose fusion's warp also moves by the ego flow of each step's action.

    Args:
        action_scale: what one unit of each action component is (metres, radians), so that the field's inputs are
            near unit size.
        others: ``DF3Forecaster``'s. The fusion needs a warp branch (warp, warp_xcorr).
    """

    def __init__(self, backbone, image_size, *, action_scale: Sequence[float] = (2.0, 0.1), **paper):
        super().__init__(backbone, image_size, **paper)
        if not self.fusion.has_warp:
            raise ValueError(f"model=df3_actions adds the ego flow to a warp branch, but fusion={self.fusion.name} "
                             "has none; use fusion=warp_xcorr, warp_xcorr_prior or warp")
        self.ego_flow = EgoFlowField(self.grid, action_scale)  # built last: the paper's parameters draw as before

    def _check_action(self, action: torch.Tensor | None, shape: tuple[int, ...], what: str) -> None:
        if action is None:
            raise ValueError(f"{what}: this forecaster (model=df3_actions) needs the action of every forecast step "
                             f"({'x'.join(map(str, shape))} x {ACTION_DIM}: {', '.join(ACTION_NAMES)}); training and "
                             "evaluation read them from the vehicle files with data.actions=true")
        if tuple(action.shape) != (*shape, ACTION_DIM):
            raise ValueError(f"{what}: actions of shape {tuple(action.shape)}, expected {(*shape, ACTION_DIM)} "
                             f"({', '.join(ACTION_NAMES)} per step)")

    def forward(self, context: torch.Tensor, action: torch.Tensor | None = None,
                context_kv: list[list[ContextKV]] | None = None) -> torch.Tensor:
        # context: [B, T, N, C]; action: [B, A] -> [B, N, C]
        self._check_action(action, tuple(context.shape[:1]), "forward(context, action)")
        return super().forward(context, context_kv, known_flow=self.ego_flow(action))

    def rollout(self, context: torch.Tensor, steps: int, actions: torch.Tensor | None = None,
                context_kv: list[list[ContextKV]] | None = None) -> torch.Tensor:
        # context: [B, T, N, C]; actions: [B, steps, A] -> [B, steps, N, C]
        if steps < 1:
            raise ValueError(f"rollout steps={steps}: expected >= 1")
        self._check_action(actions, (context.shape[0], steps), "rollout(context, steps, actions)")
        return super().rollout(context, steps, context_kv, known_flows=self.ego_flow.per_step(actions))

    def rollout_stream(self, state: StreamingContext, steps: int,
                       actions: torch.Tensor | None = None) -> torch.Tensor:
        # actions: [B, steps, A] -> [B, steps, N, C]
        self._check_ready(state, "rollout_stream")
        if steps < 1:
            raise ValueError(f"rollout steps={steps}: expected >= 1")
        self._check_action(actions, (state.frames[-1].shape[0], steps), "rollout_stream(state, steps, actions)")
        return super().rollout_stream(state, steps, known_flows=self.ego_flow.per_step(actions))

    def forward_all(self, frames: torch.Tensor, actions: torch.Tensor | None = None,
                    context_kv: list[list[ContextKV]] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        # frames: [B, T+1, N, C]; actions: [B, T, A] (step t's: frame t to frame t + 1)
        B, T = frames.shape[0], self.num_context
        self._check_action(actions, (B, T), "forward_all(frames, actions)")
        flows = self.ego_flow(actions.flatten(0, 1)).unflatten(0, (B, T))  # [B, T, hw, 2]
        return super().forward_all(frames, context_kv, known_flows=flows)

    def forecast_stream(self, state: StreamingContext, action: torch.Tensor | None = None) -> torch.Tensor:
        # action: [B, A] -> [B, N, C]
        self._check_ready(state, "forecast_stream")
        self._check_action(action, (state.frames[-1].shape[0],), "forecast_stream(state, action)")
        return super().forecast_stream(state, self.ego_flow(action))

    def rollout_candidates(self, context: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Imagine before acting: rollouts of K candidate action sequences from one context.

        context: [B, T, N, C]; actions: [B, K, steps, A] -> [B, K, steps, N, C], equal to K ``rollout`` calls
        (``forecast_candidates`` on this context's stream).
        """
        return self.forecast_candidates(self.stream_of(context), actions)

    def forecast_candidates(self, state: StreamingContext, actions: torch.Tensor) -> torch.Tensor:
        """K candidate action sequences from the stream's last T frames -> [B, K, steps, N, C].

        The context pass of the first step is the stream's, done once and shared by the K candidates (in frame
        mode it is the cached per-frame keys/values); the K query passes, fusions and read-outs run as one batch
        of B * K. Later steps append each candidate's own forecast, so from step 2 on every candidate adds its own
        context pass (one frame's in frame mode). actions: [B, K, steps, A].
        """
        self._check_ready(state, "forecast_candidates")
        context = state.context()  # [B, T, N, C]
        B = context.shape[0]
        if actions.dim() != 4:
            raise ValueError(f"forecast_candidates: actions of shape {tuple(actions.shape)}, expected "
                             f"[B={B}, K, steps, {ACTION_DIM}]")
        K, steps = actions.shape[1:3]
        self._check_action(actions, (B, K, steps), "forecast_candidates(state, actions)")
        # [B*K, steps, hw, 2], candidate-minor like repeat_interleave
        flows = self.ego_flow.per_step(actions.flatten(0, 1))
        rep = lambda x: x.repeat_interleave(K, 0)  # noqa: E731  [B, ...] -> [B*K, ...]
        q = self.query_pass([ContextKV(rep(kv.k), rep(kv.v)) for kv in self.stream_kvs(state)], B * K)
        anchor = self.new_anchor()
        forecasts = [self.readout(q, rep(context), anchor, flows[:, 0])]
        if steps > 1:
            branch = StreamingContext(self.num_context, self.context_attention, [rep(f) for f in state.frames],
                                      [[ContextKV(rep(kv.k), rep(kv.v)) for kv in frame] for frame in state.kv])
            for step in range(1, steps):
                self.stream_push(branch, forecasts[-1])
                forecasts.append(self._forecast(branch, flows[:, step], anchor))
        return torch.stack(forecasts, 1).unflatten(0, (B, K))

    def extra_repr(self) -> str:
        return super().extra_repr() + f", action_scale={self.ego_flow.scale.tolist()}"
