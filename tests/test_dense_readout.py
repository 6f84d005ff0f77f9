"""The depth and normal read-out (df3.dense_readout): it reads L1 tokens through the frozen terminal blocks with one
linear layer per task, its depth stays inside its bins and its normals are unit vectors, only the heads learn, the
losses see only valid pixels, and a few steps on real tokens lower both losses."""

from __future__ import annotations

import torch

from conftest import tiny_backbone
from df3.dense_readout import DenseReadout, angular_loss, param_counts, silog_loss

SIZE = (32, 48)


def targets(B: int, g: torch.Generator) -> dict[str, torch.Tensor]:
    """A street-like layout: depth falling with the row (far at the top), the road's normal in the lower half, a
    facade's in the upper; the top rows invalid (sky)."""
    rows = torch.linspace(40.0, 3.0, SIZE[0])[None, :, None].expand(B, *SIZE).clone()
    depth = rows * (1 + 0.05 * torch.rand(B, 1, 1, generator=g))
    depth[:, :4] = 0
    normals = torch.zeros(B, 3, *SIZE)
    normals[:, 1, SIZE[0] // 2:] = -1.0  # road: up
    normals[:, 0, 4 : SIZE[0] // 2] = 1.0  # facade: facing +x
    return {"depth": depth, "normals": normals}


def test_outputs_live_where_their_targets_do():
    bb = tiny_backbone()
    readout = DenseReadout(bb, SIZE)
    tokens = bb.encode(torch.randn(2, 3, *SIZE))
    out = readout(tokens, out_size=(64, 96))
    assert out["depth"].shape == (2, 64, 96) and out["normals"].shape == (2, 3, 64, 96)
    assert out["depth"].min() >= 0.5 and out["depth"].max() <= 80.0
    assert torch.allclose(out["normals"].norm(dim=1), torch.ones(2, 64, 96), atol=1e-5)
    only_depth = DenseReadout(bb, SIZE, tasks=["depth"])
    assert set(only_depth(tokens)) == {"depth"}
    counts = param_counts(bb.embed_dim)
    assert sum(p.numel() for p in readout.heads.parameters()) == counts["depth"] + counts["normals"]
    assert counts["dpt_head"] > 50 * (counts["depth"] + counts["normals"])


def test_only_the_heads_learn_and_invalid_pixels_are_not_scored():
    g = torch.Generator().manual_seed(0)
    bb = tiny_backbone()
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    readout = DenseReadout(bb, SIZE)
    tokens = bb.encode(torch.randn(2, 3, *SIZE, generator=g))
    t = targets(2, g)
    opt = torch.optim.AdamW([p for p in readout.parameters() if p.requires_grad], lr=1e-2)
    first = None
    for _ in range(40):
        losses = readout.loss(readout(tokens), t)
        first = first or {k: float(v) for k, v in losses.items()}
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    assert losses["depth"] < 0.7 * first["depth"] and losses["normals"] < 0.7 * first["normals"], (losses, first)
    assert all(torch.equal(before[k], v) for k, v in bb.state_dict().items())  # the backbone never changes
    assert not any(p.requires_grad for p in bb.parameters())
    # a target changed only where it is invalid changes no loss
    out = readout(tokens)
    other = {k: v.clone() for k, v in t.items()}
    other["normals"][:, :, :4] = 0
    other["depth"][:, :4] = 0
    assert torch.equal(readout.loss(out, t)["loss"], readout.loss(out, other)["loss"])


def test_the_losses_are_zero_on_the_truth():
    depth = torch.rand(1, 8, 8) * 10 + 1
    assert silog_loss(depth, depth, depth > 0) < 1e-3
    n = torch.nn.functional.normalize(torch.randn(1, 3, 8, 8), dim=1)
    assert angular_loss(n, n) < 2e-3
    # a uniform scale s costs sqrt(1 - lambda) |log s|: lambda = 0.85 keeps a little of the scale in the loss
    assert torch.isclose(silog_loss(depth * 3, depth, depth > 0), torch.tensor(0.15**0.5 * 1.0986123), atol=1e-4)
