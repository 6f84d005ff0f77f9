"""Latent cross-correlation branch (historical motion), and the ``xcorr`` ablation.

For every radius r and every cell i of frame T: cosine similarity with the (2r+1)x(2r+1) window around i in
frame T-1, a softmax at a learned temperature tau_r (out-of-grid neighbours are masked out of it, not
zero-padded into it), the soft-matched previous feature, and V_hist = f_T - matched.

Memory: no [hw, hw] similarity and no unfolded [(2r+1)^2, hw, C] tensor. The window is walked one row of offsets
dy at a time, and each row is two batched matmuls over the image rows: cell x of row y against the whole padded
row y + dy of frame T-1 ([B, h, w, w + 2r] similarities, of which the band |dx| <= r is kept), then the band of
softmax weights against that padded row. The largest tensors are the padded maps, [B, h + 2r, w + 2r, C].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from df3.fusion.base import ContextFusion, register_fusion
from df3.fusion.layers import MLP, Gate


def _take_band(full: torch.Tensor, width: int) -> torch.Tensor:
    # full[..., x, k] -> band[..., x, j] = full[..., x, x + j] for j < width. full: [..., w, L], L + 1 >= width
    w, L = full.shape[-2:]
    return F.pad(full.flatten(-2), (0, w)).unflatten(-1, (w, L + 1))[..., :width]


def _spread_band(band: torch.Tensor, length: int) -> torch.Tensor:
    # band[..., x, j] -> full[..., x, x + j] (zeros elsewhere). band: [..., w, width] -> [..., w, length]
    w, width = band.shape[-2:]
    return F.pad(band, (0, length + 1 - width)).flatten(-2)[..., : w * length].unflatten(-1, (w, length))


def local_soft_match(last: torch.Tensor, prev: torch.Tensor, radii: Sequence[int],
                     log_tau: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Soft-match ``prev`` to ``last`` in local windows, one result per radius.

    last (f_T), prev (f_{T-1}): [B, h, w, C] (tokens on their grid); log_tau: [len(radii)] -> matched previous
    features, [B, h, w, C] each, and the expected offset (dx, dy) of the match under the same softmax,
    [B, h, w, 2] each (where in T-1 the content of each cell of T came from, in patches). Offsets beyond the grid
    are never inside it, so the window is clipped to (h - 1, w - 1): the same result with less work.
    """
    B, h, w, C = last.shape
    py, px = min(max(radii), h - 1), min(max(radii), w - 1)
    L = w + 2 * px
    pad = (0, 0, px, px, py, py)
    n_last = F.normalize(last, dim=-1)
    n_prev, prev_p = F.pad(F.normalize(prev, dim=-1), pad), F.pad(prev, pad)  # [B, h + 2py, L, C]
    # cosine similarity of every cell with every offset: [B, 2py+1 (dy), h, w, 2px+1 (dx)]
    sims = torch.stack([_take_band(n_last @ n_prev[:, py + dy: py + dy + h].transpose(-1, -2), 2 * px + 1)
                        for dy in range(-py, py + 1)], 1)
    ys, xs = torch.arange(h, device=last.device), torch.arange(w, device=last.device)
    dys, dxs = torch.arange(-py, py + 1, device=last.device), torch.arange(-px, px + 1, device=last.device)
    in_y = ((ys[None] + dys[:, None]) >= 0) & ((ys[None] + dys[:, None]) < h)  # [2py+1, h]
    in_x = ((xs[:, None] + dxs[None]) >= 0) & ((xs[:, None] + dxs[None]) < w)  # [w, 2px+1]
    inside = in_y[:, :, None, None] & in_x[None, None]  # [dy, h, w, dx]
    weights, spans, offsets = [], [], []
    for j, r in enumerate(radii):
        ry, rx = min(r, py), min(r, px)
        dy_sl, dx_sl = slice(py - ry, py + ry + 1), slice(px - rx, px + rx + 1)
        logits = (sims[:, dy_sl, :, :, dx_sl] / log_tau[j].exp()).masked_fill(~inside[dy_sl, :, :, dx_sl],
                                                                               float("-inf"))
        logits = logits.movedim(1, -2)  # [B, h, w, dy, dx]: one softmax over the whole window
        weights.append(logits.flatten(-2).softmax(-1).unflatten(-1, (2 * ry + 1, 2 * rx + 1)))
        spans.append((ry, rx))
        wy, wx = dys[py - ry: py + ry + 1].to(last.dtype), dxs[px - rx: px + rx + 1].to(last.dtype)
        offsets.append(torch.stack([(weights[-1].sum(-2) * wx).sum(-1), (weights[-1].sum(-1) * wy).sum(-1)], -1))
    matched = [torch.zeros_like(last) for _ in radii]
    for dy in range(-py, py + 1):
        row = prev_p[:, py + dy: py + dy + h]  # [B, h, L, C]: the padded rows y + dy
        for j, (ry, rx) in enumerate(spans):
            if abs(dy) <= ry:
                band = F.pad(weights[j][:, :, :, dy + ry], (px - rx, px - rx))  # [B, h, w, 2px+1]
                matched[j] = matched[j] + _spread_band(band, L) @ row
    return matched, offsets


class XcorrBranch(nn.Module):
    """V_hist per radius, M_xcorr = MLP_xcorr(concat of V_hist over all radii). One learned tau per radius."""

    def __init__(self, dim: int, grid: tuple[int, int], hidden_dim: int, radii: Sequence[int], tau: float):
        super().__init__()
        radii = [int(r) for r in radii]
        if not radii or min(radii) < 1 or len(set(radii)) != len(radii):
            raise ValueError(f"fusion.radii={radii}: expected distinct positive integers, e.g. [1, 2, 4, 8]")
        if tau <= 0:
            raise ValueError(f"fusion.tau={tau}: expected a positive temperature")
        self.grid, self.radii = tuple(grid), tuple(radii)
        self.log_tau = nn.Parameter(torch.full((len(radii),), math.log(tau)))
        self.mlp_xcorr = MLP([dim] * len(radii), hidden_dim, dim)

    def history(self, last: torch.Tensor, prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # last (f_T), prev (f_{T-1}) patch tokens: [B, hw, C] -> V_hist [B, R, hw, C] and the matches' expected
        # offsets [B, hw, 2R] ((dx, dy) per radius, in patches), one per radius
        matched, offsets = local_soft_match(last.unflatten(1, self.grid), prev.unflatten(1, self.grid),
                                            self.radii, self.log_tau)
        return (torch.stack([last - m.flatten(1, 2) for m in matched], 1),
                torch.cat([o.flatten(1, 2) for o in offsets], -1))

    def forward(self, last: torch.Tensor, prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # -> M_xcorr [B, hw, C], match offsets [B, hw, 2R]
        v_hist, offsets = self.history(last, prev)
        return self.mlp_xcorr(*v_hist.unbind(1)), offsets


@register_fusion("xcorr")
class XcorrFusion(ContextFusion):
    """The correlation branch alone: patch = q + sigmoid(G(q)) * MLP_fuse([f_T - q, M_xcorr]).

    Without a warp branch nothing proposes the future, so MLP_fuse's shortcut is f_T - q (the warp branch at zero
    flow): MLP_fuse([a, m]) = a + mlp([a, m]). ``shortcut=False``: patch = q + sigmoid(G(q)) * mlp(M_xcorr), the
    correlation branch alone as the paper's ablation states it.
    """

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None,
                 radii: Sequence[int] = (1, 2, 4, 8), tau: float = 0.1, gate_init: float = 4.0, shortcut: bool = True):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        self.xcorr = XcorrBranch(dim, self.grid, self.hidden_dim, radii, tau)
        self.gate = Gate(dim, gate_init)
        self.mlp_fuse = MLP([dim, dim] if self.shortcut else [dim], self.hidden_dim, dim, zero_init=True)

    def fuse_patch(self, q_patch, context):
        # q_patch: [B, hw, C]; context: [B, T, N, C] -> [B, hw, C]
        frames = self.patches(context)
        last = frames[:, -1]
        m_xcorr, _ = self.xcorr(last, frames[:, -2])
        if not self.shortcut:
            return q_patch + self.gate(q_patch) * self.mlp_fuse(m_xcorr)
        offset = last - q_patch
        return q_patch + self.gate(q_patch) * (offset + self.mlp_fuse(offset, m_xcorr))
