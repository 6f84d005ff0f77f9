"""Flow-based warp branch, and the ``warp`` ablation (the flow branch alone, with the same gating as MACF).

Sign convention: a flow Delta p = (dx, dy), in patch units, is the displacement of the content between frame T
and the forecast frame, given at the *destination* cell. The warp samples backwards,
``warped(y, x) = f_T(y - dy, x - dx)`` (bilinear, align_corners=True on the h x w grid, border replicated), so a
constant flow of one patch to the right (dx = +1) moves the map one patch to the right.

Kernel mode (``kernel_radius`` R > 0, df3's extension; 0 = the paper's bilinear flow): instead of one flow vector
per cell, MLP_flow gives a distribution over the (2R+1)^2 integer displacements o_k, and the proposal is
``sum_k p_k f_T(y - dy_k, x - dx_k)`` (a per-cell kernel over f_T's neighbourhood, as dynamic neural advection,
Finn et al. 2016, predicts pixels). A confident kernel copies one real f_T token; a bilinear warp at a fractional
flow, and a residual trained on cosine and Huber, blend neighbours. Its self-supervised target (``match_index``) is
the displacement whose f_T token is most similar to the true next frame's token at that cell.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from df3.fusion.base import ContextFusion, register_fusion
from df3.fusion.layers import MLP, ActionFiLM, Gate, to_map, to_tokens


def _normalise(coord: torch.Tensor, size: int) -> torch.Tensor:
    # cell coordinate in [0, size - 1] -> grid_sample's [-1, 1] with align_corners=True (a 1-cell side -> 0)
    return coord * (2.0 / (size - 1)) - 1.0 if size > 1 else torch.zeros_like(coord)


def kernel_offsets(radius: int) -> list[tuple[int, int]]:
    """The (2R+1)^2 integer displacements (dx, dy) of a kernel, dy-major: index k = (dy + R) * (2R + 1) + dx + R."""
    return [(dx, dy) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def _displaced(fmap: torch.Tensor, radius: int):
    # fmap: [B, C, h, w] -> for each kernel offset (dx, dy): the map moved by it, f(y - dy, x - dx), border replicated
    h, w = fmap.shape[-2:]
    padded = F.pad(fmap, (radius,) * 4, mode="replicate")
    for dx, dy in kernel_offsets(radius):
        yield padded[:, :, radius - dy: radius - dy + h, radius - dx: radius - dx + w]


def kernel_warp(fmap: torch.Tensor, weights: torch.Tensor, radius: int) -> torch.Tensor:
    """sum_k weights_k * fmap moved by offset k. fmap: [B, C, h, w]; weights: [B, K, h, w] (K = (2R+1)^2) -> [B, C, h, w].
    One displaced map at a time (no [B, K, C, h, w] tensor)."""
    out = None
    for k, moved in enumerate(_displaced(fmap, radius)):
        term = weights[:, k: k + 1] * moved
        out = term if out is None else out + term
    return out


def kernel_flow(weights: torch.Tensor, radius: int) -> torch.Tensor:
    """The kernel's expected displacement, in the flow convention: weights [B, K, h, w] -> flow [B, 2, h, w]."""
    offsets = torch.tensor(kernel_offsets(radius), dtype=weights.dtype, device=weights.device)  # [K, 2]
    return torch.einsum("bkhw,kc->bchw", weights, offsets)


@torch.no_grad()
def match_index(target: torch.Tensor, fmap: torch.Tensor, radius: int) -> torch.Tensor:
    """Per cell of ``target``, the kernel offset whose displaced ``fmap`` token is most similar (cosine).

    target (the true next frame), fmap (f_T): [B, C, h, w] -> index [B, h, w] into ``kernel_offsets(radius)``;
    ties go to the smaller index. Label-free: the kernel mode's self-supervised target (loss.lambda_flow)."""
    t = F.normalize(target, dim=1)
    sims = torch.stack([(t * F.normalize(moved, dim=1)).sum(1) for moved in _displaced(fmap, radius)], 1)
    return sims.argmax(1)


KERNEL_CENTER_LOGIT = 8.0  # the centre offset's initial logit: p = e^8 / (e^8 + K - 1) = 0.99 at R = 2, copy-last


def warp(fmap: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Move ``fmap`` by ``flow``: output(y, x) = fmap(y - dy, x - dx). fmap: [B, C, h, w]; flow: [B, 2, h, w]."""
    _, _, h, w = fmap.shape
    ys = torch.arange(h, device=flow.device, dtype=flow.dtype)[None, :, None]
    xs = torch.arange(w, device=flow.device, dtype=flow.dtype)[None, None, :]
    grid = torch.stack([_normalise(xs - flow[:, 0], w), _normalise(ys - flow[:, 1], h)], -1)  # [B, h, w, (x, y)]
    return F.grid_sample(fmap, grid.to(fmap.dtype), mode="bilinear", padding_mode="border", align_corners=True)


class WarpBranch(nn.Module):
    """Delta p = MLP_flow(q_patch); M_warp = MLP_warp(warp(f_T, Delta p) - q_patch), MLP_warp(x) = x + mlp(x).

    Starts with zero flow and MLP_warp = identity, so M_warp = f_T - q_patch at init. ``shortcut=False``: MLP_warp
    is a plain MLP (default init, no identity path), as the paper writes it.

    ``motion_dim`` > 0 (df3's extension, off in the paper's formulation): the flow also reads the cross-correlation's
    historical match offsets, Delta p = P(d_hist) + MLP_flow([q_patch, d_hist]), with P starting at the
    constant-velocity prior -mean over radii of d_hist (content keeps moving as it moved from T-1 to T).

    ``kernel_radius`` R > 0 (df3's extension, the module doc): MLP_flow gives (2R+1)^2 logits per cell instead of a
    flow, starting at the centre offset (copy-last); the proposal is ``kernel_warp`` (with ``motion_dim`` the
    offsets are an input, without the prior).
    """

    def __init__(self, dim: int, grid: tuple[int, int], hidden_dim: int, motion_dim: int = 0, shortcut: bool = True,
                 kernel_radius: int = 0):
        super().__init__()
        self.grid, self.shortcut = tuple(grid), bool(shortcut)
        if kernel_radius < 0:
            raise ValueError(f"fusion.kernel_radius={kernel_radius}: expected 0 (bilinear flow) or a radius >= 1")
        self.kernel_radius = int(kernel_radius)
        out = (2 * self.kernel_radius + 1) ** 2 if self.kernel_radius else 2
        self.mlp_flow = MLP([dim] + ([motion_dim] if motion_dim else []), hidden_dim, out, zero_init=True)
        if self.kernel_radius:
            with torch.no_grad():
                self.mlp_flow.fc2.bias[out // 2] = KERNEL_CENTER_LOGIT
        self.mlp_warp = MLP([dim], hidden_dim, dim, zero_init=self.shortcut)
        self.prior = None
        self.sink: list[dict] | None = None  # ContextFusion.proposals collects into it
        if motion_dim and not self.kernel_radius:  # (dx, dy) per radius -> (dx, dy): minus their mean
            self.prior = nn.Linear(motion_dim, 2, bias=False)
            with torch.no_grad():
                self.prior.weight.copy_(-torch.eye(2).repeat(1, motion_dim // 2) / (motion_dim // 2))

    def flow(self, q_patch: torch.Tensor, motion: torch.Tensor | None = None, film=None) -> torch.Tensor:
        # q_patch: [B, hw, C], motion: [B, hw, 2R] or None, film: MLP_flow's (gamma, beta) [B, 1, hidden] or None
        # -> flow [B, hw, 2] = (dx, dy) in patches; kernel mode: logits [B, hw, (2R+1)^2]
        parts = (q_patch,) if motion is None else (q_patch, motion)
        out = self.mlp_flow(*parts, film=film)
        return out if self.prior is None else self.prior(motion) + out

    def propose(self, q_patch: torch.Tensor, last: torch.Tensor, motion: torch.Tensor | None = None,
                film=None) -> dict[str, torch.Tensor]:
        """The proposal before any residual: {"warped": [B, hw, C], "flow": [B, hw, 2]} (kernel mode: the
        expected displacement as "flow", and "logits" [B, hw, K], "last": f_T's patch tokens, "radius", "grid")."""
        out = self.flow(q_patch, motion, film)
        last_map = to_map(last, self.grid)
        if not self.kernel_radius:
            return {"warped": to_tokens(warp(last_map, to_map(out, self.grid))), "flow": out}
        weights = to_map(out.softmax(-1), self.grid)
        return {"warped": to_tokens(kernel_warp(last_map, weights, self.kernel_radius)),
                "flow": to_tokens(kernel_flow(weights, self.kernel_radius)), "logits": out, "last": last,
                "radius": self.kernel_radius, "grid": self.grid}

    def forward(self, q_patch: torch.Tensor, last: torch.Tensor, motion: torch.Tensor | None = None,
                film=None) -> torch.Tensor:
        # q_patch, last (f_T patch tokens): [B, hw, C] -> M_warp [B, hw, C]
        proposal = self.propose(q_patch, last, motion, film)
        if self.sink is not None:
            self.sink.append(proposal)
        warped = proposal["warped"]
        offset = warped - q_patch
        return offset + self.mlp_warp(offset) if self.shortcut else self.mlp_warp(offset)


def action_film(fusion: ContextFusion, action_dim: int, action_scale) -> ActionFiLM | None:
    """The FiLM of a warp fusion's flow MLP (hidden layer) and gate (logits), or None without actions."""
    if not action_dim:
        return None
    return ActionFiLM(action_dim, fusion.hidden_dim, {"flow": fusion.hidden_dim, "gate": fusion.dim}, action_scale)


@register_fusion("warp")
class WarpFusion(ContextFusion):
    """The flow branch alone: patch = q + sigmoid(G(q)) * MLP_fuse(M_warp), MLP_fuse(x) = x + mlp(x) (``shortcut=False``:
    mlp(x), and MLP_warp without its identity path)."""

    supports_action = True

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None, gate_init: float = 4.0,
                 shortcut: bool = True, action_dim: int = 0, action_scale=(2.0, 0.1), kernel_radius: int = 0):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        self.warp = WarpBranch(dim, self.grid, self.hidden_dim, shortcut=self.shortcut, kernel_radius=kernel_radius)
        self.gate = Gate(dim, gate_init)
        self.mlp_fuse = MLP([dim], self.hidden_dim, dim, zero_init=True)
        self.action = action_film(self, action_dim, action_scale)

    def fuse_patch(self, q_patch, context, film=None):
        # q_patch: [B, hw, C]; context: [B, T, N, C]; film: ActionFiLM's output or None -> [B, hw, C]
        film = film or {}
        m_warp = self.warp(q_patch, self.patches(context)[:, -1], film=film.get("flow"))
        fused = m_warp + self.mlp_fuse(m_warp) if self.shortcut else self.mlp_fuse(m_warp)
        return q_patch + self.gate(q_patch, film.get("gate")) * fused
