"""MACF, the paper's motion-aware context fusion: the warp branch and the cross-correlation branch, gated.

patch = q + sigmoid(G(q)) * MLP_fuse([M_warp, M_xcorr]), MLP_fuse([a, m]) = a + mlp([a, m]) (starts at M_warp,
i.e. at f_T warped by a zero flow minus q: an untrained forecaster is copy-last up to the gate, sigmoid(4) = 0.98).
``shortcut=False``: the paper's equations as written, MLP_fuse = mlp and MLP_warp a plain MLP (no identity paths).

``flow_from_xcorr`` (df3's extension; false = the paper's Delta p = MLP_flow(q)): the flow also reads the
correlation branch's match offsets and starts at the constant-velocity prior, so an untrained forecaster is
"keep moving as from T-1 to T" instead of copy-last.
"""

from __future__ import annotations

from collections.abc import Sequence

from df3.fusion.base import ContextFusion, register_fusion
from df3.fusion.layers import MLP, Gate
from df3.fusion.warp import WarpBranch
from df3.fusion.xcorr import XcorrBranch


@register_fusion("warp_xcorr")
class WarpXcorrFusion(ContextFusion):
    """Motion-aware context fusion (MACF): coarse flow warping + fine-grained latent cross-correlation."""

    has_warp = True

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None,
                 radii: Sequence[int] = (1, 2, 4, 8), tau: float = 0.1, gate_init: float = 4.0,
                 flow_from_xcorr: bool = False, shortcut: bool = True):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        self.flow_from_xcorr = bool(flow_from_xcorr)
        self.warp = WarpBranch(dim, self.grid, self.hidden_dim, 2 * len(radii) if flow_from_xcorr else 0,
                               shortcut=self.shortcut)
        self.xcorr = XcorrBranch(dim, self.grid, self.hidden_dim, radii, tau)
        self.gate = Gate(dim, gate_init)
        self.mlp_fuse = MLP([dim, dim], self.hidden_dim, dim, zero_init=True)

    def fuse_patch(self, q_patch, context, anchor=None, known_flow=None):
        # q_patch: [B, hw, C]; context: [B, T, N, C]; anchor: WarpAnchor or None (model.rollout_warp=anchor: the warp
        # samples the rollout's observed frame); known_flow: [B, hw, 2] or None -> [B, hw, C]
        frames = self.patches(context)
        m_xcorr, offsets = self.xcorr(frames[:, -1], frames[:, -2])
        m_warp = self.warp(q_patch, frames[:, -1], offsets if self.flow_from_xcorr else None, known_flow=known_flow,
                           anchor=anchor)
        fused = self.mlp_fuse(m_warp, m_xcorr)
        return q_patch + self.gate(q_patch) * (m_warp + fused if self.shortcut else fused)
