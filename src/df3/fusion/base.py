"""What every context fusion shares: the interface and the registry.

A fusion maps the terminal-block outputs of the prediction queries back into L1 space, using the context:
``forward(q_patch [B, hw, C], q_prefix [B, P, C], context [B, T, N, C]) -> (patch [B, hw, C], prefix [B, P, C])``.

The queries leave the terminal blocks in a deeper feature space than the L1 features they must forecast. Every
variant therefore builds its residual around an L1 *proposal* (f_T warped by the predicted flow, or f_T itself)
and is initialised so that an untrained forecaster returns that proposal, i.e. copy-last: the gates start open
(sigmoid(gate_init)), the last layer of each shortcut-carrying MLP starts at zero, and the flow starts at zero.

``shortcut=False`` (``fusion.shortcut=false``) builds a variant as the paper's equations state it, for Table II:
patch = q + residual, with no f_T - q term and no identity path around an MLP; the residual's last layer still
starts at zero, so an untrained forecaster returns the queries' own outputs q, not copy-last.

``known_flow`` [B, hw, 2], for the variants with a warp branch (``has_warp``): a flow known from outside the
images, in patches, added to the branch's predicted flow (df3's ego-motion extension adds the ego's own flow here;
the paper's model passes none). ``anchor``: a rollout's ``WarpAnchor`` (``model.rollout_warp=anchor``).
"""

from __future__ import annotations

import torch
from torch import nn

from df3.fusion.prefix import PrefixExtrapolator

FUSIONS: dict[str, type[ContextFusion]] = {}


def register_fusion(name: str):
    """Class decorator: make a fusion variant buildable as ``fusion=<name>``."""

    def add(cls: type[ContextFusion]) -> type[ContextFusion]:
        if name in FUSIONS:
            raise ValueError(f"fusion name {name!r} is registered twice ({FUSIONS[name].__name__}, {cls.__name__})")
        cls.name = name
        FUSIONS[name] = cls
        return cls

    return add


class ContextFusion(nn.Module):
    """Base of every variant: the prefix extrapolator is shared, ``fuse_patch`` is what the variants differ in.

    Args:
        dim: embed dim C; grid: patch grid (h, w); num_prefix: prefix tokens P; num_context: frames T.
        hidden_dim: width of the fusion MLPs (``None`` = dim // 2).
        shortcut: build the residual around the L1 proposal (default) or, False, around q alone (the module doc).
    """

    name: str = "base"
    has_warp: bool = False  # a warp branch: takes a rollout's WarpAnchor and a known flow

    def __init__(self, dim: int, grid: tuple[int, int], num_prefix: int, num_context: int,
                 hidden_dim: int | None = None, shortcut: bool = True):
        super().__init__()
        self.shortcut = bool(shortcut)
        if num_context < 2:
            raise ValueError(f"fusion {self.name!r} needs num_context >= 2 (the two latest frames), got {num_context}")
        self.dim, self.grid, self.num_prefix, self.num_context = dim, tuple(grid), num_prefix, num_context
        self.hidden_dim = int(hidden_dim) if hidden_dim else max(1, dim // 2)
        self.prefix = PrefixExtrapolator(dim, self.hidden_dim)

    def forward(self, q_patch: torch.Tensor, q_prefix: torch.Tensor, context: torch.Tensor, anchor=None,
                known_flow: torch.Tensor | None = None):
        # q_patch: [B, hw, C]; q_prefix: [B, P, C]; context: [B, T, N, C]; anchor: a rollout's
        # df3.fusion.warp.WarpAnchor or None; known_flow: [B, hw, 2] or None -> patch [B, hw, C], prefix [B, P, C]
        P = self.num_prefix
        extra = {}
        if anchor is not None or known_flow is not None:
            if not self.has_warp:
                raise ValueError(f"fusion {self.name!r} has no warp branch: a WarpAnchor or a known flow is for "
                                 "fusion=warp or warp_xcorr (DF3Forecaster.new_anchor gives none to another fusion)")
            extra = {"anchor": anchor, "known_flow": known_flow}
        patch = self.fuse_patch(q_patch, context, **extra)
        prefix = self.prefix(q_prefix, context[:, -1, :P], context[:, -2, :P])
        return patch, prefix

    def patches(self, context: torch.Tensor) -> torch.Tensor:
        # context: [B, T, N, C] -> patch tokens of every frame [B, T, hw, C]
        return context[:, :, self.num_prefix:]

    def fuse_patch(self, q_patch: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Forecast patch tokens. q_patch: [B, hw, C]; context: [B, T, N, C] -> [B, hw, C]."""
        raise NotImplementedError
